"""The chest's size and proportions against the reference's (chest_size.py)."""

import numpy as np
import pytest

from XrayRibLungReconLib.chest_size import REFERENCE_FIELDS_MM, SCALE_LIMITS, ChestScale, chest_scale
from XrayRibLungReconLib.errors import MaskError


def two_fields(height_mm, width_mm, spacing=1.0, shape=(400, 400)):
    """Two rectangular lung fields whose pixels spread like a chest ``height_mm`` x ``width_mm`` (5-95 %)."""
    mask = np.zeros(shape, bool)
    rows, cols = height_mm / 0.9 / spacing, width_mm / 0.9 / spacing  # a uniform spread: 90 % of the extent
    top, left = 20, int((shape[1] - cols) / 2)
    mask[top:top + int(round(rows)), left:left + int(round(0.45 * cols))] = True
    mask[top:top + int(round(rows)), left + int(round(0.55 * cols)):left + int(round(cols))] = True
    return mask


def test_the_reference_size_is_left_as_it_is():
    scale = chest_scale(two_fields(*REFERENCE_FIELDS_MM), 1.0)
    assert scale.height == pytest.approx(1.0, abs=0.02) and scale.width == pytest.approx(1.0, abs=0.02)
    assert scale.size == 1.0 and scale.stretch == 1.0
    pixels = np.random.default_rng(0).random((50, 60)).astype(np.float32)
    assert scale.image(pixels) is pixels and scale.spacing_mm(0.7) == 0.7
    assert chest_scale(None, 1.0) == ChestScale()


def test_a_small_tall_chest_is_measured_in_mm_whatever_the_spacing():
    for spacing in (0.5, 1.0, 1.4):
        scale = chest_scale(two_fields(0.8 * 1.1 * REFERENCE_FIELDS_MM[0], 0.8 * REFERENCE_FIELDS_MM[1], spacing),
                            spacing)
        assert scale.height == pytest.approx(0.88, abs=0.02) and scale.width == pytest.approx(0.8, abs=0.02)
        assert scale.stretch == pytest.approx(1.1, abs=0.03)
        assert scale.spacing_mm(spacing) == pytest.approx(spacing / scale.height)


def test_points_and_masks_go_to_the_normalised_image_and_back():
    scale = ChestScale(height=1.2, width=1.0)  # a chest taller than the reference's: its columns are stretched
    image = np.zeros((40, 50), np.float32)
    image[10:30, 20:30] = 1.0
    stretched = scale.image(image)
    assert stretched.shape == (40, 60)
    points = {"L3": (15.0, 24.5)}
    moved = scale.points(points)
    assert moved["L3"] == pytest.approx((15.0, 29.5)) and stretched[15, 29] == pytest.approx(1.0)
    assert scale.points_back(moved)["L3"] == pytest.approx(points["L3"])
    back = scale.mask_back(stretched >= 0.5, image.shape)
    assert back.shape == image.shape and np.array_equal(back, image >= 0.5)


def test_limits_and_an_empty_mask():
    assert chest_scale(two_fields(40.0, 30.0), 1.0).height == SCALE_LIMITS[0]
    with pytest.raises(MaskError, match="empty"):
        chest_scale(np.zeros((50, 50), bool), 1.0)
