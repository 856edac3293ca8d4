"""Anatomical priors for the PA lung fields (beyond method.md section 3).

The convex apex prior: the top of each lung field is a dome, convex in the PA view. The first rib and
the clavicle cross it, and their bright edges leave dents that the profile placement takes for the
border; the top ``apex_convex_mm`` of each lung field is replaced by its convex hull (``convex_apices``).

The superior mediastinum prior: above the hila the mediastinum (trachea, superior vena cava,
brachiocephalic veins, aortic arch) lies over the spine, so the medial border of each upper lung
field stays a minimum distance (mm) from the spine's centre line. Where the profile placement left
the lung field closer than that, the pixels that are brighter than the lung of their own row are taken
off, as one run from the medial border: the superior vena cava is a soft-tissue shoulder over which
the image is only slightly brighter than lung, so the profiles' first rise often lies past it, next
to the spine. On the left the aortic knob is a dense silhouette, so a stronger evidence share can be asked there.

The symmetric apex prior: the two apices lie at about the same height along the spine (on the reference CT
15 mm apart). Where one lung field's top lies more than ``apex_symmetry_mm`` further down the spine than the other's,
its apex was lost under the clavicle and the first rib (on a processed digital radiograph they can make the apex
brighter than the neck above it, so no threshold finds it): ``symmetric_apices`` completes it by the other field's
apex reflected about the spine's centre line, joined to the field by a convex hull.

The costophrenic recess prior: the lateral costophrenic sulcus is a narrow, deep wedge of lung between the
chest wall and the diaphragm. The profiles, placed on normals of a smooth outline, cut it off where it narrows,
and the lung field ends a few centimetres above its tip. ``costophrenic_recesses`` follows the dark valley down
from each lung field's lowest lateral point, row by row, as long as it is darker than both its flanks, and adds the
valley's pixels (on the reference CT's simulations the truth's recess reached 10-30 mm below the refined outline).

Lengths are in mm; image rows run toward the feet, columns toward the patient's left (the patient's
right lung is on the image's left). Labels follow ``lung_fields``: LEFT (1), RIGHT (2).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull, QhullError
from skimage.draw import polygon

from .lung_fields import LEFT, RIGHT, lung_contrast

SPINE_VERTICAL_SMOOTHING_MM = 15.0  # vertebrae and discs blur into one bright band
SPINE_HORIZONTAL_SMOOTHING_MM = 3.0
SPINE_BRIGHT_SHARE = 0.4  # the spine is the brightest 40 % of the row between the two lungs
SPINE_ROWS_SHARE = 0.6  # the centre line is fitted on the top 60 % of the shared lung height
EVIDENCE_VERTICAL_SMOOTHING_MM = 10.0  # smooths ribs (across) but keeps the vena cava's edge (along)
MIN_SPINE_ROWS = 5
EVIDENCE_HORIZONTAL_SMOOTHING_MM = 1.0  # little, so the spine's edge does not bleed into the lung
ROW_LUNG_PERCENTILE = 10.0  # a row's dark lung: this percentile of its smoothed lung pixels (robust to noise)


def convex_apices(labels: np.ndarray, depth_px: float) -> np.ndarray:
    """Lung fields whose top ``depth_px`` rows (from each field's top-most row) are made convex.

    Only background pixels are added (a lung never takes the other lung's pixels); ``depth_px`` <= 0
    returns the labels unchanged.
    """
    from skimage.morphology import convex_hull_image

    out = labels.copy()
    if depth_px <= 0:
        return out
    for value in (LEFT, RIGHT):
        rows = np.flatnonzero((labels == value).any(axis=1))
        if not rows.size:
            continue
        top, stop = rows[0], rows[0] + int(round(depth_px))
        cap = labels[top:stop] == value
        if cap.sum() < 3:
            continue
        hull = convex_hull_image(cap)
        out[top:stop][hull & (labels[top:stop] == 0)] = value
    return out


def shared_rows(labels: np.ndarray) -> tuple[int, int] | None:
    """First and last row (px) that both lung fields reach, or None if they share none."""
    spans = []
    for value in (LEFT, RIGHT):
        rows = np.flatnonzero((labels == value).any(axis=1))
        if not rows.size:
            return None
        spans.append((rows[0], rows[-1]))
    top, bottom = max(s[0] for s in spans), min(s[1] for s in spans)
    return (int(top), int(bottom)) if bottom > top else None


def spine_centre_line(image: np.ndarray, labels: np.ndarray, spacing_mm: float) -> np.ndarray | None:
    """The spine's centre line between the lung fields as ``(slope, intercept)``: col = slope * row + intercept.

    On each row of the top ``SPINE_ROWS_SHARE`` of the height both lungs share, the centre is the
    centroid of the brightest ``SPINE_BRIGHT_SHARE`` of the (vertically smoothed) intensity between
    the right lung's medial-most and the left lung's medial-most pixel; a straight line is fitted to
    the centres, twice dropping rows far from it (a clavicle head, the aortic knob). Returns None
    when fewer than ``MIN_SPINE_ROWS`` rows give a centre.
    """
    span = shared_rows(labels)
    if span is None:
        return None
    smooth = ndimage.gaussian_filter(image.astype(np.float32), (SPINE_VERTICAL_SMOOTHING_MM / spacing_mm,
                                                                SPINE_HORIZONTAL_SMOOTHING_MM / spacing_mm))
    top, bottom = span
    rows, centres = [], []
    for row in range(top, top + int(SPINE_ROWS_SHARE * (bottom - top))):
        right_cols, left_cols = np.flatnonzero(labels[row] == RIGHT), np.flatnonzero(labels[row] == LEFT)
        if not right_cols.size or not left_cols.size or left_cols.min() - right_cols.max() < 3:
            continue
        start, stop = right_cols.max(), left_cols.min()
        segment = smooth[row, start:stop + 1]
        weights = np.clip(segment - np.percentile(segment, 100 * (1 - SPINE_BRIGHT_SHARE)), 0, None)
        if weights.sum() <= 0:
            continue
        rows.append(row)
        centres.append(start + float((np.arange(len(segment)) * weights).sum() / weights.sum()))
    if len(rows) < MIN_SPINE_ROWS:
        return None
    rows, centres = np.array(rows, float), np.array(centres)
    keep = np.ones(len(rows), bool)
    for _ in range(2):
        line = np.polyfit(rows[keep], centres[keep], 1)
        residual = np.abs(np.polyval(line, rows) - centres)
        keep = residual <= 2.5 * np.median(residual[keep]) + 1.0
    return np.polyfit(rows[keep], centres[keep], 1)


def within_lungs_smoothed(image: np.ndarray, lungs: np.ndarray, sigma_px) -> np.ndarray:
    """``image`` smoothed (Gaussian, ``sigma_px`` as (rows, cols)) over the lung pixels only, so the
    bright surroundings of the apices and bases do not leak in (normalised convolution)."""
    weight = ndimage.gaussian_filter(lungs.astype(np.float32), sigma_px)
    total = ndimage.gaussian_filter(np.where(lungs, image, 0).astype(np.float32), sigma_px)
    return np.where(weight > 1e-3, total / np.maximum(weight, 1e-3), image)


def medial_shoulder(brightness: np.ndarray, near: np.ndarray, level: float, medial_end_last: bool) -> np.ndarray:
    """The run of ``near`` pixels brighter than ``level`` that starts at the medial end of one lung's row.

    ``brightness`` and ``near`` are one row of one lung field (its pixels in column order); the medial
    end is the last pixel for the patient's right lung (image left), the first for the left lung. Only
    a run touching the mediastinum is taken, so a bright spot inside the lung (a vessel) never is.
    """
    bright = near & (brightness > level)
    order = slice(None, None, -1) if medial_end_last else slice(None)
    return np.cumprod(bright[order]).astype(bool)[order]


def superior_mediastinum_prior(image: np.ndarray, labels: np.ndarray, spacing_mm: float, right_mm: float,
                               left_mm: float, extent: float, evidence: float,
                               left_evidence: float | None = None) -> np.ndarray:
    """Lung fields with the superior mediastinum kept free (see the module docstring).

    In the top ``extent`` of the height both lungs share, on each row and each side, the pixels closer than
    ``right_mm`` (``left_mm``) to the spine's centre line that, smoothed ``EVIDENCE_VERTICAL_SMOOTHING_MM``
    along the rows, are brighter than that row's dark lung (the ``ROW_LUNG_PERCENTILE`` of the lung field's
    row) by ``evidence`` of the contrast between it and the spine's centre line on the row, are taken off,
    as one run from the medial border (the vena cava's shoulder; on the left ``left_evidence``, default
    ``evidence``: the aortic knob). The reference is the row's own lung, not
    the whole upper lung field: the apices are brighter than the lung beside the vena cava. ``image`` should
    be the normalised image before any presmoothing (the spine's blurred edge is no vena cava). A distance of
    0 leaves that side alone; without a spine centre line the labels are returned unchanged.
    """
    line = spine_centre_line(image, labels, spacing_mm)
    span = shared_rows(labels)
    if line is None or span is None or (right_mm <= 0 and left_mm <= 0):
        return labels.copy()
    top, bottom = span
    rows = np.arange(labels.shape[0])
    upper = (rows >= top) & (rows < top + extent * (bottom - top))
    centre = np.polyval(line, rows)
    toward_left_mm = (np.arange(labels.shape[1])[None, :] - centre[:, None]) * spacing_mm
    near = upper[:, None] & (((labels == RIGHT) & (toward_left_mm > -right_mm) & (right_mm > 0))
                             | ((labels == LEFT) & (toward_left_mm < left_mm) & (left_mm > 0)))
    if not near.any():
        return labels.copy()
    sigma_px = (EVIDENCE_VERTICAL_SMOOTHING_MM / spacing_mm, EVIDENCE_HORIZONTAL_SMOOTHING_MM / spacing_mm)
    smooth = within_lungs_smoothed(image, labels > 0, sigma_px)
    spine = ndimage.gaussian_filter(image.astype(np.float32), sigma_px)
    out = labels.copy()
    for row in np.flatnonzero(near.any(axis=1)):
        spine_level = float(spine[row, int(np.clip(round(centre[row]), 0, labels.shape[1] - 1))])
        for value in (LEFT, RIGHT):
            cols = np.flatnonzero(labels[row] == value)
            if not near[row, cols].any():
                continue
            lung = float(np.percentile(smooth[row, cols], ROW_LUNG_PERCENTILE))
            share = evidence if value == RIGHT or left_evidence is None else left_evidence
            level = lung + share * max(spine_level - lung, 0.0)
            out[row, cols[medial_shoulder(smooth[row, cols], near[row, cols], level, value == RIGHT)]] = 0
    return out


APEX_JOIN_MM = 30.0  # the reflected apex is joined to the field over this far below the field's own top


def _axis(line, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A point (row, col) on the spine's centre line and its unit direction (down the image); without a line the
    vertical half-way between the two fields."""
    if line is not None:
        slope, intercept = line
        return np.array([0.0, intercept]), np.array([1.0, slope]) / np.hypot(1.0, slope)
    cols = {value: np.flatnonzero((labels == value).any(axis=0)) for value in (LEFT, RIGHT)}
    return np.array([0.0, 0.5 * (cols[RIGHT].max() + cols[LEFT].min())]), np.array([1.0, 0.0])


def symmetric_apices(image: np.ndarray, labels: np.ndarray, spacing_mm: float, max_offset_mm: float,
                     max_share: float = 1.0) -> tuple[np.ndarray, str | None]:
    """Lung fields with a lost apex completed from the other side (see the module docstring), and a warning
    saying so (None when nothing was done).

    Heights are taken along the spine's centre line (``spine_centre_line``, so a tilted image is not taken for
    a lost apex); the higher field's pixels down to ``APEX_JOIN_MM`` below the lower field's top are reflected
    about the line, and the convex hull of them and the lower field's pixels above that height is added to the
    lower field (background pixels, no further from the line than the lower field reaches above that height: the
    other lung may be the wider one). ``max_offset_mm`` <= 0 changes nothing, and so does an offset of more than
    ``max_share`` of the taller field's height: two regions that far apart are no pair of lungs
    (``lung_fields.check_plausible`` refuses them, a lateral image given as the PA).
    """
    if max_offset_mm <= 0 or shared_rows(labels) is None:
        return labels.copy(), None
    origin, along = _axis(spine_centre_line(image, labels, spacing_mm), labels)
    normal = np.array([-along[1], along[0]])
    points = {value: np.argwhere(labels == value).astype(float) for value in (LEFT, RIGHT)}
    height = {value: (p - origin) @ along for value, p in points.items()}
    top = {value: float(h.min()) for value, h in height.items()}
    high, low = (LEFT, RIGHT) if top[LEFT] < top[RIGHT] else (RIGHT, LEFT)
    offset_mm = (top[low] - top[high]) * spacing_mm
    taller = max(float(h.max() - h.min()) for h in height.values())
    if offset_mm <= max_offset_mm or top[low] - top[high] > max_share * taller:
        return labels.copy(), None
    stop = top[low] + APEX_JOIN_MM / spacing_mm
    cap = points[high][height[high] <= stop]
    reflected = cap - 2.0 * ((cap - origin) @ normal)[:, None] * normal[None, :]
    own = points[low][height[low] <= stop]
    corners = np.vstack([reflected, own])
    try:
        hull = corners[ConvexHull(corners).vertices]
    except QhullError:
        return labels.copy(), None
    rows, cols = polygon(hull[:, 0], hull[:, 1], labels.shape)
    pixels = np.column_stack([rows, cols]).astype(float)
    side_sign = np.sign(np.median((own - origin) @ normal))  # the lower field's side of the line
    reach = float(np.max(side_sign * ((own - origin) @ normal)))  # its own lateral-most point there
    out = labels.copy()
    free = (out[rows, cols] == 0) & (side_sign * ((pixels - origin) @ normal) <= reach)
    out[rows[free], cols[free]] = low
    side = "left" if low == LEFT else "right"
    return out, (f"the {side} lung field's top lay {offset_mm:.0f} mm lower along the spine than the other's: its "
                 f"apex was taken as the other's mirrored (the clavicle and the first rib hide it; "
                 f"{free.sum() * spacing_mm ** 2 / 100:.0f} cm2 added, check it)")


RECESS_SIGMA_MM = 1.0  # smoothing of the image the recess is followed on (noise, not the valley's width)
RECESS_STEP_MM = 2.0  # from one row to the next, the valley's centre moves at most this far sideways
RECESS_FLANK_MM = 5.0  # the valley's flanks (chest wall, diaphragm) are compared this far either side of its centre
RECESS_DEPTH_SHARE = 0.1  # the valley is darker than both flanks by this share of the lung-to-surroundings contrast
LATERAL_TIP_SHARE = 0.2  # the recess starts in the lateral 20 % of a lung field's width


def lateral_base_point(region: np.ndarray, value: int) -> tuple[int, int]:
    """(row, col) of the lowest pixel of ``region`` in its lateral ``LATERAL_TIP_SHARE`` of columns (of several, the
    lateral-most): the tip of the lateral costophrenic angle (lateral: image left for the patient's right lung)."""
    rows, cols = np.nonzero(region)
    low, high = cols.min(), cols.max()
    width = high - low + 1
    lateral = cols <= low + LATERAL_TIP_SHARE * width if value == RIGHT else cols >= high - LATERAL_TIP_SHARE * width
    row = rows[lateral].max()
    at_row = cols[lateral & (rows == row)]
    return int(row), int(at_row.min() if value == RIGHT else at_row.max())


def valley_run(row: np.ndarray, centre: int, depth: float, flank_px: int) -> tuple[int, int]:
    """First and last column of the pixels around ``centre`` darker than half-way up the valley's ``depth``."""
    half = row[centre] + 0.5 * depth
    start = stop = centre
    while start > centre - flank_px and row[start - 1] < half:
        start -= 1
    while stop < centre + flank_px and row[stop + 1] < half:
        stop += 1
    return start, stop


def costophrenic_recesses(image: np.ndarray, labels: np.ndarray, spacing_mm: float, max_length_mm: float) -> np.ndarray:
    """Lung fields with each lateral costophrenic recess followed down (see the module docstring).

    From ``lateral_base_point`` the valley is followed one row at a time for at most ``max_length_mm``: its centre
    is the darkest pixel (``image`` smoothed ``RECESS_SIGMA_MM``) within ``RECESS_STEP_MM`` of the last centre, and
    the recess ends where that pixel is no longer darker than both pixels ``RECESS_FLANK_MM`` beside it by
    ``RECESS_DEPTH_SHARE`` of the lung fields' contrast with their surroundings. The pixels darker than half-way up
    each row's valley are added; only background pixels are taken. ``max_length_mm`` <= 0 changes nothing.
    """
    out = labels.copy()
    lungs = labels > 0
    if max_length_mm <= 0 or not lungs.any():
        return out
    smooth = ndimage.gaussian_filter(image.astype(np.float32), RECESS_SIGMA_MM / spacing_mm)
    step_px = max(1, int(round(RECESS_STEP_MM / spacing_mm)))
    flank_px = max(2, int(round(RECESS_FLANK_MM / spacing_mm)))
    min_depth = RECESS_DEPTH_SHARE * lung_contrast(image, lungs, int(round(RECESS_FLANK_MM / spacing_mm)))
    height, width = image.shape
    for value in (LEFT, RIGHT):
        region = labels == value
        if not region.any():
            continue
        tip_row, centre = lateral_base_point(region, value)
        for row in range(tip_row + 1, min(height, tip_row + 1 + int(max_length_mm / spacing_mm))):
            start, stop = max(centre - step_px, flank_px), min(centre + step_px + 1, width - flank_px - 1)
            if stop <= start:
                break
            centre = start + int(np.argmin(smooth[row, start:stop]))
            depth = min(smooth[row, centre - flank_px], smooth[row, centre + flank_px]) - smooth[row, centre]
            if depth < min_depth:
                break
            first, last = valley_run(smooth[row], centre, depth, flank_px)
            segment = out[row, first:last + 1]
            segment[segment == 0] = value
    return out
