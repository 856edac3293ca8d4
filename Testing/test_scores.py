"""Known-answer tests of XrayRibLungReconLib.scores."""

import math

import numpy as np
import pytest
from vtkmodules.vtkFiltersSources import vtkSphereSource

from XrayRibLungReconLib import scores
from XrayRibLungReconLib.errors import MaskError, SpacingError
from XrayRibLungReconLib.geometry import volume_index_to_ras

SHAPE = (40, 48, 56)  # deliberately not cubic, so an axis mix-up changes the answers
CENTRE = (19.0, 23.0, 27.0)  # (i, j, k) of the sphere centre, in voxels


def sphere_mask(radius_mm, voxel_mm=1.0, shape=SHAPE, centre=CENTRE):
    """Voxels of the frame grid whose centre lies within ``radius_mm`` of the index point ``centre``."""
    grid = np.indices(shape, dtype=float)
    d2 = sum((g - c) ** 2 for g, c in zip(grid, centre))
    return d2 * voxel_mm**2 <= radius_mm**2


def sphere_mesh(radius_mm, voxel_mm=1.0, centre=CENTRE, resolution=96):
    """A closed triangulated sphere in RAS mm, centred on the index point ``centre``."""
    source = vtkSphereSource()
    source.SetCenter(*volume_index_to_ras(np.array(centre), voxel_mm))
    source.SetRadius(radius_mm)
    source.SetThetaResolution(resolution)
    source.SetPhiResolution(resolution)
    source.Update()
    return source.GetOutput()


# --- 2D ------------------------------------------------------------------------------
def offset_squares():
    pred = np.zeros((40, 40), bool)
    truth = np.zeros((40, 40), bool)
    pred[10:30, 10:30] = True  # 20 x 20
    truth[10:30, 15:35] = True  # the same square moved 5 columns: overlap 20 x 15
    return pred, truth


def test_offset_squares_have_analytic_dice_jaccard_accuracy():
    pred, truth = offset_squares()
    assert scores.dice(pred, truth) == pytest.approx(2 * 300 / 800)
    assert scores.jaccard(pred, truth) == pytest.approx(300 / 500)
    assert scores.pixel_accuracy(pred, truth) == pytest.approx(1 - 200 / 1600)
    assert scores.mask_scores_2d(pred, truth) == pytest.approx({"accuracy": 0.875, "dice": 0.75, "jaccard": 0.6})


def test_offset_discs_dice_matches_lens_area():
    rows, cols = np.indices((400, 400))
    r, d = 100.0, 60.0  # two discs of radius r, centres d apart
    pred = (rows - 200) ** 2 + (cols - 170) ** 2 <= r**2
    truth = (rows - 200) ** 2 + (cols - 230) ** 2 <= r**2
    lens = 2 * r**2 * math.acos(d / (2 * r)) - 0.5 * d * math.sqrt(4 * r**2 - d**2)
    expected = lens / (math.pi * r**2)
    assert scores.dice(pred, truth) == pytest.approx(expected, abs=0.005)
    assert scores.jaccard(pred, truth) == pytest.approx(expected / (2 - expected), abs=0.005)


def test_empty_masks_score_one_and_identical_masks_score_one():
    empty = np.zeros((5, 5), bool)
    assert scores.dice(empty, empty) == 1.0
    assert scores.jaccard(empty, empty) == 1.0
    pred, _ = offset_squares()
    assert scores.mask_scores_2d(pred, pred) == {"accuracy": 1.0, "dice": 1.0, "jaccard": 1.0}
    assert scores.dice(pred, ~pred) == 0.0


def test_dice_works_in_3d():
    a, b = np.zeros((10, 10, 10), bool), np.zeros((10, 10, 10), bool)
    a[:5], b[2:7] = True, True  # overlap 3 of 5 slabs
    assert scores.dice(a, b) == pytest.approx(0.6)
    assert scores.jaccard(a, b) == pytest.approx(3 / 7)


def test_shape_mismatch_raises_mask_error_naming_shapes():
    with pytest.raises(MaskError, match=r"\(3, 4\).*\(4, 3\)"):
        scores.dice(np.ones((3, 4)), np.ones((4, 3)))
    with pytest.raises(MaskError):
        scores.pixel_accuracy(np.ones((3, 4)), np.ones((3, 5)))


# --- meshes and surfaces --------------------------------------------------------------
def test_voxelize_mesh_fills_sphere_in_the_right_place():
    voxel = 0.8
    radius = 12.0
    mask = scores.voxelize_mesh(sphere_mesh(radius, voxel), SHAPE, voxel)
    assert mask.shape == SHAPE and mask.dtype == bool
    expected = 4 / 3 * math.pi * radius**3 / voxel**3
    assert mask.sum() == pytest.approx(expected, rel=0.03)
    centroid = volume_index_to_ras(np.argwhere(mask).mean(axis=0), voxel)
    np.testing.assert_allclose(centroid, volume_index_to_ras(np.array(CENTRE), voxel), atol=0.1)
    # Solid, not a shell: the centre voxel is inside.
    assert mask[tuple(int(c) for c in CENTRE)]


def test_mesh_surface_points_lie_on_sphere_and_cover_it():
    radius = 10.0
    points = scores.mesh_surface_points(sphere_mesh(radius, resolution=16), spacing_mm=0.5)
    centre = volume_index_to_ras(np.array(CENTRE), 1.0)
    r = np.linalg.norm(points - centre, axis=1)
    assert r.max() <= radius + 1e-4 and r.min() > radius - 0.3
    assert len(points) >= 4 * math.pi * radius**2 / 0.25 * 0.95
    again = scores.mesh_surface_points(sphere_mesh(radius, resolution=16), spacing_mm=0.5)
    np.testing.assert_array_equal(points, again)  # deterministic


def test_mask_surface_points_are_in_ras_and_close_at_border():
    mask = sphere_mask(10.0)
    points = scores.mask_surface_points(mask, 1.0)
    centre = volume_index_to_ras(np.array(CENTRE), 1.0)
    r = np.linalg.norm(points - centre, axis=1)
    assert abs(r.mean() - 10.0) < 0.5
    box = np.ones((3, 4, 5), bool)  # fills the volume: padding must still give a closed box
    points = scores.mask_surface_points(box, 2.0)
    index = np.stack([-points[:, 2], -points[:, 0], -points[:, 1]], axis=1) / 2.0 - 0.5
    np.testing.assert_allclose(index.min(axis=0), [-0.5, -0.5, -0.5])
    np.testing.assert_allclose(index.max(axis=0), [2.5, 3.5, 4.5])


def test_concentric_sphere_masks_are_two_mm_apart():
    inner = scores.mask_surface_points(sphere_mask(10.0), 1.0)
    outer = scores.mask_surface_points(sphere_mask(12.0), 1.0)
    result = scores.surface_distance_scores(inner, outer)
    assert result["mean_surface_distance_mm"] == pytest.approx(2.0, abs=0.3)
    assert result["hausdorff95_mm"] == pytest.approx(2.0, abs=0.5)
    assert result["mean_a_to_b_mm"] == pytest.approx(2.0, abs=0.3)
    assert result["mean_b_to_a_mm"] == pytest.approx(2.0, abs=0.3)


def test_surface_distances_of_known_points():
    a = np.array([[0.0, 0, 0], [10, 0, 0]])
    b = np.array([[0.0, 3, 0]])
    a_to_b, b_to_a = scores.surface_distances(a, b)
    np.testing.assert_allclose(a_to_b, [3.0, math.hypot(10, 3)])
    np.testing.assert_allclose(b_to_a, [3.0])
    result = scores.surface_distance_scores(a, b)
    assert result["mean_surface_distance_mm"] == pytest.approx((6 + math.hypot(10, 3)) / 3)
    assert result["mean_b_to_a_mm"] == pytest.approx(3.0)


def test_fraction_within_counts_truth_points_near_prediction():
    truth = np.array([[0.0, 0, 0], [4, 0, 0], [6, 0, 0], [20, 0, 0]])
    pred = np.array([[0.0, 0, 0]])
    assert scores.fraction_within(truth, pred, 5.0) == pytest.approx(0.5)
    assert scores.fraction_within(truth, pred, 25.0) == 1.0


def test_subsampling_is_deterministic_and_capped():
    points = np.random.default_rng(1).random((1000, 3))
    sub = scores.subsample_points(points, 100)
    assert sub.shape == (100, 3)
    np.testing.assert_array_equal(sub, scores.subsample_points(points, 100))
    assert scores.subsample_points(points, 5000).shape == (1000, 3)


# --- volume scores ----------------------------------------------------------------------
def test_mesh_sphere_matches_mask_sphere_of_same_radius():
    result = scores.volume_scores(sphere_mesh(10.0), sphere_mask(10.0), 1.0)
    assert result["mean_surface_distance_mm"] < 0.5
    assert result["dice"] > 0.95
    assert result["volume_ratio"] == pytest.approx(1.0, abs=0.03)


def test_volume_ratio_and_distances_of_larger_sphere():
    result = scores.volume_scores(sphere_mask(12.0), sphere_mask(10.0), 1.0)
    assert result["volume_ratio"] == pytest.approx((12 / 10) ** 3, rel=0.03)
    assert result["truth_volume_ml"] == pytest.approx(4 / 3 * math.pi * 10**3 / 1000, rel=0.03)
    assert result["pred_volume_ml"] == pytest.approx(4 / 3 * math.pi * 12**3 / 1000, rel=0.03)
    assert result["dice"] == pytest.approx(2 * 10**3 / (10**3 + 12**3), abs=0.02)
    assert result["jaccard"] == pytest.approx((10 / 12) ** 3, abs=0.02)
    assert result["mean_surface_distance_mm"] == pytest.approx(2.0, abs=0.3)
    assert result["hausdorff95_mm"] == pytest.approx(2.0, abs=0.5)


def test_label_selection_in_integer_label_volume():
    labels = np.zeros(SHAPE, np.uint8)
    left = sphere_mask(6.0, centre=(19, 12, 27))
    right = sphere_mask(6.0, centre=(19, 34, 27))
    labels[left], labels[right] = 3, 5
    one = scores.volume_scores(left, labels, 1.0, label=3)
    assert one["dice"] == pytest.approx(1.0) and one["mean_surface_distance_mm"] == pytest.approx(0.0)
    other = scores.volume_scores(left, labels, 1.0, label=5)
    assert other["dice"] == 0.0 and other["mean_surface_distance_mm"] > 10
    both = scores.volume_scores(left, labels, 1.0, label=[3, 5])
    assert both["dice"] == pytest.approx(2 / 3) and both["volume_ratio"] == pytest.approx(0.5)
    assert scores.volume_scores(left | right, labels, 1.0)["dice"] == pytest.approx(1.0)  # None: all non-zero


def test_empty_truth_or_prediction_raises_mask_error():
    labels = np.zeros(SHAPE, np.uint8)
    labels[sphere_mask(6.0)] = 2
    with pytest.raises(MaskError, match="label 7"):
        scores.volume_scores(sphere_mask(6.0), labels, 1.0, label=7)
    with pytest.raises(MaskError, match="predicted mask is empty"):
        scores.volume_scores(np.zeros(SHAPE, bool), labels, 1.0)
    far_away = sphere_mesh(5.0, centre=(500.0, 500.0, 500.0))
    with pytest.raises(MaskError, match="predicted mesh is empty"):
        scores.volume_scores(far_away, labels, 1.0)
    with pytest.raises(MaskError, match="shape"):
        scores.volume_scores(np.ones((4, 4, 4), bool), labels, 1.0)


@pytest.mark.parametrize("bad", [float("nan"), 0.0, -1.0, float("inf")])
def test_bad_voxel_spacing_raises_spacing_error(bad):
    mask = sphere_mask(6.0)
    with pytest.raises(SpacingError):
        scores.volume_scores(mask, mask, bad)
    with pytest.raises(SpacingError):
        scores.voxelize_mesh(sphere_mesh(6.0), SHAPE, bad)
    with pytest.raises(SpacingError):
        scores.mask_surface_points(mask, bad)
