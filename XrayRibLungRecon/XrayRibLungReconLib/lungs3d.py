"""The 3D lungs from the PA lung fields and the rib cage (method.md section 5, and beyond it).

The paper's construction, per lung:

1. **extrusion**: the lung's PA contour extruded along the anterior-posterior axis over
   the rib cage's depth (a closed prism, flat sides);
2. **hull**: the rib-cage interior, ``vtkDelaunay3D`` of the interior-cluster vertices of
   all deformed ribs (a convex closed surface);
3. **intersection**: the Boolean intersection of the two (``manifold3d`` by default,
   ``vtkBooleanOperationPolyDataFilter`` selectable); a failed Boolean raises
   ``GeometryError``, it is never passed on;
4. **refined**: cleaned, triangulated, checked manifold, evened to about 3000 triangles
   (a Boolean's long flat faces split, a marching-cubes surface decimated), then
   ``vtkQuadricDecimation`` to a reduction fraction and ``vtkLoopSubdivisionFilter``.
   ``LungRefiner`` caches the evened mesh so a slider only re-runs the last two.

Beyond the paper (``LungOptions.method = "support"``, the default; each part measured
against the plain construction in ``Testing/benchmarks/benchmark_lungs3d.py``): the PA
lung field a radiologist draws stops at the heart and the diaphragm, while a third of
the lung lies behind them. The support replaces each field by its convex hull (the lung
behind the heart's notch and the hilum) but carves the notch again over the front half
of the depth (the heart sits anteriorly); continues each column below the field over the
back of the depth only, to 15 mm below the lung's own field (the posterior costophrenic
recess behind the dome); widens the right field toward the spine over the back half
(the paravertebral lung behind the mediastinum) and, by up to 40 mm between 35 and 85 % of
the depth, toward the midline (the azygo-oesophageal recess between the heart and the
spine); and, when the lateral lung field is
known, cuts it with the extruded lateral field -- except from below along the drawn PA field's
own rays: such a ray meets no organ below the diaphragm, while the lateral field's bottom is
the higher dome of the two, so the lung beside the dome (the costophrenic recesses) lies below
it -- and widens the drawn field medially in front, by 25 mm at the front of the cage tapering
to 0 at 35 % of its depth (the anterior junction, where the lungs reach toward the midline in
front of the mediastinum's widest part; cut by the lateral field, so only with one). The wedge, the
recess and the paravertebral band follow the patient's rotation estimated from the rib cage (a turned chest moves
the midline in front of and behind the mediastinum sideways in the PA view, ``medial_shift_mm``; the band then also
on the left, whose back the turn may move behind the spine), and with a lateral field the posterior recess also
reaches below the lateral field's bottom, down to the lung's own PA field bottom (the lateral field ends at the
higher dome, the lung behind the lower one lies below it). The
voxels of the support inside the cage hull (``voxel_mm`` grid) are meshed by marching cubes after ``smoothing_mm`` of
Gaussian smoothing (at ``surface_level``, slightly outside the voxel boundary to make up for the
smoothing's and the subdivision's shrinkage), then refined like the intersection.

Tried and dropped (measured worse, benchmark cases): a superellipse diaphragm dome inscribed in the
box where both fields have ended (Dice -0.03 to -0.05); the same symmetric argument for the lateral
field's rays below the PA field (Dice -0.01 to -0.03); a paravertebral band to a fixed distance from
the cage's midline; a hilar carve of the convex fill at mid depth; an anterior band of constant width
(the wedge is 0.1 mm better); carving the right lung by a notch;
widening the left lung toward the spine (also as a recess); the cage's front moved 10-20 mm forward (toward
the sternum, in front of the chord between the costochondral ends: worse at -5 deg); an outer shell of the cage
below the fields (the recesses around the domes: far too deep medially, 95 % distance doubled); continuing
the columns below the field over the whole depth without a lateral field (1.4-1.6 x the volume). Also a
two-view tomography reading each ray's lung thickness from the image darkness. The display gamma is recovered
from the images alone (both views integrate the same attenuation per slice), but the no-lung level of
a ray is not: interpolated across the field it misses the body's shape, and lateral
rays also cross the arms, so the thickness estimates correlated only 0.5-0.6 with the
truth and the lungs came out at a third of their volume. The patient's rotation (``LungOptions.rotation``,
each lung cut to its part of the lateral field, see ``lateral_fields_per_lung``) is kept selectable but off:
on the reference CT the lung already stays inside its own part of the lateral field (the heart's notch, the
cage), so the cut removes true lung (mean distance +0.04 to +0.47 mm); moving each lung's lateral field by half
the depth difference instead was worse too (+0.06 / -0.01 / +0.17 mm).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull
from skimage import measure
from skimage.morphology import convex_hull_image
from vtkmodules.util.numpy_support import numpy_to_vtk, vtk_to_numpy
from vtkmodules.vtkCommonCore import vtkIntArray, vtkPoints
from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData
from vtkmodules.vtkFiltersCore import (
    vtkAppendPolyData,
    vtkCleanPolyData,
    vtkDelaunay3D,
    vtkMassProperties,
    vtkQuadricDecimation,
    vtkTriangleFilter,
)
from vtkmodules.vtkFiltersGeneral import vtkBooleanOperationPolyDataFilter
from vtkmodules.vtkFiltersGeometry import vtkDataSetSurfaceFilter
from vtkmodules.vtkFiltersModeling import vtkLoopSubdivisionFilter

from .errors import GeometryError, MaskError
from .geometry import ImageFrame
from .scores import outward, polydata_from_arrays, triangle_arrays, triangulate, voxelize_mesh

try:  # optional: fast, guaranteed-manifold Booleans
    import manifold3d
except ImportError:  # pragma: no cover - exercised only without the package
    manifold3d = None

SIDES = ("left", "right")
LUNG_LABELS = {"left": 1, "right": 2}  # as in the truth lungs.nrrd
ENGINES = ("manifold", "vtk")
METHODS = ("support", "plain")
ROTATIONS = ("from_cage", "none")
GAP_WARNING_MM = 15.0  # lung fields this far beyond the rib cage (about half a rib spacing) are warned about
LEVEL_WITH_LATERAL = 0.42  # the support's iso-level when the lateral field bounds it (LungOptions.surface_level)


def _check_rotation_option(name: str, value) -> None:
    if isinstance(value, str):
        if value not in ROTATIONS:
            raise GeometryError(f"lung option {name} is {value!r} (must be one of {', '.join(ROTATIONS)} or an angle "
                                "in degrees)")
    elif isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value)
                                         and abs(value) <= 45.0):
        raise GeometryError(f"lung option {name} is {value!r} (an angle must be a number within +-45 degrees)")


@dataclass
class LungOptions:
    """Settings of the lung stage. Lengths in mm."""

    method: str = "support"  # "support" (beyond the paper) or "plain" (the paper's intersection)
    convex_fields: bool = True  # support: each PA field's convex hull (the lung behind the heart's notch)
    extend_down: bool = True  # support with a lateral field: PA field columns down to the cage's bottom
    engine: str = "manifold"  # Boolean engine: "manifold" or "vtk" (falls back to vtk without manifold3d)
    # quadric decimation reduction (0..1 of the evened mesh's triangles): the largest reduction within 0.001
    # of the best mean Dice in the sweep of benchmark_lungs3d.py (4 cases x 2 support inputs, reference CT,
    # with the anatomical priors: 0.0/0.5/0.7/0.8/0.9/0.95 -> 0.8509/0.8511/0.8514/0.8516/0.8514/0.8462) that does
    # not move the surface: 0.9 is within 0.001 Dice but raised the mean distance by 0.02-0.11 mm on 9 settings
    reduction: float = 0.8
    subdivisions: int = 1  # Loop subdivision passes
    contour_step_mm: float = 3.0  # vertex spacing of the discretized PA contour
    depth_margin_mm: float = 5.0  # the extrusion reaches this far beyond the cage's depth
    voxel_mm: float = 2.5  # working grid of the support (2.0 measured no better, twice the time)
    smoothing_mm: float = 3.0  # Gaussian smoothing of the support before meshing
    surface_level: float | None = None  # iso-level of the smoothed support (0.5: the voxel boundary; below 0.5 the
    #   surface moves outward, about 0.6 mm at 0.42 with 3 mm smoothing). None: 0.42 with a lateral field, 0.5 without.
    #   Measured on the benchmark sweep: the support bounded by the lateral field comes out small (smoothing and Loop
    #   subdivision shrink the convex lung): 0.5 / 0.42 / 0.35 -> mean distance 5.04 / 4.96 / 4.95 mm, volume -9.9 /
    #   -6.5 / -3.5 %; without a lateral field it comes out large already (0 to +19 %), and 0.42 added 3.7 points
    # beyond the paper, anatomical priors of the support (chosen on the benchmark's 3 cases of the one reference CT)
    heart_depth_fraction: float = 0.5  # the heart's notch (convex fill medial to the drawn field) is carved over
    #   this front fraction of the cage depth: the heart sits anteriorly, lung lies behind it
    heart_sides: tuple = ("left",)  # lungs with a cardiac notch (carving the right lung was measured worse)
    posterior_medial_mm: float = 10.0  # the field widened toward the spine over the back half of the depth (the
    #   paravertebral lung hidden behind the mediastinum in the PA view), moved by the rotation (``prior_rotation``);
    #   0 turns the band off on both sides
    posterior_medial_sides: tuple = ("right",)  # the left lung's notch fill already reaches behind the heart (the
    #   other side gets only the rotation's part)
    posterior_down_fraction: float = 0.4  # the columns continue below the field over this back fraction of the
    #   depth (the posterior costophrenic recess lies below the dome, the anterior one does not)
    bottom_margin_mm: float | None = 15.0  # ... down to this far below the lung's own field bottom (None: no limit)
    bottom_margin_lateral_mm: float | None = 25.0  # the same with a lateral field, which bounds the recess itself (its
    #   bottom at the back is the posterior costophrenic angle, below the PA view's lateral one). With the lateral
    #   field, 15 / 20 / 25 / 35 mm -> mean distance 4.57/4.72/5.02, 4.53/4.72/5.00, 4.55/4.71/4.99, 4.60/4.76/5.00
    #   (a plateau), and 25 is 0.03-0.05 mm better than 15 on each of 4 held-out settings; without it 25 was worse
    #   (5.52/5.86 -> 5.68/6.05 mm, volume +2 points)
    anterior_medial_mm: float = 25.0  # the drawn field widened medially by this at the front of the cage, tapering
    #   to 0 at ``anterior_medial_fraction`` of the depth (the anterior junction: in front of the great vessels and
    #   the heart the lungs reach toward the sternum's midline, further medially than the mediastinum's widest part)
    anterior_medial_fraction: float = 0.35
    recess_medial_mm: float = 40.0  # the field widened medially by up to this between the heart and the spine (the
    #   azygo-oesophageal recess: behind the heart and in front of the vertebral body the right lung reaches toward
    #   the midline, hidden by the heart in the PA view), peaking at the middle of ``recess_depth`` (depth fractions,
    #   0 front, 1 back), 0 at its ends; cut by the lateral field when given. Measured on the benchmark's 3 cases
    #   (true inputs + lateral field, mean distance): off 4.74/4.91/5.22 mm; 30 mm over (0.3, 0.7) 4.71/4.88/5.12;
    #   40 over (0.35, 0.85) 4.57/4.72/5.02; 45 the same (4.58/4.75/5.00); 40 over (0.4, 0.9) 4.54/4.69/5.06; on the
    #   left lung too: worse (the convex fill behind the heart already reaches there)
    recess_depth: tuple = (0.35, 0.85)
    recess_sides: tuple = ("right",)
    pa_rays_below_dome: bool = True  # with a lateral field: the rays of the drawn PA field meet no organ below the
    #   diaphragm, so there the lateral field only bounds the lung in front, behind and above, not from below (the
    #   lateral field's bottom is the higher dome of the two, the lung beside the dome lies below it)
    recess_below_dome: bool = True  # with a lateral field: the posterior recess (``posterior_down_fraction``) also
    #   reaches below the lateral field's bottom, down to the lung's own PA field bottom (the same argument: the lung
    #   behind the lower dome lies below the higher one). Measured on 7 settings (true inputs + lateral field, with
    #   ``prior_rotation``): mean distance 4.74 -> 4.53 mm, worst 5.53 -> 4.84 mm, 95 % distance 18-26 -> 16-18 mm;
    #   a margin below the field bottom (5 / 10 mm) was worse (4.60 / 4.67)
    prior_rotation: str | float = "from_cage"  # the patient's rotation the medial priors follow: "from_cage" (the
    #   rib cage's estimate), "none" or an angle (degrees, as ``rotation``). Turning the chest by a moves a point at
    #   depth d (mm in front of the cage's mid-depth) by -d sin(a) toward the patient's left in the PA view, so the
    #   anterior wedge and the recess reach that much further medially on one side and less on the other
    #   (``medial_shift_mm``). Measured on 7 settings (-8..+8 deg, true inputs + lateral field, the cage's estimate
    #   then from the anterior ends): mean distance 4.92 -> 4.74 mm, worst (-8 deg) 6.03 -> 5.53 mm; the angle x 1.5
    #   was no better (4.76); following the rotation in the depth fractions too (the wedge's, the heart's, the
    #   recess's) was worse (-8 deg: 5.62); the shift taken about 0.3 / 0.7 / 0.85 / 1.0 of the depth instead of the
    #   middle: 4.79 / 4.64 / 4.67 / 4.76 against 4.66 mm (9 settings), the middle kept as the untuned choice. The
    #   paravertebral band following it too (on both sides): 4.61 -> 4.55 mm (9 settings, lateral-arcs estimate), -10
    #   deg 5.16 -> 5.05; a left recess moved the same way added nothing
    rotation: str | float = "none"  # the patient's rotation about the vertical axis, for the lateral field (support
    #   only): "none", "from_cage" (the rib cage's estimate passed to reconstruct_lungs as ``rotation``) or an angle
    #   (degrees, + turns the patient's left side forward, as simulation.SimulationSettings.rotation_deg). The lateral
    #   view superimposes both lungs, so on a rotated chest each lung's depths are only part of the lateral field: each
    #   lung is cut by the field and the field shifted by the lungs' depth difference (``lateral_fields_per_lung``).
    #   Not the default: measured worse on all 3 benchmark cases (true inputs, mean distance 4.74/4.91/5.22 mm ->
    #   5.18/4.95/5.69 with "from_cage"; any fixed angle -2..-6 or +3 on the -5 deg case worse too): the lung stays
    #   inside its part of the lateral field already (heart notch, cage), the cut only removes true lung. End to end
    #   (automatic lateral field, too large) it helped a little (6.29/5.50/7.36 -> 6.25/5.46/7.14 mm) though the
    #   segmented ribs' estimate missed the rotation (-5.0/+0.9/-1.7 deg): a generic trim, not the rotation

    def __post_init__(self):
        if self.method not in METHODS:
            raise GeometryError(f"lung method is {self.method!r} (must be one of {', '.join(METHODS)})")
        if self.engine not in ENGINES:
            raise GeometryError(f"Boolean engine is {self.engine!r} (must be one of {', '.join(ENGINES)})")
        if self.surface_level is not None and not 0.0 < self.surface_level < 1.0:
            raise GeometryError(f"lung option surface_level is {self.surface_level} (must be in (0, 1))")
        if not 0.0 <= self.reduction < 1.0:
            raise GeometryError(f"reduction is {self.reduction} (must be in [0, 1))")
        for name in ("contour_step_mm", "voxel_mm"):
            if not getattr(self, name) > 0:
                raise GeometryError(f"lung option {name} is {getattr(self, name)} (must be positive)")
        for name in ("heart_depth_fraction", "posterior_down_fraction", "anterior_medial_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise GeometryError(f"lung option {name} is {getattr(self, name)} (must be in [0, 1])")
        margins = [m for m in (self.bottom_margin_mm, self.bottom_margin_lateral_mm) if m is not None]
        if self.posterior_medial_mm < 0 or self.anterior_medial_mm < 0 or any(m < 0 for m in margins):
            raise GeometryError("lung options posterior_medial_mm, anterior_medial_mm, bottom_margin_mm and "
                                "bottom_margin_lateral_mm must not be negative")
        for name in ("rotation", "prior_rotation"):
            _check_rotation_option(name, getattr(self, name))
        if not self.recess_medial_mm >= 0:
            raise GeometryError(f"lung option recess_medial_mm is {self.recess_medial_mm} (must not be negative)")
        if not (len(self.recess_depth) == 2 and 0.0 <= self.recess_depth[0] < self.recess_depth[1] <= 1.0):
            raise GeometryError(f"lung option recess_depth is {self.recess_depth!r} (must be two depth fractions "
                                "0 <= front < back <= 1)")
        for name in ("heart_sides", "posterior_medial_sides", "recess_sides"):
            unknown = set(getattr(self, name)) - set(SIDES)
            if unknown:
                raise GeometryError(f"lung option {name} names {sorted(unknown)} (sides are 'left', 'right')")


@dataclass
class LungModels:
    """Both lungs as closed surfaces (RAS mm, image frame) with every stage, volumes and timings."""

    meshes: dict[str, vtkPolyData]  # 'left', 'right': refined closed surfaces
    stages: dict[str, dict[str, vtkPolyData]]  # stage -> side -> mesh ('extrusion', 'hull', 'intersection', ...)
    volumes_ml: dict[str, float]
    timings_s: dict[str, float]
    warnings: list[str] = field(default_factory=list)

    def merged(self) -> vtkPolyData:
        """Both lungs in one mesh with the cell array ``lung`` = 1 (left) / 2 (right)."""
        return merge_lungs(self.meshes)

    @property
    def unrefined(self) -> dict[str, vtkPolyData]:
        """The meshes the refinement started from (the last construction stage: the support,
        the lateral carve or the intersection): what the reduction slider refines again."""
        for stage in ("support", "lateral", "intersection"):
            if stage in self.stages:
                return self.stages[stage]
        return {}


# --- mesh helpers ------------------------------------------------------------------------

def arrays_from_polydata(poly: vtkPolyData) -> tuple[np.ndarray, np.ndarray]:
    """(points (N,3) mm, triangles (M,3)) of a mesh, triangulated first."""
    return triangle_arrays(triangulate(poly))


def edge_counts(poly: vtkPolyData) -> tuple[int, int]:
    """(boundary edges, non-manifold edges) of a mesh; (0, 0) for a closed 2-manifold."""
    _, triangles = arrays_from_polydata(poly)
    if len(triangles) == 0:
        return 0, 0
    edges = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return int(np.count_nonzero(counts == 1)), int(np.count_nonzero(counts > 2))


def is_watertight(poly: vtkPolyData) -> bool:
    """True when the mesh has triangles and every edge is shared by exactly two of them."""
    if poly is None or poly.GetNumberOfPolys() == 0:
        return False
    return edge_counts(poly) == (0, 0)


def is_consistently_oriented(poly: vtkPolyData) -> bool:
    """True when the mesh is watertight and every directed edge occurs once (neighbours wound alike)."""
    if not is_watertight(poly):
        return False
    _, triangles = arrays_from_polydata(poly)
    directed = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    return len(np.unique(directed, axis=0)) == len(directed)


def mesh_volume_ml(poly: vtkPolyData) -> float:
    """Enclosed volume (mL) of a closed mesh in mm."""
    if poly.GetNumberOfPolys() == 0:
        return 0.0
    mass = vtkMassProperties()
    mass.SetInputData(_triangulated(poly))
    mass.Update()
    return float(mass.GetVolume()) / 1000.0


def _triangulated(poly: vtkPolyData) -> vtkPolyData:
    tri = vtkTriangleFilter()
    tri.SetInputData(poly)
    tri.Update()
    return tri.GetOutput()


def merge_lungs(meshes: dict[str, vtkPolyData]) -> vtkPolyData:
    """One mesh of the given lungs with the cell array ``lung`` (1 left, 2 right)."""
    append = vtkAppendPolyData()
    for side in SIDES:
        if side not in meshes:
            continue
        mesh = vtkPolyData()
        mesh.DeepCopy(meshes[side])
        labels = vtkIntArray()
        labels.SetName("lung")
        labels.SetNumberOfTuples(mesh.GetNumberOfCells())
        labels.Fill(LUNG_LABELS[side])
        mesh.GetCellData().AddArray(labels)
        append.AddInputData(mesh)
    if append.GetNumberOfInputConnections(0) == 0:
        raise GeometryError("no lung mesh to merge")
    append.Update()
    return append.GetOutput()


def write_lungs_vtp(path, models: LungModels) -> None:
    """Write both lungs to ``path`` (.vtp, RAS mm) with the cell array ``lung``."""
    from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter

    writer = vtkXMLPolyDataWriter()
    writer.SetFileName(str(path))
    writer.SetInputData(models.merged())
    if not writer.Write():
        raise GeometryError(f"could not write the lungs to {path}")


# --- inputs ------------------------------------------------------------------------------

def split_lung_mask(lung_mask_pa: np.ndarray, frame: ImageFrame) -> dict[str, np.ndarray]:
    """Left and right lung fields of a PA mask: the two largest regions, the one on the image's
    right half is the patient's left lung. A single region is cut at the image midline."""
    mask = np.asarray(lung_mask_pa)
    if mask.shape != tuple(frame.pa_shape):
        raise MaskError(f"PA lung mask has shape {mask.shape} but the PA image is {tuple(frame.pa_shape)}")
    mask = mask.astype(bool)
    if not mask.any():
        raise MaskError("PA lung mask is empty: no lung field to extrude")
    labels, count = ndimage.label(mask)
    sizes = ndimage.sum_labels(mask, labels, np.arange(1, count + 1))
    order = np.argsort(sizes)[::-1] + 1
    middle = mask.shape[1] / 2.0
    if count == 1 or sizes[order[1] - 1] < 0.1 * sizes[order[0] - 1]:
        region = labels == order[0]
        cols = np.arange(mask.shape[1])
        fields = {"left": region & (cols >= middle)[None, :], "right": region & (cols < middle)[None, :]}
    else:
        a, b = (labels == order[0]), (labels == order[1])
        a_is_left = ndimage.center_of_mass(a)[1] > ndimage.center_of_mass(b)[1]
        fields = {"left": a if a_is_left else b, "right": b if a_is_left else a}
    for side in SIDES:
        if fields[side].sum() < 20:
            raise MaskError(f"PA lung mask has no {side} lung field (the patient's left lung is on the image's "
                            "right half)")
    return fields


def check_interior_points(points) -> np.ndarray:
    """Interior rib-cage points as an (N,3) float array, or ``GeometryError`` naming the problem."""
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise GeometryError(f"interior points have shape {points.shape}, not (N, 3) RAS mm")
    if not np.isfinite(points).all():
        raise GeometryError("interior points contain NaN or infinite coordinates")
    if len(points) < 4 or np.linalg.matrix_rank(points - points.mean(axis=0)) < 3:
        raise GeometryError(f"{len(points)} interior points do not span a 3D rib cage (need 4+ not on one plane)")
    return points


# --- 1. extrusion ------------------------------------------------------------------------

def field_contour_px(region: np.ndarray, step_px: float) -> np.ndarray:
    """Outer contour (N,2) (row, col) of the largest region, vertices about ``step_px`` apart, open ring."""
    padded = np.pad(region.astype(float), 1)
    contours = measure.find_contours(padded, 0.5)
    if not contours:
        raise MaskError("lung field has no contour")
    contour = max(contours, key=len)[:-1] - 1.0
    lengths = np.linalg.norm(np.diff(contour, axis=0, append=contour[:1]), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(lengths)])
    count = max(8, int(round(arc[-1] / step_px)))
    closed = np.vstack([contour, contour[:1]])
    at = np.linspace(0.0, arc[-1], count, endpoint=False)
    return np.stack([np.interp(at, arc, closed[:, 0]), np.interp(at, arc, closed[:, 1])], axis=1)


def triangulate_polygon(xy: np.ndarray) -> np.ndarray:
    """Triangles (M,3) of a simple polygon (N,2), counter-clockwise input."""
    if manifold3d is not None:
        return np.asarray(manifold3d.triangulate([np.ascontiguousarray(xy, dtype=float)]), dtype=np.int64)
    from vtkmodules.vtkFiltersGeneral import vtkContourTriangulator

    poly = polydata_from_arrays(np.column_stack([xy, np.zeros(len(xy))]), np.zeros((0, 3), np.int64))
    lines = vtkCellArray()
    lines.InsertNextCell(len(xy) + 1)
    for n in list(range(len(xy))) + [0]:
        lines.InsertCellPoint(n)
    poly.SetLines(lines)
    tri = vtkContourTriangulator()
    tri.SetInputData(poly)
    tri.Update()
    return vtk_to_numpy(tri.GetOutput().GetPolys().GetConnectivityArray()).astype(np.int64).reshape(-1, 3)


def prism(polygon: np.ndarray, embed, range_mm: tuple[float, float]) -> vtkPolyData:
    """Closed prism of a simple 2D polygon (N,2) mm swept over ``range_mm`` along the third axis;
    ``embed(polygon, value)`` returns the (N,3) RAS points of the polygon at that value."""
    area = 0.5 * np.sum(polygon[:, 0] * np.roll(polygon[:, 1], -1) - np.roll(polygon[:, 0], -1) * polygon[:, 1])
    if area < 0:
        polygon = polygon[::-1]
    cap = triangulate_polygon(polygon)
    n = len(polygon)
    points = np.vstack([embed(polygon, min(range_mm)), embed(polygon, max(range_mm))])
    ring = np.arange(n)
    nxt = np.roll(ring, -1)
    sides = np.vstack([np.column_stack([nxt, ring, ring + n]), np.column_stack([nxt, ring + n, nxt + n])])
    triangles = np.vstack([cap, cap[:, ::-1] + n, sides])
    return polydata_from_arrays(points, outward(points, triangles))


def extrude_contour(contour_px: np.ndarray, frame: ImageFrame, a_range_mm: tuple[float, float]) -> vtkPolyData:
    """Closed prism: the PA contour (row, col px) extruded along A between ``a_range_mm`` (RAS mm)."""
    rs = frame.pa_pixel_to_ras(contour_px[:, 0], contour_px[:, 1])[:, [0, 2]]  # (R, S) mm
    return prism(rs, lambda p, a: np.column_stack([p[:, 0], np.full(len(p), a), p[:, 1]]), a_range_mm)


# --- 2. the rib-cage interior ---------------------------------------------------------------

def cage_hull(points: np.ndarray) -> vtkPolyData:
    """The rib-cage interior: the surface of ``vtkDelaunay3D`` of the points (RAS mm), closed and outward.

    With near-degenerate points Delaunay 3D can leave a surface that is not closed, not manifold or has
    sliver faces of no definite orientation; the convex hull it should be is then computed directly
    (manifold3d, else qhull).
    """
    vtk_points = vtkPoints()
    vtk_points.SetData(numpy_to_vtk(np.ascontiguousarray(points, dtype=float), deep=True))
    cloud = vtkPolyData()
    cloud.SetPoints(vtk_points)
    delaunay = vtkDelaunay3D()
    delaunay.SetInputData(cloud)
    delaunay.SetAlpha(0.0)
    surface = vtkDataSetSurfaceFilter()
    surface.SetInputConnection(delaunay.GetOutputPort())
    clean = vtkCleanPolyData()
    clean.SetInputConnection(surface.GetOutputPort())
    clean.Update()
    hull_points, triangles = arrays_from_polydata(clean.GetOutput())
    hull = _outward_convex(hull_points, triangles) if len(triangles) >= 4 else None
    if hull is not None and is_consistently_oriented(hull):
        return hull
    if manifold3d is not None:
        solid = manifold3d.Manifold.hull_points(np.ascontiguousarray(points, dtype=np.float64)).to_mesh()
        return polydata_from_arrays(np.asarray(solid.vert_properties, dtype=float)[:, :3],
                                    np.asarray(solid.tri_verts, dtype=np.int64))
    qhull = ConvexHull(points)
    triangles = qhull.simplices.astype(np.int64)
    a, b, c = (points[triangles[:, n]] for n in range(3))
    flip = np.einsum("ij,ij->i", np.cross(b - a, c - a), qhull.equations[:, :3]) < 0
    triangles[flip] = triangles[flip][:, ::-1]
    return polydata_from_arrays(points, triangles)


def _outward_convex(points: np.ndarray, triangles: np.ndarray) -> vtkPolyData:
    """The convex surface with unused points dropped and every triangle facing away from the centre."""
    used = np.unique(triangles)
    remap = np.full(len(points), -1)
    remap[used] = np.arange(len(used))
    points, triangles = points[used], remap[triangles]
    centre = points.mean(axis=0)
    a, b, c = (points[triangles[:, n]] for n in range(3))
    inward = np.einsum("ij,ij->i", np.cross(b - a, c - a), (a + b + c) / 3.0 - centre) < 0
    triangles[inward] = triangles[inward][:, ::-1]
    return polydata_from_arrays(points, triangles)


# --- 3. Boolean intersection ------------------------------------------------------------------

def _check_boolean_result(result: vtkPolyData, engine: str) -> vtkPolyData:
    if result is None or result.GetNumberOfPolys() == 0:
        raise GeometryError(f"the {engine} Boolean intersection is empty: the lung field and the rib cage "
                            "do not overlap")
    boundary, non_manifold = edge_counts(result)
    if boundary or non_manifold:
        raise GeometryError(f"the {engine} Boolean intersection is not a closed surface ({boundary} open and "
                            f"{non_manifold} non-manifold edges)")
    return result


def _to_manifold(poly: vtkPolyData, what: str):
    points, triangles = arrays_from_polydata(poly)
    mesh = manifold3d.Mesh(vert_properties=np.ascontiguousarray(points, dtype=np.float32),
                           tri_verts=np.ascontiguousarray(triangles, dtype=np.uint32))
    solid = manifold3d.Manifold(mesh)
    if solid.status() != manifold3d.Error.NoError:
        raise GeometryError(f"{what} is not a closed manifold surface ({solid.status()}); the Boolean needs one")
    return solid


def boolean_intersection(a: vtkPolyData, b: vtkPolyData, engine: str = "manifold") -> vtkPolyData:
    """Intersection of two closed surfaces (mm). ``engine`` is ``"manifold"`` (manifold3d) or ``"vtk"``
    (``vtkBooleanOperationPolyDataFilter``). Raises ``GeometryError`` when the result is empty, open
    or non-manifold, or when manifold3d is asked for but not installed."""
    if engine not in ENGINES:
        raise GeometryError(f"Boolean engine is {engine!r} (must be one of {', '.join(ENGINES)})")
    for what, mesh in (("first", a), ("second", b)):
        if not isinstance(mesh, vtkPolyData) or mesh.GetNumberOfPolys() == 0:
            raise GeometryError(f"the {what} Boolean operand has no surface")
    if engine == "manifold":
        if manifold3d is None:
            raise GeometryError("the manifold Boolean engine needs the manifold3d package (pip install manifold3d);"
                                " use engine='vtk' instead")
        result = _to_manifold(a, "the first operand") ^ _to_manifold(b, "the second operand")
        mesh = result.to_mesh()
        points = np.asarray(mesh.vert_properties, dtype=float)[:, :3]
        triangles = np.asarray(mesh.tri_verts, dtype=np.int64)
        if len(triangles) == 0:
            return _check_boolean_result(None, engine)
        return _check_boolean_result(polydata_from_arrays(points, triangles), engine)
    boolean = vtkBooleanOperationPolyDataFilter()
    boolean.SetOperationToIntersection()
    boolean.SetInputData(0, _triangulated(a))
    boolean.SetInputData(1, _triangulated(b))
    boolean.Update()
    clean = vtkCleanPolyData()
    clean.SetInputData(boolean.GetOutput())
    clean.Update()
    return _check_boolean_result(_triangulated(clean.GetOutput()), engine)


# --- 4. refinement ----------------------------------------------------------------------------

def clean_manifold_mesh(raw_mesh: vtkPolyData) -> vtkPolyData:
    """The mesh cleaned (merged points) and triangulated; ``GeometryError`` unless closed and manifold."""
    if not isinstance(raw_mesh, vtkPolyData) or raw_mesh.GetNumberOfPolys() == 0:
        raise GeometryError("the lung mesh to refine has no surface")
    clean = vtkCleanPolyData()
    clean.SetInputData(raw_mesh)
    tri = vtkTriangleFilter()
    tri.SetInputConnection(clean.GetOutputPort())
    tri.PassVertsOff()
    tri.PassLinesOff()
    tri.Update()
    mesh = tri.GetOutput()
    boundary, non_manifold = edge_counts(mesh)
    if boundary or non_manifold:
        raise GeometryError(f"the lung mesh to refine is not closed and manifold ({boundary} open, "
                            f"{non_manifold} non-manifold edges)")
    out = vtkPolyData()
    out.SetPoints(mesh.GetPoints())
    out.SetPolys(mesh.GetPolys())
    return out


def uniform_mesh(mesh: vtkPolyData, triangles: int) -> vtkPolyData:
    """A closed mesh brought to about ``triangles`` well-shaped triangles: finer meshes quadric-decimated,
    coarse ones (a Boolean's long flat faces) adaptively subdivided to an even edge length."""
    count = mesh.GetNumberOfPolys()
    if count > 1.5 * triangles:
        decimate = vtkQuadricDecimation()
        decimate.SetInputData(mesh)
        decimate.SetTargetReduction(1.0 - triangles / count)
        decimate.VolumePreservationOn()
        decimate.Update()
        out = decimate.GetOutput()
        return out if is_watertight(out) else mesh
    if manifold3d is None:  # without manifold3d the coarse Boolean faces are decimated as they are
        return mesh
    area = vtkMassProperties()
    area.SetInputData(mesh)
    area.Update()
    # edges are split into equal pieces, which leaves slivers: about 4x the equilateral count
    edge_mm = 2.0 * float(np.sqrt(4.0 * area.GetSurfaceArea() / (np.sqrt(3.0) * triangles)))
    refined = _to_manifold(mesh, "the lung mesh").refine_to_length(edge_mm).to_mesh()
    out = polydata_from_arrays(np.asarray(refined.vert_properties, dtype=float)[:, :3],
                               np.asarray(refined.tri_verts, dtype=np.int64))
    return out if is_watertight(out) else mesh


class LungRefiner:
    """The interactive refinement (the Slicer slider path). The constructor cleans the mesh, checks it is
    closed and manifold and evens it to ``triangles`` triangles (cached); ``refine`` re-runs only
    quadric decimation (``reduction`` 0..1 of the cached triangles) and Loop subdivision."""

    def __init__(self, raw_mesh: vtkPolyData, subdivisions: int = 1, triangles: int = 3000):
        if int(subdivisions) < 0:
            raise GeometryError(f"subdivisions is {subdivisions} (must be 0 or more)")
        self.subdivisions = int(subdivisions)
        self.mesh = uniform_mesh(clean_manifold_mesh(raw_mesh), int(triangles))
        self.warnings: list[str] = []

    def _decimated(self, reduction: float) -> vtkPolyData:
        decimate = vtkQuadricDecimation()
        decimate.SetInputData(self.mesh)
        decimate.VolumePreservationOn()
        decimate.SetTargetReduction(reduction)
        decimate.Update()
        return decimate.GetOutput()

    def refine(self, reduction: float) -> vtkPolyData:
        """The smoothed lung (mm) for a decimation ``reduction`` in [0, 1); a decimation that would leave
        open or non-manifold edges is retried with less reduction (noted in ``warnings``)."""
        reduction = float(reduction)
        if not 0.0 <= reduction < 1.0:
            raise GeometryError(f"reduction is {reduction} (must be in [0, 1))")
        used = reduction
        mesh = self._decimated(used) if used > 0 else self.mesh
        while not is_watertight(mesh) and used > 0.05:
            used *= 0.8
            mesh = self._decimated(used)
        if not is_watertight(mesh):
            mesh, used = self.mesh, 0.0
        if used != reduction:
            self.warnings.append(f"decimation by {reduction:.2f} broke the surface; used {used:.2f}")
        out = vtkPolyData()
        if self.subdivisions == 0:
            out.DeepCopy(mesh)
            return out
        subdivide = vtkLoopSubdivisionFilter()
        subdivide.SetInputData(mesh)
        subdivide.SetNumberOfSubdivisions(self.subdivisions)
        subdivide.Update()
        out.DeepCopy(subdivide.GetOutput())
        return out


# --- voxel helpers ---------------------------------------------------------------------------

@dataclass(frozen=True)
class WorkGrid:
    """A box of voxels ``[i, j, k]`` (S down, R down, A down) of ``voxel_mm`` starting at index ``origin``."""

    voxel_mm: float
    origin: tuple[int, int, int]
    shape: tuple[int, int, int]

    def centres_ras(self, axis: int) -> np.ndarray:
        """RAS coordinate (mm) along ``axis`` (0: S, 1: R, 2: A) of the voxel centres."""
        return -(self.origin[axis] + np.arange(self.shape[axis]) + 0.5) * self.voxel_mm


def work_grid(frame: ImageFrame, voxel_mm: float) -> WorkGrid:
    """The frame volume at ``voxel_mm`` (index 0 at the frame origin)."""
    return WorkGrid(float(voxel_mm), (0, 0, 0), frame.volume_shape(voxel_mm))


def hull_mask(hull: vtkPolyData, grid: WorkGrid) -> np.ndarray:
    """Bool volume of the grid: voxel centres inside the closed hull surface (RAS mm)."""
    if grid.origin != (0, 0, 0):
        raise GeometryError("the hull is voxelized on a frame grid starting at index 0")
    return voxelize_mesh(hull, grid.shape, grid.voxel_mm)


def rib_descent_mm(points: np.ndarray) -> float:
    """How far (mm) the ribs descend from their posterior to their anterior ends: the median height (S) of the
    back fifth of the interior points (by A) minus that of the front fifth; 0 if the front lies higher."""
    a = points[:, 1]
    back, front = np.quantile(a, [0.2, 0.8])
    return max(0.0, float(np.median(points[a <= back, 2]) - np.median(points[a >= front, 2])))


def cage_over_fields(cage: np.ndarray, field_rows: np.ndarray, descent_rows: int,
                     covered_rows: np.ndarray | None = None) -> np.ndarray:
    """The rib-cage mask (work grid) completed over the rows ``field_rows`` (bool per grid row) it does not reach.

    Where ribs were not found above or below (automatic seeds find the middle ribs first), the cage of the
    ribs found is a slanted slab: each rib descends ``descent_rows`` from its back to its front, so at the
    slab's top only the back of the chest is inside it and at its bottom only the front. There each cross-
    section is made the union of the cross-sections within ``descent_rows`` above and below (the chest's
    section changes little over one rib's descent); beyond, the outermost cross-section of at least half the
    largest area is copied outward (the end caps taper), and the PA and lateral fields bound the rest. A cage
    reaching over the rows is kept as it is. ``covered_rows`` (bool per grid row): the rows the ribs themselves
    reach, when the cage's own rows say too much (``sides_over_fields``: half of a hull that spans both sides).
    """
    rows = np.nonzero(cage.any(axis=(1, 2)) if covered_rows is None else covered_rows)[0]
    needed = np.nonzero(field_rows)[0]
    if not rows.size or not needed.size or (needed.min() >= rows.min() and needed.max() <= rows.max()):
        return cage
    if descent_rows > 0:
        cage = ndimage.maximum_filter1d(cage.view(np.uint8), size=2 * descent_rows + 1, axis=0).astype(bool)
    area = cage.sum(axis=(1, 2))
    full = np.nonzero(area >= 0.5 * area.max())[0]
    out = cage.copy()
    if needed.min() < full.min():
        out[:full.min()] |= cage[full.min()]
    if needed.max() > full.max():
        out[full.max() + 1:] |= cage[full.max()]
    return out


def cage_gaps_mm(points: np.ndarray, lung_mask_pa: np.ndarray, frame: ImageFrame) -> tuple[float, float]:
    """How far (mm) the PA lung fields reach above and below the rib cage's interior points (RAS mm; 0 where
    the cage covers them)."""
    rows = np.nonzero(np.asarray(lung_mask_pa).any(axis=1))[0]
    if not rows.size:
        return 0.0, 0.0
    top_s, bottom_s = -(rows.min() + 0.5) * frame.spacing_mm, -(rows.max() + 0.5) * frame.spacing_mm
    s = points[:, 2]
    return max(0.0, top_s - float(s.max())), max(0.0, float(s.min()) - bottom_s)


def fields_middle_r_mm(fields: dict[str, np.ndarray], frame: ImageFrame) -> float:
    """R (RAS mm) halfway between the two PA fields' centroid columns: the midline the sides are split at."""
    return 0.5 * (field_centre_r_mm(fields["left"], frame) + field_centre_r_mm(fields["right"], frame))


def points_by_side(points: np.ndarray, middle_r_mm: float) -> dict[str, np.ndarray]:
    """The interior points (RAS mm) on each side of the midline at R ``middle_r_mm`` (the patient's left has the
    smaller R)."""
    return {"left": points[points[:, 0] < middle_r_mm], "right": points[points[:, 0] >= middle_r_mm]}


def sides_over_fields(cage: np.ndarray, side_points: dict[str, np.ndarray], field_rows: dict[str, np.ndarray],
                      middle_r_mm: float, grid: WorkGrid, descent_rows: int) -> np.ndarray:
    """The cage mask completed on each side of the midline (R ``middle_r_mm``) over that lung's ``field_rows`` (bool
    per grid row) where that side's own ribs (``side_points``, RAS mm) end more than ``GAP_WARNING_MM`` short.

    The Delaunay hull of both sides' ribs spans the heights of either side's ribs: with ribs 3-8 found on the right
    and only 5-7 on the left, its left half above and below the left ribs is a thin convex sliver, the whole-cage
    completion (``cage_over_fields``) sees nothing missing, and the left lung lost half its volume. Each such
    half is completed like a partial cage (``cage_over_fields`` with the rows its own ribs cover)."""
    out = cage.copy()
    s, r = grid.centres_ras(0), grid.centres_ras(1)
    for side in SIDES:
        points, needed = side_points[side], s[field_rows[side]]
        if not len(points) or not needed.size:
            continue
        top, bottom = points[:, 2].max(), points[:, 2].min()
        covered = (s <= top) & (s >= bottom)
        if not covered.any() or (needed.max() <= top + GAP_WARNING_MM and needed.min() >= bottom - GAP_WARNING_MM):
            continue
        columns = r < middle_r_mm if side == "left" else r >= middle_r_mm
        half = np.zeros_like(cage)
        half[:, columns] = cage[:, columns]
        out[:, columns] |= cage_over_fields(half, field_rows[side], descent_rows, covered)[:, columns]
    return out


def image_on_grid(image: np.ndarray, frame: ImageFrame, grid: WorkGrid, view: str, order: int = 1) -> np.ndarray:
    """A PA (rows x R) or lateral (rows x A) image sampled at the grid's (S, R) or (S, A) voxel centres."""
    s = grid.centres_ras(0)
    if view == "pa":
        r = grid.centres_ras(1)
        rows, cols = -s / frame.spacing_mm - 0.5, -r / frame.spacing_mm - 0.5
    else:
        a = grid.centres_ras(2)
        rows = -(s - frame.lateral_offset_mm) / frame.spacing_mm - 0.5
        cols = -a / frame.spacing_mm - 0.5
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    return ndimage.map_coordinates(np.asarray(image, dtype=np.float32), [rr, cc], order=order, mode="constant",
                                   cval=0.0)


def mask_on_grid(mask: np.ndarray, frame: ImageFrame, grid: WorkGrid, view: str) -> np.ndarray:
    """A bool PA or lateral image mask on the grid's (S, R) or (S, A) voxel centres (linear, at 0.5)."""
    return image_on_grid(mask.astype(np.float32), frame, grid, view) >= 0.5


def mask_to_mesh(mask: np.ndarray, grid: WorkGrid, smoothing_mm: float, level: float = 0.5) -> vtkPolyData:
    """Closed surface (RAS mm, outward) of a bool grid volume, Gaussian-smoothed by ``smoothing_mm``."""
    nonzero = np.nonzero(mask)
    if len(nonzero[0]) == 0:
        raise GeometryError("the lung volume is empty: no surface to build")
    pad = 2 + int(np.ceil(2.0 * smoothing_mm / grid.voxel_mm))
    lo = np.array([n.min() for n in nonzero]) - pad
    hi = np.array([n.max() for n in nonzero]) + 1 + pad
    crop = np.zeros(hi - lo, np.float32)
    src_lo = np.maximum(lo, 0)
    src_hi = np.minimum(hi, mask.shape)
    crop[tuple(slice(a - b, c - b) for a, b, c in zip(src_lo, lo, src_hi))] = mask[
        tuple(slice(a, c) for a, c in zip(src_lo, src_hi))]
    values = crop
    if smoothing_mm > 0:
        values = ndimage.gaussian_filter(values, smoothing_mm / grid.voxel_mm)
    if values.max() <= level:
        raise GeometryError("the lung volume is empty: no surface to build")
    verts, faces, _, _ = measure.marching_cubes(values, level=level)
    index = verts + lo + np.asarray(grid.origin)
    v = grid.voxel_mm
    ras = np.stack([-(index[:, 1] + 0.5) * v, -(index[:, 2] + 0.5) * v, -(index[:, 0] + 0.5) * v], axis=1)
    faces = faces.astype(np.int64)
    return polydata_from_arrays(ras, outward(ras, faces))


# --- the stage ------------------------------------------------------------------------------

def medial_as_drawn(field_region: np.ndarray, hull_region: np.ndarray, side: str) -> np.ndarray:
    """The convex ``hull_region`` (PA px) cut back, row by row, to the drawn field's medial edge: the
    hull only fills the lateral/diaphragm side, the mediastinal and cardiac border stays as drawn.
    The patient's left lung is on the image's right (medial = smaller columns), the right lung the other way."""
    out = hull_region.copy()
    cols = np.arange(field_region.shape[1])[None, :]
    has = field_region.any(axis=1)
    if side == "left":
        edge = np.argmax(field_region, axis=1)
        medial = cols < edge[:, None]
    else:
        edge = field_region.shape[1] - 1 - np.argmax(field_region[:, ::-1], axis=1)
        medial = cols > edge[:, None]
    out[has[:, None] & medial] = False
    return out


def continue_down(region: np.ndarray, bottom_row: int | None = None) -> np.ndarray:
    """Every column of ``region`` (PA px) continued from its top down to ``bottom_row`` (None: image bottom)."""
    region = region.copy()
    cols = np.nonzero(region.any(axis=0))[0]
    top = np.argmax(region[:, cols], axis=0)
    rows = np.arange(region.shape[0])[:, None]
    below = rows >= top[None, :]
    if bottom_row is not None:
        below &= rows <= bottom_row
    region[:, cols] |= below
    return region


def support_fields(fields: dict[str, np.ndarray], convex: bool, extend_down: bool,
                   bottom_margin_px: float | None = None) -> dict[str, np.ndarray]:
    """The PA regions where each lung may be: the field, or its convex hull (the lung behind the heart's
    notch and the hilum); ``extend_down`` continues every column of it downward (the posterior recesses
    hidden behind the diaphragm dome; the cage and the lateral field bound them), to the image bottom or,
    with ``bottom_margin_px``, to that far below the lung's own field's lowest row (its costophrenic recess)."""
    out = {}
    for side, region in fields.items():
        bottom = None
        if bottom_margin_px is not None:
            bottom = int(np.nonzero(region.any(axis=1))[0].max() + round(bottom_margin_px))
        region = convex_hull_image(region) if convex else region.copy()
        out[side] = continue_down(region, bottom) if extend_down else region
    return out


def _extrude_pa(region: np.ndarray, frame: ImageFrame, grid: WorkGrid) -> np.ndarray:
    """A PA region (px) sampled on the grid's (S, R) and extruded along A: bool grid volume."""
    pa = mask_on_grid(region, frame, grid, "pa")
    return np.array(np.broadcast_to(pa[:, :, None], grid.shape))


def _field_support(fields: dict[str, np.ndarray], frame: ImageFrame, grid: WorkGrid,
                   lateral_fields: dict[str, np.ndarray] | None) -> dict[str, np.ndarray]:
    """Per lung: the PA field extruded along A on the grid (and its lateral field extruded along R)."""
    out = {}
    for side in SIDES:
        extruded = _extrude_pa(fields[side], frame, grid)
        if lateral_fields is not None:
            extruded &= mask_on_grid(lateral_fields[side], frame, grid, "lat")[:, None, :]
        out[side] = extruded
    return out


def field_centre_r_mm(region: np.ndarray, frame: ImageFrame) -> float:
    """R (RAS mm) of a PA region's centroid column."""
    cols = np.nonzero(region)[1]
    if cols.size == 0:
        raise MaskError("a lung field is empty: no centre")
    return float(-(cols.mean() + 0.5) * frame.spacing_mm)


def shift_depth(mask: np.ndarray, a_mm: float, spacing_mm: float) -> np.ndarray:
    """A lateral image (rows x A columns) moved by ``a_mm`` toward the front (A grows as the column falls)."""
    n = int(round(a_mm / spacing_mm))
    out = np.zeros_like(mask)
    if n > 0:
        out[:, :-n] = mask[:, n:]
    elif n < 0:
        out[:, -n:] = mask[:, :n]
    else:
        out[:] = mask
    return out


def lateral_fields_per_lung(lateral_mask: np.ndarray, fields: dict[str, np.ndarray], frame: ImageFrame,
                            angle_deg: float) -> dict[str, np.ndarray]:
    """Per lung, the lateral image region its depths can take when the patient is turned by ``angle_deg``
    (+ turns the left side forward) about the vertical axis.

    The lateral field is the union of both lungs' side views. Turning the chest moves a lung at R = r by
    ``-sin(a) r`` along A, so the lung in front of the other by ``d`` (mm, from the PA fields' centroid columns)
    shares the field's front edge and stops ``d`` short of its back edge, and vice versa: its region is the
    field cut by the field moved ``d`` toward the lung's side. Only in the lateral rows at the heights of the
    other lung's PA field: elsewhere (below the other's dome, above its apex) the field shows this lung alone.
    Angle 0 gives the field to both lungs."""
    if angle_deg == 0.0:
        return {side: lateral_mask for side in SIDES}
    centre = {side: field_centre_r_mm(fields[side], frame) for side in SIDES}
    sine = math.sin(math.radians(angle_deg))
    out = {}
    for side, other in (("left", "right"), ("right", "left")):
        ahead_mm = -sine * (centre[side] - centre[other])  # how far this lung lies in front of the other
        both = lateral_rows_of(fields[other].any(axis=1), frame)
        cut = lateral_mask & shift_depth(lateral_mask, ahead_mm, frame.spacing_mm)
        out[side] = np.where(both[:, None], cut, lateral_mask)
    return out


def lateral_rows_of(pa_rows: np.ndarray, frame: ImageFrame) -> np.ndarray:
    """Bool per lateral image row: the row's height (S) falls in a True PA row (``pa_rows``, per PA row)."""
    s = frame.lateral_offset_mm - (np.arange(frame.lateral_shape[0]) + 0.5) * frame.spacing_mm
    pa_row = np.floor(-s / frame.spacing_mm).astype(int)
    inside = (pa_row >= 0) & (pa_row < len(pa_rows))
    out = np.zeros(frame.lateral_shape[0], bool)
    out[inside] = pa_rows[pa_row[inside]]
    return out


def cage_line_ends(cage: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per grid (i, j): the first and the last k (float, voxels) of the cage on that (S, R) line (k grows to the
    back); 0 and the last index on lines without the cage."""
    front = np.argmax(cage, axis=2).astype(np.float32)
    back = (cage.shape[2] - 1 - np.argmax(cage[:, :, ::-1], axis=2)).astype(np.float32)
    return front, back


def anterior_part(cage: np.ndarray, fraction: float) -> np.ndarray:
    """Bool grid volume: the front ``fraction`` of the cage's depth along each (S, R) line (k grows to the back)."""
    inside = cage.any(axis=2)
    front, back = cage_line_ends(cage)
    limit = front + fraction * (back - front + 1)
    k = np.arange(cage.shape[2])[None, None, :]
    return inside[:, :, None] & (k >= front[:, :, None]) & (k < limit[:, :, None])


def _largest_filled(mask: np.ndarray) -> np.ndarray:
    labels, count = ndimage.label(mask)
    if count == 0:
        return mask
    sizes = ndimage.sum_labels(mask, labels, np.arange(1, count + 1))
    return ndimage.binary_fill_holes(labels == 1 + int(np.argmax(sizes)))


def reconstruct_lungs(lung_mask_pa: np.ndarray, interior_points: np.ndarray, frame: ImageFrame,
                      borders: dict | None = None, pa_image: np.ndarray | None = None,
                      lateral_image: np.ndarray | None = None, options: LungOptions | None = None,
                      progress=None, lateral_lung_mask: np.ndarray | None = None, rotation=None) -> LungModels:
    """Both lungs (RAS mm, image frame) from the PA lung fields and the rib cage's interior points.

    ``lung_mask_pa``: bool PA image (patient's left lung on the image's right half).
    ``interior_points``: (N,3) RAS mm, the interior clusters of all deformed ribs.
    ``borders``: lateral rib-cage border curves ('rear'/'front') widening the extrusion's depth.
    ``lateral_lung_mask``: bool lateral image of the lateral lung field, when known; it carves the
    support from the side. ``rotation``: the rib cage's ``rib_cage.PatientRotation`` (``RibCage.rotation``, or
    None), used by ``LungOptions.rotation = "from_cage"``. ``pa_image``/``lateral_image`` are accepted for the
    agreed interface but not used: reading lung thickness from the image darkness was measured worse than the
    support (see the module text).
    """
    del pa_image, lateral_image  # see the docstring
    options = options or LungOptions()
    report = progress or (lambda fraction, message: None)
    warnings: list[str] = []
    timings: dict[str, float] = {}
    start = time.perf_counter()
    points = check_interior_points(interior_points)
    fields = split_lung_mask(lung_mask_pa, frame)
    if lateral_lung_mask is not None:
        lateral_lung_mask = np.asarray(lateral_lung_mask).astype(bool)
        if lateral_lung_mask.shape != tuple(frame.lateral_shape):
            raise MaskError(f"lateral lung mask has shape {lateral_lung_mask.shape} but the lateral image is "
                            f"{tuple(frame.lateral_shape)}")
        if not lateral_lung_mask.any():
            raise MaskError("lateral lung mask is empty")
    rotation_deg = lung_rotation_deg(options, rotation)
    prior_rotation_deg = lung_rotation_deg(options, rotation, "prior_rotation")
    engine = options.engine
    if engine == "manifold" and manifold3d is None:
        warnings.append("manifold3d is not installed: the Boolean uses VTK (slower, less robust)")
        engine = "vtk"

    side_points = points_by_side(points, fields_middle_r_mm(fields, frame))
    above_mm, below_mm = cage_gaps_mm(points, lung_mask_pa, frame)
    if max(above_mm, below_mm) > GAP_WARNING_MM and options.method == "support":
        warnings.append(f"the rib cage ends {above_mm:.0f} mm below the lung fields' top and {below_mm:.0f} mm above "
                        "their bottom (ribs not found there): the lungs there are bounded by the lung fields and the "
                        "cage's end cross-sections")
    elif options.method == "support":
        for side, own_points in side_points.items():
            above_mm, below_mm = cage_gaps_mm(own_points, fields[side], frame) if len(own_points) else (0.0, 0.0)
            if max(above_mm, below_mm) > GAP_WARNING_MM:
                warnings.append(f"the rib cage on the {side} ends {above_mm:.0f} mm below the {side} lung field's top "
                                f"and {below_mm:.0f} mm above its bottom (ribs not found there): that lung is bounded "
                                "there by its field and the cage's end cross-sections on its side")
    report(0.05, "extruding the PA lung fields")
    t = time.perf_counter()
    a_range = _depth_range(points, borders, frame, options.depth_margin_mm)
    step_px = options.contour_step_mm / frame.spacing_mm
    extrusions = {side: extrude_contour(field_contour_px(fields[side], step_px), frame, a_range) for side in SIDES}
    timings["extrusion"] = time.perf_counter() - t

    report(0.15, "rib-cage interior (Delaunay 3D)")
    t = time.perf_counter()
    hull = cage_hull(points)
    timings["hull"] = time.perf_counter() - t

    report(0.25, f"Boolean intersection ({engine})")
    t = time.perf_counter()
    intersections = {side: boolean_intersection(extrusions[side], hull, engine) for side in SIDES}
    timings["intersection"] = time.perf_counter() - t
    stages = {"extrusion": extrusions, "hull": {side: hull for side in SIDES}, "intersection": intersections}
    raw = intersections
    if options.method == "plain" and lateral_lung_mask is not None:
        report(0.4, "carving with the lateral lung field")
        t = time.perf_counter()
        raw = _carve_lateral(intersections, lateral_lung_mask, frame, step_px, engine)
        stages["lateral"] = raw
        timings["lateral"] = time.perf_counter() - t
    if options.method == "support":
        report(0.4, "lung support: rib cage, PA fields" + (", lateral field" if lateral_lung_mask is not None else ""))
        t = time.perf_counter()
        raw = lung_support_meshes(fields, hull, frame, options, lateral_lung_mask, rotation_deg, prior_rotation_deg,
                                  rib_descent_mm(points), side_points)
        stages["support"] = raw
        timings["support"] = time.perf_counter() - t

    report(0.8, "refining (decimation + Loop subdivision)")
    t = time.perf_counter()
    refiners = {side: LungRefiner(raw[side], options.subdivisions) for side in SIDES}
    refined = {side: refiners[side].refine(options.reduction) for side in SIDES}
    timings["refined"] = time.perf_counter() - t
    stages["refined"] = refined
    for side in SIDES:
        warnings.extend(f"{side} lung: {w}" for w in refiners[side].warnings)
        if not is_watertight(refined[side]):
            warnings.append(f"the refined {side} lung is not watertight")
    volumes = {side: mesh_volume_ml(refined[side]) for side in SIDES}
    timings["total"] = time.perf_counter() - start
    report(1.0, "lungs done")
    return LungModels(refined, stages, volumes, timings, warnings)


def lung_rotation_deg(options: LungOptions, rotation=None, name: str = "rotation") -> float:
    """The rotation (degrees) the support uses for option ``name`` ("rotation" or "prior_rotation"): its angle, the
    cage's estimate (``rotation.angle_deg``) for "from_cage", 0 for "none" or when the cage gave none."""
    setting = getattr(options, name)
    if not isinstance(setting, str):
        return float(setting)
    if setting == "none" or rotation is None:
        return 0.0
    angle = getattr(rotation, "angle_deg", None)
    if angle is None or not math.isfinite(float(angle)):
        raise GeometryError(f"rotation {rotation!r} has no finite angle_deg (a rib_cage.PatientRotation is expected)")
    return float(angle)


def medial_shift_mm(cage: np.ndarray, side: str, rotation_deg: float, voxel_mm: float) -> np.ndarray | float:
    """Float grid volume: how far (mm) the patient's midline at each voxel's depth lies medial, in the PA view, of
    where it lies at the middle of the cage's depth (on the voxel's (S, R) line) when the patient is turned by
    ``rotation_deg`` (+ turns the left side forward): a point ``d`` mm in front of the middle moves by
    ``-d sin(a)`` toward the patient's left. 0.0 (a float) when the angle is 0."""
    if rotation_deg == 0.0:
        return 0.0
    front, back = cage_line_ends(cage)
    k = np.arange(cage.shape[2], dtype=np.float32)[None, None, :]
    in_front_mm = (0.5 * (front + back)[:, :, None] - k) * voxel_mm
    toward_left = -in_front_mm * math.sin(math.radians(rotation_deg))
    return toward_left if side == "right" else -toward_left  # the right lung's medial side is the patient's left


def depth_fraction(cage: np.ndarray) -> np.ndarray:
    """Float grid volume: each voxel's depth along its (S, R) line through the cage, 0 at the front to 1 at the
    back (k grows to the back); outside the cage's lines the values are meaningless."""
    front, back = cage_line_ends(cage)
    k = np.arange(cage.shape[2], dtype=np.float32)[None, None, :]
    return (k - front[:, :, None] + 0.5) / (back - front + 1.0)[:, :, None]


def medial_distance_mm(region_grid: np.ndarray, side: str, voxel_mm: float) -> np.ndarray:
    """Per grid (i, j): how far (mm) medial of the region's medial edge in its row ``i`` the column ``j`` is;
    0 inside the region, inf lateral of its medial edge or in rows without the region. The left lung lies at
    larger ``j`` (its medial side is smaller ``j``), the right lung the other way."""
    n_j = region_grid.shape[1]
    j = np.arange(n_j)[None, :]
    if side == "left":
        distance = (np.argmax(region_grid, axis=1)[:, None] - j) * voxel_mm
    else:
        distance = (j - (n_j - 1 - np.argmax(region_grid[:, ::-1], axis=1))[:, None]) * voxel_mm
    distance = np.where(region_grid, 0.0, distance).astype(np.float32)
    distance[(distance < 0) | ~region_grid.any(axis=1)[:, None]] = np.inf
    return distance


def medial_widening(region: np.ndarray, side: str, frame: ImageFrame, grid: WorkGrid, cage: np.ndarray,
                    allowed_mm: np.ndarray, shift_mm: np.ndarray | float = 0.0) -> np.ndarray:
    """Bool grid volume: the cage voxels at most ``allowed_mm`` (grid volume, mm) medial of the PA region's (px)
    medial edge in their row; where ``allowed_mm`` > 0 it is moved by ``shift_mm`` (``medial_shift_mm``: the
    patient's rotation), not below 0."""
    allowed_mm = np.where(allowed_mm > 0, np.maximum(allowed_mm + shift_mm, 0.0), 0.0)
    pa = mask_on_grid(region, frame, grid, "pa")
    distance = medial_distance_mm(pa, side, grid.voxel_mm)
    return cage & (allowed_mm > 0) & (distance[:, :, None] <= allowed_mm)


def anterior_medial_wedge(region: np.ndarray, side: str, frame: ImageFrame, grid: WorkGrid, cage: np.ndarray,
                          reach_mm: float, fraction: float, depths: np.ndarray | None = None,
                          shift_mm: np.ndarray | float = 0.0) -> np.ndarray:
    """Bool grid volume: the PA region (px) widened medially by ``reach_mm`` at the front of the cage, the
    widening shrinking linearly to 0 at ``fraction`` of the depth (a wedge in each axial slice) and moved by
    ``shift_mm`` (``medial_widening``). ``depths``: ``depth_fraction(cage)`` when the caller has it already."""
    depths = depth_fraction(cage) if depths is None else depths
    allowed = reach_mm * np.clip(1.0 - depths / fraction, 0.0, 1.0)
    return medial_widening(region, side, frame, grid, cage, allowed, shift_mm)


def medial_recess(region: np.ndarray, side: str, frame: ImageFrame, grid: WorkGrid, cage: np.ndarray,
                  reach_mm: float, window: tuple, depths: np.ndarray | None = None,
                  shift_mm: np.ndarray | float = 0.0) -> np.ndarray:
    """Bool grid volume: the PA region (px) widened medially by up to ``reach_mm`` between the depth fractions
    ``window`` (front, back), the widening rising linearly from 0 at both ends to ``reach_mm`` at the middle, and
    moved by ``shift_mm`` (``medial_widening``). ``depths``: ``depth_fraction(cage)`` when the caller has it."""
    depths = depth_fraction(cage) if depths is None else depths
    front, back = window
    middle, half = 0.5 * (front + back), 0.5 * (back - front)
    allowed = reach_mm * np.clip(1.0 - np.abs(depths - middle) / half, 0.0, 1.0)
    return medial_widening(region, side, frame, grid, cage, allowed, shift_mm)


def posterior_medial_band(region: np.ndarray, side: str, frame: ImageFrame, grid: WorkGrid, cage: np.ndarray,
                          reach_mm: float, shift_mm: np.ndarray | float = 0.0) -> np.ndarray:
    """Bool grid volume: the PA region (px) widened medially by ``reach_mm`` over the back half of the cage depth,
    moved by ``shift_mm`` (``medial_shift_mm``, the patient's rotation; unlike the wedge and the recess also where
    ``reach_mm`` is 0: the side whose back the turn moves medially hides lung behind the spine too) -- the lung
    reaching behind the mediastinum to the spine's side, hidden in the PA view."""
    back_half = cage & ~anterior_part(cage, 0.5)
    allowed = np.where(back_half, np.maximum(reach_mm + shift_mm, 0.0), 0.0)
    return medial_widening(region, side, frame, grid, cage, allowed)


def _with_recess(rows: np.ndarray, recess_rows: int) -> np.ndarray:
    """Field rows (bool per grid row) continued ``recess_rows`` below their bottom (the posterior recess)."""
    rows = rows.copy()
    bottom = np.nonzero(rows)[0].max(initial=-1)
    if bottom >= 0:
        rows[bottom:bottom + 1 + recess_rows] = True
    return rows


def _within_lateral(volume: np.ndarray, lateral_grid: np.ndarray | None) -> np.ndarray:
    """Bool grid ``volume`` cut by a lateral field on the grid's (S, A) (``mask_on_grid``), extruded along R; as it
    is without one."""
    return volume if lateral_grid is None else volume & lateral_grid[:, None, :]


def lung_support_meshes(fields: dict[str, np.ndarray], hull: vtkPolyData, frame: ImageFrame, options: LungOptions,
                        lateral_lung_mask: np.ndarray | None = None, rotation_deg: float = 0.0,
                        prior_rotation_deg: float = 0.0, descent_mm: float = 0.0,
                        side_points: dict[str, np.ndarray] | None = None) -> dict[str, vtkPolyData]:
    """Per lung, the closed surface of the voxels inside the rib-cage hull, the extruded PA support field
    (``support_fields``) and, when given, the extruded lateral lung field. Anatomical priors (``LungOptions``):
    below the field only the back ``posterior_down_fraction`` of the depth, to ``bottom_margin_mm`` below
    the lung's own field (the posterior recess; with ``recess_below_dome`` also below the lateral field's bottom);
    the heart's notch carved over the front ``heart_depth_fraction``; the paravertebral band
    ``posterior_medial_mm`` behind the mediastinum, the anterior wedge ``anterior_medial_mm`` and the recess
    ``recess_medial_mm``, all following the patient's rotation ``prior_rotation_deg``; with ``pa_rays_below_dome``
    the drawn field's rays bounded by the lateral field in front, behind and above only.
    With ``posterior_down_fraction`` 0 and a lateral field every column continues to the image bottom.
    ``rotation_deg``: the patient's rotation; each lung takes its part of the lateral field
    (``lateral_fields_per_lung``). A cage that does not reach over the fields (ribs not found above or below)
    is completed by ``cage_over_fields`` with the ribs' ``descent_mm`` (``rib_descent_mm``), and with
    ``side_points`` (``points_by_side``) each side whose own ribs do not reach over its lung field
    (``sides_over_fields``)."""
    grid = work_grid(frame, options.voxel_mm)
    lateral = lateral_down = None
    if lateral_lung_mask is not None:
        lateral = lateral_fields_per_lung(lateral_lung_mask, fields, frame, rotation_deg)
        if options.pa_rays_below_dome or options.recess_below_dome:  # cut per lung after continuing down
            lateral_down = lateral_fields_per_lung(continue_down(_largest_filled(lateral_lung_mask)), fields, frame,
                                                   rotation_deg)
    margin_mm = options.bottom_margin_mm if lateral_lung_mask is None else options.bottom_margin_lateral_mm
    margin_px = None if margin_mm is None else margin_mm / frame.spacing_mm
    recess_rows = int(round((margin_mm or 0.0) / grid.voxel_mm))  # the posterior recess reaches below the fields
    pa_rows = {side: mask_on_grid(fields[side], frame, grid, "pa").any(axis=1) for side in SIDES}
    descent_rows = int(round(descent_mm / grid.voxel_mm))
    cage = cage_over_fields(hull_mask(hull, grid), _with_recess(pa_rows["left"] | pa_rows["right"], recess_rows),
                            descent_rows)
    if side_points is not None:
        cage = sides_over_fields(cage, side_points, {side: _with_recess(rows, recess_rows)
                                                     for side, rows in pa_rows.items()},
                                 fields_middle_r_mm(fields, frame), grid, descent_rows)
    posterior_down = options.extend_down and options.posterior_down_fraction > 0
    extend = options.extend_down and lateral_lung_mask is not None and not posterior_down
    regions = support_fields(fields, options.convex_fields, extend, margin_px if extend else None)
    supports = _field_support(regions, frame, grid, lateral)
    if posterior_down:
        lowered = _field_support(support_fields(fields, options.convex_fields, True, margin_px), frame, grid,
                                 lateral)
        if lateral_down is not None and options.recess_below_dome:
            below_dome = _field_support(support_fields(fields, options.convex_fields, True, 0.0), frame, grid,
                                        lateral_down)
            lowered = {side: lowered[side] | below_dome[side] for side in SIDES}
        back = cage & ~anterior_part(cage, 1.0 - options.posterior_down_fraction)
        for side in SIDES:
            supports[side] |= lowered[side] & back
    front = None
    if options.convex_fields and options.heart_depth_fraction > 0:
        front = anterior_part(cage, options.heart_depth_fraction)
    wedge_on = options.anterior_medial_mm > 0 and lateral_lung_mask is not None  # without one: measured +4 % volume
    depths = depth_fraction(cage) if wedge_on or options.recess_medial_mm > 0 else None
    out = {}
    for side in SIDES:
        support = supports[side]
        lateral_grid = None if lateral is None else mask_on_grid(lateral[side], frame, grid, "lat")
        shift = medial_shift_mm(cage, side, prior_rotation_deg, grid.voxel_mm)
        if lateral_down is not None and options.pa_rays_below_dome:
            down = mask_on_grid(lateral_down[side], frame, grid, "lat")
            support |= mask_on_grid(fields[side], frame, grid, "pa")[:, :, None] & down[:, None, :]
        if front is not None and side in options.heart_sides:
            hull_region = convex_hull_image(fields[side])
            notch = hull_region & ~medial_as_drawn(fields[side], hull_region, side)
            support &= ~(_extrude_pa(notch, frame, grid) & front)
        if wedge_on:
            support |= _within_lateral(anterior_medial_wedge(fields[side], side, frame, grid, cage,
                                                             options.anterior_medial_mm,
                                                             options.anterior_medial_fraction, depths, shift),
                                       lateral_grid)
        if options.recess_medial_mm > 0 and side in options.recess_sides:
            support |= _within_lateral(medial_recess(fields[side], side, frame, grid, cage, options.recess_medial_mm,
                                                     options.recess_depth, depths, shift), lateral_grid)
        reach = options.posterior_medial_mm if side in options.posterior_medial_sides else 0.0
        if reach > 0 or (options.posterior_medial_mm > 0 and prior_rotation_deg != 0.0):
            support |= _within_lateral(posterior_medial_band(regions[side], side, frame, grid, cage, reach, shift),
                                       lateral_grid)
        lung = _largest_filled(support & cage)
        if not lung.any():
            raise GeometryError(f"no {side} lung inside the rib cage and the lung field: do they overlap?")
        level = options.surface_level
        if level is None:
            level = LEVEL_WITH_LATERAL if lateral_lung_mask is not None else 0.5
        out[side] = mask_to_mesh(lung, grid, options.smoothing_mm, level)
    return out


def _depth_range(points: np.ndarray, borders: dict | None, frame: ImageFrame, margin_mm: float):
    """A range (RAS mm) spanning the rib cage's depth: the lateral border curves when given, else the points."""
    a = points[:, 1]
    lo, hi = float(a.min()), float(a.max())
    if borders:
        rows = np.arange(frame.lateral_shape[0], dtype=float)
        cols = []
        for name in ("rear", "front"):
            curve = borders.get(name)
            if curve is not None:
                cols.append([curve.col_at(r) for r in rows])
        if cols:
            cols = np.asarray(cols, float)
            cols = cols[np.isfinite(cols)]
            if cols.size:
                border_a = -(cols + 0.5) * frame.spacing_mm
                lo, hi = min(lo, float(border_a.min())), max(hi, float(border_a.max()))
    return lo - margin_mm, hi + margin_mm


def _carve_lateral(meshes: dict[str, vtkPolyData], lateral_mask: np.ndarray, frame: ImageFrame,
                   step_px: float, engine: str) -> dict[str, vtkPolyData]:
    """The intersections cut by the lateral lung field extruded along R (the plain construction plus the side view)."""
    region = _largest_filled(lateral_mask)
    contour = field_contour_px(region, step_px)
    sa = frame.lateral_pixel_to_ras(contour[:, 0], contour[:, 1])[:, [1, 2]]  # (A, S)
    r_lo = -frame.pa_shape[1] * frame.spacing_mm - 10.0
    solid = prism(sa, lambda p, r: np.column_stack([np.full(len(p), r), p]), (r_lo, 10.0))
    return {side: boolean_intersection(mesh, solid, engine) for side, mesh in meshes.items()}
