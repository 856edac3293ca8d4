"""Anatomical priors for the PA lung fields (beyond method.md section 3).

The superior mediastinum prior: above the hila the mediastinum (trachea, superior vena cava,
brachiocephalic veins, aortic arch) lies over the spine, so the medial border of each upper lung
field stays a minimum distance (mm) from the spine's centre line. Where the profile placement left
the lung field closer than that, the pixels that are brighter than the lung are taken off: the
superior vena cava is a soft-tissue shoulder over which the image is only slightly brighter than
lung, so the profiles' first rise often lies past it, next to the spine.

Lengths are in mm; image rows run toward the feet, columns toward the patient's left (the patient's
right lung is on the image's left). Labels follow ``lung_fields``: LEFT (1), RIGHT (2).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from .lung_fields import LEFT, RIGHT

SPINE_VERTICAL_SMOOTHING_MM = 15.0  # vertebrae and discs blur into one bright band
SPINE_HORIZONTAL_SMOOTHING_MM = 3.0
SPINE_BRIGHT_SHARE = 0.4  # the spine is the brightest 40 % of the row between the two lungs
SPINE_ROWS_SHARE = 0.6  # the centre line is fitted on the top 60 % of the shared lung height
EVIDENCE_VERTICAL_SMOOTHING_MM = 10.0  # smooths ribs (across) but keeps the vena cava's edge (along)
MIN_SPINE_ROWS = 5
EVIDENCE_HORIZONTAL_SMOOTHING_MM = 1.0  # little, so the spine's edge does not bleed into the lung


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


def superior_mediastinum_prior(image: np.ndarray, labels: np.ndarray, spacing_mm: float, right_mm: float,
                               left_mm: float, extent: float, evidence: float) -> np.ndarray:
    """Lung fields with the superior mediastinum kept free (see the module docstring).

    In the top ``extent`` of the height both lungs share, a pixel of the patient's right (left) lung
    closer than ``right_mm`` (``left_mm``) to the spine's centre line is taken off when, smoothed
    ``EVIDENCE_VERTICAL_SMOOTHING_MM`` along the rows, it is brighter than the upper lung fields'
    median by ``evidence`` of the contrast between them and the spine's centre line. ``image`` should be
    the normalised image before any presmoothing (the spine's blurred edge is no vena cava). A distance of 0
    leaves that side alone; without a spine centre line the labels are returned unchanged.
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
    lung = float(np.median(smooth[upper[:, None] & (labels > 0)]))
    upper_rows = np.flatnonzero(upper)
    spine_cols = np.clip(np.round(centre[upper_rows]).astype(int), 0, labels.shape[1] - 1)
    spine = float(np.median(ndimage.gaussian_filter(image.astype(np.float32), sigma_px)[upper_rows, spine_cols]))
    out = labels.copy()
    out[near & (smooth > lung + evidence * (spine - lung))] = 0
    return out
