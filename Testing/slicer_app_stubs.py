"""Stand-ins for the Slicer-app-only modules, to import and drive the entry file
XrayRibLungRecon.py headless on slicer-core: ScriptedLoadableModule base classes,
parameterNodeWrapper (fields on a real vtkMRMLScriptedModuleNode's observers), i18n and
qt.QTimer. Real widget behaviour needs real Slicer; these catch import errors, wiring
mistakes and bugs in code only Slicer runs."""

from __future__ import annotations

import importlib.util
import sys
import types
import typing
import unittest
from pathlib import Path

import pytest

from XrayRibLungReconLib.compat import ScriptedLoadableModuleLogic

MODULE_FILE = Path(__file__).resolve().parents[1] / "XrayRibLungRecon" / "XrayRibLungRecon.py"


def parameter_node_wrapper(cls):
    """Like Slicer's ``@parameterNodeWrapper``: typed fields with defaults on a wrapped MRML node;
    setting a field fires the node's ModifiedEvent; observers go to the node."""
    names = list(typing.get_type_hints(cls, include_extras=True))
    defaults = {name: cls.__dict__.get(name) for name in names}

    def __init__(self, node):
        object.__setattr__(self, "parameterNode", node)
        object.__setattr__(self, "_fields", set(names))
        for name in names:
            self.__dict__[name] = defaults[name]

    def __setattr__(self, name, value):
        if name not in self._fields:
            raise AttributeError(f"{cls.__name__} has no parameter {name}")
        self.__dict__[name] = value
        self.parameterNode.Modified()

    members = {
        "__init__": __init__,
        "__setattr__": __setattr__,
        "AddObserver": lambda self, *args: self.parameterNode.AddObserver(*args),
        "RemoveObserver": lambda self, *args: self.parameterNode.RemoveObserver(*args),
        "connectGui": lambda self, ui: "gui-tag",
        "disconnectGui": lambda self, tag: None,
    }
    return type(cls.__name__, (cls,), members)


class _WithinRange:
    def __init__(self, minimum, maximum):
        self.minimum, self.maximum = minimum, maximum


class _ScriptedLoadableModule:
    def __init__(self, parent):
        self.parent = parent


class _ScriptedLoadableModuleWidget:
    def __init__(self, parent=None):
        self.parent = parent

    def setup(self):
        pass

    def onReload(self):
        pass


class _ScriptedLoadableModuleTest(unittest.TestCase):
    def delayDisplay(self, message, requestedDelay=None, msec=None):
        pass


class _QTimer:
    """Stands in for ``qt.QTimer``: records its settings; ``start`` runs the callback at once."""

    def __init__(self):
        self.callbacks, self.interval, self.single_shot, self.active = [], 0, False, False

    def setSingleShot(self, value):
        self.single_shot = value

    def setInterval(self, value):
        self.interval = value

    def connect(self, signal, callback):
        self.callbacks.append(callback)

    def start(self):
        for callback in self.callbacks:
            callback()

    def stop(self):
        self.active = False


@pytest.fixture
def entry_module(monkeypatch, mrml_scene):
    stubs = {
        "slicer.ScriptedLoadableModule": {
            "ScriptedLoadableModule": _ScriptedLoadableModule,
            "ScriptedLoadableModuleWidget": _ScriptedLoadableModuleWidget,
            "ScriptedLoadableModuleTest": _ScriptedLoadableModuleTest,
            "ScriptedLoadableModuleLogic": ScriptedLoadableModuleLogic,
        },
        "slicer.parameterNodeWrapper": {"parameterNodeWrapper": parameter_node_wrapper, "WithinRange": _WithinRange},
        "slicer.i18n": {"tr": lambda text: text, "translate": lambda context, text: text},
        "qt": {"QTimer": _QTimer},
    }
    for name, attributes in stubs.items():
        module = types.ModuleType(name)
        module.__dict__.update(attributes)
        monkeypatch.setitem(sys.modules, name, module)
    spec = importlib.util.spec_from_file_location("XrayRibLungRecon", MODULE_FILE)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "XrayRibLungRecon", module)
    spec.loader.exec_module(module)
    return module


