"""Benchmark of radiograph simulation: time, peak memory and truth figures per setting.

    python Testing/benchmarks/benchmark_simulation.py [--quick]

Prints one row per (spacing, rotation, noise) setting of the sweep that the stage
benchmarks use: detector size, seconds, peak resident memory of the process, the
share of the PA image that is lung field (radiologist's and any lung on the ray), the
share of the lung volume hidden from the PA lung field, and how many ribs were found.
"""

import argparse
import resource
import time

from XrayRibLungReconLib.reference_ct import fetch_reference_ct
from XrayRibLungReconLib.simulation import SimulationSettings, load_ct, simulate

SWEEP = [(s, r, n) for s in (0.35, 0.7, 1.4) for r in (0.0, 10.0) for n in (0.0, 0.02)]
QUICK = [(0.7, 0.0, 0.0), (1.4, 10.0, 0.02)]


def peak_memory_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="two settings only")
    args = parser.parse_args()
    reference = fetch_reference_ct()
    start = time.perf_counter()
    ct = load_ct(reference.ct_path, reference.labels_path, reference.label_names())
    print(f"load CT {ct.hu.shape} voxels of {ct.spacing_mm} mm: {time.perf_counter() - start:.1f} s")
    print(f"{'spacing':>8} {'rot':>5} {'noise':>5} {'PA px':>11} {'time s':>7} {'peak MB':>8} "
          f"{'field %':>8} {'any %':>6} {'hidden %':>9} {'ribs':>5}")
    for spacing, rotation, noise in QUICK if args.quick else SWEEP:
        settings = SimulationSettings(spacing_mm=spacing, rotation_deg=rotation, noise=noise)
        start = time.perf_counter()
        result = simulate(ct, settings)
        seconds = time.perf_counter() - start
        masks = result.truth_masks
        size = f"{result.pa.shape[1]}x{result.pa.shape[0]}"
        print(f"{spacing:8.2f} {rotation:5.0f} {noise:5.2f} {size:>11} "
              f"{seconds:7.2f} {peak_memory_mb():8.0f} {100 * masks['lung_mask_pa'].mean():8.1f} "
              f"{100 * masks['lung_mask_pa_any'].mean():6.1f} {100 * result.meta['lung_fraction_hidden_on_pa']:9.1f} "
              f"{len(result.rib_masks):5d}")


if __name__ == "__main__":
    main()
