"""Automatic lateral border points on a synthetic lateral image (2 mm pixels)."""

import numpy as np
import pytest

from XrayRibLungReconLib.errors import GeometryError, InputImageError
from XrayRibLungReconLib.lateral_border_points import lateral_lung_field, propose_lateral_points
from XrayRibLungReconLib.lateral_borders import lateral_borders

SPACING = 2.0
SHAPE = (160, 150)
LUNG = dict(row=75.0, col=75.0, half_rows=55.0, half_cols=40.0)
CAGE_MM = 8.0  # the synthetic rib cage: a bright band this thick around the lung


def synthetic_lateral(noise=0.01):
    rows, cols = np.mgrid[0:SHAPE[0], 0:SHAPE[1]].astype(float)

    def ellipse(grow_px):
        return (((rows - LUNG["row"]) / (LUNG["half_rows"] + grow_px)) ** 2
                + ((cols - LUNG["col"]) / (LUNG["half_cols"] + grow_px)) ** 2) <= 1

    body = ellipse(CAGE_MM / SPACING + 12)
    cage = ellipse(CAGE_MM / SPACING)
    lung = ellipse(0)
    image = np.where(body, 0.45, 0.0) + 0.3 * (cage & ~lung) - 0.2 * lung
    image = image + np.random.default_rng(0).normal(0, noise, SHAPE)
    return image.astype(np.float32), lung


def outer_cage_col(row, rear):
    half = LUNG["half_cols"] + CAGE_MM / SPACING
    dy = (row - LUNG["row"]) / (LUNG["half_rows"] + CAGE_MM / SPACING)
    return LUNG["col"] + (1 if rear else -1) * half * np.sqrt(max(0.0, 1 - dy ** 2))


def test_lung_field():
    image, lung = synthetic_lateral()
    found = lateral_lung_field(image, SPACING)
    assert found.shape == SHAPE
    assert 2 * (found & lung).sum() / (found.sum() + lung.sum()) > 0.9


def test_points_lie_on_the_cage_border():
    image, _ = synthetic_lateral()
    points = propose_lateral_points(image, SPACING)
    rear = {k: v for k, v in points.items() if k.startswith("P")}
    front = {k: v for k, v in points.items() if k.startswith("A")}
    assert len(rear) >= 3 and front
    for label, (row, col) in points.items():
        if abs(row - LUNG["row"]) < 0.75 * LUNG["half_rows"]:  # where the border is steep (rows are scanned)
            assert abs(col - outer_cage_col(row, label.startswith("P"))) * SPACING <= 4.0, label
    curves = lateral_borders(points, SHAPE)  # usable as they are
    assert curves["rear"].rows.size > 0


def test_rows_from_the_pa_ribs():
    image, _ = synthetic_lateral()
    points = propose_lateral_points(image, SPACING, {"rib_left_4": 50.0, 5: 62.0, "P6": 75.0, 7: 74.0})
    rear = sorted(k for k in points if k.startswith("P"))
    assert rear == ["P4", "P5", "P6"]  # P7 is not below P6: left out
    assert points["P5"][0] == 62.0


def test_bad_input():
    with pytest.raises(InputImageError):
        propose_lateral_points(np.zeros((4, 5, 6)), 1.0)
    with pytest.raises(InputImageError):
        propose_lateral_points(np.ones((60, 60)), 1.0)
    image, _ = synthetic_lateral()
    with pytest.raises(GeometryError, match="pa_rib_rows key"):
        propose_lateral_points(image, SPACING, {"rib_x": 50.0})
    with pytest.raises(GeometryError, match="rear border point"):
        propose_lateral_points(image, SPACING, {3: 50.0})
    with pytest.raises(ValueError):
        propose_lateral_points(image, -1.0)
