"""Known-answer tests of XrayRibLungReconLib.geometry (geometry.md: the image frame)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from XrayRibLungReconLib.errors import SpacingError
from XrayRibLungReconLib.geometry import (
    ImageFrame,
    check_spacing,
    lps_from_ras,
    ras_to_volume_index,
    resample_image,
    resample_mask,
    volume_ijk_to_ras,
    volume_index_to_ras,
)

# deliberately all different, so that a mix-up of shapes or axes changes the answers
FRAME = ImageFrame(spacing_mm=0.8, pa_shape=(120, 100), lateral_shape=(130, 90), lateral_offset_mm=4.0)


# --- check_spacing ----------------------------------------------------------------------

@pytest.mark.parametrize("bad, words", [
    (0, ["0", "positive"]),
    (-1, ["-1", "positive"]),
    (math.nan, ["nan", "finite"]),
    (math.inf, ["inf", "finite"]),
    ((0.5, -0.2), ["-0.2", "positive"]),
    ([], ["empty"]),
])
def test_check_spacing_rejects(bad, words):
    with pytest.raises(SpacingError) as info:
        check_spacing(bad, "PA pixel spacing")
    message = str(info.value)
    assert message.startswith("PA pixel spacing")
    for word in words:
        assert word in message


def test_check_spacing_returns_python_floats():
    assert check_spacing(0.5) == (0.5,)
    result = check_spacing(np.array([0.25, 2]))
    assert result == (0.25, 2.0)
    assert all(type(v) is float for v in result)
    assert check_spacing([[1, 2], [3, 4]]) == (1.0, 2.0, 3.0, 4.0)


# --- resample_image ---------------------------------------------------------------------

def block_centre_mm(image, spacing):
    """Intensity-weighted centre (row, col) in mm from the top-left edge."""
    rows, cols = np.indices(image.shape, dtype=float)
    weight = image.astype(float)
    return np.array([((rows + 0.5) * weight).sum(), ((cols + 0.5) * weight).sum()]) * spacing / weight.sum()


@pytest.mark.parametrize("old, new, shape, block", [
    (0.5, 0.7, (200, 160), (slice(50, 61), slice(30, 44))),
    (1.4, 0.35, (60, 50), (slice(20, 25), slice(11, 17))),
])
def test_resample_keeps_extent_and_top_left_edge(old, new, shape, block):
    image = np.zeros(shape, np.float32)
    image[block] = 1.0
    out = resample_image(image, old, new)
    expected_shape = tuple(int(round(n * old / new)) for n in shape)
    assert out.shape == expected_shape
    assert out.dtype == np.float32
    np.testing.assert_allclose(np.array(out.shape) * new, np.array(shape) * old, atol=new / 2)
    centre_in = block_centre_mm(image, old)
    centre_out = block_centre_mm(out, new)
    assert np.all(np.abs(centre_out - centre_in) < new / 2), (centre_in, centre_out)


def test_resample_ramp_known_values():
    """Output pixel centre n lies at (n + 0.5) * new mm: a linear ramp is sampled there exactly."""
    ramp = np.tile(np.arange(40, dtype=np.float32), (70, 1))  # value = column index j (centre at j + 0.5 mm)
    out = resample_image(ramp, 1.0, 0.5)
    assert out.shape == (140, 80)
    n = np.arange(2, 78)
    np.testing.assert_allclose(out[5, n], (n + 0.5) * 0.5 - 0.5, atol=1e-5)
    np.testing.assert_allclose(out[:, 10], out[0, 10])  # constant down the rows


def test_resample_anisotropic_to_isotropic_shape():
    out = resample_image(np.random.default_rng(0).random((100, 60)), (0.4, 0.8), 0.8)
    assert out.shape == (50, 60)


def test_resample_same_spacing_is_a_copy():
    image = np.random.default_rng(1).random((30, 40)).astype(np.float32)
    out = resample_image(image, 0.5, (0.5, 0.5))
    np.testing.assert_array_equal(out, image)
    out[0, 0] = -5
    assert image[0, 0] != -5


def test_downsampling_preserves_the_mean():
    image = np.random.default_rng(2).random((300, 240)).astype(np.float32) * 100 + 50
    out = resample_image(image, 0.2, 0.7)
    assert abs(out.mean() - image.mean()) / image.mean() < 0.01


def test_downsampling_is_anti_aliased():
    """Stripes with a 2-pixel period, downsampled 3x, must blur to a flat grey, not alias to stripes."""
    stripes = np.tile(np.array([0.0, 1.0], np.float32), (90, 60))  # 90 x 120, alternating columns
    out = resample_image(stripes, 0.5, 1.5)
    assert out.shape == (30, 40)
    inner = out[3:-3, 3:-3]
    assert abs(inner.mean() - 0.5) < 0.01
    assert inner.std() < 0.05  # without the Gaussian, linear sampling at columns 3n+1 gives 0/1 stripes (std 0.5)


def test_resample_rejects_bad_spacing():
    with pytest.raises(SpacingError, match="output spacing"):
        resample_image(np.ones((10, 10)), 1.0, 0.0)
    with pytest.raises(SpacingError, match="input spacing"):
        resample_image(np.ones((10, 10)), math.nan, 1.0)


# --- resample_mask ----------------------------------------------------------------------

def test_resample_mask_upsampling_doubles_block():
    mask = np.zeros((40, 40), bool)
    mask[10:20, 5:15] = True
    out = resample_mask(mask, 1.0, 0.5)
    assert out.dtype == bool and out.shape == (80, 80)
    rows, cols = np.nonzero(out)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (20, 39, 10, 29)
    assert out.sum() == 400


def test_resample_mask_thresholds_at_one_half():
    mask = np.zeros((64, 64), bool)
    mask[30, 30] = True  # one pixel: a fraction far below one half at 4x coarser
    mask[0:32, 40:64] = True  # a big block survives
    out = resample_mask(mask, 1.0, 4.0)
    assert out.shape == (16, 16)
    assert not out[7, 7]
    assert out[2:6, 11:15].all()
    assert not out[12:, :].any()
    assert abs(out.sum() * 16 - 32 * 24) <= 4 * 16  # area kept to within a row of coarse pixels


# --- ImageFrame: pixels <-> RAS -----------------------------------------------------------

def test_plane_positions():
    assert FRAME.pa_plane_a_mm == pytest.approx(-0.5 * 90 * 0.8)
    assert FRAME.lateral_plane_r_mm == pytest.approx(-0.5 * 100 * 0.8)


def test_pa_pixel_to_ras_as_geometry_md():
    s = 0.8
    rows = np.array([0, 10, 119, 3.25])
    cols = np.array([0, 20, 99, 7.5])
    ras = FRAME.pa_pixel_to_ras(rows, cols)
    assert ras.shape == (4, 3)
    np.testing.assert_allclose(ras[:, 0], -(cols + 0.5) * s)
    np.testing.assert_allclose(ras[:, 1], FRAME.pa_plane_a_mm)
    np.testing.assert_allclose(ras[:, 2], -(rows + 0.5) * s)
    np.testing.assert_allclose(FRAME.pa_pixel_to_ras(0, 0), [-0.4, -36.0, -0.4])
    np.testing.assert_allclose(FRAME.pa_pixel_to_ras(2, 3, a_mm=-7.0), [-2.8, -7.0, -2.0])


def test_lateral_pixel_to_ras_as_geometry_md():
    s = 0.8
    rows = np.array([0, 10, 129, 3.25])
    cols = np.array([0, 20, 89, 7.5])
    ras = FRAME.lateral_pixel_to_ras(rows, cols)
    np.testing.assert_allclose(ras[:, 0], FRAME.lateral_plane_r_mm)
    np.testing.assert_allclose(ras[:, 1], -(cols + 0.5) * s)
    np.testing.assert_allclose(ras[:, 2], -(rows + 0.5) * s + 4.0)
    np.testing.assert_allclose(FRAME.lateral_pixel_to_ras(0, 0), [-40.0, -0.4, 3.6])
    np.testing.assert_allclose(FRAME.lateral_pixel_to_ras(1, 1, r_mm=5.0), [5.0, -1.2, 2.8])


def test_round_trips():
    rng = np.random.default_rng(3)
    rows, cols = rng.uniform(0, 119, 50), rng.uniform(0, 89, 50)
    np.testing.assert_allclose(FRAME.ras_to_pa_pixel(FRAME.pa_pixel_to_ras(rows, cols)), np.stack([rows, cols], 1))
    np.testing.assert_allclose(FRAME.ras_to_lateral_pixel(FRAME.lateral_pixel_to_ras(rows, cols)),
                               np.stack([rows, cols], 1))
    np.testing.assert_allclose(FRAME.ras_to_pa_pixel(np.array([-0.4, 0.0, -0.4])), [0.0, 0.0])


def test_pa_and_lateral_pixels_meet_at_one_point():
    """PA (i, j) and lateral (i', k) of the same height give R from the PA, A from the lateral, S shared."""
    s, offset = 0.8, 4.0
    i, j, k = 40, 25, 60
    point = np.array([-(j + 0.5) * s, -(k + 0.5) * s, -(i + 0.5) * s])
    pa_row, pa_col = FRAME.ras_to_pa_pixel(point)
    lat_row, lat_col = FRAME.ras_to_lateral_pixel(point)
    assert (pa_row, pa_col) == pytest.approx((i, j))
    assert (lat_row, lat_col) == pytest.approx((i + offset / s, k))  # the lateral top is 4 mm (5 rows) higher
    pa_ray = FRAME.pa_pixel_to_ras(pa_row, pa_col)
    lat_ray = FRAME.lateral_pixel_to_ras(lat_row, lat_col)
    assert pa_ray[2] == pytest.approx(lat_ray[2])  # same height
    np.testing.assert_allclose([pa_ray[0], lat_ray[1], pa_ray[2]], point)


# --- IJK-to-RAS matrices ----------------------------------------------------------------------

PIXELS = [(0, 0), (10, 3), (119, 99), (57, 12), (2.5, 80.25)]


@pytest.mark.parametrize("row, col", PIXELS)
def test_pa_ijk_to_ras_matches_pixel_to_ras(row, col):
    matrix = FRAME.pa_ijk_to_ras()
    np.testing.assert_allclose((matrix @ [col, row, 0, 1])[:3], FRAME.pa_pixel_to_ras(row, col), atol=1e-9)


@pytest.mark.parametrize("row, col", PIXELS)
def test_lateral_ijk_to_ras_matches_pixel_to_ras(row, col):
    matrix = FRAME.lateral_ijk_to_ras()
    np.testing.assert_allclose((matrix @ [col, row, 0, 1])[:3], FRAME.lateral_pixel_to_ras(row, col), atol=1e-9)


def test_ijk_to_ras_matrices_are_proper_and_normals_point_along_body_axes():
    s = FRAME.spacing_mm
    for matrix, normal_axis in ((FRAME.pa_ijk_to_ras(), 1), (FRAME.lateral_ijk_to_ras(), 0)):
        assert matrix.shape == (4, 4)
        np.testing.assert_array_equal(matrix[3], [0, 0, 0, 1])
        assert abs(np.linalg.det(matrix[:3, :3])) == pytest.approx(s**3)
        normal = matrix[:3, 2] / np.linalg.norm(matrix[:3, 2])
        expected = np.zeros(3)
        expected[normal_axis] = 1
        assert abs(normal @ expected) == pytest.approx(1.0)  # PA normal is +-A, lateral normal +-R
        for column in range(3):
            assert np.linalg.norm(matrix[:3, column]) == pytest.approx(s)


# --- frame volumes ---------------------------------------------------------------------------

@pytest.mark.parametrize("voxel", [0.8, 2.5])
def test_volume_ijk_to_ras_uses_slicer_ijk_order(voxel):
    matrix = volume_ijk_to_ras(voxel)
    for i, j, k in [(0, 0, 0), (3, 7, 11), (40, 1, 2), (1.5, 2.25, 9)]:
        np.testing.assert_allclose((matrix @ [k, j, i, 1])[:3], volume_index_to_ras(np.array([i, j, k]), voxel),
                                   atol=1e-9)
    np.testing.assert_allclose(volume_index_to_ras(np.array([0, 0, 0]), voxel), [-0.5 * voxel] * 3)


def test_volume_index_to_ras_known_values():
    np.testing.assert_allclose(volume_index_to_ras(np.array([1, 2, 3]), 2.0), [-5.0, -7.0, -3.0])
    points = volume_index_to_ras(np.array([[0, 0, 0], [1, 2, 3]]), 2.0)
    assert points.shape == (2, 3)


def test_volume_grid_matches_the_image_frame_at_the_frame_spacing():
    """Voxel (i, j, k) at the frame spacing is where PA pixel (i, j) and lateral column k meet."""
    frame = ImageFrame(0.8, (120, 100), (120, 90))
    i, j, k = 30, 44, 70
    point = volume_index_to_ras(np.array([i, j, k]), 0.8)
    assert tuple(frame.ras_to_pa_pixel(point)) == pytest.approx((i, j))
    assert tuple(frame.ras_to_lateral_pixel(point)) == pytest.approx((i, k))


def test_ras_to_volume_index_inverts():
    rng = np.random.default_rng(4)
    index = rng.uniform(0, 50, (20, 3))
    np.testing.assert_allclose(ras_to_volume_index(volume_index_to_ras(index, 1.7), 1.7), index)


def test_volume_shape():
    frame = ImageFrame(1.0, (100, 80), (90, 70))
    assert frame.volume_shape() == (100, 80, 70)
    assert frame.volume_shape(2.0) == (50, 40, 35)
    taller = ImageFrame(1.0, (100, 80), (110, 70), lateral_offset_mm=-20.0)  # lateral reaches 130 rows down
    assert taller.volume_shape() == (130, 80, 70)
    assert ImageFrame(0.5, (100, 80), (90, 70)).volume_shape(1.0) == (50, 40, 35)
    with pytest.raises(SpacingError):
        frame.volume_shape(0)


def test_volume_ijk_to_ras_rejects_bad_voxel():
    with pytest.raises(SpacingError):
        volume_ijk_to_ras(-1)


def test_lps_from_ras():
    np.testing.assert_allclose(lps_from_ras([1.0, 2.0, 3.0]), [-1.0, -2.0, 3.0])
    ras = np.array([[1.0, 2.0, 3.0]])
    lps_from_ras(ras)
    np.testing.assert_array_equal(ras, [[1.0, 2.0, 3.0]])  # the input is not modified


# --- dict round trip and validation ---------------------------------------------------------

def test_to_dict_from_dict_round_trip():
    data = FRAME.to_dict()
    assert data == {"spacing_mm": 0.8, "pa_shape": [120, 100], "lateral_shape": [130, 90], "lateral_offset_mm": 4.0}
    assert ImageFrame.from_dict(data) == FRAME
    assert ImageFrame.from_dict({"spacing_mm": 1, "pa_shape": [64, 64], "lateral_shape": [64, 70]}) == \
        ImageFrame(1.0, (64, 64), (64, 70), 0.0)


@pytest.mark.parametrize("offset", [math.nan, math.inf])
def test_bad_lateral_offset(offset):
    with pytest.raises(SpacingError, match="offset"):
        ImageFrame(1.0, (64, 64), (64, 64), lateral_offset_mm=offset)


@pytest.mark.parametrize("spacing", [0, -0.5, math.nan])
def test_bad_frame_spacing(spacing):
    with pytest.raises(SpacingError, match="image frame spacing"):
        ImageFrame(spacing, (64, 64), (64, 64))
