"""The 3D rib cage from half-torus templates (method.md section 4).

One template per measured rib: a half torus of rib radius ``R`` and bone radius ``Sr``
(pixels x spacing = mm), ``u`` sampled in steps of ``pi / rbar`` (``rbar`` in px, the
paper's deliberately coarse sampling) and ``v`` in ``options.vertices_per_ring`` steps.
Each ring (one ``u``) is a *radial cluster*; the ``v = pi`` vertex of every ring, the
one nearest the template's centre, is the *interior cluster* the lung stage uses.

The template lives in the image frame (RAS mm). Its local axes are ``x`` toward the
back, ``y`` toward the rib's own side and ``z`` up, so ``u = 0`` (left ribs) and
``u = 2 pi`` (right ribs) are the posterior ends at the spine and ``u = pi/2`` /
``3 pi/2`` the lateral-most rings. Rings are kept in anatomical order, from the
posterior end to the anterior end; ``t`` is the angle from the posterior end.

A ring is stored as its centre and two semi-axis vectors (mm): vertex ``v`` is
``centre + cos(v) * radial + sin(v) * up``, so every linear transform of a radial
cluster acts on those three vectors. The five alignment steps each take and return a
``RibTemplate`` (the Slicer module shows them one by one):

1. ``trim_anterior``: drop rings at the anterior end beyond the segmented anterior rib;
2. ``anchor_lateral``: translate the template so its outermost vertex meets the rib's
   outermost pixel;
3. ``translate_rings_to_edges``: posterior rings up to the rib's upper edge, anterior
   rings down to its lower edge (PA);
4. ``fit_rings_between_edges``: scale each ring about its pivot vertex (on one edge)
   until it reaches the opposite edge;
5. ``fit_depth_to_borders``: translate and scale along A so the rear-most and front-most
   vertices lie on the lateral rib cage borders at their heights.

Where a column crosses the rib twice (the lateral arc, or posterior and anterior parts
overlapping), the rib's edges for a ring are taken along the rib's PA centreline, found
by geodesic distance inside the mask from the rib's posterior end; a ring never spans
more than the rib's local width above or below that centreline.

Beyond the paper (``RibCageOptions``, each measured against the plain method in
``Testing/benchmarks/benchmark_rib_cage.py``): elliptical sections (radial
half-thickness from the measured ``Sr``, height from the PA edges); the rib's own
labelled border points ``P<n>`` / ``A<n>`` for its depth; ribs that do not reach the
front (11-12) built as an arc of their neighbour's template; the anterior rings' depth
from the rib's slope in the lateral view; the patient's rotation about the vertical axis
(``estimate_rotation``: the spine's sideways shift on the PA image from the centre of the ribs' lateral arcs), so
that on a rotated chest each side's rib ends get their own depth (a border point ``P<n>`` /
``A<n>`` is the extreme of both sides' rib n); rings on the rib's near-vertical lateral
arc spread along its PA centreline, each as tall as the rib is wide there (``ring_edges``); ribs meeting
the spine (``spine_ends``, off by default: it did not help on the reference CT): the rib's head, its
posterior end at the vertebral body, ``spine_offset_mm`` in front of the rib's rear-most point, its angle
(``SPINE_ANGLE_MM`` lateral of the head), which lies on the rear border (the half torus is rear-most at its head).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import ndimage

from .errors import GeometryError, MaskError
from .geometry import ImageFrame
from .ribs import parse_rib_name, rib_name

NUMBER_OF_RIBS = 12
STEP_NAMES = ("trim_anterior", "anchor_lateral", "translate_rings_to_edges", "fit_rings_between_edges",
              "fit_depth_to_borders")
MIN_RINGS = 3  # a rib tube needs at least this many rings
DEFAULT_RBAR_MM = 25.0  # typical spacing of consecutive ribs (used only when rbar cannot be measured)
END_TAPER_RAD = np.pi / 8  # shortest span of t over which a rotated rib's anterior end is moved
MIN_CHEST_DEPTH_MM = 40.0  # a rib's border points closer than this in A are not a usable depth
ROTATION_REFERENCES = ("lateral_arcs", "anterior_ends")  # estimate_rotation's references for the spine
MAX_ROTATION_DEG = 20.0  # beyond this a chest radiograph pair is not a PA/lateral pair (estimates are clamped)
DEPTH_SCALE_RANGE = (0.4, 2.5)  # anatomically plausible A scale of a template: outside it the rib's own fit is
#   refused and it takes its nearest rib's scale, like a rib that does not reach the front border (clamping kept the
#   misfit: with nothing clicked, a right rib 3 measured at a 20 mm rib radius needed 2.8 and was clamped to 2.5)
SPINE_ANGLE_MM = 20.0  # the rib angle lies about this far lateral of the rib head (PA, mm)
MAX_SPINE_OFFSET_MM = 40.0  # a rib head further than this in front of the rib's rear-most point is not anatomical


@dataclass
class RibCageOptions:
    """How the rib cage is built.

    ``vertices_per_ring``: ``v`` samples per ring (even, so ``v = pi`` is a vertex).
    ``rings_per_rbar``: ``u`` steps of ``pi / (rings_per_rbar * rbar_px)`` (1 = the paper).
    ``steps``: how many of the five alignment steps to run (fewer: an intermediate state to show).
    ``sections``: ``"circular"`` (paper: the ring scaled uniformly) or ``"elliptical"`` (beyond: height
    from the PA edges, radial half-thickness from the rib's measured ``Sr``).
    ``depth``: ``"scale"`` (paper: one A translation and scale per rib) or ``"lateral_slope"`` (beyond:
    after it, the anterior rings' depth linear in their height from the lateral-most ring to the front end).
    ``depth_reference``: ``"border_at_height"`` (paper: the border curves at the extreme vertices' rows)
    or ``"rib_points"`` (beyond: the rib's own labelled border points ``P<n>``, ``A<n>`` where it has them).
    ``floating``: a rib that does not reach the front border (ribs 11-12) takes the A scale of the nearest
    rib that does: ``"scale"`` (its own half torus) or ``"neighbour_arc"`` (beyond: rebuilt as the arc of
    that rib's larger template out to its own lateral extent).
    ``rotation``: the patient's rotation about the vertical axis, ``"none"`` (paper: both sides' rib n
    take the same border points) or ``"from_pa"`` (beyond: estimated by ``estimate_rotation``; each side's
    ends then get their own depth, see ``fit_depth_to_borders``), or a number (degrees, + turns the
    patient's left side toward the front, as ``simulation.SimulationSettings.rotation_deg``).
    ``rotation_reference``: what ``estimate_rotation`` measures the spine's shift against, ``"lateral_arcs"``
    (the ribs' lateral-most points, the default) or ``"anterior_ends"`` (the sternum, between the ribs' anterior
    ends: lost where a segmentation misses the anterior parts).
    ``lateral_arc``: where a ring on the rib's near-vertical lateral arc meets the PA mask: ``"column"``
    (the centreline's crossing of the ring's column nearest the previous ring) or ``"arc_length"``
    (beyond: spread evenly along the centreline across the lateral arc, see ``ring_edges``).
    ``spine_ends`` (beyond, off by default): the rib's posterior end meets the spine: its centre is placed
    ``spine_offset_mm`` (mm, the rib head's centre in front of the rib's rear-most surface point, where it
    articulates with the vertebral body) in front of the rib's angle, which step 5 puts on the rear border
    (``posterior_to_spine``).
    The defaults are the better choice of each pair in ``Testing/benchmarks/benchmark_rib_cage.py``
    (simulated radiographs of the one reference CT, true rib masks and border points).
    """

    vertices_per_ring: int = 16
    rings_per_rbar: float = 1.0
    steps: int = 5
    sections: str = "elliptical"
    depth: str = "scale"
    depth_reference: str = "rib_points"
    floating: str = "neighbour_arc"
    rotation: str | float = "from_pa"
    rotation_reference: str = "lateral_arcs"  # what "from_pa" measures the spine against (estimate_rotation)
    lateral_arc: str = "arc_length"
    spine_ends: bool = False
    spine_offset_mm: float = 10.0

    def __post_init__(self):
        if self.vertices_per_ring < 4 or self.vertices_per_ring % 2:
            raise GeometryError(f"vertices_per_ring is {self.vertices_per_ring}: use an even number >= 4")
        if not (math.isfinite(self.rings_per_rbar) and self.rings_per_rbar > 0):
            raise GeometryError(f"rings_per_rbar is {self.rings_per_rbar}: must be a positive number")
        if not 0 <= self.steps <= len(STEP_NAMES):
            raise GeometryError(f"steps is {self.steps}: run 0 to {len(STEP_NAMES)} alignment steps")
        if self.sections not in ("circular", "elliptical"):
            raise GeometryError(f"sections {self.sections!r}: use 'circular' or 'elliptical'")
        if self.depth not in ("scale", "lateral_slope"):
            raise GeometryError(f"depth {self.depth!r}: use 'scale' or 'lateral_slope'")
        if self.floating not in ("scale", "neighbour_arc"):
            raise GeometryError(f"floating {self.floating!r}: use 'scale' or 'neighbour_arc'")
        if self.depth_reference not in ("border_at_height", "rib_points"):
            raise GeometryError(f"depth_reference {self.depth_reference!r}: use 'border_at_height' or 'rib_points'")
        if self.lateral_arc not in ("column", "arc_length"):
            raise GeometryError(f"lateral_arc {self.lateral_arc!r}: use 'column' or 'arc_length'")
        if not isinstance(self.spine_ends, bool):
            raise GeometryError(f"spine_ends {self.spine_ends!r}: use True or False")
        if not (isinstance(self.spine_offset_mm, (int, float)) and math.isfinite(self.spine_offset_mm)
                and 0.0 <= self.spine_offset_mm <= MAX_SPINE_OFFSET_MM):
            raise GeometryError(f"spine_offset_mm {self.spine_offset_mm!r}: the rib head lies 0 to "
                                f"{MAX_SPINE_OFFSET_MM:g} mm in front of the rib's rear-most point")
        if self.rotation_reference not in ROTATION_REFERENCES:
            raise GeometryError(f"rotation_reference {self.rotation_reference!r}: use one of "
                                f"{', '.join(ROTATION_REFERENCES)}")
        if isinstance(self.rotation, str):
            if self.rotation not in ("none", "from_pa"):
                raise GeometryError(f"rotation {self.rotation!r}: use 'none', 'from_pa' or an angle in degrees")
        elif not (isinstance(self.rotation, (int, float)) and math.isfinite(self.rotation)
                  and abs(self.rotation) <= MAX_ROTATION_DEG):
            raise GeometryError(f"rotation {self.rotation!r}: an angle must be a number within "
                                f"+-{MAX_ROTATION_DEG:g} degrees")


@dataclass
class RibTemplate:
    """One rib's template: rings from the posterior to the anterior end (RAS mm)."""

    name: str
    side: str  # "left" / "right"
    t: np.ndarray  # (n,) angle of each ring from the posterior end (rad, 0..pi); u = t (left), 2 pi - t (right)
    centres: np.ndarray  # (n, 3) ring centres
    radial: np.ndarray  # (n, 3) semi-axis toward v = 0 (away from the template's centre)
    up: np.ndarray  # (n, 3) semi-axis toward v = pi/2
    v: np.ndarray  # (m,) ring angles
    bone_radius_mm: float
    rib_radius_mm: float
    rings_dropped: int = 0
    steps_done: tuple = ()
    info: dict = field(default_factory=dict)

    @property
    def u(self) -> np.ndarray:
        """The torus parameter ``u`` of each ring (rad)."""
        return self.t.copy() if self.side == "left" else 2 * np.pi - self.t

    def vertices(self) -> np.ndarray:
        """(n, m, 3) ring vertices (RAS mm)."""
        cos_v, sin_v = np.cos(self.v)[None, :, None], np.sin(self.v)[None, :, None]
        return self.centres[:, None, :] + cos_v * self.radial[:, None, :] + sin_v * self.up[:, None, :]

    def interior_points(self) -> np.ndarray:
        """(n, 3) the interior cluster: the ``v = pi`` vertex of each ring (RAS mm)."""
        return self.centres - self.radial

    def copy(self, **changes) -> RibTemplate:
        fields = dict(t=self.t.copy(), centres=self.centres.copy(), radial=self.radial.copy(), up=self.up.copy(),
                      info=dict(self.info))
        fields.update(changes)
        return replace(self, **fields)

    def keep(self, rings: np.ndarray) -> RibTemplate:
        return self.copy(t=self.t[rings], centres=self.centres[rings], radial=self.radial[rings], up=self.up[rings])


@dataclass
class RibOutline:
    """A rib's PA mask analysed for the alignment (pixels, full image coordinates).

    ``centreline`` (K, 2) runs (row, col) from the posterior end through the lateral-most
    station ``outer_index`` to the anterior end; ``width_px`` is the rib's width across it.
    """

    name: str
    side: str
    mask: np.ndarray
    centreline: np.ndarray
    width_px: np.ndarray
    outer_index: int
    outermost_px: tuple[int, int]
    innermost_px: tuple[int, int]
    anterior_end_col: float  # the most medial column of the anterior part
    unreached_fraction: float  # share of the mask not connected to the posterior end


@dataclass
class RibCage:
    """The reconstructed ribs (RAS mm, image frame)."""

    meshes: dict  # 'rib_left_3' -> closed triangle vtkPolyData
    interior_points: dict  # 'rib_left_3' -> (N, 3) interior cluster after deformation
    diagnostics: dict  # per rib: rings, rings_dropped, misfit_px, depth scale...
    skipped: dict  # rib name -> reason it has no mesh
    templates: dict = field(default_factory=dict)  # 'rib_left_3' -> RibTemplate (the final state)
    warnings: list = field(default_factory=list)
    rotation: PatientRotation | None = None  # the rotation the depths were fitted with (None: not used)

    def merged(self):
        """All ribs in one mesh with cell array ``rib`` = n (left) or 12 + n (right), as the truth labels."""
        from .scores import polydata_from_arrays, triangle_arrays

        points, triangles, labels, offset = [], [], [], 0
        for name, mesh in self.meshes.items():
            side, number = parse_rib_name(name)
            p, tri = triangle_arrays(mesh)
            points.append(p)
            triangles.append(tri + offset)
            labels.append(np.full(len(tri), rib_label(side, number), np.int32))
            offset += len(p)
        if not points:
            return polydata_from_arrays(np.zeros((0, 3)), np.zeros((0, 3), np.int64))
        mesh = polydata_from_arrays(np.concatenate(points), np.concatenate(triangles))
        _add_cell_array(mesh, "rib", np.concatenate(labels))
        return mesh

    def all_interior_points(self) -> np.ndarray:
        """(N, 3) the interior clusters of every rib (RAS mm)."""
        if not self.interior_points:
            return np.zeros((0, 3))
        return np.concatenate(list(self.interior_points.values()))


def rib_label(side: str, number: int) -> int:
    """The label of a rib in ``ribs.nrrd`` / the cell array ``rib``: n (left) or 12 + n (right)."""
    return number if side == "left" else NUMBER_OF_RIBS + number


# --- PA analysis of one rib mask -------------------------------------------------------------

def analyse_rib_mask(mask: np.ndarray, measurement, name: str) -> RibOutline:
    """The rib's centreline, width, posterior end and anterior extent from its PA mask.

    The rib is the band of pixels connected to its outermost pixel. Its two ends are the ends
    of its geodesic diameter; the higher one (ribs descend from the spine to the front) is the
    posterior end. Geodesic distance from there orders the band: pixels nearer than the
    outermost pixel are the posterior part, the others the anterior part. The innermost pixel
    of the posterior part replaces the measured one when they differ (a steep first rib's
    anterior part can be taken for its posterior part by a row test).
    """
    side, _ = parse_rib_name(name)
    mask = np.asarray(mask, bool)
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        raise MaskError("mask is empty")
    r0, c0 = rows.min(), cols.min()
    crop = mask[r0:rows.max() + 1, c0:cols.max() + 1]
    outer = (measurement.outermost_px[0] - r0, measurement.outermost_px[1] - c0)
    if not _inside(crop, outer):
        raise MaskError("its measured outermost pixel is not on the mask")
    from_outer = _geodesic(crop, outer)
    reached = np.isfinite(from_outer)
    end_a = np.unravel_index(int(np.argmax(np.where(reached, from_outer, -1))), crop.shape)
    from_a = _geodesic(crop, end_a)
    end_b = np.unravel_index(int(np.argmax(np.where(reached, from_a, -1))), crop.shape)
    posterior_end = end_a if end_a[0] <= end_b[0] else end_b
    distance = from_a if posterior_end == end_a else _geodesic(crop, end_b)
    d_outer = distance[outer]
    bins = np.floor(np.where(reached, distance, 0)).astype(np.int64)
    index = bins[reached]
    rr, cc = np.nonzero(reached)
    count = np.bincount(index)
    present = count > 0
    row_c = np.bincount(index, rr)[present] / count[present]
    col_c = np.bincount(index, cc)[present] / count[present]
    half_width = ndimage.distance_transform_edt(np.pad(crop, 1))[1:-1, 1:-1]
    width = np.zeros(count.size)
    np.maximum.at(width, index, half_width[reached])
    width = 2.0 * width[present]
    smooth = max(1, int(round(np.median(width))))
    centreline = np.stack([ndimage.uniform_filter1d(row_c, smooth, mode="nearest") + r0,
                           ndimage.uniform_filter1d(col_c, smooth, mode="nearest") + c0], axis=1)
    width = ndimage.uniform_filter1d(width, smooth, mode="nearest")
    outer_index = min(int(np.searchsorted(np.nonzero(present)[0], int(d_outer))), len(centreline) - 1)
    sign = _lateral_col_sign(side)
    posterior = reached & (distance <= d_outer)
    p_rows, p_cols = np.nonzero(posterior)
    inner_col = p_cols[np.argmin(sign * p_cols)]
    innermost = (int(np.median(p_rows[p_cols == inner_col])) + r0, int(inner_col) + c0)
    anterior = reached & (distance > d_outer)
    if anterior.any():
        a_cols = np.nonzero(anterior)[1] + c0
        anterior_end_col = float(a_cols[np.argmin(sign * a_cols)])
    else:
        anterior_end_col = float(measurement.outermost_px[1])
    return RibOutline(name, side, mask, centreline, width, outer_index, tuple(measurement.outermost_px),
                      innermost, anterior_end_col, 1.0 - float(reached.sum()) / float(crop.sum()))


def _geodesic(mask: np.ndarray, start) -> np.ndarray:
    """Geodesic distance (px) inside ``mask`` from pixel ``start``; inf where it cannot be reached."""
    from skimage.graph import MCP_Geometric

    distance, _ = MCP_Geometric(np.where(mask, 1.0, np.inf)).find_costs([tuple(int(v) for v in start)])
    distance[~mask] = np.inf
    return distance


def _inside(mask: np.ndarray, point) -> bool:
    r, c = point
    return 0 <= r < mask.shape[0] and 0 <= c < mask.shape[1] and bool(mask[r, c])


# --- the template -------------------------------------------------------------------------------

def make_template(name: str, measurement, rbar_px: float, frame: ImageFrame,
                  options: RibCageOptions | None = None, innermost_px=None,
                  arc_radius_mm: float | None = None) -> RibTemplate:
    """The half-torus template of one rib (method.md section 4), centred on the rib's innermost
    posterior pixel (R, S) on the PA plane (A), before any alignment.

    ``innermost_px`` (row, col) replaces the measured innermost posterior pixel (and so ``R``,
    the distance from it to the outermost pixel minus ``Sr``). ``arc_radius_mm`` (beyond, for ribs
    that do not reach the front): the template is the arc of a half torus of that larger radius,
    from the spine to where it reaches the rib's lateral extent ``R``."""
    options = options or RibCageOptions()
    side, _ = parse_rib_name(name)
    s = frame.spacing_mm
    innermost = measurement.innermost_posterior_px if innermost_px is None else innermost_px
    rib_r_px = abs(measurement.outermost_px[1] - innermost[1]) - measurement.bone_radius_px
    if innermost_px is None:
        rib_r_px = measurement.rib_radius_px
    rib_r, bone_r = rib_r_px * s, measurement.bone_radius_px * s
    if not (rib_r > 0 and bone_r > 0 and math.isfinite(rib_r) and math.isfinite(bone_r)):
        raise MaskError(f"rib radius {rib_r:g} mm / bone radius {bone_r:g} mm are not positive")
    if not (math.isfinite(rbar_px) and rbar_px > 0):
        raise MaskError(f"rbar is {rbar_px} px")
    t_end = np.pi
    if arc_radius_mm is not None and arc_radius_mm > rib_r:
        t_end = math.asin(rib_r / arc_radius_mm)
        rib_r = float(arc_radius_mm)
    ring_count = max(MIN_RINGS, int(math.ceil(options.rings_per_rbar * rbar_px * t_end / np.pi)))
    t = np.linspace(0.0, t_end, ring_count + 1)  # steps of pi / rbar
    lateral = -1.0 if side == "left" else 1.0  # RAS R direction toward the rib's side
    radial = np.stack([lateral * np.sin(t), -np.cos(t), np.zeros_like(t)], axis=1)
    centre = frame.pa_pixel_to_ras(innermost[0], innermost[1])
    centres = centre[None, :] + rib_r * radial
    up = np.tile([0.0, 0.0, bone_r], (len(t), 1))
    v = np.linspace(0.0, 2 * np.pi, options.vertices_per_ring, endpoint=False)
    return RibTemplate(name, side, t, centres, bone_r * radial, up, v, bone_r, rib_r,
                       info={"rings_initial": len(t), "rib_radius_mm": rib_r, "bone_radius_mm": bone_r})


def _pa(frame: ImageFrame, ras) -> np.ndarray:
    return frame.ras_to_pa_pixel(ras)


def _lateral_col_sign(side: str) -> int:
    """+1 when the rib's lateral side is toward larger PA columns (left ribs)."""
    return 1 if side == "left" else -1


# --- step 1 ----------------------------------------------------------------------------------

def trim_anterior(template: RibTemplate, outline: RibOutline, frame: ImageFrame) -> RibTemplate:
    """Step 1: drop rings past the lateral-most one whose centre lies medial of the segmented
    anterior rib's most medial column."""
    cols = _pa(frame, template.centres)[:, 1]
    sign = _lateral_col_sign(template.side)
    anterior = template.t > np.pi / 2 + 1e-9
    beyond = anterior & (sign * (cols - outline.anterior_end_col) < 0)
    keep = ~beyond
    out = template.keep(keep)
    out.rings_dropped = template.rings_dropped + int(beyond.sum())
    out.steps_done = template.steps_done + ("trim_anterior",)
    return out


# --- step 2 ----------------------------------------------------------------------------------

def anchor_lateral(template: RibTemplate, outline: RibOutline, frame: ImageFrame) -> RibTemplate:
    """Step 2: translate the whole template so its outermost vertex (PA) meets the outermost pixel."""
    vertices = template.vertices().reshape(-1, 3)
    pixels = _pa(frame, vertices)
    sign = _lateral_col_sign(template.side)
    outer = int(np.argmax(sign * pixels[:, 1]))
    row, col = outline.outermost_px
    target = frame.pa_pixel_to_ras(row, col + 0.5 * sign)  # the pixel's outer edge
    shift = np.array([target[0] - vertices[outer, 0], 0.0, target[2] - vertices[outer, 2]])
    out = template.copy(centres=template.centres + shift)
    out.steps_done = template.steps_done + ("anchor_lateral",)
    return out


# --- steps 3 and 4 -------------------------------------------------------------------------------

def ring_edges(template: RibTemplate, outline: RibOutline, frame: ImageFrame,
               options: RibCageOptions | None = None) -> np.ndarray:
    """(n, 2) the rib's upper and lower edge rows (px, pixel boundaries) at each ring's column.

    Rings up to the lateral-most are matched to the posterior part of the centreline, the
    others to the anterior part; each ring is processed outward from the lateral-most ring
    and takes the centreline crossing of its column nearest the previous ring.
    """
    options = options or RibCageOptions()
    cols = _pa(frame, template.centres)[:, 1]
    n = len(cols)
    lateral_ring = int(np.argmin(np.abs(template.t - np.pi / 2)))
    edges = np.zeros((n, 2))
    line, k = outline.centreline, outline.outer_index
    sections = {"posterior": line[: k + 1], "anterior": line[k:]}
    widths = {"posterior": outline.width_px[: k + 1], "anterior": outline.width_px[k:]}
    orders = (("posterior", list(range(lateral_ring, -1, -1))), ("anterior", list(range(lateral_ring + 1, n))))
    positions = np.zeros(n)  # fractional index along the whole centreline
    for part, order in orders:
        previous = float(outline.outermost_px[0])
        section, width = sections[part], widths[part]
        for ring in order:
            row, _, position = _crossing(section, width, cols[ring], previous)
            positions[ring] = position + (k if part == "anterior" else 0)
            previous = row
    spread = np.zeros(n, bool)
    if options.lateral_arc == "arc_length":
        positions, spread = _spread_over_lateral_arc(template.t, cols, positions, outline)
    index = np.arange(len(line))
    rows = np.interp(positions, index, line[:, 0])
    widths = np.interp(positions, index, outline.width_px)
    # on the lateral arc a column runs along the rib: a ring is as tall as a tube of the rib's width
    # descending as the rings do (rows per mm of the template's horizontal path, R dt)
    descent = np.abs(np.gradient(rows, template.t)) * frame.spacing_mm / max(template.rib_radius_mm, 1e-9)
    for ring in range(n):
        edges[ring] = _vertical_run(outline.mask, rows[ring], cols[ring], widths[ring])
        if spread[ring]:
            half = 0.5 * widths[ring] * math.hypot(1.0, descent[ring])
            edges[ring] = np.clip(edges[ring], rows[ring] - half, rows[ring] + half)
    return edges


def _spread_over_lateral_arc(t: np.ndarray, cols: np.ndarray, positions: np.ndarray,
                             outline: RibOutline) -> tuple[np.ndarray, np.ndarray]:
    """Rings whose column lies within half the rib's width of its outermost column see the near-vertical
    lateral arc, where a column does not say where along the rib a ring is: their centreline positions
    are spread linearly in ``t`` (arc length) between the nearest rings outside that band. Returns the
    positions and which rings were spread."""
    sign = _lateral_col_sign(outline.side)
    k = outline.outer_index
    band = sign * (cols - outline.centreline[k, 1]) > -max(1.0, 0.5 * float(outline.width_px[k]))
    lateral_ring = int(np.argmin(np.abs(t - np.pi / 2)))
    spread = np.zeros(len(t), bool)
    if not band[lateral_ring]:
        return positions, spread
    first, last = lateral_ring, lateral_ring
    while first - 1 >= 0 and band[first - 1]:
        first -= 1
    while last + 1 < len(t) and band[last + 1]:
        last += 1
    below, above = max(first - 1, 0), min(last + 1, len(t) - 1)
    if above - below < 2 or positions[above] <= positions[below]:
        return positions, spread
    out = positions.copy()
    inside = np.arange(below + 1, above)
    out[inside] = np.interp(t[inside], [t[below], t[above]], [positions[below], positions[above]])
    spread[inside] = True
    return out, spread


def _crossing(line: np.ndarray, width: np.ndarray, col: float, previous_row: float) -> tuple[float, float, float]:
    """The centreline's row, width and fractional index where it crosses ``col`` (nearest
    ``previous_row``); the centreline point nearest the column when it does not reach it."""
    if len(line) == 1:
        return float(line[0, 0]), float(width[0]), 0.0
    a, b = line[:-1], line[1:]
    da, db = a[:, 1] - col, b[:, 1] - col
    hits = np.nonzero(da * db <= 0)[0]
    if hits.size == 0:
        nearest = int(np.argmin(np.abs(line[:, 1] - col)))
        return float(line[nearest, 0]), float(width[nearest]), float(nearest)
    span = np.where(np.abs(db - da) > 1e-12, db - da, 1.0)
    f = np.clip(-da[hits] / span[hits], 0.0, 1.0)
    rows = a[hits, 0] + f * (b[hits, 0] - a[hits, 0])
    best = int(np.argmin(np.abs(rows - previous_row)))
    w = width[hits[best]] + f[best] * (width[hits[best] + 1] - width[hits[best]])
    return float(rows[best]), float(w), float(hits[best] + f[best])


def _vertical_run(mask: np.ndarray, row: float, col: float, width: float) -> tuple[float, float]:
    """Upper and lower edge (px boundaries) of the mask's run in column ``col`` through ``row``,
    kept within one local width of ``row``; ``row -+ width / 2`` where the column misses the mask."""
    c = int(np.clip(round(col), 0, mask.shape[1] - 1))
    r = int(np.clip(round(row), 0, mask.shape[0] - 1))
    reach = max(1, int(math.ceil(width)))
    column = mask[:, c]
    if not column[r]:
        near = np.nonzero(column[max(0, r - reach): r + reach + 1])[0]
        if near.size == 0:
            half = max(0.5, 0.5 * width)
            return row - half, row + half
        r = max(0, r - reach) + int(near[np.argmin(np.abs(near - min(r, reach)))])
    top, bottom = r, r
    while top - 1 >= 0 and column[top - 1] and row - (top - 1) <= reach:
        top -= 1
    while bottom + 1 < mask.shape[0] and column[bottom + 1] and (bottom + 1) - row <= reach:
        bottom += 1
    return top - 0.5, bottom + 0.5


def _is_anterior(template: RibTemplate) -> np.ndarray:
    lateral_ring = int(np.argmin(np.abs(template.t - np.pi / 2)))
    return np.arange(len(template.t)) > lateral_ring


def _row_to_s(frame: ImageFrame, row) -> np.ndarray:
    return -(np.asarray(row, float) + 0.5) * frame.spacing_mm


def _ring_half_height(template: RibTemplate) -> np.ndarray:
    """Half the vertical extent of each ring (mm)."""
    return np.hypot(template.radial[:, 2], template.up[:, 2])


def translate_rings_to_edges(template: RibTemplate, outline: RibOutline, frame: ImageFrame,
                             options: RibCageOptions | None = None) -> RibTemplate:
    """Step 3: move posterior rings vertically until their top vertex meets the rib's upper edge,
    anterior rings until their bottom vertex meets its lower edge."""
    edges = ring_edges(template, outline, frame, options)
    half = _ring_half_height(template)
    anterior = _is_anterior(template)
    top_s, bottom_s = _row_to_s(frame, edges[:, 0]), _row_to_s(frame, edges[:, 1])
    centre_s = np.where(anterior, bottom_s + half, top_s - half)
    centres = template.centres.copy()
    centres[:, 2] = centre_s
    out = template.copy(centres=centres)
    out.info["edges_px"] = edges
    out.steps_done = template.steps_done + ("translate_rings_to_edges",)
    return out


def fit_rings_between_edges(template: RibTemplate, outline: RibOutline, frame: ImageFrame,
                            options: RibCageOptions | None = None) -> RibTemplate:
    """Step 4: scale each ring about its pivot (the vertex on the edge it was moved to) until its
    opposite vertex reaches the other edge. ``circular``: uniform scale of the ring;
    ``elliptical``: the height is fitted and the radial half-thickness set to the rib's ``Sr``."""
    options = options or RibCageOptions()
    edges = template.info.get("edges_px")
    if edges is None or len(edges) != len(template.t):
        edges = ring_edges(template, outline, frame, options)
    anterior = _is_anterior(template)
    half = _ring_half_height(template)
    top_s, bottom_s = _row_to_s(frame, edges[:, 0]), _row_to_s(frame, edges[:, 1])
    target = np.maximum(0.5 * (top_s - bottom_s), 0.25 * frame.spacing_mm)
    pivot = template.centres.copy()
    pivot[:, 2] = np.where(anterior, template.centres[:, 2] - half, template.centres[:, 2] + half)
    factor = target / np.maximum(half, 1e-9)
    centres = pivot + factor[:, None] * (template.centres - pivot)
    up = template.up * factor[:, None]
    if options.sections == "circular":
        radial = template.radial * factor[:, None]
    else:
        direction = template.radial / np.maximum(np.linalg.norm(template.radial, axis=1, keepdims=True), 1e-12)
        radial = direction * np.minimum(template.bone_radius_mm, target)[:, None]
    out = template.copy(centres=centres, radial=radial, up=up)
    out.info["edges_px"] = edges
    out.steps_done = template.steps_done + ("fit_rings_between_edges",)
    return out


# --- step 5 ----------------------------------------------------------------------------------

def border_a_mm(border, row: float, frame: ImageFrame, tolerance_px: float = np.inf) -> float:
    """A (mm) of a lateral border at PA ``row``; NaN if the border does not reach within
    ``tolerance_px`` of that row (beyond its ends the end column is used)."""
    lateral_row = float(frame.lateral_rows_of_pa_rows(row))
    rows = np.asarray(border.rows, float)
    if rows.size == 0 or lateral_row < rows[0] - tolerance_px or lateral_row > rows[-1] + tolerance_px:
        return float("nan")
    col = float(np.interp(lateral_row, rows, np.asarray(border.cols, float)))
    return float(frame.lateral_pixel_to_ras(lateral_row, col)[1])


def front_border_reaches(borders: dict, name: str) -> bool | None:
    """Whether rib ``name`` reaches the front border by the front points' labels: True for rib n
    when a point ``A<m>`` with m >= n exists, False when numbered points all name higher ribs...
    None when the front points carry no rib numbers (then the border's rows decide)."""
    numbers = []
    for label in getattr(borders["front"], "points_px", {}) or {}:
        digits = "".join(ch for ch in str(label)[1:].split("-")[0].split("_")[0].split(".")[0] if ch.isdigit())
        if digits:
            numbers.append(int(digits))
    if not numbers:
        return None
    return parse_rib_name(name)[1] <= max(numbers)


def depth_targets(template: RibTemplate, borders: dict, frame: ImageFrame, rbar_px: float,
                  options: RibCageOptions | None = None) -> dict:
    """The rear-most and front-most vertices (A mm) and the borders' A at their PA rows.

    The front border is used for a rib that reaches it: by the front points' rib numbers when
    they have them (``A<n>``: ribs 1..max n), otherwise when the rib's front-most vertex lies
    within ``rbar / 2`` of the front border's rows. ``depth_reference="rib_points"``: the rib's own
    labelled points ``P<n>`` / ``A<n>`` (where that rib touches the borders) when they exist."""
    options = options or RibCageOptions()
    vertices = template.vertices().reshape(-1, 3)
    rows = _pa(frame, vertices)[:, 0]
    rear, front = int(np.argmin(vertices[:, 1])), int(np.argmax(vertices[:, 1]))
    result = {"rear_a": vertices[rear, 1], "front_a": vertices[front, 1],
              "rear_border_a": border_a_mm(borders["rear"], rows[rear], frame),
              "front_border_a": float("nan")}
    if options.depth_reference == "rib_points":
        number = parse_rib_name(template.name)[1]
        for key, label in (("rear_border_a", f"P{number}"), ("front_border_a", f"A{number}")):
            border = borders["rear" if key.startswith("rear") else "front"]
            point = (getattr(border, "points_px", None) or {}).get(label)
            if point is not None:
                result[key] = float(frame.lateral_pixel_to_ras(point[0], point[1])[1])
        if math.isfinite(result["front_border_a"]):
            return result
    reaches = front_border_reaches(borders, template.name)
    if reaches is None:
        result["front_border_a"] = border_a_mm(borders["front"], rows[front], frame, tolerance_px=0.5 * rbar_px)
    elif reaches:
        result["front_border_a"] = border_a_mm(borders["front"], rows[front], frame)
    return result


def fit_depth_to_borders(template: RibTemplate, borders: dict, frame: ImageFrame, rbar_px: float,
                         options: RibCageOptions | None = None, scale: float | None = None,
                         rotation: PatientRotation | None = None, partner: RibTemplate | None = None) -> RibTemplate:
    """Step 5: translate and scale the template along A so its rear-most vertex lies on the rear
    border and its front-most vertex on the front border, at their heights.

    ``scale`` (the A scale) is computed from both borders unless given: a rib whose front end
    has no front border (floating ribs 11-12) is only translated, with a neighbour's scale.
    ``depth="lateral_slope"`` then sets the anterior rings' depth by their height (the rib's slope in the
    lateral view) between the lateral-most ring and the front end.

    ``rotation`` (beyond, a ``PatientRotation``): a border point is the extreme of both sides' rib of its
    number, so on a rotated chest the side whose end the rotation turns away from the border stops short
    of it. The end is moved back from the border by ``rotation_end_shifts`` (``partner``: the other side's
    PA-aligned template of the same number), tapering to no move at the lateral-most ring.

    ``spine_ends`` (beyond): the fit is made twice, the second time on the template whose posterior end was
    reshaped by ``posterior_to_spine`` (with the first fit's A scale), so the rib's angle lies on the rear
    border and its head ``spine_offset_mm`` in front of it."""
    options = options or RibCageOptions()
    if options.spine_ends:
        plain = replace(options, spine_ends=False)
        first = fit_depth_to_borders(template, borders, frame, rbar_px, plain, scale=scale)
        moved = posterior_to_spine(template, options.spine_offset_mm / first.info["depth_scale"])
        out = fit_depth_to_borders(moved, borders, frame, rbar_px, plain, scale=scale, rotation=rotation,
                                   partner=partner)
        out.info["spine_head_offset_mm"] = float(moved.info.get("spine_head_offset_mm", 0.0) * out.info["depth_scale"])
        return out
    targets = depth_targets(template, borders, frame, rbar_px, options)
    if not math.isfinite(targets["rear_border_a"]):
        raise GeometryError("the rear border is not defined at this rib's height")
    info = {}
    rear_target, front_target = targets["rear_border_a"], targets["front_border_a"]
    if scale is None:
        if not math.isfinite(front_target):
            raise GeometryError("the front border is not defined at this rib's anterior end")
        extent = targets["front_a"] - targets["rear_a"]
        if extent <= 1e-6:
            raise GeometryError("the template has no depth extent")
        scale = (front_target - rear_target) / extent
        lo, hi = DEPTH_SCALE_RANGE
        if not lo <= scale <= hi:
            raise GeometryError(f"its depth scale to the borders would be {scale:.2f} (plausible {lo:g}-{hi:g}): "
                                "its template does not fit the borders")
    offset = rear_target - scale * targets["rear_a"]
    centres, radial, up = template.centres.copy(), template.radial.copy(), template.up.copy()
    centres[:, 1] = offset + scale * centres[:, 1]
    radial[:, 1] *= scale
    up[:, 1] *= scale
    out = template.copy(centres=centres, radial=radial, up=up)
    if options.depth == "lateral_slope" and math.isfinite(targets["front_border_a"]):
        out = _depth_from_lateral_slope(out, frame)
    if rotation is not None and rotation.angle_deg != 0.0:
        rear_mm, front_mm = rotation_end_shifts(template, partner, rotation)
        out = _shift_ends(out, rear_mm, front_mm if math.isfinite(targets["front_border_a"]) else 0.0)
        info.update(rotation_deg=rotation.angle_deg, rotation_rear_shift_mm=rear_mm, rotation_front_shift_mm=front_mm)
    out.info.update(info, depth_scale=float(scale), used_front_border=math.isfinite(targets["front_border_a"]))
    out.steps_done = template.steps_done + ("fit_depth_to_borders",)
    return out


def rotation_end_shifts(template: RibTemplate, partner: RibTemplate | None,
                        rotation: PatientRotation) -> tuple[float, float]:
    """How far (A mm) this rib's posterior end lies in front of the rear border point and its anterior
    end behind the front border point (<= 0) when the chest is rotated: a border point is the extreme of
    both sides' rib of its number, and the rotation moves each side's end by ``depth_offset_mm`` at the
    end's R; ``partner`` is the other side's PA-aligned template of the same number (or None)."""
    ends = []
    for member in (template, partner):
        if member is not None:
            vertices = member.vertices().reshape(-1, 3)
            ends.append((float(rotation.depth_offset_mm(vertices[np.argmin(vertices[:, 1]), 0])),
                         float(rotation.depth_offset_mm(vertices[np.argmax(vertices[:, 1]), 0]))))
    own_rear, own_front = ends[0]
    return own_rear - min(e[0] for e in ends), own_front - max(e[1] for e in ends)


def posterior_to_spine(template: RibTemplate, head_offset_mm: float, angle_mm: float = SPINE_ANGLE_MM) -> RibTemplate:
    """The rib's posterior part from its head to its angle (before step 5, template A mm).

    A half torus is rear-most at its posterior end; a rib is rear-most at its angle (``angle_mm`` lateral of
    the head, ``t = asin(angle_mm / R)``), and runs from there medially and forward to its head at the
    vertebral body. The rings with ``t < angle`` keep their R and S; their centres' A becomes
    the angle ring's A plus ``d ((angle - t) / angle)^2`` (flat at the angle), with ``d`` chosen so the end
    ring's centre lies ``head_offset_mm`` in front of the angle's rear-most vertex (at least where it was)."""
    t, a = template.t, template.centres[:, 1]
    angle_rad = math.asin(min(1.0, angle_mm / max(template.rib_radius_mm, 1e-9)))
    if t.max() <= angle_rad:
        return template.copy()
    vertices = template.vertices()
    rear_at_angle = float(np.interp(angle_rad, t, vertices[:, :, 1].min(axis=1)))
    a_angle = float(np.interp(angle_rad, t, a))
    rise = max(0.0, rear_at_angle + head_offset_mm - a_angle)
    before = t < angle_rad
    centres = template.centres.copy()
    centres[before, 1] = a_angle + rise * ((angle_rad - t[before]) / angle_rad) ** 2
    out = template.copy(centres=centres)
    out.info["spine_head_offset_mm"] = float(centres[0, 1] - rear_at_angle)
    return out


def _shift_ends(template: RibTemplate, rear_mm: float, front_mm: float) -> RibTemplate:
    """Move the posterior end by ``rear_mm`` and the anterior end by ``front_mm`` along A, tapering
    linearly in ``t`` to no move at the lateral-most ring (a rotation about the vertical axis barely moves
    the lateral arc of a round cage on the PA-matched rings, but moves the ends near the midline); the
    anterior taper spans at least ``END_TAPER_RAD`` of ``t``, so a rib that ends near its lateral arc
    still brings its end to its own depth."""
    t, lateral = template.t, np.pi / 2
    start = min(lateral, float(t.max()) - END_TAPER_RAD)  # a rib ending at its lateral arc moves its end too
    w_posterior = np.clip((lateral - t) / max(lateral - t.min(), 1e-9), 0.0, 1.0)
    w_anterior = np.clip((t - start) / max(t.max() - start, 1e-9), 0.0, 1.0)
    centres = template.centres.copy()
    centres[:, 1] += rear_mm * w_posterior + front_mm * w_anterior
    return template.copy(centres=centres)


def _depth_from_lateral_slope(template: RibTemplate, frame: ImageFrame) -> RibTemplate:
    """The anterior part's depth from the rib's slope in the lateral view: from the lateral-most ring
    to the front-most one, each ring's A is linear in its height (PA row, made monotonic), as the
    anterior rib runs as a straight sloped line on the lateral image. Posterior rings keep the torus."""
    rows = _pa(frame, template.centres)[:, 0]
    a = template.centres[:, 1]
    lateral, front = int(np.argmin(np.abs(template.t - np.pi / 2))), int(np.argmax(a))
    if front <= lateral or rows[front] - rows[lateral] < 1.0:
        return template
    after = np.arange(len(rows)) >= lateral
    monotone = np.maximum.accumulate(np.where(after, rows, rows[lateral]))
    f = np.clip((monotone - rows[lateral]) / (rows[front] - rows[lateral]), 0.0, 1.0)
    centres = template.centres.copy()
    centres[:, 1] = np.where(after, a[lateral] + f * (a[front] - a[lateral]), a)
    return template.copy(centres=centres)


# --- the patient's rotation about the vertical axis ---------------------------------------------

@dataclass
class PatientRotation:
    """The patient's rotation about the vertical axis through R = ``centre_r_mm`` (RAS mm) of the image frame.

    ``angle_deg`` > 0 turns the patient's left side toward the front (R toward A, seen from above), as
    ``simulation.SimulationSettings.rotation_deg``. ``per_rib``: each rib pair's estimate (deg)."""

    angle_deg: float = 0.0
    centre_r_mm: float = 0.0
    per_rib: dict = field(default_factory=dict)
    source: str = "given"

    def depth_offset_mm(self, r_mm):
        """A (mm) the rotation adds to a point at R = ``r_mm`` near the midline's depth (first order in the angle)."""
        return -math.sin(math.radians(self.angle_deg)) * (np.asarray(r_mm, float) - self.centre_r_mm)


def estimate_rotation(outlines: dict, borders: dict, frame: ImageFrame,
                      reference: str = "lateral_arcs") -> PatientRotation:
    """The patient's rotation about the vertical axis from the PA rib masks and the lateral borders.

    Turning the chest by ``a`` moves what lies behind the axis (the spine, where the ribs' posterior ends
    meet) and what lies in front sideways in opposite directions on the PA image. For every rib number with
    both sides reaching the front, the spine is the midpoint of the two ribs' innermost posterior pixels and
    the depths those of the rib's border points (``P<n>``, ``A<n>``, or the borders at those heights).
    ``reference`` "lateral_arcs" (default): the midpoint of the two ribs' lateral-most pixels is the cage's
    centre whatever the turn (a turned oval's outline stays symmetric about its centre), taken at mid-depth,
    so ``R_spine - R_centre = -sin(a) * (A_front - A_spine) / 2``; "anterior_ends": the midpoint of the anterior
    ends is the sternum, ``R_front - R_spine = sin(a) * (A_front - A_spine)``. Measured on simulations of the
    reference CT (true rotations -10..+10 deg): both agree on true rib masks (slope 1.0 / 0.8 per degree), but
    on segmented masks, whose anterior parts are often missing, the anterior ends read 0-12 deg off and the
    lateral arcs 0-6 deg. The median over ribs is returned (0 when no pair qualifies).
    """
    if reference not in ROTATION_REFERENCES:
        raise GeometryError(f"rotation reference {reference!r}: use one of {', '.join(ROTATION_REFERENCES)}")
    per_rib, spine_r = {}, []
    numbers = sorted({parse_rib_name(name)[1] for name in outlines})
    for number in numbers:
        pair = [outlines.get(rib_name(side, number)) for side in ("left", "right")]
        if any(outline is None for outline in pair) or front_border_reaches(borders, pair[0].name) is False:
            continue
        depths = _pair_depths(pair, borders, frame, number)
        if depths is None:
            continue
        r_spine = np.mean([_col_to_r(frame, o.innermost_px[1]) for o in pair])
        if reference == "lateral_arcs":
            r_centre = np.mean([_col_to_r(frame, o.outermost_px[1]) for o in pair])
            sine = -(r_spine - r_centre) / (0.5 * (depths[1] - depths[0]))
            per_rib[number] = math.degrees(math.asin(float(np.clip(sine, -1.0, 1.0))))
        else:
            r_front = np.mean([_col_to_r(frame, o.anterior_end_col) for o in pair])
            per_rib[number] = math.degrees(math.atan2(r_front - r_spine, depths[1] - depths[0]))
        spine_r.append(r_spine)
    if not per_rib:
        return PatientRotation(0.0, 0.0, {}, "no rib pair reaches the front border: rotation taken as 0")
    angle = float(np.clip(np.median(list(per_rib.values())), -MAX_ROTATION_DEG, MAX_ROTATION_DEG))
    return PatientRotation(angle, float(np.median(spine_r)), per_rib,
                           f"median of {len(per_rib)} rib pairs ({reference.replace('_', ' ')})")


def _pair_depths(pair, borders: dict, frame: ImageFrame, number: int):
    """(A of the rear border, A of the front border) in mm for rib ``number``, or None."""
    depths = []
    for key, label, outline_row in (("rear", f"P{number}", pair[0].innermost_px[0]),
                                    ("front", f"A{number}", pair[0].centreline[-1, 0])):
        point = (getattr(borders[key], "points_px", None) or {}).get(label)
        if point is not None:
            depths.append(float(frame.lateral_pixel_to_ras(point[0], point[1])[1]))
        else:
            depths.append(border_a_mm(borders[key], float(outline_row), frame, tolerance_px=0.0))
    if not all(math.isfinite(d) for d in depths) or depths[1] - depths[0] < MIN_CHEST_DEPTH_MM:
        return None
    return depths


def _col_to_r(frame: ImageFrame, col) -> float:
    return float(-(float(col) + 0.5) * frame.spacing_mm)


# --- one rib and the whole cage ----------------------------------------------------------------

def align_to_pa(template: RibTemplate, outline: RibOutline, frame: ImageFrame, options: RibCageOptions,
                steps: int = 4) -> RibTemplate:
    """Steps 1-4 (or the first ``steps`` of them): the template matched to the PA mask."""
    functions = (trim_anterior, anchor_lateral, lambda tp, ol, fr: translate_rings_to_edges(tp, ol, fr, options),
                 lambda tp, ol, fr: fit_rings_between_edges(tp, ol, fr, options))
    for function in functions[:steps]:
        template = function(template, outline, frame)
    return template


def pa_misfit_px(template: RibTemplate, frame: ImageFrame) -> float:
    """Mean distance (px) between each ring's projected top/bottom and the rib's edges at its column."""
    edges = template.info.get("edges_px")
    if edges is None or len(edges) != len(template.t):
        return float("nan")
    half = _ring_half_height(template) / frame.spacing_mm
    centre_row = _pa(frame, template.centres)[:, 0]
    return float(np.mean(np.abs(np.stack([centre_row - half, centre_row + half], axis=1) - edges)))


def projected_silhouette(template: RibTemplate, frame: ImageFrame, shape) -> np.ndarray:
    """Bool PA image of the template's projection: the convex hull of each pair of consecutive rings."""
    from scipy.spatial import ConvexHull, QhullError
    from skimage.draw import polygon

    silhouette = np.zeros(shape, bool)
    pixels = _pa(frame, template.vertices())
    for ring in range(len(pixels) - 1):
        pair = pixels[ring: ring + 2].reshape(-1, 2)
        try:
            hull = pair[ConvexHull(pair).vertices]
        except QhullError:
            continue
        rr, cc = polygon(hull[:, 0] + 0.5, hull[:, 1] + 0.5, shape)
        silhouette[rr, cc] = True
    return silhouette


def pa_dice(template: RibTemplate, mask: np.ndarray, frame: ImageFrame) -> float:
    """Dice of the template's PA silhouette and the rib's mask (1 = the projection matches; about
    10 ms a rib, so not part of ``reconstruct_rib_cage``'s diagnostics)."""
    silhouette = projected_silhouette(template, frame, mask.shape)
    total = silhouette.sum() + mask.sum()
    return float(2.0 * np.count_nonzero(silhouette & mask) / total) if total else 0.0


def reconstruct_rib_cage(rib_masks: dict, measurements, borders: dict, frame: ImageFrame,
                         options: RibCageOptions | None = None, progress=None) -> RibCage:
    """Half-torus templates aligned to the PA rib masks and the lateral borders (method.md section 4).

    ``rib_masks``: ``{name: bool PA mask}`` of ``frame.pa_shape``; ``measurements``:
    ``ribs.measure_ribs(rib_masks, frame.spacing_mm)``; ``borders``: ``{'rear', 'front'}``
    ``BorderCurve`` of ``lateral_borders``. Ribs that cannot be built are in ``skipped``.
    """
    options = options or RibCageOptions()
    report = progress or (lambda fraction, message: None)
    if not rib_masks:
        raise MaskError("no rib masks given")
    for key in ("rear", "front"):
        if key not in borders:
            raise GeometryError(f"the lateral borders have no {key!r} curve")
    if not math.isclose(measurements.spacing_mm, frame.spacing_mm, rel_tol=1e-6):
        raise GeometryError(f"rib measurements are at {measurements.spacing_mm:g} mm, the image frame at "
                            f"{frame.spacing_mm:g} mm")
    cage = RibCage({}, {}, {}, {})
    try:
        rbar_px = measurements.rbar_px
    except MaskError as exc:
        rbar_px = DEFAULT_RBAR_MM / frame.spacing_mm
        cage.warnings.append(f"{exc}; using rbar = {DEFAULT_RBAR_MM:g} mm")
    aligned, outlines = {}, {}
    names = sorted(rib_masks, key=parse_rib_name)
    for index, name in enumerate(names):
        report(0.8 * index / len(names), f"aligning {name} to the PA image")
        mask = np.asarray(rib_masks[name])
        if mask.shape != tuple(frame.pa_shape):
            raise MaskError(f"{name}: mask is {mask.shape[1]} x {mask.shape[0]} px, the PA image is "
                            f"{frame.pa_shape[1]} x {frame.pa_shape[0]}")
        if name not in measurements.ribs:
            cage.skipped[name] = measurements.skipped.get(name, "no measurements")
            continue
        try:
            outline = analyse_rib_mask(mask.astype(bool), measurements.ribs[name], name)
            template = make_template(name, measurements.ribs[name], rbar_px, frame, options, outline.innermost_px)
            template = align_to_pa(template, outline, frame, options, min(options.steps, 4))
        except (MaskError, GeometryError) as exc:
            cage.skipped[name] = str(exc)
            continue
        if len(template.t) < MIN_RINGS:
            cage.skipped[name] = f"only {len(template.t)} ring(s) left after trimming"
            continue
        aligned[name], outlines[name] = template, outline
        if outline.unreached_fraction > 0.05:
            cage.warnings.append(f"{name}: {100 * outline.unreached_fraction:.0f}% of its mask is not connected to its "
                                 "lateral arc and is left out")
    if options.steps >= 5:
        report(0.85, "depth from the lateral borders")
        def rebuild(name, arc_radius_mm):
            template = make_template(name, measurements.ribs[name], rbar_px, frame, options,
                                     outlines[name].innermost_px, arc_radius_mm)
            return align_to_pa(template, outlines[name], frame, options, 4)

        cage.rotation = patient_rotation(options, outlines, borders, frame)
        if cage.rotation is not None and not cage.rotation.per_rib and cage.rotation.source != "given":
            cage.warnings.append(cage.rotation.source)
        aligned = _fit_depths(aligned, borders, frame, rbar_px, options, cage, rebuild, cage.rotation)
    for name, template in aligned.items():
        vertices = template.vertices()
        if not np.all(np.isfinite(vertices)):
            cage.skipped[name] = "its template has non-finite vertices"
            continue
        cage.meshes[name] = tube_mesh(vertices)
        cage.interior_points[name] = template.interior_points()
        cage.templates[name] = template
        cage.diagnostics[name] = {
            "rings": len(template.t), "rings_dropped": template.rings_dropped,
            "misfit_px": pa_misfit_px(template, frame), "steps": list(template.steps_done),
            "unreached_mask_fraction": outlines[name].unreached_fraction,
            **{k: v for k, v in template.info.items() if k != "edges_px"},
        }
    report(1.0, f"{len(cage.meshes)} ribs in 3D")
    return cage


def patient_rotation(options: RibCageOptions, outlines: dict, borders: dict, frame: ImageFrame):
    """The ``PatientRotation`` that ``options.rotation`` asks for (None for ``"none"``)."""
    if options.rotation == "none":
        return None
    estimate = estimate_rotation(outlines, borders, frame, options.rotation_reference)
    if options.rotation == "from_pa":
        return estimate
    # a given angle: the estimate's axis (the spine's R) only labels the frame
    return PatientRotation(float(options.rotation), estimate.centre_r_mm, {}, "given")


def _partner_name(name: str) -> str:
    side, number = parse_rib_name(name)
    return rib_name("right" if side == "left" else "left", number)


def _fit_depths(aligned: dict, borders: dict, frame: ImageFrame, rbar_px: float, options: RibCageOptions,
                cage: RibCage, rebuild=None, rotation: PatientRotation | None = None) -> dict:
    """Step 5 for every rib: ribs reaching the front border first, then the others with the A scale
    of the nearest rib (by number, same side first) that did. With ``options.floating ==
    "neighbour_arc"`` such a rib is first rebuilt by ``rebuild(name, arc_radius_mm)`` as an arc of
    that neighbour's template (a short rib follows the cage's curve, it does not curl forward)."""
    done, pending = {}, []
    for name, template in aligned.items():
        try:
            done[name] = fit_depth_to_borders(template, borders, frame, rbar_px, options, rotation=rotation,
                                              partner=aligned.get(_partner_name(name)))
        except GeometryError:
            pending.append(name)
    scales = {name: t.info["depth_scale"] for name, t in done.items()}
    for name in pending:
        side, number = parse_rib_name(name)
        if not scales:
            cage.skipped[name] = "no rib reaches the front border, so its depth scale is unknown"
            continue
        nearest = min(scales, key=lambda other: (abs(parse_rib_name(other)[1] - number),
                                                 parse_rib_name(other)[0] != side))
        template = aligned[name]
        neighbour_radius = done[nearest].rib_radius_mm
        if options.floating == "neighbour_arc" and rebuild is not None and neighbour_radius > template.rib_radius_mm:
            try:
                template = rebuild(name, neighbour_radius)
            except (MaskError, GeometryError):
                template = aligned[name]
        try:
            done[name] = fit_depth_to_borders(template, borders, frame, rbar_px, options, scale=scales[nearest],
                                              rotation=rotation, partner=aligned.get(_partner_name(name)))
            done[name].info["depth_scale_from"] = nearest
        except GeometryError as exc:
            cage.skipped[name] = str(exc)
    return {name: done[name] for name in aligned if name in done}


# --- meshes ------------------------------------------------------------------------------------

def tube_triangles(rings: int, per_ring: int) -> np.ndarray:
    """(M, 3) triangles of a closed tube of ``rings`` x ``per_ring`` vertices plus two cap centres
    (vertex ids ``rings * per_ring`` and ``+ 1``)."""
    ring = np.arange(rings - 1)[:, None] * per_ring
    j = np.arange(per_ring)[None, :]
    a, b = ring + j, ring + (j + 1) % per_ring
    c, d = b + per_ring, a + per_ring
    sides = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    first, last = rings * per_ring, rings * per_ring + 1
    jj = np.arange(per_ring)
    cap0 = np.stack([np.full(per_ring, first), (jj + 1) % per_ring, jj], -1)
    base = (rings - 1) * per_ring
    cap1 = np.stack([np.full(per_ring, last), base + jj, base + (jj + 1) % per_ring], -1)
    return np.concatenate([sides, cap0, cap1]).astype(np.int64)


def tube_mesh(vertices: np.ndarray):
    """A closed, consistently outward-oriented triangle mesh (vtkPolyData) of (n, m, 3) ring vertices."""
    n, m, _ = vertices.shape
    points = np.concatenate([vertices.reshape(-1, 3), vertices[0].mean(0, keepdims=True),
                             vertices[-1].mean(0, keepdims=True)])
    from .scores import outward, polydata_from_arrays

    return polydata_from_arrays(points, outward(points, tube_triangles(n, m)))


def _add_cell_array(mesh, name: str, values: np.ndarray) -> None:
    from vtkmodules.util.numpy_support import numpy_to_vtk

    array = numpy_to_vtk(np.ascontiguousarray(values), deep=True)
    array.SetName(name)
    mesh.GetCellData().AddArray(array)


def write_ribs_vtp(path, cage: RibCage) -> None:
    """``ribs.vtp``: all ribs merged, cell array ``rib`` (n left, 12 + n right), RAS mm."""
    from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter

    if not cage.meshes:
        raise GeometryError("the rib cage has no rib to write")
    writer = vtkXMLPolyDataWriter()
    writer.SetFileName(str(path))
    writer.SetInputData(cage.merged())
    if writer.Write() != 1:
        raise GeometryError(f"cannot write {path}")
