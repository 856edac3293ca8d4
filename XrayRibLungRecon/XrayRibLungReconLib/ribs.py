"""Rib masks on the PA image and the measurements of method.md section 1.

From any set of rib masks (one per rib, named ``rib_left_<n>`` / ``rib_right_<n>``;
the patient's left ribs are on the image's right):

- ``l[i,i+1]`` / ``r[i,i+1]``: vertical distance between the lateral-most points of
  consecutive ribs on the left / right side;
- ``rbar``: the mean of all those distances (the scale unit of later stages);
- ``Sr[i]``: half the rib's thickness at its lateral-most point (the run from the outermost
  pixel inward along the row while still in the rib);
- ``R[i]``: horizontal distance from the innermost pixel of the rib's posterior part
  (near the spine) to its lateral-most pixel, minus ``Sr[i]``.

Robust to the pixel noise of real masks: the rib is the mask's largest piece; its
lateral-most point is the middle of the rows reaching within ``LATERAL_TOLERANCE_MM`` of
the lateral-most column (along a steep arc, a single pixel more would move one row far),
and ``Sr`` the median run over those rows; the posterior part is found along the mask by
geodesic distance from its higher end (``posterior_part``), not by a row test, which takes a
steep first rib's anterior part for its posterior part.

Pixels and mm are both given, with the anchor pixels each value came from. A rib too
small, or cut off by the image edge at its lateral-most point, is reported and left out.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

from .errors import MaskError
from .geometry import check_spacing

RIB_NAME = re.compile(r"^rib_(left|right)_(\d+)$")
MIN_RIB_AREA_MM2 = 50.0  # smaller masks are specks, not ribs
LATERAL_TOLERANCE_MM = 4.0  # rows reaching this close to the lateral-most column share the lateral-most point


def rib_name(side: str, number: int) -> str:
    return f"rib_{side}_{number}"


def parse_rib_name(name: str) -> tuple[str, int]:
    match = RIB_NAME.match(name)
    if not match:
        raise MaskError(f"rib mask name {name!r}: expected rib_left_<n> or rib_right_<n>")
    return match.group(1), int(match.group(2))


@dataclass
class RibMeasurement:
    """One rib's measurements (pixels; mm = pixels x spacing) and their anchor pixels (row, col)."""

    name: str
    outermost_px: tuple[int, int]  # the lateral-most pixel
    inner_run_end_px: tuple[int, int]  # where the run inward from it leaves the rib
    innermost_posterior_px: tuple[int, int]  # the posterior part's pixel nearest the spine
    bone_radius_px: float  # Sr
    rib_radius_px: float  # R


@dataclass
class RibMeasurements:
    """Measurements of a set of rib masks; ``skipped`` says which ribs were left out and why."""

    spacing_mm: float
    ribs: dict[str, RibMeasurement]
    spacings_px: dict[str, float]  # 'left_3_4' -> l[3,4] in px
    skipped: dict[str, str] = field(default_factory=dict)

    @property
    def rbar_px(self) -> float:
        if not self.spacings_px:
            raise MaskError("rbar needs two consecutive ribs on one side; " + _skipped_text(self.skipped))
        return float(np.mean(list(self.spacings_px.values())))

    @property
    def rbar_mm(self) -> float:
        return self.rbar_px * self.spacing_mm

    def posterior_rows(self) -> dict[str, int]:
        """Each measured rib's row beside the spine (px): its posterior part's innermost pixel. The rib's back
        lies there, at the height of its rear border point in the lateral view (``P<n>``); its lateral-most
        row lies 30-50 mm lower."""
        return {name: rib.innermost_posterior_px[0] for name, rib in self.ribs.items()}

    def to_dict(self) -> dict:
        s = self.spacing_mm
        ribs = {}
        for name, rib in self.ribs.items():
            ribs[name] = {
                "Sr_px": rib.bone_radius_px, "Sr_mm": rib.bone_radius_px * s,
                "R_px": rib.rib_radius_px, "R_mm": rib.rib_radius_px * s,
                "anchors_px": {"outermost": list(rib.outermost_px), "inner_run_end": list(rib.inner_run_end_px),
                               "innermost_posterior": list(rib.innermost_posterior_px)},
            }
        document = {
            "spacing_mm": s,
            "ribs": ribs,
            "inter_rib_distances": {k: {"px": v, "mm": v * s} for k, v in self.spacings_px.items()},
            "skipped": self.skipped,
        }
        if self.spacings_px:
            document["rbar_px"], document["rbar_mm"] = self.rbar_px, self.rbar_mm
        return document

    def write_json(self, path) -> None:
        with open(path, "w") as handle:
            json.dump(self.to_dict(), handle, indent=2)


def _skipped_text(skipped: dict) -> str:
    return "; ".join(f"{k}: {v}" for k, v in skipped.items()) or "no usable rib masks"


def _largest_component(mask: np.ndarray) -> np.ndarray:
    """The rib is its largest 8-connected piece (specks and stray fragments are left out)."""
    labels, count = ndimage.label(mask, structure=np.ones((3, 3), bool))
    if count <= 1:
        return mask
    sizes = np.bincount(labels.ravel())[1:]
    return labels == 1 + int(np.argmax(sizes))


def _inward_runs(mask: np.ndarray, rows: np.ndarray, side: str) -> tuple[np.ndarray, np.ndarray]:
    """Per row: the rib's outermost column and the column where the run inward from it leaves the rib."""
    outer, inner = np.zeros(len(rows), int), np.zeros(len(rows), int)
    for i, row in enumerate(rows):
        cols = np.nonzero(mask[row])[0]
        if side == "left":  # lateral = larger column; walk toward smaller columns
            gaps = np.nonzero(np.diff(cols[::-1]) != -1)[0]
            run = cols[::-1][: (gaps[0] + 1) if gaps.size else len(cols)]
        else:
            gaps = np.nonzero(np.diff(cols) != 1)[0]
            run = cols[: (gaps[0] + 1) if gaps.size else len(cols)]
        outer[i], inner[i] = run[0], run[-1]
    return outer, inner


def _geodesic(mask: np.ndarray, start) -> np.ndarray:
    """Geodesic distance (px) inside ``mask`` from pixel ``start``; inf where it cannot be reached."""
    from skimage.graph import MCP_Geometric

    distance, _ = MCP_Geometric(np.where(mask, 1.0, np.inf)).find_costs([tuple(int(v) for v in start)])
    distance[~mask] = np.inf
    return distance


def posterior_part(mask: np.ndarray, outermost: tuple[int, int]) -> np.ndarray:
    """The rib's posterior part: the pixels geodesically (inside the mask) nearer to its posterior end
    than its outermost pixel is. The two ends are those of the mask's geodesic diameter; the higher one
    is posterior (ribs descend from the spine to the front). Unlike a row test, this follows a steep
    first rib or a rib whose anterior part rises above its lateral arc."""
    rows, cols = np.nonzero(mask)
    r0, c0 = rows.min(), cols.min()
    crop = mask[r0:rows.max() + 1, c0:cols.max() + 1]
    outer = (outermost[0] - r0, outermost[1] - c0)
    from_outer = _geodesic(crop, outer)
    reached = np.isfinite(from_outer)
    end_a = np.unravel_index(int(np.argmax(np.where(reached, from_outer, -1))), crop.shape)
    from_a = _geodesic(crop, end_a)
    end_b = np.unravel_index(int(np.argmax(np.where(reached, from_a, -1))), crop.shape)
    distance = from_a if end_a[0] <= end_b[0] else _geodesic(crop, end_b)
    part = np.zeros_like(mask)
    part[r0:rows.max() + 1, c0:cols.max() + 1] = reached & (distance <= distance[outer])
    return part


def measure_rib(mask: np.ndarray, name: str, spacing_mm: float) -> RibMeasurement:
    """The measurements of one rib mask (its largest piece); ``MaskError`` says why a rib cannot be measured.

    The lateral-most point is the middle of the rows whose outermost pixel lies within
    ``LATERAL_TOLERANCE_MM`` of the mask's lateral-most column (along a steep arc one pixel more or
    less would move a single row far); ``Sr`` is half the median run inward from the outermost pixel
    over those rows; ``R`` is measured to the innermost pixel of the posterior part (``posterior_part``).
    """
    side, _ = parse_rib_name(name)
    mask = _largest_component(mask)
    rows, cols = np.nonzero(mask)
    if rows.size * spacing_mm ** 2 < MIN_RIB_AREA_MM2:
        raise MaskError(f"{name}: mask of {rows.size} px is too small to be a rib")
    # the patient's left ribs are on the image's right: lateral = larger column
    sign = 1 if side == "left" else -1
    lateral_col = cols.max() if side == "left" else cols.min()
    if (side == "left" and lateral_col >= mask.shape[1] - 1) or (side == "right" and lateral_col <= 0):
        raise MaskError(f"{name}: cut off by the image edge at its lateral-most point")
    tolerance = max(1.0, LATERAL_TOLERANCE_MM / spacing_mm)
    mask_rows = np.unique(rows)
    outer_cols, inner_cols = _inward_runs(mask, mask_rows, side)
    near = sign * (lateral_col - outer_cols) <= tolerance
    lateral_rows = mask_rows[near]
    middle = int(np.floor(np.median(lateral_rows) + 0.5))  # halves round up, consistently
    pick = int(np.argmin(np.abs(lateral_rows - middle)))
    outer_row = int(lateral_rows[pick])
    outer_col = int(outer_cols[near][pick])
    thickness = np.abs(outer_cols[near] - inner_cols[near]) + 1
    bone_radius = 0.5 * float(np.median(thickness))
    run_end = int(inner_cols[near][pick])
    posterior = posterior_part(mask, (outer_row, outer_col))
    p_rows, p_cols = np.nonzero(posterior)
    inner_col = p_cols.min() if side == "left" else p_cols.max()
    inner_row = int(np.median(p_rows[p_cols == inner_col]))
    rib_radius = abs(outer_col - inner_col) - bone_radius
    if rib_radius <= 0:
        raise MaskError(f"{name}: no posterior part medial to its lateral-most point")
    return RibMeasurement(name, (outer_row, outer_col), (outer_row, run_end), (inner_row, int(inner_col)),
                          float(bone_radius), float(rib_radius))


def measure_ribs(masks: dict[str, np.ndarray], spacing_mm: float) -> RibMeasurements:
    """Measure every rib of ``masks`` (``{name: bool PA mask}``); unusable ribs are reported and skipped."""
    spacing = check_spacing(spacing_mm, "PA pixel spacing")[0]
    if not masks:
        raise MaskError("no rib masks given")
    ribs, skipped = {}, {}
    for name in sorted(masks, key=lambda n: parse_rib_name(n)):
        try:
            ribs[name] = measure_rib(np.asarray(masks[name], bool), name, spacing)
        except MaskError as exc:
            skipped[name] = str(exc).split(": ", 1)[-1]
    distances = {}
    for name, rib in ribs.items():
        side, number = parse_rib_name(name)
        below = ribs.get(rib_name(side, number + 1))
        if below is not None:
            distances[f"{side}_{number}_{number + 1}"] = float(below.outermost_px[0] - rib.outermost_px[0])
    if not ribs:
        raise MaskError("none of the rib masks can be measured: " + _skipped_text(skipped))
    return RibMeasurements(spacing, ribs, distances, skipped)


# --- rib masks from files -------------------------------------------------------------------

def load_rib_masks(path, shape=None) -> dict[str, np.ndarray]:
    """Rib masks from a folder of ``rib_<side>_<n>.png`` or a Slicer ``.seg.nrrd`` with segments so named."""
    path = Path(path)
    if path.is_dir():
        return _load_png_folder(path, shape)
    if str(path).lower().endswith(".seg.nrrd") and path.is_file():
        return _load_segmentation(path, shape)
    raise MaskError(f"rib masks {path}: give a folder of rib_<side>_<n>.png files or a .seg.nrrd file")


def _load_png_folder(folder: Path, shape) -> dict[str, np.ndarray]:
    from .radiograph import load_mask_png

    masks = {}
    for file in sorted(folder.glob("rib_*.png")):
        name = file.name[:-4]
        parse_rib_name(name)
        masks[name] = load_mask_png(file, shape)
    if not masks:
        raise MaskError(f"no rib_<side>_<n>.png file in {folder}")
    return masks


def _load_segmentation(path: Path, shape) -> dict[str, np.ndarray]:
    """A Slicer segmentation (one slice on the PA image): segments by name, label value and layer."""
    import SimpleITK as sitk

    try:
        image = sitk.ReadImage(os.fspath(path))
    except RuntimeError as exc:
        raise MaskError(f"cannot read segmentation {path}: {str(exc).strip().splitlines()[-1]}") from exc
    array = sitk.GetArrayFromImage(image)
    keys = set(image.GetMetaDataKeys())
    masks = {}
    index = 0
    while f"Segment{index}_Name" in keys:
        name = image.GetMetaData(f"Segment{index}_Name").strip()
        value = int(image.GetMetaData(f"Segment{index}_LabelValue")) if f"Segment{index}_LabelValue" in keys else 1
        layer = int(image.GetMetaData(f"Segment{index}_Layer")) if f"Segment{index}_Layer" in keys else 0
        index += 1
        if not RIB_NAME.match(name):
            continue
        layered = array[..., layer] if image.GetNumberOfComponentsPerPixel() > 1 else array
        mask = np.squeeze(layered == value)
        if mask.ndim != 2:
            raise MaskError(f"segmentation {path}: segment {name} is not on one slice (shape {mask.shape})")
        if shape is not None and mask.shape != tuple(shape):
            raise MaskError(f"segmentation {path}: segment {name} is {mask.shape[1]} x {mask.shape[0]} px, the PA "
                            f"image is {shape[1]} x {shape[0]}")
        masks[name] = mask
    if not masks:
        raise MaskError(f"segmentation {path} has no segment named rib_left_<n> or rib_right_<n>")
    return masks
