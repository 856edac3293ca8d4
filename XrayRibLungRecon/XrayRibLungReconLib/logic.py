"""The module logic: one public method per pipeline stage, no Qt.

Runs inside 3D Slicer (the ``XrayRibLungRecon`` module widget drives it) and in
plain Python with ``slicer-core`` once ``slicer.mrmlScene`` is set. MRML nodes in,
MRML nodes out: the pair placed in the image frame (``geometry.md``), lung fields
and ribs as segmentations (one segment each, editable in the Segment Editor),
measurements as a table, lateral border points and B-spline borders as markups,
the rib cage and lungs as models, the two-view volume and its clipped copy as
scalar volumes. Bad input raises a ``ValueError`` naming the problem.
"""

from __future__ import annotations

import json
import logging
import math
import os

import numpy as np

from . import mrml
from .compat import ScriptedLoadableModuleLogic
from .errors import InputImageError, SpacingError
from .geometry import ImageFrame, common_spacing
from .radiograph import LATERAL, PA, Radiograph, load_radiograph

__all__ = ["XrayRibLungReconLogic", "FRAME_ATTRIBUTE", "VIEW_ATTRIBUTE", "HISTORY_ATTRIBUTE"]

logger = logging.getLogger(__name__)

FRAME_ATTRIBUTE = mrml.FRAME_ATTRIBUTE
VIEW_ATTRIBUTE = mrml.VIEW_ATTRIBUTE
HISTORY_ATTRIBUTE = "XrayRibLungRecon.History"
ROTATION_ATTRIBUTE = "XrayRibLungRecon.RotationDeg"  # on the interior-points model: the cage's patient rotation
LUNG_COLORS = {"lung_left": (0.35, 0.65, 0.95), "lung_right": (0.95, 0.55, 0.35)}
RIB_COLOR = (0.93, 0.88, 0.75)


def _ribColors(masks: dict) -> dict:
    """One distinct colour per rib segment (a qualitative palette, repeated)."""
    palette = [(0.90, 0.38, 0.0), (0.99, 0.72, 0.39), (0.70, 0.67, 0.82), (0.37, 0.24, 0.60), (0.11, 0.62, 0.47),
               (0.85, 0.37, 0.01), (0.46, 0.44, 0.70), (0.91, 0.16, 0.54), (0.40, 0.65, 0.12), (0.90, 0.67, 0.01),
               (0.65, 0.46, 0.11), (0.12, 0.47, 0.71)]
    return {name: palette[index % len(palette)] for index, name in enumerate(sorted(masks))}


class XrayRibLungReconLogic(ScriptedLoadableModuleLogic):
    """Computation of the XrayRibLungRecon module, usable without the widget.

    ``progressCallback(fraction: float, message: str)`` and
    ``logCallback(message: str)`` are optional plain callables; the widget sets
    them to update its progress bar and status label.
    """

    def __init__(self, parent=None):
        ScriptedLoadableModuleLogic.__init__(self, parent)
        self.progressCallback = None
        self.logCallback = None

    # --- reporting ---------------------------------------------------------------
    def _progress(self, fraction: float, message: str) -> None:
        if self.progressCallback is not None:
            self.progressCallback(float(fraction), message)

    def _log(self, message: str, level: int = logging.INFO) -> None:
        logger.log(level, message)
        if self.logCallback is not None:
            self.logCallback(message)

    # --- input checks ------------------------------------------------------------
    @staticmethod
    def validateInputs(paNode, lateralNode) -> tuple[bool, str]:
        """Check a PA + lateral pair of volume nodes: ``(ok, message)``.

        ``message`` names the problem when ``ok`` is False (it is empty when the
        inputs are usable). Drives the Apply button and the logic's ``ValueError``.
        """
        if paNode is None and lateralNode is None:
            return False, "Select the PA and the lateral radiograph."
        if paNode is None:
            return False, (
                "The PA image is missing: a single view (lateral only) is not enough, select the PA image too."
            )
        if lateralNode is None:
            return False, (
                "The lateral image is missing: a single view (PA only) is not enough, select the lateral image too."
            )
        if paNode is lateralNode or (paNode.GetID() and paNode.GetID() == lateralNode.GetID()):
            return False, (
                f"The same volume '{paNode.GetName()}' is selected as PA and as lateral image: "
                "select two different radiographs."
            )
        for view, node in ((PA, paNode), (LATERAL, lateralNode)):
            imageData = node.GetImageData()
            if imageData is None or imageData.GetPointData() is None or imageData.GetPointData().GetScalars() is None:
                return False, f"The {view} volume '{node.GetName()}' has no image data."
            dims = imageData.GetDimensions()
            if dims[2] != 1:
                return False, (
                    f"The {view} volume '{node.GetName()}' has {dims[2]} slices: "
                    "a radiograph must be a single-slice volume."
                )
        return True, ""

    # --- stage 0: the image pair -------------------------------------------------
    @staticmethod
    def chooseCommonSpacing(paSpacingMm, lateralSpacingMm, commonSpacingMm=None) -> float:
        """The spacing (mm) both images are resampled to.

        ``commonSpacingMm`` when given (and > 0); otherwise the coarser of the two
        images' finest spacings, so neither image is upsampled beyond its detail.
        """
        if commonSpacingMm is not None and float(commonSpacingMm) < 0:
            raise SpacingError(f"common spacing is {float(commonSpacingMm):g} mm (must be positive, or 0 for auto)")
        override = commonSpacingMm if commonSpacingMm is not None and float(commonSpacingMm) != 0 else None
        return common_spacing(paSpacingMm, lateralSpacingMm, override)

    def loadRadiographPair(
        self,
        paPath,
        lateralPath,
        spacingMm=None,
        paSpacingMm=None,
        lateralSpacingMm=None,
        commonSpacingMm=None,
        lateralOffsetMm=0.0,
        flipLateral=False,
        invert=False,
    ):
        """Load a PA and a lateral radiograph file and place them in the image frame.

        ``spacingMm`` overrides the pixel spacing (mm) of both files,
        ``paSpacingMm``/``lateralSpacingMm`` of one (needed for PNG/JPEG, which
        store none). Both images are resampled to ``commonSpacingMm`` (default:
        the coarser of the two images' finest spacing). ``lateralOffsetMm`` is the
        vertical offset of the lateral exposure, ``flipLateral`` mirrors a lateral
        with the sternum on the right, ``invert`` says the files store the lungs
        bright. Returns ``(paNode, lateralNode, frame)``: two single-slice
        ``vtkMRMLScalarVolumeNode`` (PA coronal, lateral sagittal) whose attribute
        ``XrayRibLungRecon.ImageFrame`` holds the ``ImageFrame`` as JSON.
        """
        import slicer

        for view, path in ((PA, paPath), (LATERAL, lateralPath)):
            if path is None or not os.fspath(path):
                raise InputImageError(
                    f"the {view} image file is missing: the reconstruction needs two views, PA and lateral "
                    "(a single view is not enough)"
                )
        if os.path.abspath(os.fspath(paPath)) == os.path.abspath(os.fspath(lateralPath)):
            raise InputImageError(f"the same file is given as PA and as lateral image: {os.fspath(paPath)}")
        self._progress(0.0, f"Reading the PA image {os.path.basename(os.fspath(paPath))}")
        pa = load_radiograph(paPath, PA, spacing_mm=paSpacingMm if paSpacingMm is not None else spacingMm,
                             invert=invert)
        self._progress(0.25, f"Reading the lateral image {os.path.basename(os.fspath(lateralPath))}")
        lateral = load_radiograph(lateralPath, LATERAL,
                                  spacing_mm=lateralSpacingMm if lateralSpacingMm is not None else spacingMm,
                                  invert=invert, flip_columns=flipLateral)
        scene = slicer.mrmlScene
        paName = scene.GenerateUniqueName(_stem(paPath))
        lateralName = scene.GenerateUniqueName(_stem(lateralPath))
        return self._placePair(pa, lateral, scene, paName, lateralName, None, None, commonSpacingMm,
                               lateralOffsetMm)

    def placeVolumeNodePair(
        self,
        paNode,
        lateralNode,
        lateralOffsetMm=0.0,
        commonSpacingMm=None,
        flipLateral=False,
        invert=False,
    ):
        """Place two single-slice volume nodes already in the scene in the image frame.

        Each node's slice is read as it is stored (rows = J, columns = I, the
        convention of ``geometry.md``: rows toward the feet, PA columns toward the
        patient's left, lateral columns toward the back). A node already at the
        common spacing only gets the frame's IJK-to-RAS; one that must be resampled
        is left untouched and its resampled copy goes to a new node.
        ``flipLateral`` mirrors the lateral image, ``invert`` inverts both. Returns
        ``(paNode, lateralNode, frame)``. Raises ``ValueError`` naming the problem
        for a missing view, the same node twice, or a multi-slice volume.
        """
        ok, message = self.validateInputs(paNode, lateralNode)
        if not ok:
            raise InputImageError(message)
        self._progress(0.0, "Reading the PA and lateral volumes")
        pa = mrml.radiographFromVolumeNode(paNode, PA)
        lateral = mrml.radiographFromVolumeNode(lateralNode, LATERAL)
        if invert:
            pa, lateral = pa.inverted(), lateral.inverted()
        if flipLateral:
            lateral = lateral.mirrored()
        scene = paNode.GetScene()
        return self._placePair(pa, lateral, scene, paNode.GetName(), lateralNode.GetName(), paNode, lateralNode,
                               commonSpacingMm, lateralOffsetMm)

    def _placePair(self, pa, lateral, scene, paName, lateralName, paNode, lateralNode, commonSpacingMm,
                   lateralOffsetMm):
        spacing = self.chooseCommonSpacing(pa.spacing_mm, lateral.spacing_mm, commonSpacingMm)
        self._progress(0.5, f"Resampling both images to {spacing:g} mm")
        # Never overwrite a user's volume with a resampled copy: resampled images go to new nodes.
        if paNode is not None and not pa.is_at_spacing(spacing):
            paNode, paName = None, scene.GenerateUniqueName(f"{paName} (image frame)")
        if lateralNode is not None and not lateral.is_at_spacing(spacing):
            lateralNode, lateralName = None, scene.GenerateUniqueName(f"{lateralName} (image frame)")
        pa = _atSpacing(pa, spacing)
        lateral = _atSpacing(lateral, spacing)
        frame = ImageFrame(spacing_mm=spacing, pa_shape=tuple(pa.shape), lateral_shape=tuple(lateral.shape),
                           lateral_offset_mm=float(lateralOffsetMm))
        self._progress(0.75, "Placing the PA image (coronal) and the lateral image (sagittal)")
        paNode = mrml.radiographToVolumeNode(pa.pixels, frame.pa_ijk_to_ras(), scene, paName, node=paNode)
        lateralNode = mrml.radiographToVolumeNode(lateral.pixels, frame.lateral_ijk_to_ras(), scene, lateralName,
                                                  node=lateralNode)
        for node, image in ((paNode, pa), (lateralNode, lateral)):
            mrml.setImageFrameAttribute(node, frame)
            node.SetAttribute(VIEW_ATTRIBUTE, image.view)
            node.SetAttribute(HISTORY_ATTRIBUTE, json.dumps(image.history))
            for warning in image.warnings:
                self._log(warning, logging.WARNING)
        self._log(
            f"Image frame: {spacing:g} mm, PA {pa.shape[1]} x {pa.shape[0]} px, "
            f"lateral {lateral.shape[1]} x {lateral.shape[0]} px, lateral offset {float(lateralOffsetMm):g} mm"
        )
        self._progress(1.0, "Images placed in the image frame")
        return paNode, lateralNode, frame

    def processFromParameterNode(self, parameterNode):
        """Run the stages the (wrapped) parameter node asks for; for now placing the pair.

        ``parameterNode`` is an ``XrayRibLungReconParameterNode`` (or any object with
        ``paVolume``, ``lateralVolume``, ``lateralOffsetMm`` and ``commonSpacingMm``;
        a ``commonSpacingMm`` of 0 means automatic). Returns ``(paNode, lateralNode, frame)``.
        """
        commonSpacingMm = float(getattr(parameterNode, "commonSpacingMm", 0.0) or 0.0)
        return self.placeVolumeNodePair(
            parameterNode.paVolume,
            parameterNode.lateralVolume,
            lateralOffsetMm=float(getattr(parameterNode, "lateralOffsetMm", 0.0)),
            commonSpacingMm=commonSpacingMm if commonSpacingMm > 0 else None,
        )

    # --- stage 1: lung fields ---------------------------------------------------------
    def segmentLungFields(self, paNode, segmentationNode=None, rbarMm=None):
        """Segment the PA lung fields into ``segmentationNode`` (created when ``None``) as the
        segments ``lung_left`` and ``lung_right``. Returns ``(segmentationNode, LungFieldResult)``."""
        from .lung_fields import LEFT, RIGHT, LungFieldParameters, segment_lung_fields

        if paNode is None:
            raise InputImageError("select the PA image: the lung fields are segmented on it")
        pa = mrml.radiographFromVolumeNode(paNode, PA)
        result = segment_lung_fields(pa, LungFieldParameters(rbar_mm=rbarMm), self._progress)
        masks = {"lung_left": result.labels == LEFT, "lung_right": result.labels == RIGHT}
        if segmentationNode is None:
            segmentationNode = paNode.GetScene().AddNewNodeByClass(
                "vtkMRMLSegmentationNode", paNode.GetScene().GenerateUniqueName("Lung fields"))
        mrml.masksToSegmentationNode(masks, paNode, segmentationNode=segmentationNode, colors=LUNG_COLORS)
        self._log(f"Lung fields: rbar {result.rbar_source}")
        for warning in result.warnings:  # the image's own were logged when it was loaded
            if warning not in pa.warnings:
                self._log(f"Lung fields: {warning}")
        return segmentationNode, result

    # --- stage 2: rib measurements ------------------------------------------------------
    def measureRibs(self, ribSegmentationNode, paNode, tableNode=None):
        """Measure the ribs segmented in ``ribSegmentationNode`` (segments ``rib_left_<n>`` /
        ``rib_right_<n>`` on the PA slice) into a table node (one row per rib).
        Returns ``(tableNode, RibMeasurements)``; ribs left out are logged with the reason."""
        from .ribs import RIB_NAME, measure_ribs

        if paNode is None or ribSegmentationNode is None:
            raise InputImageError("select the PA image and the rib segmentation to measure the ribs")
        masks = {name: mask for name, mask in mrml.segmentationNodeToMasks(ribSegmentationNode, paNode).items()
                 if RIB_NAME.match(name)}
        if not masks:
            raise InputImageError(f"segmentation '{ribSegmentationNode.GetName()}' has no segment named "
                                  "rib_left_<n> or rib_right_<n>")
        spacing = float(min(paNode.GetSpacing()[:2]))
        result = measure_ribs(masks, spacing)
        tableNode = mrml.tableFromRows(ribTableRows(result), paNode.GetScene(), "Rib measurements", tableNode)
        if result.spacings_px:
            tableNode.SetAttribute("XrayRibLungRecon.rbarMm", f"{result.rbar_mm:.3f}")
        for name, reason in result.skipped.items():
            self._log(f"{name} left out: {reason}", logging.WARNING)
        return tableNode, result

    # --- stage 3: lateral rib-cage borders ---------------------------------------------
    def fitLateralBorders(self, pointsNode, lateralNode, rearCurveNode=None, frontCurveNode=None):
        """B-spline rear and front borders through the points of ``pointsNode`` (labels ``P<n>``
        and ``A``/``A<n>``, placed on the lateral image) as two locked curve nodes.
        Returns ``(rearCurveNode, frontCurveNode, curves)``."""

        frame = mrml.imageFrameFromNode(lateralNode) if lateralNode is not None else None
        if frame is None:
            raise InputImageError("place the PA and lateral images in the image frame first")
        curves = self._lateralBorders(pointsNode, lateralNode)
        scene = lateralNode.GetScene()
        rearCurveNode = mrml.curveToMarkupsNode(curves["rear"].ras(frame), scene, "Rear border", rearCurveNode)
        frontCurveNode = mrml.curveToMarkupsNode(curves["front"].ras(frame), scene, "Front border", frontCurveNode)
        return rearCurveNode, frontCurveNode, curves

    # --- stage 2b: rib masks from seeds -------------------------------------------------
    def proposeRibSeeds(self, paNode, lungSegmentationNode=None, seedsNode=None):
        """Rib seeds proposed from the PA image (labels ``L<n>``/``R<n>``) as a fiducial node the
        user corrects before segmenting. Returns ``(seedsNode, seeds)``."""
        from .rib_segmentation import propose_rib_seeds

        frame = self._frameOf(paNode, PA)
        pa = mrml.radiographFromVolumeNode(paNode, PA)
        seeds = propose_rib_seeds(pa.pixels, frame.spacing_mm, self._lungMask(lungSegmentationNode, paNode))
        seedsNode = mrml.pointsToMarkupsNode(seeds, frame, PA, paNode.GetScene(), "Rib seeds", seedsNode)
        self._log(f"Proposed {len(seeds)} rib seeds: check and move them onto the ribs")
        return seedsNode, seeds

    def segmentRibs(self, paNode, seedsNode, lungSegmentationNode=None, segmentationNode=None):
        """Segment one rib per seed of ``seedsNode`` into ``segmentationNode`` (segments
        ``rib_left_<n>``/``rib_right_<n>``, created when ``None``). Returns ``(segmentationNode, masks)``."""
        from .rib_segmentation import segment_ribs

        frame = self._frameOf(paNode, PA)
        seeds = mrml.markupsNodeToPoints(seedsNode, frame, PA)
        pa = mrml.radiographFromVolumeNode(paNode, PA)
        masks = segment_ribs(pa.pixels, frame.spacing_mm, seeds, self._lungMask(lungSegmentationNode, paNode),
                             progress=self._progress)
        if segmentationNode is None:
            segmentationNode = paNode.GetScene().AddNewNodeByClass(
                "vtkMRMLSegmentationNode", paNode.GetScene().GenerateUniqueName("Ribs"))
        mrml.masksToSegmentationNode(masks, paNode, segmentationNode=segmentationNode, colors=_ribColors(masks))
        self._log(f"Segmented {len(masks)} ribs from {len(seeds)} seeds")
        return segmentationNode, masks

    def proposeLateralPoints(self, lateralNode, ribMeasurements=None, pointsNode=None, lungSegmentationNode=None,
                             paNode=None):
        """Rear (``P<n>``) and front (``A<n>``) border points proposed from the lateral image as a
        fiducial node the user corrects. With the PA lung fields (``lungSegmentationNode`` on ``paNode``) the
        proposal's lengths follow the chest's size (``chest_size``). Returns ``(pointsNode, points)``."""
        from .lateral_border_points import propose_lateral_points_from_pa

        frame = self._frameOf(lateralNode, LATERAL)
        lateral = mrml.radiographFromVolumeNode(lateralNode, LATERAL)
        lungs = self._lungMask(lungSegmentationNode, paNode) if paNode is not None else None
        points = propose_lateral_points_from_pa(lateral.pixels, frame, ribMeasurements, lungs,
                                                warn=lambda message: self._log(message, logging.WARNING))
        pointsNode = mrml.pointsToMarkupsNode(points, frame, LATERAL, lateralNode.GetScene(), "Lateral points",
                                              pointsNode)
        return pointsNode, points

    def localContrastOverlay(self, lateralNode, centreRas, halfWindowMm: float = 30.0, overlayNode=None,
                             method: str = "equalize"):
        """The contrast aid at the cursor: a volume on the lateral image's slice that holds the
        contrast-enhanced window around ``centreRas`` (values in (0, 1]) and 0 elsewhere, to show
        as the foreground of the lateral slice view. Returns the overlay node."""
        from .lateral_borders import local_contrast

        frame = self._frameOf(lateralNode, LATERAL)
        row, col = frame.ras_to_lateral_pixel(np.asarray(centreRas, float))
        lateral = mrml.radiographFromVolumeNode(lateralNode, LATERAL)
        patch, (row0, col0) = local_contrast(lateral.pixels, (row, col), round(halfWindowMm / frame.spacing_mm),
                                             method)
        overlay = np.zeros(lateral.pixels.shape, np.float32)
        overlay[row0:row0 + patch.shape[0], col0:col0 + patch.shape[1]] = np.maximum(patch, 1e-3)
        if overlayNode is None:
            overlayNode = lateralNode.GetScene().AddNewNodeByClass("vtkMRMLScalarVolumeNode", "Local contrast")
            overlayNode.SetHideFromEditors(True)
            overlayNode.SetSaveWithScene(False)
        overlayNode = mrml.radiographToVolumeNode(overlay, frame.lateral_ijk_to_ras(), lateralNode.GetScene(),
                                                  "Local contrast", node=overlayNode)
        display = overlayNode.GetDisplayNode()
        display.AutoWindowLevelOff()
        display.SetWindowLevelMinMax(0.0, 1.0)
        display.SetApplyThreshold(True)
        display.SetLowerThreshold(1e-4)  # pixels outside the window stay transparent
        return overlayNode

    # --- stage 4: the 3D rib cage -------------------------------------------------------
    def reconstructRibCage(self, ribSegmentationNode, paNode, lateralPointsNode, lateralNode,
                           modelNode=None, interiorNode=None):
        """Half-torus rib templates fitted to the rib segments and the lateral borders: a model node
        of all ribs (cell array ``rib``) and a model node of the interior points the lung stage uses.
        Returns ``(modelNode, interiorNode, RibCage)``."""
        from .rib_cage import reconstruct_rib_cage
        from .ribs import RIB_NAME, measure_ribs

        frame = self._frameOf(paNode, PA)
        masks = {name: mask for name, mask in mrml.segmentationNodeToMasks(ribSegmentationNode, paNode).items()
                 if RIB_NAME.match(name) and mask.any()}
        if not masks:
            raise InputImageError(f"segmentation '{ribSegmentationNode.GetName()}' has no non-empty rib segment "
                                  "(rib_left_<n> / rib_right_<n>)")
        measurements = measure_ribs(masks, frame.spacing_mm)
        borders = self._lateralBorders(lateralPointsNode, lateralNode)
        cage = reconstruct_rib_cage(masks, measurements, borders, frame, progress=self._progress)
        for name, reason in cage.skipped.items():
            self._log(f"{name} has no 3D model: {reason}", logging.WARNING)
        if not cage.meshes:
            raise InputImageError("no rib could be reconstructed in 3D: " + "; ".join(cage.skipped.values()))
        scene = paNode.GetScene()
        modelNode = mrml.polyDataToModelNode(cage.merged(), scene, "Rib cage", modelNode, color=RIB_COLOR)
        interiorNode = mrml.pointsToModelNode(cage.all_interior_points(), scene, "Rib cage interior points",
                                              interiorNode)
        interiorNode.GetDisplayNode().SetVisibility(False)
        if cage.rotation is not None:  # the lung stage's priors follow it
            interiorNode.SetAttribute(ROTATION_ATTRIBUTE, f"{cage.rotation.angle_deg:.3f}")
        self.ribCage = cage
        return modelNode, interiorNode, cage

    # --- stage 5: the 3D lungs ------------------------------------------------------------
    @staticmethod
    def _rotationOf(interiorNode):
        """The patient rotation the rib-cage stage stored on its interior-points node, or None."""
        from .rib_cage import PatientRotation

        text = interiorNode.GetAttribute(ROTATION_ATTRIBUTE)
        if text is None:
            return None
        try:
            angle = float(text)
        except ValueError:
            angle = math.nan
        if not math.isfinite(angle):
            raise InputImageError(f"model '{interiorNode.GetName()}' has a bad {ROTATION_ATTRIBUTE} ({text!r}): "
                                  "rebuild the rib cage")
        return PatientRotation(angle_deg=angle, source=f"attribute of '{interiorNode.GetName()}'")

    def reconstructLungs(self, lungSegmentationNode, paNode, lateralNode, interiorNode, lateralPointsNode=None,
                         reduction=None, leftModelNode=None, rightModelNode=None, lateralLungField=True):
        """Lungs carved from the rib cage interior by the extruded PA lung fields (and, with
        ``lateralLungField``, the lateral lung field segmented automatically), refined.
        Returns ``(leftModelNode, rightModelNode, LungModels)``; ``refineLungs`` then moves the slider."""
        from .lungs3d import LungOptions, LungRefiner, reconstruct_lungs

        frame = self._frameOf(paNode, PA)
        mask = self._lungMask(lungSegmentationNode, paNode)
        if mask is None or not mask.any():
            raise InputImageError("the lung segmentation is empty: segment the lung fields first")
        borders = None
        if lateralPointsNode is not None:
            borders = self._lateralBorders(lateralPointsNode, lateralNode)
        options = LungOptions()
        if reduction is not None:
            options.reduction = float(reduction)
        lateralPixels = mrml.radiographFromVolumeNode(lateralNode, LATERAL).pixels
        lateralField = self._lateralLungField(lateralPixels, frame, mask) if lateralLungField else None
        lungs = reconstruct_lungs(mask, mrml.modelNodeToPoints(interiorNode), frame, borders=borders,
                                  pa_image=mrml.radiographFromVolumeNode(paNode, PA).pixels,
                                  lateral_image=lateralPixels, options=options, progress=self._progress,
                                  lateral_lung_mask=lateralField, rotation=self._rotationOf(interiorNode))
        for warning in lungs.warnings:
            self._log(warning, logging.WARNING)
        scene = paNode.GetScene()
        leftModelNode = mrml.polyDataToModelNode(lungs.meshes["left"], scene, "Left lung", leftModelNode,
                                                 LUNG_COLORS["lung_left"], 0.6)
        rightModelNode = mrml.polyDataToModelNode(lungs.meshes["right"], scene, "Right lung", rightModelNode,
                                                  LUNG_COLORS["lung_right"], 0.6)
        raw = lungs.unrefined
        self.lungRefiners = {side: LungRefiner(raw[side]) for side in ("left", "right") if side in raw}
        self.lungModelNodes = {"left": leftModelNode, "right": rightModelNode}
        for side, volume in lungs.volumes_ml.items():
            self._log(f"{side.capitalize()} lung: {volume:.0f} mL")
        return leftModelNode, rightModelNode, lungs

    def _lateralLungField(self, lateralPixels, frame, paMask):
        from .lateral_lung_field import segment_lateral_lung_field_or_none

        return segment_lateral_lung_field_or_none(lateralPixels, frame.spacing_mm, paMask, frame,
                                                  warn=lambda message: self._log(message, logging.WARNING))

    def refineLungs(self, reduction: float):
        """The slider path: decimate + subdivide the cached intersections again at ``reduction`` and
        update the lung model nodes (nothing else is recomputed). Returns the two polydata."""
        refiners = getattr(self, "lungRefiners", None)
        if not refiners:
            raise InputImageError("reconstruct the lungs first: there is nothing to refine")
        refined = {}
        for side, refiner in refiners.items():
            refined[side] = refiner.refine(float(reduction))
            node = self.lungModelNodes.get(side)
            if node is not None and node.GetScene() is not None:
                node.SetAndObservePolyData(refined[side])
        return refined

    # --- stage 6: volume and clipping -------------------------------------------------------
    def reconstructVolume(self, paNode, lateralNode, lungModelNodes, voxelMm=1.0, volumeNode=None,
                          clippedNode=None, method=None):
        """The two-view volume (inverse Radon per axial slice) and its copy clipped to the lungs,
        volume-rendered in the 3D view. Returns ``(volumeNode, clippedNode)``."""
        import vtk

        from .volume_recon import clip_volume, lung_mask_volume, reconstruct_volume

        frame = self._frameOf(paNode, PA)
        pa = mrml.radiographFromVolumeNode(paNode, PA)
        lateral = mrml.radiographFromVolumeNode(lateralNode, LATERAL)
        kwargs = {} if method is None else {"method": method}
        volume = reconstruct_volume(pa.pixels, lateral.pixels, frame, voxel_mm=float(voxelMm),
                                    progress=self._progress, **kwargs)
        append = vtk.vtkAppendPolyData()
        for node in lungModelNodes:
            if node is None or node.GetPolyData() is None:
                raise InputImageError("reconstruct the lungs first: a lung model is missing")
            append.AddInputData(node.GetPolyData())
        append.Update()
        clipped = clip_volume(volume, lung_mask_volume(append.GetOutput(), volume.shape, float(voxelMm)))
        scene = paNode.GetScene()
        volumeNode = mrml.frameVolumeToNode(volume, voxelMm, scene, "Two-view volume", volumeNode)
        clippedNode = mrml.frameVolumeToNode(clipped, voxelMm, scene, "Volume clipped to the lungs", clippedNode)
        try:
            mrml.showVolumeRendering(clippedNode)
        except Exception as exc:  # volume rendering is a display nicety; the volumes stay valid without it
            self._log(f"Volume rendering of the clipped volume is not available: {exc}", logging.WARNING)
        return volumeNode, clippedNode

    # --- helpers -----------------------------------------------------------------------------
    def _frameOf(self, node, view) -> ImageFrame:
        frame = mrml.imageFrameFromNode(node) if node is not None else None
        if frame is None:
            raise InputImageError(f"the {view} image is not placed in the image frame: place the pair first")
        if node.GetAttribute(VIEW_ATTRIBUTE) not in (None, view):
            raise InputImageError(f"volume '{node.GetName()}' is the {node.GetAttribute(VIEW_ATTRIBUTE)} image, "
                                  f"not the {view} image")
        return frame

    def _lateralBorders(self, pointsNode, lateralNode) -> dict:
        """The rear and front ``BorderCurve`` through the points of ``pointsNode`` on the lateral image."""
        from .lateral_borders import lateral_borders

        frame = self._frameOf(lateralNode, LATERAL)
        return lateral_borders(mrml.markupsNodeToPoints(pointsNode, frame, LATERAL), frame.lateral_shape)

    @staticmethod
    def _lungMask(lungSegmentationNode, paNode):
        if lungSegmentationNode is None:
            return None
        masks = mrml.segmentationNodeToMasks(lungSegmentationNode, paNode, names=("lung_left", "lung_right"))
        if not masks:
            return None
        return np.logical_or.reduce(list(masks.values()))

    @staticmethod
    def imageFrameFromNode(node) -> ImageFrame | None:
        """The ``ImageFrame`` stored on a placed volume node, or ``None``."""
        return mrml.imageFrameFromNode(node)


def ribTableRows(measurements) -> list[dict]:
    """One table row per measured rib: Sr and R (mm) and the lateral-most pixel (row, col)."""
    s = measurements.spacing_mm
    return [{"rib": name, "Sr_mm": rib.bone_radius_px * s, "R_mm": rib.rib_radius_px * s,
             "lateral_row_px": rib.outermost_px[0], "lateral_col_px": rib.outermost_px[1]}
            for name, rib in measurements.ribs.items()]


def _stem(path) -> str:
    name = os.path.basename(os.fspath(path))
    for suffix in (".nii.gz", ".seg.nrrd"):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return os.path.splitext(name)[0] or name


def _atSpacing(image: Radiograph, spacing: float) -> Radiograph:
    if image.is_at_spacing(spacing):
        return image
    try:
        return image.resampled(spacing)
    except InputImageError as exc:  # e.g. too small once resampled: say why
        raise InputImageError(
            f"{image.view} image ({image.shape[1]} x {image.shape[0]} px at {image.spacing_mm[1]:g} x "
            f"{image.spacing_mm[0]:g} mm) resampled to the common spacing of {spacing:g} mm: {exc}"
        ) from exc
