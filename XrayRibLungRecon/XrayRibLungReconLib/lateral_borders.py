"""The rib cage's rear and front borders in the lateral image (method.md section 2).

The user marks one point per rib on the rear (posterior) border, labelled ``P<n>``
for rib ``n``, and one or more points on the front (anterior) border, ``A<n>`` or
``A``. A spline through each set (a shape-preserving cubic, see ``fit_border``) gives the
border's column at every image row between its first and last point. ``local_contrast`` is
the aid the Slicer widget shows around the cursor while the user clicks (faint ribs made visible).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass

import numpy as np

from .errors import GeometryError
from .geometry import ImageFrame

MIN_REAR_POINTS = 3
ORDER_TOLERANCE_PX = 2.0  # neighbouring ribs' rear points may tie or swap by this much (a rotated chest)
MERGE_PX = (1.0, 5.0)  # points closer than this in (row, col) are one point (their mean)
REAR_LABEL = re.compile(r"^P(\d+)$")
FRONT_LABEL = re.compile(r"^A(\d*)(?:[-_.]\d+)?$")


@dataclass
class BorderCurve:
    """A border of the rib cage on the lateral image: its column (px) at each row (px)."""

    name: str  # "rear" or "front"
    rows: np.ndarray  # every image row from the first to the last point
    cols: np.ndarray  # the border's (fractional) column at each of those rows
    points_px: dict  # the points it passes through, {label: (row, col)}

    def col_at(self, row: float) -> float:
        """The border's column at ``row`` (linear between sampled rows); NaN outside its rows."""
        return float(np.interp(row, self.rows, self.cols, left=np.nan, right=np.nan))

    def ras(self, frame: ImageFrame) -> np.ndarray:
        """The sampled border as RAS points (mm, N x 3) on the lateral image's plane."""
        return frame.lateral_pixel_to_ras(self.rows, self.cols)


def split_border_points(points_px: dict) -> tuple[dict, dict]:
    """Separate rear (``P<n>``) and front (``A<n>``/``A``) points; other labels are an error."""
    rear, front = {}, {}
    for label, point in points_px.items():
        if REAR_LABEL.match(label):
            rear[label] = point
        elif FRONT_LABEL.match(label):
            front[label] = point
        else:
            raise GeometryError(
                f"lateral point {label!r}: labels must be P<n> (rear border, rib n) or A / A<n> (front border)"
            )
    return rear, front


def _check_rear_order(rear: dict) -> None:
    """Rear points of ribs 1, 2, 3... must descend the image (rows increase with the rib number)."""
    ordered = sorted(rear.items(), key=lambda item: int(REAR_LABEL.match(item[0]).group(1)))
    for (label_a, (row_a, _)), (label_b, (row_b, _)) in zip(ordered, ordered[1:]):
        if row_b < row_a - ORDER_TOLERANCE_PX:
            raise GeometryError(
                f"lateral point {label_b} (row {row_b:.1f}) is not below {label_a} (row {row_a:.1f}): "
                "rear border points must descend with the rib number"
            )


def fit_border(points_px: dict, name: str) -> BorderCurve:
    """The border's column against row through the points, sampled at every image row between the
    first and the last point (one point: that row; no extrapolation beyond the end points).

    The curve is a shape-preserving cubic spline (PCHIP: piecewise cubic Hermite, C1, i.e. a cubic
    B-spline with double knots; two points: a line). Unlike the interpolating C2 cubic it does not
    overshoot between unevenly spaced clicks (ribs 1-3 crowd at the top of the rear border), so the
    border never runs beyond its outermost points; over the benchmark sweep it is 0-0.2 mm closer
    to the true outline than the C2 cubic, and a smoothing spline is worse for clicked points."""
    from scipy.interpolate import PchipInterpolator

    if not points_px:
        raise GeometryError(f"no points on the {name} border")
    ordered = _merged(sorted(points_px.items(), key=lambda item: item[1][0]))
    rows = np.array([p[0] for _, p in ordered], float)
    cols = np.array([p[1] for _, p in ordered], float)
    sampled_rows = np.arange(int(np.ceil(rows[0])), int(np.floor(rows[-1])) + 1, dtype=float)
    if len(rows) == 1:
        return BorderCurve(name, rows.copy(), cols.copy(), dict(ordered))
    if len(rows) == 2:
        return BorderCurve(name, sampled_rows, np.interp(sampled_rows, rows, cols), dict(ordered))
    return BorderCurve(name, sampled_rows, PchipInterpolator(rows, cols)(sampled_rows), dict(ordered))


def _merged(ordered: list) -> list:
    """Row-sorted ``(label, (row, col))`` with points closer than ``MERGE_PX`` merged into their mean;
    two points on one row far apart in column are an error (a border has one column per row)."""
    merged = [ordered[0]]
    for label, (row, col) in ordered[1:]:
        last_label, (last_row, last_col) = merged[-1]
        if row - last_row >= MERGE_PX[0]:
            merged.append((label, (row, col)))
        elif abs(col - last_col) <= MERGE_PX[1]:
            merged[-1] = (f"{last_label}+{label}", ((row + last_row) / 2.0, (col + last_col) / 2.0))
        else:
            raise GeometryError(f"lateral points {last_label} and {label} are on the same row but "
                                f"{abs(col - last_col):.0f} px apart: a border is one column per row")
    return merged


def lateral_borders(points_px: dict, shape=None) -> dict[str, BorderCurve]:
    """Rear and front border curves from labelled lateral points ``{label: (row, col)}``.

    Raises ``GeometryError`` naming the point for: fewer than three rear points, rear
    points out of order, a point outside the image (``shape`` = rows, cols), no front point.
    """
    rear, front = split_border_points(points_px)
    if len(rear) < MIN_REAR_POINTS:
        raise GeometryError(
            f"{len(rear)} rear border point(s) ({', '.join(sorted(rear)) or 'none'}): mark at least "
            f"{MIN_REAR_POINTS}, one per rib (P1, P2, ...) on the rib cage's rear border"
        )
    if not front:
        raise GeometryError("no front border point: mark at least one point A on the rib cage's front border")
    if shape is not None:
        for label, (row, col) in points_px.items():
            if not (0 <= row <= shape[0] - 1 and 0 <= col <= shape[1] - 1):
                raise GeometryError(f"lateral point {label} at row {row:.1f}, col {col:.1f} is outside the image "
                                    f"({shape[0]} x {shape[1]} px)")
    _check_rear_order(rear)
    curves = {"rear": fit_border(rear, "rear"), "front": fit_border(front, "front")}
    if len(front) == 1:  # one front point: a vertical front border over the rear border's rows
        only = curves["front"]
        rows = curves["rear"].rows
        curves["front"] = BorderCurve("front", rows.copy(), np.full(rows.shape, only.cols[0]), only.points_px)
    overlap = np.intersect1d(curves["rear"].rows, curves["front"].rows)
    if overlap.size:
        gap = np.array([curves["rear"].col_at(r) - curves["front"].col_at(r) for r in overlap])
        if np.any(gap <= 0):
            row = overlap[int(np.argmin(gap))]
            raise GeometryError(f"at row {row:.0f} the front border is behind the rear border: are the P and A "
                                "points swapped, or is the lateral image mirrored (sternum on the right)?")
    return curves


def write_lateral_borders_json(path, curves: dict[str, BorderCurve], frame: ImageFrame) -> None:
    """``lateral_borders.json``: per border its points and the curve per row, in pixels and mm (RAS)."""
    document = {"frame": frame.to_dict(), "spacing_mm": frame.spacing_mm}
    for name, curve in curves.items():
        document[name] = {
            "points_px": {label: [float(r), float(c)] for label, (r, c) in curve.points_px.items()},
            "rows_px": curve.rows.tolist(),
            "cols_px": np.round(curve.cols, 3).tolist(),
            "ras_mm": np.round(curve.ras(frame), 3).tolist(),
        }
    with open(path, "w") as handle:
        json.dump(document, handle, indent=1)


def local_contrast(image: np.ndarray, centre, half_window_px: int, method: str = "equalize"):
    """The contrast aid around the cursor: the window of ``image`` centred on ``centre``
    (row, col), enhanced to [0, 1] by histogram equalization or a 2-98 % contrast stretch.

    Returns ``(patch, (row0, col0))``, the enhanced window and its top-left pixel; the
    window is clipped at the image's edges.
    """
    rows, cols = image.shape
    row, col = int(round(centre[0])), int(round(centre[1]))
    if not (0 <= row < rows and 0 <= col < cols):
        raise GeometryError(f"the cursor at row {row}, col {col} is outside the image ({rows} x {cols} px)")
    half = max(2, int(half_window_px))
    r0, r1 = max(0, row - half), min(rows, row + half + 1)
    c0, c1 = max(0, col - half), min(cols, col + half + 1)
    window = image[r0:r1, c0:c1].astype(np.float64)
    low, high = np.percentile(window, [2, 98])
    if high <= low:
        return np.zeros_like(window), (r0, c0)
    if method == "stretch":
        return np.clip((window - low) / (high - low), 0.0, 1.0), (r0, c0)
    if method != "equalize":
        raise ValueError(f"unknown contrast method {method!r}: use 'equalize' or 'stretch'")
    from skimage import exposure

    return exposure.equalize_hist(window, nbins=256), (r0, c0)
