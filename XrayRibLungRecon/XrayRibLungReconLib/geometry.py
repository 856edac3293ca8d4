"""The image frame: where PA and lateral pixels sit in 3D (RAS, millimetres).

Conventions (``geometry.md``): PA rows go toward the feet and columns toward the
patient's left; lateral rows go toward the feet and columns toward the back. Both
images share one spacing ``s`` (mm) and their rows are aligned, so a PA pixel
centre ``(i, j)`` and a lateral pixel centre ``(i, k)`` meet at::

    R = -(j + 0.5) * s,   A = -(k + 0.5) * s,   S = -(i + 0.5) * s

A vertical offset between the two exposures is ``lateral_offset_mm``: the lateral
row ``i`` lies at ``S = -(i + 0.5) * s + lateral_offset_mm``.

3D arrays in the frame are indexed ``volume[i, j, k]`` (row/S, PA column/R,
lateral column/A), so ``volume.sum(axis=2)`` is a PA projection and
``volume.sum(axis=1)`` a lateral one.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy import ndimage

from .errors import SpacingError


def check_spacing(spacing_mm, what: str = "pixel spacing") -> tuple[float, ...]:
    """Return the spacing as a tuple of floats, or raise ``SpacingError`` naming the bad value."""
    values = np.atleast_1d(np.asarray(spacing_mm, dtype=float)).ravel()
    if values.size == 0:
        raise SpacingError(f"{what} is empty")
    for value in values:
        if not math.isfinite(value):
            raise SpacingError(f"{what} is {value} (must be a finite number of mm)")
        if value <= 0:
            raise SpacingError(f"{what} is {value:g} mm (must be positive)")
    return tuple(float(v) for v in values)


def resample_image(pixels: np.ndarray, spacing_mm, new_spacing_mm, order: int = 1) -> np.ndarray:
    """Resample a 2D image from ``spacing_mm`` (row, col) to ``new_spacing_mm`` (row, col).

    The image keeps its physical extent (rounded to whole pixels) and its top-left
    edge: output pixel centre ``i`` lies at ``(i + 0.5) * new`` mm from the edge.
    Downsampling is anti-aliased with a Gaussian of sigma ``0.4 * factor`` pixels.
    """
    old = np.broadcast_to(np.asarray(check_spacing(spacing_mm, "input spacing")), (2,))
    new = np.broadcast_to(np.asarray(check_spacing(new_spacing_mm, "output spacing")), (2,))
    if np.allclose(old, new, rtol=1e-9):
        return pixels.copy()
    image = np.asarray(pixels, dtype=np.float32)
    factor = new / old
    sigma = np.where(factor > 1, 0.4 * factor, 0.0)
    if order > 0 and np.any(sigma > 0):
        image = ndimage.gaussian_filter(image, sigma, mode="nearest")
    shape = np.maximum(1, np.round(np.array(image.shape) * old / new)).astype(int)
    coords = [(np.arange(n) + 0.5) * f - 0.5 for n, f in zip(shape, factor)]
    grid = np.meshgrid(*coords, indexing="ij")
    return ndimage.map_coordinates(image, grid, order=order, mode="nearest").astype(np.float32)


def common_spacing(pa_spacing_mm, lateral_spacing_mm, override_mm=None) -> float:
    """The spacing (mm) both views are resampled to: ``override_mm`` when given, otherwise
    the coarser of the two images' finest spacings (neither image is upsampled beyond its detail)."""
    if override_mm is not None:
        return check_spacing(override_mm, "common spacing")[0]
    return max(min(check_spacing(pa_spacing_mm, "PA pixel spacing")),
               min(check_spacing(lateral_spacing_mm, "lateral pixel spacing")))


def resample_mask(mask: np.ndarray, spacing_mm, new_spacing_mm) -> np.ndarray:
    """Resample a binary mask (area-weighted, then thresholded at one half)."""
    fraction = resample_image(mask.astype(np.float32), spacing_mm, new_spacing_mm, order=1)
    return fraction >= 0.5


@dataclass(frozen=True)
class ImageFrame:
    """The common 3D frame of a PA + lateral pair resampled to one spacing.

    ``pa_shape`` and ``lateral_shape`` are (rows, columns) at ``spacing_mm``.
    In a 3D viewer the PA image stands in the coronal plane through the middle of
    the lateral image's depth and the lateral image in the sagittal plane through
    the middle of the PA image's width, so the two cross like a biplane display.
    """

    spacing_mm: float
    pa_shape: tuple[int, int]
    lateral_shape: tuple[int, int]
    lateral_offset_mm: float = 0.0

    def __post_init__(self):
        check_spacing(self.spacing_mm, "image frame spacing")
        if not math.isfinite(self.lateral_offset_mm):
            raise SpacingError(f"lateral vertical offset is {self.lateral_offset_mm} mm")

    # --- plane positions -------------------------------------------------------
    @property
    def pa_plane_a_mm(self) -> float:
        """A coordinate (mm) of the coronal plane holding the PA image."""
        return -0.5 * self.lateral_shape[1] * self.spacing_mm

    @property
    def lateral_plane_r_mm(self) -> float:
        """R coordinate (mm) of the sagittal plane holding the lateral image."""
        return -0.5 * self.pa_shape[1] * self.spacing_mm

    # --- pixel <-> RAS ---------------------------------------------------------
    def pa_pixel_to_ras(self, rows, cols, a_mm: float | None = None) -> np.ndarray:
        """RAS (mm, N x 3) of PA pixel positions (fractional pixels allowed)."""
        s = self.spacing_mm
        rows, cols = np.broadcast_arrays(np.asarray(rows, float), np.asarray(cols, float))
        a = np.full(rows.shape, self.pa_plane_a_mm if a_mm is None else a_mm)
        return np.stack([-(cols + 0.5) * s, a, -(rows + 0.5) * s], axis=-1)

    def lateral_pixel_to_ras(self, rows, cols, r_mm: float | None = None) -> np.ndarray:
        """RAS (mm, N x 3) of lateral pixel positions (fractional pixels allowed)."""
        s = self.spacing_mm
        rows, cols = np.broadcast_arrays(np.asarray(rows, float), np.asarray(cols, float))
        r = np.full(rows.shape, self.lateral_plane_r_mm if r_mm is None else r_mm)
        return np.stack([r, -(cols + 0.5) * s, -(rows + 0.5) * s + self.lateral_offset_mm], axis=-1)

    def lateral_rows_of_pa_rows(self, rows):
        """The lateral image rows (fractional px) at the heights of PA ``rows``: ``rows + lateral_offset_mm / s``."""
        return np.asarray(rows, float) + self.lateral_offset_mm / self.spacing_mm

    def ras_to_pa_pixel(self, ras) -> np.ndarray:
        """(row, col) PA pixel positions (N x 2, fractional) of RAS points (mm)."""
        ras = np.asarray(ras, float)
        s = self.spacing_mm
        return np.stack([-ras[..., 2] / s - 0.5, -ras[..., 0] / s - 0.5], axis=-1)

    def ras_to_lateral_pixel(self, ras) -> np.ndarray:
        """(row, col) lateral pixel positions (N x 2, fractional) of RAS points (mm)."""
        ras = np.asarray(ras, float)
        s = self.spacing_mm
        return np.stack([-(ras[..., 2] - self.lateral_offset_mm) / s - 0.5, -ras[..., 1] / s - 0.5], axis=-1)

    # --- IJK-to-RAS matrices for Slicer volumes ----------------------------------
    def pa_ijk_to_ras(self) -> np.ndarray:
        """4x4 IJK-to-RAS of the PA image as a one-slice volume in the coronal plane.

        Slicer's I is the image column (toward the patient's left, -R), J the row
        (toward the feet, -S) and K the plane normal (toward the back, -A).
        """
        s = self.spacing_mm
        m = np.eye(4)
        m[:3, 0] = (-s, 0, 0)
        m[:3, 1] = (0, 0, -s)
        m[:3, 2] = (0, -s, 0)
        m[:3, 3] = (-0.5 * s, self.pa_plane_a_mm, -0.5 * s)
        return m

    def lateral_ijk_to_ras(self) -> np.ndarray:
        """4x4 IJK-to-RAS of the lateral image as a one-slice volume in the sagittal plane.

        I is the image column (toward the back, -A), J the row (toward the feet,
        -S) and K the plane normal (+R).
        """
        s = self.spacing_mm
        m = np.eye(4)
        m[:3, 0] = (0, -s, 0)
        m[:3, 1] = (0, 0, -s)
        m[:3, 2] = (s, 0, 0)
        m[:3, 3] = (self.lateral_plane_r_mm, -0.5 * s, -0.5 * s + self.lateral_offset_mm)
        return m

    # --- 3D grids ---------------------------------------------------------------
    def volume_shape(self, voxel_mm: float | None = None) -> tuple[int, int, int]:
        """Shape (rows/S, PA columns/R, lateral columns/A) of a frame volume at ``voxel_mm``."""
        v = self.spacing_mm if voxel_mm is None else check_spacing(voxel_mm, "voxel spacing")[0]
        s = self.spacing_mm
        rows = max(self.pa_shape[0], self.lateral_shape[0] - self.lateral_offset_mm / s)
        return tuple(max(1, int(round(n * s / v))) for n in (rows, self.pa_shape[1], self.lateral_shape[1]))

    def to_dict(self) -> dict:
        data = asdict(self)
        data["pa_shape"] = list(self.pa_shape)
        data["lateral_shape"] = list(self.lateral_shape)
        return data

    @classmethod
    def from_dict(cls, data: dict) -> ImageFrame:
        return cls(
            spacing_mm=float(data["spacing_mm"]),
            pa_shape=tuple(int(v) for v in data["pa_shape"]),
            lateral_shape=tuple(int(v) for v in data["lateral_shape"]),
            lateral_offset_mm=float(data.get("lateral_offset_mm", 0.0)),
        )


def volume_ijk_to_ras(voxel_mm: float) -> np.ndarray:
    """4x4 IJK-to-RAS of a frame volume stored as ``volume[i, j, k]``.

    Slicer reads numpy arrays as [K, J, I], so I = k (toward the back, -A),
    J = j (toward the left, -R), K = i (toward the feet, -S); voxel centre
    ``(i, j, k)`` is at ``(-(j+.5)v, -(k+.5)v, -(i+.5)v)``.
    """
    v = check_spacing(voxel_mm, "voxel spacing")[0]
    m = np.eye(4)
    m[:3, 0] = (0, -v, 0)
    m[:3, 1] = (-v, 0, 0)
    m[:3, 2] = (0, 0, -v)
    m[:3, 3] = (-0.5 * v, -0.5 * v, -0.5 * v)
    return m


def volume_index_to_ras(index, voxel_mm: float) -> np.ndarray:
    """RAS (mm) of fractional frame-volume indices ``(i, j, k)`` (N x 3)."""
    index = np.asarray(index, float)
    v = float(voxel_mm)
    return np.stack([-(index[..., 1] + 0.5) * v, -(index[..., 2] + 0.5) * v, -(index[..., 0] + 0.5) * v], axis=-1)


def ras_to_volume_index(ras, voxel_mm: float) -> np.ndarray:
    """Fractional frame-volume indices ``(i, j, k)`` of RAS points (mm)."""
    ras = np.asarray(ras, float)
    v = float(voxel_mm)
    return np.stack([-ras[..., 2] / v - 0.5, -ras[..., 0] / v - 0.5, -ras[..., 1] / v - 0.5], axis=-1)


def lps_from_ras(points) -> np.ndarray:
    """Convert RAS points to LPS (Slicer markups files default to LPS)."""
    points = np.array(points, dtype=float)
    points[..., :2] *= -1
    return points
