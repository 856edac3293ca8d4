"""The vertical offset and scale between the PA and the lateral exposure, from the images.

In parallel projection the sum of a row's line integrals is the total attenuation of
that axial slice of the body, whichever way the slice is crossed: a PA row and the
lateral row at the same height have the same sum. So the two views' row-sum profiles
are one curve, shifted and stretched when the exposures differ in height and scale.
The radiograph's display curve is unknown, so a power-law linearization (exponent
``gamma``) is fitted together with the offset and scale: the identity holds only for
the right one. The fit is kept only when the profiles agree closely.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputImageError
from .geometry import check_spacing

BIN_MM = 2.0  # profiles are compared in bins of this height
WORKING_MM = 0.7  # finer images are block-averaged to about this pixel size first
GAMMAS = (0.7, 0.85, 1.0, 1.15, 1.3, 1.5, 1.75, 2.0)
SCALES = np.arange(0.85, 1.1501, 0.01)
MAX_OFFSET_MM = 150.0
MIN_OVERLAP = 0.6  # share of the PA profile that must overlap the lateral one
MIN_CORRELATION = 0.995  # below this the profiles do not agree well enough to trust the fit
MIN_OFFSET_MM = 2.0  # smaller offsets (one profile bin) and
MIN_SCALE_CHANGE = 0.01  # smaller scale changes are within the fit's accuracy: not applied


@dataclass
class ViewAlignment:
    """Where the lateral image sits relative to the PA image.

    A lateral pixel row ``r`` (at the lateral image's stated spacing) lies at PA row
    ``r * scale + offset_mm / spacing``; ``offset_mm`` > 0 means the lateral image's top is
    lower than the PA's (the frame's ``lateral_offset_mm`` is ``-offset_mm``).
    """

    offset_mm: float
    scale: float
    gamma: float
    correlation: float
    trusted: bool

    @property
    def significant(self) -> bool:
        """Larger than the fit's accuracy: worth correcting."""
        return abs(self.offset_mm) >= MIN_OFFSET_MM or abs(self.scale - 1.0) >= MIN_SCALE_CHANGE

    @property
    def applied_offset_mm(self) -> float:
        """The offset to correct: 0 when within the fit's accuracy."""
        return self.offset_mm if abs(self.offset_mm) >= MIN_OFFSET_MM else 0.0

    @property
    def applied_scale(self) -> float:
        """The scale to correct: 1 when within the fit's accuracy."""
        return self.scale if abs(self.scale - 1.0) >= MIN_SCALE_CHANGE else 1.0

    def describe(self) -> str:
        verdict = "applied" if self.trusted else "not trusted, not applied"
        where = "below" if self.offset_mm >= 0 else "above"
        return (f"lateral image's top estimated {abs(self.offset_mm):.1f} mm {where} the PA image's top, at "
                f"{self.scale:.3f} x the PA scale, from the row profiles "
                f"(correlation {self.correlation:.4f}; {verdict})")


def normalized(pixels: np.ndarray) -> np.ndarray:
    """The image mapped to [0, 1] by its 1-99.5 % range (float32)."""
    image = np.asarray(pixels, np.float32)
    low, high = np.percentile(image, [1.0, 99.5])
    if high <= low:
        raise InputImageError("the image is constant: no row profile to align the views with")
    return np.clip((image - low) / (high - low), 0.0, 1.0)


def row_profile(image01: np.ndarray, gamma: float, rows_per_bin: int) -> np.ndarray:
    """Row sums of a normalized image linearized by the power 1/gamma, averaged in bins of rows."""
    sums = (image01 ** np.float32(1.0 / gamma)).sum(axis=1, dtype=np.float64)
    usable = len(sums) // rows_per_bin * rows_per_bin
    return sums[:usable].reshape(-1, rows_per_bin).mean(axis=1)


def _block_mean(image: np.ndarray, factor: int) -> np.ndarray:
    rows, cols = (n // factor * factor for n in image.shape)
    blocks = np.asarray(image, np.float32)[:rows, :cols].reshape(rows // factor, factor, cols // factor, factor)
    return blocks.mean(axis=(1, 3))


def _correlation(p: np.ndarray, q: np.ndarray, scale: float, offset_bins: float) -> float:
    """Normalized correlation of PA profile ``p`` with lateral profile ``q`` mapped by (scale, offset)."""
    rows = np.arange(len(p), dtype=float)
    lateral_rows = (rows - offset_bins) / scale
    inside = (lateral_rows >= 0) & (lateral_rows <= len(q) - 1)
    if inside.sum() < MIN_OVERLAP * len(p):
        return -1.0
    a = p[inside] - p[inside].mean()
    b = np.interp(lateral_rows[inside], np.arange(len(q)), q)
    b = b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum() + 1e-12))


def _best_fit(p, q, scales, offsets) -> tuple[float, float, float]:
    best = (-2.0, 0.0, 1.0)
    for scale in scales:
        for offset in offsets:
            c = _correlation(p, q, scale, offset)
            if c > best[0]:
                best = (c, offset, scale)
    return best


def estimate_view_alignment(pa: np.ndarray, lateral: np.ndarray, spacing_mm: float) -> ViewAlignment:
    """Fit the lateral view's vertical offset (mm) and scale to the PA view (both at ``spacing_mm``)."""
    spacing = check_spacing(spacing_mm, "image spacing")[0]
    factor = max(1, int(WORKING_MM / spacing))  # fine images are block-averaged first (speed; profiles are smooth)
    if factor > 1:
        pa, lateral, spacing = _block_mean(pa, factor), _block_mean(lateral, factor), spacing * factor
    rows_per_bin = max(1, round(BIN_MM / spacing))
    bin_mm = rows_per_bin * spacing
    max_offset = int(MAX_OFFSET_MM / bin_mm)
    best = None
    pa01, lateral01 = normalized(pa), normalized(lateral)
    for gamma in GAMMAS:
        p, q = row_profile(pa01, gamma, rows_per_bin), row_profile(lateral01, gamma, rows_per_bin)
        c, offset, scale = _best_fit(p, q, SCALES[::2], np.arange(-max_offset, max_offset + 1, 2.0))
        c, offset, scale = _best_fit(p, q, scale + np.arange(-0.02, 0.0201, 0.005),
                                     offset + np.arange(-2.0, 2.01, 0.25))
        if best is None or c > best[0]:
            best = (c, offset, scale, gamma)
    c, offset, scale, gamma = best
    return ViewAlignment(offset_mm=float(offset * bin_mm), scale=float(scale), gamma=float(gamma),
                         correlation=float(c), trusted=bool(c >= MIN_CORRELATION))
