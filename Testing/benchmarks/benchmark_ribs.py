"""Benchmark of the rib stage (issue 4): rib masks from seeds, rib measurements, lateral borders.

    OMP_NUM_THREADS=1 python Testing/benchmarks/benchmark_ribs.py [--quick]

Simulates PA and lateral radiographs of the reference CT over spacings, patient rotations
and noise, and prints per setting:

- **rib Dice** of ``segment_ribs`` against ``Simulation.rib_masks``, from the careful
  clicks ``sim.rib_seeds`` jittered by up to 3 mm (as a user clicks) and from the
  automatic seeds of ``propose_rib_seeds``. ``lung``: Dice inside the true lung field
  (``lung_mask_pa``), over the ribs with at least 100 mm^2 there (the target's "ribs
  visible in the lung fields"); ``whole``: Dice of the whole rib, over every seeded rib.
  The lung mask given to the segmentation is ``segment_lung_fields``' own.
- **measurements** (``measure_ribs``) on the masks from the jittered clicks against the same
  measurements on the true masks: the error of ``rbar``, and per rib the median relative
  error of ``Sr`` and ``R`` with the share of ribs within 10 % (and in the summary, by rib number).
- **lateral borders**: mean distance (mm) per border between the B-spline through the
  points and the true border. The true border is the rib cage's outline on the lateral
  image (``rib_cage_lateral``): per row its rear-most (front-most) column, the dips between
  ribs filled by a running maximum (minimum) over one rib level (23 mm), over the rows of the
  true points. For points: the careful clicks (``sim.lateral_points``), the automatic points
  (``propose_lateral_points``), and automatic points with the rows of the segmented PA ribs.
  ``pts`` beside it: distance to the curve through the careful clicks.
"""

import argparse
import time

import numpy as np
from benchmark_lateral_borders import outline_disk_closing, pa_rib_rows  # same folder

from XrayRibLungReconLib import scores
from XrayRibLungReconLib.errors import XrayReconError
from XrayRibLungReconLib.lateral_border_points import propose_lateral_points
from XrayRibLungReconLib.lateral_borders import lateral_borders
from XrayRibLungReconLib.lung_fields import segment_lung_fields
from XrayRibLungReconLib.rib_segmentation import propose_rib_seeds, segment_ribs
from XrayRibLungReconLib.ribs import measure_ribs, parse_rib_name
from XrayRibLungReconLib.simulation import SimulationSettings, load_reference_ct, simulate

SWEEP = [(0.7, 0.0, 0.0), (1.0, 0.0, 0.0), (1.4, 0.0, 0.0), (1.0, 8.0, 0.02), (1.0, -8.0, 0.03), (0.7, 8.0, 0.03)]
QUICK = [(1.0, 0.0, 0.0), (1.4, -8.0, 0.03)]
JITTER_MM = 3.0
MIN_LUNG_RIB_MM2 = 100.0


def jittered(seeds, spacing, rng):
    return {k: (r + rng.uniform(-JITTER_MM, JITTER_MM) / spacing, c + rng.uniform(-JITTER_MM, JITTER_MM) / spacing)
            for k, (r, c) in seeds.items()}


def rib_dice(masks, truth, lung, spacing):
    """(mean lung-field Dice over ribs visible there, mean whole-rib Dice), and the counts."""
    in_lung, whole = [], []
    for name, mask in masks.items():
        true = truth[name]
        whole.append(scores.dice(mask, true))
        if (true & lung).sum() * spacing ** 2 >= MIN_LUNG_RIB_MM2:
            in_lung.append(scores.dice(mask & lung, true & lung))
    return (np.mean(in_lung) if in_lung else np.nan, np.mean(whole) if whole else np.nan, len(in_lung), len(whole))


def seeds_in_own_rib(seeds, truth):
    hits = 0
    for label, (row, col) in seeds.items():
        name = f"rib_{'left' if label[0] == 'L' else 'right'}_{int(label[1:])}"
        mask = truth.get(name)
        hits += bool(mask is not None and mask[int(round(row)), int(round(col))])
    return hits


def measurement_errors(masks, truth, spacing, by_number=None):
    """(rbar relative error, median |dSr|/Sr, share within 10 %, median |dR|/R, share within 10 %);
    ``by_number`` (a dict, if given) collects each rib's (|dSr|/Sr, |dR|/R) under its rib number."""
    try:
        ours = measure_ribs(masks, spacing)
        true = measure_ribs({name: truth[name] for name in masks}, spacing)
        rbar_error = abs(ours.rbar_px - true.rbar_px) / true.rbar_px
    except XrayReconError:
        return (np.nan,) * 5
    sr, rr = [], []
    for name, rib in ours.ribs.items():
        if name in true.ribs:
            sr.append(abs(rib.bone_radius_px - true.ribs[name].bone_radius_px) / true.ribs[name].bone_radius_px)
            rr.append(abs(rib.rib_radius_px - true.ribs[name].rib_radius_px) / true.ribs[name].rib_radius_px)
            if by_number is not None:
                by_number.setdefault(parse_rib_name(name)[1], []).append((sr[-1], rr[-1]))
    sr, rr = np.array(sr), np.array(rr)
    return rbar_error, np.median(sr), np.mean(sr <= 0.1), np.median(rr), np.mean(rr <= 0.1)


def true_border(cage, rows, rear, spacing):
    """The rib cage outline's column per row (rear-most / front-most) after closing the cage with a
    disk of one rib level's radius, so the gaps between ribs are filled without moving a sloped
    border (a running extreme along the rows shifted it outward by slope x half a level)."""
    return outline_disk_closing(cage, rear, spacing)[np.asarray(rows, int)]


def border_distances(points, truth_points, cage, spacing):
    """Mean |column difference| (mm) per border vs the true outline and vs the careful clicks' curve."""
    ours, clicked = lateral_borders(points), lateral_borders(truth_points)
    out = {}
    for side in ("rear", "front"):
        rows = clicked[side].rows
        curve = np.array([ours[side].col_at(r) for r in rows])
        outline = true_border(cage, rows, side == "rear", spacing)
        reference = np.array([clicked[side].col_at(r) for r in rows])
        covered = np.isfinite(curve)
        out[side] = (np.nanmean(np.abs(curve - outline)) * spacing, np.nanmean(np.abs(curve - reference)) * spacing,
                     covered.mean())
    return out


def fmt(values, digits=2):
    return " ".join("  nan" if not np.isfinite(v) else f"{v:5.{digits}f}" for v in values)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="two settings only")
    args = parser.parse_args()
    ct = load_reference_ct()
    rng = np.random.default_rng(0)
    totals, per_rib, measured = {}, {}, {}
    for spacing, rotation, noise in QUICK if args.quick else SWEEP:
        sim = simulate(ct, SimulationSettings(spacing_mm=spacing, rotation_deg=rotation, noise=noise))
        truth, lung_true = sim.rib_masks, sim.truth_masks["lung_mask_pa"]
        lung = segment_lung_fields(sim.pa).mask
        print(f"\n== spacing {spacing} mm, rotation {rotation:+.0f} deg, noise {noise}: PA {sim.pa.shape[1]}x"
              f"{sim.pa.shape[0]} px")
        start = time.perf_counter()
        clicked = jittered(sim.rib_seeds, spacing, rng)
        masks = segment_ribs(sim.pa.pixels, spacing, clicked, lung_mask=lung)
        seconds = time.perf_counter() - start
        d_lung, d_whole, n_lung, n_whole = rib_dice(masks, truth, lung_true, spacing)
        print(f"  ribs from clicks (jittered {JITTER_MM:g} mm): Dice lung {d_lung:.3f} ({n_lung} ribs), "
              f"whole {d_whole:.3f} ({n_whole} ribs), {seconds:.1f} s")
        totals.setdefault("click_lung", []).append(d_lung)
        totals.setdefault("click_whole", []).append(d_whole)
        start = time.perf_counter()
        auto = propose_rib_seeds(sim.pa.pixels, spacing, lung)
        auto_masks = segment_ribs(sim.pa.pixels, spacing, auto, lung_mask=lung)
        seconds = time.perf_counter() - start
        a_lung, a_whole, an_lung, an_whole = rib_dice(auto_masks, truth, lung_true, spacing)
        hits = seeds_in_own_rib(auto, truth)
        print(f"  ribs from automatic seeds: {len(auto)} seeds, {hits} inside their own rib; Dice lung {a_lung:.3f} "
              f"({an_lung} ribs), whole {a_whole:.3f} ({an_whole} ribs), {seconds:.1f} s")
        same = {name: masks[name] for name in auto_masks if name in masks}
        s_lung, s_whole, _, _ = rib_dice(same, truth, lung_true, spacing)
        print(f"  ribs from clicks, the same ribs as the automatic seeds: Dice lung {s_lung:.3f}, whole {s_whole:.3f}")
        totals.setdefault("same_lung", []).append(s_lung)
        for name, mask in masks.items():
            number = parse_rib_name(name)[1]
            if (truth[name] & lung_true).sum() * spacing ** 2 >= MIN_LUNG_RIB_MM2:
                per_rib.setdefault(number, []).append(scores.dice(mask & lung_true, truth[name] & lung_true))
        totals.setdefault("auto_lung", []).append(a_lung)
        totals.setdefault("auto_whole", []).append(a_whole)
        totals.setdefault("auto_hits", []).append(hits / max(1, len(auto)))
        errors = measurement_errors(masks, truth, spacing, measured)
        print(f"  measurements (clicks) vs true masks: rbar error {100 * errors[0]:.1f} %, Sr median error "
              f"{100 * errors[1]:.0f} % ({100 * errors[2]:.0f} % of ribs within 10 %), R median error "
              f"{100 * errors[3]:.0f} % ({100 * errors[4]:.0f} % within 10 %)")
        for key, value in zip(("rbar", "sr", "sr10", "r", "r10"), errors):
            totals.setdefault(key, []).append(value)
        cage = sim.truth_masks["rib_cage_lateral"]
        lateral = sim.lateral.pixels
        variants = {"clicked": sim.lateral_points}
        try:
            variants["automatic"] = propose_lateral_points(lateral, spacing)
        except XrayReconError as exc:
            print(f"  automatic lateral points failed: {exc}")
        try:
            variants["auto + PA rows"] = propose_lateral_points(lateral, spacing, pa_rib_rows(masks, spacing))
        except XrayReconError as exc:
            print(f"  automatic lateral points with PA rows failed: {exc}")
        for name, points in variants.items():
            try:
                distances = border_distances(points, sim.lateral_points, cage, spacing)
            except XrayReconError as exc:
                print(f"  lateral borders from {name} points: {exc}")
                continue
            text = ", ".join(f"{side} {d[0]:.1f} mm (pts {d[1]:.1f}, rows {100 * d[2]:.0f} %)"
                             for side, d in distances.items())
            print(f"  lateral borders from {name} points vs true outline: {text}")
            for side, d in distances.items():
                totals.setdefault(f"{name} {side}", []).append(d[0])
                totals.setdefault(f"{name} {side} pts", []).append(d[1])
    print("\n== summary (mean over settings) and targets")
    mean = {k: float(np.nanmean(v)) for k, v in totals.items()}
    print(f"rib Dice from jittered clicks: lung fields {mean['click_lung']:.3f}, whole ribs {mean['click_whole']:.3f}"
          "   target: >= 0.80 in the lung fields")
    print(f"rib Dice from automatic seeds: lung fields {mean['auto_lung']:.3f}, whole ribs {mean['auto_whole']:.3f}; "
          f"{100 * mean['auto_hits']:.0f} % of automatic seeds inside their own rib")
    print(f"rib Dice from jittered clicks on the ribs the automatic seeds found: lung fields {mean['same_lung']:.3f}")
    print("rib Dice from jittered clicks in the lung fields by rib number (both sides, all settings): "
          + ", ".join(f"{n}: {np.mean(v):.2f}" for n, v in sorted(per_rib.items())))
    print(f"rbar error {100 * mean['rbar']:.1f} % (target <= 5 %); Sr median error {100 * mean['sr']:.0f} %, "
          f"{100 * mean['sr10']:.0f} % of ribs within 10 %; R median error {100 * mean['r']:.0f} %, "
          f"{100 * mean['r10']:.0f} % within 10 % (target: within 10 %)")
    print("Sr / R median error by rib number (both sides, all settings): " + ", ".join(
        f"{n}: {100 * np.median([e[0] for e in v]):.0f} / {100 * np.median([e[1] for e in v]):.0f} %"
        for n, v in sorted(measured.items())))
    for name in ("clicked", "automatic", "auto + PA rows"):
        if f"{name} rear" in mean:
            print(f"lateral borders from {name} points: rear {mean[name + ' rear']:.1f} mm, front "
                  f"{mean[name + ' front']:.1f} mm vs the true outline (vs the clicks' curve: rear "
                  f"{mean[name + ' rear pts']:.1f}, front {mean[name + ' front pts']:.1f} mm)")
    print("targets: clicked points within 3 mm, automatic within 6 mm of the true border")


if __name__ == "__main__":
    main()
