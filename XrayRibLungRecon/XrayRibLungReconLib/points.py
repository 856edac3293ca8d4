"""Labelled points on the radiographs: Slicer markups JSON (``.mrk.json``) and CSV.

Points are kept as ``{label: (row, col)}`` in pixels of the image they belong to
(PA rib seeds ``L<n>``/``R<n>``, lateral border points ``P<n>``/``A<n>``). Markups
files store 3D positions (LPS or RAS, as their ``coordinateSystem`` says); the image
frame turns pixels into RAS on the image's plane and back. CSV files have the header
``row,col,label``.
"""

from __future__ import annotations

import csv
import json
import math

import numpy as np

from .errors import GeometryError
from .geometry import ImageFrame
from .radiograph import LATERAL, PA, normalize_view

MARKUPS_SCHEMA = (
    "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/"
    "markups-schema-v1.0.3.json#"
)
PLANE_TOLERANCE_MM = 1.0  # how far a markup may lie off its image's plane


def pixels_to_ras(points_px: dict, frame: ImageFrame, view: str) -> dict:
    """``{label: (row, col)}`` -> ``{label: RAS (3,)}`` on the view's plane."""
    to_ras = frame.pa_pixel_to_ras if normalize_view(view) == PA else frame.lateral_pixel_to_ras
    return {label: to_ras(row, col) for label, (row, col) in points_px.items()}


def ras_to_pixels(points_ras: dict, frame: ImageFrame, view: str, source: str = "points") -> dict:
    """``{label: RAS}`` -> ``{label: (row, col)}``; raise if a point is off the view's plane."""
    view = normalize_view(view)
    result = {}
    for label, ras in points_ras.items():
        ras = np.asarray(ras, float)
        if view == PA:
            off = ras[1] - frame.pa_plane_a_mm
            row, col = frame.ras_to_pa_pixel(ras)
        else:
            off = ras[0] - frame.lateral_plane_r_mm
            row, col = frame.ras_to_lateral_pixel(ras)
        if abs(off) > PLANE_TOLERANCE_MM:
            other = LATERAL if view == PA else PA
            raise GeometryError(
                f"{source}: point {label} lies {off:+.1f} mm off the {view} image's plane "
                f"(is it on the {other} image?)"
            )
        result[label] = (float(row), float(col))
    return result


def write_markups_json(path, points_ras: dict, name: str = "Points", coordinate_system: str = "LPS") -> None:
    """Write ``{label: RAS}`` as a Slicer fiducial markups file (LPS by default, as Slicer does)."""
    sign = np.array([-1.0, -1.0, 1.0]) if coordinate_system == "LPS" else np.ones(3)
    control_points = []
    for index, (label, ras) in enumerate(points_ras.items(), start=1):
        position = (np.asarray(ras, float).ravel() * sign).tolist()
        control_points.append({
            "id": str(index), "label": label, "description": "", "associatedNodeID": "",
            "position": position, "orientation": [-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0],
            "selected": True, "locked": False, "visibility": True, "positionStatus": "defined",
        })
    document = {
        "@schema": MARKUPS_SCHEMA,
        "markups": [{
            "type": "Fiducial", "name": name, "coordinateSystem": coordinate_system, "coordinateUnits": "mm",
            "locked": False, "fixedNumberOfControlPoints": False, "labelFormat": "%N-%d",
            "lastUsedControlPointNumber": len(control_points), "controlPoints": control_points,
            "measurements": [],
        }],
    }
    with open(path, "w") as handle:
        json.dump(document, handle, indent=2)


def read_markups_json(path) -> dict:
    """Read every control point of every markup in a ``.mrk.json`` file: ``{label: RAS}``."""
    try:
        with open(path) as handle:
            document = json.load(handle)
        markups = document["markups"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise GeometryError(f"cannot read markups file {path}: {exc}") from exc
    points = {}
    for markup in markups:
        system = str(markup.get("coordinateSystem", "LPS")).upper()
        if system not in ("LPS", "RAS"):
            raise GeometryError(f"{path}: unknown coordinateSystem {system!r}")
        sign = np.array([-1.0, -1.0, 1.0]) if system == "LPS" else np.ones(3)
        for number, point in enumerate(markup.get("controlPoints", []), start=1):
            label = str(point.get("label") or f"{markup.get('name', 'F')}-{number}")
            try:
                position = np.asarray(point.get("position", []), float)
            except (TypeError, ValueError) as exc:
                raise GeometryError(f"{path}: point {label} has no valid position") from exc
            if position.shape != (3,) or not np.all(np.isfinite(position)):
                raise GeometryError(f"{path}: point {label} has no valid position")
            if label in points:
                raise GeometryError(f"{path}: label {label} appears twice")
            points[label] = position * sign
    return points


def write_points_csv(path, points_px: dict) -> None:
    """Write ``{label: (row, col)}`` as CSV with the header ``row,col,label``."""
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["row", "col", "label"])
        for label, (row, col) in points_px.items():
            writer.writerow([f"{row:.2f}", f"{col:.2f}", label])


def read_points_csv(path) -> dict:
    """Read a ``row,col,label`` CSV into ``{label: (row, col)}`` (pixels)."""
    points = {}
    try:
        with open(path, newline="") as handle:
            reader = csv.DictReader(handle)
            if not reader.fieldnames or not {"row", "col", "label"} <= {f.strip() for f in reader.fieldnames}:
                raise GeometryError(f"{path}: CSV points need the header row,col,label")
            for line, record in enumerate(reader, start=2):
                if None in record or any(value is None for value in record.values()):
                    raise GeometryError(f"{path} line {line}: expected 3 values (row,col,label)")
                record = {k.strip(): v for k, v in record.items()}
                label = record["label"].strip()
                try:
                    row, col = float(record["row"]), float(record["col"])
                except (TypeError, ValueError) as exc:
                    raise GeometryError(f"{path} line {line}: point {label} has no numeric row/col") from exc
                if not (math.isfinite(row) and math.isfinite(col)):
                    raise GeometryError(f"{path} line {line}: point {label} is not finite")
                if label in points:
                    raise GeometryError(f"{path}: label {label} appears twice")
                points[label] = (row, col)
    except OSError as exc:
        raise GeometryError(f"cannot read points file {path}: {exc}") from exc
    return points


def read_points(path, frame: ImageFrame, view: str, shape=None) -> dict:
    """Read points for one image (``.mrk.json`` or ``.csv``) as ``{label: (row, col)}`` pixels.

    Markups must lie on the view's plane; with ``shape`` (rows, cols) every point must
    lie inside the image. Errors name the offending point.
    """
    path = str(path)
    if path.lower().endswith(".json"):
        points = ras_to_pixels(read_markups_json(path), frame, view, source=path)
    else:
        points = read_points_csv(path)
    if shape is not None:
        for label, (row, col) in points.items():
            if not (-0.5 <= row <= shape[0] - 0.5 and -0.5 <= col <= shape[1] - 0.5):
                raise GeometryError(
                    f"{path}: point {label} at row {row:.1f}, col {col:.1f} is outside the "
                    f"{normalize_view(view)} image ({shape[0]} x {shape[1]} px)"
                )
    return points
