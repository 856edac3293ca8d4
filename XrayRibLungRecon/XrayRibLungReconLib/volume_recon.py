"""Approximate CT-like volume from the PA and lateral views, and its clipping to the lungs (method.md section 6).

Every axial slice ``i`` of the frame volume ``vol[i, j, k]`` (see ``geometry``) is
reconstructed from the PA row (a projection along A, over ``k``) and the lateral row
(along R, over ``j``) at the same height: a parallel-beam sinogram with the two angles
0 and 90 degrees. The volume is filled slab by slab; the only full-size arrays are
the output volume and, for ``"sart"``, one slab of work space.

Methods:

- ``"fbp"`` (the paper): filtered back-projection (Ram-Lak ramp) of the two rows.
  Boxy and busy; it has negative values and no zeros.
- ``"mart"`` (**beyond**): multiplicative ART inside the body. With two orthogonal
  views MART is iterative proportional fitting: the slice is ``support[j, k] * a[j] *
  b[k]``, the maximum-entropy non-negative image inside the body that reproduces both
  rows. The body is the ellipse inscribed in the extent of the body on the two rows.
  The interval structure of the ellipse makes every iteration O(rows), so it is as fast
  as FBP.
- ``"sart"`` (**beyond**): additive SART from a uniform start inside the same body
  ellipse, clipped to non-negative values after every view update (full-slab
  iterations, slower).

Image to line integral (assumption, from the images alone): a radiograph shows air
black and is a power law of the line integral, ``pixel ~ L ** gamma`` (``gamma`` = 1
is a linear image). Air is zero: pixels farther than two blur sigmas from where the
blurred image exceeds ``air_fraction`` of its full scale (its 99.9th percentile).
``gamma`` is estimated from the two views themselves: every axial slice has one mass
(the integral of attenuation over the slice), which its PA row and its lateral row must
both reproduce, so the right ``gamma`` makes the ratio of the two row sums the same on
every row. The lateral view is then scaled to the PA view's mass (exposures may differ)
and both to attenuation units of the body's mean: the reconstructed values are
attenuation relative to the mean attenuation of the body (the body-ellipse volume), so
1 is the average tissue of this chest.

Clipping: ``lung_mask_volume`` fills the closed lung meshes on the frame grid by
scan-line parity along ``k`` (the voxels of ``scores.voxelize_mesh``'s VTK stencil, about
ten times faster because only the mesh's bounding box is filled); ``clip_volume`` zeroes
every voxel outside the mask.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage, optimize

from .errors import GeometryError, InputImageError, MaskError
from .geometry import ImageFrame, check_spacing

METHODS = ("fbp", "mart", "sart")
DEFAULT_METHOD = "mart"  # best PSNR of the three on the simulated sweep, and fast (benchmark_volume_recon.py)
MIN_ROWS_FOR_GAMMA = 8  # axial slices with body on both views needed to estimate gamma


@dataclass
class ReconOptions:
    """Parameters of the two-view reconstruction; lengths in mm."""

    gamma: float | None = None  # display gamma of both images; None = estimate from the views' row masses
    gamma_range: tuple[float, float] = (0.5, 3.0)  # search range of the estimate
    air_fraction: float = 0.04  # blurred pixels below this fraction of the full scale are air
    air_blur_mm: float = 1.5  # Gaussian sigma of the blur that finds air
    full_scale_percentile: float = 99.9  # the image's full scale (robust maximum)
    body_margin_mm: float = 1.0  # the body ellipse reaches this far beyond the outermost body pixels
    slab_slices: int = 32  # axial slices reconstructed at a time
    iterations: int = 10  # MART / SART iterations (one iteration = both views once)
    relaxation: float = 1.0  # SART step size

    def __post_init__(self):
        if self.gamma is not None and not (math.isfinite(self.gamma) and self.gamma > 0):
            raise InputImageError(f"display gamma is {self.gamma} (must be a positive number)")
        lo, hi = self.gamma_range
        if not (0 < lo < hi):
            raise InputImageError(f"gamma search range {self.gamma_range} is not 0 < low < high")
        if not 0 <= self.air_fraction < 1:
            raise InputImageError(f"air fraction is {self.air_fraction} (must be in [0, 1))")
        check_spacing(self.air_blur_mm, "air blur")
        if self.body_margin_mm < 0:
            raise InputImageError(f"body margin is {self.body_margin_mm} mm (must be >= 0)")
        if int(self.slab_slices) < 1 or int(self.iterations) < 1:
            raise InputImageError("slab_slices and iterations must be at least 1")
        if not 0 < self.relaxation <= 2:
            raise InputImageError(f"SART relaxation is {self.relaxation} (must be in (0, 2])")


@dataclass
class ViewRows:
    """Both views on the voxel grid as line integrals (body-mean attenuation x mm).

    ``pa[i, j]`` is the integral along A of slice ``i`` at column ``j``; ``lateral[i, k]``
    the integral along R at depth ``k``; ``gamma`` the display gamma used.
    """

    pa: np.ndarray
    lateral: np.ndarray
    gamma: float
    gamma_estimated: bool


# --- input checks ----------------------------------------------------------------------
def _check_view(pixels, expected_shape, name: str) -> np.ndarray:
    """The view as a float32 2D array, or ``InputImageError`` naming the problem."""
    image = np.asarray(pixels)
    if image.ndim != 2:
        raise InputImageError(f"{name} image has shape {image.shape}, not a 2D image")
    if tuple(image.shape) != tuple(expected_shape):
        raise GeometryError(f"{name} image has shape {image.shape} but the image frame expects {tuple(expected_shape)}")
    if not np.issubdtype(image.dtype, np.number) or np.issubdtype(image.dtype, np.complexfloating):
        raise InputImageError(f"{name} image has pixel type {image.dtype}, not real numbers")
    image = image.astype(np.float32)
    if not np.all(np.isfinite(image)):
        raise InputImageError(f"{name} image has NaN or infinite pixels")
    if float(image.max()) <= float(image.min()):
        raise InputImageError(f"{name} image is constant: it shows no body")
    return image


# --- images to line integrals on the voxel grid --------------------------------------------
def _sample_rows_cols(image: np.ndarray, row_coords: np.ndarray, n_cols: int, factor: float) -> np.ndarray:
    """``image`` sampled at fractional pixel rows ``row_coords`` and ``n_cols`` columns of
    ``factor`` pixels each (anti-aliased when ``factor`` > 1); zero beyond the image's edge."""
    if factor > 1:
        image = ndimage.gaussian_filter(image, 0.4 * factor, mode="nearest")
    col_coords = (np.arange(n_cols) + 0.5) * factor - 0.5
    rows, cols = np.meshgrid(row_coords, col_coords, indexing="ij")
    values = ndimage.map_coordinates(image, [rows, cols], order=1, mode="nearest")
    outside = (rows < -0.5) | (rows > image.shape[0] - 0.5) | (cols < -0.5) | (cols > image.shape[1] - 0.5)
    values[outside] = 0.0
    return values.astype(np.float32)


def views_on_voxel_grid(pa: np.ndarray, lateral: np.ndarray, frame: ImageFrame, voxel_mm: float):
    """(PA rows ``[i, j]``, lateral rows ``[i, k]``) resampled to the frame volume's voxels.

    Lateral rows are matched to PA rows through ``frame.lateral_offset_mm``; rows beyond an
    image are zero.
    """
    n_i, n_j, n_k = frame.volume_shape(voxel_mm)
    s = frame.spacing_mm
    factor = voxel_mm / s
    centres_mm = (np.arange(n_i) + 0.5) * voxel_mm  # distance below the frame top (-S)
    pa_rows = _sample_rows_cols(pa, centres_mm / s - 0.5, n_j, factor)
    lateral_rows = _sample_rows_cols(lateral, (centres_mm + frame.lateral_offset_mm) / s - 0.5, n_k, factor)
    return pa_rows, lateral_rows


def remove_air(image: np.ndarray, voxel_mm: float, options: ReconOptions) -> np.ndarray:
    """Display values (0..1 of full scale) with air set to zero: air is farther than two blur
    sigmas from where a blurred copy is brighter than ``options.air_fraction`` (the blur hides
    noise; the margin keeps the faint edge of the body that the blur darkens)."""
    sigma_px = options.air_blur_mm / voxel_mm
    blurred = ndimage.gaussian_filter(image, sigma_px, mode="nearest")
    reach = int(math.ceil(2 * sigma_px))
    body = ndimage.maximum_filter(blurred > options.air_fraction, size=2 * reach + 1)
    return np.where(body, np.clip(image, 0.0, None), 0.0).astype(np.float32)


def to_full_scale(image: np.ndarray, percentile: float) -> np.ndarray:
    """Display values divided by the image's full scale (its ``percentile``), air at 0."""
    low = float(image.min())
    shifted = image - low
    top = float(np.percentile(shifted, percentile))
    if top <= 0:
        top = float(shifted.max())
    return shifted / top


def _row_log_ratios(pa: np.ndarray, lateral: np.ndarray, gamma: float, rows: np.ndarray) -> np.ndarray:
    mass_pa = (pa[rows] ** (1.0 / gamma)).sum(axis=1)
    mass_lateral = (lateral[rows] ** (1.0 / gamma)).sum(axis=1)
    return np.log(mass_pa / mass_lateral)


def rows_with_body(pa: np.ndarray, lateral: np.ndarray, fraction: float = 0.05) -> np.ndarray:
    """Bool per slice: both rows hold at least ``fraction`` of their view's largest row sum."""
    pa_sum, lateral_sum = pa.sum(axis=1), lateral.sum(axis=1)
    return (pa_sum > fraction * pa_sum.max()) & (lateral_sum > fraction * lateral_sum.max())


def estimate_gamma(pa: np.ndarray, lateral: np.ndarray, gamma_range=(0.5, 3.0)) -> float | None:
    """Display gamma that makes the PA and lateral row masses proportional on every slice.

    ``pa`` and ``lateral`` are full-scale display values on the voxel grid, rows aligned.
    Returns None when fewer than ``MIN_ROWS_FOR_GAMMA`` slices show the body on both views.
    """
    rows = rows_with_body(pa, lateral)
    if np.count_nonzero(rows) < MIN_ROWS_FOR_GAMMA:
        return None

    def spread(log_gamma):
        return float(np.std(_row_log_ratios(pa, lateral, math.exp(log_gamma), rows)))

    lo, hi = (math.log(g) for g in gamma_range)
    result = optimize.minimize_scalar(spread, bounds=(lo, hi), method="bounded", options={"xatol": 1e-3})
    return math.exp(result.x)


def line_integral_rows(pa: np.ndarray, lateral: np.ndarray, frame: ImageFrame, voxel_mm: float,
                       options: ReconOptions) -> ViewRows:
    """Both views as line integrals on the voxel grid, lateral scaled to the PA mass and both
    to units of the body's mean attenuation (see the module docstring for the assumptions)."""
    pa_rows, lateral_rows = views_on_voxel_grid(pa, lateral, frame, voxel_mm)
    pa_rows = remove_air(to_full_scale(pa_rows, options.full_scale_percentile), voxel_mm, options)
    lateral_rows = remove_air(to_full_scale(lateral_rows, options.full_scale_percentile), voxel_mm, options)
    gamma, estimated = options.gamma, False
    if gamma is None:
        gamma = estimate_gamma(pa_rows, lateral_rows, options.gamma_range)
        estimated = gamma is not None
        gamma = 1.0 if gamma is None else gamma
    pa_rows = pa_rows ** (1.0 / gamma)
    lateral_rows = lateral_rows ** (1.0 / gamma)
    rows = rows_with_body(pa_rows, lateral_rows)
    if not rows.any():
        raise InputImageError("no axial slice shows the body on both the PA and the lateral image")
    lateral_rows *= pa_rows[rows].sum() / lateral_rows[rows].sum()
    area = body_ellipse_areas(pa_rows, lateral_rows, voxel_mm, options.body_margin_mm)
    scale = area[rows].sum() / (pa_rows[rows].sum() * voxel_mm)  # body-mean attenuation becomes 1
    return ViewRows(pa_rows * scale * voxel_mm, lateral_rows * scale * voxel_mm, gamma, estimated)


# --- the body support: one ellipse per slice ------------------------------------------------
def body_extent(rows: np.ndarray, margin_vox: float) -> tuple[np.ndarray, np.ndarray]:
    """(centre, half width) in voxels of the body on each row (half width 0 where no body)."""
    inside = rows > 0
    n = rows.shape[1]
    first = np.argmax(inside, axis=1)
    last = n - 1 - np.argmax(inside[:, ::-1], axis=1)
    has = inside.any(axis=1)
    centre = np.where(has, 0.5 * (first + last), 0.0)
    half = np.where(has, 0.5 * (last - first + 1) + margin_vox, 0.0)
    return centre, half


def ellipse_intervals(pa_rows, lateral_rows, margin_vox: float):
    """Per slice ``i`` and PA column ``j``: the depth interval ``[lo, hi)`` (voxels) of the body
    ellipse inscribed in the body's extent on the two rows (empty where ``lo >= hi``)."""
    cj, aj = body_extent(pa_rows, margin_vox)
    ck, ak = body_extent(lateral_rows, margin_vox)
    n_k = lateral_rows.shape[1]
    j = np.arange(pa_rows.shape[1])[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(aj[:, None] > 0, (j - cj[:, None]) / aj[:, None], 2.0)
    half_depth = ak[:, None] * np.sqrt(np.clip(1.0 - u**2, 0.0, None))
    lo = np.clip(np.ceil(ck[:, None] - half_depth - 1e-9), 0, n_k).astype(np.int64)
    hi = np.clip(np.floor(ck[:, None] + half_depth + 1e-9) + 1, 0, n_k).astype(np.int64)
    hi = np.where(half_depth > 0, np.maximum(hi, lo), lo)
    return lo, hi


def body_ellipse_areas(pa_rows, lateral_rows, voxel_mm: float, margin_mm: float) -> np.ndarray:
    """Area (mm^2) of the body ellipse of every slice."""
    lo, hi = ellipse_intervals(pa_rows, lateral_rows, margin_mm / voxel_mm)
    return (hi - lo).sum(axis=1) * voxel_mm**2


def ellipse_mask(lo: np.ndarray, hi: np.ndarray, n_k: int) -> np.ndarray:
    """Bool ``[i, j, k]`` of the slab's body ellipses from their depth intervals."""
    k = np.arange(n_k)[None, None, :]
    return (k >= lo[:, :, None]) & (k < hi[:, :, None])


# --- filtered back-projection (the paper) ---------------------------------------------------
def ramp_filter(rows: np.ndarray, voxel_mm: float) -> np.ndarray:
    """Ram-Lak filtered projections (spatial-domain kernel, zero padded), along the last axis."""
    n = rows.shape[-1]
    size = 1 << int(math.ceil(math.log2(max(64, 2 * n))))
    offsets = np.concatenate([np.arange(0, size // 2), np.arange(-size // 2, 0)])
    kernel = np.zeros(size)
    kernel[0] = 0.25
    odd = offsets % 2 == 1
    kernel[odd] = -1.0 / (np.pi * offsets[odd]) ** 2
    response = np.real(np.fft.fft(kernel)) / voxel_mm  # kernel spacing v: h = kernel / v^2, convolution x v
    spectrum = np.fft.rfft(rows, n=size, axis=-1) * response[: size // 2 + 1]
    return np.fft.irfft(spectrum, n=size, axis=-1)[..., :n].astype(np.float32)


def fbp_slab(start: int, stop: int, out: np.ndarray, filtered) -> None:
    """Two-angle (0 and 90 degrees) filtered back-projection of slices ``start:stop`` into ``out``
    from the ramp-filtered PA and lateral rows ``filtered``."""
    pa_f, lateral_f = filtered
    weight = np.float32(np.pi / 2)  # pi / (number of angles)
    np.add(pa_f[start:stop, :, None], lateral_f[start:stop, None, :], out=out)
    out *= weight


# --- MART (iterative proportional fitting inside the body ellipse) ------------------------
def _interval_sums(values: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``sum(values[i, lo[i, j]:hi[i, j]])`` for every ``(i, j)``."""
    cumulative = np.concatenate([np.zeros((values.shape[0], 1)), np.cumsum(values, axis=1)], axis=1)
    return np.take_along_axis(cumulative, hi, axis=1) - np.take_along_axis(cumulative, lo, axis=1)


def _coverage_sums(values_j: np.ndarray, lo: np.ndarray, hi: np.ndarray, n_k: int) -> np.ndarray:
    """``sum_j values_j[i, j] * [lo[i, j] <= k < hi[i, j]]`` for every ``(i, k)`` (difference array)."""
    n_i = values_j.shape[0]
    diff = np.zeros((n_i, n_k + 1))
    rows = np.repeat(np.arange(n_i)[:, None], lo.shape[1], axis=1)
    np.add.at(diff, (rows, lo), values_j)
    np.add.at(diff, (rows, hi), -values_j)
    return np.cumsum(diff, axis=1)[:, :n_k]


def mart_factors(rows: ViewRows, voxel_mm: float, options: ReconOptions):
    """Per slice the factors ``a[i, j]``, ``b[i, k]`` and ellipse intervals of the MART solution
    ``vol[i, j, k] = a[i, j] * b[i, k]`` inside the ellipse (attenuation, body mean = 1)."""
    lo, hi = ellipse_intervals(rows.pa, rows.lateral, options.body_margin_mm / voxel_mm)
    n_k = rows.lateral.shape[1]
    pa, lateral = consistent_rows(rows)  # both rows of a slice must carry one mass
    pa = np.where(hi > lo, pa, 0.0)  # a PA column that misses the ellipse cannot carry mass
    b = np.where(lateral > 0, 1.0, 0.0)
    a = np.zeros_like(pa)
    for _ in range(int(options.iterations)):
        along_k = _interval_sums(b, lo, hi) * voxel_mm
        a = np.divide(pa, along_k, out=np.zeros_like(pa), where=along_k > 0)
        along_j = _coverage_sums(a, lo, hi, n_k) * voxel_mm
        b = np.divide(lateral, along_j, out=np.zeros_like(lateral), where=along_j > 0)
    return a.astype(np.float32), b.astype(np.float32), lo, hi


def consistent_rows(rows: ViewRows) -> tuple[np.ndarray, np.ndarray]:
    """Both views' rows (float64) scaled per slice to one mass, the geometric mean of the two."""
    pa, lateral = rows.pa.astype(np.float64), rows.lateral.astype(np.float64)
    mass_pa, mass_lateral = pa.sum(axis=1), lateral.sum(axis=1)
    both = (mass_pa > 0) & (mass_lateral > 0)
    target = np.sqrt(mass_pa * mass_lateral)
    pa = np.where(both[:, None], pa * (target / np.where(both, mass_pa, 1.0))[:, None], 0.0)
    lateral = np.where(both[:, None], lateral * (target / np.where(both, mass_lateral, 1.0))[:, None], 0.0)
    return pa, lateral


def mart_slab(start: int, stop: int, out: np.ndarray, factors) -> None:
    """The MART solution of slices ``start:stop`` into ``out``: ``a[j] * b[k]`` inside the ellipse."""
    a, b, lo, hi = factors
    np.multiply(a[start:stop, :, None], b[start:stop, None, :], out=out)
    out *= ellipse_mask(lo[start:stop], hi[start:stop], out.shape[2])


# --- SART (additive, non-negative, inside the body ellipse) ---------------------------------
def sart_slab(rows: ViewRows, start: int, stop: int, out: np.ndarray, voxel_mm: float, options: ReconOptions,
              intervals) -> None:
    """Additive SART of slices ``start:stop``: uniform start inside the ellipse, then per iteration
    a PA and a lateral update, each followed by clipping to non-negative values in the body."""
    lo, hi = intervals
    body = ellipse_mask(lo[start:stop], hi[start:stop], out.shape[2])
    pa, lateral = rows.pa[start:stop], rows.lateral[start:stop]
    length_k = body.sum(axis=2) * voxel_mm  # chord length (mm) of each PA ray in the body
    length_j = body.sum(axis=1) * voxel_mm
    area = body.sum(axis=(1, 2)) * voxel_mm**2
    mass = 0.5 * (pa.sum(axis=1) + lateral.sum(axis=1)) * voxel_mm
    uniform = np.divide(mass, area, out=np.zeros_like(mass), where=area > 0).astype(np.float32)
    np.multiply(body, uniform[:, None, None], out=out)
    lam = np.float32(options.relaxation)
    inv_k = np.divide(lam, length_k, out=np.zeros_like(length_k, dtype=np.float32), where=length_k > 0)
    inv_j = np.divide(lam, length_j, out=np.zeros_like(length_j, dtype=np.float32), where=length_j > 0)
    for _ in range(int(options.iterations)):
        residual = (pa - out.sum(axis=2) * voxel_mm) * inv_k
        out += residual[:, :, None]
        out *= body
        np.maximum(out, 0.0, out=out)
        residual = (lateral - out.sum(axis=1) * voxel_mm) * inv_j
        out += residual[:, None, :]
        out *= body
        np.maximum(out, 0.0, out=out)


# --- the public API -------------------------------------------------------------------------
def reconstruct_volume(pa: np.ndarray, lateral: np.ndarray, frame: ImageFrame, voxel_mm: float = 1.0,
                       method: str = DEFAULT_METHOD, options: ReconOptions | None = None,
                       progress=None) -> np.ndarray:
    """Float32 frame volume ``vol[i, j, k]`` of ``frame.volume_shape(voxel_mm)`` from the two views.

    ``pa`` and ``lateral`` are the radiograph pixels at ``frame.spacing_mm`` (shapes
    ``frame.pa_shape`` and ``frame.lateral_shape``), bone bright, air dark; their rows are
    matched through ``frame.lateral_offset_mm``. Values are attenuation relative to the
    mean attenuation of the body. ``method`` is one of ``METHODS``; ``progress(fraction,
    message)`` is called per slab.
    """
    v = check_spacing(voxel_mm, "voxel spacing")[0]
    if method not in METHODS:
        raise InputImageError(f"reconstruction method {method!r} is unknown (choose from {', '.join(METHODS)})")
    if not isinstance(frame, ImageFrame):
        raise GeometryError(f"frame is a {type(frame).__name__}, not an ImageFrame")
    options = options or ReconOptions()
    report = progress or (lambda fraction, message: None)
    pa_image = _check_view(pa, frame.pa_shape, "PA")
    lateral_image = _check_view(lateral, frame.lateral_shape, "lateral")
    report(0.0, "line integrals from the images")
    rows = line_integral_rows(pa_image, lateral_image, frame, v, options)
    del pa_image, lateral_image
    shape = frame.volume_shape(v)
    volume = np.empty(shape, np.float32)
    if method == "fbp":
        filtered = (ramp_filter(rows.pa, v), ramp_filter(rows.lateral, v))
    elif method == "mart":
        factors = mart_factors(rows, v, options)
    else:
        intervals = ellipse_intervals(rows.pa, rows.lateral, options.body_margin_mm / v)
    step = int(options.slab_slices)
    for start in range(0, shape[0], step):
        stop = min(shape[0], start + step)
        out = volume[start:stop]
        if method == "fbp":
            fbp_slab(start, stop, out, filtered)
        elif method == "mart":
            mart_slab(start, stop, out, factors)
        else:
            sart_slab(rows, start, stop, out, v, options, intervals)
        report(stop / shape[0], f"{method}: slices {start}-{stop - 1} of {shape[0]}")
    return volume


RAY_OFFSET = np.array([1.234e-4, 2.345e-4])  # (i, j) voxels: keeps rays off mesh vertices that sit on the grid


def _ray_crossings(index_points: np.ndarray, triangles: np.ndarray):
    """Where rays along ``k`` through voxel centres ``(i, j)`` (plus ``RAY_OFFSET``) cross the
    triangles: (i, j, k) arrays, ``k`` fractional."""
    a, b, c = (index_points[triangles[:, n]] for n in range(3))
    corners = np.stack([a[:, :2], b[:, :2], c[:, :2]])
    lo = np.ceil(corners.min(axis=0) - RAY_OFFSET).astype(np.int64)
    hi = np.floor(corners.max(axis=0) - RAY_OFFSET).astype(np.int64)
    n_i, n_j = np.maximum(hi - lo + 1, 0).T
    counts = n_i * n_j
    which = np.repeat(np.arange(len(triangles)), counts)
    local = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    ray_i = lo[which, 0] + local // n_j[which]
    ray_j = lo[which, 1] + local % n_j[which]
    a, b, c = a[which], b[which], c[which]
    x, y = ray_i + RAY_OFFSET[0] - a[:, 0], ray_j + RAY_OFFSET[1] - a[:, 1]
    e1, e2 = b - a, c - a
    det = e1[:, 0] * e2[:, 1] - e2[:, 0] * e1[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (x * e2[:, 1] - e2[:, 0] * y) / det
        w = (e1[:, 0] * y - x * e1[:, 1]) / det
        hit = (det != 0) & (u >= 0) & (w >= 0) & (u + w <= 1)
    depth = a[hit, 2] + u[hit] * e1[hit, 2] + w[hit] * e2[hit, 2]
    return ray_i[hit], ray_j[hit], depth


def voxelize_closed_mesh(mesh, shape, voxel_mm: float) -> np.ndarray:
    """Filled bool frame mask of a closed mesh (RAS mm): voxel centres with an odd number of
    surface crossings on the ray along ``k`` before them (scan-line parity, like
    ``scores.voxelize_mesh`` but computed only inside the mesh's bounding box)."""
    from .geometry import ras_to_volume_index
    from .scores import mesh_triangles, triangulate

    points, triangles = mesh_triangles(triangulate(mesh))
    ray_i, ray_j, depth = _ray_crossings(ras_to_volume_index(points, voxel_mm), triangles)
    mask = np.zeros(shape, bool)
    keep = (ray_i >= 0) & (ray_i < shape[0]) & (ray_j >= 0) & (ray_j < shape[1])
    if not keep.any():
        return mask
    ray_i, ray_j, first = ray_i[keep], ray_j[keep], np.clip(np.ceil(depth[keep]).astype(np.int64), 0, shape[2])
    box_lo = (ray_i.min(), ray_j.min(), first.min())
    box_hi = (ray_i.max() + 1, ray_j.max() + 1, first.max())
    flips = np.zeros((box_hi[0] - box_lo[0], box_hi[1] - box_lo[1], box_hi[2] - box_lo[2] + 1), np.uint8)
    np.add.at(flips, (ray_i - box_lo[0], ray_j - box_lo[1], first - box_lo[2]), 1)
    inside = (np.cumsum(flips, axis=2, dtype=np.uint8)[:, :, :-1] & 1).astype(bool)
    mask[box_lo[0] : box_hi[0], box_lo[1] : box_hi[1], box_lo[2] : box_hi[2]] = inside
    return mask


SURFACE_SAMPLE_VOXELS = 0.5  # triangle sampling step of the surface voxelization (voxels)
CLIP_SURFACE = False  # lung_mask_volume's default ``surface`` (the pipeline's and Slicer's clipping mask). The paper
#   fills the surface voxels too; our lungs' surface already lies outside their support (lungs3d.LEVEL_WITH_LATERAL),
#   so that shell adds non-lung: from the true 2D inputs (4 settings) precision 84.4-87.0 % -> 86.0-88.5 % without
#   it, coverage 85.1-90.7 % -> 83.5-89.3 %


def surface_voxels(mesh, shape, voxel_mm: float) -> np.ndarray:
    """Bool frame mask of the voxels a mesh's surface passes through (RAS mm mesh): every
    triangle sampled on a barycentric grid no coarser than half a voxel."""
    from .geometry import ras_to_volume_index
    from .scores import mesh_triangles, triangulate

    points, triangles = mesh_triangles(triangulate(mesh))
    corners = [ras_to_volume_index(points, voxel_mm)[triangles[:, n]] for n in range(3)]
    longest = np.max([np.linalg.norm(corners[n] - corners[n - 1], axis=1) for n in range(3)], axis=0)
    steps = np.maximum(np.ceil(longest / SURFACE_SAMPLE_VOXELS).astype(np.int64), 1)
    mask = np.zeros(shape, bool)
    for n in np.unique(steps):
        a, b, c = (corner[steps == n] for corner in corners)
        u, w = np.nonzero(np.add.outer(np.arange(n + 1), np.arange(n + 1)) <= n)
        samples = a[:, None] + (u / n)[None, :, None] * (b - a)[:, None] + (w / n)[None, :, None] * (c - a)[:, None]
        ijk = np.rint(samples.reshape(-1, 3)).astype(np.int64)
        ijk = ijk[np.all((ijk >= 0) & (ijk < np.asarray(shape)), axis=1)]
        mask[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    return mask


def lung_mask_volume(lung_mesh, shape, voxel_mm: float, surface: bool = CLIP_SURFACE) -> np.ndarray:
    """Filled bool frame mask ``[i, j, k]`` of ``shape`` of the closed lung mesh (``vtkPolyData``
    in frame RAS mm, or a list of them, e.g. one per lung): the voxels whose centre lies inside,
    plus with ``surface`` (the paper's filled surface voxelization; off by default, ``CLIP_SURFACE``)
    every voxel the surface passes through, so no lung voxel at the boundary is clipped away."""
    from vtkmodules.vtkCommonDataModel import vtkPolyData

    v = check_spacing(voxel_mm, "voxel spacing")[0]
    shape = tuple(int(n) for n in shape)
    if len(shape) != 3 or min(shape) < 1:
        raise MaskError(f"volume shape {shape} is not three positive sizes")
    meshes = list(lung_mesh) if isinstance(lung_mesh, (list, tuple)) else [lung_mesh]
    if not meshes:
        raise MaskError("no lung mesh given")
    mask = np.zeros(shape, bool)
    for number, mesh in enumerate(meshes, 1):
        if not isinstance(mesh, vtkPolyData):
            raise MaskError(f"lung mesh {number} is a {type(mesh).__name__}, not a vtkPolyData")
        if mesh.GetNumberOfPoints() == 0 or mesh.GetNumberOfPolys() == 0:
            raise MaskError(f"lung mesh {number} has no triangles: nothing to fill")
        mask |= voxelize_closed_mesh(mesh, shape, v)
        if surface:
            mask |= surface_voxels(mesh, shape, v)
    return mask


def clip_volume(volume: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Float32 copy of ``volume`` with every voxel outside ``mask`` set to zero."""
    volume = np.asarray(volume)
    mask = np.asarray(mask)
    if volume.ndim != 3:
        raise GeometryError(f"volume has shape {volume.shape}, not a 3D volume")
    if mask.shape != volume.shape:
        raise MaskError(f"lung mask has shape {mask.shape} but the volume has shape {volume.shape}")
    if mask.dtype != bool:
        mask = mask != 0
    clipped = np.zeros(volume.shape, np.float32)
    np.copyto(clipped, volume, where=mask, casting="unsafe")
    return clipped
