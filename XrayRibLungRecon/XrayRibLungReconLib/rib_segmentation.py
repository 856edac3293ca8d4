"""Semi-automatic rib segmentation in the PA radiograph (method.md section 1), after Plourde et al.

From one seed point per rib (``L<n>`` / ``R<n>``: rib ``n`` of the patient's left / right
side; the patient's left is the image's right), each rib is followed from the spine
around its lateral arc by its two nearly parallel edges:

1. **Oriented edge filtering**: the image minus its background (Gaussian, ``background_sigma_mm``)
   is differentiated at ``edge_sigma_mm``; the gradient is steerable, so the derivative
   across any direction is two multiplications. A rib of half-height ``h`` centred at
   ``p`` with normal ``n`` has a rising edge at ``p - h n`` and a falling edge at
   ``p + h n``: its response is the weaker of the two (``min``), so a single edge
   (lung apex, diaphragm) or a plain bright area does not count as a rib. Gradients are
   divided by their local RMS, so faint ribs over the heart count like ribs in the lungs.
2. **Following the rib** by dynamic programming in polar coordinates about a centre on
   the rib's medial end column (``medial_gap_mm`` from the midline: nearer, the spine hides
   the rib) at the seed's height. In the PA view a rib is a C open toward the spine: its
   distance from that centre rises from the medial end (polar angle -90 deg, straight up)
   to the lateral arc, then falls along the anterior part (direction prior). The path
   maximises the summed edge-pair response with the normal of each step, passes within
   ``seed_tolerance_mm`` of the seed, and may only start falling in the lateral arc's
   sector. The rising part must end (the rib turn back toward the front) by
   ``arc_max_angle_deg`` below the centre or ``arc_below_seed_deg`` below the seed: a click is
   on the lateral arc, and without this the path runs on down the chest wall (the lung's edge
   and the overlapping arcs of the ribs below) instead of turning into the anterior part. From
   rib ``lower_arc_from`` (9) on it may run ``lower_arc_below_seed_deg`` (25) below the seed: the
   lower ribs' arcs run on down and out along the chest wall, which widens below, and a click where
   the rib is clear of its neighbours lies up to 20-40 mm above the arc's lateral-most point.
   Steps are limited in slope and penalised by it. A seed well inside the lung (on the posterior
   part; the lung's side taken down to ``lung_side_below_mm`` below the seed, as the lung widens
   fast below the apex) gets centres tried down to two rib levels below it; not a seed on
   ribs 1-2 (``arc_seed_ribs``): in PA rib 1 is all arc (its posterior part lies above the lung
   apex, behind the clavicle) and rib 2 nearly, and the lung widens fast below the apex, so a click
   on its arc lies well inside the lung's width, and taken for a posterior seed the path ran on out
   along rib 2's arc.
3. **Ribs of one side together** (``joint_fit``): the ribs of a side are an ordered family.
   Every rib's polar problem gives one best path per medial-end radius; the paths of all the
   side's ribs are chosen together by dynamic programming over the ribs in order, so that
   along the posterior part (out to ``joint_compare_share`` of the reach) rib ``n + 1`` lies
   below rib ``n`` by at least ``joint_spacing_mm[0]`` (less for the crowded ribs 1-4,
   ``joint_upper_spacing_mm``; rib 1 may overlap rib 2) and at most ``joint_spacing_mm[1]``
   per rib number: no two ribs share a band and no band is skipped. The choice is among all
   of a seed's variants (the path through its numbered posterior band, step 4, and the free
   one; for a posterior seed every centre tried), so a wrongly numbered band is overruled by
   the neighbours. A single seed uses only its ratio of drop to lateral reach (``drop_ratio``).
   (``joint_fit=False``: the former ladder of vertebral levels for the medial ends.)
4. **Posterior bands** (with a lung mask): the bright bands crossing the lung field half
   way out are posterior ribs, numbered from the lung apex (``posterior_band_seeds``). A
   seed on the lateral arc, where the arcs of neighbouring ribs overlap, is also made to
   pass through its rib's band, unless that costs the path more than ``band_score_loss``
   of its score (then the band's number is taken to be wrong). After the joint fit, a rib whose posterior
   part misses its band by more than ``band_override_mm`` (half a level) is refitted through it (``_trust_band``),
   top down, unless another rib already lies on that band. Bands down to ``band_min_share`` of the clearest
   band's prominence count (at 0.2, the seed proposal's share, true bands 0.13-0.18 as prominent were dropped).
5. **Anterior part** (``anterior_branch``): in PA the anterior part leaves the lateral arc's lower
   end and runs medially, flat to steeply downward (more so for the lower ribs); about the medial
   end it is too flat for the polar path's slope limit, which instead runs on down the chest wall.
   It is found as a branch off the arc: dynamic programming over columns running medially
   (``anterior_step_mm``), descending ``anterior_angle_deg`` (from rib ``lower_rib_from`` at least
   ``lower_rib_min_angle_deg``), each step scoring its edge-pair response less ``anterior_bias`` of
   the posterior part's median per mm (so it ends where the rib fades) and a cost of turning; it is kept no
   nearer the midline than ``anterior_end_share`` (half) of the lateral reach (the bony rib's end). It
   leaves the arc at the node that maximises the arc's score down to it plus the branch's, between
   ``junction_above_seed_mm`` above the seed and ``junction_below_seed`` x reach below it (or at the
   lateral-most point itself, where the followed path ends there, as rib 1's does); the
   polar path below is dropped. A side's ribs get theirs bottom up, and the other ribs' masks do not
   count as evidence (an anterior part crosses the posterior parts of the ribs below, it does not
   run along them). The floating ribs (from ``floating_ribs_from``: 11, 12) have none: they end free
   in the abdominal wall, so the path ends at its lateral-most point and is followed on to the tip
   (``_extend_tip``), slim there (the arc's measured half-height).
6. **Extent and fill**: the rib is kept lateral of ``medial_gap_mm``, and the mask is cut
   ``medial_cut_mm`` (33) from the spine's axis (``spine_columns``: the mirror-symmetry axes of the
   image's row bands, fitted by a line), the rib's visible medial end at the transverse process's tip:
   the spine's axis, not the lung fields' midline, which in a rotated or tilted patient is up to 15 mm
   off it (the spine lies behind the body's axis). Along the path the rib's
   half-height is the ``h`` with the best response (median smoothed), at least ``flat_min_half_mm``
   where the path runs within ``flat_within_deg`` of the horizontal (the ray sees the rib's flat
   side) and at most ``edge_on_max_half_mm`` where steeper (the lateral arc, seen edge on). On the
   arc (``arc_width_search``) the half-height is measured from the image instead: the edge pair along
   the normals with the best mean response over the steep nodes within ``arc_window_mm`` of the
   lateral-most point, its half-height from a fine set (``arc_search_half_mm``), its centre up to
   ``arc_offset_mm`` off the path; this is the width ``Sr`` measures, given to the steep nodes and (from rib 3)
   to every node within ``arc_lateral_mm`` of the lateral-most column. The mask is filled between the
   two edges (quadrilaterals between consecutive path steps, round joins at the kept nodes).

Lengths are in mm and converted with the pixel spacing, so results do not depend on
the resolution. ``propose_rib_seeds`` proposes seeds from the image (the user corrects
them). Errors name the seed.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import ndimage

from .chest_size import ChestScale, chest_scale
from .errors import GeometryError, InputImageError, MaskError
from .geometry import check_spacing
from .radiograph import normalized_pixels
from .ribs import parse_rib_name, rib_name

SEED_LABEL = re.compile(r"^([LR])(\d+)$")
NUMBER_OF_RIBS = 12
LEVEL_MM = 23.0  # typical vertical distance between consecutive ribs (vertebral level)


@dataclass
class RibSegmentationOptions:
    """Parameters of rib segmentation; lengths in mm, angles in degrees."""

    background_sigma_mm: float = 12.0  # removed background (soft tissue, lung density)
    edge_sigma_mm: float = 1.0  # scale of the rib edges (1.2 blurred the arcs' edges together: Dice, Sr worse)
    contrast_window_mm: float = 15.0  # window of the local gradient normalisation
    half_heights_mm: tuple = (4.0, 5.5, 7.0, 8.5)  # rib half-heights tried (ribs are 8-17 mm tall in PA)
    angle_step_deg: float = 2.0  # polar angle step of the path
    radial_step_mm: float = 1.0  # radial resolution of the path
    max_slope: float = 1.5  # largest radial change per step, relative to the step's arc length
    slope_penalty: float = 0.2  # cost of a step's slope squared
    seed_tolerance_mm: float = 2.0  # the path passes this close to the seed (well within a rib half-height)
    turn_sector_deg: float = 25.0  # the lateral arc (where the path may turn) starts this far above the centre
    drop_ratio: tuple = (0.25, 1.1)  # medial end's height above the lateral arc / lateral reach, for one rib
    level_spacing_mm: tuple = (12.0, 36.0)  # vertical distance between medial ends of consecutive ribs
    level_tolerance: float = 0.25  # a rib's medial end may be this share of a level off its rung
    first_rib_rise: float = 0.7  # rib 1's medial end may be this many levels above its rung
    missing_rib_penalty: float = 20.0  # score of a rib with no path on its rung
    medial_gap_mm: float = 30.0  # the rib is hidden by the spine closer than this to the midline
    fade_ratio: float = 0.1  # the anterior part ends where the response falls below this share
    max_anterior_drop: float = 0.5  # and at most this far below the lateral arc, in units of lateral reach
    height_smoothing: int = 7  # median window (path steps) of the half-height along the rib
    recentre: bool = False  # a second pass about the lateral arc found by the first
    lateral_arc_share: float = 0.75  # a seed this far out toward the lung's side (about its row) is on the arc
    arc_seed_ribs: int = 2  # a seed on ribs 1..this is on the arc whatever its share (rib 1 is all arc in PA, rib 2
    #   nearly: both lie about the narrow apex; at 1 a rib-2 arc click at 0.7 mm -5 deg was taken for a posterior one)
    lung_side_below_mm: float = 35.0  # the lung's side for ``lateral_arc_share``: its outermost column over the rows
    #   from 5 mm above the seed to this far below it. Below the apex the lung widens fast, and on its own row a click
    #   on rib 3-4's posterior part lay near the narrow apex's side: taken for an arc click, its path turned back
    #   after a few mm. Rib Dice on 6 settings, clicks on the posterior parts half way out / at each true mask's
    #   deepest point / on the arcs: 0.520 / 0.502 / 0.632 with the seed's own rows (and arc_seed_ribs 1), 0.590 /
    #   0.563 / 0.632 at 35 mm, 0.590 / 0.555 / 0.632 at 46 mm
    posterior_search_levels: float = 2.0  # how far below a posterior seed the lateral arc is sought
    use_posterior_bands: bool = True  # with a lung mask, also pass through the rib's numbered posterior band
    band_score_loss: float = 0.15  # unless that lowers the path's score by more than this share
    band_min_share: float = 0.1  # a band less prominent than this share of the clearest one on its column is noise
    band_override_mm: float = 11.5  # a path this far (half a rib level) off its numbered band is refitted through it
    joint_fit: bool = True  # choose the paths of one side's ribs together (ordered, non-overlapping)
    joint_spacing_mm: tuple = (18.0, 45.0)  # vertical distance between consecutive ribs' posterior parts
    joint_upper_spacing_mm: tuple = (-30.0, 2.0, 8.0, 12.0)  # its least value below ribs 1-4 (they crowd)
    arc_max_angle_deg: float = 5.0  # the posterior part (radius rising) ends this far below the centre at most
    arc_below_seed_deg: float = 5.0  # or this far below the seed's polar angle
    joint_compare_share: float = 0.5  # compared out to this share of the shorter rib's lateral reach
    anterior_branch: bool = True  # the anterior part: the best branch medially off the lateral arc
    anterior_occupied: bool = True  # the other ribs' masks do not count as evidence for it
    anterior_step_mm: float = 4.0  # its column step
    anterior_turn_cost: float = 0.3  # cost of a 30 deg turn between steps, in bias x step length
    anterior_angle_deg: tuple = (0.0, 75.0)  # its steps' descent below the horizontal, running medially
    lower_rib_from: int = 6  # from this rib on the anterior part descends at least
    lower_rib_min_angle_deg: float = 25.0  # this steeply (to the costal margin)
    anterior_bias: float = 0.15  # a step scores its response less this share of the posterior part's median
    # (the branch pays it per mm where it crosses a lower rib's mask; at 0.35 faint anterior parts were dropped)
    anterior_end_share: float = 0.5  # the anterior part ends at least this share of the lateral reach from the
    #   midline: the bony rib ends at the costochondral junction, the cartilage on to the sternum is not seen; the
    #   branch ran on medially through faint structures (reference CT: true ends at 0.38-0.65 of the reach; rib Dice
    #   over 11 settings 0.635 with no limit, 0.641 / 0.644 / 0.645 at 0.45 / 0.5 / 0.55: the middle one kept)
    flat_within_deg: float = 45.0  # a path step this close to the horizontal sees the rib's flat side
    flat_min_half_mm: float = 6.5  # there the mask's half-height is at least this (posterior, anterior parts)
    edge_on_max_half_mm: float = 4.5  # steeper (the lateral arc, seen edge on), at most this (CT: Sr 2.5-6 mm)
    junction_below_seed: float = 0.45  # the branch leaves the arc at most this x lateral reach below the seed
    junction_above_seed_mm: float = 12.0  # and at most this far above it (a jittered click on a rib 8-15 mm tall)
    arc_width_search: bool = True  # the lateral arc's half-height measured from the image (fine search)
    arc_search_half_mm: tuple = (2.0, 8.0, 0.25)  # half-heights tried there: from, to, step
    arc_window_mm: float = 12.0  # over the steep nodes this close (rows) to the lateral-most point
    arc_offset_mm: float = 3.0  # the rib's centre there may lie this far off the path (0: centred on it)
    arc_min_half_mm: float = 2.0  # the arc's measured half-height: at least this, at most edge_on_max_half_mm
    arc_lateral_mm: float = 10.0  # the fill gives it also to the nodes this close (columns) to the lateral-most one
    arc_lateral_from: int = 2  # on the ribs after this one (ribs 1-2 turn at their lateral-most point)
    lower_arc_from: int = 9  # from this rib on the lateral arc runs on longer below the click
    lower_arc_below_seed_deg: float = 25.0  # arc_below_seed_deg for those ribs
    floating_ribs_from: int = 11  # ribs 11-12 end free at their lateral tip: no anterior part, slim to the end
    tip_max_mm: float = 40.0  # a floating rib is followed on past its path's end by at most this (0: not)
    tip_fade: float = 0.5  # until the edge-pair response falls below this share of the rib's median
    tip_turn_deg: float = 5.0  # turning at most this much per 2 mm step
    tip_total_deg: float = 20.0  # and at most this much from the direction of its last tip_chord_mm
    tip_chord_mm: float = 20.0  # the length of path whose direction the tip follows
    spine_line: bool = True  # the ribs' medial ends measured from the spine's own axis (``spine_columns``)
    spine_half_width_mm: float = 35.0  # half-width of the mirror-symmetric window about it (vertebra, rib heads)
    spine_band_mm: float = 20.0  # height of the row bands whose symmetry axes the line is fitted to
    spine_search_mm: float = 25.0  # the axis is sought this far either side of the midline
    medial_cut: bool = True  # no mask closer than medial_cut_mm to the spine's axis (the fill's edges reached past it)
    medial_cut_mm: float = 33.0  # the rib's visible medial end: the transverse process's tip, where the rib meets it
    normalise_chest: bool = True  # with a lung mask, a chest of another size or proportions than the reference's
    #   (``chest_size.chest_scale`` of the lung fields) is segmented mapped to the reference's, on which these
    #   lengths were chosen: the reference CT scaled to 0.8 / 0.65 of its size gave Dice 0.40 / 0.37 (0.68 mapped),
    #   1.12 tall and 0.92 wide 0.41 (0.62), with the automatic seeds' numbers wrong on 6 of 7 (0 of 8 mapped)


@dataclass
class RibPath:
    """A rib's centreline on the PA image (pixels) with its normals, half-heights and response."""

    name: str
    rows: np.ndarray
    cols: np.ndarray
    normals: np.ndarray  # (N, 2) unit normals (row, col)
    half_heights_px: np.ndarray
    response: np.ndarray
    keep: np.ndarray  # the part that is the visible rib
    score: float = 0.0
    meta: dict = field(default_factory=dict)


# --- seeds -----------------------------------------------------------------------------------

def parse_seed_label(label: str) -> tuple[str, int]:
    """``'L3'`` -> ``('left', 3)``; ``GeometryError`` for anything else."""
    match = SEED_LABEL.match(str(label).strip())
    if not match or not 1 <= int(match.group(2)) <= NUMBER_OF_RIBS:
        raise GeometryError(f"rib seed {label!r}: labels are L<n> (patient's left) or R<n> (right), n = 1-12")
    return ("left" if match.group(1) == "L" else "right"), int(match.group(2))


def check_seeds(seeds: dict, shape, midline_col: float) -> dict[tuple[str, int], tuple[float, float]]:
    """Validate seeds ``{label: (row, col)}``: labels, inside the image, one per rib, on the
    rib's side of the spine (left ribs on the image's right). Returns ``{(side, n): (row, col)}``."""
    if not seeds:
        raise GeometryError("no rib seeds given: one point L<n> / R<n> inside each rib to segment")
    checked, labels = {}, {}
    for label, point in seeds.items():
        key = parse_seed_label(label)
        try:
            row, col = (float(v) for v in point)
        except (TypeError, ValueError) as exc:
            raise GeometryError(f"rib seed {label}: expected (row, col), got {point!r}") from exc
        if not (np.isfinite(row) and np.isfinite(col)):
            raise GeometryError(f"rib seed {label} is not finite: ({row}, {col})")
        if not (-0.5 <= row <= shape[0] - 0.5 and -0.5 <= col <= shape[1] - 0.5):
            raise GeometryError(f"rib seed {label} at row {row:.1f}, col {col:.1f} is outside the PA image "
                                f"({shape[0]} x {shape[1]} px)")
        if key in checked:
            raise GeometryError(f"rib seeds {labels[key]} and {label} are two seeds for one rib ({key[0]} {key[1]})")
        side = key[0]
        if (side == "left") != (col > midline_col):
            where = "right" if side == "left" else "left"
            raise GeometryError(f"rib seed {label} at col {col:.0f} is on the wrong side of the spine (midline at "
                                f"col {midline_col:.0f}): the patient's {side} ribs are on the image's {where}")
        checked[key], labels[key] = (row, col), label
    return checked


# --- image features --------------------------------------------------------------------------

def normalized_image(pa: np.ndarray) -> np.ndarray:
    return normalized_pixels(pa, "PA image")


def edge_features(pa: np.ndarray, spacing_mm: float, options: RibSegmentationOptions) -> dict[str, np.ndarray]:
    """The background-free image and its gradient (per px), normalised by the local gradient RMS."""
    image = normalized_image(pa)
    detail = image - ndimage.gaussian_filter(image, options.background_sigma_mm / spacing_mm)
    sigma = options.edge_sigma_mm / spacing_mm
    grad_row = ndimage.gaussian_filter(detail, sigma, order=(1, 0))
    grad_col = ndimage.gaussian_filter(detail, sigma, order=(0, 1))
    rms = np.sqrt(ndimage.gaussian_filter(grad_row ** 2 + grad_col ** 2, options.contrast_window_mm / spacing_mm))
    rms += 1e-6 * (rms.max() + 1e-12)
    return {"detail": detail, "grad_row": grad_row / rms, "grad_col": grad_col / rms}


def _mirror_axis(profile: np.ndarray, around: float, half_px: float, search_px: float) -> float:
    """Column (px) about which ``profile`` is most mirror-symmetric (correlation of its two sides over
    ``half_px``), within ``search_px`` of ``around``, in half-pixel steps."""
    offsets = np.arange(1.0, max(2.0, half_px))
    axis = np.arange(len(profile))
    best, best_col = -np.inf, around
    for col in np.arange(around - search_px, around + search_px + 1e-9, 0.5):
        medial, lateral = np.interp(col - offsets, axis, profile), np.interp(col + offsets, axis, profile)
        if np.std(medial) < 1e-12 or np.std(lateral) < 1e-12:
            continue
        score = float(np.corrcoef(medial, lateral)[0, 1])
        if score > best:
            best, best_col = score, float(col)
    return best_col


def spine_columns(pa: np.ndarray, spacing_mm: float, midline: float, lung_mask: np.ndarray | None,
                  options: RibSegmentationOptions) -> np.ndarray:
    """The spine's axis as a column (px) per image row: the mirror-symmetry axes of the image's row bands
    (``spine_band_mm`` tall, every half band, over the lung fields' rows; without a lung mask over 15-85 %
    of the height) over ``spine_half_width_mm`` either side (the vertebra with the rib heads and
    transverse processes), fitted by a straight line with outliers dropped (and kept within ``spine_search_mm`` of
    the midline where it is extrapolated). The ribs' medial ends sit on
    the spine, which in a rotated patient (the spine lies behind the body's axis) or a tilted one is off
    the lung fields' midline by up to 15 mm."""
    image = normalized_image(pa)
    height = image.shape[0]
    if lung_mask is not None and np.any(lung_mask):
        lung_rows = np.nonzero(np.any(lung_mask, axis=1))[0]
        top, bottom = int(lung_rows.min()), int(lung_rows.max())
    else:
        top, bottom = int(0.15 * height), int(0.85 * height)
    band = max(2, int(round(options.spine_band_mm / spacing_mm)))
    centres, axes = [], []
    for start in range(top, max(top + 1, bottom - band + 1), max(1, band // 2)):
        profile = ndimage.gaussian_filter1d(image[start:start + band].mean(axis=0), 1.0 / spacing_mm)
        centres.append(start + 0.5 * band)
        axes.append(_mirror_axis(profile, midline, options.spine_half_width_mm / spacing_mm,
                                 options.spine_search_mm / spacing_mm))
    centres, axes = np.array(centres), np.array(axes)
    if len(centres) < 3:
        return np.full(height, float(midline))
    fit = np.polyfit(centres, axes, 1)
    for _ in range(3):  # drop the bands the heart or a clavicle made lopsided
        residual = np.abs(axes - np.polyval(fit, centres))
        inlier = residual <= 2.5 * np.median(residual) + 1e-9
        if inlier.sum() < 3:
            break
        fit = np.polyfit(centres[inlier], axes[inlier], 1)
    search = options.spine_search_mm / spacing_mm  # rows beyond the fitted bands: no further than any band may lie
    return np.clip(np.polyval(fit, np.arange(height, dtype=float)), midline - search, midline + search)


def cut_medial(mask: np.ndarray, side: str, spine_cols: np.ndarray, gap_px: float) -> np.ndarray:
    """``mask`` without the pixels closer than ``gap_px`` to the spine's axis (``spine_cols`` per row, px)
    on the rib's side: medial of that the spine hides the rib, and the fill's edges reached past it."""
    sign = _side_sign(side)
    cols = np.arange(mask.shape[1])[None, :]
    return mask & (sign * (cols - np.asarray(spine_cols)[:, None]) >= gap_px)


def estimate_midline(pa: np.ndarray, spacing_mm: float, lung_mask: np.ndarray | None = None) -> float:
    """The spine's midline column (px). With a lung mask: the middle of the gap between the two
    lung fields over their upper half (the upper mediastinum, above the heart); without: the
    brightest column (spine and mediastinum) of the central 40 % over rows 15-50 % of the height."""
    if lung_mask is not None and np.any(lung_mask):
        middles = []
        rows = np.nonzero(np.any(lung_mask, axis=1))[0]
        for row in range(int(rows.min()), int(rows.min() + 0.5 * (rows.max() - rows.min())) + 1):
            cols = np.nonzero(lung_mask[row])[0]
            if cols.size < 2:
                continue
            gaps = np.diff(cols)
            widest = int(np.argmax(gaps))
            if gaps[widest] * spacing_mm > 5.0:
                middles.append(0.5 * (cols[widest] + cols[widest + 1]))
        if middles:
            return float(np.median(middles))
    image = normalized_image(pa)
    height, width = image.shape
    profile = image[int(0.15 * height):int(0.5 * height) + 1].mean(axis=0)
    profile = ndimage.gaussian_filter1d(profile, 5.0 / spacing_mm)
    low, high = int(0.3 * width), int(0.7 * width)
    return float(low + np.argmax(profile[low:high]))


# --- following one rib -----------------------------------------------------------------------

def _sample(image: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    return ndimage.map_coordinates(image, np.stack([rows, cols]), order=1, mode="nearest")


@dataclass
class _PolarProblem:
    """The path's nodes (K angles x J radii) and the gain of every step (K, J, D)."""

    centre: tuple[float, float]
    side_sign: int
    phis: np.ndarray
    radii: np.ndarray
    steps: np.ndarray
    gain: np.ndarray
    half: np.ndarray
    normal_row: np.ndarray
    normal_col: np.ndarray
    response: np.ndarray

    def point(self, k, j):
        phi, radius = self.phis[k], self.radii[j]
        return (self.centre[0] + radius * np.sin(phi), self.centre[1] + self.side_sign * radius * np.cos(phi))


def _side_sign(side: str) -> int:
    """+1 for the patient's left (the image's right, columns growing outward), -1 for the right."""
    return 1 if side == "left" else -1


def _polar_problem(features, spacing_mm, centre, side, max_radius_px, options) -> _PolarProblem:
    """Nodes about ``centre`` (row, col) and the edge-pair response of every step between them."""
    sign = _side_sign(side)
    step = np.deg2rad(options.angle_step_deg)
    phis = np.arange(-np.pi / 2, np.pi / 2 + 1e-9, step)
    dr = options.radial_step_mm / spacing_mm
    radii = np.arange(3.0 / spacing_mm, max_radius_px, dr)
    phi, radius = np.meshgrid(phis, radii, indexing="ij")
    rows = centre[0] + radius * np.sin(phi)
    cols = centre[1] + sign * radius * np.cos(phi)
    shape = features["detail"].shape
    inside = (rows >= 0) & (rows <= shape[0] - 1) & (cols >= 0) & (cols <= shape[1] - 1)
    reach = max(2, int(np.ceil(options.max_slope * radii.max() * step / dr)))
    steps = np.arange(-reach, reach + 1)
    radial = steps[None, None, :] * dr  # radial change of each step (px)
    along = radius[..., None] * step  # arc length of each step (px)
    slope = np.abs(radial) / along
    length = np.hypot(radial, along)
    # unit normal of the step (radial, along) in image (row, col): -(along) e_r + (radial) e_phi
    a, b = -along / length, radial / length
    e_r = (np.sin(phi)[..., None], sign * np.cos(phi)[..., None])
    e_phi = (np.cos(phi)[..., None], -sign * np.sin(phi)[..., None])
    normal_row, normal_col = a * e_r[0] + b * e_phi[0], a * e_r[1] + b * e_phi[1]
    r0, c0 = np.broadcast_to(rows[..., None], a.shape), np.broadcast_to(cols[..., None], a.shape)
    response, half = _edge_pair(features, r0, c0, normal_row, normal_col,
                                [h / spacing_mm for h in options.half_heights_mm])
    response = np.where(inside[..., None], response, -0.5)
    gain = response - options.slope_penalty * slope ** 2
    gain[slope > options.max_slope] = -np.inf
    return _PolarProblem(centre, sign, phis, radii, steps, gain, half, normal_row, normal_col, response)


def _score_to_go(problem: _PolarProblem, constraints: dict, turn_k: int, last_rising_k: int | None = None):
    """Best path score from every start radius at -90 deg (dynamic programming from the
    anterior end back), with its forward pointers. Phase 0: radius rising (posterior part),
    phase 1: falling (anterior part), entered at or after ``turn_k``."""
    gain, steps = problem.gain, problem.steps
    n_angles, n_radii = gain.shape[:2]
    value = np.full((n_angles, 2, n_radii), -np.inf)
    nxt = np.zeros((n_angles, 2, n_radii), np.int32)
    nxt_phase = np.zeros((n_angles, 2, n_radii), np.int8)
    value[-1] = 0.0
    if n_angles - 1 in constraints:
        value[-1][:, ~constraints[n_angles - 1]] = -np.inf
    index = np.arange(n_radii)
    for k in range(n_angles - 2, -1, -1):
        for phase in (0, 1):
            best = np.full(n_radii, -np.inf)
            arg, arg_phase = np.zeros(n_radii, np.int32), np.zeros(n_radii, np.int8)
            for i, d in enumerate(steps):
                if (phase == 0 and d < 0) or (phase == 1 and d > 0):
                    continue
                target = index + d
                valid = (target >= 0) & (target < n_radii)
                target = np.clip(target, 0, n_radii - 1)
                next_phases = (0, 1) if (phase == 0 and k + 1 >= turn_k) else (phase,)
                for next_phase in next_phases:
                    candidate = np.where(valid, gain[k, :, i] + value[k + 1, next_phase, target], -np.inf)
                    better = candidate > best
                    best[better], arg[better], arg_phase[better] = candidate[better], target[better], next_phase
            value[k, phase], nxt[k, phase], nxt_phase[k, phase] = best, arg, arg_phase
        if last_rising_k is not None and k > last_rising_k:
            value[k, 0] = -np.inf  # below the lateral arc the rib runs back toward the front, not down the wall
        if k in constraints:
            value[k][:, ~constraints[k]] = -np.inf
    return value, nxt, nxt_phase


def _trace(problem: _PolarProblem, nxt, nxt_phase, start_j: int) -> RibPath:
    n_angles = len(problem.phis)
    js, phase = [int(start_j)], 0
    for k in range(n_angles - 1):
        j = js[-1]
        js.append(int(nxt[k, phase, j]))
        phase = int(nxt_phase[k, phase, j])
    js = np.array(js)
    ks = np.arange(n_angles)
    step_index = np.clip(np.append(js[1:] - js[:-1], js[-1] - js[-2]) + problem.steps[-1], 0, len(problem.steps) - 1)
    rows, cols = problem.point(ks, js)
    normals = np.stack([problem.normal_row[ks, js, step_index], problem.normal_col[ks, js, step_index]], axis=1)
    return RibPath("", rows, cols, normals, problem.half[ks, js, step_index].astype(float),
                   problem.response[ks, js, step_index], np.ones(n_angles, bool))


@dataclass
class _RibCandidate:
    """One rib's solved polar problem: the score of the best path for every medial-end row."""

    key: tuple[str, int]
    seed: tuple[float, float]
    problem: _PolarProblem
    start_value: np.ndarray  # (J,) best score starting at each radius at -90 deg
    nxt: np.ndarray
    nxt_phase: np.ndarray
    on_arc: bool = True  # the seed is on the lateral arc (False: on the posterior part, above the arc)

    def medial_rows(self) -> np.ndarray:
        return self.problem.centre[0] - self.problem.radii


def _solve_rib(features, spacing_mm, key, seed, midline, centre_row, options, lateral_reach_px=None,
               band_point=None) -> _RibCandidate:
    side = key[0]
    sign = _side_sign(side)
    # the polar centre sits on the rib's medial end column: medial of it the spine hides the rib
    offset = min(options.medial_gap_mm / spacing_mm, 0.5 * abs(seed[1] - midline))
    centre = (float(centre_row), float(midline + sign * offset))
    reach = max(abs(seed[1] - centre[1]), 10.0 / spacing_mm)
    if lateral_reach_px is not None:
        reach = max(reach, lateral_reach_px - offset)
    problem = _polar_problem(features, spacing_mm, centre, side, 1.3 * reach + 20.0 / spacing_mm, options)
    seed_phi = np.arctan2(seed[0] - centre[0], sign * (seed[1] - centre[1]))
    seed_k = int(np.argmin(np.abs(problem.phis - seed_phi)))
    seed_radius = np.hypot(seed[0] - centre[0], seed[1] - centre[1])
    seed_ok = np.abs(problem.radii - seed_radius) <= options.seed_tolerance_mm / spacing_mm
    constraints = {seed_k: seed_ok}
    if band_point is not None:  # the rib's posterior band, found on the band column
        band_phi = np.arctan2(band_point[0] - centre[0], sign * (band_point[1] - centre[1]))
        band_k = int(np.argmin(np.abs(problem.phis - band_phi)))
        if band_k != seed_k:
            band_radius = np.hypot(band_point[0] - centre[0], band_point[1] - centre[1])
            constraints[band_k] = np.abs(problem.radii - band_radius) <= options.seed_tolerance_mm / spacing_mm
    turn_k = int(np.searchsorted(problem.phis, min(-np.deg2rad(options.turn_sector_deg), seed_phi)))
    below_seed = options.lower_arc_below_seed_deg if key[1] >= options.lower_arc_from else options.arc_below_seed_deg
    last_rising = np.deg2rad(max(options.arc_max_angle_deg, np.rad2deg(seed_phi) + below_seed))
    last_rising_k = int(np.searchsorted(problem.phis, last_rising))
    value, nxt, nxt_phase = _score_to_go(problem, constraints, turn_k, last_rising_k)
    start = value[0, 0].copy()
    drop = problem.radii / reach
    start[(drop < options.drop_ratio[0]) | (drop > options.drop_ratio[1])] = -np.inf
    if not np.isfinite(start).any():
        start = value[0, 0].copy()
    return _RibCandidate(key, seed, problem, start, nxt, nxt_phase)


def _seed_candidate(features, spacing_mm, key, seed, midline, lung_mask, options, band_point=None) -> _RibCandidate:
    """The polar problem of one seed. A seed near the lung's side (``lateral_arc_share`` of the
    way from the midline to the lung's side about its row, ``lung_side_below_mm``), on a row that does not cross its
    side's lung field (a lower rib's arc, clicked below the costophrenic angle), or on rib 1 or 2 (``arc_seed_ribs``),
    is on the lateral arc: the centre is at its height. A seed further in is on the posterior part, above the arc:
    centres down to ``posterior_search_levels`` rib levels lower are tried and the best path kept."""
    variants = _seed_variants(features, spacing_mm, key, seed, midline, lung_mask, options, band_point)
    return max(variants, key=lambda variant: float(np.max(variant[0].start_value)) - variant[1])[0]


def _seed_variants(features, spacing_mm, key, seed, midline, lung_mask, options, band_point=None):
    """All the polar problems ``_seed_candidate`` weighs for one seed, with a handicap each (score
    units), for the joint fit to choose among: a lateral-arc seed with a numbered band gives the path
    through the band and the free one, handicapped by ``band_score_loss`` of its best score (so
    alone the band wins unless it costs more); a posterior seed gives every centre tried."""
    sign = _side_sign(key[0])
    if lung_mask is None:
        return [(_solve_rib(features, spacing_mm, key, seed, midline, seed[0], options), 0.0)]
    half = lung_mask & ((np.arange(lung_mask.shape[1])[None, :] - midline) * sign > 0)
    band = max(1, int(round(5.0 / spacing_mm)))
    row = int(round(seed[0]))
    below = max(band, int(round(options.lung_side_below_mm / spacing_mm)))
    cols = np.nonzero(half[max(0, row - band):row + below + 1].any(axis=0))[0]
    all_cols = np.nonzero(half.any(axis=0))[0]
    if all_cols.size == 0:
        return [(_solve_rib(features, spacing_mm, key, seed, midline, seed[0], options), 0.0)]
    edge_reach = ((cols.max() - midline) if sign > 0 else (midline - cols.min())) if cols.size else 0.0
    lateral_reach = (all_cols.max() - midline) if sign > 0 else (midline - all_cols.min())
    if key[1] <= options.arc_seed_ribs or abs(seed[1] - midline) >= options.lateral_arc_share * edge_reach:
        alone = _solve_rib(features, spacing_mm, key, seed, midline, seed[0], options)
        if band_point is None or band_point[0] >= seed[0]:
            return [(alone, 0.0)]
        banded = _solve_rib(features, spacing_mm, key, seed, midline, seed[0], options, band_point=band_point)
        return [(banded, 0.0), (alone, options.band_score_loss * float(np.max(alone.start_value)))]
    level = LEVEL_MM / spacing_mm
    variants = [(_solve_rib(features, spacing_mm, key, seed, midline, seed[0] + 0.5 * k * level, options,
                            lateral_reach_px=lateral_reach), 0.0)
                for k in range(int(2 * options.posterior_search_levels) + 1)]
    for candidate, _ in variants:
        candidate.on_arc = False
    return variants


def _band_row_offset_px(path: RibPath, band_point, midline: float, sign: int) -> float | None:
    """Row (px) of the path's posterior part (running outward, up to its lateral-most point) at the band's
    column less the band's row; ``None`` if the posterior part does not reach that column."""
    lateral = _lateral_index(path, midline, sign)
    reach = sign * (path.cols[:lateral + 1] - midline)
    outward = reach >= np.maximum.accumulate(reach)
    reach, rows = reach[outward], path.rows[:lateral + 1][outward]
    wanted = sign * (band_point[1] - midline)
    if reach.size < 2 or not reach[0] <= wanted <= reach[-1]:
        return None
    return float(np.interp(wanted, reach, rows)) - float(band_point[0])


def _trust_band(candidate: _RibCandidate, start_j: int, path: RibPath, features, spacing_mm, midline, band_point,
                options, others=()) -> tuple[_RibCandidate, int]:
    """The joint fit's choice for one rib, unless its posterior part misses the rib's numbered band
    (``posterior_band_seeds``) by more than ``band_override_mm``: then the best path through both the seed and
    the band (centres as ``_seed_variants`` tries them), unless another rib's path (``others``: the side's
    RibPaths) lies on that band: then the band's number is taken to be wrong (a patient whose lung apex is not
    at rib 3's posterior part, ``APEX_RIB``; the seeds' labels are the user's). The bands are numbered from the
    lung apex on a column where the posterior ribs are clear of each other; the joint fit compares paths whose
    medial ends, near the spine, are the least certain part, and one wrong neighbour there pushed a run of ribs
    a level down (reference CT, right side at +5..+8 deg rotation: ribs 5-7 one band too low). ``path``: the
    candidate's path from ``start_j`` (``_trace``)."""
    sign = candidate.problem.side_sign
    offset = _band_row_offset_px(path, band_point, midline, sign)
    if offset is None or abs(offset) * spacing_mm <= options.band_override_mm:
        return candidate, start_j
    for other in others:
        taken = _band_row_offset_px(other, band_point, midline, sign)
        if taken is not None and abs(taken) * spacing_mm <= options.band_override_mm:
            return candidate, start_j
    best, best_j, best_value = candidate, start_j, -np.inf
    for banded in _banded_variants(candidate, features, spacing_mm, midline, band_point, options):
        j = int(np.argmax(banded.start_value))
        if np.isfinite(banded.start_value[j]) and banded.start_value[j] > best_value:
            trial = _band_row_offset_px(_trace(banded.problem, banded.nxt, banded.nxt_phase, j), band_point,
                                        midline, sign)
            if trial is not None and abs(trial) * spacing_mm <= options.band_override_mm:
                best, best_j, best_value = banded, j, float(banded.start_value[j])
    return best, best_j


def _banded_variants(candidate: _RibCandidate, features, spacing_mm, midline, band_point, options) -> list:
    """The polar problems of ``candidate``'s seed made to pass through the rib's numbered band too, about the
    centres ``_seed_variants`` tries (a seed on the lateral arc: its own row; on the posterior part: down to
    ``posterior_search_levels`` below it); none for an arc seed whose band is not above it."""
    if candidate.on_arc and band_point[0] >= candidate.seed[0]:
        return []
    if candidate.on_arc:
        centres, reach = [candidate.seed[0]], None
    else:
        level = LEVEL_MM / spacing_mm
        centres = [candidate.seed[0] + 0.5 * k * level for k in range(int(2 * options.posterior_search_levels) + 1)]
        # the same polar domain as the free variant (``_solve_rib``: radius 1.3 x reach + 20 mm)
        reach = abs(candidate.problem.centre[1] - midline) + (float(np.max(candidate.problem.radii))
                                                              - 20.0 / spacing_mm) / 1.3
    out = []
    for row in centres:
        banded = _solve_rib(features, spacing_mm, candidate.key, candidate.seed, midline, row, options,
                            lateral_reach_px=reach, band_point=band_point)
        banded.on_arc = candidate.on_arc
        out.append(banded)
    return out


def _chain_medial_ends(candidates: list[_RibCandidate], spacing_mm: float, options) -> list[int]:
    """Pick each rib's start radius so consecutive ribs' medial ends are a vertebral level apart
    (``level_spacing_mm`` per rib number) and the summed path scores are best."""
    low, high = (v / spacing_mm for v in options.level_spacing_mm)
    total = [np.where(np.isfinite(candidates[0].start_value), candidates[0].start_value, -1e9)]
    pointers = []
    for previous, current in zip(candidates, candidates[1:]):
        gap = current.key[1] - previous.key[1]
        prev_rows, rows = previous.medial_rows(), current.medial_rows()
        distance = rows[:, None] - prev_rows[None, :]
        # the first rib curls up to T1: its visible medial end may lie as high as the second's
        lowest = (gap - 1) * low if previous.key[1] == 1 else gap * low
        allowed = (distance >= lowest) & (distance <= gap * high)
        combined = np.where(allowed, total[-1][None, :], -np.inf)
        best_prev = np.argmax(combined, axis=1)
        best_value = combined[np.arange(len(rows)), best_prev]
        own = np.where(np.isfinite(current.start_value), current.start_value, -1e9)
        fallback = ~np.isfinite(best_value)  # no compatible medial end: let this rib restart the chain
        best_prev[fallback] = int(np.argmax(total[-1]))
        best_value[fallback] = total[-1].max() - 1e6
        total.append(own + best_value)
        pointers.append(best_prev)
    chosen = [int(np.argmax(total[-1]))]
    for pointer in reversed(pointers):
        chosen.append(int(pointer[chosen[-1]]))
    return chosen[::-1]


def _ladder_medial_ends(candidates: list[_RibCandidate], spacing_mm: float, options) -> list[int]:
    """Pick each rib's start radius with the medial ends on a ladder of vertebral levels,
    ``row(n) = top + (n - 1) * level`` (``level`` within ``level_spacing_mm``), each rib within
    ``level_tolerance`` levels of its rung (rib 1, which curls up to T1, may sit higher),
    maximising the summed path scores."""
    rows_all = np.concatenate([c.medial_rows() for c in candidates])
    step = options.radial_step_mm / spacing_mm
    grid = np.arange(np.floor(rows_all.min()), np.ceil(rows_all.max()) + step, step)
    missing = -options.missing_rib_penalty
    table = []
    for c in candidates:
        values = np.where(np.isfinite(c.start_value), c.start_value, missing)
        order = np.argsort(c.medial_rows())
        table.append(np.interp(grid, c.medial_rows()[order], values[order], left=missing, right=missing))
    numbers = np.array([c.key[1] for c in candidates])
    best_total, best = -np.inf, None
    low, high = options.level_spacing_mm
    for level_mm in np.arange(max(low, 14.0), min(high, 32.0) + 1e-9, 0.5):
        level = level_mm / spacing_mm
        tol = options.level_tolerance * level
        for top in grid:
            total, picks = 0.0, []
            for number, values in zip(numbers, table):
                rung = top + (number - 1) * level
                lo = rung - (options.first_rib_rise * level if number == 1 else tol)
                window = (grid >= lo) & (grid <= rung + tol)
                if not window.any():
                    total += missing
                    picks.append(rung)
                    continue
                i = int(np.argmax(np.where(window, values, -np.inf)))
                total += values[i]
                picks.append(grid[i])
            if total > best_total:
                best_total, best = total, picks
    return [int(np.argmin(np.abs(c.medial_rows() - row))) for c, row in zip(candidates, best)]


def _trace_all(problem: _PolarProblem, nxt, nxt_phase) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The best path from every start radius at once: rows, cols (J, K) px and phase (J, K)."""
    n_angles, n_radii = len(problem.phis), len(problem.radii)
    js = np.zeros((n_radii, n_angles), np.int64)
    phases = np.zeros((n_radii, n_angles), np.int8)
    js[:, 0] = np.arange(n_radii)
    for k in range(n_angles - 1):
        j, phase = js[:, k], phases[:, k]
        js[:, k + 1] = nxt[k, phase, j]
        phases[:, k + 1] = nxt_phase[k, phase, j]
    rows, cols = problem.point(np.arange(n_angles)[None, :], js)
    return rows, cols, phases


def _posterior_rows(candidate: _RibCandidate, columns: np.ndarray) -> np.ndarray:
    """Row (px) of the posterior part (radius rising) of the path from every start radius at each of
    ``columns`` (px); NaN where that path's posterior part does not reach the column. (J, C)."""
    rows, cols, phases = _trace_all(candidate.problem, candidate.nxt, candidate.nxt_phase)
    sign = candidate.problem.side_sign
    out = np.full((rows.shape[0], len(columns)), np.nan)
    for j in range(rows.shape[0]):
        if not np.isfinite(candidate.start_value[j]):
            continue
        reach = sign * (cols[j] - candidate.problem.centre[1])
        # the posterior part: radius rising, up to the lateral-most point, where it still runs outward
        end = int(np.argmax(np.where(phases[j] == 0, reach, -np.inf))) + 1
        reach, r = reach[:end], rows[j][:end]
        outward = reach >= np.maximum.accumulate(reach)
        reach, r = reach[outward], r[outward]
        wanted = sign * (columns - candidate.problem.centre[1])
        inside = (wanted >= reach[0]) & (wanted <= reach[-1])
        out[j, inside] = np.interp(wanted[inside], reach, r)
    return out


def _min_rib_spacing_mm(number: int, options) -> float:
    """Least vertical distance (mm) between the posterior parts of ribs ``number`` and ``number + 1``:
    the upper ribs crowd (rib 1, short and curled about the apex, overlaps rib 2), lower down it is
    ``joint_spacing_mm[0]``."""
    crowded = options.joint_upper_spacing_mm
    return crowded[number - 1] if number <= len(crowded) else options.joint_spacing_mm[0]


def _pair_separation(above: _RibCandidate, below: _RibCandidate, profiles, columns, centre_col, spacing_mm,
                     options) -> np.ndarray:
    """For every pair of start radii (J_below, J_above): whether the two posterior parts (rows per
    column, ``profiles``) keep the allowed vertical distance (``_min_rib_spacing_mm`` per rib number
    .. ``joint_spacing_mm[1]`` per number), compared out to ``joint_compare_share`` of the shorter
    rib's reach."""
    gap = below.key[1] - above.key[1]
    limit = options.joint_compare_share * min(abs(above.seed[1] - centre_col), abs(below.seed[1] - centre_col))
    use = np.abs(columns - centre_col) <= limit
    with np.errstate(invalid="ignore"):
        separation = profiles[1][:, None, use] - profiles[0][None, :, use]  # (J_below, J_above, C)
        both = np.isfinite(separation)
        enough = both.sum(axis=2) >= 3
        lowest = np.where(both, separation, np.inf).min(axis=2)
        highest = np.where(both, separation, -np.inf).max(axis=2)
    lo = sum(_min_rib_spacing_mm(n, options) for n in range(above.key[1], below.key[1])) / spacing_mm
    return enough & (lowest >= lo) & (highest <= gap * options.joint_spacing_mm[1] / spacing_mm)


def _joint_medial_ends(variants: list[list[tuple[_RibCandidate, float]]], spacing_mm: float,
                       options) -> list[tuple[_RibCandidate, int]]:
    """Pick every rib's path of one side together (dynamic programming over the ribs in order),
    among all its variants (``_seed_variants``: polar problem and handicap) and start radii:
    along the posterior part rib ``n + g`` lies below rib ``n`` by an allowed distance
    (``_pair_separation``: no two ribs share a band, no band is skipped), maximising the summed
    path scores less handicaps. A rib with no path compatible with its upper neighbour restarts
    the chain at a cost of ``10 * missing_rib_penalty``. Returns (candidate, start index) per rib."""
    first = variants[0][0][0]
    sign, centre_col = first.problem.side_sign, first.problem.centre[1]
    reach = max(abs(v[0][0].seed[1] - centre_col) for v in variants)
    columns = centre_col + sign * np.arange(0.0, 1.2 * reach, 2.0 / spacing_mm)
    profiles, own, owners = [], [], []
    for rib in variants:
        profiles.append(np.concatenate([_posterior_rows(c, columns) for c, _ in rib]))
        own.append(np.concatenate([np.where(np.isfinite(c.start_value), c.start_value - handicap, -1e9)
                                   for c, handicap in rib]))
        owners.append([(c, j) for c, _ in rib for j in range(len(c.start_value))])
    keyed = [rib[0][0] for rib in variants]
    total, pointers = [own[0]], []
    for i in range(1, len(variants)):
        allowed = _pair_separation(keyed[i - 1], keyed[i], profiles[i - 1:i + 1], columns, centre_col, spacing_mm,
                                   options)
        combined = np.where(allowed, total[-1][None, :], -np.inf)
        best_prev = np.argmax(combined, axis=1)
        best_value = combined[np.arange(len(best_prev)), best_prev]
        fallback = ~np.isfinite(best_value)
        best_prev[fallback] = int(np.argmax(total[-1]))
        best_value[fallback] = total[-1].max() - 10 * options.missing_rib_penalty
        total.append(own[i] + best_value)
        pointers.append(best_prev)
    chosen = [int(np.argmax(total[-1]))]
    for pointer in reversed(pointers):
        chosen.append(int(pointer[chosen[-1]]))
    return [owner[index] for owner, index in zip(owners, chosen[::-1])]



# --- the anterior part ---------------------------------------------------------------------------

def _along_normal(features, rows, cols, normal_row, normal_col) -> np.ndarray:
    """The image gradient at points ``(rows, cols)`` (px) projected on their unit normals."""
    return (normal_row * _sample(features["grad_row"], rows, cols)
            + normal_col * _sample(features["grad_col"], rows, cols))


def _edge_pair(features, rows, cols, normal_row, normal_col, half_heights_px):
    """Edge-pair response (the weaker of the rising edge at ``p - h n`` and the falling one at
    ``p + h n``) at points ``(rows, cols)`` with unit normals, best over ``half_heights_px``;
    returns (response, best half-height px)."""
    response = np.full(np.shape(rows), -np.inf)
    half = np.zeros(np.shape(rows))
    for h in half_heights_px:
        rising = _along_normal(features, rows - h * normal_row, cols - h * normal_col, normal_row, normal_col)
        falling = _along_normal(features, rows + h * normal_row, cols + h * normal_col, normal_row, normal_col)
        pair = np.minimum(rising, -falling)
        better = pair > response
        response[better], half[better] = pair[better], h
    return response, half


@dataclass
class _AnteriorSweep:
    """The anterior part as rows over columns running medially from the lateral arc's column: nodes
    (M columns x R rows), the value to go from every node (stopping allowed) and its next row."""

    cols: np.ndarray  # (M,) px, from the arc's column toward the midline
    rows: np.ndarray  # (R,) px
    value: np.ndarray  # (M, R, D) best score from the node on, by incoming step (0: stop here)
    nxt: np.ndarray  # (M, R, D) outgoing step index (-1: the part ends here)
    step_normal: np.ndarray  # (M, R, D, 2)
    step_half: np.ndarray  # (M, R, D)
    step_response: np.ndarray  # (M, R, D)
    drops: np.ndarray  # (D,) row index change per column step


def _anterior_sweep(features, spacing_mm, arc_point, sign, end_col, row_span_px, bias, angles_deg, options,
                    occupied=None) -> _AnteriorSweep:
    """Dynamic programming for the anterior part: from every node (column, row) medial of the lateral
    arc (``arc_point`` row, col px), the best run medially with each step descending by an angle in
    ``angles_deg`` (low, high) below the horizontal. A step scores its edge-pair response less ``bias``
    per mm of step (so the part ends where the rib fades). Inside ``occupied`` (bool image: the other
    ribs found) the response does not count: a rib's anterior part crosses the posterior parts of the
    ribs below, it does not run along them."""
    step_c = options.anterior_step_mm / spacing_mm
    dr = options.radial_step_mm / spacing_mm
    n_cols = max(2, int(np.floor(sign * (arc_point[1] - end_col) / step_c)) + 1)
    cols = arc_point[1] - sign * step_c * np.arange(n_cols)
    rows = arc_point[0] + np.arange(-0.25 * row_span_px, row_span_px + dr, dr)
    low, high = np.tan(np.deg2rad(angles_deg))
    drops = np.arange(int(np.ceil(low * step_c / dr - 1e-9)), int(np.floor(high * step_c / dr + 1e-9)) + 1)
    rise = drops * dr  # row change of each step (px)
    length = np.hypot(rise, step_c)
    normal = np.stack([step_c / length, sign * rise / length], axis=1)  # (D, 2): points down (row +)
    shape = (n_cols, len(rows), len(drops))
    mid_r = np.broadcast_to(rows[None, :, None] + 0.5 * rise[None, None, :], shape)
    mid_c = np.broadcast_to(cols[:, None, None] - 0.5 * sign * step_c, shape)
    nr, nc = np.broadcast_to(normal[:, 0], shape), np.broadcast_to(normal[:, 1], shape)
    halves = [h / spacing_mm for h in options.half_heights_mm]
    response, half = _edge_pair(features, mid_r, mid_c, nr, nc, halves)
    if occupied is not None:
        r_index = np.clip(np.round(mid_r).astype(int), 0, occupied.shape[0] - 1)
        c_index = np.clip(np.round(mid_c).astype(int), 0, occupied.shape[1] - 1)
        response = np.where(occupied[r_index, c_index], np.minimum(response, 0.0), response)
    length_mm = length * spacing_mm
    gain = (response - bias) * length_mm[None, None, :]
    image_rows = features["detail"].shape[0]
    gain[(mid_r < 0) | (mid_r > image_rows - 1)] = -np.inf
    angles = np.rad2deg(np.arctan2(rise, step_c))
    turn = options.anterior_turn_cost * bias * length_mm[None, :] * (
        (angles[None, :] - angles[:, None]) / 30.0) ** 2  # (incoming, outgoing)
    n_rows, n_drops = len(rows), len(drops)
    value = np.zeros((n_cols, n_rows, n_drops))  # (column, row, incoming step)
    nxt = -np.ones((n_cols, n_rows, n_drops), np.int32)  # the outgoing step (-1: the part ends)
    index = np.arange(n_rows)
    for m in range(n_cols - 2, -1, -1):
        for i, d in enumerate(drops):
            target = index + d
            valid = (target >= 0) & (target < n_rows)
            ahead = np.where(valid, gain[m, :, i] + value[m + 1, np.clip(target, 0, n_rows - 1), i], -np.inf)
            candidate = ahead[:, None] - turn[None, :, i]
            better = candidate > value[m]
            value[m][better] = candidate[better]
            nxt[m][better] = i
    return _AnteriorSweep(cols, rows, value, nxt, np.stack([nr, nc], axis=-1), half, response, drops)


def _sweep_path(sweep: _AnteriorSweep, m0: int, j0: int):
    """The anterior run from node (m0, j0): rows, cols, normals, half-heights, responses per node."""
    rows, cols, normals, halves, responses = [], [], [], [], []
    m, j = m0, j0
    k = int(np.argmax(sweep.value[m, j]))  # at the junction: the best incoming direction
    while m < len(sweep.cols) - 1 and sweep.nxt[m, j, k] >= 0:
        k = int(sweep.nxt[m, j, k])
        rows.append(sweep.rows[j])
        cols.append(sweep.cols[m])
        normals.append(sweep.step_normal[m, j, k])
        halves.append(sweep.step_half[m, j, k])
        responses.append(sweep.step_response[m, j, k])
        j, m = j + int(sweep.drops[k]), m + 1
    if rows:
        rows.append(sweep.rows[j])
        cols.append(sweep.cols[m])
        normals.append(normals[-1])
        halves.append(halves[-1])
        responses.append(responses[-1])
    return np.array(rows), np.array(cols), np.array(normals).reshape(-1, 2), np.array(halves), np.array(responses)


def anterior_angles_deg(name: str, options) -> tuple[float, float]:
    """The descent (deg below the horizontal, running medially) allowed to rib ``name``'s anterior
    part: ``anterior_angle_deg``, but at least ``lower_rib_min_angle_deg`` from rib ``lower_rib_from``
    on (the lower ribs run steeply down to the costal margin)."""
    low, high = options.anterior_angle_deg
    if parse_rib_name(name)[1] >= options.lower_rib_from:
        low = max(low, options.lower_rib_min_angle_deg)
    return float(low), float(high)


def _with_anterior(path: RibPath, features, seed, on_arc, spacing_mm, midline, sign, options,
                   occupied=None) -> RibPath:
    """Replace the path's anterior part by the best branch off its lateral arc (``_anterior_sweep``):
    the branch leaves the arc at the node that maximises the arc's score down to it plus the branch's,
    at most ``junction_above_seed_mm`` above the seed (a click is on the rib, so on the arc) and at most
    ``junction_below_seed`` x lateral reach below it (the lateral arc's lower end); for a seed on the
    posterior part (``on_arc`` False), both from the path's lateral-most point instead (at most one
    rib level, ``LEVEL_MM``, below the seed). Along the arc each
    node scores its response less the same bias per mm. The polar path below the junction is dropped
    (it tends to run on down the chest wall along the arcs of the ribs below)."""
    lateral = _lateral_index(path, midline, sign)
    kept = np.nonzero(path.keep)[0]
    if kept.size < 3 or lateral > kept[-1]:
        return path
    reach = sign * (path.cols[lateral] - midline)
    posterior = path.response[: lateral + 1]
    bias = options.anterior_bias * float(np.median(posterior))
    if not np.isfinite(bias) or bias <= 0:
        return path
    end_col = midline + sign * options.medial_gap_mm / spacing_mm
    span = options.max_anterior_drop * reach
    sweep = _anterior_sweep(features, spacing_mm, (path.rows[lateral], path.cols[lateral]),
                            sign, end_col, span, bias, anterior_angles_deg(path.name, options), options, occupied)
    last = int(kept[-1])
    seglen = np.hypot(np.diff(path.rows), np.diff(path.cols)) * spacing_mm
    step_gain = (path.response[:-1] - bias) * seglen
    along = np.concatenate([[0.0], np.cumsum(step_gain[lateral:last])])  # arc score from lateral to node
    below = seed[0]
    if not on_arc:  # a seed on the posterior part is above the arc, by up to about one rib level
        below = float(np.clip(path.rows[lateral], seed[0], seed[0] + LEVEL_MM / spacing_mm))
    limit = below + options.junction_below_seed * reach
    best, best_i, best_node = -np.inf, lateral, None
    step_c = options.anterior_step_mm / spacing_mm
    dr = options.radial_step_mm / spacing_mm
    highest = below - options.junction_above_seed_mm / spacing_mm
    for offset, i in enumerate(range(lateral, last + 1)):
        if path.rows[i] < highest:  # the seed is on the rib: the branch leaves the arc about or below it
            continue
        if path.rows[i] > limit:
            break
        m = int(round(sign * (sweep.cols[0] - path.cols[i]) / step_c))
        j = int(round((path.rows[i] - sweep.rows[0]) / dr))
        if not (0 <= m < len(sweep.cols) - 1 and 0 <= j < len(sweep.rows)):
            continue
        total = along[offset] + sweep.value[m, j].max()
        if total > best:
            best, best_i, best_node = total, i, (m, j)
    branch = None if best_node is None else _sweep_path(sweep, *best_node)
    if branch is None or len(branch[0]) < 2:  # no branch: the rib ends on its arc
        path.keep[best_i + 1:] = False
        return path
    rows, cols, normals, halves, responses = branch
    window = max(1, int(options.height_smoothing) | 1)
    halves = ndimage.median_filter(halves, size=window, mode="nearest")
    out = _with_nodes(path, best_i, rows[1:], cols[1:], normals[1:], halves[1:], responses[1:])
    out.meta["anterior_from"] = best_i
    past_junction = np.arange(len(out.rows)) > best_i
    out.keep &= ~(past_junction & (sign * (out.cols - midline) < options.anterior_end_share * reach))
    return out


def _lateral_index(path: RibPath, midline: float, sign: int) -> int:
    return int(np.argmax((path.cols - midline) * sign))


def _trim(path: RibPath, spacing_mm: float, midline: float, sign: int, options) -> np.ndarray:
    """The visible rib: lateral of ``medial_gap_mm`` from the midline, and the anterior part
    up to where the edge-pair response fades (or ``max_anterior_drop`` below the lateral arc)."""
    keep = np.ones(len(path.rows), bool)
    lateral = _lateral_index(path, midline, sign)
    posterior = keep[: lateral + 1]
    reference = np.median(path.response[: lateral + 1][posterior]) if posterior.any() else np.median(path.response)
    smooth = ndimage.uniform_filter1d(path.response, 5, mode="nearest")
    reach = (path.cols[lateral] - midline) * sign
    for i in range(lateral + 1, len(path.rows)):
        if smooth[i] < options.fade_ratio * reference or path.rows[i] - path.rows[lateral] > (
                options.max_anterior_drop * reach):
            keep[i:] = False
            break
    return keep


def _steep(path: RibPath, options) -> np.ndarray:
    """Bool per path node: the path runs steeper than ``flat_within_deg`` from the horizontal there (the
    lateral arc, seen edge on); elsewhere the ray sees the rib's flat side."""
    return np.abs(path.normals[:, 0]) < np.cos(np.deg2rad(options.flat_within_deg))


def fill_half_heights(path: RibPath, spacing_mm: float, options) -> np.ndarray:
    """The mask's half-height (px) along the path: the measured one, at least ``flat_min_half_mm``
    where the path runs within ``flat_within_deg`` of the horizontal (the posterior and anterior
    parts, where the ray sees the rib's flat side: its full height, 12-15 mm), at most
    ``edge_on_max_half_mm`` where steeper (the lateral arc, where the ray runs along the chest wall
    and the run across is the rib's thickness). Both bounds hedge the path's error, too: a path a
    few mm off the rib's centre loses less of it."""
    return np.where(_steep(path, options), np.minimum(path.half_heights_px, options.edge_on_max_half_mm / spacing_mm),
                    np.maximum(path.half_heights_px, options.flat_min_half_mm / spacing_mm))


def arc_edge_pair_px(path: RibPath, features, spacing_mm: float, midline: float, options):
    """The rib's half-height (px) on its lateral arc, measured from the image, and the offset (px, along
    the normals) of its centre from the path there: over the steep kept nodes (beyond ``flat_within_deg``)
    within ``arc_window_mm`` rows of the lateral-most point, the edge pair (half-height from the fine
    set ``arc_search_half_mm``, centre up to ``arc_offset_mm`` off the path) with the best mean
    response; the half-height clipped to ``arc_min_half_mm``-``edge_on_max_half_mm`` (a rib's
    thickness, edge on). ``None`` if there is no such node or no edge pair."""
    sign = _side_sign(parse_rib_name(path.name)[0])
    lateral = _lateral_index(path, midline, sign)
    close = np.abs(path.rows - path.rows[lateral]) <= options.arc_window_mm / spacing_mm
    near = _arc_nodes(path, spacing_mm, midline, options, outer=False) & path.keep & close
    if not near.any():
        return None
    halves, step = _arc_search_halves_px(spacing_mm, options)
    best = _pooled_edge_pair(features, path.rows[near], path.cols[near], path.normals[near], halves,
                             options.arc_offset_mm / spacing_mm, step)
    if best is None:
        return None
    low, high = options.arc_min_half_mm / spacing_mm, options.edge_on_max_half_mm / spacing_mm
    return float(np.clip(best[0], low, high)), best[1]


def _arc_search_halves_px(spacing_mm: float, options) -> tuple[np.ndarray, float]:
    """The fine half-heights (px) ``arc_search_half_mm`` (from, to, step) tries on the arc, and their step."""
    start, stop, step = (v / spacing_mm for v in options.arc_search_half_mm)
    return np.arange(start, stop + 0.5 * step, step), step


def _pooled_edge_pair(features, rows, cols, normals, halves, max_offset_px, step):
    """(half-height, centre offset) px of the edge pair (rising edge at ``c - h``, falling at ``c + h``
    along the normals) with the best mean response over the nodes, ``c`` up to ``max_offset_px`` off
    the path (a path a few mm off the rib's centre is otherwise matched by a wider pair centred on it);
    ``None`` if no pair has a positive response."""
    offsets = np.arange(-halves[-1] - max_offset_px, halves[-1] + max_offset_px + 0.5 * step, step)
    across = np.array([_along_normal(features, rows + t * normals[:, 0], cols + t * normals[:, 1], normals[:, 0],
                                     normals[:, 1]) for t in offsets])  # (T, nodes)
    best, found = 0.0, None
    for h in halves:
        for centre in np.arange(-max_offset_px, max_offset_px + 0.5 * step, step):
            i, k = int(round((centre - h - offsets[0]) / step)), int(round((centre + h - offsets[0]) / step))
            value = float(np.mean(np.minimum(across[i], -across[k])))
            if value > best:
                best, found = value, (float(h), float(centre))
    return found


def fit_lateral_arc(path: RibPath, features, spacing_mm: float, midline: float, options) -> RibPath:
    """Sets the path's fill half-heights (``fill_half_heights``), the steep nodes (the lateral arc) given
    the half-height measured there (``arc_edge_pair_px``: the rib's thickness edge on, what ``Sr`` measures)
    instead of the bound ``edge_on_max_half_mm`` (and a floating rib's lateral end and the nodes close to the
    lateral-most column, ``_arc_nodes``). The nodes
    stay where they are (moving them onto the centre found cost Dice on the reference CT; moving only those
    near the lateral-most point did not lower the Sr error). Changes and returns ``path``."""
    halves = fill_half_heights(path, spacing_mm, options)
    measured = arc_edge_pair_px(path, features, spacing_mm, midline, options) if options.arc_width_search else None
    if measured is not None:
        halves = np.where(_arc_nodes(path, spacing_mm, midline, options), measured[0], halves)
    path.half_heights_px = halves
    return path


def _arc_nodes(path: RibPath, spacing_mm: float, midline: float, options, outer: bool = True) -> np.ndarray:
    """Bool per node: given the arc's measured half-height. The steep nodes (``_steep``), and on a floating
    rib (``meta['floating']``) every node within ``arc_window_mm`` rows of its lateral-most point: ribs 11-12
    are slim and end in a tip, their end is not the 12-15 mm tall flat side ``flat_min_half_mm`` assumes.
    With ``outer`` (the fill, not the measurement), on the ribs after ``arc_lateral_from`` (2) also every node
    within ``arc_lateral_mm`` (10) columns of the lateral-most one: where the anterior branch leaves the arc
    near its lateral-most point, the branch's first flat nodes (``flat_min_half_mm``, 6.5 mm) bulged out past
    the arc's outer edge, and ``Sr`` was measured on that bulge (on the reference CT up to 2x the true one).
    Ribs 1-2 turn at their lateral-most point in PA; there the row runs along the rib and the bound stays."""
    arc = _steep(path, options)
    side, number = parse_rib_name(path.name)
    sign = _side_sign(side)
    lateral = _lateral_index(path, midline, sign)
    if path.meta.get("floating"):
        return arc | (np.abs(path.rows - path.rows[lateral]) <= options.arc_window_mm / spacing_mm)
    if outer and options.arc_lateral_mm > 0 and number > options.arc_lateral_from:
        return arc | (sign * (path.cols[lateral] - path.cols) <= options.arc_lateral_mm / spacing_mm)
    return arc


def _fill(path: RibPath, shape) -> np.ndarray:
    """The mask between the rib's two edges (quadrilaterals between consecutive kept steps), with round
    joins (a disk of the half-height at every kept node between two kept steps): where the path turns
    sharply (rib 1 at its lateral-most point, the anterior branch's junction) the quads alone leave a
    notch on the outer side, and ``Sr``'s run there came out 20-40 % short."""
    from skimage import draw

    mask = np.zeros(shape, bool)
    upper = np.stack([path.rows, path.cols], 1) - path.half_heights_px[:, None] * path.normals
    lower = np.stack([path.rows, path.cols], 1) + path.half_heights_px[:, None] * path.normals
    for i in range(len(path.rows) - 1):
        if not (path.keep[i] and path.keep[i + 1]):
            continue
        quad = np.array([upper[i], upper[i + 1], lower[i + 1], lower[i]])
        rr, cc = draw.polygon(quad[:, 0], quad[:, 1], shape)
        mask[rr, cc] = True
    joins = path.keep[1:-1] & path.keep[:-2] & path.keep[2:]  # kept nodes between two kept steps (no end caps)
    for i in np.nonzero(joins)[0] + 1:  # round joins: where the path turns, no notch between its quads
        rr, cc = draw.disk((path.rows[i], path.cols[i]), path.half_heights_px[i], shape=shape)
        mask[rr, cc] = True
    return mask


def _finish(candidate: _RibCandidate, start_j: int, spacing_mm, midline, options) -> RibPath:
    path = _trace(candidate.problem, candidate.nxt, candidate.nxt_phase, start_j)
    path.name = rib_name(*candidate.key)
    path.score = float(candidate.start_value[start_j])
    window = max(1, int(options.height_smoothing) | 1)
    path.half_heights_px = ndimage.median_filter(path.half_heights_px, size=window, mode="nearest")
    path.keep = _trim(path, spacing_mm, midline, candidate.problem.side_sign, options)
    return path


def track_side(features, spacing_mm, seeds: dict, midline: float, options, lung_mask=None,
               bands: dict | None = None) -> dict[str, RibPath]:
    """Follow every seeded rib of one side (``seeds`` = ``{(side, n): (row, col)}``, one side);
    ``bands`` ``{(side, n): (row, col)}`` are points on the ribs' posterior bands, if known."""
    keys = sorted(seeds, key=lambda key: key[1])
    bands = bands or {}
    if options.joint_fit and len(keys) >= 2:
        variants = [_seed_variants(features, spacing_mm, key, seeds[key], midline, lung_mask, options, bands.get(key))
                    for key in keys]
        picked = _joint_medial_ends(variants, spacing_mm, options)
        candidates, chosen = [c for c, _ in picked], [j for _, j in picked]
        if options.band_override_mm > 0:  # top down: a rib moved onto its band frees the band of the rib below
            traced = [_trace(c.problem, c.nxt, c.nxt_phase, j) for c, j in zip(candidates, chosen)]
            for i, key in enumerate(keys):
                if key in bands:
                    others = traced[:i] + traced[i + 1:]
                    picked = _trust_band(candidates[i], chosen[i], traced[i], features, spacing_mm, midline,
                                         bands[key], options, others)
                    if picked[0] is not candidates[i] or picked[1] != chosen[i]:
                        candidates[i], chosen[i] = picked
                        traced[i] = _trace(candidates[i].problem, candidates[i].nxt, candidates[i].nxt_phase,
                                           chosen[i])
    else:
        candidates = [_seed_candidate(features, spacing_mm, key, seeds[key], midline, lung_mask, options,
                                      bands.get(key)) for key in keys]
        pick = _ladder_medial_ends if len(candidates) >= 3 else _chain_medial_ends
        chosen = pick(candidates, spacing_mm, options)
    paths = {}
    for candidate, start_j in zip(candidates, chosen):
        path = _finish(candidate, start_j, spacing_mm, midline, options)
        if options.recentre:
            lateral_row = float(path.rows[_lateral_index(path, midline, candidate.problem.side_sign)])
            again = _solve_rib(features, spacing_mm, candidate.key, candidate.seed, midline, lateral_row, options)
            medial_row = float(path.rows[0])
            target = np.argmin(np.abs(again.medial_rows() - medial_row))
            window = np.abs(again.medial_rows() - medial_row) <= options.level_spacing_mm[0] / (2 * spacing_mm)
            values = np.where(window & np.isfinite(again.start_value), again.start_value, -np.inf)
            start_j = int(np.argmax(values)) if np.isfinite(values).any() else int(target)
            if np.isfinite(again.start_value[start_j]):
                path = _finish(again, start_j, spacing_mm, midline, options)
        paths[path.name] = path
    if options.anterior_branch:
        _add_anterior_parts(paths, features, spacing_mm, {c.key: (c.seed, c.on_arc) for c in candidates}, midline,
                            options)
    return paths


def _add_anterior_parts(paths: dict, features, spacing_mm, seeds: dict, midline, options) -> None:
    """Give every rib of one side (bottom up: a branch only descends, so it can only take a lower
    rib's band, and those have claimed theirs) the anterior part branching off its lateral arc
    (``_with_anterior``), where the other ribs' masks (the paths found, the anterior parts chosen
    so far) do not count as evidence. ``seeds``: ``{(side, n): ((row, col), on_arc)}``."""
    shape = features["detail"].shape
    masks = {name: _fill(path, shape) for name, path in paths.items()}
    for key in sorted(seeds, key=lambda key: -key[1]):
        name = rib_name(*key)
        sign = _side_sign(key[0])
        if key[1] >= options.floating_ribs_from:
            paths[name] = _floating_rib(paths[name], features, spacing_mm, midline, sign, options)
        else:
            occupied = None
            if options.anterior_occupied:
                occupied = np.zeros(shape, bool)
                for other, mask in masks.items():
                    if other != name:
                        occupied |= mask
            paths[name] = _with_anterior(paths[name], features, *seeds[key], spacing_mm, midline, sign, options,
                                         occupied)
        masks[name] = _fill(paths[name], shape)


def _floating_rib(path: RibPath, features, spacing_mm: float, midline: float, sign: int, options) -> RibPath:
    """A floating rib (from ``floating_ribs_from``: 11, 12) has no anterior part: it ends free at its tip in
    the abdominal wall, in PA down and out from the spine. Its path ends at its lateral-most point (the
    polar path's falling part and the anterior branch drew a hook back medially, and the V doubled the run
    ``Sr`` measures there) and is followed on to the tip (``_extend_tip``); ``fit_lateral_arc`` gives its
    lateral end the arc's measured half-height (``meta['floating']``). Returns the path."""
    path.keep[_lateral_index(path, midline, sign) + 1:] = False
    path.meta["floating"] = True
    return _extend_tip(path, features, spacing_mm, options) if options.tip_max_mm > 0 else path


def _extend_tip(path: RibPath, features, spacing_mm: float, options) -> RibPath:
    """The path followed on from its last kept node toward a floating rib's tip (the polar path's slope limit
    keeps it from running out radially): 2 mm steps, each turning by up to ``tip_turn_deg`` (at most
    ``tip_total_deg`` from the direction of the path's last ``tip_chord_mm``) to the best edge pair
    (half-heights of ``arc_search_half_mm``), until the response falls below ``tip_fade`` of the kept
    path's median, the image ends, or ``tip_max_mm``. Returns a new path (or ``path`` if nothing is added)."""
    kept = np.nonzero(path.keep)[0]
    if kept.size < 3:
        return path
    last = int(kept[-1])
    points = np.stack([path.rows, path.cols], 1)
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))]) * spacing_mm
    back = int(np.searchsorted(along, along[last] - options.tip_chord_mm))
    chord = points[last] - points[min(back, last - 1)]
    if np.linalg.norm(chord) == 0:
        return path
    chord = chord / np.linalg.norm(chord)
    reference = float(np.median(path.response[kept]))
    halves, _ = _arc_search_halves_px(spacing_mm, options)
    step = 2.0 / spacing_mm
    shape = features["detail"].shape
    current, angle, added = points[last], 0.0, []
    for _ in range(int(options.tip_max_mm / 2.0)):
        angles = np.clip(angle + np.deg2rad(np.linspace(-options.tip_turn_deg, options.tip_turn_deg, 5)),
                         -np.deg2rad(options.tip_total_deg), np.deg2rad(options.tip_total_deg))
        cos, sin = np.cos(angles), np.sin(angles)
        dirs = np.stack([cos * chord[0] - sin * chord[1], sin * chord[0] + cos * chord[1]], 1)
        candidates = current[None, :] + step * dirs
        normals = np.stack([-dirs[:, 1], dirs[:, 0]], 1)
        response, half = _edge_pair(features, candidates[:, 0], candidates[:, 1], normals[:, 0], normals[:, 1],
                                    halves)
        best = int(np.argmax(response))
        r, c = candidates[best]
        if response[best] < options.tip_fade * reference or not (0 <= r <= shape[0] - 1 and 0 <= c <= shape[1] - 1):
            break
        added.append((r, c, *normals[best], half[best], response[best]))
        current, angle = candidates[best], angles[best]
    if not added:
        return path
    rows, cols, normal_row, normal_col, halves_px, responses = (np.array(v) for v in zip(*added))
    return _with_nodes(path, last, rows, cols, np.stack([normal_row, normal_col], 1), halves_px, responses)


def _with_nodes(path: RibPath, last: int, rows, cols, normals, halves_px, responses) -> RibPath:
    """A new path: ``path``'s nodes up to ``last`` (their keep flags as they are), then the given nodes, kept."""
    head = slice(0, last + 1)
    return RibPath(path.name, np.concatenate([path.rows[head], rows]), np.concatenate([path.cols[head], cols]),
                   np.concatenate([path.normals[head], normals]),
                   np.concatenate([path.half_heights_px[head], halves_px]),
                   np.concatenate([path.response[head], responses]),
                   np.concatenate([path.keep[head], np.ones(len(rows), bool)]), path.score, dict(path.meta))


def segment_ribs(pa: np.ndarray, spacing_mm: float, seeds: dict[str, tuple[float, float]],
                 lung_mask: np.ndarray | None = None, options: RibSegmentationOptions | None = None,
                 progress=None) -> dict[str, np.ndarray]:
    """One mask per seeded rib: ``{'rib_left_3': bool mask of pa.shape, ...}``.

    ``seeds`` ``{'L3': (row, col), 'R3': ...}`` are PA pixels inside the ribs (best on the
    lateral arc, as a user clicks). ``lung_mask`` (optional, PA shape) helps to find the
    midline. Bad seeds (bad label, outside the image, wrong side of the spine, two for
    one rib) raise ``GeometryError`` naming the seed.
    """
    return segment_rib_paths(pa, spacing_mm, seeds, lung_mask, options, progress)[0]


def segment_rib_paths(pa, spacing_mm, seeds, lung_mask=None, options=None, progress=None, midline_col=None):
    """``segment_ribs`` with the rib centrelines (``RibPath``) and the midline column (px)."""
    spacing = check_spacing(spacing_mm, "PA pixel spacing")[0]
    options = options or RibSegmentationOptions()
    report = progress or (lambda fraction, message: None)
    pa = np.asarray(pa)
    if pa.ndim != 2:
        raise InputImageError(f"the PA image must be 2D, got shape {pa.shape}")
    if lung_mask is not None and np.shape(lung_mask) != pa.shape:
        raise MaskError(f"the lung mask is {np.shape(lung_mask)}, the PA image {pa.shape}")
    report(0.05, "finding the midline")
    midline = estimate_midline(pa, spacing, lung_mask) if midline_col is None else float(midline_col)
    checked = check_seeds(seeds, pa.shape, midline)
    scale = (chest_scale(lung_mask, spacing) if options.normalise_chest and lung_mask is not None
             and np.any(lung_mask) else ChestScale())
    if scale.size != 1.0 or scale.stretch != 1.0:
        return _on_reference_chest(pa, spacing, seeds, lung_mask, options, progress, midline, scale)
    report(0.15, "oriented edge filtering")
    features = edge_features(pa, spacing, options)
    lung = None if lung_mask is None else np.asarray(lung_mask, bool)
    bands = {}
    if options.use_posterior_bands and lung is not None and lung.any():
        bands = {parse_seed_label(label): point for label, point in
                 posterior_band_seeds(features["detail"], spacing, lung, midline, options.band_min_share).items()}
    paths = {}
    for index, side in enumerate(("left", "right")):
        side_seeds = {key: point for key, point in checked.items() if key[0] == side}
        if side_seeds:
            report(0.2 + 0.4 * index, f"following the {side} ribs")
            paths.update(track_side(features, spacing, side_seeds, midline, options, lung, bands))
    report(0.95, "filling the ribs")
    for path in paths.values():
        fit_lateral_arc(path, features, spacing, midline, options)
    masks = {name: _fill(path, pa.shape) for name, path in paths.items()}
    if options.medial_cut:
        spine = spine_columns(pa, spacing, midline, lung, options) if options.spine_line else np.full(
            pa.shape[0], float(midline))
        masks = {name: cut_medial(mask, parse_rib_name(name)[0], spine, options.medial_cut_mm / spacing)
                 for name, mask in masks.items()}
    report(1.0, "ribs done")
    return masks, paths, midline


def _on_reference_chest(pa, spacing, seeds, lung_mask, options, progress, midline, scale: ChestScale):
    """``segment_rib_paths`` on the image mapped to the reference chest's size and proportions (``scale``), with
    the masks, the paths' columns and normals, and the midline mapped back to ``pa``'s pixels."""
    k = scale.stretch
    masks, paths, _ = segment_rib_paths(
        scale.image(pa), scale.spacing_mm(spacing), scale.points(seeds), scale.image(np.asarray(lung_mask, bool)),
        replace(options, normalise_chest=False), progress, (midline + 0.5) * k - 0.5)
    for path in paths.values():
        path.cols = (path.cols + 0.5) / k - 0.5
        normals = path.normals * np.array([1.0, k])
        path.normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        path.meta["chest_scale"] = (scale.height, scale.width)
    return {name: scale.mask_back(mask, pa.shape) for name, mask in masks.items()}, paths, midline


# --- seed proposal -----------------------------------------------------------------------------

SEED_COLUMN_FRACTION = 0.5  # seeds on the posterior ribs, this share of the way from the midline to the lung's side
MIN_PEAK_SHARE = 0.2  # a band this much less prominent than the clearest rib on the column is noise
APEX_RIB = 3  # the rib whose posterior part crosses that column at the lung apex's height (reference CT)


def _lung_mask_of(pa: np.ndarray, spacing_mm: float) -> np.ndarray:
    from .lung_fields import segment_lung_fields
    from .radiograph import PA, Radiograph

    return segment_lung_fields(Radiograph(np.asarray(pa, np.float32), (spacing_mm, spacing_mm), PA)).mask


def posterior_band_seeds(detail: np.ndarray, spacing_mm: float, lung: np.ndarray, midline: float,
                         min_peak_share: float = MIN_PEAK_SHARE, reference_rank: int = 1) -> dict:
    """Numbered points on the posterior ribs' bands: ``{'L4': (row, col), ...}`` (see ``propose_rib_seeds``);
    a band less prominent than ``min_peak_share`` of the ``reference_rank``-th clearest one on its column (1: the
    clearest) is taken for noise."""
    from scipy import signal

    detail = ndimage.gaussian_filter(detail, 2.5 / spacing_mm)
    level = LEVEL_MM / spacing_mm
    seeds = {}
    columns = np.arange(lung.shape[1])
    for sign, prefix in ((1, "L"), (-1, "R")):
        half = lung & ((columns[None, :] - midline) * sign > 0)
        if not half.any():
            continue
        apex = int(np.nonzero(half.any(axis=1))[0].min())
        cols = np.nonzero(half.any(axis=0))[0]
        lateral = cols.max() if sign > 0 else cols.min()
        col = int(round(midline + SEED_COLUMN_FRACTION * (lateral - midline)))
        rows = np.nonzero(half[:, col])[0]
        if rows.size < level:
            continue
        profile = detail[rows.min():rows.max() + 1, col]
        peaks, properties = signal.find_peaks(profile, distance=max(1, int(0.5 * level)), prominence=1e-6)
        if not peaks.size:
            continue
        prominences = np.sort(properties["prominences"])
        reference = prominences[-min(reference_rank, prominences.size)]
        strong = properties["prominences"] >= min_peak_share * reference  # not noise
        best = {}
        for peak, prominence in zip(peaks[strong], properties["prominences"][strong]):
            row = rows.min() + int(peak)
            number = APEX_RIB + int(round((row - apex) / level))
            if 1 <= number <= NUMBER_OF_RIBS and (number not in best or prominence > best[number][1]):
                best[number] = ((float(row), float(col)), prominence)
        seeds.update({f"{prefix}{n}": point for n, (point, _) in sorted(best.items())})
    return seeds


def propose_rib_seeds(pa: np.ndarray, spacing_mm: float, lung_mask: np.ndarray | None = None,
                      options: RibSegmentationOptions | None = None) -> dict[str, tuple[float, float]]:
    """Proposed rib seeds ``{'L4': (row, col), ...}`` (PA pixels) for the user to correct.

    In each lung field, the detail image's bright bands along the column ``SEED_COLUMN_FRACTION``
    of the way from the midline to the lung's side are the posterior ribs; each band is
    numbered by its height below the lung apex, one rib per ``LEVEL_MM``, starting from
    ``APEX_RIB`` (learned from the one reference CT: check the numbers before segmenting). A chest of another
    size or proportions is mapped to the reference's first (``RibSegmentationOptions.normalise_chest``), so the
    levels are counted in its own rib spacing. A band less prominent than ``MIN_PEAK_SHARE`` of the second clearest
    one is noise: on a real DX radiograph (medcv's) one band on the right was 4-7 times as prominent as those below
    it, and with the share of the clearest only R4, R7 and R10 were proposed.
    """
    spacing = check_spacing(spacing_mm, "PA pixel spacing")[0]
    options = options or RibSegmentationOptions()
    pa = np.asarray(pa)
    if pa.ndim != 2:
        raise InputImageError(f"the PA image must be 2D, got shape {pa.shape}")
    lung = np.asarray(lung_mask, bool) if lung_mask is not None else _lung_mask_of(pa, spacing)
    if lung.shape != pa.shape:
        raise MaskError(f"the lung mask is {lung.shape}, the PA image {pa.shape}")
    if not lung.any():
        raise MaskError("the lung mask is empty: no lung field to propose rib seeds in")
    scale = chest_scale(lung, spacing) if options.normalise_chest else ChestScale()
    image, spacing_used, lung_used = scale.image(pa), scale.spacing_mm(spacing), scale.image(lung)
    midline = estimate_midline(image, spacing_used, lung_used)
    seeds = scale.points_back(posterior_band_seeds(edge_features(image, spacing_used, options)["detail"],
                                                   spacing_used, lung_used, midline, reference_rank=2))
    if not seeds:
        raise MaskError("no rib found in the lung fields to propose a seed on")
    return seeds
