"""The patient's chest size and proportions, for stages whose lengths (mm) are those of an adult chest.

The rib segmentation's lengths (rib heights, spacings between ribs, the spine's width, how far a rib
drops from its back to its lateral arc) were chosen on the reference CT. A smaller patient (a child,
a small adult) or a taller, narrower chest breaks them: on the reference CT scaled to 0.8 of its size
the ribs' Dice fell from 0.71 to 0.35, scaled to 1.12 in height and 0.92 in width to 0.40, because the
ribs' spacing fell below the fit's least spacing and their slope out of its range.

``ChestScale`` measures the PA lung fields' height and width against the reference CT's and maps the
image to a chest of the reference's size and proportions (columns resampled, the spacing scaled) and
the stage's masks back. The reference is the one CT the defaults were tuned on: this is a normalisation
to it, not knowledge of other patients.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .errors import MaskError

REFERENCE_FIELDS_MM = (152.0, 212.0)  # the reference CT's PA lung fields (both): the 5-95 % spread (mm) of their
#   pixels' rows (height) and columns (width); robust to the thin costophrenic tips, which move the full extent by
#   20 mm between segmentations (the full extent is 232 x 251 mm)
EXTENT_PERCENTILES = (5.0, 95.0)
SCALE_LIMITS = (0.5, 1.6)  # a chest from a young child's to a large adult's, relative to the reference
SAME_WITHIN = 0.03  # a size or proportion this close to the reference's is taken as its own (the spread measures
#   0.97-1.0 of the reference on its own simulations rotated by -10..+8 deg)


@dataclass(frozen=True)
class ChestScale:
    """How the patient's PA lung fields compare with the reference's: ``height`` and ``width`` ratios."""

    height: float = 1.0
    width: float = 1.0

    @property
    def size(self) -> float:
        """The height ratio the spacing is scaled by (1: the reference's own size, within ``SAME_WITHIN``)."""
        return 1.0 if abs(self.height - 1.0) <= SAME_WITHIN else self.height

    @property
    def stretch(self) -> float:
        """The column stretch that gives the chest the reference's proportions (1: none)."""
        stretch = self.height / self.width
        return 1.0 if abs(stretch - 1.0) <= SAME_WITHIN else stretch

    def spacing_mm(self, spacing_mm: float) -> float:
        """The pixel spacing (mm) at which the normalised image shows a chest of the reference's size."""
        return float(spacing_mm) / self.size

    def image(self, pixels: np.ndarray, order: int = 1) -> np.ndarray:
        """``pixels`` with the columns stretched by ``stretch`` (bool masks: nearest-free, at 0.5)."""
        if self.stretch == 1.0:
            return pixels
        if pixels.dtype == bool:
            return ndimage.zoom(pixels.astype(np.float32), (1.0, self.stretch), order=1) >= 0.5
        return ndimage.zoom(np.asarray(pixels, np.float32), (1.0, self.stretch), order=order)

    def points(self, points: dict) -> dict:
        """``{label: (row, col)}`` pixel positions on the normalised image."""
        k = self.stretch
        return {label: (row, (col + 0.5) * k - 0.5) for label, (row, col) in points.items()}

    def points_back(self, points: dict) -> dict:
        """``{label: (row, col)}`` positions on the normalised image back on the original."""
        k = self.stretch
        return {label: (row, (col + 0.5) / k - 0.5) for label, (row, col) in points.items()}

    def mask_back(self, mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """A bool mask of the normalised image on the original ``shape``."""
        if self.stretch == 1.0:
            return mask
        cols = (np.arange(shape[1]) + 0.5) * self.stretch - 0.5
        rows = np.arange(shape[0])
        rr, cc = np.meshgrid(rows, cols, indexing="ij")
        return ndimage.map_coordinates(mask.astype(np.float32), [rr, cc], order=1, mode="constant") >= 0.5


def chest_scale(lung_mask: np.ndarray | None, spacing_mm: float) -> ChestScale:
    """The ``ChestScale`` of a PA lung mask (bool, both fields; pixels of ``spacing_mm``): the spread (mm) of its
    pixels' rows and columns over the reference's, within ``SCALE_LIMITS``. ``ChestScale()`` without a mask."""
    if lung_mask is None:
        return ChestScale()
    mask = np.asarray(lung_mask, bool)
    if not mask.any():
        raise MaskError("the PA lung mask is empty: the chest's size cannot be measured")
    spread = [np.subtract(*np.percentile(index, EXTENT_PERCENTILES[::-1])) * spacing_mm for index in np.nonzero(mask)]
    height, width = (spread[axis] / REFERENCE_FIELDS_MM[axis] for axis in (0, 1))
    return ChestScale(*(float(np.clip(v, *SCALE_LIMITS)) for v in (height, width)))
