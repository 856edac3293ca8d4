"""Rear and front rib-cage borders on the lateral image, and the local contrast aid."""

import json
from pathlib import Path

import numpy as np
import pytest

from XrayRibLungReconLib.errors import GeometryError
from XrayRibLungReconLib.geometry import ImageFrame
from XrayRibLungReconLib.lateral_borders import (
    fit_border,
    lateral_borders,
    local_contrast,
    split_border_points,
    write_lateral_borders_json,
)
from XrayRibLungReconLib.points import read_points_csv

SAMPLE = Path(__file__).resolve().parents[1] / "Resources" / "SampleData"
REAR = {"P1": (20.0, 150.0), "P2": (50.0, 165.0), "P3": (90.0, 172.0), "P4": (130.0, 170.0)}
FRONT = {"A1": (40.0, 40.0), "A2": (100.0, 30.0)}


def test_the_spline_passes_through_every_point_and_is_sampled_per_row():
    curves = lateral_borders({**REAR, **FRONT}, shape=(200, 200))
    rear = curves["rear"]
    assert rear.rows[0] == 20 and rear.rows[-1] == 130
    assert np.all(np.diff(rear.rows) == 1)
    for row, col in REAR.values():
        assert rear.col_at(row) == pytest.approx(col, abs=1e-6)
    assert np.isnan(rear.col_at(5))  # no extrapolation above the first point
    front = curves["front"]
    assert front.col_at(70) == pytest.approx(35.0, abs=1e-6)  # two points: a straight line


def test_a_cubic_through_points_on_a_circle_follows_the_circle():
    angles = np.linspace(-1.2, 1.2, 7)
    points = {f"P{n + 1}": (100 + 80 * np.sin(a), 100 + 80 * np.cos(a)) for n, a in enumerate(angles)}
    curve = fit_border(points, "rear")
    expected = 100 + np.sqrt(80 ** 2 - (curve.rows - 100) ** 2)
    assert np.max(np.abs(curve.cols - expected)) < 1.5  # 2 % of the radius with points 23 degrees apart


def test_the_border_does_not_overshoot_its_points():
    # a steep top (ribs crowding) then a vertical stretch: an interpolating C2 cubic bulges out past col 150
    points = {"P1": (0.0, 100.0), "P2": (10.0, 150.0), "P3": (20.0, 150.0), "P4": (60.0, 150.0), "P5": (100.0, 150.0)}
    curve = fit_border(points, "rear")
    assert curve.cols.max() <= 150.0 + 1e-9 and curve.cols.min() >= 100.0 - 1e-9
    assert np.all(np.diff(curve.cols) >= -1e-9)  # monotone points give a monotone border


def test_one_front_point_gives_a_vertical_front_border():
    curves = lateral_borders({**REAR, "A": (60.0, 35.0)})
    assert np.all(curves["front"].cols == 35.0)
    assert np.array_equal(curves["front"].rows, curves["rear"].rows)


def test_borders_in_mm_follow_the_frame(tmp_path):
    frame = ImageFrame(0.5, (200, 220), (200, 200), lateral_offset_mm=3.0)
    curves = lateral_borders({**REAR, **FRONT})
    ras = curves["rear"].ras(frame)
    np.testing.assert_allclose(ras[:, 1], -(curves["rear"].cols + 0.5) * 0.5)  # A = -(k + .5) s
    np.testing.assert_allclose(ras[:, 2], -(curves["rear"].rows + 0.5) * 0.5 + 3.0)
    write_lateral_borders_json(tmp_path / "lateral_borders.json", curves, frame)
    document = json.loads((tmp_path / "lateral_borders.json").read_text())
    assert document["rear"]["points_px"]["P3"] == [90.0, 172.0]
    assert len(document["front"]["ras_mm"]) == len(document["front"]["rows_px"])


@pytest.mark.parametrize("points, message", [
    ({"P1": (10.0, 100.0), "P2": (30.0, 110.0), **FRONT}, "at least 3"),
    ({**REAR, "P5": (100.0, 160.0), **FRONT}, "P5"),  # rib 5 above rib 4
    ({**REAR}, "front border point"),
    ({**REAR, **FRONT, "X1": (10.0, 10.0)}, "X1"),
    ({**REAR, "A1": (50.0, 190.0), "A2": (100.0, 180.0)}, "behind the rear border"),  # swapped sides
    ({**REAR, "A1": (40.0, 40.0), "A2": (40.0, 30.0)}, "same row"),
])
def test_bad_points_are_named(points, message):
    with pytest.raises(GeometryError, match=message):
        lateral_borders(points)


def test_neighbouring_rear_points_at_one_height_are_merged():
    points = {"P1": (10.0, 100.0), "P2": (30.0, 110.0), "P3": (29.5, 112.0), "P4": (60.0, 120.0), **FRONT}
    rear = lateral_borders(points)["rear"]
    assert rear.col_at(29.75) == pytest.approx(111.0, abs=0.01)
    assert any(set(label.split("+")) == {"P2", "P3"} for label in rear.points_px)


def test_a_point_outside_the_image_is_named():
    with pytest.raises(GeometryError, match="P4"):
        lateral_borders({**REAR, **FRONT}, shape=(120, 200))


def test_split_border_points_sorts_labels():
    rear, front = split_border_points({**REAR, **FRONT, "A": (70.0, 33.0), "A-3": (80.0, 31.0)})
    assert sorted(rear) == ["P1", "P2", "P3", "P4"] and sorted(front) == ["A", "A-3", "A1", "A2"]


def test_sample_pair_truth_points_give_plausible_borders():
    points = read_points_csv(SAMPLE / "truth" / "lateral_points.csv")
    curves = lateral_borders(points, shape=(475, 514))
    rows = np.intersect1d(curves["rear"].rows, curves["front"].rows)
    depth_mm = np.array([curves["rear"].col_at(r) - curves["front"].col_at(r) for r in rows]) * 0.7
    assert 120 < depth_mm.max() < 300  # an adult rib cage is 15-25 cm deep


def test_local_contrast_enhances_a_faint_window_and_clips_at_the_edges():
    rng = np.random.default_rng(0)
    image = 1000 + rng.normal(0, 1, (100, 120))
    image[40:60, 50:70] += 3  # a faint structure
    patch, origin = local_contrast(image, (50, 60), 15)
    assert origin == (35, 45) and patch.shape == (31, 31)
    assert patch.min() >= 0 and patch.max() <= 1 and patch.std() > 0.2
    stretched, _ = local_contrast(image, (50, 60), 15, method="stretch")
    assert stretched[10:20, 10:20].mean() > stretched[:5, :5].mean()  # the structure stands out
    corner, origin = local_contrast(image, (2, 3), 10)
    assert origin == (0, 0) and corner.shape == (13, 14)
    with pytest.raises(GeometryError, match="outside"):
        local_contrast(image, (150, 3), 10)
