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
import qt
import slicer
import vtk
from slicer import (
    vtkMRMLMarkupsCurveNode,
    vtkMRMLMarkupsFiducialNode,
    vtkMRMLModelNode,
    vtkMRMLScalarVolumeNode,
    vtkMRMLSegmentationNode,
    vtkMRMLTableNode,
)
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
DEFAULT_REDUCTION = 0.8  # lung polygon reduction fraction: lungs3d.LungOptions.reduction (learned on a sweep)
BORDER_UPDATE_DELAY_MS = 150  # the B-spline borders follow moving points after this pause
REFINE_DELAY_MS = 100  # the lungs follow the reduction slider after this pause
CONTRAST_DELAY_MS = 40  # the local contrast aid follows the cursor after this pause
POINT_EVENTS = (
    slicer.vtkMRMLMarkupsNode.PointPositionDefinedEvent,
    slicer.vtkMRMLMarkupsNode.PointModifiedEvent,
    slicer.vtkMRMLMarkupsNode.PointRemovedEvent,
)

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
            "lateral chest radiograph. Work top to bottom: place both images in a common 3D image frame (PA in "
            "the coronal plane, lateral in the sagittal plane); segment the lung fields and the ribs on the PA "
            "image (correct any segment in the Segment Editor); measure the ribs; click the rib cage's rear "
            "(P1, P2, ...) and front (A) borders on the lateral image, with a local contrast aid at the cursor; "
            "reconstruct the rib cage from half-torus templates and the lungs inside it, smoothing them with "
            "the polygon-reduction slider; and reconstruct an approximate volume from the two views, clipped to "
            "the lungs and volume-rendered."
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
    """The module's settings and the nodes of every stage, saved with the scene.

    paVolume, lateralVolume - the two radiographs (single-slice scalar volumes).
    lateralOffsetMm - vertical offset (mm) of the lateral exposure relative to the PA one.
    commonSpacingMm - pixel spacing (mm) both images are resampled to; 0 = automatic.
    lungSegmentation - lung fields (segments lung_left, lung_right) on the PA image.
    ribSeeds - one point per rib on the PA image (L<n> / R<n>); ribSegmentation - one segment per rib.
    ribTable - rib measurements (Sr, R in mm).
    lateralPoints - rear (P<n>) and front (A<n>) border points on the lateral image;
    rearBorder, frontBorder - the B-spline borders through them.
    localContrast, contrastWindowMm - the contrast aid around the cursor on the lateral image.
    ribModel, ribInterior - the 3D rib cage and its interior points (input of the lung stage).
    leftLungModel, rightLungModel - the 3D lungs; reduction - their polygon reduction fraction.
    voxelMm, volume, clippedVolume - the two-view volume and its copy clipped to the lungs.
    keepIntermediateResults - add the outputs of intermediate stages to the scene.
    """

    # typing.Optional (= typing.Union), not "X | None": Slicer's parameterNodeWrapper
    # recognises typing.Union only (a PEP 604 union is types.UnionType on Python < 3.14).
    paVolume: Optional[vtkMRMLScalarVolumeNode]  # noqa: UP007, UP045
    lateralVolume: Optional[vtkMRMLScalarVolumeNode]  # noqa: UP007, UP045
    lateralOffsetMm: Annotated[float, WithinRange(-200.0, 200.0)] = 0.0
    commonSpacingMm: Annotated[float, WithinRange(0.0, 10.0)] = 0.0
    lungSegmentation: Optional[vtkMRMLSegmentationNode]  # noqa: UP007, UP045
    ribSeeds: Optional[vtkMRMLMarkupsFiducialNode]  # noqa: UP007, UP045
    ribSegmentation: Optional[vtkMRMLSegmentationNode]  # noqa: UP007, UP045
    ribTable: Optional[vtkMRMLTableNode]  # noqa: UP007, UP045
    lateralPoints: Optional[vtkMRMLMarkupsFiducialNode]  # noqa: UP007, UP045
    rearBorder: Optional[vtkMRMLMarkupsCurveNode]  # noqa: UP007, UP045
    frontBorder: Optional[vtkMRMLMarkupsCurveNode]  # noqa: UP007, UP045
    localContrast: bool = True
    contrastWindowMm: Annotated[float, WithinRange(5.0, 100.0)] = 30.0
    ribModel: Optional[vtkMRMLModelNode]  # noqa: UP007, UP045
    ribInterior: Optional[vtkMRMLModelNode]  # noqa: UP007, UP045
    leftLungModel: Optional[vtkMRMLModelNode]  # noqa: UP007, UP045
    rightLungModel: Optional[vtkMRMLModelNode]  # noqa: UP007, UP045
    reduction: Annotated[float, WithinRange(0.0, 0.99)] = DEFAULT_REDUCTION
    voxelMm: Annotated[float, WithinRange(0.5, 5.0)] = 1.0
    volume: Optional[vtkMRMLScalarVolumeNode]  # noqa: UP007, UP045
    clippedVolume: Optional[vtkMRMLScalarVolumeNode]  # noqa: UP007, UP045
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
        self._observedPointsNode = None
        self._lastReduction = None
        self._contrastNode = None
        self._contrastCentre = None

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

        # These connections ensure that we update parameter node when scene is closed
        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.StartCloseEvent, self.onSceneStartClose)
        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.EndCloseEvent, self.onSceneEndClose)

        # One button per stage
        self.ui.applyButton.connect("clicked(bool)", self.onApplyButton)
        self.ui.segmentLungsButton.connect("clicked(bool)", self.onSegmentLungsButton)
        self.ui.proposeSeedsButton.connect("clicked(bool)", self.onProposeSeedsButton)
        self.ui.segmentRibsButton.connect("clicked(bool)", self.onSegmentRibsButton)
        self.ui.measureRibsButton.connect("clicked(bool)", self.onMeasureRibsButton)
        self.ui.proposePointsButton.connect("clicked(bool)", self.onProposePointsButton)
        self.ui.fitBordersButton.connect("clicked(bool)", self.onFitBordersButton)
        self.ui.reconstructRibsButton.connect("clicked(bool)", self.onReconstructRibsButton)
        self.ui.reconstructLungsButton.connect("clicked(bool)", self.onReconstructLungsButton)
        self.ui.reconstructVolumeButton.connect("clicked(bool)", self.onReconstructVolumeButton)

        # Markups point picking: the place widgets follow the selected point lists
        self.ui.ribSeedsSelector.connect("currentNodeChanged(vtkMRMLNode*)", self.ui.ribSeedsPlaceWidget.setCurrentNode)
        self.ui.lateralPointsSelector.connect("currentNodeChanged(vtkMRMLNode*)",
                                              self.ui.lateralPointsPlaceWidget.setCurrentNode)

        # Debounced updates: the B-spline borders while points move, the lungs while the slider moves,
        # the local contrast aid while the cursor moves.
        self._bordersTimer = _singleShotTimer(BORDER_UPDATE_DELAY_MS, self.updateBordersFromPoints)
        self._refineTimer = _singleShotTimer(REFINE_DELAY_MS, self.refineLungsFromSlider)
        self._contrastTimer = _singleShotTimer(CONTRAST_DELAY_MS, self.updateLocalContrast)
        crosshair = slicer.mrmlScene.GetFirstNodeByClass("vtkMRMLCrosshairNode")
        if crosshair is not None:
            self.addObserver(crosshair, slicer.vtkMRMLCrosshairNode.CursorPositionModifiedEvent, self.onCursorMoved)

        self.ui.progressBar.setVisible(False)
        self.ui.statusLabel.text = ""

        # Make sure parameter node is initialized (needed for module reload)
        self.initializeParameterNode()

    def cleanup(self) -> None:
        """Called when the application closes and the module widget is destroyed."""
        for timer in (getattr(self, name, None) for name in ("_bordersTimer", "_refineTimer", "_contrastTimer")):
            if timer is not None:
                timer.stop()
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
            self.removeObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._onParameterNodeModified)
        self._hideLocalContrast()

    def onSceneStartClose(self, caller, event) -> None:
        """Called just before the scene is closed."""
        # Parameter node will be reset, do not use it anymore
        self.setParameterNode(None)
        self._contrastNode = None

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
            self.removeObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._onParameterNodeModified)
        self._parameterNode = inputParameterNode
        if self._parameterNode:
            # Note: in the .ui file, a Qt dynamic property called "SlicerParameterName" is set on each
            # ui element that needs connection.
            self._parameterNodeGuiTag = self._parameterNode.connectGui(self.ui)
            self.addObserver(self._parameterNode, vtk.vtkCommand.ModifiedEvent, self._onParameterNodeModified)
            self._lastReduction = self._parameterNode.reduction
            self._onParameterNodeModified()

    def _onParameterNodeModified(self, caller=None, event=None) -> None:
        self._checkCanApply()
        self._observePoints(self._parameterNode.lateralPoints if self._parameterNode else None)
        if self._parameterNode and self._parameterNode.reduction != self._lastReduction:
            self._lastReduction = self._parameterNode.reduction
            self._refineTimer.start()  # debounced: only the last slider position is computed

    def _checkCanApply(self, caller=None, event=None) -> None:
        """Enable each stage's button when its inputs exist; the tooltip says what is missing."""
        p = self._parameterNode
        if p is None:
            ok, message = False, _("No parameter node.")
        else:
            ok, message = self.logic.validateInputs(p.paVolume, p.lateralVolume)
        self.ui.applyButton.enabled = ok
        self.ui.applyButton.toolTip = message or _(
            "Resample both radiographs to one spacing and place the PA image in the coronal plane and the "
            "lateral image in the sagittal plane of the common image frame.")
        placed = ok and self.logic.imageFrameFromNode(p.paVolume) is not None
        needs = {
            self.ui.segmentLungsButton: (placed, _("Place the pair in the image frame first.")),
            self.ui.proposeSeedsButton: (placed, _("Place the pair in the image frame first.")),
            self.ui.segmentRibsButton: (placed and p.ribSeeds is not None, _("Select or place rib seeds.")),
            self.ui.measureRibsButton: (placed and p.ribSegmentation is not None, _("Segment the ribs first.")),
            self.ui.proposePointsButton: (placed, _("Place the pair in the image frame first.")),
            self.ui.fitBordersButton: (placed and p.lateralPoints is not None, _("Select or place border points.")),
            self.ui.reconstructRibsButton: (placed and p.ribSegmentation is not None and p.lateralPoints is not None,
                                            _("Segment the ribs and place the lateral border points first.")),
            self.ui.reconstructLungsButton: (placed and p.lungSegmentation is not None and p.ribInterior is not None,
                                             _("Segment the lung fields and reconstruct the rib cage first.")),
            self.ui.reconstructVolumeButton: (placed and p.leftLungModel is not None and p.rightLungModel is not None,
                                              _("Reconstruct the lungs first.")),
        }
        for button, (enabled, reason) in needs.items():
            button.enabled = bool(enabled)
            if not enabled:
                button.toolTip = reason

    # --- progress and messages ---------------------------------------------------------------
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

    def _runStage(self, button, errorMessage: str, function) -> None:
        """Run one stage: button disabled while it runs, errors shown, the button state restored."""
        buttonText = button.text
        button.enabled = False
        button.text = _("Working...")
        try:
            with slicer.util.tryWithErrorDisplay(errorMessage, waitCursor=True):
                ensurePythonPackages(self.resourcePath("requirements.txt"))
                function()
        finally:
            button.text = buttonText
            self.ui.progressBar.setVisible(False)
            self._checkCanApply()

    # --- stage 0: the image frame ---------------------------------------------------------------
    def onApplyButton(self) -> None:
        """Run processing when user clicks "Place in image frame" button."""
        parameterNode = self._parameterNode

        def place():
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

        # ensurePythonPackages and tryWithErrorDisplay run inside _runStage
        self._runStage(self.ui.applyButton, _("Failed to place the radiographs in the image frame."), place)

    # --- stages 1-2: lung fields and ribs on the PA image ---------------------------------------
    def onSegmentLungsButton(self) -> None:
        p = self._parameterNode

        def segment():
            p.lungSegmentation, _result = self.logic.segmentLungFields(p.paVolume, p.lungSegmentation)

        self._runStage(self.ui.segmentLungsButton, _("Failed to segment the lung fields."), segment)

    def onProposeSeedsButton(self) -> None:
        p = self._parameterNode

        def propose():
            p.ribSeeds, _seeds = self.logic.proposeRibSeeds(p.paVolume, p.lungSegmentation, p.ribSeeds)

        self._runStage(self.ui.proposeSeedsButton, _("Failed to propose rib seeds."), propose)

    def onSegmentRibsButton(self) -> None:
        p = self._parameterNode

        def segment():
            p.ribSegmentation, _masks = self.logic.segmentRibs(p.paVolume, p.ribSeeds, p.lungSegmentation,
                                                               p.ribSegmentation)

        self._runStage(self.ui.segmentRibsButton, _("Failed to segment the ribs."), segment)

    def onMeasureRibsButton(self) -> None:
        p = self._parameterNode

        def measure():
            p.ribTable, result = self.logic.measureRibs(p.ribSegmentation, p.paVolume, p.ribTable)
            if result.spacings_px:
                self.ui.statusLabel.text = _("{count} ribs measured, mean rib spacing {rbar:.1f} mm.").format(
                    count=len(result.ribs), rbar=result.rbar_mm)

        self._runStage(self.ui.measureRibsButton, _("Failed to measure the ribs."), measure)

    # --- stage 3: lateral borders ----------------------------------------------------------------
    def onProposePointsButton(self) -> None:
        p = self._parameterNode

        def propose():
            measurements = None
            if p.ribSegmentation is not None:
                measurements = self.logic.measureRibs(p.ribSegmentation, p.paVolume, p.ribTable)[1]
            p.lateralPoints, _points = self.logic.proposeLateralPoints(p.lateralVolume, measurements, p.lateralPoints,
                                                                       p.lungSegmentation, p.paVolume)
            self.updateBordersFromPoints()

        self._runStage(self.ui.proposePointsButton, _("Failed to propose the lateral border points."), propose)

    def onFitBordersButton(self) -> None:
        self._runStage(self.ui.fitBordersButton, _("Failed to fit the rib cage borders."),
                       lambda: self.updateBordersFromPoints(raiseErrors=True))

    def _observePoints(self, pointsNode) -> None:
        """Refit the borders (debounced) whenever a lateral point is added, moved or removed."""
        if pointsNode is self._observedPointsNode:
            return
        if self._observedPointsNode is not None:
            for event in POINT_EVENTS:
                self.removeObserver(self._observedPointsNode, event, self.onLateralPointsModified)
        self._observedPointsNode = pointsNode
        if pointsNode is not None:
            for event in POINT_EVENTS:
                self.addObserver(pointsNode, event, self.onLateralPointsModified)
        self._updateNextPointLabel()

    def onLateralPointsModified(self, caller, event) -> None:
        if event == slicer.vtkMRMLMarkupsNode.PointPositionDefinedEvent:
            _labelNewPoint(caller)
        self._updateNextPointLabel()
        self._bordersTimer.start()

    def _updateNextPointLabel(self) -> None:
        node = self._observedPointsNode
        labels = [node.GetNthControlPointLabel(i) for i in range(node.GetNumberOfControlPoints())] if node else []
        self.ui.nextPointLabel.text = _nextBorderLabel(labels)

    def updateBordersFromPoints(self, raiseErrors: bool = False) -> None:
        """Fit the rear and front B-splines through the current lateral points (quietly while editing)."""
        p = self._parameterNode
        if p is None or p.lateralPoints is None or p.lateralVolume is None:
            return
        try:
            p.rearBorder, p.frontBorder, _curves = self.logic.fitLateralBorders(
                p.lateralPoints, p.lateralVolume, p.rearBorder, p.frontBorder)
        except ValueError as exc:  # while editing, too few points is normal: say what is missing
            if raiseErrors:
                raise
            self.ui.statusLabel.text = str(exc)

    # --- the local contrast aid at the cursor --------------------------------------------------
    def onCursorMoved(self, caller, event) -> None:
        p = self._parameterNode
        if p is None or not p.localContrast or p.lateralVolume is None:
            self._hideLocalContrast()
            return
        position = [0.0, 0.0, 0.0]
        if not caller.GetCursorPositionRAS(position):
            return  # the cursor is not over a view
        sliceNode = caller.GetCursorPositionXYZ([0.0, 0.0, 0.0])
        if sliceNode is None or sliceNode.GetName() != "Yellow":
            return  # the aid is for the lateral image, shown in the sagittal (Yellow) view
        self._contrastCentre = position
        self._contrastTimer.start()

    def updateLocalContrast(self) -> None:
        """Show the lateral image with its contrast stretched in a window around the cursor (Yellow view)."""
        p = self._parameterNode
        if p is None or p.lateralVolume is None or self._contrastCentre is None:
            return
        try:
            self._contrastNode = self.logic.localContrastOverlay(p.lateralVolume, self._contrastCentre,
                                                                 p.contrastWindowMm, self._contrastNode)
        except ValueError as exc:  # not placed yet, or the cursor is off the image
            self.ui.statusLabel.text = str(exc)
            return
        sliceWidget = slicer.app.layoutManager().sliceWidget("Yellow") if slicer.app.layoutManager() else None
        if sliceWidget is not None:
            composite = sliceWidget.mrmlSliceCompositeNode()
            composite.SetForegroundVolumeID(self._contrastNode.GetID())
            composite.SetForegroundOpacity(1.0)

    def _hideLocalContrast(self) -> None:
        layoutManager = slicer.app.layoutManager()
        if self._contrastNode is None or layoutManager is None or layoutManager.sliceWidget("Yellow") is None:
            return
        composite = layoutManager.sliceWidget("Yellow").mrmlSliceCompositeNode()
        if composite.GetForegroundVolumeID() == self._contrastNode.GetID():
            composite.SetForegroundVolumeID(None)

    # --- stages 4-6: 3D ------------------------------------------------------------------------
    def onReconstructRibsButton(self) -> None:
        p = self._parameterNode

        def reconstruct():
            p.ribModel, p.ribInterior, cage = self.logic.reconstructRibCage(
                p.ribSegmentation, p.paVolume, p.lateralPoints, p.lateralVolume, p.ribModel, p.ribInterior)
            if p.keepIntermediateResults:
                p.ribInterior.GetDisplayNode().SetVisibility(True)
            self.ui.statusLabel.text = _("{count} ribs reconstructed in 3D.").format(count=len(cage.meshes))

        self._runStage(self.ui.reconstructRibsButton, _("Failed to reconstruct the rib cage."), reconstruct)

    def onReconstructLungsButton(self) -> None:
        p = self._parameterNode

        def reconstruct():
            p.leftLungModel, p.rightLungModel, lungs = self.logic.reconstructLungs(
                p.lungSegmentation, p.paVolume, p.lateralVolume, p.ribInterior, p.lateralPoints,
                reduction=p.reduction, leftModelNode=p.leftLungModel, rightModelNode=p.rightLungModel)
            self.ui.statusLabel.text = _("Lungs: left {left:.0f} mL, right {right:.0f} mL.").format(
                left=lungs.volumes_ml.get("left", float("nan")), right=lungs.volumes_ml.get("right", float("nan")))

        self._runStage(self.ui.reconstructLungsButton, _("Failed to reconstruct the lungs."), reconstruct)

    def refineLungsFromSlider(self) -> None:
        """The polygon-reduction slider moved: refine the lungs again (only decimation + subdivision)."""
        if not getattr(self.logic, "lungRefiners", None):
            return
        with slicer.util.tryWithErrorDisplay(_("Failed to refine the lungs."), waitCursor=False):
            self.logic.refineLungs(self._parameterNode.reduction)

    def onReconstructVolumeButton(self) -> None:
        p = self._parameterNode

        def reconstruct():
            p.volume, p.clippedVolume = self.logic.reconstructVolume(
                p.paVolume, p.lateralVolume, [p.leftLungModel, p.rightLungModel], voxelMm=p.voxelMm,
                volumeNode=p.volume, clippedNode=p.clippedVolume)
            slicer.util.resetThreeDViews()

        self._runStage(self.ui.reconstructVolumeButton, _("Failed to reconstruct the volume."), reconstruct)

    def onReload(self) -> None:
        """Reload the Lib submodules (dependencies first), then the module itself."""
        for name in libModulesInReloadOrder():
            importlib.reload(sys.modules[name])
        if LIB_PACKAGE in sys.modules:
            importlib.reload(sys.modules[LIB_PACKAGE])
        super().onReload()


def _singleShotTimer(delayMs: int, callback):
    timer = qt.QTimer()
    timer.setSingleShot(True)
    timer.setInterval(int(delayMs))
    timer.connect("timeout()", callback)
    return timer


def _nextBorderLabel(labels) -> str:
    """The label the next lateral point gets: the first missing P<n> (ribs 1-12), then A."""
    taken = set(labels)
    for number in range(1, 13):
        if f"P{number}" not in taken:
            return f"P{number}"
    return "A"


def _labelNewPoint(node) -> None:
    """Give the point just placed the next border label, unless the user already named it."""
    index = node.GetNumberOfControlPoints() - 1
    if index < 0:
        return
    label = node.GetNthControlPointLabel(index)
    if label and not label.startswith(node.GetName()):
        return
    others = [node.GetNthControlPointLabel(i) for i in range(index)]
    node.SetNthControlPointLabel(index, _nextBorderLabel(others))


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
        self.setUp()
        self.test_pipelineOnSamplePair()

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


    def test_pipelineOnSamplePair(self):
        """Every stage on the sample pair, from its true rib masks and border points (skipped without them)."""
        dataDir = _sampleDataDirectory()
        truth = os.path.join(dataDir or "", "truth")
        if dataDir is None or not os.path.isdir(os.path.join(truth, "ribs")):
            self.delayDisplay("Sample pair not found: pipeline test skipped")
            return
        from XrayRibLungReconLib import mrml
        from XrayRibLungReconLib.points import read_points_csv
        from XrayRibLungReconLib.ribs import load_rib_masks

        logic = XrayRibLungReconLogic()
        paNode, lateralNode, frame = logic.loadRadiographPair(
            os.path.join(dataDir, SAMPLE_FILES["PA"]), os.path.join(dataDir, SAMPLE_FILES["lateral"]))
        lungs, _result = logic.segmentLungFields(paNode)
        ribs = mrml.masksToSegmentationNode(load_rib_masks(os.path.join(truth, "ribs"), frame.pa_shape), paNode)
        points = mrml.pointsToMarkupsNode(read_points_csv(os.path.join(truth, "lateral_points.csv")), frame,
                                          "lateral", slicer.mrmlScene, "Lateral points")
        self.delayDisplay("Reconstructing the rib cage")
        cage, interior, ribCage = logic.reconstructRibCage(ribs, paNode, points, lateralNode)
        self.assertGreaterEqual(len(ribCage.meshes), 20)
        self.delayDisplay("Reconstructing the lungs")
        left, right, lungModels = logic.reconstructLungs(lungs, paNode, lateralNode, interior, points)
        for side in ("left", "right"):
            self.assertGreater(lungModels.volumes_ml[side], 200.0)
        volume, clipped = logic.reconstructVolume(paNode, lateralNode, [left, right], voxelMm=3.0)
        clippedArray = slicer.util.arrayFromVolume(clipped)
        self.assertTrue(0.0 < float((clippedArray != 0).mean()) < 0.6)
        self.delayDisplay("Pipeline test passed")


def _ijkToRas(volumeNode):
    matrix = vtk.vtkMatrix4x4()
    volumeNode.GetIJKToRASMatrix(matrix)
    return matrix
