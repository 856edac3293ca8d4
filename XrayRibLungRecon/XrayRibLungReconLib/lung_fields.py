"""Lung-field segmentation in the PA radiograph (method.md section 3), and beyond.

The paper's steps, each a function: mean threshold; spine and lung seeds on the
middle row; threshold lowering until no dark path joins a seed to the border; border
clearing; Gaussian smoothing and re-threshold; the two largest regions; boundary
tracing from the top-most pixel with a vertex every ``rbar / 2``; normal-profile
refinement of the lower inner boundary. **Beyond** the paper, every boundary point
(not only the lower inner ones) is placed by its own intensity profile with a rule for
the part of the lung it faces (``place_boundary``; the apex rule in the top of each field only,
``boundary_classes``), notches narrower than 30 mm are then
closed (``close_notches``: hilar vessels and sharp cardiophrenic angles; never where the superior mediastinum
prior took pixels off) and the apices made convex
(``lung_field_priors.convex_apices``: the first rib and clavicle dent them), the lateral costophrenic recesses
followed down their dark valleys when asked (``lung_field_priors.costophrenic_recesses``, before the
closing; off by default), and images
finer than 1 mm are segmented on a 1 mm grid. The image is segmented after a rank transform (histogram
equalisation, ``rank_transform``), so the display contrast curve of the export (gamma, window) does not change the
result (step 1's mean threshold is then the mean rank, i.e. the median intensity; ``equalize=False`` runs the
paper's steps on the scaled intensities). Before the closing, the upper lung fields are
kept a minimum distance from the spine's centre line where the image is brighter than the lung of the same row
(``lung_field_priors.superior_mediastinum_prior``: the superior vena cava's shoulder). A marker
watershed on the gradient magnitude (``LungFieldParameters.edge_snap``) is kept as an option;
on the simulated sweep it made the profile placement worse, so it is off by default.

Lengths are in mm (converted with the pixel spacing) or in units of ``rbar``, the
mean rib spacing, so results do not depend on resolution. Before the ribs are
measured, ``rbar`` is estimated as ``TYPICAL_RIB_SPACING_MM`` (or from the image
height when the spacing is unknown).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from .errors import InputImageError, MaskError, ViewError
from .geometry import ImageFrame
from .radiograph import (
    PA,
    RIB_SPACINGS_PER_IMAGE_HEIGHT,
    TYPICAL_RIB_SPACING_MM,
    Radiograph,
    spacing_from_height,
    uniform_frame,
)

LEFT, RIGHT = 1, 2  # labels of the patient's left lung (image right) and right lung (image left)


@dataclass
class LungFieldParameters:
    """Parameters of lung-field segmentation; lengths in mm or in ``rbar`` units."""

    rbar_mm: float | None = None  # mean rib spacing; None = estimate (TYPICAL_RIB_SPACING_MM)
    presmooth_mm: float = 2.0  # Gaussian sigma before thresholding (noise)
    # beyond: segment the rank-transformed image (rank_transform): the result no longer depends on the display
    # contrast curve (54-setting sweep, mean accuracy at display gamma 0.8 / 1.3 / 2.0: 0.9788 / 0.9788 / 0.9772 before,
    # 0.9792 / 0.9792 / 0.9789 with it and the two rules below). False: the paper's steps on the scaled intensities
    equalize: bool = True
    threshold_step: float = 0.005  # threshold lowering step, fraction of the normalised range
    seed_row_fraction: float = 0.5  # the seed row, as a fraction of the image height
    min_seed_run_rbar: float = 0.4  # a dark run must be this wide to seed a lung
    smoothing_mm: float = 5.0  # step 5: Gaussian sigma of the mask smoothing
    edge_snap: bool = False  # beyond: watershed on the gradient first (measured: worse before profiles)
    edge_sigma_mm: float = 2.0  # gradient scale of the watershed
    edge_band_rbar: float = 0.6  # how far the watershed may move the boundary, in rbar
    vertex_spacing_rbar: float = 0.5  # step 6: one contour vertex every rbar / 2
    refine: bool = True  # step 7
    profile_length_rbar: float = 1.0  # half-length of each normal profile
    profile_sigma_mm: float = 1.0  # Gaussian smoothing of the profile
    edge_threshold: float = 0.005  # minimal intensity change per mm (normalised) to move a vertex
    paper_profile_length_rbar: float = 0.5  # the paper's refinement (step 7) keeps its own, shorter profiles
    paper_edge_threshold: float = 0.02  # and its own threshold (per mm), as tuned for the paper's stage
    profile_refine: bool = True  # beyond: place every boundary point by its own profile (see place_boundary)
    dense_spacing_mm: float = 2.0  # spacing of the boundary points placed by their profiles
    rise_fraction: float = 0.1  # a "first rise" is this share of the lung-to-outside contrast
    ramp_correction: float = 0.5  # share of the blur shift taken off at chest wall and apex (1: sharp steps stay)
    # beyond: the apex rule (the lung thins out upward) is used in the top share of each field's height only; lower,
    # an upward-facing border is a silhouette's lower edge (boundary_classes). On the sweep 0.25-0.4 gave the same
    # fields: it stops a corner of the first outline in the hilum from being pushed 20 mm into the mediastinum
    apex_extent: float = 0.4
    # beyond: the profiles stop this far from the image's edge, so an edge there (a collimator's bright band, a
    # label, the end of a crop) is not taken for the lung's. On a real CR (benchmark_real_radiograph.py) an apex
    # 25 mm below a 4 mm band at the top went up to the band with 8 mm; on the simulated sweep 12 mm changes nothing
    border_margin_mm: float = 12.0
    max_area_fraction: float = 0.7  # a "lung field" larger than this share of the image is refused
    working_spacing_mm: float | None = 1.0  # finer images are segmented at this spacing, then mapped back
    notch_closing_mm: float = 15.0  # beyond: close notches narrower than twice this radius (0 = off). 30 mm: the
    #   2D fields gained on 9 simulated settings (0.9786 / 0.9365 -> 0.9791 / 0.9385) and on medcv's real PA
    #   (0.943 / 0.918 -> 0.948 / 0.926), but the 3D lungs with nothing clicked lost up to 0.03 Dice and one setting's
    #   volume went from +11 to +20 % (the larger fields widen the support)
    # beyond: then the top of each lung field is made convex down to this depth (0 = off): the apex is a dome,
    # the first rib and the clavicle leave dents in it (lung_field_priors.convex_apices; 10-20 mm measured alike)
    apex_convex_mm: float = 15.0
    # beyond: the superior mediastinum prior (lung_field_priors); how far from the spine's centre line each
    # upper lung's medial border may be taken back where the image shows a shoulder (0 = off). On the right:
    # trachea half-width + paratracheal stripe + vena cava (about 10 + 4 + 20 mm) and margin for rotation;
    # the row's own image evidence decides within it (on the simulated sweep 40-55 mm gave the same fields)
    right_mediastinum_mm: float = 45.0
    # on the left, the aortic knob and the left subclavian artery: 20-35 mm from the spine's centre line in adults
    # (on the sweep 25-35 mm gave the same fields). The aorta is a dense silhouette, not a faint shoulder, so
    # stronger evidence is asked for there (left_mediastinum_evidence): the thin lung beside the spine is kept
    left_mediastinum_mm: float = 25.0
    mediastinum_extent: float = 0.4  # the top share of the lung-field height it applies to (above the hila)
    mediastinum_evidence: float = 0.05  # only pixels brighter than their row's lung by this share of the
    # row's spine-lung contrast, as one run from the medial border
    left_mediastinum_evidence: float = 0.1  # the same share on the left
    # beyond: each lateral costophrenic recess is followed down its dark valley for at most this length (0 = off;
    # lung_field_priors.costophrenic_recesses): the sulcus is a narrow wedge the profiles cut off. Off by default:
    # 40 mm raised the 2D scores by only +0.0002 accuracy / +0.0008 Dice over the 54-setting sweep, but the 3D lungs
    # take the PA field's rays below the dome as lung, so the sulcus pixels grew the lung behind and in front of the
    # dome: with nothing clicked, Dice 0.801 -> 0.792 at 1 mm, 0.780 -> 0.683 with display gamma 2 (right lung +9 %)
    costophrenic_recess_mm: float = 0.0
    # beyond: a lung field whose top lies more than this (mm, along the spine) below the other's gets the other's apex
    # mirrored (0 = off; lung_field_priors.symmetric_apices): on a real DX radiograph the clavicle and the first rib
    # hid one apex (medcv's chest.dcm, benchmark_real_fields.py). The reference CT's apices lie 15 mm apart, its
    # simulations' fields 13-20 mm: none is touched
    apex_symmetry_mm: float = 25.0

    def __post_init__(self):
        lengths = {"notch_closing_mm": self.notch_closing_mm, "right_mediastinum_mm": self.right_mediastinum_mm,
                   "left_mediastinum_mm": self.left_mediastinum_mm, "apex_convex_mm": self.apex_convex_mm,
                   "apex_symmetry_mm": self.apex_symmetry_mm,
                   "costophrenic_recess_mm": self.costophrenic_recess_mm, "border_margin_mm": self.border_margin_mm}
        for name, value in lengths.items():
            if not np.isfinite(value) or value < 0:
                raise InputImageError(f"{name} must be a length >= 0 mm, got {value}")
        shares = {"mediastinum_extent": self.mediastinum_extent, "mediastinum_evidence": self.mediastinum_evidence,
                  "apex_extent": self.apex_extent,
                  "left_mediastinum_evidence": self.left_mediastinum_evidence}
        for name, value in shares.items():
            if not np.isfinite(value) or not 0 <= value <= 1:
                raise InputImageError(f"{name} must be a share between 0 and 1, got {value}")


@dataclass
class LungFieldResult:
    """Lung fields of a PA image: labelled mask, discretized contours and every stage."""

    labels: np.ndarray  # uint8 (rows, cols): 0 background, LEFT (1), RIGHT (2)
    contours_px: dict[str, np.ndarray]  # 'left'/'right' -> (N, 2) vertices (row, col), closed, top-most first
    stages: dict[str, np.ndarray] = field(default_factory=dict)  # stage name -> bool mask
    rbar_px: float = 0.0
    rbar_source: str = ""
    thresholds: dict[str, float] = field(default_factory=dict)  # on the normalised image (ranks when equalized)
    seeds_px: dict[str, tuple[int, int]] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @property
    def mask(self) -> np.ndarray:
        return self.labels > 0

    def contours_mm(self, frame: ImageFrame) -> dict[str, np.ndarray]:
        """Contour vertices as RAS points (mm) on the PA image's plane of ``frame``."""
        return {side: frame.pa_pixel_to_ras(v[:, 0], v[:, 1]) for side, v in self.contours_px.items()}


# --- step 0: units -------------------------------------------------------------------

def estimate_rbar_px(radiograph: Radiograph, rbar_mm: float | None = None) -> tuple[float, str]:
    """The rib spacing ``rbar`` in pixels before the ribs are measured, and how it was found."""
    spacing = float(np.mean(radiograph.spacing_mm))
    if rbar_mm is not None:
        return rbar_mm / spacing, f"given: {rbar_mm:g} mm"
    if _spacing_guessed(radiograph):
        rbar = radiograph.shape[0] / RIB_SPACINGS_PER_IMAGE_HEIGHT
        return rbar, f"estimated from the image height (no pixel spacing): {rbar:.1f} px"
    return TYPICAL_RIB_SPACING_MM / spacing, f"estimated: typical adult rib spacing {TYPICAL_RIB_SPACING_MM:g} mm"


def normalize_intensity(pixels: np.ndarray, equalize: bool = False) -> np.ndarray:
    """Scale to [0, 1] between the 0.5th and 99.5th percentiles (robust to text and borders); with ``equalize``,
    then replace each value by its rank (``rank_transform``)."""
    low, high = np.percentile(pixels, [0.5, 99.5])
    if high <= low:
        raise InputImageError("the PA image has no contrast (it is blank)")
    scaled = np.clip((pixels.astype(np.float32) - low) / (high - low), 0.0, 1.0)
    return rank_transform(scaled) if equalize else scaled


def rank_transform(image: np.ndarray) -> np.ndarray:
    """Each pixel's mid-rank among all pixels, in [0, 1] (histogram equalisation).

    Any increasing contrast curve (display gamma, window, film response) gives the same ranks, so the
    shares of the lung-to-surroundings contrast the later steps use mean the same on every such curve.
    Ties (8-bit images) take the middle of their ranks.
    """
    values = image.ravel()
    ordered = np.sort(values)
    below = np.searchsorted(ordered, values, side="left")
    up_to = np.searchsorted(ordered, values, side="right")
    return ((below + up_to - 1) / (2.0 * max(values.size - 1, 1))).reshape(image.shape).astype(np.float32)


# --- steps 1-5 -------------------------------------------------------------------------

def mean_threshold(image: np.ndarray, frame: np.ndarray | None = None) -> float:
    """Step 1: the image's mean intensity; darker pixels are lung candidates. ``frame`` (bool, the image's shape):
    pixels left out of the mean (``uniform_frame``: padding would draw it below the lungs)."""
    if frame is None or not frame.any() or frame.all():
        return float(image.mean())
    return float(image[~frame].mean())


def _runs(values: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of the runs of True in a 1D boolean array."""
    padded = np.concatenate([[False], values, [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return list(zip(edges[::2], edges[1::2]))


def find_seeds(image: np.ndarray, threshold: float, row: int, min_run_px: float):
    """Step 2: on ``row``, the bright run nearest the centre is the spine; the dark runs
    left and right of it are seeds inside the two lungs (the widest on each side, at the
    darkest pixel of its half next to the spine, so neither a narrow gap beside the spine or
    heart nor the air outside the body is taken).

    Returns ``{'spine': (row, col), 'right': (row, col), 'left': (row, col)}`` (the
    patient's right lung is on the image's left) or ``None`` if the row does not cross
    a spine flanked by two lungs.
    """
    dark = image[row] < threshold
    centre = image.shape[1] / 2
    bright = [run for run in _runs(~dark) if run[0] > 0 and run[1] < image.shape[1]]
    dark_runs = [run for run in _runs(dark) if run[1] - run[0] >= min_run_px]
    if not bright or len(dark_runs) < 2:
        return None
    spine = min(bright, key=lambda run: abs((run[0] + run[1]) / 2 - centre))
    left_of = [run for run in dark_runs if run[1] <= spine[0]]
    right_of = [run for run in dark_runs if run[0] >= spine[1]]
    if not left_of or not right_of:
        return None
    width = image.shape[1]

    def lung_run(runs):
        """The widest dark run not reaching the image's side (that is air outside the body);
        if every run reaches it (lung and air merged), the widest one."""
        inner = [run for run in runs if run[0] > 0 and run[1] < width]
        return max(inner or runs, key=lambda run: run[1] - run[0])

    def darkest(run, toward_spine_at_end):
        """The darkest pixel of the run's half next to the spine (air outside lies at the far end)."""
        middle = (run[0] + run[1]) // 2
        start, stop = (middle, run[1]) if toward_spine_at_end else (run[0], middle + 1)
        return (row, int(start + np.argmin(image[row, start:stop])))

    return {"spine": (row, int((spine[0] + spine[1]) // 2)),
            "right": darkest(lung_run(left_of), True), "left": darkest(lung_run(right_of), False)}


def seeds_on_middle_rows(image: np.ndarray, threshold: float, params: LungFieldParameters, rbar_px: float):
    """Step 2 on the middle row, or on the nearest row (within the central third) that works."""
    rows = image.shape[0]
    start = int(round(params.seed_row_fraction * (rows - 1)))
    offsets = sorted(range(-rows // 6, rows // 6 + 1), key=abs)
    for offset in offsets[:: max(1, int(rbar_px // 4))]:
        seeds = find_seeds(image, threshold, start + offset, params.min_seed_run_rbar * rbar_px)
        if seeds is not None:
            return seeds
    raise InputImageError(
        "the seed rows do not cross a bright spine between two dark lungs: is this a PA chest image "
        "(not a lateral, not inverted, not blank)?"
    )


EDGES = ("top", "bottom", "left", "right")


def _edge_labels(labels: np.ndarray, edges=EDGES) -> np.ndarray:
    """The labels on the given image ``edges``."""
    lines = {"top": labels[0], "bottom": labels[-1], "left": labels[:, 0], "right": labels[:, -1]}
    return np.concatenate([lines[edge] for edge in edges])


def _touches_border(dark: np.ndarray, seed, edges=EDGES) -> bool:
    labels, _ = ndimage.label(dark)
    value = labels[seed]
    if value == 0:
        return False
    return bool(np.any(_edge_labels(labels, edges) == value))


def lower_threshold(image: np.ndarray, threshold: float, seeds: dict, step: float, edges=EDGES) -> float:
    """Step 3: lower the threshold until no dark path joins either lung seed to the border (its ``edges``).

    Lowering only shrinks the dark set, so the first enclosing threshold is found by
    bisection on the grid of ``step``. Raises ``MaskError`` if no threshold above a
    seed's own intensity encloses it.
    """
    lung_seeds = [seeds["left"], seeds["right"]]
    floor = max(float(image[s]) for s in lung_seeds) + step

    def enclosed(t):
        dark = image < t
        return not any(_touches_border(dark, s, edges) for s in lung_seeds)

    if enclosed(threshold):
        return threshold
    if not enclosed(floor):
        raise MaskError("a lung seed stays connected to the image border at every threshold: "
                        "the lungs cannot be separated from the outside of the body")
    high, low = threshold, floor  # not enclosed at high, enclosed at low
    while high - low > step:
        middle = 0.5 * (high + low)
        if enclosed(middle):
            low = middle
        else:
            high = middle
    return low


def lowered_threshold_and_edges(image: np.ndarray, threshold: float, seeds: dict, step: float):
    """``(lowered threshold, edges, warning)``: step 3 on the whole border, or, when the lungs reach the image's
    top (the apices cut off by the field of view: they stay joined to the top at every threshold), on the other
    three edges with a warning; the top is then not taken as outside the body in step 4."""
    try:
        return lower_threshold(image, threshold, seeds, step), EDGES, None
    except MaskError:
        sides = ("bottom", "left", "right")
        lowered = lower_threshold(image, threshold, seeds, step, sides)  # raises the same error if still joined
        return lowered, sides, ("the lung fields reach the PA image's top edge (the apices are cut off by the "
                                "field of view): their tops are the image's edge")


def clear_border(dark: np.ndarray, edges=EDGES) -> np.ndarray:
    """Step 4: dark regions connected to the image border (its ``edges``) become bright."""
    labels, _ = ndimage.label(dark)
    border = np.unique(_edge_labels(labels, edges))
    return dark & ~np.isin(labels, border[border > 0])


def smooth_mask(mask: np.ndarray, sigma_px: float) -> np.ndarray:
    """Step 5a: Gaussian blur of the mask, threshold again at one half (smooth borders, no specks)."""
    return ndimage.gaussian_filter(mask.astype(np.float32), sigma_px) > 0.5


def two_largest_regions(mask: np.ndarray, seeds: dict | None = None) -> np.ndarray:
    """Step 5b: the two largest dark regions, labelled LEFT (image right) and RIGHT (image left).

    Where seeds are given, the regions holding them are taken first.
    """
    labels, count = ndimage.label(mask)
    if count < 2:
        raise MaskError(f"found {count} lung region(s), need two: is this a PA chest image "
                        "(not a lateral, not inverted, not blank)?")
    sizes = ndimage.sum_labels(np.ones_like(labels), labels, np.arange(1, count + 1))
    order = list(np.argsort(sizes)[::-1] + 1)
    chosen = []
    for key in ("left", "right"):
        if seeds and labels[seeds[key]] > 0 and labels[seeds[key]] not in chosen:
            chosen.append(labels[seeds[key]])
    for value in order:
        if len(chosen) == 2:
            break
        if value not in chosen:
            chosen.append(value)
    out = np.zeros(mask.shape, np.uint8)
    columns = [np.nonzero(labels == v)[1].mean() for v in chosen]
    left_value, right_value = (chosen[0], chosen[1]) if columns[0] > columns[1] else (chosen[1], chosen[0])
    out[labels == left_value] = LEFT
    out[labels == right_value] = RIGHT
    return out


# --- beyond: edge snapping -----------------------------------------------------------------

def snap_to_edges(image: np.ndarray, labels: np.ndarray, sigma_px: float, band_px: float) -> np.ndarray:
    """Move each lung's boundary to the strongest nearby edge (marker-based watershed).

    Markers: each lung eroded by ``band_px``; background: everything farther than
    ``band_px`` from both lungs. The watershed of the gradient magnitude between them
    places the boundary on the steepest intensity change, as a radiologist would.
    """
    from skimage.segmentation import watershed

    gradient = ndimage.gaussian_gradient_magnitude(image.astype(np.float32), sigma_px)
    markers = np.zeros(labels.shape, np.int32)
    lungs = labels > 0
    outside = ndimage.distance_transform_edt(~lungs) > band_px
    markers[outside] = 3
    for value in (LEFT, RIGHT):
        region = labels == value
        core = ndimage.distance_transform_edt(region) > band_px
        if not core.any():
            core = ndimage.binary_erosion(region, iterations=1) | (region & ~ndimage.binary_erosion(region))
        markers[core] = value
    result = watershed(gradient, markers)
    out = np.where(result == 3, 0, result).astype(np.uint8)
    for value in (LEFT, RIGHT):  # one filled region per lung
        region = ndimage.binary_fill_holes(out == value)
        lab, count = ndimage.label(region)
        if count > 1:
            sizes = ndimage.sum_labels(region, lab, np.arange(1, count + 1))
            region = lab == (1 + int(np.argmax(sizes)))
        out[out == value] = 0
        out[region] = value
    return out


# --- steps 6-7 ------------------------------------------------------------------------------

def trace_contour(region: np.ndarray, vertex_spacing_px: float) -> np.ndarray:
    """Step 6: the region's boundary from its top-most point, one vertex every ``vertex_spacing_px``.

    Returns (N, 2) vertices (row, col) of a closed polygon (the last vertex is not repeated).
    """
    from skimage import measure

    padded = np.pad(region.astype(np.float32), 1)
    contours = measure.find_contours(padded, 0.5)
    if not contours:
        raise MaskError("a lung region has no boundary (empty mask)")
    contour = max(contours, key=len)[:-1] - 1.0
    start = int(np.argmin(contour[:, 0] + 1e-6 * contour[:, 1]))
    contour = np.roll(contour, -start, axis=0)
    closed = np.vstack([contour, contour[:1]])
    lengths = np.r_[0.0, np.cumsum(np.hypot(*np.diff(closed, axis=0).T))]
    count = max(8, int(round(lengths[-1] / max(vertex_spacing_px, 1.0))))
    positions = np.linspace(0.0, lengths[-1], count, endpoint=False)
    return np.stack([np.interp(positions, lengths, closed[:, 0]), np.interp(positions, lengths, closed[:, 1])], 1)


def polygon_mask(vertices: np.ndarray, shape) -> np.ndarray:
    """Rasterize a closed polygon of (row, col) vertices: the pixels whose centres (integer coordinates) lie
    inside it, so a region's traced contour (on its pixel edges) gives the region back, unshifted."""
    from skimage.draw import polygon

    mask = np.zeros(shape, bool)
    rr, cc = polygon(vertices[:, 0], vertices[:, 1], shape)
    mask[rr, cc] = True
    return mask


def lower_inner_vertices(vertices: np.ndarray, side: str) -> np.ndarray:
    """Indices of the vertices on the lower inner boundary (diaphragm and heart border):
    below the region's mid-height and on its medial half or its bottom."""
    rows, cols = vertices[:, 0], vertices[:, 1]
    mid_row = 0.5 * (rows.min() + rows.max())
    mid_col = 0.5 * (cols.min() + cols.max())
    medial = cols <= mid_col if side == "left" else cols >= mid_col
    bottom = rows >= rows.min() + 0.8 * (rows.max() - rows.min())
    return np.flatnonzero((rows >= mid_row) & (medial | bottom))


def refine_vertices(image: np.ndarray, vertices: np.ndarray, indices, length_px: float, sigma_px: float,
                    threshold: float) -> np.ndarray:
    """Step 7: move each chosen vertex along its boundary normal to the largest intensity change.

    The profile is sampled on a Bresenham line through the vertex (``length_px`` each
    side), smoothed with a Gaussian of ``sigma_px``, differentiated; the vertex moves to
    the largest rise from lung (dark, inside) to the outside (bright) if that rise per
    pixel exceeds ``threshold``.
    """
    from skimage.draw import line

    refined = vertices.copy()
    count = len(vertices)
    area = 0.5 * np.sum(vertices[:, 1] * np.roll(vertices[:, 0], -1) - np.roll(vertices[:, 1], -1) * vertices[:, 0])
    orientation = 1.0 if area > 0 else -1.0
    rows, cols = image.shape
    for index in indices:
        before, after = vertices[(index - 1) % count], vertices[(index + 1) % count]
        tangent = after - before
        norm = np.hypot(*tangent)
        if norm == 0:
            continue
        normal = orientation * np.array([tangent[1], -tangent[0]]) / norm  # points outward
        start = np.round(vertices[index] - length_px * normal).astype(int)
        stop = np.round(vertices[index] + length_px * normal).astype(int)
        rr, cc = line(start[0], start[1], stop[0], stop[1])
        inside = (rr >= 0) & (rr < rows) & (cc >= 0) & (cc < cols)
        if inside.sum() < 5:
            continue
        rr, cc = rr[inside], cc[inside]
        profile = ndimage.gaussian_filter1d(image[rr, cc].astype(np.float64), max(sigma_px, 0.5))
        rise = np.gradient(profile)
        direction = np.array([rr[-1] - rr[0], cc[-1] - cc[0]], float)
        if direction @ normal < 0:
            rise = -rise[::-1]
            rr, cc = rr[::-1], cc[::-1]
        best = int(np.argmax(rise))
        if rise[best] > threshold:
            refined[index] = (rr[best], cc[best])
    return refined


# --- beyond: every boundary point placed by its own profile -------------------------------------

def outward_normals(vertices: np.ndarray, region: np.ndarray) -> np.ndarray:
    """Unit normals (row, col) of a closed contour, pointing out of ``region``."""
    tangent = np.roll(vertices, -1, axis=0) - np.roll(vertices, 1, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True) + 1e-12
    normals = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)
    probe = np.clip(np.round(vertices + 2.0 * normals).astype(int), 0, np.array(region.shape) - 1)
    if region[probe[:, 0], probe[:, 1]].mean() > 0.5:
        normals = -normals
    return normals


def boundary_classes(normals: np.ndarray, side: str, rows: np.ndarray | None = None,
                     apex_extent: float = 1.0) -> np.ndarray:
    """Where each boundary point faces: 'lateral' (chest wall), 'medial' (mediastinum), 'up' (apex)
    or 'down' (diaphragm), from its outward normal. The patient's left lung is on the image's right.

    Given the points' ``rows`` (px), an upward-facing point is the apex only in the top ``apex_extent`` of their
    height; lower down it faces a silhouette from below (the lower edge of a hilar vessel or of a notch into the
    mediastinum: the lung does not thin out upward there) and is classed 'medial'.
    """
    toward_centre = normals[:, 1] * (-1.0 if side == "left" else 1.0)
    kinds = np.where(toward_centre > 0.6, "medial", np.where(toward_centre < -0.6, "lateral",
                     np.where(normals[:, 0] < 0, "up", "down")))
    if rows is not None and rows.size:
        below_apex = rows > rows.min() + apex_extent * (rows.max() - rows.min())
        kinds = np.where((kinds == "up") & below_apex, "medial", kinds)
    return kinds


def place_boundary(profile: np.ndarray, offsets: np.ndarray, kind: str, rise_fraction: float, min_rise: float,
                   blur_px: float = 0.0, ramp_correction: float = 1.0):
    """Where the lung ends on one outward intensity profile (dark lung inside, bright outside).

    - chest wall and apex ('lateral', 'up'): the lung thins out to nothing, so it ends
      where the rise ends (the top of the ramp);
    - mediastinum and diaphragm ('medial', 'down'): silhouettes, so the lung ends
      where the intensity first rises above the lung's own level by ``rise_fraction``
      of the lung-to-outside contrast (lung level: median of the inner half of the
      profile; outside level: median of its outer half, so a single bright spot at the
      profile's end, a vertebra or a rib, does not raise it).
    ``blur_px`` is the Gaussian sigma the profile was smoothed with: on a blurred sharp
    step the rise falls to 25 % of its peak 1.67 sigma past the edge and the intensity
    passes ``rise_fraction`` (10 %) of the step 1.28 sigma before it; both are taken off
    so that a sharp edge stays where it is. At the chest wall and apex only
    ``ramp_correction`` of the ramp-end shift is taken off: there the lung edge is a real
    ramp, not a blurred step. Returns the offset (pixels along the normal) or ``None``
    when there is no edge.
    """
    from scipy.special import erfinv

    ramp_end = 1.665 * blur_px * ramp_correction
    first_rise = -np.sqrt(2.0) * erfinv(2.0 * rise_fraction - 1.0) * blur_px
    rise = np.gradient(profile, offsets)  # per pixel
    steepest = int(np.argmax(rise))
    if rise[steepest] < min_rise:
        return None
    if kind in ("lateral", "up"):
        end = steepest
        while end < len(rise) - 1 and rise[end] > 0.25 * rise[steepest]:
            end += 1
        return max(offsets[steepest], offsets[end] - ramp_end)
    deep = offsets < 0.5 * offsets[0]
    lung = float(np.median(profile[deep])) if deep.any() else float(profile[0])
    level = lung + max(rise_fraction * (float(np.median(profile[offsets > 0.5 * offsets[-1]])) - lung), min_rise)
    above = np.flatnonzero((profile > level) & (offsets > 0.5 * offsets[0]))
    if not above.size:
        return offsets[steepest]
    return min(offsets[steepest], offsets[above[0]] + first_rise)


def refine_by_profiles(image: np.ndarray, region: np.ndarray, side: str, spacing_px: float, length_px: float,
                       sigma_px: float, rise_fraction: float, min_rise: float, presmooth_px: float = 0.0,
                       ramp_correction: float = 1.0, apex_extent: float = 1.0, border_px: float = 0.0) -> np.ndarray:
    """Place every boundary point of ``region`` by its profile (``place_boundary``, the kinds from
    ``boundary_classes`` with ``apex_extent``; each profile stopped ``border_px`` from the image's edge,
    ``stopped_at_border``); the moves are median-filtered along the contour so a stray edge cannot pull one point
    away."""
    from skimage import measure

    contours = measure.find_contours(np.pad(region.astype(np.float32), 1), 0.5)
    if not contours:
        raise MaskError(f"the {side} lung region is empty")
    vertices = max(contours, key=len)[:-1] - 1.0
    vertices = vertices[:: max(1, int(round(spacing_px)))]
    normals = outward_normals(vertices, region)
    kinds = boundary_classes(normals, side, vertices[:, 0], apex_extent)
    offsets = np.arange(-length_px, length_px + 0.5, 0.5)
    smooth = ndimage.gaussian_filter(image.astype(np.float32), sigma_px)
    points = vertices[:, None, :] + offsets[None, :, None] * normals[:, None, :]
    profiles = ndimage.map_coordinates(smooth, [points[..., 0], points[..., 1]], order=1, mode="nearest")
    if border_px > 0:
        profiles = stopped_at_border(profiles, points, image.shape, border_px, int(np.argmin(np.abs(offsets))))
    blur_px = float(np.hypot(sigma_px, presmooth_px))  # the image was smoothed before, too
    moves = np.zeros(len(vertices))
    for index, (profile, kind) in enumerate(zip(profiles, kinds)):
        found = place_boundary(profile, offsets, kind, rise_fraction, min_rise, blur_px, ramp_correction)
        moves[index] = 0.0 if found is None else found
    moves = ndimage.median_filter(moves, size=5, mode="wrap")
    return polygon_mask(vertices + moves[:, None] * normals, image.shape)


def stopped_at_border(profiles: np.ndarray, points: np.ndarray, shape, border_px: float, centre: int) -> np.ndarray:
    """``profiles`` (one per row, sampled at ``points`` (row, col) px) held at their last value before they come
    within ``border_px`` of the image's edge, both ways from the sample ``centre`` (the boundary point)."""
    rows, cols = points[..., 0], points[..., 1]
    near = ((rows < border_px) | (cols < border_px) | (rows > shape[0] - 1 - border_px)
            | (cols > shape[1] - 1 - border_px))
    index = np.arange(profiles.shape[1])[None, :]
    outward = np.where(near & (index >= centre), index, profiles.shape[1])
    first_out = np.minimum.accumulate(outward, axis=1)  # the first near sample at or before each, outward
    inward = np.where(near & (index <= centre), index, -1)
    first_in = np.maximum.accumulate(inward[:, ::-1], axis=1)[:, ::-1]  # the first near one at or after, inward
    hold_out = np.maximum(first_out - 1, centre)
    hold_in = np.minimum(first_in + 1, centre)
    taken = np.where(index > hold_out, hold_out, np.where(index < hold_in, hold_in, index))
    return np.take_along_axis(profiles, taken, axis=1)


def fill_holes(labels: np.ndarray) -> np.ndarray:
    """Each lung's holes filled: a lung field is one outline, a radiologist draws none (the superior mediastinum
    prior can leave an island behind)."""
    out = labels.copy()
    for value in (LEFT, RIGHT):
        out[ndimage.binary_fill_holes(labels == value) & (labels == 0)] = value
    return out


# --- beyond: notches closed -------------------------------------------------------------------

def close_notches(labels: np.ndarray, radius_px: float, keep_free: np.ndarray | None = None) -> np.ndarray:
    """Each lung closed with a disk of ``radius_px``: notches narrower than its diameter are filled.

    A radiologist's lung field is one smooth outline: hilar vessels, a rib or a vessel
    crossing the border leave bright bumps that the profiles take for the border, and sharp
    cardiophrenic angles get cut. Closing fills such notches but keeps convex tips (the
    costophrenic angles) and shapes wider than the disk (the heart, the diaphragm dome).
    Computed with distance transforms, so the cost does not grow with the radius. A lung
    never takes the other lung's pixels, nor a ``keep_free`` pixel (bool mask; the superior mediastinum the prior
    took off is a notch of the image evidence, not of the outline).
    """
    out = labels.copy()
    pad = int(np.ceil(radius_px)) + 2
    for value in (LEFT, RIGHT):
        region = np.pad(labels == value, pad)
        dilated = ndimage.distance_transform_edt(~region) <= radius_px
        closed = ndimage.distance_transform_edt(dilated) > radius_px
        closed = ndimage.binary_fill_holes(closed | region)[pad:-pad, pad:-pad]
        added = closed & (labels == 0)
        out[added if keep_free is None else added & ~keep_free] = value
    return out


# --- the whole stage ---------------------------------------------------------------------------

MIN_LUNG_AREA_FRACTION = 0.02  # each lung field covers at least this share of a PA chest image
MIN_LUNG_CONTRAST = 0.08  # lungs are darker than their surroundings by this share of the range
MAX_HEIGHT_RATIO = 2.0  # the two lung fields' heights differ by less than this factor
MAX_APEX_OFFSET = 0.3  # their tops lie closer than this share of the taller one's height (apices side by side;
#   PA apices 0-0.16 apart on 70 simulated and perturbed images and a real CR, laterals given as the PA 0.36-0.68)


def lung_contrast(image: np.ndarray, lungs: np.ndarray, ring_px: int) -> float:
    """Median intensity of a ``ring_px`` (at least 2) ring around ``lungs`` minus the lungs' median intensity."""
    ring = ndimage.binary_dilation(lungs, iterations=max(2, ring_px)) & ~lungs
    return float(np.median(image[ring]) - np.median(image[lungs]))


def check_plausible(image: np.ndarray, labels: np.ndarray, params: LungFieldParameters, rbar_px: float) -> None:
    """Raise ``MaskError`` naming the problem when the result cannot be two lung fields."""
    area = float((labels > 0).mean())
    if area > params.max_area_fraction:
        raise MaskError(f"the lung fields cover {100 * area:.0f} % of the image: not a plausible PA chest image")
    heights, tops = [], []
    for value, side in ((LEFT, "left"), (RIGHT, "right")):
        region = labels == value
        if region.mean() < MIN_LUNG_AREA_FRACTION:
            raise MaskError(f"the {side} lung field covers {100 * region.mean():.1f} % of the image: "
                            "no second lung found (a lateral image, an inverted or blank image?)")
        rows = np.flatnonzero(region.any(axis=1))
        heights.append(rows[-1] - rows[0] + 1)
        tops.append(rows[0])
    if max(heights) > MAX_HEIGHT_RATIO * min(heights):
        raise MaskError(f"the two lung fields are {heights[0]} and {heights[1]} px high: not a pair of lungs")
    apart = abs(tops[0] - tops[1]) / max(heights)
    if apart > MAX_APEX_OFFSET:
        raise ViewError(f"the two dark regions' tops are {abs(tops[0] - tops[1])} px apart, {100 * apart:.0f} % of the "
                        "taller one's height: not two lungs side by side (a lateral image given as the PA? in a "
                        "lateral view the spaces behind the sternum and behind the heart look like two lungs)")
    contrast = lung_contrast(image, labels > 0, int(0.5 * rbar_px))
    if contrast < MIN_LUNG_CONTRAST:
        raise MaskError(f"the lung fields are hardly darker than their surroundings (contrast {contrast:.2f}): "
                        "not a PA chest image, or an inverted one")


def trace_lung_contours(labels: np.ndarray, vertex_px: float) -> dict[str, np.ndarray]:
    """Both lungs' traced contours (``trace_contour``) of ``labels``."""
    return {side: trace_contour(labels == value, vertex_px) for side, value in (("left", LEFT), ("right", RIGHT))}


def _polygons(contours: dict, shape) -> np.ndarray:
    out = np.zeros(shape, np.uint8)
    for side, value in (("left", LEFT), ("right", RIGHT)):
        out[polygon_mask(contours[side], shape) & (out == 0)] = value
    return out


def segment_lung_fields(radiograph: Radiograph, params: LungFieldParameters | None = None,
                        progress=None) -> LungFieldResult:
    """Segment both lung fields of a PA radiograph (method.md section 3, and beyond it)."""
    params = params or LungFieldParameters()
    report = progress or (lambda fraction, message: None)
    if radiograph.view != PA:
        raise InputImageError(f"lung fields are segmented on the PA image, got a {radiograph.view} image")
    if _spacing_guessed(radiograph) and params.rbar_mm is None:
        return _with_spacing_from_height(radiograph, params, progress)
    spacing = float(np.mean(radiograph.spacing_mm))
    if params.working_spacing_mm and spacing < 0.95 * params.working_spacing_mm:
        return _at_working_spacing(radiograph, params, progress)
    rbar_px, rbar_source = estimate_rbar_px(radiograph, params.rbar_mm)
    image = unsmoothed = normalize_intensity(radiograph.pixels, params.equalize)
    if params.presmooth_mm > 0:
        image = ndimage.gaussian_filter(image, params.presmooth_mm / spacing)
    report(0.1, "mean threshold and seeds")
    threshold = mean_threshold(image, uniform_frame(radiograph.pixels))
    seeds = seeds_on_middle_rows(image, threshold, params, rbar_px)
    report(0.25, "lowering the threshold")
    lowered, edges, cut_off = lowered_threshold_and_edges(image, threshold, seeds, params.threshold_step)
    dark = clear_border(image < lowered, edges)
    report(0.4, "smoothing")
    smoothed = smooth_mask(dark, params.smoothing_mm / spacing)
    initial = two_largest_regions(smoothed, seeds)
    stages = {"initial": initial > 0}
    vertex_px = params.vertex_spacing_rbar * rbar_px
    length_px = params.profile_length_rbar * rbar_px
    sigma_px = params.profile_sigma_mm / spacing
    min_rise = params.edge_threshold * spacing

    report(0.5, "the paper's discretization and refinement")
    paper_contours = trace_lung_contours(initial, vertex_px)
    stages["paper_discretized"] = _polygons(paper_contours, image.shape) > 0
    paper_length_px = params.paper_profile_length_rbar * rbar_px
    paper_min_rise = params.paper_edge_threshold * spacing
    refined_contours = {side: refine_vertices(image, v, lower_inner_vertices(v, side),
                                              paper_length_px, sigma_px, paper_min_rise)
                        for side, v in paper_contours.items()}
    stages["paper_refined"] = _polygons(refined_contours, image.shape) > 0
    labels = initial
    if params.edge_snap:
        report(0.6, "snapping to edges")
        labels = snap_to_edges(image, initial, params.edge_sigma_mm / spacing, params.edge_band_rbar * rbar_px)
        stages["edges"] = labels > 0
    report(0.7, "tracing the contours")
    contours = trace_lung_contours(labels, vertex_px)
    discretized = _polygons(contours, image.shape)
    stages["discretized"] = discretized > 0
    final = discretized
    if params.refine and params.profile_refine:
        report(0.85, "placing the boundary by its profiles")
        final = np.zeros(image.shape, np.uint8)
        for side, value in (("left", LEFT), ("right", RIGHT)):
            region = refine_by_profiles(image, labels == value, side, params.dense_spacing_mm / spacing, length_px,
                                        sigma_px, params.rise_fraction, min_rise, params.presmooth_mm / spacing,
                                        params.ramp_correction, params.apex_extent,
                                        params.border_margin_mm / spacing)
            final[region & (final == 0)] = value
        contours = trace_lung_contours(final, vertex_px)
        stages["refined"] = final > 0
    elif params.refine:
        contours = {side: refine_vertices(image, v, lower_inner_vertices(v, side), length_px,
                                          sigma_px, min_rise) for side, v in contours.items()}
        final = _polygons(contours, image.shape)
        stages["refined"] = final > 0
    taken_off = None  # the pixels the superior mediastinum prior takes off: closing does not bring them back
    outlined = final  # the labels ``contours`` were traced on
    if params.right_mediastinum_mm > 0 or params.left_mediastinum_mm > 0:
        from .lung_field_priors import superior_mediastinum_prior

        report(0.9, "keeping the superior mediastinum free")
        before_prior = final
        final = superior_mediastinum_prior(unsmoothed, final, spacing, params.right_mediastinum_mm,
                                           params.left_mediastinum_mm, params.mediastinum_extent,
                                           params.mediastinum_evidence, params.left_mediastinum_evidence)
        taken_off = (before_prior > 0) & (final == 0)
        stages["mediastinum"] = final > 0
    prior_warnings = []
    if (params.notch_closing_mm > 0 or params.apex_convex_mm > 0 or params.costophrenic_recess_mm > 0
            or params.apex_symmetry_mm > 0):
        from .lung_field_priors import convex_apices, costophrenic_recesses, symmetric_apices

        report(0.95, "following the costophrenic recesses, closing notches of the lung outlines")
        final = costophrenic_recesses(unsmoothed, final, spacing, params.costophrenic_recess_mm)
        if params.notch_closing_mm > 0:
            final = close_notches(final, params.notch_closing_mm / spacing, taken_off)
        final = convex_apices(final, params.apex_convex_mm / spacing)
        final, completed = symmetric_apices(unsmoothed, final, spacing, params.apex_symmetry_mm, MAX_APEX_OFFSET)
        if completed:
            prior_warnings.append(completed)
        stages["closed"] = final > 0
    filled = fill_holes(final)
    if (filled != final).any():
        final = filled
        last = list(stages)[-1]
        stages[last] = final > 0
    if final is not outlined:  # a prior or the hole filling changed the labels: outline them again
        contours = trace_lung_contours(final, vertex_px)
    check_plausible(image, final, params, rbar_px)
    report(1.0, "lung fields done")
    return LungFieldResult(final, contours, stages, rbar_px, rbar_source,
                           {"mean": threshold, "lowered": lowered}, seeds,
                           list(radiograph.warnings) + ([cut_off] if cut_off else []) + prior_warnings)


def _spacing_guessed(radiograph: Radiograph) -> bool:
    return any("no pixel spacing" in warning for warning in radiograph.warnings)


def _with_spacing_from_height(radiograph: Radiograph, params: LungFieldParameters, progress) -> LungFieldResult:
    """An image without pixel spacing (PNG/JPEG): take the spacing that makes it
    ``RIB_SPACINGS_PER_IMAGE_HEIGHT`` typical rib spacings high, so that every length in mm
    means what it says (``radiograph.spacing_from_height``, as the loader guessed it), then map the result back to
    the image's pixels."""
    from dataclasses import replace

    estimated = spacing_from_height(radiograph.pixels)
    warnings = [w for w in radiograph.warnings if "no pixel spacing" not in w]
    scaled = replace(radiograph, spacing_mm=(estimated, estimated), warnings=warnings)
    result = segment_lung_fields(scaled, params, progress)
    result.rbar_source = (f"estimated from the image height (no pixel spacing, taken as {estimated:.2f} mm): "
                          f"{result.rbar_px:.1f} px")
    result.warnings = list(radiograph.warnings) + [w for w in result.warnings if w not in scaled.warnings]
    return result


def _at_working_spacing(radiograph: Radiograph, params: LungFieldParameters, progress) -> LungFieldResult:
    """Segment a fine image at ``params.working_spacing_mm`` and map the result back to its pixels.

    Lung borders are smooth on the millimetre scale, so a 1 mm working grid loses
    little and makes a 2048 px image as fast as a 350 px one.
    """
    from dataclasses import replace

    coarse = radiograph.resampled(params.working_spacing_mm)
    coarse.warnings = list(radiograph.warnings)
    result = segment_lung_fields(coarse, replace(params, working_spacing_mm=None), progress)
    factor = params.working_spacing_mm / float(np.mean(radiograph.spacing_mm))
    return _mapped_back(result, coarse.shape, radiograph.shape, factor)


def _mapped_back(result: LungFieldResult, coarse_shape, shape, factor: float) -> LungFieldResult:
    """A result on a coarse grid mapped to the fine grid (``factor`` fine pixels per coarse one)."""
    rows = np.clip(((np.arange(shape[0]) + 0.5) / factor).astype(int), 0, coarse_shape[0] - 1)
    cols = np.clip(((np.arange(shape[1]) + 0.5) / factor).astype(int), 0, coarse_shape[1] - 1)

    def back(mask):  # nearest coarse pixel of each fine pixel centre
        return mask[rows[:, None], cols[None, :]]

    return LungFieldResult(
        labels=back(result.labels),
        contours_px={side: (v + 0.5) * factor - 0.5 for side, v in result.contours_px.items()},
        stages={name: back(mask) for name, mask in result.stages.items()},
        rbar_px=result.rbar_px * factor,
        rbar_source=result.rbar_source + f" (segmented at {factor:.3g} x the pixel size)",
        thresholds=result.thresholds,
        seeds_px={k: (int(round((r + 0.5) * factor - 0.5)), int(round((c + 0.5) * factor - 0.5)))
                  for k, (r, c) in result.seeds_px.items()},
        warnings=result.warnings,
    )
