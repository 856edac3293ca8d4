"""Benchmark of other patients' sizes and proportions: the reference CT scaled per axis.

    OMP_NUM_THREADS=1 python Testing/benchmarks/benchmark_patient_shapes.py [--quick]

We have one CT, so every default was chosen on one patient. This benchmark makes other chests out of it:
the CT's voxel spacing scaled along S (height), R (width) and A (depth), e.g. 0.65 in all three for a
child, 1.12 tall and 0.92 wide for a tall, narrow adult. The scaled CT is simulated (1 mm, no rotation)
and every stage is scored against its own truth, per shape:

- **lung fields** (``segment_lung_fields``): pixel accuracy / Dice;
- **ribs from clicks** (``segment_ribs``, the careful seeds jittered by 3 mm, 3 draws): mean Dice in the
  lung fields, as ``benchmark_ribs.py``; ``chest`` is the ``chest_size.chest_scale`` measured on the fields;
- **lungs from the true 2D inputs** (true masks and points, true lateral field): Dice / mean surface
  distance (mm) / volume error (%);
- **lungs with nothing clicked** (``pipeline.reconstruct`` on the two images alone): Dice / volume error,
  and the number of ribs found.

Scaling a CT changes the shapes but not the anatomy's variety: these are not other patients, only a test
that nothing is tied to the reference's size and proportions.
"""

import argparse
import time
from dataclasses import replace

import numpy as np
from benchmark_lungs3d import lung_scores, rib_stage  # same folder
from benchmark_ribs import jittered, rib_dice

from XrayRibLungReconLib import lungs3d, scores
from XrayRibLungReconLib.chest_size import chest_scale
from XrayRibLungReconLib.lung_fields import segment_lung_fields
from XrayRibLungReconLib.pipeline import ReconstructionInputs, ReconstructionOptions, reconstruct
from XrayRibLungReconLib.rib_segmentation import segment_ribs
from XrayRibLungReconLib.simulation import SimulationSettings, load_reference_ct, simulate

SHAPES = {  # name: scale of the CT along (S, R, A)
    "reference": (1.0, 1.0, 1.0),
    "child 0.65": (0.65, 0.65, 0.65),
    "small 0.8": (0.8, 0.8, 0.8),
    "large 1.15": (1.15, 1.15, 1.15),
    "tall narrow": (1.12, 0.92, 1.0),
    "wide shallow": (1.0, 1.12, 0.88),
    "barrel": (0.95, 1.0, 1.18),
}
QUICK = ("reference", "small 0.8")
JITTER_DRAWS = 3


def scaled_simulation(ct, scale):
    return simulate(replace(ct, spacing_mm=tuple(s * k for s, k in zip(ct.spacing_mm, scale))),
                    SimulationSettings(spacing_mm=1.0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="two shapes")
    args = parser.parse_args()
    ct = load_reference_ct()
    rows = []
    print(f"{'shape':>13} {'S R A':>15} | {'fields acc/Dice':>16} | {'chest h/w':>10} {'ribs Dice':>9} | "
          f"{'true inputs Dice/msd/vol':>25} | {'nothing clicked Dice/vol ribs':>29} | time s")
    for name, scale in SHAPES.items():
        if args.quick and name not in QUICK:
            continue
        start = time.perf_counter()
        sim = scaled_simulation(ct, scale)
        spacing, truth = sim.frame.spacing_mm, sim.truth_masks
        fields = segment_lung_fields(sim.pa).mask
        field_scores = (scores.pixel_accuracy(fields, truth["lung_mask_pa"]),
                        scores.dice(fields, truth["lung_mask_pa"]))
        chest = chest_scale(fields, spacing)
        rng = np.random.default_rng(0)
        ribs = np.mean([rib_dice(segment_ribs(sim.pa.pixels, spacing, jittered(sim.rib_seeds, spacing, rng),
                                              lung_mask=fields), sim.rib_masks, truth["lung_mask_pa"], spacing)[0]
                        for _ in range(JITTER_DRAWS)])
        cage = rib_stage(sim, sim.rib_masks)
        models = lungs3d.reconstruct_lungs(truth["lung_mask_pa"], cage.all_interior_points(), sim.frame,
                                           lateral_lung_mask=truth["lung_mask_lateral"], rotation=cage.rotation)
        true_inputs = lung_scores(models.meshes, sim)
        result = reconstruct(sim.pa, sim.lateral, ReconstructionInputs(), ReconstructionOptions(volume=False))
        automatic = lung_scores(result.lungs.meshes, sim)
        rows.append((field_scores, ribs, true_inputs, automatic))
        print(f"{name:>13} {' '.join(f'{k:.2f}' for k in scale):>15} | {field_scores[0]:.4f} / {field_scores[1]:.3f} | "
              f"{chest.height:.2f}/{chest.width:.2f} {ribs:9.3f} | {true_inputs['dice']:.3f} / "
              f"{true_inputs['msd']:.2f} / {true_inputs['vol_err']:+5.1f} % | {automatic['dice']:.3f} / "
              f"{automatic['vol_err']:+5.1f} % "
              f"{len(result.rib_cage.meshes):3d} ribs | {time.perf_counter() - start:.0f}", flush=True)
    fields, ribs, true_inputs, automatic = zip(*rows)
    print(f"\nmean over {len(rows)} shapes (worst): lung fields {np.mean([f[0] for f in fields]):.4f} / "
          f"{np.mean([f[1] for f in fields]):.3f} ({min(f[1] for f in fields):.3f}); rib Dice {np.mean(ribs):.3f} "
          f"({min(ribs):.3f}); true-input lungs Dice {np.mean([t['dice'] for t in true_inputs]):.3f} "
          f"({min(t['dice'] for t in true_inputs):.3f}), msd {np.mean([t['msd'] for t in true_inputs]):.2f} mm "
          f"({max(t['msd'] for t in true_inputs):.2f}), "
          f"|vol| {np.mean([abs(t['vol_err']) for t in true_inputs]):.1f} % "
          f"({max(abs(t['vol_err']) for t in true_inputs):.1f}); nothing clicked Dice "
          f"{np.mean([a['dice'] for a in automatic]):.3f} ({min(a['dice'] for a in automatic):.3f}), |vol| "
          f"{np.mean([abs(a['vol_err']) for a in automatic]):.1f} % ({max(abs(a['vol_err']) for a in automatic):.1f})")


if __name__ == "__main__":
    main()
