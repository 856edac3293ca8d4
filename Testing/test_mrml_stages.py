"""The logic's stage methods on real slicer-core nodes, with the simulated sample pair (offline)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("slicer", reason="slicer-core is not installed (pip install -e '.[test]')")

from XrayRibLungReconLib import mrml  # noqa: E402
from XrayRibLungReconLib.errors import GeometryError, XrayReconError  # noqa: E402
from XrayRibLungReconLib.logic import XrayRibLungReconLogic  # noqa: E402
from XrayRibLungReconLib.points import read_points_csv  # noqa: E402
from XrayRibLungReconLib.ribs import load_rib_masks, measure_ribs  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[1] / "Resources" / "SampleData"


@pytest.fixture
def placed_pair(mrml_scene):
    logic = XrayRibLungReconLogic()
    pa, lateral, frame = logic.loadRadiographPair(SAMPLE / "XrayRibLungRecon-PA.nrrd",
                                                  SAMPLE / "XrayRibLungRecon-Lateral.nrrd")
    return logic, pa, lateral, frame


def test_lung_fields_become_two_segments(placed_pair):
    logic, pa, _, _ = placed_pair
    segmentation, result = logic.segmentLungFields(pa)
    masks = mrml.segmentationNodeToMasks(segmentation, pa)
    assert sorted(masks) == ["lung_left", "lung_right"]
    assert np.array_equal(masks["lung_left"], result.labels == 1)
    assert np.array_equal(masks["lung_right"], result.labels == 2)
    again, _ = logic.segmentLungFields(pa, segmentationNode=segmentation)  # rerun replaces, not duplicates
    assert again is segmentation and segmentation.GetSegmentation().GetNumberOfSegments() == 2


def test_lung_field_warnings_reach_the_log(placed_pair, monkeypatch):
    """A warning of the lung-field stage (e.g. an apex completed from the other side) is logged for the user."""
    from XrayRibLungReconLib import lung_fields

    logic, pa, _, _ = placed_pair
    segment = lung_fields.segment_lung_fields

    def with_a_warning(*args, **kwargs):
        result = segment(*args, **kwargs)
        result.warnings.append("the left lung field's top lay 47 mm lower along the spine than the other's")
        return result

    monkeypatch.setattr(lung_fields, "segment_lung_fields", with_a_warning)
    messages = []
    logic.logCallback = messages.append
    logic.segmentLungFields(pa)
    assert any(m.startswith("Lung fields: the left lung field's top lay 47 mm") for m in messages), messages


def test_rib_segments_are_measured_into_a_table(placed_pair):
    logic, pa, _, _ = placed_pair
    truth = load_rib_masks(SAMPLE / "truth" / "ribs", (475, 514))
    ribs = mrml.masksToSegmentationNode(truth, pa)
    assert ribs.GetSegmentation().GetNumberOfSegments() == len(truth)
    back = mrml.segmentationNodeToMasks(ribs, pa)
    assert all(np.array_equal(back[name], truth[name]) for name in truth)  # overlapping ribs survive
    table, result = logic.measureRibs(ribs, pa)
    expected = measure_ribs(truth, 0.7)
    assert table.GetNumberOfRows() == len(expected.ribs)
    assert float(table.GetAttribute("XrayRibLungRecon.rbarMm")) == pytest.approx(expected.rbar_mm, abs=1e-3)
    column = [table.GetTable().GetValueByName(r, "rib").ToString() for r in range(table.GetNumberOfRows())]
    assert column == list(expected.ribs)
    with pytest.raises(XrayReconError, match="rib_left"):
        logic.measureRibs(mrml.masksToSegmentationNode({"lung": truth["rib_left_3"]}, pa), pa)


def test_lateral_points_give_border_curves(placed_pair, mrml_scene):
    logic, _, lateral, frame = placed_pair
    points = read_points_csv(SAMPLE / "truth" / "lateral_points.csv")
    node = mrml.pointsToMarkupsNode(points, frame, "lateral", mrml_scene, "Lateral points")
    read_back = mrml.markupsNodeToPoints(node, frame, "lateral")
    assert sorted(read_back) == sorted(points)
    for label, point in points.items():
        np.testing.assert_allclose(read_back[label], point, atol=1e-6)
    rear, front, curves = logic.fitLateralBorders(node, lateral)
    assert rear.IsA("vtkMRMLMarkupsCurveNode") and rear.GetLocked()
    first = np.array(rear.GetNthControlPointPositionWorld(0))
    np.testing.assert_allclose(first, curves["rear"].ras(frame)[0], atol=1e-6)
    row, col = frame.ras_to_lateral_pixel(np.array(front.GetNthControlPointPositionWorld(3)))
    assert curves["front"].col_at(row) == pytest.approx(col, abs=1e-6)


def test_points_placed_on_the_pa_image_are_refused(placed_pair, mrml_scene):
    logic, _, lateral, frame = placed_pair
    points = read_points_csv(SAMPLE / "truth" / "lateral_points.csv")
    on_pa = mrml.pointsToMarkupsNode(points, frame, "PA", mrml_scene, "Wrong image")
    with pytest.raises(GeometryError, match="off the lateral image's plane"):
        logic.fitLateralBorders(on_pa, lateral)


def test_stages_need_their_inputs(placed_pair, mrml_scene):
    logic, pa, _, _ = placed_pair
    with pytest.raises(XrayReconError, match="PA image"):
        logic.segmentLungFields(None)
    unplaced = mrml_scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "not placed")
    with pytest.raises(XrayReconError, match="image frame first"):
        logic.fitLateralBorders(mrml_scene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode"), unplaced)
    with pytest.raises(XrayReconError, match="rib segmentation"):
        logic.measureRibs(None, pa)


def test_rib_seeds_and_border_points_are_proposed_and_ribs_segmented(placed_pair, mrml_scene):
    logic, pa, lateral, frame = placed_pair
    lungs, _ = logic.segmentLungFields(pa)
    seeds, proposed = logic.proposeRibSeeds(pa, lungs)
    assert seeds.IsA("vtkMRMLMarkupsFiducialNode") and seeds.GetNumberOfControlPoints() == len(proposed) > 0
    assert all(label[0] in "LR" for label in proposed)
    clicked = read_points_csv(SAMPLE / "truth" / "rib_seeds.csv")
    clicked = {label: point for label, point in clicked.items() if label in ("L5", "L6", "R5", "R6")}
    ribs, masks = logic.segmentRibs(pa, mrml.pointsToMarkupsNode(clicked, frame, "PA", mrml_scene, "Seeds"), lungs)
    names = {ribs.GetSegmentation().GetNthSegment(i).GetName()
             for i in range(ribs.GetSegmentation().GetNumberOfSegments())}
    assert names == {"rib_left_5", "rib_left_6", "rib_right_5", "rib_right_6"} == set(masks)
    table, measurements = logic.measureRibs(ribs, pa)
    points, proposed_points = logic.proposeLateralPoints(lateral, measurements)
    assert any(label.startswith("P") for label in proposed_points)
    assert any(label.startswith("A") for label in proposed_points)
    rear, front, _ = logic.fitLateralBorders(points, lateral)
    assert rear.GetNumberOfControlPoints() > 2 and front.GetNumberOfControlPoints() > 1
