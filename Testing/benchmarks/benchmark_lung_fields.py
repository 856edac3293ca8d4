"""Benchmark of PA lung-field segmentation against the simulated truth, stage by stage.

    python Testing/benchmarks/benchmark_lung_fields.py [--quick]

Simulates PA radiographs of the reference CT over a sweep of detector spacings
(0.35-1.4 mm), patient rotations, noise and display contrast curves, segments the
lung fields and scores every stage against ``lung_mask_pa`` (the lung field a
radiologist draws): pixel accuracy and Dice, with the source paper's accuracies
beside ours, and the time per image.
"""

import argparse
import itertools
import time

import numpy as np

from XrayRibLungReconLib import scores
from XrayRibLungReconLib.lung_fields import segment_lung_fields
from XrayRibLungReconLib.reference_ct import fetch_reference_ct
from XrayRibLungReconLib.simulation import SimulationSettings, load_ct, simulate

PAPER_ACCURACY = {"initial": 0.9376, "paper_discretized": 0.9363, "paper_refined": 0.9428}
SPACINGS = (0.35, 0.7, 1.4)
ROTATIONS = (-8.0, 0.0, 8.0)
NOISE = (0.0, 0.03)
GAMMAS = (0.8, 1.3, 2.0)


def sweep(quick: bool):
    if quick:
        return [(0.7, 0.0, 0.0, 1.3), (1.4, 8.0, 0.03, 2.0), (0.35, -8.0, 0.03, 0.8)]
    return list(itertools.product(SPACINGS, ROTATIONS, NOISE, GAMMAS))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="three settings only")
    args = parser.parse_args()
    reference = fetch_reference_ct()
    ct = load_ct(reference.ct_path, reference.labels_path, reference.label_names())
    results, seconds = {}, []
    print(f"{'spacing':>7} {'rot':>4} {'noise':>5} {'gamma':>5} {'px':>9} {'time s':>6}  accuracy / Dice per stage")
    for spacing, rotation, noise, gamma in sweep(args.quick):
        sim = simulate(ct, SimulationSettings(spacing_mm=spacing, rotation_deg=rotation, noise=noise, gamma=gamma))
        truth = sim.truth_masks["lung_mask_pa"]
        start = time.perf_counter()
        try:
            result = segment_lung_fields(sim.pa)
        except ValueError as exc:
            print(f"{spacing:7.2f} {rotation:4.0f} {noise:5.2f} {gamma:5.1f}  FAILED: {exc}")
            continue
        seconds.append((sim.pa.shape, time.perf_counter() - start))
        row = []
        for stage, mask in result.stages.items():
            pair = (scores.pixel_accuracy(mask, truth), scores.dice(mask, truth))
            results.setdefault(stage, []).append(pair)
            row.append(f"{stage} {pair[0]:.4f}/{pair[1]:.4f}")
        size = f"{sim.pa.shape[1]}x{sim.pa.shape[0]}"
        setting = f"{spacing:7.2f} {rotation:4.0f} {noise:5.2f} {gamma:5.1f} {size:>9}"
        print(f"{setting} {seconds[-1][1]:6.2f}  " + ", ".join(row))
    print("\nstage               paper acc   our acc mean (min)   our Dice mean (min)")
    for stage, pairs in results.items():
        accuracy, dice = np.array(pairs).T
        paper = f"{PAPER_ACCURACY[stage]:.4f}" if stage in PAPER_ACCURACY else "   -  "
        print(f"{stage:<20} {paper:>8}   {accuracy.mean():.4f} ({accuracy.min():.4f})      "
              f"{dice.mean():.4f} ({dice.min():.4f})")
    for shape, duration in seconds:
        if max(shape) >= 1000:
            print(f"time for a {shape[1]}x{shape[0]} px image: {duration:.2f} s")
            break
    print("targets: accuracy >= 0.985 and Dice >= 0.96 after refinement; under 0.5 s per 1024 px image")


if __name__ == "__main__":
    main()
