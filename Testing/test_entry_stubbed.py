"""Import the Slicer entry file XrayRibLungRecon.py headless, with small stand-ins for the
Slicer-app-only modules (ScriptedLoadableModule, parameterNodeWrapper, i18n), and run
its self-test body and helpers on slicer-core. Real widget behaviour needs real Slicer;
this catches import errors, wiring mistakes and the self-test's own bugs."""

from __future__ import annotations

import hashlib
import sys
import types
import typing
from pathlib import Path

import pytest

pytest.importorskip("slicer", reason="slicer-core is not installed (pip install -e '.[test]')")

import slicer  # noqa: E402
from slicer_app_stubs import MODULE_FILE  # noqa: E402  (the entry_module fixture is a conftest plugin)


def test_self_test_body_passes_headless(entry_module):
    test = entry_module.XrayRibLungReconTest()
    test.runTest()  # every stage on the sample pair (the last test; its nodes stay in the scene)
    assert slicer.mrmlScene.GetFirstNodeByName("Volume clipped to the lungs") is not None
    test.setUp()
    test.test_placeVolumeNodePair()  # places a synthetic pair and checks the matrices
    names = {slicer.mrmlScene.GetNthNodeByClass(i, "vtkMRMLScalarVolumeNode").GetName()
             for i in range(slicer.mrmlScene.GetNumberOfNodesByClass("vtkMRMLScalarVolumeNode"))}
    assert names == {"TestPA", "TestLateral", "TestLateral (image frame)"}  # the resampled copy is new


def test_parameter_node_fields_are_typing_unions_of_nodes(entry_module):
    hints = typing.get_type_hints(entry_module.XrayRibLungReconParameterNode, include_extras=True)
    for name in ("paVolume", "lateralVolume"):
        # Slicer's parameterNodeWrapper serializers test typing.get_origin(t) == typing.Union
        assert typing.get_origin(hints[name]) == typing.Union, f"{name}: {hints[name]}"
        assert set(typing.get_args(hints[name])) == {slicer.vtkMRMLScalarVolumeNode, type(None)}
    offset = hints["lateralOffsetMm"]
    assert typing.get_origin(offset) is typing.Annotated
    bounds = typing.get_args(offset)[1]
    assert (bounds.minimum, bounds.maximum) == (-200.0, 200.0)
    assert entry_module.XrayRibLungReconParameterNode.lateralOffsetMm == 0.0
    assert entry_module.XrayRibLungReconParameterNode.commonSpacingMm == 0.0
    assert entry_module.XrayRibLungReconParameterNode.keepIntermediateResults is False


def test_module_description(entry_module):
    parent = types.SimpleNamespace()
    connections = []
    app = types.SimpleNamespace(connect=lambda signal, slot: connections.append((signal, slot)))
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(slicer, "app", app, raising=False)
        entry_module.XrayRibLungRecon(parent)
    assert parent.title == "X-ray Rib & Lung Reconstruction"
    assert parent.categories == ["Chest Imaging Platform"]
    assert "Knowledge-Assisted Reconstruction of the Human Rib Cage and Lungs" in parent.helpText
    assert "30(1):17-29, 2010" in parent.helpText and "Wischgoll" in parent.helpText
    assert connections == [("startupCompleted()", entry_module.registerSampleData)]


def test_register_sample_data_uses_local_file_uris(entry_module, monkeypatch, tmp_path):
    calls = []

    class SampleDataLogic:
        @staticmethod
        def registerCustomSampleDataSource(**kwargs):
            calls.append(kwargs)

    monkeypatch.setitem(sys.modules, "SampleData", types.SimpleNamespace(SampleDataLogic=SampleDataLogic))
    repository_data = MODULE_FILE.parents[1] / "Resources" / "SampleData"
    if all((repository_data / name).is_file() for name in entry_module.SAMPLE_FILES.values()):
        assert Path(entry_module._sampleDataDirectory()) == repository_data  # found relative to the module file
    monkeypatch.setattr(entry_module, "_sampleDataDirectory", lambda: None)
    entry_module.registerSampleData()
    assert calls == []  # no files, nothing registered

    for name in entry_module.SAMPLE_FILES.values():
        (tmp_path / name).write_bytes(name.encode())
    monkeypatch.setattr(entry_module, "_sampleDataDirectory", lambda: str(tmp_path))
    entry_module.registerSampleData()
    (source,) = calls
    assert source["category"] == "XrayRibLungRecon"
    assert source["fileNames"] == ["XrayRibLungRecon-PA.nrrd", "XrayRibLungRecon-Lateral.nrrd"]
    assert source["uris"] == [(tmp_path / name).as_uri() for name in source["fileNames"]]
    assert source["checksums"] == ["SHA256:" + hashlib.sha256(name.encode()).hexdigest()
                                   for name in source["fileNames"]]


def test_ensure_python_packages_fallback(entry_module, monkeypatch, tmp_path):
    asked, installed = [], []
    monkeypatch.setattr(slicer.util, "confirmOkCancelDisplay", lambda text, **kw: asked.append(text) or True,
                        raising=False)
    monkeypatch.setattr(slicer.util, "pip_install", lambda requirements: installed.append(requirements),
                        raising=False)
    present = tmp_path / "present.txt"
    present.write_text("# comment\nnumpy>=1.0\n")
    entry_module.ensurePythonPackages(str(present))
    assert asked == [] and installed == []

    absent = tmp_path / "absent.txt"
    absent.write_text("numpy>=1.0\nxrayriblungrecon-no-such-package>=1.0\n")
    entry_module.ensurePythonPackages(str(absent))
    assert len(asked) == 1 and "xrayriblungrecon-no-such-package" in asked[0]
    assert installed == [["xrayriblungrecon-no-such-package>=1.0"]]

    monkeypatch.setattr(slicer.util, "confirmOkCancelDisplay", lambda text, **kw: False, raising=False)
    with pytest.raises(RuntimeError, match="not installed"):
        entry_module.ensurePythonPackages(str(absent))
    assert len(installed) == 1


def test_lib_reload_order_puts_dependencies_first(entry_module):
    import XrayRibLungReconLib.logic  # noqa: F401
    import XrayRibLungReconLib.mrml  # noqa: F401

    order = entry_module.libModulesInReloadOrder()
    position = {name: index for index, name in enumerate(order)}
    prefix = "XrayRibLungReconLib."
    for before, after in (("errors", "geometry"), ("geometry", "radiograph"), ("radiograph", "mrml"),
                          ("mrml", "logic"), ("compat", "logic")):
        assert position[prefix + before] < position[prefix + after], (before, after, order)


def test_the_slider_default_is_the_lung_stage_default(entry_module):
    from XrayRibLungReconLib.lungs3d import LungOptions

    assert entry_module.DEFAULT_REDUCTION == LungOptions().reduction
    assert entry_module.XrayRibLungReconParameterNode.reduction == LungOptions().reduction
