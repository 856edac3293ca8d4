"""The lung field of the lateral radiograph (issue 3, **beyond the paper**: the paper has none).

The field a radiologist draws on the side view: lung on the ray, not overlapped by the organs
below the diaphragm (the heart is overlapped by lung in this view, so it is inside). Built from
four boundaries, each found on its own:

- top: the PA lung field's apex row (the rows of both images are the same height in the image
  frame); without a PA field, the top of the dark field inside the body;
- front and rear: the rib cage's borders, row by row (the first bright peak of the chest wall
  scanning inward from the skin, ``first_peak_borders``), gaps interpolated, median-smoothed, and
  moved ``INSET_MM`` inward (the lung lies inside the ribs, not at the cage's outer border);
- bottom: the diaphragm, a dark-above / bright-below edge, traced column by column as the
  best path of the smoothed vertical derivative (dynamic programming, a slope limit per column)
  in a band from mid-lung down to ``BELOW_PA_MM`` below the PA field's bottom (the posterior
  recess goes lower than the costophrenic angles seen on the PA view);
- the upper half is opened by a disk of ``APEX_RADIUS_MM``: the apex is round.

Coordinates: lateral-image pixels (row, col); rows toward the feet; the patient's back at larger
columns. Parameters are in mm.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from .errors import InputImageError, MaskError
from .geometry import check_spacing
from .lateral_border_points import first_peak_borders, lateral_lung_field
from .radiograph import normalized_pixels

BELOW_PA_MM = 45.0  # the diaphragm band reaches this far below the PA field's lowest row (posterior recess)
BAND_TOP_SHARE = 0.35  # the band starts this share of the field's height below the apex
DERIVATIVE_SIGMA_MM = 3.0  # smoothing of the vertical derivative (mm)
SLOPE_MM_PER_MM = 1.5  # the diaphragm's steepest descent per mm of depth (front and back recesses)
BORDER_SMOOTH_MM = 20.0  # median window of the front/rear border columns along the rows (mm)
INSET_MM = 4.0  # the lung's edge lies this far inside the cage's outer border (a rib's thickness, the pleura)
APEX_RADIUS_MM = 30.0  # the upper field is opened by a disk of this radius: the apex is round, not square


def segment_lateral_lung_field_or_none(lateral: np.ndarray, spacing_mm: float, pa_lung_mask=None, frame=None,
                                       warn=None) -> np.ndarray | None:
    """``segment_lateral_lung_field``, or None (``warn`` is told why) when the field cannot be found:
    the 3D lungs are then built from the PA lung fields alone."""
    try:
        return segment_lateral_lung_field(lateral, spacing_mm, pa_lung_mask, frame)
    except ValueError as exc:
        if warn is not None:
            warn(f"no lateral lung field ({exc}): the 3D lungs use the PA lung fields alone")
        return None


def segment_lateral_lung_field(lateral: np.ndarray, spacing_mm: float, pa_lung_mask: np.ndarray | None = None,
                               frame=None) -> np.ndarray:
    """The lateral lung field (bool, lateral image shape).

    ``lateral``: 2D lateral radiograph (bright = dense). ``spacing_mm``: its pixel spacing (mm).
    ``pa_lung_mask``: the PA lung field (bool, same number of rows as the lateral image when ``frame`` is
    None) giving the apex and costophrenic rows. ``frame``: an ImageFrame; when given the shapes are checked.
    """
    spacing = check_spacing(spacing_mm)[0]
    image = normalized_pixels(lateral, "lateral image")
    if frame is not None and tuple(image.shape) != tuple(frame.lateral_shape):
        raise InputImageError(f"the lateral image has shape {image.shape} but the frame's lateral shape is "
                              f"{tuple(frame.lateral_shape)}")
    top, pa_bottom = _vertical_extent(image, spacing, pa_lung_mask, frame)
    front, rear = border_columns(image, spacing, top, pa_bottom)
    bottom = diaphragm_rows(image, spacing, top, pa_bottom, front, rear)
    field = _field_from_boundaries(image.shape, top, front, rear, bottom)
    return _rounded_apex(field, spacing, (top + pa_bottom) // 2)


def _rounded_apex(field: np.ndarray, spacing: float, middle_row: int) -> np.ndarray:
    """Rows above ``middle_row`` opened by a disk of ``APEX_RADIUS_MM`` (the corners of the apex rounded)."""
    radius = APEX_RADIUS_MM / spacing
    eroded = ndimage.distance_transform_edt(field) > radius
    if not eroded.any():
        return field
    opened = ndimage.distance_transform_edt(~eroded) <= radius
    out = field.copy()
    out[:middle_row] = opened[:middle_row] & field[:middle_row]
    return out


def _vertical_extent(image: np.ndarray, spacing: float, pa_lung_mask, frame) -> tuple[int, int]:
    """The apex row and the lowest row of the PA field in lateral rows (px); from the dark field without a PA
    mask. With a ``frame`` the PA rows are moved by its lateral offset (``ImageFrame.lateral_rows_of_pa_rows``),
    so the views may differ in height; without one they must share their rows."""
    if pa_lung_mask is None:
        rows = np.nonzero(lateral_lung_field(image, spacing).any(axis=1))[0]
        return int(rows.min()), int(rows.max())
    mask = np.asarray(pa_lung_mask).astype(bool)
    if mask.ndim != 2:
        raise MaskError(f"the PA lung mask must be 2D, got shape {mask.shape}")
    if frame is not None and mask.shape != tuple(frame.pa_shape):
        raise MaskError(f"the PA lung mask has shape {mask.shape} but the PA image is {tuple(frame.pa_shape)}")
    if frame is None and mask.shape[0] != image.shape[0]:
        raise MaskError(f"the PA lung mask has {mask.shape[0]} rows but the lateral image {image.shape[0]}: "
                        "the rows of both views must be shared (or give the frame)")
    rows = np.nonzero(mask.any(axis=1))[0]
    if rows.size == 0:
        raise MaskError("the PA lung mask is empty")
    top, bottom = (int(rows.min()), int(rows.max())) if frame is None else (
        int(round(float(frame.lateral_rows_of_pa_rows(r)))) for r in (rows.min(), rows.max()))
    if top < 0 or bottom >= image.shape[0]:
        raise MaskError(f"the PA lung fields reach lateral rows {top}..{bottom}, outside the lateral image's "
                        f"{image.shape[0]} rows: is the lateral view's offset right?")
    return top, bottom


def _filled(values: np.ndarray, window: int) -> np.ndarray:
    """NaNs interpolated (ends held), then a running median of ``window`` rows."""
    rows = np.arange(len(values))
    good = np.isfinite(values)
    if good.sum() < 2:
        raise InputImageError("the rib cage's borders were not found in the lateral image")
    filled = np.interp(rows, rows[good], values[good])
    return ndimage.median_filter(filled, size=max(1, window), mode="nearest")


def border_columns(image: np.ndarray, spacing: float, top: int, bottom: int) -> tuple[np.ndarray, np.ndarray]:
    """Per row, the front and rear columns of the rib cage (float px, every row), from the rows between
    the apex and the PA field's bottom (held constant outside them)."""
    fronts, rears = first_peak_borders(image, spacing)
    keep = np.zeros(len(fronts), bool)
    keep[top:bottom + 1] = True
    fronts = np.where(keep, fronts, np.nan)
    rears = np.where(keep, rears, np.nan)
    window = int(round(BORDER_SMOOTH_MM / spacing))
    inset = INSET_MM / spacing
    return _filled(fronts, window) + inset, _filled(rears, window) - inset


def diaphragm_rows(image: np.ndarray, spacing: float, top: int, pa_bottom: int, front: np.ndarray,
                   rear: np.ndarray) -> np.ndarray:
    """Per column, the diaphragm's row (int px; -1 outside the cage): the path of strongest
    dark-above / bright-below edge in the band, at most ``SLOPE_MM_PER_MM`` rows per column."""
    rows, cols = image.shape
    derivative = ndimage.gaussian_filter(image, DERIVATIVE_SIGMA_MM / spacing, order=(1, 0))
    start = int(top + BAND_TOP_SHARE * (pa_bottom - top))
    stop = min(rows - 1, int(pa_bottom + BELOW_PA_MM / spacing))
    band = derivative[start:stop + 1]
    lo = int(np.floor(np.nanmin(front[start:stop + 1])))
    hi = int(np.ceil(np.nanmax(rear[start:stop + 1])))
    lo, hi = max(0, lo), min(cols - 1, hi)
    out = np.full(cols, -1)
    if hi - lo < 3 or band.shape[0] < 3:
        raise InputImageError("the lateral image shows no chest between the rib cage's borders")
    reach = max(1, int(round(SLOPE_MM_PER_MM)))
    score = band[:, lo].copy()
    back = np.zeros((band.shape[0], hi - lo + 1), int)
    for c in range(lo + 1, hi + 1):
        arg = _argmax_window(score, reach)
        back[:, c - lo] = arg
        score = score[arg] + band[:, c]
    row = int(np.argmax(score))
    for c in range(hi, lo - 1, -1):
        out[c] = start + row
        row = back[row, c - lo] if c > lo else row
    return out


def _argmax_window(score: np.ndarray, reach: int) -> np.ndarray:
    """For every index, the index of the largest ``score`` within ``reach`` of it."""
    n = len(score)
    offsets = np.arange(-reach, reach + 1)
    index = np.clip(np.arange(n)[:, None] + offsets[None, :], 0, n - 1)
    return index[np.arange(n), np.argmax(score[index], axis=1)]


def _field_from_boundaries(shape, top: int, front: np.ndarray, rear: np.ndarray, bottom: np.ndarray) -> np.ndarray:
    """Pixels below the apex, between the borders and above the diaphragm; largest region, holes filled."""
    rows, cols = np.indices(shape)
    inside = (rows >= top) & (cols >= front[:, None]) & (cols <= rear[:, None])
    inside &= (bottom[None, :] >= 0) & (rows <= bottom[None, :])
    labels, count = ndimage.label(inside)
    if count == 0:
        raise InputImageError("no lateral lung field between the rib cage's borders and the diaphragm")
    sizes = ndimage.sum(inside, labels, range(1, count + 1))
    return ndimage.binary_fill_holes(labels == 1 + int(np.argmax(sizes)))
