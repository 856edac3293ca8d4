"""Regenerate the sample pair from the reference CT (run from the repository root).

    python Resources/SampleData/make_sample_data.py

Simulates a PA + lateral pair at 0.7 mm (``xrayriblungrecon simulate``) and keeps the
two radiographs (NRRD, spacing in the file), ``meta.json``, the 2D truth masks and
points, and the thumbnails Slicer's Sample Data module shows. The 3D truth volumes are
left out to keep the repository small; ``simulate`` writes them.
"""

import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

from XrayRibLungReconLib.cli import main

HERE = Path(__file__).resolve().parent
KEEP = [
    "meta.json", "truth/rib_cage_lateral.png", "truth/lung_mask_pa.png", "truth/lung_mask_pa_any.png",
    "truth/lung_mask_pa_left.png", "truth/lung_mask_pa_right.png", "truth/lung_mask_lateral.png",
    "truth/lung_mask_lateral_any.png", "truth/lateral_points.mrk.json", "truth/lateral_points.csv",
    "truth/rib_seeds.mrk.json", "truth/rib_seeds.csv",
]


def thumbnail(png: Path, target: Path) -> None:
    with Image.open(png) as image:
        pixels = np.array(image).astype(np.float64)
    grey = Image.fromarray(np.uint8(255 * pixels / pixels.max()))
    grey.thumbnail((260, 280))
    canvas = Image.new("L", (260, 280), 0)
    canvas.paste(grey, ((260 - grey.width) // 2, (280 - grey.height) // 2))
    canvas.save(target)


def make(spacing_mm: float = 0.7) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        if main(["--quiet", "simulate", "--out", str(out), "--spacing", str(spacing_mm)]) != 0:
            sys.exit("simulation failed")
        shutil.copy(out / "pa.nrrd", HERE / "XrayRibLungRecon-PA.nrrd")
        shutil.copy(out / "lateral.nrrd", HERE / "XrayRibLungRecon-Lateral.nrrd")
        for name in KEEP:
            (HERE / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(out / name, HERE / name)
        thumbnail(out / "pa.png", HERE / "XrayRibLungRecon-PA.png")
        thumbnail(out / "lateral.png", HERE / "XrayRibLungRecon-Lateral.png")
        ribs = HERE / "truth" / "ribs"
        shutil.rmtree(ribs, ignore_errors=True)
        shutil.copytree(out / "truth" / "ribs", ribs)


if __name__ == "__main__":
    make()
