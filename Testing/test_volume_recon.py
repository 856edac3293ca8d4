"""Tests of the two-view volume reconstruction and lung clipping (volume_recon.py), on small phantoms."""

import math

import numpy as np
import pytest
from vtkmodules.vtkCommonDataModel import vtkPolyData
from vtkmodules.vtkFiltersSources import vtkSphereSource

from XrayRibLungReconLib.errors import GeometryError, InputImageError, MaskError, SpacingError
from XrayRibLungReconLib.geometry import ImageFrame, ras_to_volume_index
from XrayRibLungReconLib.volume_recon import (
    METHODS,
    ReconOptions,
    clip_volume,
    estimate_gamma,
    line_integral_rows,
    lung_mask_volume,
    reconstruct_volume,
)

GAMMA = 1.3
SPINE_JK = (30, 33)  # a dense block behind the centre, (j, k) voxels


def phantom(n_i=24, n_j=60, n_k=44) -> np.ndarray:
    """A chest-like slab ``mu[i, j, k]`` (1 mm voxels): elliptic body of soft tissue, two
    low-attenuation lungs that change size with the slice, a dense spine block at the back."""
    i, j, k = np.meshgrid(np.arange(n_i), np.arange(n_j), np.arange(n_k), indexing="ij")
    body = ((j - 29.5) / 27) ** 2 + ((k - 21.5) / 19) ** 2 <= 1
    mu = np.where(body, 1.0, 0.0)
    grow = 1.0 + 0.4 * i / n_i
    for centre in (15.0, 44.0):
        lung = ((j - centre) / (9 * grow)) ** 2 + ((k - 19) / 12) ** 2 <= 1
        mu[lung & body] = 0.25
    sj, sk = SPINE_JK
    mu[:, sj - 3 : sj + 4, sk - 3 : sk + 4] = 2.5
    return mu


def radiographs(mu: np.ndarray, gamma: float = GAMMA) -> tuple[np.ndarray, np.ndarray]:
    """PA (sum along k) and lateral (sum along j) line integrals shown as 16-bit radiographs."""
    pa, lateral = mu.sum(axis=2), mu.sum(axis=1)
    full = max(pa.max(), lateral.max())
    return tuple(np.round(60000 * (x / full) ** gamma).astype(np.uint16) for x in (pa, lateral))


def ncc(a, b) -> float:
    a, b = a.ravel() - a.mean(), b.ravel() - b.mean()
    return float(a @ b / math.sqrt((a @ a) * (b @ b)))


@pytest.fixture(scope="module")
def case():
    mu = phantom()
    pa, lateral = radiographs(mu)
    return mu, pa, lateral, ImageFrame(1.0, pa.shape, lateral.shape)


# --- reconstruction ------------------------------------------------------------------------------
@pytest.mark.parametrize("method", METHODS)
def test_volume_on_the_frame_grid(case, method):
    _, pa, lateral, frame = case
    for voxel in (1.0, 2.0):
        volume = reconstruct_volume(pa, lateral, frame, voxel, method)
        assert volume.dtype == np.float32
        assert volume.shape == frame.volume_shape(voxel)
        assert np.all(np.isfinite(volume))


@pytest.mark.parametrize("method", METHODS)
def test_dense_block_reconstructed_where_it_is(case, method):
    """Catches swapped axes or mirrored views: the spine block is the brightest column of the volume."""
    _, pa, lateral, frame = case
    volume = reconstruct_volume(pa, lateral, frame, 1.0, method)
    j, k = np.unravel_index(np.argmax(volume.mean(axis=0)), volume.shape[1:])
    assert abs(j - SPINE_JK[0]) <= 3 and abs(k - SPINE_JK[1]) <= 3


def test_gamma_estimated_from_the_two_views(case):
    _, pa, lateral, frame = case
    rows = line_integral_rows(pa.astype(np.float32), lateral.astype(np.float32), frame, 1.0, ReconOptions())
    assert rows.gamma_estimated
    assert rows.gamma == pytest.approx(GAMMA, abs=0.05)
    linear = radiographs(phantom(), gamma=1.0)
    assert estimate_gamma(*(x / x.max() for x in (linear[0], linear[1] * 1.0))) == pytest.approx(1.0, abs=0.05)


def test_mart_beats_fbp_and_reproduces_the_views(case):
    mu, pa, lateral, frame = case
    fbp = reconstruct_volume(pa, lateral, frame, 1.0, "fbp")
    mart = reconstruct_volume(pa, lateral, frame, 1.0, "mart")
    assert ncc(mart, mu) > ncc(fbp, mu) + 0.1
    assert ncc(mart, mu) > 0.8
    assert mart.min() >= 0 and fbp.min() < 0  # MART is non-negative, plain FBP is not
    assert ncc(mart.sum(axis=2), mu.sum(axis=2)) > 0.99
    assert ncc(mart.sum(axis=1), mu.sum(axis=1)) > 0.99
    # body-mean units: the mean inside the body is about 1
    body = mu > 0
    assert mart[body].mean() == pytest.approx(1.0, rel=0.15)


def test_sart_is_constrained_to_the_body(case):
    mu, pa, lateral, frame = case
    sart = reconstruct_volume(pa, lateral, frame, 1.0, "sart")
    assert sart.min() >= 0
    outside = ~(np.pad(mu > 0, ((0, 0), (2, 2), (2, 2)))[:, 2:-2, 2:-2])
    far = outside & (np.abs(np.arange(mu.shape[2]) - 21.5)[None, None, :] > 21)
    assert np.all(sart[far] == 0)
    assert ncc(sart, mu) > 0.8


def test_slabs_and_lateral_offset_do_not_change_the_result(case):
    _, pa, lateral, frame = case
    whole = reconstruct_volume(pa, lateral, frame, 1.0, "mart", ReconOptions(slab_slices=64))
    sliced = reconstruct_volume(pa, lateral, frame, 1.0, "mart", ReconOptions(slab_slices=1))
    np.testing.assert_allclose(whole, sliced, rtol=1e-5, atol=1e-6)
    shifted = np.concatenate([np.zeros((5, lateral.shape[1]), lateral.dtype), lateral])
    offset_frame = ImageFrame(1.0, pa.shape, shifted.shape, lateral_offset_mm=5.0)
    assert offset_frame.volume_shape(1.0) == frame.volume_shape(1.0)
    moved = reconstruct_volume(pa, shifted, offset_frame, 1.0, "mart")
    np.testing.assert_allclose(moved, whole, rtol=1e-4, atol=1e-5)


def test_exposure_of_either_view_does_not_matter(case):
    """Each view is read relative to its own full scale and the lateral is scaled to the PA mass."""
    _, pa, lateral, frame = case
    reference = reconstruct_volume(pa, lateral, frame, 1.0, "mart")
    darker = reconstruct_volume(pa, (lateral * 0.6).astype(np.float32), frame, 1.0, "mart")
    np.testing.assert_allclose(darker, reference, rtol=1e-3, atol=1e-4)


def test_progress_reaches_one(case):
    _, pa, lateral, frame = case
    calls = []
    reconstruct_volume(pa, lateral, frame, 1.0, "fbp", ReconOptions(slab_slices=8),
                       progress=lambda f, m: calls.append((f, m)))
    assert len(calls) >= 4 and calls[-1][0] == pytest.approx(1.0)


# --- bad input ------------------------------------------------------------------------------------
def test_bad_inputs_name_the_problem(case):
    _, pa, lateral, frame = case
    with pytest.raises(GeometryError, match="PA image has shape"):
        reconstruct_volume(pa[:-1], lateral, frame)
    with pytest.raises(GeometryError, match="lateral image has shape"):
        reconstruct_volume(pa, lateral[:, :-2], frame)
    with pytest.raises(InputImageError, match="not a 2D image"):
        reconstruct_volume(pa[None], lateral, frame)
    bad = pa.astype(float)
    bad[3, 3] = np.nan
    with pytest.raises(InputImageError, match="NaN"):
        reconstruct_volume(bad, lateral, frame)
    with pytest.raises(InputImageError, match="constant"):
        reconstruct_volume(pa, np.zeros_like(lateral), frame)
    with pytest.raises(InputImageError, match="unknown"):
        reconstruct_volume(pa, lateral, frame, method="radon")
    for voxel in (0, -1.0, float("nan")):
        with pytest.raises(SpacingError):
            reconstruct_volume(pa, lateral, frame, voxel)
    with pytest.raises(GeometryError, match="not an ImageFrame"):
        reconstruct_volume(pa, lateral, {"spacing_mm": 1.0})
    with pytest.raises(InputImageError, match="gamma"):
        ReconOptions(gamma=-1.0)
    top_only, bottom_only = pa.copy(), lateral.copy()
    top_only[12:], bottom_only[:12] = 0, 0
    with pytest.raises(InputImageError, match="no axial slice shows the body on both"):
        reconstruct_volume(top_only, bottom_only, frame)


# --- lung mask and clipping -------------------------------------------------------------------------
def sphere(centre_ras, radius_mm) -> vtkPolyData:
    source = vtkSphereSource()
    source.SetCenter(*centre_ras)
    source.SetRadius(radius_mm)
    source.SetThetaResolution(48)
    source.SetPhiResolution(48)
    source.Update()
    return source.GetOutput()


def test_lung_mask_is_a_filled_sphere_in_place():
    shape, voxel = (40, 50, 30), 1.0
    centre = (-25.0, -15.0, -20.0)
    mask = lung_mask_volume(sphere(centre, 8.0), shape, voxel, surface=False)
    assert mask.dtype == bool and mask.shape == shape
    assert np.count_nonzero(mask) == pytest.approx(4 / 3 * math.pi * 8.0**3, rel=0.06)
    np.testing.assert_allclose(np.argwhere(mask).mean(axis=0), ras_to_volume_index(np.array(centre), voxel), atol=0.3)
    assert mask[tuple(np.round(ras_to_volume_index(np.array(centre), voxel)).astype(int))]  # filled, not a shell
    both = lung_mask_volume([sphere(centre, 8.0), sphere((-10.0, -15.0, -5.0), 4.0)], shape, voxel, surface=False)
    assert np.count_nonzero(both) > np.count_nonzero(mask) and np.all(both[mask])


def test_surface_voxelization_adds_the_shell_the_surface_crosses():
    """Every voxel the sphere's surface crosses is added, and nothing farther than a voxel's half-diagonal."""
    shape, voxel, centre, radius = (40, 50, 30), 1.0, np.array((-25.0, -15.0, -20.0)), 8.0
    inside = lung_mask_volume(sphere(tuple(centre), radius), shape, voxel, surface=False)
    filled = lung_mask_volume(sphere(tuple(centre), radius), shape, voxel, surface=True)
    distance = np.linalg.norm(np.argwhere(filled) - ras_to_volume_index(centre, voxel), axis=1)
    assert np.all(filled[inside]) and filled.sum() > inside.sum() * 1.15
    assert distance.max() <= radius + 0.5 * math.sqrt(3) + 0.05
    grid = np.indices(shape).reshape(3, -1).T
    near = np.abs(np.linalg.norm(grid - ras_to_volume_index(centre, voxel), axis=1) - radius) < 0.3
    assert filled.reshape(-1)[near].all()  # voxels whose centre is on the surface


def test_lung_mask_agrees_with_the_vtk_stencil():
    """Scan-line parity fill against ``scores.voxelize_mesh``, also for a mesh cut by the volume's faces."""
    from XrayRibLungReconLib.scores import voxelize_mesh

    shape = (30, 36, 26)
    for centre, radius in (((-18.3, -12.7, -15.1), 9.6), ((-2.0, -24.0, -27.0), 7.0), ((-60.0, -5.0, -5.0), 4.0)):
        mesh = sphere(centre, radius)
        mine = lung_mask_volume(mesh, shape, 1.0, surface=False)
        assert np.count_nonzero(mine ^ voxelize_mesh(mesh, shape, 1.0)) <= 0.01 * max(np.count_nonzero(mine), 1)
    assert not lung_mask_volume(sphere((-60.0, -5.0, -5.0), 4.0), shape, 1.0, surface=True).any()  # outside the volume


def test_lung_mask_bad_meshes():
    with pytest.raises(MaskError, match="no triangles"):
        lung_mask_volume(vtkPolyData(), (10, 10, 10), 1.0)
    with pytest.raises(MaskError, match="not a vtkPolyData"):
        lung_mask_volume(np.zeros((3, 3)), (10, 10, 10), 1.0)
    with pytest.raises(MaskError, match="no lung mesh"):
        lung_mask_volume([], (10, 10, 10), 1.0)
    with pytest.raises(SpacingError):
        lung_mask_volume(sphere((-5, -5, -5), 2), (10, 10, 10), 0.0)
    with pytest.raises(MaskError, match="shape"):
        lung_mask_volume(sphere((-5, -5, -5), 2), (10, 10), 1.0)


def test_clip_volume_zeroes_outside():
    volume = np.arange(24, dtype=np.float64).reshape(2, 3, 4) - 5
    mask = np.zeros(volume.shape, np.uint8)
    mask[1, 1:, 2:] = 1
    clipped = clip_volume(volume, mask)
    assert clipped.dtype == np.float32
    np.testing.assert_array_equal(clipped[mask > 0], volume[mask > 0])
    assert np.all(clipped[mask == 0] == 0)
    with pytest.raises(MaskError, match="shape"):
        clip_volume(volume, mask[:, :2])
    with pytest.raises(GeometryError, match="3D"):
        clip_volume(volume[0], mask[0])
