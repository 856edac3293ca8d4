"""Static checks of the module's .ui file against XrayRibLungRecon.py (no Qt needed).

* every widget with a ``SlicerParameterName`` names a field of the parameter node class,
  and every field is bound to a widget;
* the widget class suits the field type the way Slicer's parameterNodeWrapper GUI
  connectors need it (e.g. a float on a ctkSliderWidget needs ``WithinRange``);
* every ``self.ui.<name>`` used in XrayRibLungRecon.py exists in the .ui;
* every MRML widget gets the scene through a ``mrmlSceneChanged`` connection.
"""

from __future__ import annotations

import ast
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODULE_FILE = ROOT / "XrayRibLungRecon" / "XrayRibLungRecon.py"
UI_FILE = ROOT / "XrayRibLungRecon" / "Resources" / "UI" / "XrayRibLungRecon.ui"
PARAMETER_NODE_CLASS = "XrayRibLungReconParameterNode"

# Parameter-node fields that are deliberately not shown in the GUI: nodes the stages make and
# reuse (the borders are shown as curves in the views, the interior points and the unclipped volume
# are intermediate results).
UNBOUND_FIELDS: set[str] = {"rearBorder", "frontBorder", "ribInterior", "volume"}

# Widget classes Slicer's parameterNodeWrapper connects, per field type (guiConnectors.py).
CONNECTABLE = {
    "float": {"ctkSliderWidget", "QDoubleSpinBox"},
    "int": {"QSpinBox", "QSlider"},
    "bool": {"QCheckBox", "QPushButton"},
    "str": {"QLineEdit", "QTextEdit", "QComboBox"},
    "node": {"qMRMLNodeComboBox"},
}


@pytest.fixture(scope="module")
def module_ast():
    return ast.parse(MODULE_FILE.read_text(), filename=str(MODULE_FILE))


@pytest.fixture(scope="module")
def ui_root():
    return ElementTree.parse(UI_FILE).getroot()


def parameter_fields(tree) -> dict[str, ast.expr]:
    """``{name: annotation}`` of the annotated fields of the parameter node class."""
    for node in ast.walk(tree):
        if isinstance(node, ast.ClassDef) and node.name == PARAMETER_NODE_CLASS:
            decorators = [ast.unparse(d) for d in node.decorator_list]
            assert "parameterNodeWrapper" in decorators, f"{PARAMETER_NODE_CLASS} must be a @parameterNodeWrapper"
            return {
                statement.target.id: statement.annotation
                for statement in node.body
                if isinstance(statement, ast.AnnAssign) and isinstance(statement.target, ast.Name)
            }
    raise AssertionError(f"class {PARAMETER_NODE_CLASS} not found in {MODULE_FILE.name}")


def field_kind(annotation: ast.expr) -> tuple[str, set[str]]:
    """(kind, validator names) of a field annotation such as ``Annotated[float, WithinRange(0, 1)]``."""
    validators: set[str] = set()
    if isinstance(annotation, ast.Subscript) and ast.unparse(annotation.value) in ("Annotated", "typing.Annotated"):
        elements = annotation.slice.elts
        annotation = elements[0]
        validators = {ast.unparse(v.func) for v in elements[1:] if isinstance(v, ast.Call)}
    text = ast.unparse(annotation)
    if text in CONNECTABLE:
        return text, validators
    if isinstance(annotation, ast.BinOp):
        raise AssertionError(
            f"'{text}': Slicer's parameterNodeWrapper does not recognise PEP 604 unions (types.UnionType); "
            "use typing.Optional[...]"
        )
    if text.startswith(("Optional[vtkMRML", "typing.Optional[vtkMRML")) or text.startswith("vtkMRML"):
        return "node", validators
    raise AssertionError(f"unexpected parameter type {text}")


def ui_widgets(root) -> dict[str, ElementTree.Element]:
    return {widget.get("name"): widget for widget in root.iter("widget")}


def slicer_parameter_name(widget: ElementTree.Element) -> str | None:
    for prop in widget.findall("property"):
        if prop.get("name") == "SlicerParameterName":
            return prop.findtext("string")
    return None


def test_bound_widgets_match_parameter_fields(module_ast, ui_root):
    fields = parameter_fields(module_ast)
    assert {"paVolume", "lateralVolume", "lateralOffsetMm", "commonSpacingMm", "keepIntermediateResults"} <= set(
        fields
    )
    bound = {}
    for name, widget in ui_widgets(ui_root).items():
        parameter = slicer_parameter_name(widget)
        if parameter is not None:
            assert parameter in fields, f"widget {name} is bound to unknown parameter {parameter!r}"
            assert parameter not in bound, f"parameter {parameter} is bound to {bound[parameter]} and {name}"
            bound[parameter] = name
    unbound = set(fields) - set(bound) - UNBOUND_FIELDS
    assert not unbound, f"parameters without a widget (set SlicerParameterName in the .ui): {sorted(unbound)}"


def test_bound_widget_classes_suit_the_field_types(module_ast, ui_root):
    fields = parameter_fields(module_ast)
    for name, widget in ui_widgets(ui_root).items():
        parameter = slicer_parameter_name(widget)
        if parameter is None:
            continue
        kind, validators = field_kind(fields[parameter])
        widget_class = widget.get("class")
        assert widget_class in CONNECTABLE[kind], (
            f"{name} is a {widget_class}; a {kind} parameter ({parameter}) needs one of {sorted(CONNECTABLE[kind])}"
        )
        if widget_class in ("ctkSliderWidget", "QSlider"):
            assert "WithinRange" in validators or {"Minimum", "Maximum"} <= validators, (
                f"{parameter} is bound to a slider and needs Annotated[..., WithinRange(lo, hi)]"
            )
        if kind == "node":
            node_types = [s.text for prop in widget.findall("property") if prop.get("name") == "nodeTypes"
                          for s in prop.iter("string")]
            expected = ast.unparse(fields[parameter]).replace("typing.", "").removeprefix("Optional[").rstrip("]")
            assert node_types == [expected], f"{name} nodeTypes {node_types}, the parameter {parameter} is a {expected}"


def test_expected_widgets_exist(ui_root):
    widgets = ui_widgets(ui_root)
    expected = {
        "XrayRibLungRecon": "qMRMLWidget",
        "inputsCollapsibleButton": "ctkCollapsibleButton",
        "paVolumeSelector": "qMRMLNodeComboBox",
        "lateralVolumeSelector": "qMRMLNodeComboBox",
        "lateralOffsetSliderWidget": "ctkSliderWidget",
        "commonSpacingSpinBox": "QDoubleSpinBox",
        "keepIntermediateResultsCheckBox": "QCheckBox",
        "applyButton": "QPushButton",
        "progressBar": "QProgressBar",
        "statusLabel": "QLabel",
    }
    for name, widget_class in expected.items():
        assert name in widgets, f"{name} missing from {UI_FILE.name}"
        assert widgets[name].get("class") == widget_class, f"{name} is a {widgets[name].get('class')}"
    inputs = widgets["inputsCollapsibleButton"]
    inside = {w.get("name") for w in inputs.iter("widget")}
    assert {"paVolumeSelector", "lateralVolumeSelector"} <= inside


def test_every_self_ui_name_exists_in_the_ui(module_ast, ui_root):
    names = set(ui_widgets(ui_root))
    used = {
        node.attr
        for node in ast.walk(module_ast)
        if isinstance(node, ast.Attribute)
        and isinstance(node.value, ast.Attribute)
        and node.value.attr == "ui"
        and isinstance(node.value.value, ast.Name)
        and node.value.value.id == "self"
    }
    assert {"applyButton", "progressBar", "statusLabel"} <= used
    missing = sorted(used - names)
    assert not missing, f"XrayRibLungRecon.py uses self.ui.{missing} that are not in {UI_FILE.name}"


def test_mrml_widgets_get_the_scene(ui_root):
    top = ui_root.find("widget")
    mrml_widgets = {w.get("name") for w in ui_root.iter("widget") if w.get("class", "").startswith("qMRML")}
    mrml_widgets.discard(top.get("name"))
    connected = {
        c.findtext("receiver")
        for c in ui_root.iter("connection")
        if c.findtext("sender") == top.get("name")
        and c.findtext("signal") == "mrmlSceneChanged(vtkMRMLScene*)"
        and c.findtext("slot") == "setMRMLScene(vtkMRMLScene*)"
    }
    assert mrml_widgets, "no MRML widgets found"
    assert mrml_widgets <= connected, f"not connected to mrmlSceneChanged: {sorted(mrml_widgets - connected)}"
    declared = {c.findtext("class") for c in ui_root.iter("customwidget")}
    used_custom = {w.get("class") for w in ui_root.iter("widget") if w.get("class", "").startswith(("qMRML", "ctk"))}
    assert used_custom <= declared, f"custom widgets not declared: {sorted(used_custom - declared)}"


def test_module_file_structure(module_ast):
    """Names Slicer looks up by convention, and the logic living in the Lib."""
    classes = {node.name: node for node in module_ast.body if isinstance(node, ast.ClassDef)}
    for name in ("XrayRibLungRecon", "XrayRibLungReconWidget", "XrayRibLungReconTest", PARAMETER_NODE_CLASS):
        assert name in classes, f"class {name} missing"
    assert "XrayRibLungReconLogic" not in classes, "the logic class body must live in XrayRibLungReconLib/logic.py"
    imports = {
        (node.module, alias.name)
        for node in module_ast.body
        if isinstance(node, ast.ImportFrom)
        for alias in node.names
    }
    assert ("XrayRibLungReconLib.logic", "XrayRibLungReconLogic") in imports
    assert ("slicer.i18n", "tr") in imports
    widget_methods = {n.name for n in classes["XrayRibLungReconWidget"].body if isinstance(n, ast.FunctionDef)}
    assert {"setup", "enter", "exit", "cleanup", "onSceneStartClose", "onSceneEndClose", "initializeParameterNode",
            "setParameterNode", "_checkCanApply", "onApplyButton", "onReload"} <= widget_methods
    # Dependencies are installed on Apply, never at import time or in setup().
    module_level_calls = {ast.unparse(n.value.func) for n in module_ast.body
                          if isinstance(n, ast.Expr) and isinstance(n.value, ast.Call)}
    assert "ensurePythonPackages" not in module_level_calls
    setup = next(n for n in classes["XrayRibLungReconWidget"].body if getattr(n, "name", "") == "setup")
    assert "ensurePythonPackages" not in ast.unparse(setup)
    # Every stage button runs through _runStage, which installs on first use and shows errors.
    run_stage = next(n for n in classes["XrayRibLungReconWidget"].body if getattr(n, "name", "") == "_runStage")
    assert "ensurePythonPackages" in ast.unparse(run_stage) and "tryWithErrorDisplay" in ast.unparse(run_stage)
    buttons = [n for n in classes["XrayRibLungReconWidget"].body
               if isinstance(n, ast.FunctionDef) and n.name.startswith("on") and n.name.endswith("Button")]
    assert len(buttons) >= 10, [n.name for n in buttons]
    for method in buttons:
        assert "self._runStage(" in ast.unparse(method), f"{method.name} does not run through _runStage"
