"""Automatic proposal of the lateral rib-cage border points (method.md section 2, **beyond**).

The user normally clicks one point per rib on the rib cage's rear border (``P<n>``) and
points on its front border (``A<n>``) of the lateral image; this proposes them so the user
only corrects them. Each row is scanned inward from the skin:

- rear (``onset_rear_border``): the first strong onset of bone. Inside the rear-most rib the
  ray's path through bone grows from zero, so the intensity profile bends upward right at the
  border (a peak of its second derivative along the row); the brightest column of the rib lies
  a rib's thickness further in. Onsets within ``SKIN_SKIP_MM`` of the skin (the skin and the fat
  under it) are skipped. Where both sides' ribs show (a rotated chest) the outer contour is taken.
  Over the first ``APEX_CAP_LEVELS`` rib levels below the lung apex, where the cage curves forward
  under the shoulder girdle, the scapulae and the spine's posterior elements lie behind the ribs
  and give the first onset: there the more anterior of the onset and the first bright peak (as
  for the front, below) is taken (``rear_border``).
- front (``first_peak_borders``): the first bright peak of the smoothed image (the chest
  wall's ribs; the subcutaneous tissue before it is darker) moved out by half a rib thickness
  (``RIB_HALF_MM``).

Both are median-smoothed over one rib level. The lateral lung field (dark inside the body, cut
from the dark subcutaneous strip by an opening of ``OPENING_MM``) gives the rows the ribs span.

Rows of the rear points: from ``pa_rib_rows`` (``{n: row}``, the PA row of rib ``n``'s
posterior part beside the spine, the rows of both images being the same height in the
image frame), or else a ladder of vertebral levels down from the lung apex (rib 3's
rear point at the apex's height; learned from the one reference CT, see the benchmark).
Front points are labelled ``A1``, ``A2``... in order down the border (not rib numbers).
Coordinates are lateral-image pixels (row, col); the patient's back is at larger columns.

Learned from the one reference CT (benchmark_lateral_borders.py): the onset is within 1-3 mm of
the rear border from 1.5 levels below the apex down, 10-40 mm behind it above; the first bright
peak plus half a rib is 3-17 mm inside the border lower down, 1-7 mm inside near the apex.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from .errors import GeometryError, InputImageError
from .geometry import check_spacing
from .radiograph import normalized_pixels

LEVEL_MM = 23.0  # typical vertical distance between consecutive ribs (vertebral level)
OPENING_MM = 8.0  # radius that separates the lung from the subcutaneous strip
RIB_HALF_MM = 4.0  # half a rib's thickness: from the chest wall's peak out to the cage's border
PEAK_PROMINENCE = 0.01  # share of the image's range: a peak of the chest wall, not noise
PEAK_REACH_MM = 60.0  # the chest wall's ribs lie within this depth under the skin
FRONT_SHARE = 0.7  # front points over the lung's upper 70 % (below, the costal margin turns back)
ONSET_SIGMA_MM = (3.0, 1.5)  # smoothing (along the rows, along a row) of the profile's second derivative
ONSET_PROMINENCE = 0.4  # an onset peak's prominence, share of the 99th percentile of the band's onsets
APEX_CAP_LEVELS = 1.5  # below the lung apex, this many levels: the shoulder girdle lies behind the ribs
SKIN_SKIP_MM = 10.0  # the skin and the fat under it: onsets this close under the skin of the back are not bone


def _normalized(image: np.ndarray) -> np.ndarray:
    return normalized_pixels(image, "lateral image")


def _disk(radius_px: float) -> np.ndarray:
    r = max(1, int(round(radius_px)))
    y, x = np.mgrid[-r:r + 1, -r:r + 1]
    return x * x + y * y <= r * r


def lateral_lung_field(lateral: np.ndarray, spacing_mm: float, work_mm: float = 2.0) -> np.ndarray:
    """The lung field of a lateral image (bool, image shape): dark inside the body; an opening of
    ``OPENING_MM`` cuts it from the thin, dark strip of soft tissue under the skin."""
    image = _normalized(lateral)
    factor = min(1.0, spacing_mm / work_mm)
    small = ndimage.zoom(image, factor, order=1) if factor < 1 else image
    step = spacing_mm / factor
    small = ndimage.gaussian_filter(small, 2.0 / step)
    body = ndimage.binary_fill_holes(small >= 0.5 * _otsu(small))
    labels, count = ndimage.label(body)
    if count == 0:
        raise InputImageError("the lateral image shows no body")
    body = labels == (1 + int(np.argmax(ndimage.sum(body, labels, range(1, count + 1)))))
    inner = ndimage.binary_erosion(body, _disk(5.0 / step))
    if not inner.any():
        raise InputImageError("the body in the lateral image is too small for a chest")
    dark = inner & (small < float(small[inner].mean()))
    core = ndimage.binary_opening(dark, _disk(OPENING_MM / step))
    labels, count = ndimage.label(core)
    if count == 0:
        raise InputImageError("no dark lung field in the lateral image: is it a lateral chest radiograph?")
    core = labels == (1 + int(np.argmax(ndimage.sum(core, labels, range(1, count + 1)))))
    lung = ndimage.binary_fill_holes(dark & ndimage.binary_dilation(core, _disk(OPENING_MM / step)))
    if factor < 1:
        zoom = (lateral.shape[0] / lung.shape[0], lateral.shape[1] / lung.shape[1])
        lung = ndimage.zoom(lung.astype(np.float32), zoom, order=1)[: lateral.shape[0], : lateral.shape[1]] >= 0.5
        full = np.zeros(np.shape(lateral), bool)
        full[: lung.shape[0], : lung.shape[1]] = lung
        lung = full
    return lung


def _otsu(image: np.ndarray) -> float:
    from skimage.filters import threshold_otsu

    return float(threshold_otsu(image))


def _at_row(values: np.ndarray, row: float, half_px: int) -> float:
    lo, hi = max(0, int(round(row)) - half_px), min(len(values), int(round(row)) + half_px + 1)
    window = values[lo:hi]
    window = window[np.isfinite(window)]
    return float(np.median(window)) if window.size else np.nan


def _rib_rows(pa_rib_rows, lung_rows: np.ndarray, spacing_mm: float) -> dict[int, float]:
    if pa_rib_rows:
        rows = {}
        for key, row in pa_rib_rows.items():
            text = str(key)
            digits = text[1:] if text[:1] in "PLR" else text.rsplit("_", 1)[-1]
            if not digits.isdigit():
                raise GeometryError(f"pa_rib_rows key {key!r}: expected a rib number (3, 'P3' or 'rib_left_3')")
            number = int(digits)
            rows[number] = float(np.mean([rows.get(number, row), row])) if number in rows else float(row)
        return rows
    top, bottom = float(lung_rows.min()), float(lung_rows.max())
    level = LEVEL_MM / spacing_mm
    return {n: top + (n - 3) * level for n in range(1, 13) if top <= top + (n - 3) * level <= bottom}


def first_peak_borders(lateral: np.ndarray, spacing_mm: float, rib_half_mm: float = RIB_HALF_MM,
                       reach_mm: float = PEAK_REACH_MM) -> tuple[np.ndarray, np.ndarray]:
    """Per row, the rib cage's front and rear border columns (NaN where not found): scanning
    inward from the skin, the first bright peak is the chest wall's ribs; the border is that
    peak moved outward by half a rib thickness. Smoothed along the rows (median, one level)."""
    from scipy import signal

    image = ndimage.gaussian_filter(_normalized(lateral), 2.0 / spacing_mm)
    body_level = 0.5 * _otsu(image)
    skip, reach, half = 5.0 / spacing_mm, reach_mm / spacing_mm, rib_half_mm / spacing_mm
    fronts, rears = np.full(image.shape[0], np.nan), np.full(image.shape[0], np.nan)
    for row, profile in enumerate(image):
        inside = np.nonzero(profile >= body_level)[0]
        if inside.size < 2 * reach:
            continue
        for border, start, direction in ((fronts, inside[0], 1), (rears, inside[-1], -1)):
            offsets = np.arange(int(skip), int(reach))
            cols = start + direction * offsets
            cols = cols[(cols >= 1) & (cols < image.shape[1] - 1)]
            peaks, _ = signal.find_peaks(profile[cols], prominence=PEAK_PROMINENCE)
            if peaks.size:
                border[row] = cols[peaks[0]] - direction * half
    window = max(3, int(LEVEL_MM / spacing_mm) | 1)
    return (_nan_median_filter(fronts, window), _nan_median_filter(rears, window))


def onset_rear_border(lateral: np.ndarray, spacing_mm: float, reach_mm: float = PEAK_REACH_MM) -> np.ndarray:
    """Per row, the rib cage's rear border column (NaN where not found): scanning inward from the
    skin of the back, the first strong onset of bone. Inside the rear-most rib the ray's path
    through bone grows from zero, so the smoothed intensity profile bends upward there (a peak
    of its second derivative along the row); the soft tissue before it bends only gently.
    Median-smoothed over one rib level along the rows."""
    from scipy import signal

    spacing = check_spacing(spacing_mm, "lateral pixel spacing")[0]
    image = _normalized(lateral)
    smooth = ndimage.gaussian_filter(image, 2.0 / spacing)
    body_level = 0.5 * _otsu(smooth)
    onset = ndimage.gaussian_filter(image, (ONSET_SIGMA_MM[0] / spacing, ONSET_SIGMA_MM[1] / spacing), order=(0, 2))
    offsets = np.arange(int(SKIN_SKIP_MM / spacing), int(reach_mm / spacing))
    rears = np.full(image.shape[0], np.nan)
    if offsets.size < 3:
        return rears
    rows, cols = [], []
    for row in range(image.shape[0]):
        inside = np.nonzero(smooth[row] >= body_level)[0]
        if inside.size >= 2 * offsets[-1]:
            rows.append(row)
            cols.append(inside[-1] - offsets)
    if not rows:
        return rears
    band = onset[np.array(rows)[:, None], np.clip(np.array(cols), 0, image.shape[1] - 1)]
    scale = float(np.percentile(band, 99))
    if scale <= 0:
        return rears
    for row, col, profile in zip(rows, cols, band / scale):
        peaks, _ = signal.find_peaks(profile, prominence=ONSET_PROMINENCE)
        if peaks.size:
            rears[row] = col[peaks[0]]
    return _nan_median_filter(rears, max(3, int(LEVEL_MM / spacing) | 1))


def rear_border(onset: np.ndarray, peak: np.ndarray, apex_row: float, spacing_mm: float) -> np.ndarray:
    """The rear border per row from the two detectors (columns, NaN where neither found it): the
    onset of bone (the first peak plus half a rib where no onset was found), except over the first
    ``APEX_CAP_LEVELS`` rib levels below the lung apex, where the scapulae and the spine's posterior
    elements lie behind the ribs as the cage curves forward: there the more anterior of the two."""
    cap = np.arange(len(onset)) < apex_row + APEX_CAP_LEVELS * LEVEL_MM / spacing_mm
    either = np.where(np.isfinite(onset), onset, peak)
    inner = np.where(np.isfinite(onset) & np.isfinite(peak), np.fmin(onset, peak), either)
    return np.where(cap, inner, either)


def _nan_median_filter(values: np.ndarray, window: int) -> np.ndarray:
    out = np.full(values.shape, np.nan)
    half = window // 2
    for i in range(len(values)):
        chunk = values[max(0, i - half): i + half + 1]
        chunk = chunk[np.isfinite(chunk)]
        if chunk.size > half // 2 and np.isfinite(values[i]):
            out[i] = np.median(chunk)
    return out


def propose_lateral_points_or_ladder(lateral: np.ndarray, spacing_mm: float, pa_rib_rows: dict | None = None,
                                     warn=None, chest_size: float = 1.0) -> dict[str, tuple[float, float]]:
    """``propose_lateral_points`` with the PA rib rows, or with the ladder of levels from the lung apex
    when those rows give fewer than three rear points (``warn`` is told why)."""
    if pa_rib_rows:
        try:
            return propose_lateral_points(lateral, spacing_mm, pa_rib_rows, chest_size)
        except GeometryError as exc:
            if warn is not None:
                warn(f"lateral border points from the PA rib rows failed ({exc}); proposed from the lung apex")
    return propose_lateral_points(lateral, spacing_mm, None, chest_size)


def propose_lateral_points_from_pa(lateral: np.ndarray, frame, measurements=None, lung_mask_pa=None,
                                   warn=None) -> dict[str, tuple[float, float]]:
    """``propose_lateral_points_or_ladder`` with what the PA view knows: each rib's posterior row
    (``ribs.RibMeasurements.posterior_rows``, PA px) at its height on the lateral image
    (``ImageFrame.lateral_rows_of_pa_rows``), and the chest's size from the PA lung fields (``chest_size``)."""
    from .chest_size import chest_scale

    rows = None if measurements is None else {
        name: float(frame.lateral_rows_of_pa_rows(row)) for name, row in measurements.posterior_rows().items()}
    size = 1.0 if lung_mask_pa is None or not np.any(lung_mask_pa) else chest_scale(lung_mask_pa,
                                                                                    frame.spacing_mm).size
    return propose_lateral_points_or_ladder(lateral, frame.spacing_mm, rows, warn=warn, chest_size=size)


def propose_lateral_points(lateral: np.ndarray, spacing_mm: float, pa_rib_rows: dict | None = None,
                           chest_size: float = 1.0) -> dict[str, tuple[float, float]]:
    """Proposed border points of the lateral image: ``{'P3': (row, col), ..., 'A1': ...}`` (px).

    ``P<n>``: one rear point per rib (rows from ``pa_rib_rows`` ``{n: row}``, each rib's height as a lateral
    image row (``ImageFrame.lateral_rows_of_pa_rows`` of its PA row), or a ladder of
    vertebral levels from the lung apex); ``A<k>``: front points one level apart over the
    lung's upper part (above the heart and the costal margin). Raises ``InputImageError`` if
    no lung field is found, ``GeometryError`` if fewer than three rear points are found.
    ``chest_size``: the chest's size relative to the reference's (``chest_size.ChestScale.size`` of the PA lung
    fields); the lengths here are the reference chest's and are scaled by it (a child at 0.65: the rear border
    4.6 -> 1.3 mm from the true one).
    """
    if not (np.isfinite(chest_size) and chest_size > 0):
        raise GeometryError(f"chest_size is {chest_size}: the chest's size relative to the reference's must be > 0")
    spacing = check_spacing(spacing_mm, "lateral pixel spacing")[0] / float(chest_size)
    lung = lateral_lung_field(lateral, spacing)
    front, peak_rear = first_peak_borders(lateral, spacing)
    lung_rows = np.nonzero(lung.any(axis=1))[0]
    top, bottom = float(lung_rows.min()), float(lung_rows.max())
    rear = rear_border(onset_rear_border(lateral, spacing), peak_rear, top, spacing)
    half = max(1, int(2.0 / spacing))
    level = LEVEL_MM / spacing
    points = {}
    last_row = -np.inf
    for number, row in sorted(_rib_rows(pa_rib_rows, lung_rows, spacing).items()):
        if not top <= row <= bottom or row < last_row + 0.3 * level:
            continue  # outside the lung's rows, or not below the rib above (a border is one column per row)
        col = _at_row(rear, row, half)
        if np.isfinite(col):
            points[f"P{number}"] = (float(row), float(col))
            last_row = row
    if len(points) < 3:
        raise GeometryError(f"only {len(points)} rear border point(s) found on the lateral lung field's rows: "
                            "check the lateral image and the PA rib rows")
    row, index = top + level, 1
    while row <= top + FRONT_SHARE * (bottom - top):
        col = _at_row(front, row, half)
        if np.isfinite(col):
            points[f"A{index}"] = (float(row), float(col))
            index += 1
        row += level
    if index == 1:
        raise GeometryError("no front border point found on the lateral image")
    return points
