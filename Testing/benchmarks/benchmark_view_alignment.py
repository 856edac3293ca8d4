"""Benchmark of the lateral view's offset and scale estimated from the images.

    python Testing/benchmarks/benchmark_view_alignment.py [--quick]

Simulated pairs of the reference CT (spacings, rotations, noise); each lateral image is
also cut or padded at the top (a known offset) and rescaled (a known scale). Prints per
case the error of the estimated offset (mm) and scale, whether the fit was trusted and,
for the aligned pairs, whether a correction was (wrongly) applied.
"""

import argparse

import numpy as np
from scipy import ndimage

from XrayRibLungReconLib.simulation import SimulationSettings, load_reference_ct, simulate
from XrayRibLungReconLib.view_alignment import estimate_view_alignment

SWEEP = [(s, r, n, p) for s in (0.7, 1.4) for r in (0.0, -8.0, 8.0) for n, p in ((0.0, 0.0), (0.03, 0.0), (0.0, 2e4))]
QUICK = [(1.0, 0.0, 0.0, 0.0), (1.4, 8.0, 0.03, 0.0)]
PERTURBATIONS = [(0.0, 1.0), (25.0, 1.0), (-40.0, 1.0), (0.0, 1.06), (15.0, 0.94)]  # (offset mm, scale)


def perturbed(lateral: np.ndarray, spacing: float, offset_mm: float, scale: float) -> np.ndarray:
    """The lateral image as if exposed ``offset_mm`` lower (top rows cut) and shown at 1/``scale``."""
    image = ndimage.zoom(lateral, 1.0 / scale, order=1) if scale != 1.0 else lateral
    rows = int(round(offset_mm / spacing))
    return image[rows:] if rows > 0 else np.pad(image, ((-rows, 0), (0, 0)), mode="edge")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="two settings only")
    args = parser.parse_args()
    ct = load_reference_ct()
    print(f"{'spacing':>7} {'rot':>5} {'noise':>5} {'photons':>8} {'offset':>7} {'scale':>6} | {'off err mm':>10} "
          f"{'scale err':>9} {'corr':>7} {'trusted':>7} {'applied':>7}")
    offset_errors, scale_errors, false_corrections, untrusted, cases = [], [], 0, 0, 0
    for spacing, rotation, noise, photons in QUICK if args.quick else SWEEP:
        sim = simulate(ct, SimulationSettings(spacing_mm=spacing, rotation_deg=rotation, noise=noise, photons=photons))
        for offset_mm, scale in PERTURBATIONS:
            lateral = perturbed(sim.lateral.pixels, spacing, offset_mm, scale)
            fit = estimate_view_alignment(sim.pa.pixels, lateral, spacing)
            true_offset = int(round(offset_mm / spacing)) * spacing
            cases += 1
            untrusted += not fit.trusted
            applied = fit.trusted and fit.significant
            if offset_mm == 0.0 and scale == 1.0:
                false_corrections += applied
            if fit.trusted:
                offset_errors.append(abs(fit.offset_mm - true_offset))
                scale_errors.append(abs(fit.scale - scale))
            print(f"{spacing:7.2f} {rotation:5.1f} {noise:5.2f} {photons:8.0f} {offset_mm:7.1f} {scale:6.2f} | "
                  f"{fit.offset_mm - true_offset:10.2f} {fit.scale - scale:9.3f} {fit.correlation:7.4f} "
                  f"{str(fit.trusted):>7} {str(applied):>7}")
    print(f"\n{cases} cases: offset error mean {np.mean(offset_errors):.2f} mm, max {np.max(offset_errors):.2f} mm; "
          f"scale error mean {np.mean(scale_errors):.3f}, max {np.max(scale_errors):.3f} (trusted fits); "
          f"untrusted {untrusted}; corrections applied to aligned pairs {false_corrections}")


if __name__ == "__main__":
    main()
