"""3D Slicer scripted module: the rib cage and lungs from a PA and a lateral chest radiograph.

This file is the thin Slicer layer (module description, sample data, parameter
node, widget, self-test). All computation lives in ``XrayRibLungReconLib``, which
also runs outside Slicer.
"""

import hashlib
import importlib
import logging
import os
import pathlib
import sys
from typing import Annotated, Optional

import numpy as np
import slicer
import vtk
from slicer import vtkMRMLScalarVolumeNode
from slicer.i18n import tr as _
from slicer.i18n import translate
from slicer.parameterNodeWrapper import WithinRange, parameterNodeWrapper
from slicer.ScriptedLoadableModule import (
    ScriptedLoadableModule,
    ScriptedLoadableModuleTest,
    ScriptedLoadableModuleWidget,
)
from slicer.util import VTKObservationMixin

from XrayRibLungReconLib.logic import VIEW_ATTRIBUTE, XrayRibLungReconLogic

MODULE_NAME = "XrayRibLungRecon"
LIB_PACKAGE = "XrayRibLungReconLib"
HOMEPAGE = "https://github.com/xrayriblungrecon/SlicerXrayRibLungRecon"
SAMPLE_FILES = {"PA": "XrayRibLungRecon-PA.nrrd", "lateral": "XrayRibLungRecon-Lateral.nrrd"}

#
# XrayRibLungRecon
#


class XrayRibLungRecon(ScriptedLoadableModule):
    """Uses ScriptedLoadableModule base class, available at:
    https://github.com/Slicer/Slicer/blob/main/Base/Python/slicer/ScriptedLoadableModule.py
    """

    def __init__(self, parent):
        ScriptedLoadableModule.__init__(self, parent)
        self.parent.title = _("X-ray Rib & Lung Reconstruction")
        # The folder of LungCTAnalyzer (Chest Imaging Platform extension)
        self.parent.categories = [translate("qSlicerAbstractCoreModule", "Chest Imaging Platform")]
        self.parent.dependencies = []
        self.parent.contributors = ["XrayRibLungRecon developers"]
        self.parent.helpText = _(
            "Patient-specific 3D model of the rib cage and the lungs from one posterior-anterior (PA) and one "
            "lateral chest radiograph. This first step places both images in a common 3D image frame: the PA "
            "image in the coronal plane and the lateral image in the sagittal plane, resampled to one pixel "
            "spacing with their rows aligned."
        )
        self.parent.helpText += "<p>" + _(
            'See the <a href="{url}">module documentation</a> for a tutorial and the Python API.'
        ).format(url=HOMEPAGE) + "</p>"
        self.parent.helpText += "<p>" + _(
            "Method: C. Koehler, T. Wischgoll, \"Knowledge-Assisted Reconstruction of the Human Rib Cage and "
            "Lungs\", IEEE Computer Graphics and Applications 30(1):17-29, 2010."
        ) + "</p>"
        self.parent.acknowledgementText = _(
            "Developed by the XrayRibLungRecon developers as an open-source implementation of the method of "
            "C. Koehler and T. Wischgoll (IEEE Computer Graphics and Applications, 2010). Built on the 3D Slicer "
            "scripted module template by Jean-Christophe Fillion-Robin (Kitware), Andras Lasso (PerkLab) and "
            "Steve Pieper (Isomics)."
        )

        # Additional initialization step after application startup is complete
        slicer.app.connect("startupCompleted()", registerSampleData)


#
# Register sample data sets in Sample Data module
#


def _sampleDataDirectory():
    """Folder holding the sample pair: the extension's top-level ``Resources/SampleData``
    in a source checkout, or ``Resources/SampleData`` next to this file when packaged."""
    moduleDir = os.path.dirname(os.path.abspath(__file__))
    for candidate in (
        os.path.join(moduleDir, "..", "Resources", "SampleData"),
        os.path.join(moduleDir, "Resources", "SampleData"),
    ):
        if all(os.path.isfile(os.path.join(candidate, name)) for name in SAMPLE_FILES.values()):
            return os.path.normpath(candidate)
    return None


def registerSampleData():
    """Add the synthetic PA + lateral pair to the Sample Data module (local files, no download)."""
    import SampleData

    dataDir = _sampleDataDirectory()
    if dataDir is None:
        logging.debug("XrayRibLungRecon: sample data files not found; sample data not registered")
        return
    category = MODULE_NAME
    if hasattr(SampleData.SampleDataLogic, "registerCustomSampleDataCategory"):  # Slicer >= 5.12
        try:
            SampleData.SampleDataLogic.registerCustomSampleDataCategory(category, title=_("X-ray Rib & Lung"))
        except TypeError as exc:  # a different signature: the category still works without a title
            logging.debug(f"XrayRibLungRecon: sample data category title not set ({exc})")

    fileNames = [SAMPLE_FILES["PA"], SAMPLE_FILES["lateral"]]
    paths = [os.path.join(dataDir, name) for name in fileNames]
    checksums = []
    for path in paths:
        with open(path, "rb") as handle:
            checksums.append("SHA256:" + hashlib.sha256(handle.read()).hexdigest())
    thumbnail = os.path.join(dataDir, "XrayRibLungRecon-PA.png")
    if not os.path.isfile(thumbnail):
        moduleDir = os.path.dirname(os.path.abspath(__file__))
        thumbnail = os.path.join(moduleDir, "Resources", "Icons", "XrayRibLungRecon.png")
    SampleData.SampleDataLogic.registerCustomSampleDataSource(
        # Category and sample name displayed in Sample Data module
        category=category,
        sampleName="XrayRibLungReconChestPair",
        # Thumbnail (260 x 280 picture of the PA sample; the module icon if it is missing)
        thumbnailFileName=thumbnail,
        # Local files, given as file:// URIs so that nothing is downloaded
        uris=[pathlib.Path(path).as_uri() for path in paths],
        fileNames=fileNames,
        checksums=checksums,
        # These node names will be used when the data set is loaded
        nodeNames=["XrayRibLungRecon-PA", "XrayRibLungRecon-Lateral"],
        loadFileType=["VolumeFile", "VolumeFile"],
    )


#
# Python dependencies (installed on first Apply, never at import)
#


def _missingRequirements(requirementsPath):
    """Requirement lines of ``requirementsPath`` that the running Python does not satisfy."""
    from importlib import metadata

    missing = []
    with open(requirementsPath) as handle:
        lines = [line.split("#", 1)[0].strip() for line in handle]
    for line in lines:
        if not line or line.startswith("-"):
            continue
        try:
            from packaging.requirements import Requirement

            requirement = Requirement(line)
            name, specifier = requirement.name, requirement.specifier
        except ImportError:
            name, specifier = line.split(">")[0].split("=")[0].split("<")[0].strip(), None
        try:
            version = metadata.version(name)
        except metadata.PackageNotFoundError:
            missing.append(line)
            continue
        if specifier is not None and not specifier.contains(version, prereleases=True):
            missing.append(line)
    return missing


def ensurePythonPackages(requirementsPath):
    """Make sure the packages of ``Resources/requirements.txt`` (scikit-image) are installed.

    Slicer >= 5.12: ``slicer.packaging.pip_ensure`` (asks the user, installs, offers a
    restart). Older Slicer: ask with ``confirmOkCancelDisplay``, then ``pip_install``.
    Raises ``RuntimeError`` if the user declines.
    """
    for moduleName in ("slicer.packaging", "slicer.pydeps"):
        try:
            packaging = importlib.import_module(moduleName)
        except ImportError:
            continue
        if hasattr(packaging, "pip_ensure") and hasattr(packaging, "load_requirements"):
            packaging.pip_ensure(packaging.load_requirements(requirementsPath), requester=MODULE_NAME)
            return
    missing = _missingRequirements(requirementsPath)
    if not missing:
        return
    if not slicer.util.confirmOkCancelDisplay(
        _("X-ray Rib & Lung Reconstruction needs these Python packages, which are not installed yet:\n\n"
          "{packages}\n\nInstall them now? This may take a few minutes.").format(packages="\n".join(missing)),
        windowTitle=_("Install Python packages"),
    ):
        raise RuntimeError(_("Required Python packages are not installed: {packages}").format(
            packages=", ".join(missing)))
    slicer.util.pip_install(missing)


#
# XrayRibLungReconParameterNode
#


@parameterNodeWrapper
class XrayRibLungReconParameterNode:
    """The module's settings, saved with the scene.

    paVolume - the posterior-anterior radiograph (single-slice scalar volume).
    lateralVolume - the lateral radiograph (single-slice scalar volume).
    lateralOffsetMm - vertical offset (mm) of the lateral exposure relative to the PA one.
    commonSpacingMm - pixel spacing (mm) both images are resampled to; 0 = automatic
        (the coarser of the two images' finest spacing).
    keepIntermediateResults - add the outputs of intermediate stages to the scene.
    """

    # typing.Optional (= typing.Union), not "X | None": Slicer's parameterNodeWrapper
    # recognises typing.Union only (a PEP 604 union is types.UnionType on Python < 3.14).
    paVolume: Optional[vtkMRMLScalarVolumeNode]  # noqa: UP007, UP045
    lateralVolume: Optional[vtkMRMLScalarVolumeNode]  # noqa: UP007, UP045
    lateralOffsetMm: Annotated[float, WithinRange(-200.0, 200.0)] = 0.0
    commonSpacingMm: Annotated[float, WithinRange(0.0, 10.0)] = 0.0
    keepIntermediateResults: bool = False


#
# XrayRibLungReconWidget
#


class XrayRibLungReconWidget(ScriptedLoadableModuleWidget, VTKObservationMixin):
    """Uses ScriptedLoadableModuleWidget base class, available at:
    https://github.com/Slicer/Slicer/blob/main/Base/Python/slicer/ScriptedLoadableModule.py
    """

    def __init__(self, parent=None) -> None:
        """Called when the user opens the module the first time and the widget is initialized."""
        ScriptedLoadableModuleWidget.__init__(self, parent)
        VTKObservationMixin.__init__(self)  # needed for parameter node observation
        self.logic = None
        self._parameterNode = None
        self._parameterNodeGuiTag = None

    def setup(self) -> None:
        """Called when the user opens the module the first time and the widget is initialized."""
        ScriptedLoadableModuleWidget.setup(self)

        # Load widget from .ui file (created by Qt Designer).
        uiWidget = slicer.util.loadUI(self.resourcePath("UI/XrayRibLungRecon.ui"))
        self.layout.addWidget(uiWidget)
        self.ui = slicer.util.childWidgetVariables(uiWidget)

        # Set scene in MRML widgets. The top-level qMRMLWidget's "mrmlSceneChanged(vtkMRMLScene*)"
        # signal is connected in the .ui file to each MRML widget's "setMRMLScene(vtkMRMLScene*)" slot.
        uiWidget.setMRMLScene(slicer.mrmlScene)

        # Create logic class. Logic implements all computations that should be possible to run
        # in batch mode, without a graphical user interface.
        self.logic = XrayRibLungReconLogic()
        self.logic.progressCallback = self.onLogicProgress
        self.logic.logCallback = self.onLogicLog

        # Connections

        # These connections ensure that we update parameter node when scene is closed
        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.StartCloseEvent, self.onSceneStartClose)
        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.EndCloseEvent, self.onSceneEndClose)

        # Buttons
        self.ui.applyButton.connect("clicked(bool)", self.onApplyButton)

        self.ui.progressBar.setVisible(False)
        self.ui.statusLabel.text = ""

        # Make sure parameter node is initialized (needed for module reload)
        self.initializeParameterNode()

    def cleanup(self) -> None:
        """Called when the application closes and the module widget is destroyed."""
        self.removeObservers()

    def enter(self) -> None:
        """Called each time the user opens this module."""
        # Make sure parameter node exists and observed
        self.initializeParameterNode()

    def exit(self) -> None:
        """Called each time the user opens a different module."""
        # Do not react to parameter node changes (GUI will be updated when the user enters into the module)
        if self._parameterNode:
            self._parameterNode.disconnectGui(self._parameterNodeGuiTag)
            self._parameterNodeGuiTag = None
            self.removeObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._checkCanApply)

    def onSceneStartClose(self, caller, event) -> None:
        """Called just before the scene is closed."""
        # Parameter node will be reset, do not use it anymore
        self.setParameterNode(None)

    def onSceneEndClose(self, caller, event) -> None:
        """Called just after the scene is closed."""
        # If this module is shown while the scene is closed then recreate a new parameter node immediately
        if self.parent.isEntered:
            self.initializeParameterNode()

    def initializeParameterNode(self) -> None:
        """Ensure parameter node exists and observed."""
        # Parameter node stores all user choices in parameter values, node selections, etc.
        # so that when the scene is saved and reloaded, these settings are restored.
        self.setParameterNode(XrayRibLungReconParameterNode(self.logic.getParameterNode()))

        # Select default input nodes if nothing is selected yet to save a few clicks for the user
        if not self._parameterNode.paVolume or not self._parameterNode.lateralVolume:
            paNode, lateralNode = _guessInputVolumes()
            if not self._parameterNode.paVolume and paNode and paNode is not self._parameterNode.lateralVolume:
                self._parameterNode.paVolume = paNode
            if (not self._parameterNode.lateralVolume and lateralNode
                    and lateralNode is not self._parameterNode.paVolume):
                self._parameterNode.lateralVolume = lateralNode

    def setParameterNode(self, inputParameterNode: XrayRibLungReconParameterNode | None) -> None:
        """Set and observe parameter node.

        Observation is needed because when the parameter node is changed then the GUI must be updated immediately.
        """
        if self._parameterNode:
            self._parameterNode.disconnectGui(self._parameterNodeGuiTag)
            self.removeObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._checkCanApply)
        self._parameterNode = inputParameterNode
        if self._parameterNode:
            # Note: in the .ui file, a Qt dynamic property called "SlicerParameterName" is set on each
            # ui element that needs connection.
            self._parameterNodeGuiTag = self._parameterNode.connectGui(self.ui)
            self.addObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._checkCanApply)
            self._checkCanApply()

    def _checkCanApply(self, caller=None, event=None) -> None:
        if self._parameterNode is None:
            ok, message = False, _("No parameter node.")
        else:
            ok, message = self.logic.validateInputs(self._parameterNode.paVolume, self._parameterNode.lateralVolume)
        if ok:
            self.ui.applyButton.toolTip = _(
                "Resample both radiographs to one spacing and place the PA image in the coronal plane and the "
                "lateral image in the sagittal plane of the common image frame."
            )
            self.ui.applyButton.enabled = True
        else:
            self.ui.applyButton.toolTip = message
            self.ui.applyButton.enabled = False

    def onLogicProgress(self, fraction: float, message: str) -> None:
        """Show the logic's progress in the progress bar, the status label and the status bar."""
        self.ui.progressBar.setVisible(True)
        self.ui.progressBar.value = int(round(100 * fraction))
        self.ui.statusLabel.text = message
        slicer.util.showStatusMessage(message)
        slicer.app.processEvents()

    def onLogicLog(self, message: str) -> None:
        """Show a message of the logic (e.g. a warning about a guessed pixel spacing)."""
        self.ui.statusLabel.text = message
        slicer.util.showStatusMessage(message, 5000)

    def onApplyButton(self) -> None:
        """Run processing when user clicks "Place in image frame" button."""
        parameterNode = self._parameterNode
        buttonText = self.ui.applyButton.text
        self.ui.applyButton.enabled = False
        self.ui.applyButton.text = _("Working...")
        try:
            with slicer.util.tryWithErrorDisplay(_("Failed to place the radiographs in the image frame."),
                                                 waitCursor=True):
                ensurePythonPackages(self.resourcePath("requirements.txt"))
                commonSpacingMm = parameterNode.commonSpacingMm if parameterNode.commonSpacingMm > 0 else None
                paNode, lateralNode, frame = self.logic.placeVolumeNodePair(
                    parameterNode.paVolume,
                    parameterNode.lateralVolume,
                    lateralOffsetMm=parameterNode.lateralOffsetMm,
                    commonSpacingMm=commonSpacingMm,
                )
                # the next stages work on the placed images (resampled ones are new nodes)
                parameterNode.paVolume = paNode
                parameterNode.lateralVolume = lateralNode
                _showPair(paNode, lateralNode)
                self.ui.statusLabel.text = _(
                    "Placed in the image frame: {spacing:g} mm spacing, PA {paWidth} x {paHeight} px, "
                    "lateral {lateralWidth} x {lateralHeight} px."
                ).format(spacing=frame.spacing_mm, paWidth=frame.pa_shape[1], paHeight=frame.pa_shape[0],
                         lateralWidth=frame.lateral_shape[1], lateralHeight=frame.lateral_shape[0])
        finally:
            self.ui.applyButton.text = buttonText
            self.ui.progressBar.setVisible(False)
            self._checkCanApply()

    def onReload(self) -> None:
        """Reload the Lib submodules (dependencies first), then the module itself."""
        for name in libModulesInReloadOrder():
            importlib.reload(sys.modules[name])
        if LIB_PACKAGE in sys.modules:
            importlib.reload(sys.modules[LIB_PACKAGE])
        super().onReload()


def libModulesInReloadOrder():
    """Names of the loaded ``XrayRibLungReconLib`` submodules, each after the Lib modules it uses."""
    loaded = sorted(name for name in sys.modules if name.startswith(LIB_PACKAGE + "."))
    loadedSet = set(loaded)

    def dependencies(name):
        found = set()
        for value in vars(sys.modules[name]).values():
            try:
                owner = value.__name__ if isinstance(value, type(sys)) else getattr(value, "__module__", None)
            except Exception:  # objects with unusual attribute access
                continue
            if isinstance(owner, str) and owner in loadedSet and owner != name:
                found.add(owner)
        return sorted(found)

    ordered, visiting, done = [], set(), set()

    def visit(name):
        if name in done or name in visiting:
            return
        visiting.add(name)
        for dependency in dependencies(name):
            visit(dependency)
        visiting.discard(name)
        done.add(name)
        ordered.append(name)

    for name in loaded:
        visit(name)
    return ordered


def _guessInputVolumes():
    """(PA, lateral) volume nodes in the scene, recognised by the view attribute or the node name."""
    paNode = lateralNode = None
    for node in slicer.util.getNodesByClass("vtkMRMLScalarVolumeNode"):
        if node.IsA("vtkMRMLLabelMapVolumeNode"):
            continue
        view = (node.GetAttribute(VIEW_ATTRIBUTE) or "").lower()
        name = node.GetName() or ""
        looksLateral = view == "lateral" or (not view and "lat" in name.lower())
        looksPa = view == "pa" or (not view and ("PA" in name or "frontal" in name.lower()))
        if looksLateral:
            lateralNode = lateralNode or node
        elif looksPa:
            paNode = paNode or node
    return paNode, lateralNode


def _showPair(paNode, lateralNode):
    """Show the PA image in the coronal (green) view, the lateral in the sagittal (yellow) view, both in 3D."""
    layoutManager = slicer.app.layoutManager()
    if layoutManager is None:
        return
    for viewName, node in (("Green", paNode), ("Yellow", lateralNode)):
        sliceWidget = layoutManager.sliceWidget(viewName)
        if sliceWidget is None:
            continue
        sliceWidget.mrmlSliceCompositeNode().SetBackgroundVolumeID(node.GetID())
        sliceWidget.mrmlSliceNode().SetSliceVisible(True)
        sliceWidget.sliceLogic().FitSliceToAll()
    slicer.util.resetThreeDViews()


#
# XrayRibLungReconTest
#


class XrayRibLungReconTest(ScriptedLoadableModuleTest):
    """Short smoke test of the module (SelfTests, Reload & Test). Longer scenarios are in
    ``Testing/Python/XrayRibLungReconModuleTest.py``."""

    def setUp(self):
        """Reset the state: clear the scene."""
        slicer.mrmlScene.Clear()

    def runTest(self):
        """Run as few or as many tests as needed here."""
        self.setUp()
        self.test_placeVolumeNodePair()

    def test_placeVolumeNodePair(self):
        """Two synthetic single-slice volumes (0.5 mm and 0.4 mm) are placed in a 0.5 mm frame."""
        self.delayDisplay("Starting the test")
        rng = np.random.default_rng(0)
        # Slicer arrays are [K, J, I]: one slice, rows, columns
        paArray = rng.random((1, 96, 80)).astype(np.float32)
        lateralArray = rng.random((1, 110, 90)).astype(np.float32)
        paNode = slicer.util.addVolumeFromArray(paArray, np.diag([0.5, 0.5, 0.5, 1.0]), name="TestPA")
        lateralNode = slicer.util.addVolumeFromArray(lateralArray, np.diag([0.4, 0.4, 0.4, 1.0]), name="TestLateral")

        logic = XrayRibLungReconLogic()
        ok, message = logic.validateInputs(paNode, None)
        self.assertFalse(ok)
        self.assertIn("single view", message)

        placedPa, placedLateral, frame = logic.placeVolumeNodePair(paNode, lateralNode, lateralOffsetMm=5.0)
        self.delayDisplay("Placed the pair")

        self.assertIs(placedPa, paNode)  # already at the common spacing: placed in place
        self.assertIsNot(placedLateral, lateralNode)  # resampled: a new node, the user's one is kept
        self.assertEqual(slicer.util.arrayFromVolume(lateralNode).shape, (1, 110, 90))
        self.assertAlmostEqual(frame.spacing_mm, 0.5)
        self.assertEqual(tuple(frame.pa_shape), (96, 80))
        self.assertEqual(tuple(frame.lateral_shape), (88, 72))  # 110 x 0.4 / 0.5, 90 x 0.4 / 0.5
        np.testing.assert_allclose(
            slicer.util.arrayFromVTKMatrix(_ijkToRas(paNode)), frame.pa_ijk_to_ras(), atol=1e-9)
        np.testing.assert_allclose(
            slicer.util.arrayFromVTKMatrix(_ijkToRas(placedLateral)), frame.lateral_ijk_to_ras(), atol=1e-9)
        # Pixel (row 10, column 20) of the PA image lies at the frame's RAS point
        paRas = _ijkToRas(paNode).MultiplyPoint((20, 10, 0, 1))[:3]
        np.testing.assert_allclose(paRas, frame.pa_pixel_to_ras(10, 20), atol=1e-9)
        self.assertEqual(slicer.util.arrayFromVolume(placedLateral).shape, (1, 88, 72))
        self.delayDisplay("Test passed")


def _ijkToRas(volumeNode):
    matrix = vtk.vtkMatrix4x4()
    volumeNode.GetIJKToRASMatrix(matrix)
    return matrix
