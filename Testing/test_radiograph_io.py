"""Known-answer tests of XrayRibLungReconLib.radiograph: reading every input format into the convention.

All files are generated in ``tmp_path``. Arrays are deliberately not square and carry
random values, so that a transposition, a flip or a swapped spacing changes the answer.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import SimpleITK as sitk
from PIL import Image

from XrayRibLungReconLib.errors import InputImageError, SpacingError, XrayReconError
from XrayRibLungReconLib.radiograph import (
    LATERAL,
    PA,
    Radiograph,
    load_radiograph,
    normalize_view,
)

ROWS, COLS = 70, 90  # not square: a transposition changes the shape


def spacing_warnings_of(image):
    """The spacing warnings (random test images may also draw appearance warnings)."""
    return [w for w in image.warnings if "spacing" in w]


def random_image(seed=0, shape=(ROWS, COLS), high=4096, dtype=np.uint16):
    return np.random.default_rng(seed).integers(0, high, shape).astype(dtype)


def write_itk(path, array, spacing=None, direction=None):
    image = sitk.GetImageFromArray(array)
    if spacing is not None:
        image.SetSpacing(tuple(float(s) for s in spacing))
    if direction is not None:
        image.SetDirection(tuple(float(v) for v in np.asarray(direction).ravel()))
    sitk.WriteImage(image, str(path))
    return path


def write_dicom(path, arr, photometric="MONOCHROME2", orientation=None, imager_spacing=None, pixel_spacing=None):
    pytest.importorskip("pydicom")
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.1.1"
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID = meta.MediaStorageSOPClassUID
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = "DX"
    ds.Rows, ds.Columns = arr.shape
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = photometric
    ds.BitsAllocated = 16
    ds.BitsStored = 12
    ds.HighBit = 11
    ds.PixelRepresentation = 0
    if orientation:
        ds.PatientOrientation = list(orientation)
    if imager_spacing:
        ds.ImagerPixelSpacing = list(imager_spacing)
    if pixel_spacing:
        ds.PixelSpacing = list(pixel_spacing)
    ds.PixelData = arr.astype(np.uint16).tobytes()
    ds.save_as(str(path), enforce_file_format=True)
    return path


# --- raster formats -------------------------------------------------------------------

def test_png_8bit_values_shape_and_default_spacing_warning(tmp_path):
    array = random_image(1, high=256, dtype=np.uint8)
    Image.fromarray(array).save(tmp_path / "pa.png")
    image = load_radiograph(tmp_path / "pa.png", "PA")
    assert image.view == PA
    assert image.shape == (ROWS, COLS)
    assert image.pixels.dtype == np.float32
    np.testing.assert_array_equal(image.pixels, array.astype(np.float32))
    assert image.spacing_mm == (1.0, 1.0)
    spacing_warnings = spacing_warnings_of(image)
    assert len(spacing_warnings) == 1
    assert "1 mm" in spacing_warnings[0]
    assert image.size_mm == (70.0, 90.0)


def test_png_16bit_values_preserved(tmp_path):
    array = random_image(2, high=65536)
    array[3, 4] = 40000
    array[0, 0], array[0, 1] = 0, 65535
    Image.fromarray(array).save(tmp_path / "lat.png")
    image = load_radiograph(tmp_path / "lat.png", "lateral")
    assert image.view == LATERAL
    assert image.pixels[3, 4] == 40000.0
    assert image.pixels.max() == 65535.0 and image.pixels.min() == 0.0
    np.testing.assert_array_equal(image.pixels, array.astype(np.float32))


def test_rgb_png_converted_to_grey_with_luma_weights(tmp_path):
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (ROWS, COLS, 3)).astype(np.uint8)
    rgb[5, 6] = (200, 100, 50)
    Image.fromarray(rgb, "RGB").save(tmp_path / "colour.png")
    image = load_radiograph(tmp_path / "colour.png", "PA")
    assert image.shape == (ROWS, COLS)
    assert image.pixels[5, 6] == pytest.approx(0.299 * 200 + 0.587 * 100 + 0.114 * 50, abs=1e-3)  # 124.2
    expected = rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    np.testing.assert_allclose(image.pixels, expected, atol=1e-3)
    assert any("grey" in step for step in image.history)


def test_jpeg_grey_gradient(tmp_path):
    ramp = np.tile(np.linspace(0, 255, COLS), (ROWS, 1)).astype(np.uint8)
    Image.fromarray(ramp).save(tmp_path / "pa.jpg", quality=95)
    image = load_radiograph(tmp_path / "pa.jpg", "PA")
    assert image.shape == (ROWS, COLS)
    assert np.abs(image.pixels - ramp).max() <= 6  # lossy, but a smooth ramp survives closely
    assert image.pixels[:, -1].mean() > 240 and image.pixels[:, 0].mean() < 15


def test_tiff_16bit_values_preserved(tmp_path):
    array = random_image(4, high=65536)
    array[10, 20] = 40000
    Image.fromarray(array).save(tmp_path / "pa.tif")
    image = load_radiograph(tmp_path / "pa.tif", "PA")
    assert image.pixels[10, 20] == 40000.0
    np.testing.assert_array_equal(image.pixels, array.astype(np.float32))


# --- ITK formats ----------------------------------------------------------------------

def test_nrrd_2d_anisotropic_spacing_is_row_col(tmp_path):
    array = random_image(5).astype(np.float32)
    write_itk(tmp_path / "pa.nrrd", array, spacing=(0.3, 0.7))  # ITK (x = column, y = row)
    image = load_radiograph(tmp_path / "pa.nrrd", "PA")
    assert image.spacing_mm == pytest.approx((0.7, 0.3))  # (row, col)
    assert spacing_warnings_of(image) == []
    np.testing.assert_array_equal(image.pixels, array)
    assert image.size_mm == pytest.approx((ROWS * 0.7, COLS * 0.3))


@pytest.mark.parametrize("suffix", [".mha", ".nii.gz"])
def test_3d_volume_with_one_slice_uses_in_plane_spacing(tmp_path, suffix):
    array = random_image(6).astype(np.float32)[None]  # (z=1, y=rows, x=cols)
    path = write_itk(tmp_path / f"pa{suffix}", array, spacing=(0.3, 0.4, 5.0))
    image = load_radiograph(path, "PA")
    assert image.shape == (ROWS, COLS)
    assert image.spacing_mm == pytest.approx((0.4, 0.3))
    np.testing.assert_array_equal(image.pixels, array[0])


def test_3d_one_slice_coronal_with_z_toward_head_is_flipped_to_feet(tmp_path):
    # size (x=COLS, y=1, z=ROWS), identity direction: the rows run along +z = toward the head
    array = random_image(7).astype(np.float32)[:, None, :]  # array (z, y, x)
    path = write_itk(tmp_path / "pa.mha", array, spacing=(0.3, 9.0, 0.6))
    image = load_radiograph(path, "PA")
    assert image.shape == (ROWS, COLS)
    assert image.spacing_mm == pytest.approx((0.6, 0.3))
    np.testing.assert_array_equal(image.pixels, array[::-1, 0, :])
    assert any("rows flipped" in step for step in image.history)


def test_3d_one_slice_placed_like_slicer_scene_loads_unchanged(tmp_path):
    """One-slice volumes oriented as the project places them in Slicer (geometry.md) need no flips."""
    pa = random_image(8).astype(np.float32)[None]
    lat = random_image(9).astype(np.float32)[None]
    # LPS direction columns (I, J, K): PA I -> L, J -> F, K -> P; lateral I -> P, J -> F, K -> R
    pa_dir = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], float)
    lat_dir = np.array([[0, 0, -1], [1, 0, 0], [0, -1, 0]], float)
    write_itk(tmp_path / "pa.nrrd", pa, spacing=(0.5, 0.5, 0.5), direction=pa_dir)
    write_itk(tmp_path / "lat.nrrd", lat, spacing=(0.5, 0.5, 0.5), direction=lat_dir)
    pa_image = load_radiograph(tmp_path / "pa.nrrd", "PA")
    lat_image = load_radiograph(tmp_path / "lat.nrrd", "lateral")
    np.testing.assert_array_equal(pa_image.pixels, pa[0])
    np.testing.assert_array_equal(lat_image.pixels, lat[0])
    with pytest.raises(InputImageError, match="lateral"):
        load_radiograph(tmp_path / "lat.nrrd", "PA")


def test_3d_one_slice_axial_default_direction_loads_as_lateral(tmp_path):
    array = random_image(10).astype(np.float32)[None]
    path = write_itk(tmp_path / "lat.mha", array, spacing=(0.3, 0.4, 1.0))
    image = load_radiograph(path, "lateral")
    assert image.spacing_mm == pytest.approx((0.4, 0.3))
    np.testing.assert_array_equal(image.pixels, array[0])


# --- DICOM ----------------------------------------------------------------------------

def test_dicom_spacing_from_imager_pixel_spacing(tmp_path):
    array = random_image(11)
    path = write_dicom(tmp_path / "pa.dcm", array, imager_spacing=(0.15, 0.2))
    image = load_radiograph(path, "PA")
    assert image.spacing_mm == pytest.approx((0.15, 0.2))
    assert spacing_warnings_of(image) == []
    np.testing.assert_array_equal(image.pixels, array.astype(np.float32))


def test_dicom_pixel_spacing_preferred_over_imager_pixel_spacing(tmp_path):
    path = write_dicom(tmp_path / "pa.dcm", random_image(12), imager_spacing=(0.15, 0.2), pixel_spacing=(0.14, 0.18))
    image = load_radiograph(path, "PA")
    assert image.spacing_mm == pytest.approx((0.14, 0.18))


def test_dicom_without_spacing_warns_and_uses_1mm(tmp_path):
    path = write_dicom(tmp_path / "pa.dcm", random_image(13))
    image = load_radiograph(path, "PA")
    assert image.spacing_mm == (1.0, 1.0)
    assert any("1 mm" in w for w in image.warnings)


def test_dicom_zero_pixel_spacing_is_refused_unless_given(tmp_path):
    """A real CR (Clunie's RG1 chest) stores PixelSpacing 0\\0: the error says to give --spacing, which then wins."""
    path = write_dicom(tmp_path / "pa.dcm", random_image(15), pixel_spacing=(0.0, 0.0))
    with pytest.raises(SpacingError, match=r"PA pixel spacing in .*pa.dcm is 0 mm .*--spacing"):
        load_radiograph(path, "PA")
    assert load_radiograph(path, "PA", spacing_mm=0.2).spacing_mm == (0.2, 0.2)


def test_dicom_detected_without_extension(tmp_path):
    array = random_image(14)
    path = write_dicom(tmp_path / "IM0001", array, imager_spacing=(0.2, 0.2))
    image = load_radiograph(path, "PA")
    np.testing.assert_array_equal(image.pixels, array.astype(np.float32))


def test_dicom_orientation_l_f_on_pa_is_unchanged(tmp_path):
    array = random_image(15)
    image = load_radiograph(write_dicom(tmp_path / "pa.dcm", array, orientation=("L", "F")), "PA")
    np.testing.assert_array_equal(image.pixels, array.astype(np.float32))
    assert not any("flipped" in h or "transposed" in h for h in image.history)


def test_dicom_orientation_r_f_on_pa_flips_columns(tmp_path):
    array = random_image(16)
    array[5, 2] = 4095  # a marker near the left edge of the stored image
    image = load_radiograph(write_dicom(tmp_path / "pa.dcm", array, orientation=("R", "F")), "PA")
    np.testing.assert_array_equal(image.pixels, array[:, ::-1].astype(np.float32))
    assert image.pixels[5, COLS - 1 - 2] == 4095
    assert any("columns flipped" in step for step in image.history)


def test_dicom_orientation_l_h_on_pa_flips_rows(tmp_path):
    array = random_image(17)
    image = load_radiograph(write_dicom(tmp_path / "pa.dcm", array, orientation=("L", "H")), "PA")
    np.testing.assert_array_equal(image.pixels, array[::-1, :].astype(np.float32))
    assert image.pixels[ROWS - 1, 0] == array[0, 0]


def test_dicom_orientation_a_f_on_lateral_flips_columns(tmp_path):
    array = random_image(18)
    image = load_radiograph(write_dicom(tmp_path / "lat.dcm", array, orientation=("A", "F")), "lateral")
    np.testing.assert_array_equal(image.pixels, array[:, ::-1].astype(np.float32))


def test_dicom_orientation_p_f_on_lateral_is_unchanged(tmp_path):
    array = random_image(19)
    image = load_radiograph(write_dicom(tmp_path / "lat.dcm", array, orientation=("P", "F")), "lateral")
    np.testing.assert_array_equal(image.pixels, array.astype(np.float32))


def test_dicom_orientation_f_l_transposes_pixels_and_spacing(tmp_path):
    array = random_image(20)  # 70 x 90 stored, rows toward L, columns toward F
    path = write_dicom(tmp_path / "pa.dcm", array, orientation=("F", "L"), pixel_spacing=(0.2, 0.3))
    image = load_radiograph(path, "PA")
    assert image.shape == (COLS, ROWS)
    np.testing.assert_array_equal(image.pixels, array.T.astype(np.float32))
    assert image.spacing_mm == pytest.approx((0.3, 0.2))
    assert image.pixels[12, 34] == array[34, 12]


def test_dicom_lateral_orientation_given_as_pa_is_rejected(tmp_path):
    path = write_dicom(tmp_path / "lat.dcm", random_image(21), orientation=("P", "F"))
    with pytest.raises(InputImageError) as info:
        load_radiograph(path, "PA")
    assert "lateral" in str(info.value) and "P\\F" in str(info.value)


def test_dicom_pa_orientation_given_as_lateral_is_rejected(tmp_path):
    path = write_dicom(tmp_path / "pa.dcm", random_image(22), orientation=("L", "F"))
    with pytest.raises(InputImageError, match="PA"):
        load_radiograph(path, "lateral")


def test_dicom_monochrome1_comes_out_bone_bright(tmp_path):
    array = np.zeros((ROWS, COLS), np.uint16)  # stored 0: background (bright = low attenuation in MONOCHROME1)
    array[20:40, 10:30] = 1000  # soft tissue
    array[30:35, 50:80] = 3000  # the brightest stored structure: low attenuation (lung/air)
    path = write_dicom(tmp_path / "pa.dcm", array, photometric="MONOCHROME1", imager_spacing=(0.2, 0.2))
    pixels = load_radiograph(path, "PA").pixels
    background, soft, air = pixels[0, 0], pixels[25, 15], pixels[32, 60]
    assert background == pixels.max()
    assert air == pixels.min()
    assert air < soft < background
    # a decreasing affine map of the stored values (GDCM inverts: out = c - stored)
    np.testing.assert_allclose(pixels + array, background, atol=1e-3)


def test_dicom_monochrome2_is_not_inverted(tmp_path):
    array = np.zeros((ROWS, COLS), np.uint16)
    array[30:35, 50:80] = 3000
    pixels = load_radiograph(write_dicom(tmp_path / "pa.dcm", array), "PA").pixels
    assert pixels[32, 60] == 3000 and pixels[0, 0] == 0


# --- bad input --------------------------------------------------------------------------

def test_missing_file(tmp_path):
    with pytest.raises(InputImageError, match="not found"):
        load_radiograph(tmp_path / "nothere.png", "PA")


def test_folder_is_rejected(tmp_path):
    with pytest.raises(InputImageError, match="folder"):
        load_radiograph(tmp_path, "PA")


def test_text_file_named_png(tmp_path):
    (tmp_path / "notes.png").write_text("this is not an image\n")
    with pytest.raises(InputImageError, match="cannot read"):
        load_radiograph(tmp_path / "notes.png", "PA")


def test_unknown_extension_with_random_bytes(tmp_path):
    (tmp_path / "blob.xyz").write_bytes(np.random.default_rng(23).integers(0, 256, 4096).astype(np.uint8).tobytes())
    with pytest.raises(InputImageError) as info:
        load_radiograph(tmp_path / "blob.xyz", "PA")
    assert "cannot read" in str(info.value) and "unknown file type" in str(info.value)


def test_corrupt_nrrd(tmp_path):
    (tmp_path / "bad.nrrd").write_text("NRRD0004\ntype: banana\n\n")
    with pytest.raises(InputImageError, match="cannot read"):
        load_radiograph(tmp_path / "bad.nrrd", "PA")


def test_3d_volume_with_many_slices(tmp_path):
    path = write_itk(tmp_path / "ct.nrrd", np.random.default_rng(24).random((5, ROWS, COLS)).astype(np.float32))
    with pytest.raises(InputImageError, match="slices"):
        load_radiograph(path, "PA")


def test_image_smaller_than_64_px(tmp_path):
    Image.fromarray(random_image(25, shape=(50, 100), high=256, dtype=np.uint8)).save(tmp_path / "small.png")
    with pytest.raises(InputImageError, match="64"):
        load_radiograph(tmp_path / "small.png", "PA")


def test_64_px_is_enough(tmp_path):
    Image.fromarray(random_image(26, shape=(64, 64), high=256, dtype=np.uint8)).save(tmp_path / "ok.png")
    assert load_radiograph(tmp_path / "ok.png", "PA").shape == (64, 64)


def test_constant_image(tmp_path):
    Image.fromarray(np.full((ROWS, COLS), 77, np.uint8)).save(tmp_path / "flat.png")
    with pytest.raises(InputImageError, match="constant"):
        load_radiograph(tmp_path / "flat.png", "PA")


def test_nan_pixels_in_nrrd(tmp_path):
    array = np.random.default_rng(27).random((ROWS, COLS)).astype(np.float32)
    array[3:5, 7] = np.nan
    write_itk(tmp_path / "nan.nrrd", array, spacing=(0.5, 0.5))
    with pytest.raises(InputImageError) as info:
        load_radiograph(tmp_path / "nan.nrrd", "PA")
    assert "NaN" in str(info.value) and "2 pixels" in str(info.value)


@pytest.mark.parametrize("bad", [0, -1, math.nan, math.inf, (0.5, 0.0)])
def test_bad_spacing_override(tmp_path, bad):
    Image.fromarray(random_image(28, high=256, dtype=np.uint8)).save(tmp_path / "pa.png")
    with pytest.raises(SpacingError) as info:
        load_radiograph(tmp_path / "pa.png", "PA", spacing_mm=bad)
    assert "spacing" in str(info.value)


def test_nrrd_with_zero_spacing_in_the_file(tmp_path):
    """SimpleITK refuses to write a zero spacing, so the NRRD header is written by hand."""
    data = np.random.default_rng(29).random((ROWS, COLS)).astype("<f4")
    header = (f"NRRD0004\ntype: float\ndimension: 2\nsizes: {COLS} {ROWS}\nspacings: 0 0.5\n"
              "encoding: raw\nendian: little\n\n")
    (tmp_path / "zero.nrrd").write_bytes(header.encode() + data.tobytes())
    with pytest.raises(XrayReconError, match="spacing"):
        load_radiograph(tmp_path / "zero.nrrd", "PA")


def test_spacing_override_wins_over_file(tmp_path):
    write_itk(tmp_path / "pa.nrrd", random_image(30).astype(np.float32), spacing=(0.3, 0.7))
    assert load_radiograph(tmp_path / "pa.nrrd", "PA", spacing_mm=0.25).spacing_mm == (0.25, 0.25)
    assert load_radiograph(tmp_path / "pa.nrrd", "PA", spacing_mm=(0.2, 0.4)).spacing_mm == (0.2, 0.4)


def test_png_spacing_given_no_warning(tmp_path):
    Image.fromarray(random_image(31, high=256, dtype=np.uint8)).save(tmp_path / "pa.png")
    image = load_radiograph(tmp_path / "pa.png", "PA", spacing_mm=0.4)
    assert image.spacing_mm == (0.4, 0.4) and spacing_warnings_of(image) == []


def test_invert_swaps_max_and_min(tmp_path):
    array = random_image(32, high=256, dtype=np.uint8)
    array[0, 0], array[1, 1] = 5, 250
    array = np.clip(array, 5, 250)
    Image.fromarray(array).save(tmp_path / "pa.png")
    image = load_radiograph(tmp_path / "pa.png", "PA", invert=True)
    assert image.pixels[0, 0] == 250 and image.pixels[1, 1] == 5
    np.testing.assert_array_equal(image.pixels, 255.0 - array)
    assert any("inverted" in step for step in image.history)


def test_flip_columns_mirrors(tmp_path):
    array = random_image(33, high=256, dtype=np.uint8)
    Image.fromarray(array).save(tmp_path / "lat.png")
    image = load_radiograph(tmp_path / "lat.png", "lateral", flip_columns=True)
    np.testing.assert_array_equal(image.pixels, array[:, ::-1].astype(np.float32))
    assert image.pixels[4, 0] == array[4, COLS - 1]


# --- Radiograph and views -------------------------------------------------------------------

def test_resampled_to_half_the_spacing_doubles_the_size():
    pixels = np.random.default_rng(34).random((ROWS, COLS)).astype(np.float32)
    image = Radiograph(pixels, 1.0, "PA", "array")
    finer = image.resampled(0.5)
    assert finer.shape == (2 * ROWS, 2 * COLS)
    assert finer.spacing_mm == (0.5, 0.5)
    assert finer.size_mm == image.size_mm
    assert image.shape == (ROWS, COLS)  # the original is untouched
    assert any("resampled" in step for step in finer.history) and not image.history


def test_resampled_anisotropic_to_isotropic():
    pixels = np.random.default_rng(35).random((160, 80)).astype(np.float32)
    image = Radiograph(pixels, (0.4, 0.8), "lateral")
    coarse = image.resampled(0.8)
    assert coarse.shape == (80, 80)
    assert coarse.size_mm == pytest.approx(image.size_mm)


@pytest.mark.parametrize("spelling, view", [("pa", PA), ("AP", PA), ("PA", PA), (" Frontal ", PA),
                                            ("lat", LATERAL), ("Lateral", LATERAL), ("LATERAL", LATERAL)])
def test_normalize_view_spellings(spelling, view):
    assert normalize_view(spelling) == view


def test_normalize_view_rejects_unknown():
    with pytest.raises(InputImageError, match="foo"):
        normalize_view("foo")


def test_load_with_unknown_view(tmp_path):
    Image.fromarray(random_image(36, high=256, dtype=np.uint8)).save(tmp_path / "pa.png")
    with pytest.raises(InputImageError, match="unknown view"):
        load_radiograph(tmp_path / "pa.png", "oblique")


def test_spacing_from_height_leaves_out_a_letterbox_only():
    """Bands above and below only are an export's letterbox (not the chest's height); a frame all round is a border
    drawn over the image or a collimator's edge (the detector's height stays)."""
    from XrayRibLungReconLib.radiograph import CHEST_IMAGE_HEIGHT_MM, spacing_from_height

    image = np.random.default_rng(5).uniform(10, 200, (300, 250))
    assert spacing_from_height(image) == pytest.approx(CHEST_IMAGE_HEIGHT_MM / 300)
    letterbox = np.pad(image, ((40, 60), (0, 0)))
    assert spacing_from_height(letterbox) == pytest.approx(CHEST_IMAGE_HEIGHT_MM / 300)
    framed = np.pad(image, 20)
    assert spacing_from_height(framed) == pytest.approx(CHEST_IMAGE_HEIGHT_MM / 340)
