"""Known-answer tests of XrayRibLungReconLib.frame_volume: frame volumes on disk and their placement."""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk

from XrayRibLungReconLib.errors import GeometryError, SpacingError
from XrayRibLungReconLib.frame_volume import read_frame_volume, write_frame_volume
from XrayRibLungReconLib.geometry import volume_ijk_to_ras, volume_index_to_ras

SHAPE = (12, 15, 18)  # (i, j, k), all different


def test_round_trip_nrrd(tmp_path):
    volume = np.random.default_rng(0).random(SHAPE).astype(np.float32)
    write_frame_volume(tmp_path / "v.nrrd", volume, 1.5)
    array, voxel = read_frame_volume(tmp_path / "v.nrrd")
    assert array.shape == SHAPE
    assert array.dtype == np.float32
    np.testing.assert_array_equal(array, volume)
    assert voxel == pytest.approx(1.5)


@pytest.mark.parametrize("suffix", [".nii.gz", ".mha"])
def test_round_trip_other_formats(tmp_path, suffix):
    volume = np.random.default_rng(1).integers(0, 30, SHAPE).astype(np.int16)
    write_frame_volume(tmp_path / f"v{suffix}", volume, 0.75, compress=False)
    array, voxel = read_frame_volume(tmp_path / f"v{suffix}")
    np.testing.assert_array_equal(array, volume)
    assert voxel == pytest.approx(0.75)


@pytest.mark.parametrize("voxel", [1.0, 2.5])
def test_placement_itk_index_to_lps(tmp_path, voxel):
    write_frame_volume(tmp_path / "v.nrrd", np.zeros(SHAPE, np.uint8), voxel)
    image = sitk.ReadImage(str(tmp_path / "v.nrrd"))
    assert image.GetSize() == (SHAPE[2], SHAPE[1], SHAPE[0])  # ITK (x, y, z) = (k, j, i)
    for i, j, k in [(0, 0, 0), (11, 0, 0), (0, 14, 0), (0, 0, 17), (3, 7, 11), (11, 14, 17)]:
        lps = np.array(image.TransformIndexToPhysicalPoint((k, j, i)))
        r, a, s = volume_index_to_ras(np.array([i, j, k]), voxel)
        np.testing.assert_allclose(lps, [-r, -a, s], atol=1e-9)


def test_placement_matches_slicer_ijk_to_ras(tmp_path):
    """The file's IJK-to-LPS, converted to RAS, is exactly volume_ijk_to_ras."""
    write_frame_volume(tmp_path / "v.nrrd", np.zeros(SHAPE, np.float32), 0.8)
    image = sitk.ReadImage(str(tmp_path / "v.nrrd"))
    direction = np.array(image.GetDirection()).reshape(3, 3)
    ijk_to_lps = np.eye(4)
    ijk_to_lps[:3, :3] = direction * np.array(image.GetSpacing())
    ijk_to_lps[:3, 3] = image.GetOrigin()
    ijk_to_ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ ijk_to_lps
    np.testing.assert_allclose(ijk_to_ras, volume_ijk_to_ras(0.8), atol=1e-9)
    np.testing.assert_allclose(image.GetOrigin(), [0.4, 0.4, -0.4], atol=1e-9)


def test_bool_volume_written_as_uint8(tmp_path):
    mask = np.zeros(SHAPE, bool)
    mask[2:5, 3:9, 10:12] = True
    write_frame_volume(tmp_path / "m.nrrd", mask, 1.0)
    assert sitk.ReadImage(str(tmp_path / "m.nrrd")).GetPixelID() == sitk.sitkUInt8
    array, _ = read_frame_volume(tmp_path / "m.nrrd")
    assert array.dtype == np.uint8
    np.testing.assert_array_equal(array, mask.astype(np.uint8))
    assert array.sum() == 3 * 6 * 2


@pytest.mark.parametrize("shape", [(10, 12), (2, 3, 4, 5)])
def test_not_3d_is_rejected(tmp_path, shape):
    with pytest.raises(GeometryError, match="3D"):
        write_frame_volume(tmp_path / "v.nrrd", np.zeros(shape, np.float32), 1.0)
    assert not (tmp_path / "v.nrrd").exists()


@pytest.mark.parametrize("voxel", [0, -1, float("nan")])
def test_bad_voxel_size(tmp_path, voxel):
    with pytest.raises(SpacingError, match="voxel spacing"):
        write_frame_volume(tmp_path / "v.nrrd", np.zeros(SHAPE, np.float32), voxel)


def test_reading_a_volume_off_the_frame_grid(tmp_path):
    image = sitk.GetImageFromArray(np.zeros(SHAPE, np.float32))  # identity direction
    sitk.WriteImage(image, str(tmp_path / "ct.nrrd"))
    with pytest.raises(GeometryError, match="not on the image frame grid"):
        read_frame_volume(tmp_path / "ct.nrrd")


def test_reading_anisotropic_voxels(tmp_path):
    write_frame_volume(tmp_path / "v.nrrd", np.zeros(SHAPE, np.float32), 1.0)
    image = sitk.ReadImage(str(tmp_path / "v.nrrd"))
    image.SetSpacing((1.0, 1.0, 2.0))
    sitk.WriteImage(image, str(tmp_path / "aniso.nrrd"))
    with pytest.raises(GeometryError, match="isotropic"):
        read_frame_volume(tmp_path / "aniso.nrrd")


def test_placed_image_lands_on_its_plane(tmp_path):
    import SimpleITK as sitk

    from XrayRibLungReconLib.frame_volume import write_placed_image
    from XrayRibLungReconLib.geometry import ImageFrame

    frame = ImageFrame(0.5, (70, 90), (80, 100), lateral_offset_mm=4.0)
    pixels = np.random.default_rng(0).random((80, 100)).astype(np.float32)
    write_placed_image(tmp_path / "lateral.nrrd", pixels, frame.lateral_ijk_to_ras())
    image = sitk.ReadImage(str(tmp_path / "lateral.nrrd"))
    assert image.GetSize() == (100, 80, 1)
    for row, col in ((0, 0), (10, 20), (79, 99)):
        lps = np.array(image.TransformIndexToPhysicalPoint((col, row, 0)))
        ras = lps * np.array([-1, -1, 1])
        np.testing.assert_allclose(ras, frame.lateral_pixel_to_ras(row, col), atol=1e-6)
    assert np.array_equal(sitk.GetArrayFromImage(image)[0], pixels)
