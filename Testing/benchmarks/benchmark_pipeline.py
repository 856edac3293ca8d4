"""Benchmark of the whole pipeline: end-to-end time and peak memory of ``reconstruct``.

    python Testing/benchmarks/benchmark_pipeline.py

A simulated pair of the reference CT at 0.7 mm (about 512 px wide) and the same pair
resampled to 0.175 mm (about 2048 px), each reconstructed in a fresh process by the
command line with the careful user's rib seeds and lateral points. Prints the time of
every stage (``summary.json``), the wall time of the command and its peak memory. The
2048 px pair is worked on at ``ReconstructionOptions.finest_spacing_mm`` (0.5 mm; the PA px column
shows the frame), as any pair finer than that is.
"""

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from XrayRibLungReconLib.radiograph import Radiograph, save_radiograph
from XrayRibLungReconLib.simulation import SimulationSettings, load_reference_ct, simulate, write_simulation

CASES = (("512 px", 1), ("2048 px", 4))  # (name, upsampling factor of the 0.7 mm pair)


def upsampled(image: Radiograph, factor: int) -> Radiograph:
    from XrayRibLungReconLib.geometry import resample_image

    spacing = image.spacing_mm[0] / factor
    pixels = resample_image(image.pixels, image.spacing_mm, (spacing, spacing))
    return Radiograph(pixels, (spacing, spacing), image.view, f"{image.source} x{factor}")


def run_case(folder: Path, out: Path) -> dict:
    command = ["/usr/bin/time", "-f", "%M", sys.executable, "-m", "XrayRibLungReconLib.cli", "--quiet", "reconstruct",
               "--pa", str(folder / "pa.nrrd"), "--lateral", str(folder / "lateral.nrrd"),
               "--rib-seeds", str(folder / "truth" / "rib_seeds.mrk.json"),
               "--lateral-points", str(folder / "truth" / "lateral_points.mrk.json"), "--out", str(out)]
    start = time.perf_counter()
    finished = subprocess.run(command, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if finished.returncode != 0:
        raise SystemExit(f"reconstruct failed: {finished.stderr.strip()}")
    peak_mb = int(finished.stderr.strip().splitlines()[-1]) / 1024.0
    summary = json.loads((out / "summary.json").read_text())
    return {"wall_s": wall, "peak_mb": peak_mb, "timings": summary["timings_s"], "shape": summary["frame"]["pa_shape"]}


def main() -> None:
    simulation = simulate(load_reference_ct(), SimulationSettings(spacing_mm=0.7))
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "base"
        write_simulation(simulation, base)
        rows = []
        for name, factor in CASES:
            folder = base if factor == 1 else Path(tmp) / name.replace(" ", "")
            if factor != 1:
                write_simulation(simulation, folder)  # the truth points are in RAS: valid at any spacing
                for view, image in (("pa", simulation.pa), ("lateral", simulation.lateral)):
                    save_radiograph(folder / f"{view}.nrrd", upsampled(image, factor))
            rows.append((name, run_case(folder, Path(tmp) / f"out-{factor}")))
    stages = list(rows[0][1]["timings"])
    print(f"{'pair':>8} {'PA px':>11} " + " ".join(f"{s[:10]:>10}" for s in stages) + f" {'wall s':>7} {'peak MB':>8}")
    for name, row in rows:
        shape = f"{row['shape'][1]} x {row['shape'][0]}"
        print(f"{name:>8} {shape:>11} " + " ".join(f"{row['timings'][s]:10.2f}" for s in stages)
              + f" {row['wall_s']:7.1f} {row['peak_mb']:8.0f}")


if __name__ == "__main__":
    main()
