"""Benchmark of the lateral lung field (issue 3, beyond the paper): Dice and pixel accuracy against
``truth_masks['lung_mask_lateral']``, ours (with and without the PA field) vs the earlier
``lateral_border_points.lateral_lung_field``; optionally the 3D lung Dice end to end.

    OMP_NUM_THREADS=1 python Testing/benchmarks/benchmark_lateral_lung_field.py [--lungs3d N] [--quick]

Cases are simulated radiographs of the reference CT (spacing mm, rotation deg, noise). ``--lungs3d N``:
on the first N cases, ``lungs3d.reconstruct_lungs`` (support method, true PA field, interior points of
the rib stage from the true rib masks and lateral points) without a lateral field, with ours, and
with the true one.
"""

import argparse
import time

import numpy as np

from XrayRibLungReconLib.lateral_border_points import lateral_lung_field
from XrayRibLungReconLib.lateral_lung_field import segment_lateral_lung_field
from XrayRibLungReconLib.simulation import SimulationSettings, load_reference_ct, simulate

CASES = [(1.0, 0.0, 0.02), (1.4, 5.0, 0.02), (0.7, -5.0, 0.02), (1.4, -8.0, 0.03), (1.0, 8.0, 0.03),
         (0.7, 6.0, 0.03)]
QUICK = [(1.4, 5.0, 0.02)]


def dice_accuracy(mask: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    total = int(mask.sum()) + int(truth.sum())
    return (2.0 * int((mask & truth).sum()) / total if total else 1.0), float((mask == truth).mean())


def lungs3d_dice(sim, lateral_masks: dict) -> dict:
    """3D lung Dice (mean of both sides, final meshes) per lateral mask (None = without)."""
    from XrayRibLungReconLib import lungs3d
    from XrayRibLungReconLib.lateral_borders import lateral_borders
    from XrayRibLungReconLib.rib_cage import reconstruct_rib_cage
    from XrayRibLungReconLib.ribs import measure_ribs
    from XrayRibLungReconLib.scores import volume_scores

    cage = reconstruct_rib_cage(sim.rib_masks, measure_ribs(sim.rib_masks, sim.frame.spacing_mm),
                                lateral_borders(sim.lateral_points), sim.frame)
    points = cage.all_interior_points()
    v = sim.meta["labels_3d"]["voxel_mm"]
    out = {}
    for name, mask in lateral_masks.items():
        models = lungs3d.reconstruct_lungs(sim.truth_masks["lung_mask_pa"], points, sim.frame,
                                           options=lungs3d.LungOptions(method="support"), lateral_lung_mask=mask)
        out[name] = float(np.mean([volume_scores(models.meshes[side], sim.lungs_3d, v,
                                                 label=lungs3d.LUNG_LABELS[side])["dice"] for side in lungs3d.SIDES]))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one case")
    parser.add_argument("--lungs3d", type=int, default=0, help="3D lung Dice on the first N cases")
    args = parser.parse_args()
    ct = load_reference_ct()
    print(f"{'case':>18} {'ours+PA dice':>12} {'acc':>6} {'ours dice':>9} {'acc':>6} {'old dice':>8} {'acc':>6} "
          f"{'ours s':>7}", flush=True)
    rows, rows3d = [], []
    for number, (spacing, rotation, noise) in enumerate(QUICK if args.quick else CASES):
        case = f"{spacing:g}mm {rotation:+g}deg n{noise:g}"
        sim = simulate(ct, SimulationSettings(spacing_mm=spacing, rotation_deg=rotation, noise=noise))
        truth = sim.truth_masks["lung_mask_lateral"]
        start = time.perf_counter()
        ours_pa = segment_lateral_lung_field(sim.lateral.pixels, spacing, sim.truth_masks["lung_mask_pa"], sim.frame)
        seconds = time.perf_counter() - start
        ours = segment_lateral_lung_field(sim.lateral.pixels, spacing)
        old = lateral_lung_field(sim.lateral.pixels, spacing)
        scores = [*dice_accuracy(ours_pa, truth), *dice_accuracy(ours, truth), *dice_accuracy(old, truth)]
        rows.append(scores)
        print(f"{case:>18} {scores[0]:12.3f} {scores[1]:6.3f} {scores[2]:9.3f} {scores[3]:6.3f} {scores[4]:8.3f} "
              f"{scores[5]:6.3f} {seconds:7.2f}", flush=True)
        if number < args.lungs3d:
            dice = lungs3d_dice(sim, {"none": None, "ours+PA": ours_pa, "old": old, "truth": truth})
            rows3d.append((case, dice))
            print(f"{'':>18} 3D lung Dice (support, true PA field, rib stage): "
                  + ", ".join(f"{k} {v:.3f}" for k, v in dice.items()), flush=True)
    mean = np.mean(rows, axis=0)
    print(f"{'mean':>18} {mean[0]:12.3f} {mean[1]:6.3f} {mean[2]:9.3f} {mean[3]:6.3f} {mean[4]:8.3f} {mean[5]:6.3f}")
    if rows3d:
        keys = rows3d[0][1]
        print("3D lung Dice mean: " + ", ".join(f"{k} {np.mean([d[k] for _, d in rows3d]):.3f}" for k in keys))


if __name__ == "__main__":
    main()
