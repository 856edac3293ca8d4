"""Scores of a reconstruction against ground truth (masks, meshes, label volumes).

2D scores compare binary masks of the same shape. 3D scores compare a predicted
closed surface (``vtkPolyData``, RAS mm, in the image frame) or a predicted mask on
the frame grid with a truth label volume ``truth[i, j, k]`` on the same grid (see
``geometry``): overlap (Dice, Jaccard, volume ratio) on voxels and surface
distances (mm) between surface points.

Distances are measured from every query point to the nearest point of the other
full point set (KD-tree); very large query sets are subsampled deterministically
to ``MAX_POINTS`` so a 1 mm lung volume scores in seconds without biasing the
distances (the nearest-neighbour side is never thinned).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree
from skimage.measure import marching_cubes
from vtkmodules.util.numpy_support import numpy_to_vtk, vtk_to_numpy
from vtkmodules.vtkCommonCore import vtkPoints
from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData
from vtkmodules.vtkFiltersCore import vtkTriangleFilter
from vtkmodules.vtkImagingStencil import vtkImageStencilToImage, vtkPolyDataToImageStencil

from .errors import MaskError
from .geometry import check_spacing, ras_to_volume_index, volume_index_to_ras

MAX_POINTS = 50_000
"""Largest number of query points a surface-distance score uses (subsampled beyond)."""


# --- masks -------------------------------------------------------------------------
def _same_shape_masks(pred, truth) -> tuple[np.ndarray, np.ndarray]:
    """Both masks as bool arrays, or ``MaskError`` naming the two shapes."""
    pred = np.asarray(pred)
    truth = np.asarray(truth)
    if pred.shape != truth.shape:
        raise MaskError(f"predicted mask has shape {pred.shape} but truth mask has shape {truth.shape}")
    return pred.astype(bool), truth.astype(bool)


def pixel_accuracy(pred, truth) -> float:
    """Fraction (0..1) of pixels where the two binary masks agree."""
    pred, truth = _same_shape_masks(pred, truth)
    if pred.size == 0:
        raise MaskError("masks have no pixels")
    return float(np.count_nonzero(pred == truth) / pred.size)


def dice(pred, truth) -> float:
    """Dice coefficient 2|P∩T| / (|P|+|T|) of two binary masks (any dimension); 1.0 if both are empty."""
    pred, truth = _same_shape_masks(pred, truth)
    total = np.count_nonzero(pred) + np.count_nonzero(truth)
    if total == 0:
        return 1.0
    return float(2.0 * np.count_nonzero(pred & truth) / total)


def jaccard(pred, truth) -> float:
    """Jaccard index |P∩T| / |P∪T| of two binary masks (any dimension); 1.0 if both are empty."""
    pred, truth = _same_shape_masks(pred, truth)
    union = np.count_nonzero(pred | truth)
    if union == 0:
        return 1.0
    return float(np.count_nonzero(pred & truth) / union)


def mask_scores_2d(pred, truth) -> dict:
    """``{"accuracy", "dice", "jaccard"}`` of two binary masks of the same shape."""
    return {"accuracy": pixel_accuracy(pred, truth), "dice": dice(pred, truth), "jaccard": jaccard(pred, truth)}


def select_label(truth_labels, label=None) -> np.ndarray:
    """Bool mask of ``truth_labels``: non-zero voxels if ``label`` is None, else voxels in ``label`` (int or list)."""
    truth_labels = np.asarray(truth_labels)
    if label is None:
        return truth_labels != 0
    return np.isin(truth_labels, np.atleast_1d(np.asarray(label)))


# --- meshes -------------------------------------------------------------------------
def triangulate(polydata) -> vtkPolyData:
    """A copy of the mesh with polygons and strips split into triangles (vertices and lines dropped)."""
    if not isinstance(polydata, vtkPolyData):
        raise MaskError(f"predicted mesh is a {type(polydata).__name__}, not a vtkPolyData")
    tri = vtkTriangleFilter()
    tri.SetInputData(polydata)
    tri.PassVertsOff()
    tri.PassLinesOff()
    tri.Update()
    return tri.GetOutput()


def triangle_arrays(mesh: vtkPolyData) -> tuple[np.ndarray, np.ndarray]:
    """(points (N,3) mm, triangles (M,3) point ids) of a triangulated mesh (empty arrays stay empty)."""
    if mesh.GetNumberOfPoints() == 0 or mesh.GetNumberOfPolys() == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    points = vtk_to_numpy(mesh.GetPoints().GetData()).astype(float)
    triangles = vtk_to_numpy(mesh.GetPolys().GetConnectivityArray()).astype(np.int64).reshape(-1, 3)
    return points, triangles


def mesh_triangles(mesh: vtkPolyData) -> tuple[np.ndarray, np.ndarray]:
    """``triangle_arrays`` of a triangulated mesh that must have triangles (scoring an empty one is an error)."""
    if mesh.GetNumberOfPoints() == 0 or mesh.GetNumberOfPolys() == 0:
        raise MaskError("predicted mesh has no triangles")
    return triangle_arrays(mesh)


def polydata_from_arrays(points: np.ndarray, triangles: np.ndarray) -> vtkPolyData:
    """A triangle ``vtkPolyData`` of (N,3) points (mm) and (M,3) point ids."""
    poly = vtkPolyData()
    vtk_points = vtkPoints()
    vtk_points.SetData(numpy_to_vtk(np.ascontiguousarray(points, dtype=float), deep=True))
    poly.SetPoints(vtk_points)
    triangles = np.ascontiguousarray(triangles, dtype=np.int64).reshape(-1, 3)
    cells = vtkCellArray()
    offsets = np.arange(0, 3 * len(triangles) + 1, 3, dtype=np.int64)
    cells.SetData(numpy_to_vtk(offsets, deep=True), numpy_to_vtk(triangles.ravel(), deep=True))
    poly.SetPolys(cells)
    return poly


def signed_volume(points: np.ndarray, triangles: np.ndarray) -> float:
    """Signed volume (mm³) of a closed triangle mesh: positive when its normals point outward."""
    a, b, c = (points[triangles[:, n]] for n in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def outward(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Triangles wound so the closed mesh has positive volume (normals outward)."""
    return triangles[:, ::-1].copy() if signed_volume(points, triangles) < 0 else triangles


def voxelize_mesh(polydata, shape, voxel_mm: float) -> np.ndarray:
    """Bool volume ``[i, j, k]`` of ``shape``: voxels whose centre lies inside the closed mesh (RAS mm)."""
    v = check_spacing(voxel_mm, "voxel spacing")[0]
    shape = tuple(int(n) for n in shape)
    if len(shape) != 3 or min(shape) < 1:
        raise MaskError(f"volume shape {shape} is not three positive sizes")
    mesh = triangulate(polydata)
    points = mesh_triangles(mesh)[0]
    # Index space (i, j, k) as VTK (x, y, z): origin 0, spacing 1, voxel centres on integers.
    index_points = vtkPoints()
    index_points.SetData(numpy_to_vtk(np.ascontiguousarray(ras_to_volume_index(points, v)), deep=True))
    index_mesh = vtkPolyData()
    index_mesh.SetPoints(index_points)
    index_mesh.SetPolys(mesh.GetPolys())
    stencil = vtkPolyDataToImageStencil()
    stencil.SetInputData(index_mesh)
    stencil.SetOutputOrigin(0.0, 0.0, 0.0)
    stencil.SetOutputSpacing(1.0, 1.0, 1.0)
    stencil.SetOutputWholeExtent(0, shape[0] - 1, 0, shape[1] - 1, 0, shape[2] - 1)
    to_image = vtkImageStencilToImage()
    to_image.SetInputConnection(stencil.GetOutputPort())
    to_image.SetInsideValue(1)
    to_image.SetOutsideValue(0)
    to_image.SetOutputScalarTypeToUnsignedChar()
    to_image.Update()
    scalars = vtk_to_numpy(to_image.GetOutput().GetPointData().GetScalars())
    # VTK memory is x-fastest: (z, y, x) = (k, j, i) in C order.
    return np.ascontiguousarray(scalars.reshape(shape[2], shape[1], shape[0]).transpose(2, 1, 0) != 0)


def mesh_surface_points(polydata, spacing_mm: float = 0.5, seed: int = 0) -> np.ndarray:
    """(N,3) RAS points (mm) on a mesh: its vertices plus about one area-uniform sample per ``spacing_mm``²."""
    s = check_spacing(spacing_mm, "surface sampling spacing")[0]
    points, triangles = mesh_triangles(triangulate(polydata))
    a, b, c = (points[triangles[:, n]] for n in range(3))
    areas = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = float(areas.sum())
    count = int(min(np.ceil(total / s**2), 20 * MAX_POINTS))
    if count == 0 or total <= 0:
        return points[np.unique(triangles)]
    rng = np.random.default_rng(seed)
    which = rng.choice(len(triangles), size=count, p=areas / total)
    u, w = rng.random(count), rng.random(count)
    flip = u + w > 1
    u[flip], w[flip] = 1 - u[flip], 1 - w[flip]
    samples = a[which] + u[:, None] * (b[which] - a[which]) + w[:, None] * (c[which] - a[which])
    return np.concatenate([points[np.unique(triangles)], samples])


def mask_surface_points(mask, voxel_mm: float) -> np.ndarray:
    """(N,3) RAS points (mm) of the marching-cubes surface (level 0.5) of a frame mask ``[i, j, k]``."""
    v = check_spacing(voxel_mm, "voxel spacing")[0]
    mask = np.asarray(mask).astype(bool)
    if mask.ndim != 3:
        raise MaskError(f"mask has shape {mask.shape}, not a 3D volume")
    nonzero = np.nonzero(mask)
    if len(nonzero[0]) == 0:
        raise MaskError("mask is empty: it has no surface")
    lo = np.array([n.min() for n in nonzero])
    hi = np.array([n.max() for n in nonzero]) + 1
    crop = mask[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
    padded = np.pad(crop, 1).astype(np.float32)  # closes surfaces touching the border
    verts = marching_cubes(padded, level=0.5)[0]
    return volume_index_to_ras(verts + (lo - 1), v)


# --- surface distances ----------------------------------------------------------------
def _as_points(points, what: str) -> np.ndarray:
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(points) == 0:
        raise MaskError(f"{what} has no points")
    return points


def subsample_points(points, max_points: int = MAX_POINTS, seed: int = 0) -> np.ndarray:
    """At most ``max_points`` of ``points`` (a deterministic random subset when there are more)."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(points) <= max_points:
        return points
    rng = np.random.default_rng(seed)
    return points[np.sort(rng.choice(len(points), size=max_points, replace=False))]


def surface_distances(points_a, points_b, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Directed nearest-point distances (mm): (each point of A to B, each point of B to A).

    Query sets larger than ``max_points`` are subsampled; the nearest-point side is always complete.
    """
    a = _as_points(points_a, "first surface")
    b = _as_points(points_b, "second surface")
    a_to_b = cKDTree(b).query(subsample_points(a, max_points), workers=-1)[0]
    b_to_a = cKDTree(a).query(subsample_points(b, max_points), workers=-1)[0]
    return a_to_b, b_to_a


def surface_distance_scores(points_a, points_b, max_points: int = MAX_POINTS) -> dict:
    """Symmetric surface distances (mm) between two point sets.

    ``mean_surface_distance_mm`` is the mean over both directed distance sets together,
    ``hausdorff95_mm`` the larger of the two directed 95th percentiles.
    """
    a_to_b, b_to_a = surface_distances(points_a, points_b, max_points)
    return {
        "mean_surface_distance_mm": float(np.concatenate([a_to_b, b_to_a]).mean()),
        "hausdorff95_mm": float(max(np.percentile(a_to_b, 95), np.percentile(b_to_a, 95))),
        "mean_a_to_b_mm": float(a_to_b.mean()),
        "mean_b_to_a_mm": float(b_to_a.mean()),
    }


def fraction_within(points_truth, points_pred, tolerance_mm: float, max_points: int = MAX_POINTS) -> float:
    """Fraction (0..1) of truth surface points within ``tolerance_mm`` of the predicted surface (coverage)."""
    tol = float(tolerance_mm)
    if not np.isfinite(tol) or tol < 0:
        raise ValueError(f"tolerance is {tolerance_mm} mm (must be a finite, non-negative number)")
    truth = subsample_points(_as_points(points_truth, "truth surface"), max_points)
    pred = _as_points(points_pred, "predicted surface")
    return float(np.mean(cKDTree(pred).query(truth, workers=-1)[0] <= tol))


# --- volumes --------------------------------------------------------------------------
def volume_scores(pred, truth_labels, voxel_mm: float, label=None, mesh_spacing_mm: float = 0.5) -> dict:
    """Overlap and surface scores of a prediction against a truth label volume on the frame grid.

    ``pred`` is a closed ``vtkPolyData`` (RAS mm; voxelized on the truth grid, surface sampled
    every ``mesh_spacing_mm``) or a mask of the truth shape. ``label`` (int or list) selects the
    truth labels; None means every non-zero voxel. Volumes are voxel counts in ml, distances in mm.
    """
    v = check_spacing(voxel_mm, "voxel spacing")[0]
    truth_labels = np.asarray(truth_labels)
    if truth_labels.ndim != 3:
        raise MaskError(f"truth label volume has shape {truth_labels.shape}, not a 3D volume")
    truth = select_label(truth_labels, label)
    if not truth.any():
        what = "non-zero voxels" if label is None else f"label {label}"
        raise MaskError(f"truth volume has no {what}: nothing to score against")
    if isinstance(pred, vtkPolyData):
        pred_mask = voxelize_mesh(pred, truth.shape, v)
        if not pred_mask.any():
            raise MaskError("predicted mesh is empty: it encloses no voxel of the truth grid")
        pred_points = mesh_surface_points(pred, mesh_spacing_mm)
    else:
        pred_mask, truth = _same_shape_masks(pred, truth)
        if not pred_mask.any():
            raise MaskError("predicted mask is empty")
        pred_points = mask_surface_points(pred_mask, v)
    distances = surface_distance_scores(pred_points, mask_surface_points(truth, v))
    voxel_ml = v**3 / 1000.0
    pred_ml = np.count_nonzero(pred_mask) * voxel_ml
    truth_ml = np.count_nonzero(truth) * voxel_ml
    return {
        "dice": dice(pred_mask, truth),
        "jaccard": jaccard(pred_mask, truth),
        "volume_ratio": float(pred_ml / truth_ml),
        "pred_volume_ml": float(pred_ml),
        "truth_volume_ml": float(truth_ml),
        "mean_surface_distance_mm": distances["mean_surface_distance_mm"],
        "hausdorff95_mm": distances["hausdorff95_mm"],
    }
