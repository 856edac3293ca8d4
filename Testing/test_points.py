"""Known-answer tests of XrayRibLungReconLib.points: markups JSON and CSV points on the radiographs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from XrayRibLungReconLib.errors import GeometryError
from XrayRibLungReconLib.geometry import ImageFrame
from XrayRibLungReconLib.points import (
    pixels_to_ras,
    ras_to_pixels,
    read_markups_json,
    read_points,
    read_points_csv,
    write_markups_json,
    write_points_csv,
)

# PA 120 x 100 px, lateral 130 x 90 px at 0.8 mm: PA plane at A = -36 mm, lateral plane at R = -40 mm
FRAME = ImageFrame(spacing_mm=0.8, pa_shape=(120, 100), lateral_shape=(130, 90), lateral_offset_mm=4.0)
RAS_POINTS = {"P1": np.array([-12.5, -30.25, -8.0]), "A1": np.array([3.0, 4.5, -100.0]), "L3": np.array([0, 0, 0.0])}
# lateral columns far from 45 (the column of the PA plane), so none of them is on the PA plane
LATERAL_PX = {"P1": (10.0, 80.0), "P2": (25.5, 70.25), "A1": (30.0, 5.0), "A": (60.0, 12.0)}
PA_PX = {"L5": (50.0, 70.0), "R5": (52.0, 20.5)}


# --- markups JSON ------------------------------------------------------------------------

def test_markups_round_trip_and_lps_on_disk(tmp_path):
    path = tmp_path / "points.mrk.json"
    write_markups_json(path, RAS_POINTS, name="Borders")
    document = json.loads(path.read_text())
    markup = document["markups"][0]
    assert markup["coordinateSystem"] == "LPS"
    assert markup["name"] == "Borders" and markup["type"] == "Fiducial"
    assert [p["label"] for p in markup["controlPoints"]] == ["P1", "A1", "L3"]
    np.testing.assert_allclose(markup["controlPoints"][0]["position"], [12.5, 30.25, -8.0])  # (-R, -A, S)
    np.testing.assert_allclose(markup["controlPoints"][1]["position"], [-3.0, -4.5, -100.0])
    points = read_markups_json(path)
    assert list(points) == ["P1", "A1", "L3"]
    for label, ras in RAS_POINTS.items():
        np.testing.assert_allclose(points[label], ras)


def test_markups_written_in_ras(tmp_path):
    path = tmp_path / "ras.mrk.json"
    write_markups_json(path, RAS_POINTS, coordinate_system="RAS")
    markup = json.loads(path.read_text())["markups"][0]
    assert markup["coordinateSystem"] == "RAS"
    np.testing.assert_allclose(markup["controlPoints"][0]["position"], [-12.5, -30.25, -8.0])
    np.testing.assert_allclose(read_markups_json(path)["P1"], [-12.5, -30.25, -8.0])


def markup(name, system, points):
    return {"type": "Fiducial", "name": name, "coordinateSystem": system,
            "controlPoints": [{"label": label, "position": list(position)} for label, position in points]}


def test_reading_a_ras_file_written_by_hand(tmp_path):
    path = tmp_path / "hand.mrk.json"
    path.write_text(json.dumps({"markups": [markup("F", "RAS", [("L1", (1.0, 2.0, 3.0))])]}))
    np.testing.assert_allclose(read_markups_json(path)["L1"], [1.0, 2.0, 3.0])


def test_several_markups_in_one_file(tmp_path):
    path = tmp_path / "many.mrk.json"
    document = {"markups": [
        markup("Left", "LPS", [("L1", (1.0, 2.0, 3.0)), ("L2", (4.0, 5.0, 6.0))]),
        markup("Right", "RAS", [("R1", (7.0, 8.0, 9.0))]),
        {"type": "Fiducial", "name": "Unnamed", "controlPoints": [{"label": "", "position": [1, 1, 1]}]},
    ]}
    path.write_text(json.dumps(document))
    points = read_markups_json(path)
    assert set(points) == {"L1", "L2", "R1", "Unnamed-1"}
    np.testing.assert_allclose(points["L1"], [-1.0, -2.0, 3.0])  # LPS -> RAS
    np.testing.assert_allclose(points["L2"], [-4.0, -5.0, 6.0])
    np.testing.assert_allclose(points["R1"], [7.0, 8.0, 9.0])  # RAS as is
    np.testing.assert_allclose(points["Unnamed-1"], [-1.0, -1.0, 1.0])  # no coordinateSystem: LPS


def test_duplicate_labels(tmp_path):
    path = tmp_path / "dup.mrk.json"
    path.write_text(json.dumps({"markups": [markup("A", "LPS", [("P4", (1, 2, 3))]),
                                            markup("B", "LPS", [("P4", (4, 5, 6))])]}))
    with pytest.raises(GeometryError) as info:
        read_markups_json(path)
    assert "P4" in str(info.value) and "twice" in str(info.value)


@pytest.mark.parametrize("text", ["{not json", "[]", '{"no_markups": 1}', ""])
def test_corrupt_markups_file(tmp_path, text):
    path = tmp_path / "bad.mrk.json"
    path.write_text(text)
    with pytest.raises(GeometryError, match="cannot read markups file"):
        read_markups_json(path)


def test_missing_markups_file(tmp_path):
    with pytest.raises(GeometryError, match="cannot read markups file"):
        read_markups_json(tmp_path / "absent.mrk.json")


def test_markup_without_valid_position(tmp_path):
    path = tmp_path / "nopos.mrk.json"
    path.write_text(json.dumps({"markups": [markup("A", "LPS", [("P2", (1.0, 2.0))])]}))
    with pytest.raises(GeometryError, match="P2"):
        read_markups_json(path)


def test_markup_with_non_numeric_position(tmp_path):
    path = tmp_path / "text.mrk.json"
    path.write_text(json.dumps({"markups": [markup("A", "LPS", [("P2", ("one", 2.0, 3.0))])]}))
    with pytest.raises(GeometryError, match="P2"):
        read_markups_json(path)


def test_unknown_coordinate_system(tmp_path):
    path = tmp_path / "ijk.mrk.json"
    path.write_text(json.dumps({"markups": [markup("A", "IJK", [("P2", (1.0, 2.0, 3.0))])]}))
    with pytest.raises(GeometryError, match="IJK"):
        read_markups_json(path)


# --- CSV ------------------------------------------------------------------------------------------

def test_csv_round_trip(tmp_path):
    path = tmp_path / "points.csv"
    write_points_csv(path, LATERAL_PX)
    assert path.read_text().splitlines()[0] == "row,col,label"
    assert read_points_csv(path) == LATERAL_PX


def test_csv_with_spaces_and_other_column_order(tmp_path):
    path = tmp_path / "points.csv"
    path.write_text("label, row, col\nP3, 12.5, 40\n A2 ,7,8.25\n")
    assert read_points_csv(path) == {"P3": (12.5, 40.0), "A2": (7.0, 8.25)}


def test_csv_missing_header(tmp_path):
    path = tmp_path / "points.csv"
    path.write_text("10,20,P1\n11,21,P2\n")
    with pytest.raises(GeometryError, match="row,col,label"):
        read_points_csv(path)


def test_csv_empty_file(tmp_path):
    path = tmp_path / "points.csv"
    path.write_text("")
    with pytest.raises(GeometryError, match="row,col,label"):
        read_points_csv(path)


def test_csv_non_numeric_row_names_the_label(tmp_path):
    path = tmp_path / "points.csv"
    path.write_text("row,col,label\n10,20,P1\nten,21,P7\n")
    with pytest.raises(GeometryError) as info:
        read_points_csv(path)
    assert "P7" in str(info.value) and "line 3" in str(info.value)


def test_csv_not_finite(tmp_path):
    path = tmp_path / "points.csv"
    path.write_text("row,col,label\nnan,20,P1\n")
    with pytest.raises(GeometryError, match="P1"):
        read_points_csv(path)


def test_csv_duplicate_labels(tmp_path):
    path = tmp_path / "points.csv"
    path.write_text("row,col,label\n1,2,A\n3,4,A\n")
    with pytest.raises(GeometryError, match="twice"):
        read_points_csv(path)


def test_csv_missing_file(tmp_path):
    with pytest.raises(GeometryError, match="cannot read points file"):
        read_points_csv(tmp_path / "absent.csv")


def test_csv_row_without_label(tmp_path):
    path = tmp_path / "points.csv"
    path.write_text("row,col,label\n10,20\n")
    with pytest.raises(GeometryError, match="line 2"):
        read_points_csv(path)


def test_csv_row_with_extra_value(tmp_path):
    path = tmp_path / "points.csv"
    path.write_text("row,col,label\n10,20,P1,oops\n")
    try:
        points = read_points_csv(path)
    except GeometryError as exc:  # refusing the row is fine, if the message names the line
        assert "line 2" in str(exc)
    else:  # ignoring the extra value is fine too
        assert points == {"P1": (10.0, 20.0)}


# --- points on the image frame -----------------------------------------------------------------------

def test_pixels_to_ras_on_the_planes():
    lateral = pixels_to_ras(LATERAL_PX, FRAME, "lateral")
    np.testing.assert_allclose(lateral["P1"], [-40.0, -(80 + 0.5) * 0.8, -(10 + 0.5) * 0.8 + 4.0])
    pa = pixels_to_ras(PA_PX, FRAME, "PA")
    np.testing.assert_allclose(pa["R5"], [-(20.5 + 0.5) * 0.8, -36.0, -(52 + 0.5) * 0.8])


def test_lateral_markups_read_back_as_the_same_pixels(tmp_path):
    path = tmp_path / "lateral_points.mrk.json"
    write_markups_json(path, pixels_to_ras(LATERAL_PX, FRAME, "lateral"))
    points = read_points(path, FRAME, "lateral", shape=FRAME.lateral_shape)
    assert list(points) == list(LATERAL_PX)
    for label, (row, col) in LATERAL_PX.items():
        assert points[label] == pytest.approx((row, col), abs=1e-9)


def test_pa_markups_read_back_as_the_same_pixels(tmp_path):
    path = tmp_path / "seeds.mrk.json"
    write_markups_json(path, pixels_to_ras(PA_PX, FRAME, "PA"), coordinate_system="RAS")
    points = read_points(path, FRAME, "pa", shape=FRAME.pa_shape)
    for label, (row, col) in PA_PX.items():
        assert points[label] == pytest.approx((row, col), abs=1e-9)


def test_lateral_markups_read_as_pa_are_off_the_plane(tmp_path):
    path = tmp_path / "lateral_points.mrk.json"
    write_markups_json(path, pixels_to_ras(LATERAL_PX, FRAME, "lateral"))
    with pytest.raises(GeometryError) as info:
        read_points(path, FRAME, "PA")
    message = str(info.value)
    assert "P1" in message  # the first point named
    assert "off the PA image's plane" in message and "lateral" in message
    assert "+0.0 mm" not in message


def test_pa_markups_read_as_lateral_are_off_the_plane(tmp_path):
    path = tmp_path / "seeds.mrk.json"
    write_markups_json(path, pixels_to_ras(PA_PX, FRAME, "PA"))
    with pytest.raises(GeometryError) as info:
        read_points(path, FRAME, "lateral")
    assert "L5" in str(info.value) and "off the lateral image's plane" in str(info.value)


def test_point_within_the_plane_tolerance_is_accepted():
    ras = {"P1": FRAME.lateral_pixel_to_ras(10, 20) + np.array([0.9, 0, 0])}
    assert ras_to_pixels(ras, FRAME, "lateral")["P1"] == pytest.approx((10.0, 20.0))
    ras = {"P1": FRAME.lateral_pixel_to_ras(10, 20) + np.array([1.1, 0, 0])}
    with pytest.raises(GeometryError, match="P1"):
        ras_to_pixels(ras, FRAME, "lateral")


def test_markup_point_outside_the_image(tmp_path):
    path = tmp_path / "out.mrk.json"
    outside = dict(LATERAL_PX, P9=(200.0, 10.0))  # row 200 of a 130-row lateral
    write_markups_json(path, pixels_to_ras(outside, FRAME, "lateral"))
    assert read_points(path, FRAME, "lateral")["P9"] == pytest.approx((200.0, 10.0))  # no shape: no check
    with pytest.raises(GeometryError) as info:
        read_points(path, FRAME, "lateral", shape=FRAME.lateral_shape)
    assert "P9" in str(info.value) and "outside" in str(info.value) and "130 x 90" in str(info.value)


@pytest.mark.parametrize("row, col, inside", [(-0.5, 0, True), (-0.6, 0, False), (119.5, 99.5, True),
                                              (10, 99.6, False), (10, -1, False)])
def test_csv_point_inside_or_outside_the_pa_image(tmp_path, row, col, inside):
    path = tmp_path / "seeds.csv"
    write_points_csv(path, {"L2": (row, col)})
    if inside:
        assert read_points(path, FRAME, "PA", shape=FRAME.pa_shape) == {"L2": (row, col)}
    else:
        with pytest.raises(GeometryError, match="L2"):
            read_points(path, FRAME, "PA", shape=FRAME.pa_shape)
