"""Benchmark of the lateral rib-cage borders (issue 4, Deliver 3): clicked and automatic points.

    OMP_NUM_THREADS=1 python Testing/benchmarks/benchmark_lateral_borders.py [--quick]

Simulates PA and lateral radiographs of the reference CT over spacings, patient rotations and
noise (the sweep of ``benchmark_ribs.py``) and prints per setting the mean horizontal distance
(mm) between the border curves of ``lateral_borders`` and three references, for the rear and
the front border, over the rows of the true points (the careful clicks ``sim.lateral_points``:
``P<n>`` the rear-most, ``A<n>`` the front-most pixel of rib n on the lateral image):

- ``outline/max``: the truth of ``benchmark_ribs.py`` (copied): per row the rear-most (front-most)
  pixel of all ribs (``rib_cage_lateral``), the dips between ribs filled by a running maximum
  (minimum) over one rib level (23 mm) along the rows. Where the border is oblique (the top of the
  rear border, the lower front border) the running window moves the outline outward by about the
  slope times 11.5 mm, so this reference is biased there.
- ``outline/disk``: the same outline after a morphological closing of the rib cage with a disk of
  one rib level's radius (23 mm): the dips are filled the same way in every direction, so oblique
  borders are not moved (a shallow scallop of 1-3 mm stays between ribs).
- ``bone rows``: ``outline/disk`` only on the rows where a rib's bone is on that outline (its
  per-row extreme within ``BONE_TOLERANCE_MM``), i.e. not across the filled dips between ribs.
- ``rib points``: at the row of each true point, the distance to that point's column: where each
  rib touches the border, the depth ``rib_cage`` fits each rib to (zero for the exact clicks by
  construction).

Points: ``clicked`` (the careful clicks), ``clicked+-2mm`` (each coordinate moved by up to 2 mm,
as a user clicks; mean of three draws), ``automatic`` (``propose_lateral_points`` with the
ladder of levels from the lung apex) and ``auto+PA rows`` (with the rows of the true PA rib
masks, the best the PA rib stage can give). ``rows`` is the share of the true points' rows the
curve covers (the distances are over the covered rows only).
"""

import argparse
import time

import numpy as np
from scipy import ndimage

from XrayRibLungReconLib.errors import XrayReconError
from XrayRibLungReconLib.lateral_border_points import propose_lateral_points
from XrayRibLungReconLib.lateral_borders import lateral_borders, split_border_points
from XrayRibLungReconLib.ribs import parse_rib_name

SWEEP = [(0.7, 0.0, 0.0), (1.0, 0.0, 0.0), (1.4, 0.0, 0.0), (1.0, 8.0, 0.02), (1.0, -8.0, 0.03), (0.7, 8.0, 0.03)]
QUICK = [(1.0, 0.0, 0.0), (1.4, -8.0, 0.03)]
LEVEL_MM = 23.0
CLICK_JITTER_MM = 2.0
JITTER_DRAWS = 3
REFERENCES = ("outline/max", "outline/disk", "bone rows", "rib points")
BONE_TOLERANCE_MM = 1.0
SIDES = ("rear", "front")


def extreme_columns(cage: np.ndarray, rear: bool) -> np.ndarray:
    """Per row the rear-most (largest) or front-most column of the mask; NaN on empty rows."""
    filled = cage.any(axis=1)
    cols = np.where(rear, cage.shape[1] - 1 - np.argmax(cage[:, ::-1], axis=1), np.argmax(cage, axis=1))
    return np.where(filled, cols, np.nan).astype(float)


def outline_running_extreme(cage: np.ndarray, rear: bool, spacing: float) -> np.ndarray:
    """``benchmark_ribs.true_border`` for every row: extreme column, dips filled over one level."""
    extreme = extreme_columns(cage, rear)
    size = max(3, int(LEVEL_MM / spacing))
    filled = np.where(np.isfinite(extreme), extreme, -np.inf if rear else np.inf)
    filled = ndimage.maximum_filter1d(filled, size) if rear else ndimage.minimum_filter1d(filled, size)
    filled[~np.isfinite(filled)] = np.nan
    return filled


def outline_disk_closing(cage: np.ndarray, rear: bool, spacing: float, radius_mm: float = LEVEL_MM) -> np.ndarray:
    """Extreme column per row of the rib cage closed by a disk of ``radius_mm`` (isotropic fill)."""
    radius = max(1, int(round(radius_mm / spacing)))
    y, x = np.mgrid[-radius:radius + 1, -radius:radius + 1]
    padded = np.pad(cage, radius + 1)
    closed = ndimage.binary_closing(padded, x * x + y * y <= radius * radius)[radius + 1:-radius - 1,
                                                                                radius + 1:-radius - 1]
    return extreme_columns(ndimage.binary_fill_holes(closed), rear)


def truth_outlines(cage: np.ndarray, spacing: float) -> dict:
    """``{(reference, side): column per row}`` of the outline references (NaN where undefined)."""
    outlines = {}
    for side in SIDES:
        rear = side == "rear"
        outlines[("outline/max", side)] = outline_running_extreme(cage, rear, spacing)
        disk = outline_disk_closing(cage, rear, spacing)
        outlines[("outline/disk", side)] = disk
        on_bone = np.abs(extreme_columns(cage, rear) - disk) * spacing <= BONE_TOLERANCE_MM
        outlines[("bone rows", side)] = np.where(on_bone, disk, np.nan)
    return outlines


def border_errors(points: dict, true_points: dict, outlines: dict, spacing: float) -> dict:
    """``{(reference, side): (mean |d| mm, share of rows covered)}`` of the borders through ``points``."""
    ours, clicked = lateral_borders(points), lateral_borders(true_points)
    true_rear, true_front = split_border_points(true_points)
    out = {}
    for side, true_side in (("rear", true_rear), ("front", true_front)):
        rows = clicked[side].rows
        curve = np.array([ours[side].col_at(r) for r in rows])
        covered = float(np.isfinite(curve).mean())
        for ref in ("outline/max", "outline/disk", "bone rows"):
            truth = outlines[(ref, side)][rows.astype(int)]
            distance = np.abs(curve - truth)
            out[(ref, side)] = (float(np.nanmean(distance)) * spacing if np.isfinite(distance).any() else np.nan,
                                covered)
        at_points = [abs(ours[side].col_at(r) - c) for r, c in true_side.values()]
        out[("rib points", side)] = (float(np.nanmean(at_points)) * spacing if np.isfinite(at_points).any()
                                     else np.nan, float(np.isfinite(at_points).mean()))
    return out


def jittered(points: dict, spacing: float, rng) -> dict:
    return {k: (r + rng.uniform(-CLICK_JITTER_MM, CLICK_JITTER_MM) / spacing,
                c + rng.uniform(-CLICK_JITTER_MM, CLICK_JITTER_MM) / spacing) for k, (r, c) in points.items()}


def pa_rib_rows(masks: dict, spacing: float) -> dict:
    """The PA row of each rib's posterior part, 20 mm lateral of its medial end (mean of both sides)."""
    rows = {}
    for name, mask in masks.items():
        side, number = parse_rib_name(name)
        cols = np.nonzero(mask.any(axis=0))[0]
        if cols.size == 0:
            continue
        col = (cols.min() + int(20 / spacing)) if side == "left" else (cols.max() - int(20 / spacing))
        hit = np.nonzero(mask[:, min(max(col, 0), mask.shape[1] - 1)])[0]
        if hit.size:
            rows.setdefault(number, []).append(hit.mean())
    return {n: float(np.mean(v)) for n, v in rows.items()}


def evaluate_setting(lateral, spacing, cage, true_points, rib_masks, rng, log=print) -> dict:
    """All variants x references x sides for one simulated lateral image: ``{variant: errors}``."""
    outlines = truth_outlines(cage, spacing)
    results = {"clicked": border_errors(true_points, true_points, outlines, spacing)}
    draws = []
    for _ in range(JITTER_DRAWS):
        try:
            draws.append(border_errors(jittered(true_points, spacing, rng), true_points, outlines, spacing))
        except XrayReconError as exc:
            log(f"  jittered clicks refused: {exc}")
    if draws:
        results[f"clicked+-{CLICK_JITTER_MM:g}mm"] = {key: tuple(np.mean([d[key] for d in draws], axis=0))
                                                     for key in draws[0]}
    for name, rows in (("automatic", None), ("auto+PA rows", pa_rib_rows(rib_masks, spacing))):
        start = time.perf_counter()
        try:
            points = propose_lateral_points(lateral, spacing, rows)
            results[name] = border_errors(points, true_points, outlines, spacing)
        except XrayReconError as exc:
            log(f"  {name} points failed: {exc}")
            continue
        log(f"  {name}: {sum(k.startswith('P') for k in points)} rear, {sum(k.startswith('A') for k in points)} "
            f"front points in {time.perf_counter() - start:.1f} s")
    return results


def print_table(results: dict, log=print) -> None:
    log(f"  {'points':14s} " + " ".join(f"{side + ' ' + ref:>18s}" for side in SIDES for ref in REFERENCES)
        + "   rows rear/front")
    for name, errors in results.items():
        values = " ".join(f"{errors[(ref, side)][0]:18.2f}" for side in SIDES for ref in REFERENCES)
        log(f"  {name:14s} {values}   {100 * errors[('outline/max', 'rear')][1]:3.0f}/"
            f"{100 * errors[('outline/max', 'front')][1]:3.0f} %")


def main() -> None:
    from XrayRibLungReconLib.simulation import SimulationSettings, load_reference_ct, simulate

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="two settings only")
    args = parser.parse_args()
    ct = load_reference_ct()
    rng = np.random.default_rng(0)
    everything = {}
    for spacing, rotation, noise in QUICK if args.quick else SWEEP:
        sim = simulate(ct, SimulationSettings(spacing_mm=spacing, rotation_deg=rotation, noise=noise))
        print(f"\n== spacing {spacing} mm, rotation {rotation:+.0f} deg, noise {noise}: lateral "
              f"{sim.lateral.shape[1]}x{sim.lateral.shape[0]} px; mean distance (mm) to the references")
        results = evaluate_setting(sim.lateral.pixels, spacing, sim.truth_masks["rib_cage_lateral"],
                                   sim.lateral_points, sim.rib_masks, rng)
        print_table(results)
        for name, errors in results.items():
            for key, value in errors.items():
                everything.setdefault(name, {}).setdefault(key, []).append(value)
    print("\n== mean over settings")
    print_table({name: {key: tuple(np.nanmean(v, axis=0)) for key, v in errors.items()}
                 for name, errors in everything.items()})
    print("targets: clicked points within 3 mm, automatic within 6 mm of the true border")


if __name__ == "__main__":
    main()
