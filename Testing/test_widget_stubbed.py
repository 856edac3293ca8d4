"""The module widget driven headless: setup, then every stage button in the order a user clicks
them, the B-spline following the points, the debounced reduction slider and the error path,
with MagicMock widgets standing in for the Qt ones (``slicer_app_stubs``)."""

from __future__ import annotations

import contextlib
import types
from unittest import mock

import pytest

pytest.importorskip("slicer", reason="slicer-core is not installed (pip install -e '.[test]')")

import slicer  # noqa: E402
from slicer_app_stubs import MODULE_FILE  # noqa: E402  (the entry_module fixture is a conftest plugin)

from XrayRibLungReconLib import mrml  # noqa: E402
from XrayRibLungReconLib.points import read_points_csv  # noqa: E402
from XrayRibLungReconLib.ribs import load_rib_masks  # noqa: E402

SAMPLE = MODULE_FILE.parents[1] / "Resources" / "SampleData"


@pytest.fixture
def widget(entry_module, monkeypatch, tmp_path):
    """The widget after ``setup()``, with the errors ``tryWithErrorDisplay`` would show collected."""
    errors = []

    @contextlib.contextmanager
    def try_with_error_display(message, waitCursor=False):
        try:
            yield
        except Exception as exc:  # Slicer shows the message and the exception in a dialog
            errors.append(f"{message} {exc}")

    ui_file = MODULE_FILE.parent / "Resources" / "UI" / "XrayRibLungRecon.ui"
    import xml.etree.ElementTree as ElementTree

    names = [w.get("name") for w in ElementTree.parse(ui_file).getroot().iter("widget")]
    monkeypatch.setattr(slicer.util, "loadUI", lambda path: mock.MagicMock(name="uiWidget"), raising=False)
    monkeypatch.setattr(slicer.util, "childWidgetVariables",
                        lambda widget: types.SimpleNamespace(**{n: mock.MagicMock(name=n) for n in names}),
                        raising=False)
    monkeypatch.setattr(slicer.util, "tryWithErrorDisplay", try_with_error_display, raising=False)
    monkeypatch.setattr(slicer.util, "showStatusMessage", lambda *args: None, raising=False)
    monkeypatch.setattr(slicer.util, "resetThreeDViews", lambda: None, raising=False)
    monkeypatch.setattr(slicer, "app", types.SimpleNamespace(processEvents=lambda: None, layoutManager=lambda: None),
                        raising=False)
    widget = entry_module.XrayRibLungReconWidget(parent=types.SimpleNamespace(isEntered=True))
    widget.layout = mock.MagicMock()
    widget.resourcePath = lambda path: str(MODULE_FILE.parent / "Resources" / path)
    widget.setup()
    widget.errors = errors
    yield widget
    widget.cleanup()  # as Slicer does on exit: no observer outlives the widget


def test_every_stage_button_in_order(widget):
    p = widget._parameterNode
    logic = widget.logic
    pa, lateral, frame = logic.loadRadiographPair(SAMPLE / "XrayRibLungRecon-PA.nrrd",
                                                  SAMPLE / "XrayRibLungRecon-Lateral.nrrd")
    p.paVolume, p.lateralVolume = pa, lateral
    assert widget.ui.applyButton.enabled and not widget.ui.reconstructRibsButton.enabled
    widget.onApplyButton()
    widget.onSegmentLungsButton()
    assert p.lungSegmentation is not None and p.lungSegmentation.GetSegmentation().GetNumberOfSegments() == 2
    # the user brings rib masks (e.g. corrected in the Segment Editor) and clicks the border points
    p.ribSegmentation = mrml.masksToSegmentationNode(load_rib_masks(SAMPLE / "truth" / "ribs", frame.pa_shape), pa)
    widget.onMeasureRibsButton()
    assert p.ribTable is not None and p.ribTable.GetNumberOfRows() >= 20
    points = read_points_csv(SAMPLE / "truth" / "lateral_points.csv")
    p.lateralPoints = mrml.pointsToMarkupsNode(points, frame, "lateral", slicer.mrmlScene, "Lateral points")
    widget.onFitBordersButton()
    assert p.rearBorder is not None and p.frontBorder is not None
    first = list(p.rearBorder.GetNthControlPointPositionWorld(0))
    index = p.lateralPoints.GetControlPointIndexByLabel("P1")
    moved = frame.lateral_pixel_to_ras(points["P1"][0], points["P1"][1] + 10)  # the user drags P1 back 10 px
    p.lateralPoints.SetNthControlPointPositionWorld(index, *moved)
    assert list(p.rearBorder.GetNthControlPointPositionWorld(0)) != first  # the B-spline followed the point
    assert widget.ui.reconstructRibsButton.enabled
    widget.onReconstructRibsButton()
    assert p.ribModel is not None and p.ribInterior is not None
    widget.onReconstructLungsButton()
    assert p.leftLungModel is not None and p.rightLungModel is not None
    before = p.leftLungModel.GetPolyData()
    p.reduction = 0.5  # the slider moves: only decimation + subdivision run again (timer stub fires at once)
    assert p.leftLungModel.GetPolyData() is not before
    p.voxelMm = 3.0
    widget.onReconstructVolumeButton()
    assert p.clippedVolume is not None and p.volume is not None
    assert widget.errors == []
    assert widget.ui.reconstructVolumeButton.text != "Working..."


def test_a_stage_without_its_inputs_shows_the_reason_and_restores_the_button(widget):
    p = widget._parameterNode
    pa, lateral, _ = widget.logic.loadRadiographPair(SAMPLE / "XrayRibLungRecon-PA.nrrd",
                                                     SAMPLE / "XrayRibLungRecon-Lateral.nrrd")
    p.paVolume, p.lateralVolume = pa, lateral
    assert not widget.ui.reconstructLungsButton.enabled
    assert "lung fields" in widget.ui.reconstructLungsButton.toolTip
    widget.ui.reconstructLungsButton.text = "Reconstruct lungs"
    widget.onReconstructLungsButton()  # clicked anyway (e.g. from Python)
    assert len(widget.errors) == 1 and "Failed to reconstruct the lungs" in widget.errors[0]
    assert widget.ui.reconstructLungsButton.text == "Reconstruct lungs"


def test_border_points_get_the_next_label(entry_module):
    assert entry_module._nextBorderLabel([]) == "P1"
    assert entry_module._nextBorderLabel(["P1", "P2", "P4"]) == "P3"
    assert entry_module._nextBorderLabel([f"P{n}" for n in range(1, 13)]) == "A"


def test_the_contrast_aid_follows_the_cursor_only_over_the_lateral_view(widget):
    p = widget._parameterNode
    _, lateral, frame = widget.logic.loadRadiographPair(SAMPLE / "XrayRibLungRecon-PA.nrrd",
                                                        SAMPLE / "XrayRibLungRecon-Lateral.nrrd")
    p.lateralVolume = lateral
    centre = list(frame.lateral_pixel_to_ras(200, 300))

    class Crosshair:  # stands in for vtkMRMLCrosshairNode's cursor queries
        def __init__(self, view, valid=True):
            self.view, self.valid = view, valid

        def GetCursorPositionRAS(self, position):
            position[:] = centre
            return self.valid

        def GetCursorPositionXYZ(self, xyz):
            return types.SimpleNamespace(GetName=lambda: self.view) if self.view else None

    widget.onCursorMoved(Crosshair("Red"), None)
    widget.onCursorMoved(Crosshair(None, valid=False), None)
    assert widget._contrastNode is None  # not over the lateral view: nothing shown
    widget.onCursorMoved(Crosshair("Yellow"), None)
    assert widget._contrastNode is not None and widget._contrastNode.GetName() == "Local contrast"
    p.localContrast = False
    widget.onCursorMoved(Crosshair("Yellow"), None)  # switched off: hidden, no error


def test_the_automatic_proposals_through_the_buttons(widget):
    p = widget._parameterNode
    pa, lateral, _ = widget.logic.loadRadiographPair(SAMPLE / "XrayRibLungRecon-PA.nrrd",
                                                     SAMPLE / "XrayRibLungRecon-Lateral.nrrd")
    p.paVolume, p.lateralVolume = pa, lateral
    widget.onSegmentLungsButton()
    widget.onProposeSeedsButton()
    assert p.ribSeeds is not None and p.ribSeeds.GetNumberOfControlPoints() > 0
    widget.onSegmentRibsButton()
    assert p.ribSegmentation is not None and p.ribSegmentation.GetSegmentation().GetNumberOfSegments() > 0
    widget.onProposePointsButton()
    assert p.lateralPoints is not None and p.rearBorder is not None and p.frontBorder is not None
    assert widget.errors == []
