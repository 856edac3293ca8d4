"""The logic end to end on real slicer-core nodes (sample pair): every stage MRML in, MRML out,
segment edits feeding the next stage, the polygon-reduction slider path, an offscreen render
of the 3D view and a .mrb round trip."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("slicer", reason="slicer-core is not installed (pip install -e '.[test]')")

from XrayRibLungReconLib import mrml  # noqa: E402
from XrayRibLungReconLib.errors import XrayReconError  # noqa: E402
from XrayRibLungReconLib.logic import XrayRibLungReconLogic  # noqa: E402
from XrayRibLungReconLib.points import read_points_csv  # noqa: E402
from XrayRibLungReconLib.ribs import load_rib_masks  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[1] / "Resources" / "SampleData"


def _rib_labels(modelNode) -> set:
    from vtk.util.numpy_support import vtk_to_numpy

    return set(vtk_to_numpy(modelNode.GetPolyData().GetCellData().GetArray("rib")).tolist())


@pytest.fixture(scope="module")
def module_slicer(tmp_path_factory):
    """One headless scene for this module (the stages take seconds): the tests below that change
    nodes come after those that only read them, and the bundle round trip, which clears the scene, is last."""
    from XrayRibLungReconLib.headless import HeadlessScene

    harness = HeadlessScene(cache_dir=tmp_path_factory.mktemp("slicer-cache")).install()
    yield harness
    harness.close()


@pytest.fixture(scope="module")
def stages(module_slicer):
    """Every stage run through the logic; returns the logic, the nodes and the headless scene."""
    headless_slicer = module_slicer
    logic = XrayRibLungReconLogic()
    messages = []
    logic.logCallback = messages.append
    pa, lateral, frame = logic.loadRadiographPair(SAMPLE / "XrayRibLungRecon-PA.nrrd",
                                                  SAMPLE / "XrayRibLungRecon-Lateral.nrrd")
    scene = headless_slicer.scene
    nodes = {"pa": pa, "lateral": lateral, "frame": frame, "messages": messages, "headless": headless_slicer}
    nodes["lungs"], _ = logic.segmentLungFields(pa)
    nodes["ribs"] = mrml.masksToSegmentationNode(load_rib_masks(SAMPLE / "truth" / "ribs", frame.pa_shape), pa)
    points = read_points_csv(SAMPLE / "truth" / "lateral_points.csv")
    nodes["points"] = mrml.pointsToMarkupsNode(points, frame, "lateral", scene, "Lateral points")
    nodes["cage"], nodes["interior"], _ = logic.reconstructRibCage(nodes["ribs"], pa, nodes["points"], lateral)
    nodes["left"], nodes["right"], nodes["lung_models"] = logic.reconstructLungs(
        nodes["lungs"], pa, lateral, nodes["interior"], nodes["points"])
    return logic, nodes


def test_every_stage_gives_mrml_nodes(stages):
    logic, nodes = stages
    assert nodes["cage"].IsA("vtkMRMLModelNode") and nodes["cage"].GetPolyData().GetNumberOfCells() > 1000
    assert len(_rib_labels(nodes["cage"])) >= 20
    assert mrml.modelNodeToPoints(nodes["interior"]).shape[1] == 3
    for side in ("left", "right"):
        model = nodes[side]
        assert model.GetPolyData().GetNumberOfPoints() > 100
        assert 200 < nodes["lung_models"].volumes_ml[side] < 4000
    assert any("lung" in message for message in nodes["messages"])
    volume, clipped = logic.reconstructVolume(nodes["pa"], nodes["lateral"], [nodes["left"], nodes["right"]],
                                              voxelMm=2.0)
    array, clippedArray = mrml.volumeNodeToArray(volume)[0], mrml.volumeNodeToArray(clipped)[0]
    assert array.shape == clippedArray.shape
    inside = clippedArray != 0
    assert 0.01 < inside.mean() < 0.6
    np.testing.assert_array_equal(clippedArray[inside], array[inside])
    assert slicer_vr_display(clipped) is not None


def slicer_vr_display(volumeNode):
    import slicer

    return slicer.modules.volumerendering.logic().GetFirstVolumeRenderingDisplayNode(volumeNode)


def test_the_local_contrast_aid_follows_the_cursor(stages):
    logic, nodes = stages
    frame = nodes["frame"]
    centre = frame.lateral_pixel_to_ras(200, 300)
    overlay = logic.localContrastOverlay(nodes["lateral"], centre, 20.0)
    array = mrml.volumeNodeToArray(overlay)[0][0]
    shown = np.nonzero(array > 0)
    assert abs(np.mean(shown[0]) - 200) < 2 and abs(np.mean(shown[1]) - 300) < 2
    assert array.max() <= 1.0 and (array > 0).sum() < 0.2 * array.size
    again = logic.localContrastOverlay(nodes["lateral"], frame.lateral_pixel_to_ras(100, 100), 20.0, overlay)
    assert again is overlay and mrml.volumeNodeToArray(overlay)[0][0][200, 300] == 0
    with pytest.raises(XrayReconError, match="lateral image"):
        logic.localContrastOverlay(nodes["pa"], centre, 20.0)


def test_offscreen_3d_view_shows_ribs_lungs_and_the_clipped_volume(stages):
    from XrayRibLungReconLib.headless import OffscreenThreeDView

    logic, nodes = stages
    _, clipped = logic.reconstructVolume(nodes["pa"], nodes["lateral"], [nodes["left"], nodes["right"]], voxelMm=2.0)
    volumeRendering = slicer_vr_display(clipped)
    for node in _nodes(nodes["headless"].scene, "vtkMRMLVolumeRenderingDisplayNode"):
        node.SetVisibility(node is volumeRendering)  # this test's clipped volume only
    nodes["points"].GetDisplayNode().SetVisibility(False)
    view = OffscreenThreeDView(nodes["headless"], size=(300, 300))
    try:
        everything = view.render().astype(int)
        volumeRendering.SetVisibility(False)
        nodes["cage"].GetDisplayNode().SetVisibility(False)
        lungs = view.render().astype(int)
        volumeRendering.SetVisibility(True)
        for side in ("left", "right"):
            nodes[side].GetDisplayNode().SetVisibility(False)
        volume = view.render().astype(int)
    finally:
        view.close()
        for node in (nodes["cage"], nodes["left"], nodes["right"]):
            node.GetDisplayNode().SetVisibility(True)
    r, g, b = (everything[..., n] for n in range(3))
    bone = (r > 150) & (g > 140) & (b > 100) & (abs(r - g) < 40) & (r - b > 20)
    assert bone.sum() > 1000, bone.sum()
    r, g, b = (lungs[..., n] for n in range(3))
    blue, orange = b > r + 20, (r > b + 40) & (r - g > 30)  # the left and right lungs' colours
    assert blue.sum() > 100 and orange.sum() > 100, (blue.sum(), orange.sum())
    shown = volume.sum(axis=2) > 60  # the volume rendering of the clipped volume alone
    assert 300 < shown.sum() < 0.8 * shown.size, shown.sum()


def test_the_reduction_slider_only_refines_again(stages):
    """The slider refines the stage's own unrefined lungs (the support, not the paper's intersection)."""
    from XrayRibLungReconLib.lungs3d import LungOptions, mesh_volume_ml

    logic, nodes = stages
    again = logic.refineLungs(LungOptions().reduction)
    for side in ("left", "right"):
        assert mesh_volume_ml(again[side]) == pytest.approx(nodes["lung_models"].volumes_ml[side], rel=1e-6)
    fine = logic.refineLungs(0.1)["left"].GetNumberOfPoints()
    refined = logic.refineLungs(0.9)
    assert nodes["left"].GetPolyData() is refined["left"]
    assert refined["left"].GetNumberOfPoints() < 0.5 * fine
    with pytest.raises(XrayReconError, match="reconstruct the lungs first"):
        XrayRibLungReconLogic().refineLungs(0.5)


def test_the_cages_rotation_reaches_the_lung_stage(stages):
    logic, nodes = stages
    from XrayRibLungReconLib.logic import ROTATION_ATTRIBUTE

    interior = nodes["interior"]
    stored = interior.GetAttribute(ROTATION_ATTRIBUTE)
    assert float(stored) == pytest.approx(logic.ribCage.rotation.angle_deg, abs=1e-3)
    assert logic._rotationOf(interior).angle_deg == pytest.approx(float(stored))
    interior.SetAttribute(ROTATION_ATTRIBUTE, "nan")
    try:
        with pytest.raises(XrayReconError, match="RotationDeg"):
            logic.reconstructLungs(nodes["lungs"], nodes["pa"], nodes["lateral"], interior, nodes["points"])
    finally:
        interior.SetAttribute(ROTATION_ATTRIBUTE, stored)


def test_segment_edits_feed_the_next_stage(stages):
    logic, nodes = stages
    segmentation = nodes["ribs"].GetSegmentation()
    segmentation.RemoveSegment(segmentation.GetSegmentIdBySegmentName("rib_right_5"))  # the user deletes a rib
    cage, interior, _ = logic.reconstructRibCage(nodes["ribs"], nodes["pa"], nodes["points"], nodes["lateral"],
                                                 nodes["cage"], nodes["interior"])
    assert cage is nodes["cage"]  # the model is updated, not duplicated
    assert 12 + 5 not in _rib_labels(cage) and 5 in _rib_labels(cage)
    masks = mrml.segmentationNodeToMasks(nodes["lungs"], nodes["pa"])
    left = masks["lung_left"].copy()
    rows = np.nonzero(left.any(axis=1))[0]
    left[rows[len(rows) // 2]:] = False  # the user erases the lower half of the left lung field
    mrml.masksToSegmentationNode({"lung_left": left}, nodes["pa"], segmentationNode=nodes["lungs"])
    before = nodes["lung_models"].volumes_ml["left"]
    _, _, lungs = logic.reconstructLungs(nodes["lungs"], nodes["pa"], nodes["lateral"], interior, nodes["points"],
                                         leftModelNode=nodes["left"], rightModelNode=nodes["right"])
    assert lungs.volumes_ml["left"] < 0.85 * before


def test_the_scene_round_trips_through_a_bundle(stages, tmp_path):
    _, nodes = stages
    headless = nodes["headless"]
    path = tmp_path / "scene.mrb"
    assert headless.scene.WriteToMRB(str(path))
    names_before = {n.GetName() for n in _nodes(headless.scene, "vtkMRMLDisplayableNode") if n.GetSaveWithScene()}
    assert "Local contrast" not in names_before  # the cursor aid is not saved with the scene
    headless.scene.Clear(0)
    assert not _nodes(headless.scene, "vtkMRMLModelNode")
    assert headless.scene.ReadFromMRB(str(path))
    names_after = {n.GetName() for n in _nodes(headless.scene, "vtkMRMLDisplayableNode")}
    assert names_before <= names_after
    cage = headless.scene.GetFirstNodeByName("Rib cage")
    assert len(_rib_labels(cage)) >= 20
    assert headless.scene.GetFirstNodeByName("Lung fields").GetSegmentation().GetNumberOfSegments() == 2


def _nodes(scene, className):
    collection = scene.GetNodesByClass(className)
    return [collection.GetItemAsObject(i) for i in range(collection.GetNumberOfItems())]
