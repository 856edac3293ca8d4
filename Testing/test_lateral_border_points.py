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


def tangential_rib_cage(spacing=1.0, noise=0.0):
    """A lateral image whose rear ribs are seen tangentially, as on a radiograph: inside the cage's
    outer border (column ``edge`` per row) the path through a bone shell of 8 mm grows like a square
    root, so the brightest column lies a rib's thickness inside the border (not at it)."""
    shape = (int(240 / spacing), int(260 / spacing))
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]].astype(float) * spacing
    centre_row, centre_col = 120.0, 120.0
    body = np.clip(1 - ((rows - centre_row) / 115) ** 2 - ((cols - centre_col) / 125) ** 2, 0, None)
    edge = centre_col + 95 * np.sqrt(np.clip(1 - ((rows[:, 0] - centre_row) / 100) ** 2, 0, None))  # mm
    radius, thick = 120.0, 8.0

    def shell(depth):  # bone path (mm) at ``depth`` mm inside a border, faded out over 4 rib thicknesses
        path = 2 * np.sqrt(np.clip(2 * radius * depth - depth ** 2, 0, None)) - 2 * np.sqrt(
            np.clip(2 * (radius - thick) * (depth - thick) - (depth - thick) ** 2, 0, None))
        return np.where(depth < 4 * thick, path, 0.0) * np.clip(1 - depth / (4 * thick), 0, 1)

    front = 2 * centre_col - edge  # the front border mirrors the rear one
    image = 0.6 * np.sqrt(body) + 0.004 * (shell(edge[:, None] - cols) + shell(cols - front[:, None]))
    image = image + np.random.default_rng(1).normal(0, noise, shape)
    return image.astype(np.float32), edge / spacing


@pytest.mark.parametrize("spacing, noise", [(1.0, 0.0), (1.4, 0.01)])
def test_the_rear_border_is_the_onset_of_bone_not_its_brightest_column(spacing, noise):
    from XrayRibLungReconLib.lateral_border_points import first_peak_borders, onset_rear_border

    image, edge = tangential_rib_cage(spacing, noise)
    found = onset_rear_border(image, spacing)
    middle = np.arange(int(60 / spacing), int(180 / spacing))  # rows where the border is steep
    error_mm = np.abs(found[middle] - edge[middle]) * spacing
    assert np.isfinite(error_mm).mean() > 0.9
    assert np.nanmedian(error_mm) <= 2.0
    old = np.abs(first_peak_borders(image, spacing)[1][middle] - edge[middle]) * spacing
    assert np.nanmedian(old) > np.nanmedian(error_mm) + 1.0  # the brightest column + half a rib misses it


def test_onset_rear_border_bad_input():
    from XrayRibLungReconLib.lateral_border_points import onset_rear_border

    with pytest.raises(InputImageError, match="blank"):
        onset_rear_border(np.ones((50, 60), np.float32), 1.0)
    speck = np.zeros((50, 60), np.float32)
    speck[20:24, 30:34] = 1.0  # no body wide enough for a chest: no border anywhere
    assert np.isnan(onset_rear_border(speck, 1.0)).all()
    with pytest.raises(ValueError, match="spacing"):
        onset_rear_border(speck, 0.0)


def test_near_the_apex_the_rear_border_is_the_inner_detector():
    from XrayRibLungReconLib.lateral_border_points import APEX_CAP_LEVELS, LEVEL_MM, rear_border

    spacing, apex = 1.0, 20.0
    onset = np.full(200, 150.0)
    peak = np.full(200, 140.0)
    onset[30], peak[31], onset[32] = 170.0, np.nan, np.nan  # the shoulder girdle behind the ribs; gaps
    onset[33] = peak[33] = np.nan
    rear = rear_border(onset, peak, apex, spacing)
    cap_end = int(apex + APEX_CAP_LEVELS * LEVEL_MM / spacing)
    assert rear[30] == 140.0 and rear[31] == 150.0 and rear[32] == 140.0  # the inner one, or the one found
    assert np.isnan(rear[33])
    assert np.all(rear[cap_end + 1:] == 150.0)  # below the cap: the onset of bone
    onset[150] = np.nan
    assert rear_border(onset, peak, apex, spacing)[150] == 140.0  # no onset found: the bright peak


def test_proposed_rear_points_on_tangential_ribs_lie_on_the_outer_border():
    image, edge = tangential_rib_cage(1.0)
    points = propose_lateral_points(image, 1.0)
    rear = {k: v for k, v in points.items() if k.startswith("P")}
    assert len(rear) >= 4
    errors = [abs(col - edge[int(round(row))]) for row, col in rear.values() if 60 <= row <= 180]
    assert errors and np.median(errors) <= 2.0  # the brightest column + half a rib: 2.9 px inside


def test_a_small_chest_has_its_rear_points_on_its_own_border():
    """The sample lateral shrunk to 0.65 of its size (a child): the lengths of the proposal are the reference
    chest's, and the rear points (at the true points' rows) missed the true ones by 3.7 mm on average (7.8 at
    most); with ``chest_size`` 0.65 by 0.8 mm (2.4)."""
    import csv
    from pathlib import Path

    from scipy import ndimage

    from XrayRibLungReconLib.radiograph import load_radiograph

    sample, zoom = Path(__file__).resolve().parents[1] / "Resources" / "SampleData", 0.65
    lateral = load_radiograph(sample / "XrayRibLungRecon-Lateral.nrrd", "lateral")
    image = ndimage.zoom(lateral.pixels, zoom, order=1)
    true = {row["label"]: ((float(row["row"]) + 0.5) * zoom - 0.5, (float(row["col"]) + 0.5) * zoom - 0.5)
            for row in csv.DictReader(open(sample / "truth" / "lateral_points.csv"))}
    rows = {int(label[1:]): point[0] for label, point in true.items() if label[0] == "P"}

    def rear_error_mm(size):
        points = propose_lateral_points(image, lateral.spacing_mm[0], rows, chest_size=size)
        return np.mean([abs(points[k][1] - true[k][1]) for k in points if k[0] == "P"]) * lateral.spacing_mm[0]

    assert rear_error_mm(zoom) < 1.5 < rear_error_mm(1.0)
    with pytest.raises(GeometryError, match="chest_size"):
        propose_lateral_points(image, lateral.spacing_mm[0], rows, chest_size=0.0)
