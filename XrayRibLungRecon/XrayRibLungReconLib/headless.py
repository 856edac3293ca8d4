"""A minimal headless Slicer: a MRML scene plus the module logics the
project uses, built from the ``slicer-core`` wheel (no Qt, no Slicer app).

It follows the start-up order of Slicer's core application (crosshair node,
application logic, default colour nodes, module logics registered under their
Slicer module names, remote IO + data IO manager for ``.mrb`` reading) and
installs the result as ``slicer.mrmlScene`` and ``slicer.modules.<name>.logic()``,
so module code that uses those globals runs unchanged.
"""

from __future__ import annotations

import os
import types

import slicer


class _Module:
    """Stands in for ``slicer.modules.<name>``: only ``logic()``."""

    def __init__(self, logic):
        self._logic = logic

    def logic(self):
        return self._logic


class HeadlessScene:
    """A fresh ``vtkMRMLScene`` with application, colour, volumes, models, markups,
    segmentations and volume-rendering logics.

    ``cache_dir`` is the remote cache directory (needed by ``scene.ReadFromMRB``).
    Call ``install()`` to make it ``slicer.mrmlScene`` and ``close()`` to undo.
    """

    def __init__(self, cache_dir: str | os.PathLike | None = None):
        self.scene = slicer.vtkMRMLScene()

        crosshair = slicer.vtkMRMLCrosshairNode()
        crosshair.SetCrosshairName("default")
        self.scene.AddNode(crosshair)

        self.app_logic = slicer.vtkSlicerApplicationLogic()
        self.app_logic.SetMRMLScene(self.scene)
        self.app_logic.GetColorLogic().SetMRMLScene(self.scene)
        self.app_logic.GetColorLogic().AddDefaultColorNodes()

        self.color_logic = slicer.vtkMRMLColorLogic()
        self.color_logic.SetMRMLApplicationLogic(self.app_logic)
        self.color_logic.SetMRMLScene(self.scene)
        self.app_logic.SetModuleLogic("Colors", self.color_logic)

        self.logics = {"colors": self.color_logic}
        for moduleName, key, logicClass in (
            ("Volumes", "volumes", slicer.vtkSlicerVolumesLogic),
            ("Models", "models", slicer.vtkSlicerModelsLogic),
            ("Markups", "markups", slicer.vtkSlicerMarkupsLogic),
            ("Segmentations", "segmentations", slicer.vtkSlicerSegmentationsModuleLogic),
            ("VolumeRendering", "volumerendering", slicer.vtkSlicerVolumeRenderingLogic),
        ):
            logic = logicClass()
            logic.SetMRMLApplicationLogic(self.app_logic)
            logic.SetMRMLScene(self.scene)
            self.app_logic.SetModuleLogic(moduleName, logic)
            self.logics[key] = logic

        # Remote IO + data IO manager: the scene's cache manager (ReadFromMRB needs it).
        self.remote_io_logic = slicer.vtkMRMLRemoteIOLogic()
        self.remote_io_logic.SetMRMLScene(self.scene)
        self.data_io_manager_logic = slicer.vtkDataIOManagerLogic()
        self.data_io_manager_logic.SetMRMLApplicationLogic(self.app_logic)
        self.data_io_manager_logic.SetAndObserveDataIOManager(self.remote_io_logic.GetDataIOManager())
        self.remote_io_logic.AddDataIOToScene()
        if cache_dir is not None:
            os.makedirs(cache_dir, exist_ok=True)
            self.scene.GetCacheManager().SetRemoteCacheDirectory(os.fspath(cache_dir))

        self._previous = None

    def install(self) -> HeadlessScene:
        """Make this scene ``slicer.mrmlScene`` and its logics ``slicer.modules.*``."""
        self._previous = (getattr(slicer, "mrmlScene", None), getattr(slicer, "modules", None))
        slicer.mrmlScene = self.scene
        modules = types.SimpleNamespace(**{key: _Module(logic) for key, logic in self.logics.items()})
        slicer.modules = modules
        return self

    def close(self) -> None:
        """Clear the scene and restore the previous ``slicer.mrmlScene``/``slicer.modules``."""
        self.scene.Clear(1)
        if self._previous is not None:
            previousScene, previousModules = self._previous
            for name, value in (("mrmlScene", previousScene), ("modules", previousModules)):
                if value is None:
                    if hasattr(slicer, name):
                        delattr(slicer, name)
                else:
                    setattr(slicer, name, value)
            self._previous = None


class OffscreenThreeDView:
    """A 3D view of a headless scene rendered offscreen (EGL) by Slicer's own displayable
    managers: models, volume rendering, segmentations and markups, as the 3D view shows them."""

    MANAGERS = ("vtkMRMLModelDisplayableManager", "vtkMRMLVolumeRenderingDisplayableManager",
                "vtkMRMLSegmentationsDisplayableManager3D", "vtkMRMLMarkupsDisplayableManager")

    def __init__(self, headless: HeadlessScene, size=(400, 400)):
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
        import vtk

        self.window = vtk.vtkRenderWindow()
        self.window.SetOffScreenRendering(1)
        self.window.SetSize(*size)
        self.renderer = vtk.vtkRenderer()
        self.window.AddRenderer(self.renderer)
        self.interactor = vtk.vtkRenderWindowInteractor()
        self.interactor.SetRenderWindow(self.window)
        self.view_node = headless.scene.AddNewNodeByClass("vtkMRMLViewNode")
        self.view_node.SetLayoutName("1")
        self.view_node.SetBoxVisible(False)  # the box and axis labels would shrink the data on reset
        self.view_node.SetAxisLabelsVisible(False)
        factory = slicer.vtkMRMLThreeDViewDisplayableManagerFactory.GetInstance()
        factory.SetMRMLApplicationLogic(headless.app_logic)
        for name in self.MANAGERS:
            if not factory.IsDisplayableManagerRegistered(name):
                factory.RegisterDisplayableManager(name)
        self.managers = factory.InstantiateDisplayableManagers(self.renderer)
        self.managers.SetMRMLDisplayableNode(self.view_node)

    def render(self, direction=(0.0, 1.0, 0.0)):
        """RGB numpy image (rows, cols, 3) looking at the scene's content from ``direction`` (RAS)."""
        import vtk
        from vtk.util.numpy_support import vtk_to_numpy

        camera = self.renderer.GetActiveCamera()
        camera.SetFocalPoint(0.0, 0.0, 0.0)
        camera.SetPosition(*direction)
        camera.SetViewUp(0.0, 0.0, 1.0)
        self.renderer.ResetCamera()
        self.window.Render()
        grab = vtk.vtkWindowToImageFilter()
        grab.SetInput(self.window)
        grab.SetInputBufferTypeToRGB()
        grab.Update()
        image = grab.GetOutput()
        width, height, _ = image.GetDimensions()
        return vtk_to_numpy(image.GetPointData().GetScalars()).reshape(height, width, 3)[::-1].copy()

    def close(self) -> None:
        self.managers.SetMRMLDisplayableNode(None)
        self.window.Finalize()
