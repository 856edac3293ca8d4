"""Benchmark of the 3D rib cage (rib_cage.py) against the CT's ribs.

    OMP_NUM_THREADS=1 python Testing/benchmarks/benchmark_rib_cage.py [--quick] [--no-e2e]

For simulated radiographs of the reference CT at several spacings, rotations and noise
levels, the rib cage is built

- from the true rib masks and the true lateral border points (this stage alone), for the
  paper's plain method and each "beyond" option switched on alone / off alone;
- end to end from ``rib_segmentation.segment_ribs`` (seeds: the simulated clicks) with the
  true lateral points (the lateral points are clicked by the user in the method).

Scores (mm): per rib and pooled over all reconstructed ribs, the mean symmetric surface
distance and the 95th percentile (larger of the two directed ones), and the share of the
true rib surface within 5 mm of the reconstruction; each model is compared with its own
CT rib (a model near the wrong rib counts as far); ``cage`` coverage also counts the
surface of truth ribs that have no model. For the default options the label-free pooled
figures (any model point to any CT rib point, as ``metrics.score_rib_cage``) are printed
too. The borders are built from all the true points, as the pipeline does; rear points that
do not descend with the rib number are dropped only if ``lateral_borders`` refuses them.
"""

import argparse
import time

import numpy as np
from scipy.spatial import cKDTree

from XrayRibLungReconLib.errors import GeometryError
from XrayRibLungReconLib.lateral_borders import lateral_borders
from XrayRibLungReconLib.rib_cage import RibCageOptions, pa_dice, reconstruct_rib_cage, rib_label
from XrayRibLungReconLib.ribs import measure_ribs, parse_rib_name
from XrayRibLungReconLib.scores import (
    fraction_within,
    mask_surface_points,
    mesh_surface_points,
    surface_distance_scores,
)
from XrayRibLungReconLib.simulation import SimulationSettings, load_reference_ct, simulate

SWEEP = [(0.7, 0.0, 0.0), (1.0, 0.0, 0.0), (1.4, 0.0, 0.0), (1.0, 5.0, 0.0), (1.0, -5.0, 0.0), (1.4, -5.0, 0.02)]
QUICK = [(1.0, 0.0, 0.0), (1.4, 5.0, 0.02)]
ITEMS = {  # beyond-the-paper item: (option, its value beyond the paper, the paper's value)
    "elliptical": ("sections", "elliptical", "circular"),
    "rib_points": ("depth_reference", "rib_points", "border_at_height"),
    "neighbour_arc": ("floating", "neighbour_arc", "scale"),
    "lateral_slope": ("depth", "lateral_slope", "scale"),
    "rotation": ("rotation", "from_pa", "none"),
    "lateral_arcs": ("rotation_reference", "lateral_arcs", "anterior_ends"),  # the reference before: anterior ends
    "lateral_arc": ("lateral_arc", "arc_length", "column"),
    "spine_ends": ("spine_ends", True, False),
}
SPINE_OFFSETS_MM = (5.0, 15.0)  # spine_ends also tried with these rib-head offsets (the option's default is 10 mm)
PLAIN = {option: paper for option, _, paper in ITEMS.values()}


def variants() -> dict:
    """The paper's plain method, plain + each item, our defaults, and the defaults with each item flipped."""
    out = {"plain (paper)": RibCageOptions(**PLAIN)}
    for key, (option, beyond, _) in ITEMS.items():
        out[f"plain + {key}"] = RibCageOptions(**{**PLAIN, option: beyond})
    defaults = RibCageOptions()
    out["default"] = defaults
    for key, (option, beyond, paper) in ITEMS.items():
        state = "off" if getattr(defaults, option) == beyond else "on"
        flipped = paper if state == "off" else beyond
        out[f"default, {key} {state}"] = RibCageOptions(**{**defaults.__dict__, option: flipped})
    for offset in SPINE_OFFSETS_MM:
        out[f"default, spine_ends {offset:g} mm"] = RibCageOptions(**{**defaults.__dict__, "spine_ends": True,
                                                                     "spine_offset_mm": offset})
    return out


def border_curves(points: dict, lateral_shape) -> tuple[dict, list]:
    """The lateral borders from all the true points, as the pipeline builds them; only if
    ``lateral_borders`` refuses them are rear points out of order dropped (returned)."""
    try:
        return lateral_borders(points, lateral_shape), []
    except GeometryError:
        kept, dropped = descending_rear_points(points)
        return lateral_borders(kept, lateral_shape), dropped


def descending_rear_points(points: dict) -> tuple[dict, list]:
    """Drop rear points ``P<n>`` not below the previous one (kept in rib order); return the dropped labels."""
    kept, dropped, last = {}, [], -np.inf
    for number in range(1, 13):
        point = points.get(f"P{number}")
        if point is None:
            continue
        if point[0] > last:
            kept[f"P{number}"], last = point, point[0]
        else:
            dropped.append(f"P{number}")
    kept.update({k: v for k, v in points.items() if not k.startswith("P")})
    return kept, dropped


def truth_surfaces(ribs_3d: np.ndarray, voxel_mm: float) -> dict:
    """Per rib: the CT rib's marching-cubes surface points (mm) and their KD-tree."""
    surfaces = {}
    for side in ("left", "right"):
        for number in range(1, 13):
            mask = ribs_3d == rib_label(side, number)
            if mask.any():
                points = mask_surface_points(mask, voxel_mm)
                surfaces[f"rib_{side}_{number}"] = (points, cKDTree(points))
    return surfaces


def score_cage(cage, truth: dict) -> dict:
    """Per rib and pooled over ribs (each model against its own CT rib): symmetric mean surface
    distance, 95th percentile (larger of the two directed ones) and coverage within 5 mm, as
    ``scores.surface_distance_scores`` / ``fraction_within`` define them."""
    per_rib, to_truth, to_model = {}, [], []
    for name, mesh in cage.meshes.items():
        if name not in truth:
            continue
        points, tree = truth[name]
        pred = mesh_surface_points(mesh)
        a_to_b = tree.query(pred)[0]
        b_to_a = cKDTree(pred).query(points)[0]
        p95 = max(np.percentile(a_to_b, 95), np.percentile(b_to_a, 95))
        per_rib[name] = (float(np.concatenate([a_to_b, b_to_a]).mean()), float(p95), float(np.mean(b_to_a <= 5.0)))
        to_truth.append(a_to_b)
        to_model.append(b_to_a)
    a_to_b, b_to_a = np.concatenate(to_truth), np.concatenate(to_model)
    every = sum(len(points) for points, _ in truth.values())
    return {"per_rib": per_rib, "mean": float(np.concatenate([a_to_b, b_to_a]).mean()),
            "p95": float(max(np.percentile(a_to_b, 95), np.percentile(b_to_a, 95))),
            "coverage": float(np.mean(b_to_a <= 5.0)), "cage_coverage": float(np.sum(b_to_a <= 5.0) / every),
            "ribs": len(per_rib)}


def pooled_text(cage, truth: dict) -> str:
    """The label-free pooled figures (all model points against all CT rib points), as ``metrics.score_rib_cage``."""
    pred = np.concatenate([mesh_surface_points(mesh) for mesh in cage.meshes.values()])
    every = np.concatenate([points for points, _ in truth.values()])
    distances = surface_distance_scores(pred, every)
    return (f"label-free pooled: mean {distances['mean_surface_distance_mm']:.2f}"
            f"  95% {distances['hausdorff95_mm']:.2f}"
            f"  <=5mm {100 * fraction_within(every, pred, 5.0):.1f}%")


def timed(function, repeats: int = 3):
    best, result = np.inf, None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        best = min(best, time.perf_counter() - start)
    return result, best


def print_per_rib(scores: dict) -> None:
    print(f"    {'rib':14s} {'mean mm':>8s} {'95% mm':>7s} {'<=5mm':>6s}")
    for name in sorted(scores["per_rib"], key=parse_rib_name):
        mean, p95, cov = scores["per_rib"][name]
        print(f"    {name:14s} {mean:8.2f} {p95:7.2f} {100 * cov:5.0f}%")


def summary(label: str, scores: dict, seconds: float) -> str:
    return (f"  {label:34s} mean {scores['mean']:5.2f}  95% {scores['p95']:6.2f}"
            f"  <=5mm {100 * scores['coverage']:5.1f}%  cage<=5mm {100 * scores['cage_coverage']:5.1f}%"
            f"  ribs {scores['ribs']:2d}  {seconds:5.2f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="two settings only")
    parser.add_argument("--no-e2e", action="store_true", help="skip the end-to-end runs from rib segmentation")
    parser.add_argument("--per-rib", action="store_true", help="per-rib table for every setting, not only the first")
    args = parser.parse_args()
    ct = load_reference_ct(log=lambda message: None)
    options = variants()
    totals = {name: [] for name in options}
    totals["end to end (default)"] = []
    for index, (spacing, rotation, noise) in enumerate(QUICK if args.quick else SWEEP):
        sim = simulate(ct, SimulationSettings(spacing_mm=spacing, rotation_deg=rotation, noise=noise))
        truth = truth_surfaces(sim.ribs_3d, sim.meta["settings"]["truth_voxel_mm"])
        borders, dropped = border_curves(sim.lateral_points, sim.frame.lateral_shape)
        measurements = measure_ribs(sim.rib_masks, sim.frame.spacing_mm)
        note = f"  (rear points dropped: {', '.join(dropped)})" if dropped else ""
        print(f"\nspacing {spacing} mm, rotation {rotation:+g} deg, noise {noise}: "
              f"{len(sim.rib_masks)} true rib masks{note}")
        for name, option in options.items():
            cage, seconds = timed(lambda o=option, s=sim, m=measurements, b=borders:
                                  reconstruct_rib_cage(s.rib_masks, m, b, s.frame, o))
            scores = score_cage(cage, truth)
            totals[name].append((scores["mean"], scores["p95"], scores["coverage"], seconds))
            if name == "default" and (index == 0 or args.per_rib):
                print("  per rib, default options, true masks and points:")
                print_per_rib(scores)
            if name == "default":
                dice = [pa_dice(t, sim.rib_masks[n], sim.frame) for n, t in cage.templates.items()]
                print(f"  default: PA silhouette Dice of the templates vs the rib masks: mean {np.mean(dice):.3f}, "
                      f"min {np.min(dice):.3f}; {pooled_text(cage, truth)}")
                if cage.rotation is not None:
                    per_rib = " ".join(f"{n}:{a:+.1f}" for n, a in sorted(cage.rotation.per_rib.items()))
                    print(f"  default: estimated rotation {cage.rotation.angle_deg:+.1f} deg (simulated {rotation:+g}; "
                          f"per rib pair {per_rib})")
            print(summary(name, scores, seconds) + (f"  skipped {sorted(cage.skipped)}" if cage.skipped else ""))
        if not args.no_e2e:
            end_to_end(sim, borders, truth, totals, index == 0 or args.per_rib)
    print("\nmean over settings (pooled mean mm / 95% mm / coverage <=5 mm / seconds):")
    for name, rows in totals.items():
        if rows:
            m = np.mean(rows, axis=0)
            print(f"  {name:34s} {m[0]:5.2f}  {m[1]:6.2f}  {100 * m[2]:5.1f}%  {m[3]:5.2f} s")
    print("targets (true masks and points): mean <= 4 mm, 95% <= 10 mm, coverage >= 70%, < 1 s")


def end_to_end(sim, borders, truth, totals, per_rib: bool) -> None:
    try:
        from XrayRibLungReconLib.rib_segmentation import segment_ribs
    except ImportError:
        print("  end to end: pending (rib_segmentation is not importable)")
        return
    start = time.perf_counter()
    masks = segment_ribs(sim.pa.pixels, sim.frame.spacing_mm, sim.rib_seeds)
    seg_seconds = time.perf_counter() - start
    measurements = measure_ribs(masks, sim.frame.spacing_mm)
    cage, seconds = timed(lambda: reconstruct_rib_cage(masks, measurements, borders, sim.frame), 1)
    scores = score_cage(cage, truth)
    totals["end to end (default)"].append((scores["mean"], scores["p95"], scores["coverage"], seconds))
    if per_rib:
        print("  per rib, end to end:")
        print_per_rib(scores)
    print(summary("end to end (default)", scores, seconds) + f"  (segmentation {seg_seconds:.1f} s)"
          + (f"  skipped {sorted(cage.skipped)}" if cage.skipped else ""))
    print(f"  end to end: {pooled_text(cage, truth)}")


if __name__ == "__main__":
    main()
