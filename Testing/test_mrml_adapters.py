"""MRML layer on real slicer-core nodes: volume adapters, placement in the image frame,
the logic's first stage and a .mrb round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("slicer", reason="slicer-core is not installed (pip install -e '.[test]')")

import SimpleITK as sitk  # noqa: E402
import slicer  # noqa: E402
import vtk  # noqa: E402
from PIL import Image  # noqa: E402

from XrayRibLungReconLib import (  # noqa: E402
    ImageFrame,
    InputImageError,
    SpacingError,
    XrayReconError,
    mrml,
)
from XrayRibLungReconLib.geometry import volume_index_to_ras  # noqa: E402
from XrayRibLungReconLib.logic import FRAME_ATTRIBUTE, VIEW_ATTRIBUTE, XrayRibLungReconLogic  # noqa: E402


def ijk_to_ras(node) -> np.ndarray:
    matrix = vtk.vtkMatrix4x4()
    node.GetIJKToRASMatrix(matrix)
    return np.array([[matrix.GetElement(r, c) for c in range(4)] for r in range(4)])


def ijk_point_to_ras(node, ijk) -> np.ndarray:
    return (ijk_to_ras(node) @ np.array([*ijk, 1.0]))[:3]


def chest_like(rows, cols, seed=0) -> np.ndarray:
    """Random float32 image with some structure (never constant)."""
    rng = np.random.default_rng(seed)
    image = rng.random((rows, cols)).astype(np.float32)
    image[:, : cols // 3] += 2.0
    return image


def write_nrrd(path, pixels, spacing_row_col_mm):
    image = sitk.GetImageFromArray(np.asarray(pixels, np.float32))
    image.SetSpacing((float(spacing_row_col_mm[1]), float(spacing_row_col_mm[0])))  # ITK: (columns, rows)
    sitk.WriteImage(image, str(path))
    return path


# --- radiograph <-> volume node -------------------------------------------------------------


def test_pa_array_round_trip_and_placement(mrml_scene):
    frame = ImageFrame(spacing_mm=0.7, pa_shape=(100, 120), lateral_shape=(100, 90))
    pixels = chest_like(100, 120)
    node = mrml.radiographToVolumeNode(pixels, frame.pa_ijk_to_ras(), mrml_scene, "PA")

    assert node.IsA("vtkMRMLScalarVolumeNode") and node.GetScene() is mrml_scene
    assert node.GetImageData().GetDimensions() == (120, 100, 1)  # I = columns, J = rows, K = 1
    array, matrix = mrml.volumeNodeToArray(node)
    assert array.shape == (1, 100, 120) and array.dtype == np.float32
    np.testing.assert_array_equal(array[0], pixels)
    np.testing.assert_allclose(matrix, frame.pa_ijk_to_ras(), atol=1e-12)
    np.testing.assert_allclose(node.GetSpacing(), (0.7, 0.7, 0.7))

    # The centre of PA pixel (row i, column j) is IJK (j, i, 0): it must land on the frame's RAS point.
    for i, j in [(0, 0), (10, 20), (99, 119), (57, 3)]:
        np.testing.assert_allclose(ijk_point_to_ras(node, (j, i, 0)), frame.pa_pixel_to_ras(i, j), atol=1e-9)
    # ... which is in the coronal plane through the middle of the lateral image's depth.
    assert ijk_point_to_ras(node, (5, 5, 0))[1] == pytest.approx(-0.5 * 90 * 0.7)
    # Rows go toward the feet (-S), columns toward the patient's left (-R).
    step_row = ijk_point_to_ras(node, (0, 1, 0)) - ijk_point_to_ras(node, (0, 0, 0))
    step_col = ijk_point_to_ras(node, (1, 0, 0)) - ijk_point_to_ras(node, (0, 0, 0))
    np.testing.assert_allclose(step_row, [0, 0, -0.7], atol=1e-12)
    np.testing.assert_allclose(step_col, [-0.7, 0, 0], atol=1e-12)

    back = mrml.radiographFromVolumeNode(node, "PA")
    assert back.view == "PA" and back.spacing_mm == (0.7, 0.7)
    np.testing.assert_array_equal(back.pixels, pixels)

    display = node.GetDisplayNode()
    assert display is not None and display.GetColorNodeID() == "vtkMRMLColorTableNodeGrey"
    low, high = np.percentile(pixels, (0.5, 99.5))
    assert display.GetWindow() == pytest.approx(high - low, rel=1e-6)
    assert display.GetLevel() == pytest.approx((high + low) / 2, rel=1e-6)


def test_lateral_placement_with_offset(mrml_scene):
    frame = ImageFrame(spacing_mm=0.5, pa_shape=(80, 110), lateral_shape=(90, 70), lateral_offset_mm=12.5)
    pixels = chest_like(90, 70, seed=1)
    node = mrml.radiographToVolumeNode(pixels, frame.lateral_ijk_to_ras(), mrml_scene, "Lateral")

    np.testing.assert_allclose(ijk_to_ras(node), frame.lateral_ijk_to_ras(), atol=1e-12)
    for i, k in [(0, 0), (45, 30), (89, 69)]:
        np.testing.assert_allclose(ijk_point_to_ras(node, (k, i, 0)), frame.lateral_pixel_to_ras(i, k), atol=1e-9)
    corner = ijk_point_to_ras(node, (0, 0, 0))
    # sagittal plane through the middle of the PA width; first row 12.5 mm higher than the PA's
    np.testing.assert_allclose(corner, [-0.5 * 110 * 0.5, -0.25, -0.25 + 12.5], atol=1e-12)
    step_col = ijk_point_to_ras(node, (1, 0, 0)) - corner
    np.testing.assert_allclose(step_col, [0, -0.5, 0], atol=1e-12)  # columns toward the back

    back = mrml.radiographFromVolumeNode(node, "lat")
    assert back.view == "lateral"
    np.testing.assert_array_equal(back.pixels, pixels)


def test_existing_node_is_refilled(mrml_scene):
    frame = ImageFrame(spacing_mm=1.0, pa_shape=(70, 80), lateral_shape=(70, 75))
    node = mrml.radiographToVolumeNode(chest_like(70, 80), frame.pa_ijk_to_ras(), mrml_scene, "first")
    count = mrml_scene.GetNumberOfNodesByClass("vtkMRMLScalarVolumeNode")
    new_pixels = chest_like(72, 66, seed=5)
    same = mrml.radiographToVolumeNode(new_pixels, np.diag([2.0, 2.0, 2.0, 1.0]), mrml_scene, "ignored", node=node)
    assert same is node and node.GetName() == "first"
    assert mrml_scene.GetNumberOfNodesByClass("vtkMRMLScalarVolumeNode") == count
    np.testing.assert_array_equal(mrml.volumeNodeToArray(node)[0][0], new_pixels)
    np.testing.assert_allclose(node.GetSpacing(), (2.0, 2.0, 2.0))


def test_radiograph_from_three_slice_node_names_the_slices(mrml_scene):
    node = slicer.util.addVolumeFromArray(np.random.default_rng(0).random((3, 70, 80)).astype(np.float32),
                                          name="CTish")
    with pytest.raises(ValueError, match="3 slices"):
        mrml.radiographFromVolumeNode(node, "PA")
    with pytest.raises(InputImageError, match="CTish"):
        mrml.radiographFromVolumeNode(node, "PA")


def test_radiograph_from_node_without_image_data(mrml_scene):
    node = mrml_scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "Empty")
    with pytest.raises(InputImageError, match="no image data"):
        mrml.radiographFromVolumeNode(node, "lateral")
    with pytest.raises(InputImageError, match="no image data"):
        mrml.volumeNodeToArray(node)


def test_radiograph_from_node_uses_node_spacing(mrml_scene):
    node = slicer.util.addVolumeFromArray(chest_like(70, 90)[np.newaxis], np.diag([0.3, 0.45, 1.0, 1.0]))
    radiograph = mrml.radiographFromVolumeNode(node, "PA")
    assert radiograph.spacing_mm == pytest.approx((0.45, 0.3))  # (row = J, column = I)
    assert radiograph.shape == (70, 90)


# --- frame volumes ------------------------------------------------------------------------------


def test_frame_volume_corner_voxels_land_on_frame_points(mrml_scene):
    volume = np.arange(4 * 5 * 6, dtype=np.int64).reshape(4, 5, 6)  # int64: must be cast for Slicer
    node = mrml.frameVolumeToNode(volume, 2.0, mrml_scene, "frame")

    assert node.GetImageData().GetDimensions() == (6, 5, 4)  # I = k, J = j, K = i
    assert node.GetImageData().GetScalarType() != vtk.VTK_LONG_LONG
    array, _ = mrml.volumeNodeToArray(node)
    np.testing.assert_array_equal(array, volume)  # [K, J, I] == [i, j, k]
    # Voxel (i, j, k) is at IJK (k, j, i); its centre must be at (-(j+.5)v, -(k+.5)v, -(i+.5)v).
    np.testing.assert_allclose(ijk_point_to_ras(node, (0, 0, 0)), [-1.0, -1.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(ijk_point_to_ras(node, (5, 4, 3)), [-9.0, -11.0, -7.0], atol=1e-12)
    for i, j, k in [(0, 0, 0), (3, 4, 5), (2, 0, 5), (1, 3, 0)]:
        np.testing.assert_allclose(ijk_point_to_ras(node, (k, j, i)), volume_index_to_ras((i, j, k), 2.0),
                                   atol=1e-12)
        assert array[i, j, k] == volume[i, j, k]


def test_frame_volume_labelmap(mrml_scene):
    labels = np.zeros((6, 7, 8), dtype=bool)
    labels[2:4, 1:5, 3:6] = True
    node = mrml.frameVolumeToNode(labels, 1.5, mrml_scene, "lungs", labelmap=True)
    assert node.IsA("vtkMRMLLabelMapVolumeNode")
    array, matrix = mrml.volumeNodeToArray(node)
    assert array.dtype == np.uint8 and int(array.sum()) == 2 * 4 * 3
    np.testing.assert_allclose(matrix[:3, 3], [-0.75, -0.75, -0.75])
    with pytest.raises(InputImageError, match="whole-number"):
        mrml.frameVolumeToNode(np.full((3, 3, 3), 0.5), 1.0, mrml_scene, "bad", labelmap=True)
    with pytest.raises(SpacingError):
        mrml.frameVolumeToNode(labels, float("nan"), mrml_scene, "nan spacing")


# --- the logic: loading and placing the pair ---------------------------------------------------


def test_load_radiograph_pair_from_nrrd_files(mrml_scene, tmp_path):
    pa_path = write_nrrd(tmp_path / "chest-pa.nrrd", chest_like(96, 80, 2), (0.45, 0.4))
    lateral_path = write_nrrd(tmp_path / "chest-lat.nrrd", chest_like(90, 70, 3), (0.5, 0.5))
    logic = XrayRibLungReconLogic()
    progress = []
    logic.progressCallback = lambda fraction, message: progress.append((fraction, message))

    pa_node, lateral_node, frame = logic.loadRadiographPair(pa_path, lateral_path, lateralOffsetMm=4.0)

    # common spacing = the coarser of the finest spacings: max(min(0.45, 0.4), 0.5) = 0.5 mm
    assert frame.spacing_mm == pytest.approx(0.5)
    assert frame.pa_shape == (86, 64)  # round(96 * 0.45 / 0.5), 80 * 0.4 / 0.5
    assert frame.lateral_shape == (90, 70)
    assert frame.lateral_offset_mm == 4.0
    for node, expected_dims in ((pa_node, (64, 86, 1)), (lateral_node, (70, 90, 1))):
        np.testing.assert_allclose(node.GetSpacing(), (0.5, 0.5, 0.5))
        assert node.GetImageData().GetDimensions() == expected_dims
        assert ImageFrame.from_dict(json.loads(node.GetAttribute(FRAME_ATTRIBUTE))) == frame
    assert pa_node.GetName() == "chest-pa" and lateral_node.GetName() == "chest-lat"
    assert pa_node.GetAttribute(VIEW_ATTRIBUTE) == "PA" and lateral_node.GetAttribute(VIEW_ATTRIBUTE) == "lateral"
    np.testing.assert_allclose(ijk_to_ras(pa_node), frame.pa_ijk_to_ras(), atol=1e-12)
    np.testing.assert_allclose(ijk_to_ras(lateral_node), frame.lateral_ijk_to_ras(), atol=1e-12)
    assert ijk_to_ras(lateral_node)[2, 3] == pytest.approx(-0.25 + 4.0)
    # the lateral was not resampled: its pixels are the file's
    np.testing.assert_allclose(mrml.volumeNodeToArray(lateral_node)[0][0], chest_like(90, 70, 3))
    assert [f for f, _ in progress][0] == 0.0 and progress[-1][0] == 1.0
    assert XrayRibLungReconLogic.imageFrameFromNode(pa_node) == frame


def test_load_radiograph_pair_png_needs_spacing(mrml_scene, tmp_path):
    pa_png = tmp_path / "pa.png"
    Image.fromarray((chest_like(80, 100, 4) * 80).astype(np.uint8)).save(pa_png)
    lateral_path = write_nrrd(tmp_path / "lateral.nrrd", chest_like(100, 90, 5), (0.5, 0.5))
    logic = XrayRibLungReconLogic()
    messages = []
    logic.logCallback = messages.append

    pa_node, _, frame = logic.loadRadiographPair(pa_png, lateral_path, paSpacingMm=0.6)
    assert frame.spacing_mm == pytest.approx(0.6)
    np.testing.assert_allclose(pa_node.GetSpacing(), (0.6, 0.6, 0.6))
    assert frame.lateral_shape == (83, 75)  # round(100 * 0.5 / 0.6), 90 * 0.5 / 0.6
    assert not any("no pixel spacing" in m for m in messages)

    # Without a spacing the PNG gets 1 mm, and the user is told.
    messages.clear()
    _, _, frame = logic.loadRadiographPair(pa_png, lateral_path, commonSpacingMm=0.7)
    assert frame.spacing_mm == pytest.approx(0.7)
    assert frame.pa_shape == (114, 143)  # round(80 x 1.0 / 0.7), round(100 x 1.0 / 0.7)
    assert frame.lateral_shape == (71, 64)  # round(100 x 0.5 / 0.7), round(90 x 0.5 / 0.7)
    assert any("no pixel spacing" in m for m in messages)


def test_load_radiograph_pair_bad_input(mrml_scene, tmp_path):
    logic = XrayRibLungReconLogic()
    lateral_path = write_nrrd(tmp_path / "lateral.nrrd", chest_like(80, 75), (0.5, 0.5))
    with pytest.raises(ValueError, match="single view"):
        logic.loadRadiographPair(None, lateral_path)
    with pytest.raises(InputImageError, match="same file"):
        logic.loadRadiographPair(lateral_path, lateral_path)
    with pytest.raises(InputImageError, match="not found"):
        logic.loadRadiographPair(tmp_path / "missing.nrrd", lateral_path)
    with pytest.raises(SpacingError, match="common spacing"):
        logic.loadRadiographPair(write_nrrd(tmp_path / "pa.nrrd", chest_like(80, 75), (0.5, 0.5)), lateral_path,
                                 commonSpacingMm=-1.0)
    # 70 px at 0.4 mm become 56 px at 0.5 mm: too small, and the message says it happened on resampling
    small_path = write_nrrd(tmp_path / "small.nrrd", chest_like(70, 70), (0.4, 0.4))
    with pytest.raises(InputImageError, match=r"resampled to the common spacing of 0.5 mm.*56 x 56 px"):
        logic.loadRadiographPair(small_path, lateral_path)
    assert mrml_scene.GetNumberOfNodesByClass("vtkMRMLScalarVolumeNode") == 0


def test_place_volume_node_pair(mrml_scene):
    pa_pixels = chest_like(96, 80, 6)
    lateral_pixels = chest_like(110, 90, 7)
    pa_node = slicer.util.addVolumeFromArray(pa_pixels[np.newaxis], np.diag([0.5, 0.5, 0.5, 1.0]), name="PA")
    lateral_node = slicer.util.addVolumeFromArray(lateral_pixels[np.newaxis], np.diag([-0.4, -0.4, 0.4, 1.0]),
                                                  name="Lateral")
    logic = XrayRibLungReconLogic()

    lateral_before = mrml.volumeNodeToArray(lateral_node)[0][0].copy()
    placed_pa, placed_lateral, frame = logic.placeVolumeNodePair(pa_node, lateral_node, lateralOffsetMm=-6.0)

    # the PA is already at the common spacing: placed in its own node; the lateral must be
    # resampled: the user's node is left untouched and the copy goes to a new node
    assert placed_pa is pa_node and placed_lateral is not lateral_node
    assert placed_lateral.GetName() == "Lateral (image frame)"
    np.testing.assert_array_equal(mrml.volumeNodeToArray(lateral_node)[0][0], lateral_before)
    np.testing.assert_allclose(lateral_node.GetSpacing(), (0.4, 0.4, 0.4))
    assert frame == ImageFrame(0.5, (96, 80), (88, 72), -6.0)  # 110 x 0.4 / 0.5, 90 x 0.4 / 0.5
    np.testing.assert_allclose(ijk_to_ras(pa_node), frame.pa_ijk_to_ras(), atol=1e-12)
    np.testing.assert_allclose(ijk_to_ras(placed_lateral), frame.lateral_ijk_to_ras(), atol=1e-12)
    np.testing.assert_array_equal(mrml.volumeNodeToArray(pa_node)[0][0], pa_pixels)  # already at 0.5 mm
    resampled = mrml.volumeNodeToArray(placed_lateral)[0][0]
    assert resampled.shape == (88, 72)
    assert resampled.mean() == pytest.approx(lateral_pixels.mean(), abs=0.02)
    assert mrml_scene.GetNumberOfNodesByClass("vtkMRMLScalarVolumeNode") == 3

    # Placing the placed pair again is idempotent and in place; flipLateral mirrors the columns.
    before = mrml.volumeNodeToArray(placed_lateral)[0][0]
    _, again_lateral, again = logic.placeVolumeNodePair(pa_node, placed_lateral, lateralOffsetMm=-6.0,
                                                        flipLateral=True)
    assert again == frame and again_lateral is placed_lateral
    np.testing.assert_array_equal(mrml.volumeNodeToArray(placed_lateral)[0][0], before[:, ::-1])


def test_place_volume_node_pair_rejects_bad_pairs(mrml_scene):
    pa_node = slicer.util.addVolumeFromArray(chest_like(80, 80)[np.newaxis], name="OnlyPA")
    ct_node = slicer.util.addVolumeFromArray(np.random.default_rng(1).random((5, 80, 80)).astype(np.float32),
                                             name="CT")
    logic = XrayRibLungReconLogic()
    with pytest.raises(ValueError, match="single view"):
        logic.placeVolumeNodePair(pa_node, None)
    with pytest.raises(XrayReconError, match="same volume 'OnlyPA'"):
        logic.placeVolumeNodePair(pa_node, pa_node)
    with pytest.raises(ValueError, match="5 slices"):
        logic.placeVolumeNodePair(pa_node, ct_node)
    np.testing.assert_allclose(pa_node.GetSpacing(), (1.0, 1.0, 1.0))  # untouched
    assert pa_node.GetAttribute(FRAME_ATTRIBUTE) is None


def test_validate_inputs_messages(mrml_scene):
    pa_node = slicer.util.addVolumeFromArray(chest_like(80, 80)[np.newaxis], name="PA")
    lateral_node = slicer.util.addVolumeFromArray(chest_like(80, 70)[np.newaxis], name="Lat")
    empty = mrml_scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "Empty")
    validate = XrayRibLungReconLogic.validateInputs

    assert validate(pa_node, lateral_node) == (True, "")
    ok, message = validate(None, None)
    assert not ok and "PA" in message and "lateral" in message
    ok, message = validate(None, lateral_node)
    assert not ok and "PA image is missing" in message and "single view" in message
    ok, message = validate(pa_node, None)
    assert not ok and "lateral image is missing" in message and "single view" in message
    ok, message = validate(pa_node, pa_node)
    assert not ok and "same volume 'PA'" in message
    ok, message = validate(pa_node, empty)
    assert not ok and "'Empty' has no image data" in message


def test_choose_common_spacing():
    choose = XrayRibLungReconLogic.chooseCommonSpacing
    assert choose((0.2, 0.15), (0.3, 0.3)) == pytest.approx(0.3)
    assert choose((0.4, 0.4), (0.1, 0.35)) == pytest.approx(0.4)
    assert choose((0.4, 0.4), (0.1, 0.1), commonSpacingMm=0.25) == pytest.approx(0.25)
    assert choose((0.4, 0.4), (0.1, 0.1), commonSpacingMm=0) == pytest.approx(0.4)  # 0 = auto
    with pytest.raises(SpacingError):
        choose((0.4, float("nan")), (0.1, 0.1))
    with pytest.raises(SpacingError):
        choose((0.4, 0.4), (0.1, 0.1), commonSpacingMm=-0.5)


def test_parameter_node_is_a_singleton(mrml_scene):
    logic = XrayRibLungReconLogic()
    assert logic.moduleName == "XrayRibLungRecon"
    node = logic.getParameterNode()
    assert node.IsA("vtkMRMLScriptedModuleNode") and node.GetAttribute("ModuleName") == "XrayRibLungRecon"
    assert XrayRibLungReconLogic().getParameterNode() is node
    assert logic.getAllParameterNodes() == [node]
    assert mrml_scene.GetNumberOfNodesByClass("vtkMRMLScriptedModuleNode") == 1


# --- scene persistence ----------------------------------------------------------------------


def test_mrb_round_trip_keeps_placement(mrml_scene, tmp_path):
    from XrayRibLungReconLib.headless import HeadlessScene

    logic = XrayRibLungReconLogic()
    pa_node = slicer.util.addVolumeFromArray(chest_like(90, 80, 8)[np.newaxis], np.diag([0.5] * 3 + [1.0]),
                                             name="RoundTripPA")
    lateral_node = slicer.util.addVolumeFromArray(chest_like(90, 70, 9)[np.newaxis], np.diag([0.5] * 3 + [1.0]),
                                                  name="RoundTripLateral")
    _, _, frame = logic.placeVolumeNodePair(pa_node, lateral_node, lateralOffsetMm=3.0)
    expected = {node.GetName(): (ijk_to_ras(node), mrml.volumeNodeToArray(node)[0]) for node in (pa_node, lateral_node)}

    bundle = tmp_path / "pair.mrb"
    if not mrml_scene.WriteToMRB(str(bundle)) or not bundle.is_file():
        pytest.skip("vtkMRMLScene.WriteToMRB did not write a bundle in this headless build")

    reloaded = HeadlessScene(cache_dir=tmp_path / "cache2")
    try:
        if not reloaded.scene.ReadFromMRB(str(bundle)):
            pytest.skip("vtkMRMLScene.ReadFromMRB failed in this headless build")
        for name, (matrix, array) in expected.items():
            nodes = reloaded.scene.GetNodesByClassByName("vtkMRMLScalarVolumeNode", name)
            assert nodes.GetNumberOfItems() == 1, name
            node = nodes.GetItemAsObject(0)
            np.testing.assert_allclose(ijk_to_ras(node), matrix, atol=1e-6)
            np.testing.assert_array_equal(mrml.volumeNodeToArray(node)[0], array)
            assert mrml.imageFrameFromNode(node) == frame
    finally:
        reloaded.close()


def test_registered_sample_pair_loads(mrml_scene):
    """The sample pair the module registers in Sample Data loads and keeps its file spacing."""
    from pathlib import Path

    data_dir = Path(__file__).resolve().parents[1] / "Resources" / "SampleData"
    pa_path, lateral_path = data_dir / "XrayRibLungRecon-PA.nrrd", data_dir / "XrayRibLungRecon-Lateral.nrrd"
    if not (pa_path.is_file() and lateral_path.is_file()):
        pytest.skip(f"sample pair not generated yet in {data_dir}")
    files = {path: sitk.ReadImage(str(path)) for path in (pa_path, lateral_path)}
    pa_node, lateral_node, frame = XrayRibLungReconLogic().loadRadiographPair(pa_path, lateral_path)
    finest = [min(image.GetSpacing()[:2]) for image in files.values()]
    assert frame.spacing_mm == pytest.approx(max(finest))
    for node, path in ((pa_node, pa_path), (lateral_node, lateral_path)):
        image = files[path]
        expected = [round(n * s / frame.spacing_mm) for n, s in zip(image.GetSize()[:2], image.GetSpacing()[:2])]
        assert list(node.GetImageData().GetDimensions()[:2]) == expected
        np.testing.assert_allclose(node.GetSpacing(), [frame.spacing_mm] * 3)
