"""MRML adapters: radiographs, frame volumes, segmentations, markups and tables.

The only module of the core that touches MRML. It uses MRML and VTK APIs only,
so it runs inside 3D Slicer and in plain Python with the ``slicer-core`` wheel.
It is not imported by the package ``__init__``.

Array layout: Slicer volume arrays are indexed ``[K, J, I]``.

* A radiograph (rows, columns) becomes a one-slice volume ``(1, rows, cols)``:
  I is the image column, J the row, K the plane normal; the 4x4 IJK-to-RAS is
  ``ImageFrame.pa_ijk_to_ras()`` (coronal plane) or ``lateral_ijk_to_ras()``
  (sagittal plane).
* A frame volume ``volume[i, j, k]`` (row/S, PA column/R, lateral column/A) goes
  in as it is: ``[K, J, I] = [i, j, k]``, placed by ``geometry.volume_ijk_to_ras``.
"""

from __future__ import annotations

import json

import numpy as np

from .errors import GeometryError, InputImageError
from .geometry import ImageFrame, check_spacing, volume_ijk_to_ras
from .radiograph import Radiograph, normalize_view

__all__ = [
    "curveToMarkupsNode",
    "modelNodeToPoints",
    "pointsToModelNode",
    "polyDataToModelNode",
    "showVolumeRendering",
    "markupsNodeToPoints",
    "masksToSegmentationNode",
    "pointsToMarkupsNode",
    "segmentationNodeToMasks",
    "tableFromRows",
    "FRAME_ATTRIBUTE",
    "VIEW_ATTRIBUTE",
    "frameVolumeToNode",
    "imageFrameFromNode",
    "radiographFromVolumeNode",
    "radiographToVolumeNode",
    "setImageFrameAttribute",
    "volumeNodeToArray",
]

FRAME_ATTRIBUTE = "XrayRibLungRecon.ImageFrame"
VIEW_ATTRIBUTE = "XrayRibLungRecon.View"

# Percentiles of the pixel values mapped to the ends of the grey ramp.
_WINDOW_PERCENTILES = (0.5, 99.5)


def _vtkMatrix(matrix4x4):
    import vtk

    matrix = np.asarray(matrix4x4, dtype=float)
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        raise GeometryError(f"IJK-to-RAS must be a finite 4x4 matrix, got an array of shape {matrix.shape}")
    vtkMatrix = vtk.vtkMatrix4x4()
    for row in range(4):
        for col in range(4):
            vtkMatrix.SetElement(row, col, matrix[row, col])
    return vtkMatrix


def _numpyMatrix(vtkMatrix) -> np.ndarray:
    return np.array([[vtkMatrix.GetElement(row, col) for col in range(4)] for row in range(4)])


def _sliceableDtype(array: np.ndarray) -> np.ndarray:
    """Cast dtypes that Slicer rejects or mishandles (int64, bool, float16)."""
    if array.dtype == np.bool_:
        return array.astype(np.uint8)
    if array.dtype == np.float16:
        return array.astype(np.float32)
    if array.dtype in (np.int64, np.uint64):
        # Slicer refuses "long long" volumes; use the narrowest type that holds the values.
        low = int(array.min()) if array.size else 0
        high = int(array.max()) if array.size else 0
        for dtype in (np.int16, np.int32):
            info = np.iinfo(dtype)
            if info.min <= low and high <= info.max:
                return array.astype(dtype)
        return array.astype(np.float64)
    if not (np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating)):
        raise InputImageError(f"cannot store an array of type {array.dtype} in a volume node")
    return array


def _setVolumeArray(node, array: np.ndarray) -> None:
    """Deep-copy a 3D numpy array ``[K, J, I]`` into the node's image data."""
    import vtk
    from vtk.util import numpy_support

    array = np.ascontiguousarray(_sliceableDtype(np.asarray(array)))
    if array.ndim != 3:
        raise InputImageError(f"a volume array must be 3D [K, J, I], got shape {array.shape}")
    imageData = vtk.vtkImageData()
    imageData.SetDimensions(array.shape[2], array.shape[1], array.shape[0])
    scalars = numpy_support.numpy_to_vtk(array.ravel(), deep=True)
    scalars.SetName("ImageScalars")
    imageData.GetPointData().SetScalars(scalars)
    node.SetAndObserveImageData(imageData)
    node.StorableModified()
    node.Modified()


def _newOrExistingNode(scene, node, className: str, name: str):
    if node is None:
        if scene is None:
            raise GeometryError("no MRML scene given to create the volume node in")
        return scene.AddNewNodeByClass(className, name)
    if not node.IsA(className):
        raise InputImageError(f"volume node '{node.GetName()}' is a {node.GetClassName()}, expected a {className}")
    return node


def _setGreyWindowLevel(node, pixels: np.ndarray) -> None:
    node.CreateDefaultDisplayNodes()
    display = node.GetDisplayNode()
    if display is None:
        return
    scene = node.GetScene()
    if scene is not None and scene.GetNodeByID("vtkMRMLColorTableNodeGrey") is not None:
        display.SetAndObserveColorNodeID("vtkMRMLColorTableNodeGrey")
    finite = pixels[np.isfinite(pixels)]
    if finite.size == 0:
        return
    low, high = (float(v) for v in np.percentile(finite, _WINDOW_PERCENTILES))
    if high <= low:
        low, high = float(finite.min()), float(finite.max())
    if high <= low:
        high = low + 1.0
    display.AutoWindowLevelOff()
    display.SetWindowLevelMinMax(low, high)


def radiographToVolumeNode(radiograph_pixels, ijkToRas4x4, scene, name, node=None):
    """Store a radiograph (rows, columns) as a one-slice ``vtkMRMLScalarVolumeNode``.

    ``ijkToRas4x4`` is the 4x4 IJK-to-RAS (mm), normally ``frame.pa_ijk_to_ras()``
    or ``frame.lateral_ijk_to_ras()``. The pixels are stored as float32
    ``(1, rows, cols)`` (Slicer's K, J, I), shown in grey with a window from the
    0.5th to the 99.5th percentile. ``node`` is filled when given (its name is
    kept), otherwise a new node named ``name`` is added to ``scene``.
    """
    pixels = np.asarray(radiograph_pixels, dtype=np.float32)
    if pixels.ndim == 3 and pixels.shape[0] == 1:
        pixels = pixels[0]
    if pixels.ndim != 2:
        raise InputImageError(f"a radiograph must be a 2D array (rows, columns), got shape {pixels.shape}")
    matrix = _vtkMatrix(ijkToRas4x4)
    node = _newOrExistingNode(scene, node, "vtkMRMLScalarVolumeNode", name)
    node.SetIJKToRASMatrix(matrix)
    _setVolumeArray(node, pixels[np.newaxis])
    _setGreyWindowLevel(node, pixels)
    return node


def volumeNodeToArray(node):
    """Return ``(array, ijkToRas4x4)`` of a volume node: a copy of its voxels
    ``[K, J, I]`` and its 4x4 IJK-to-RAS (mm) as numpy arrays."""
    from vtk.util import numpy_support

    if node is None:
        raise InputImageError("no volume node given")
    imageData = node.GetImageData()
    if imageData is None or imageData.GetPointData() is None or imageData.GetPointData().GetScalars() is None:
        raise InputImageError(f"volume node '{node.GetName()}' has no image data")
    dims = imageData.GetDimensions()
    scalars = imageData.GetPointData().GetScalars()
    components = scalars.GetNumberOfComponents()
    shape = (dims[2], dims[1], dims[0]) + ((components,) if components > 1 else ())
    array = numpy_support.vtk_to_numpy(scalars).reshape(shape).copy()
    matrix = vtkMatrixOf(node)
    return array, _numpyMatrix(matrix)


def radiographFromVolumeNode(node, view) -> Radiograph:
    """Read a one-slice volume node as a ``Radiograph`` of the given view.

    The pixels are the node's single slice as stored (rows = J, columns = I);
    the spacing (row, column) comes from the node. Raises ``InputImageError``
    (a ``ValueError``) if the node has no image data, several slices or
    several components, or if the image is unusable (too small, constant, NaN).
    """
    view = normalize_view(view)
    if node is None:
        raise InputImageError(f"no {view} volume node given")
    name = node.GetName()
    imageData = node.GetImageData()
    if imageData is None or imageData.GetPointData() is None or imageData.GetPointData().GetScalars() is None:
        raise InputImageError(f"{view} volume '{name}' has no image data")
    dims = imageData.GetDimensions()
    if dims[2] != 1:
        raise InputImageError(
            f"{view} volume '{name}' has {dims[2]} slices of {dims[0]} x {dims[1]} px; "
            "a radiograph must be a single-slice volume"
        )
    if imageData.GetNumberOfScalarComponents() != 1:
        raise InputImageError(
            f"{view} volume '{name}' has {imageData.GetNumberOfScalarComponents()} components per pixel; "
            "convert it to a scalar (grey) volume first"
        )
    array, _ = volumeNodeToArray(node)
    spacing = node.GetSpacing()
    return Radiograph(
        pixels=array[0].astype(np.float32),
        spacing_mm=(float(spacing[1]), float(spacing[0])),
        view=view,
        source=f"volume node '{name}'",
    ).burned_in_masked()


def frameVolumeToNode(volume_ijk_array, voxel_mm, scene, name, node=None, labelmap=False):
    """Store a frame volume ``volume[i, j, k]`` as a volume node in the image frame.

    The array goes in as it is (Slicer's ``[K, J, I]`` = ``[i, j, k]``) with the
    IJK-to-RAS of ``geometry.volume_ijk_to_ras(voxel_mm)``, so voxel ``(i, j, k)``
    is centred at ``(-(j+0.5)v, -(k+0.5)v, -(i+0.5)v)`` mm. ``labelmap=True``
    makes a ``vtkMRMLLabelMapVolumeNode`` (integer labels); otherwise a scalar
    volume with a grey window. int64 and bool arrays are cast to types Slicer
    accepts.
    """
    volume = np.asarray(volume_ijk_array)
    if volume.ndim != 3:
        raise InputImageError(f"a frame volume must be 3D [i, j, k], got shape {volume.shape}")
    voxel = check_spacing(voxel_mm, "voxel spacing")[0]
    className = "vtkMRMLLabelMapVolumeNode" if labelmap else "vtkMRMLScalarVolumeNode"
    if labelmap:
        if np.issubdtype(volume.dtype, np.floating):
            if not np.all(np.isfinite(volume)) or not np.array_equal(volume, np.round(volume)):
                raise InputImageError("a labelmap must hold whole-number labels")
            volume = volume.astype(np.int32)
        volume = _sliceableDtype(volume)
    if node is not None and not labelmap and node.IsA("vtkMRMLLabelMapVolumeNode"):
        raise InputImageError(f"volume node '{node.GetName()}' is a labelmap; pass labelmap=True")
    node = _newOrExistingNode(scene, node, className, name)
    node.SetIJKToRASMatrix(_vtkMatrix(volume_ijk_to_ras(voxel)))
    _setVolumeArray(node, volume)
    if labelmap:
        node.CreateDefaultDisplayNodes()
    else:
        _setGreyWindowLevel(node, np.asarray(volume, dtype=np.float32))
    return node


def setImageFrameAttribute(node, frame: ImageFrame) -> None:
    """Store ``frame`` as JSON in the node attribute ``XrayRibLungRecon.ImageFrame``."""
    node.SetAttribute(FRAME_ATTRIBUTE, json.dumps(frame.to_dict(), sort_keys=True))


def imageFrameFromNode(node) -> ImageFrame | None:
    """The ``ImageFrame`` stored on a node by ``setImageFrameAttribute``, or ``None``."""
    text = node.GetAttribute(FRAME_ATTRIBUTE) if node is not None else None
    if not text:
        return None
    try:
        return ImageFrame.from_dict(json.loads(text))
    except (ValueError, KeyError, TypeError) as exc:
        raise GeometryError(f"node '{node.GetName()}' has an unreadable {FRAME_ATTRIBUTE} attribute: {exc}") from exc


# --- segmentations: one segment per lung field or rib -------------------------------------------

def masksToSegmentationNode(masks: dict, referenceVolumeNode, scene=None, segmentationNode=None, colors=None):
    """Put 2D masks ``{name: bool (rows, cols)}`` on ``referenceVolumeNode``'s slice into a
    segmentation node, one segment per mask (masks may overlap, e.g. ribs), replacing
    segments of the same name. The Segment Editor can then correct them."""
    import slicer

    scene = scene or referenceVolumeNode.GetScene()
    segmentationNode = _newOrExistingNode(scene, segmentationNode, "vtkMRMLSegmentationNode", "Segmentation")
    segmentationNode.CreateDefaultDisplayNodes()
    segmentationNode.SetReferenceImageGeometryParameterFromVolumeNode(referenceVolumeNode)
    segmentation = segmentationNode.GetSegmentation()
    matrix = vtkMatrixOf(referenceVolumeNode)
    logic = slicer.modules.segmentations.logic()
    for name, mask in masks.items():
        mask = np.asarray(mask, bool)
        if mask.ndim != 2:
            raise GeometryError(f"mask {name} must be 2D, got shape {mask.shape}")
        existing = segmentation.GetSegmentIdBySegmentName(name)
        if existing:
            segmentation.RemoveSegment(existing)
        labelmap = scene.AddNewNodeByClass("vtkMRMLLabelMapVolumeNode", name)
        try:
            slicer.util.updateVolumeFromArray(labelmap, mask[np.newaxis].astype(np.uint8))
            labelmap.SetIJKToRASMatrix(matrix)
            before = segmentation.GetNumberOfSegments()
            if not logic.ImportLabelmapToSegmentationNode(labelmap, segmentationNode):
                raise GeometryError(f"could not add segment {name} to '{segmentationNode.GetName()}'")
            if segmentation.GetNumberOfSegments() == before:  # an empty mask adds no segment
                segmentId = segmentation.AddEmptySegment(name, name)
            else:
                segmentId = segmentation.GetNthSegmentID(before)
            segment = segmentation.GetSegment(segmentId)
            segment.SetName(name)
            if colors and name in colors:
                segment.SetColor(*colors[name])
        finally:
            scene.RemoveNode(labelmap)
    return segmentationNode


def segmentationNodeToMasks(segmentationNode, referenceVolumeNode, names=None) -> dict:
    """2D masks ``{segment name: bool (rows, cols)}`` of a segmentation on the reference slice."""
    import slicer

    if segmentationNode is None:
        raise GeometryError("no segmentation node given")
    segmentation = segmentationNode.GetSegmentation()
    masks = {}
    for index in range(segmentation.GetNumberOfSegments()):
        segmentId = segmentation.GetNthSegmentID(index)
        name = segmentation.GetSegment(segmentId).GetName()
        if names is not None and name not in names:
            continue
        array = slicer.util.arrayFromSegmentBinaryLabelmap(segmentationNode, segmentId, referenceVolumeNode)
        if array is None:
            masks[name] = np.zeros(volumeNodeToArray(referenceVolumeNode)[0].shape[1:], bool)
            continue
        if array.shape[0] != 1:
            raise GeometryError(f"segment {name} spans {array.shape[0]} slices of '{referenceVolumeNode.GetName()}'")
        masks[name] = array[0] > 0
    return masks


def vtkMatrixOf(volumeNode):
    """The IJK-to-RAS ``vtkMatrix4x4`` of a volume node."""
    import vtk

    matrix = vtk.vtkMatrix4x4()
    volumeNode.GetIJKToRASMatrix(matrix)
    return matrix


# --- markups: points on a radiograph, border curves --------------------------------------------

def pointsToMarkupsNode(points_px: dict, frame: ImageFrame, view: str, scene, name: str, node=None):
    """A fiducial node with one control point per ``{label: (row, col)}`` on the view's plane."""
    import vtk

    from .points import pixels_to_ras

    node = _newOrExistingNode(scene, node, "vtkMRMLMarkupsFiducialNode", name)
    node.RemoveAllControlPoints()
    for label, ras in pixels_to_ras(points_px, frame, view).items():
        node.AddControlPoint(vtk.vtkVector3d(*np.asarray(ras, float).ravel()), label)
    return node


def markupsNodeToPoints(node, frame: ImageFrame, view: str) -> dict:
    """``{label: (row, col)}`` of a fiducial node's defined points; a point off the view's plane
    (placed on the other image) is an error naming it."""
    from .points import ras_to_pixels

    if node is None:
        raise GeometryError("no points node given")
    points = {}
    for index in range(node.GetNumberOfControlPoints()):
        if not node.GetNthControlPointPositionStatus(index) == node.PositionDefined:
            continue
        label = node.GetNthControlPointLabel(index) or f"{node.GetName()}-{index + 1}"
        if label in points:
            raise GeometryError(f"points '{node.GetName()}': label {label} appears twice")
        position = [0.0, 0.0, 0.0]
        node.GetNthControlPointPositionWorld(index, position)
        points[label] = np.array(position)
    return ras_to_pixels(points, frame, view, source=f"points '{node.GetName()}'")


def curveToMarkupsNode(ras_points: np.ndarray, scene, name: str, node=None, every: int = 5):
    """A curve node through every ``every``-th point of a sampled curve (and its last one),
    interpolated linearly so it shows exactly the curve that was computed."""
    import vtk

    node = _newOrExistingNode(scene, node, "vtkMRMLMarkupsCurveNode", name)
    node.RemoveAllControlPoints()
    node.SetCurveTypeToLinear()
    chosen = list(range(0, len(ras_points), max(1, every)))
    if chosen and chosen[-1] != len(ras_points) - 1:
        chosen.append(len(ras_points) - 1)
    for index in chosen:
        node.AddControlPoint(vtk.vtkVector3d(*np.asarray(ras_points[index], float)))
    node.SetLocked(True)
    return node


def tableFromRows(rows: list[dict], scene, name: str, node=None):
    """A table node with one row per dict (columns in the order of the first row's keys)."""
    import vtk

    node = _newOrExistingNode(scene, node, "vtkMRMLTableNode", name)
    table = node.GetTable()
    table.Initialize()
    if not rows:
        return node
    for key in rows[0]:
        numeric = all(isinstance(row.get(key), (int, float)) for row in rows)
        column = vtk.vtkDoubleArray() if numeric else vtk.vtkStringArray()
        column.SetName(key)
        table.AddColumn(column)
    table.SetNumberOfRows(len(rows))
    for r, row in enumerate(rows):
        for c, key in enumerate(rows[0]):
            value = row.get(key)
            table.SetValue(r, c, vtk.vtkVariant(float(value) if isinstance(value, (int, float)) else str(value)))
    node.Modified()
    return node


# --- models: ribs, lungs, rib-cage interior points ------------------------------------------------

def polyDataToModelNode(polydata, scene, name: str, node=None, color=None, opacity: float = 1.0):
    """A model node showing ``polydata`` (RAS mm), with a display node in the 3D view."""
    node = _newOrExistingNode(scene, node, "vtkMRMLModelNode", name)
    node.SetAndObservePolyData(polydata)
    node.CreateDefaultDisplayNodes()
    display = node.GetDisplayNode()
    if display is not None:
        if color is not None:
            display.SetColor(*color)
        display.SetOpacity(float(opacity))
        display.SetScalarVisibility(False)
        display.SetVisibility2D(True)
    return node


def pointsToModelNode(points_ras: np.ndarray, scene, name: str, node=None, color=(1.0, 1.0, 0.0)):
    """A model node of vertices (N x 3 RAS mm), e.g. the rib cage's interior points."""
    import vtk
    from vtk.util.numpy_support import numpy_to_vtk

    points_ras = np.asarray(points_ras, float).reshape(-1, 3)
    points = vtk.vtkPoints()
    points.SetData(numpy_to_vtk(np.ascontiguousarray(points_ras), deep=True))
    polydata = vtk.vtkPolyData()
    polydata.SetPoints(points)
    vertices = vtk.vtkCellArray()
    for index in range(len(points_ras)):
        vertices.InsertNextCell(1)
        vertices.InsertCellPoint(index)
    polydata.SetVerts(vertices)
    node = polyDataToModelNode(polydata, scene, name, node, color)
    if node.GetDisplayNode() is not None:
        node.GetDisplayNode().SetPointSize(4.0)
    return node


def modelNodeToPoints(node) -> np.ndarray:
    """The points (N x 3 RAS mm) of a model node."""
    from vtk.util.numpy_support import vtk_to_numpy

    polydata = node.GetPolyData() if node is not None else None
    if polydata is None or polydata.GetNumberOfPoints() == 0:
        raise GeometryError(f"model '{node.GetName() if node is not None else None}' has no points")
    return vtk_to_numpy(polydata.GetPoints().GetData()).astype(float)


def showVolumeRendering(volumeNode, preset: str = "CT-Chest-Contrast-Enhanced"):
    """Volume-render ``volumeNode`` in the 3D view (a preset when Slicer has its presets)."""
    import slicer

    logic = slicer.modules.volumerendering.logic()
    display = logic.GetFirstVolumeRenderingDisplayNode(volumeNode)
    if display is None:
        display = logic.CreateDefaultVolumeRenderingNodes(volumeNode)
    presetNode = logic.GetPresetByName(preset) if hasattr(logic, "GetPresetByName") else None
    if presetNode is not None:
        display.GetVolumePropertyNode().Copy(presetNode)
    else:  # no presets (plain Python): a grey ramp over the volume's positive values
        _rampVolumeProperty(display.GetVolumePropertyNode(), volumeNode)
    display.SetVisibility(True)
    return display


def _rampVolumeProperty(propertyNode, volumeNode) -> None:
    array = volumeNodeToArray(volumeNode)[0]
    positive = array[array > 0]
    high = float(np.percentile(positive, 99.5)) if positive.size else 1.0
    volumeProperty = propertyNode.GetVolumeProperty()
    opacity = volumeProperty.GetScalarOpacity()
    opacity.RemoveAllPoints()
    opacity.AddPoint(0.0, 0.0)
    opacity.AddPoint(0.02 * high, 0.0)  # voxels at 0 (outside the clip) stay transparent
    opacity.AddPoint(high, 0.15)
    colors = volumeProperty.GetRGBTransferFunction()
    colors.RemoveAllPoints()
    colors.AddRGBPoint(0.0, 0.0, 0.0, 0.0)
    colors.AddRGBPoint(high, 1.0, 0.95, 0.85)
