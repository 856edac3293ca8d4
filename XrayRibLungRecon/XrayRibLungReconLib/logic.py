"""The module logic: one public method per pipeline stage, no Qt.

Runs inside 3D Slicer (the ``XrayRibLungRecon`` module widget drives it) and in
plain Python with ``slicer-core`` once ``slicer.mrmlScene`` is set. Stages so
far: placing a PA + lateral pair in the common image frame (``geometry.md``),
the PA lung fields, rib measurements from a rib segmentation, and the lateral
rib-cage borders from markups points.
"""

from __future__ import annotations

import json
import logging
import os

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
LUNG_COLORS = {"lung_left": (0.35, 0.65, 0.95), "lung_right": (0.95, 0.55, 0.35)}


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
        rows = [{"rib": name, "Sr_mm": rib.bone_radius_px * spacing, "R_mm": rib.rib_radius_px * spacing,
                 "lateral_row_px": rib.outermost_px[0], "lateral_col_px": rib.outermost_px[1]}
                for name, rib in result.ribs.items()]
        tableNode = mrml.tableFromRows(rows, paNode.GetScene(), "Rib measurements", tableNode)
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
        from .lateral_borders import lateral_borders

        frame = mrml.imageFrameFromNode(lateralNode) if lateralNode is not None else None
        if frame is None:
            raise InputImageError("place the PA and lateral images in the image frame first")
        points = mrml.markupsNodeToPoints(pointsNode, frame, LATERAL)
        curves = lateral_borders(points, frame.lateral_shape)
        scene = lateralNode.GetScene()
        rearCurveNode = mrml.curveToMarkupsNode(curves["rear"].ras(frame), scene, "Rear border", rearCurveNode)
        frontCurveNode = mrml.curveToMarkupsNode(curves["front"].ras(frame), scene, "Front border", frontCurveNode)
        return rearCurveNode, frontCurveNode, curves

    @staticmethod
    def imageFrameFromNode(node) -> ImageFrame | None:
        """The ``ImageFrame`` stored on a placed volume node, or ``None``."""
        return mrml.imageFrameFromNode(node)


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
