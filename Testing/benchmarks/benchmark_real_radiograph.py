"""Consistency of the PA stages on a real chest radiograph (no truth drawn for it).

    OMP_NUM_THREADS=1 python Testing/benchmarks/benchmark_real_radiograph.py [--png OUT.png]

The image is David Clunie's public DICOM test image RG1 (a computed radiograph of the chest, PA,
1841 x 1955 px, MONOCHROME1, with lung nodules/masses, a bright band along its top edge and PixelSpacing
stored as 0): ``RG1_UNCR.dcm`` and its lossy JPEG 2000 copy ``RG1_J2KI.dcm`` from the MIT-licensed wheel
``pydicom-data==1.0.0`` on PyPI, downloaded once with pip and cached (SHA-256 checked) beside the
reference CT. Its real spacing is not recorded; 0.2 mm is assumed (the chest then measures 37 cm across).

There is no truth, so the figures are agreements (Dice) of the lung fields with themselves under changes a
real image goes through: resampling (0.4 / 0.7 / 1.4 mm, compared at the coarser grid), lossy JPEG 2000
(the file's own copy), an 8-bit JPEG export at 1024 px (quality 75, no spacing, as public datasets store
them), the image mirrored (the mask mirrored back) and stored inverted (read with ``invert``). Plus
plausibility: the fields' distance from the image edges (a field touching the top band is a leak), holes,
areas, time, and the automatic rib seeds (labels) at each spacing.
"""

import argparse
import io
import logging
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image
from scipy import ndimage

from XrayRibLungReconLib import radiograph as radiograph_module
from XrayRibLungReconLib.lung_fields import segment_lung_fields
from XrayRibLungReconLib.radiograph import PA, Radiograph, load_radiograph
from XrayRibLungReconLib.reference_ct import cache_dir, fetch_wheel_files
from XrayRibLungReconLib.rib_segmentation import propose_rib_seeds
from XrayRibLungReconLib.scores import dice

REQUIREMENT = "pydicom-data==1.0.0"
WHEEL_SHA256 = "622ac97265f1d91f76b5120b5bd6eb0f57737c392ef863b72c71779c91e33637"
FILES_SHA256 = {"RG1_UNCR.dcm": "946f28f48b9fbf360196a9b835c8fce83b0c654bf85a5107663c8a61df02e498",
                "RG1_J2KI.dcm": "744d01372fdda4e21b507bb7f97329065de961f4f263342079b369b430064d65"}
ASSUMED_SPACING_MM = 0.2


def fetch_rg1() -> dict[str, Path]:
    """The two RG1 files, cached (downloaded with pip and checked by SHA-256 on first use)."""
    return fetch_wheel_files(cache_dir() / "real-cr-pydicom-data-1.0.0", FILES_SHA256, REQUIREMENT, WHEEL_SHA256,
                             "data_store/data", "the real chest radiograph RG1")


def coarse(mask: np.ndarray, shape) -> np.ndarray:
    """A mask resampled (nearest pixel centre) to ``shape`` covering the same extent."""
    rows = ((np.arange(shape[0]) + 0.5) * mask.shape[0] / shape[0]).astype(int)
    cols = ((np.arange(shape[1]) + 0.5) * mask.shape[1] / shape[1]).astype(int)
    return mask[np.ix_(rows, cols)]


def agreement(a: np.ndarray, b: np.ndarray) -> float:
    """Dice of two lung masks of possibly different sizes, at the coarser one's grid."""
    if a.size > b.size:
        a = coarse(a, b.shape)
    elif b.size > a.size:
        b = coarse(b, a.shape)
    return dice(a, b)


def timed_fields(radiograph: Radiograph):
    """The lung fields and their CPU time (s)."""
    start = time.process_time()
    result = segment_lung_fields(radiograph)
    return result, time.process_time() - start


def plausibility(result) -> str:
    """The fields' distance from the image's edges (% of its height/width: a field at the top band is a leak),
    holes (px) and the left lung's area over the right's."""
    labels = result.labels
    rows, cols = np.nonzero(labels)
    height, width = labels.shape
    edges = [100 * rows.min() / height, 100 * (height - 1 - rows.max()) / height, 100 * cols.min() / width,
             100 * (width - 1 - cols.max()) / width]
    holes = sum(int((ndimage.binary_fill_holes(labels == v) & (labels != v)).sum()) for v in (1, 2))
    ratio = (labels == 1).sum() / max((labels == 2).sum(), 1)
    return (f"edges top/bottom/left/right {' / '.join(f'{e:.1f}' for e in edges)} %, holes {holes} px, "
            f"left/right area {ratio:.2f}")


def jpeg_export(radiograph: Radiograph, size: int = 1024, quality: int = 75) -> Radiograph:
    """The image as public datasets store it: 8-bit, longest side ``size`` px, JPEG, no spacing."""
    pixels = radiograph.pixels
    low, high = np.percentile(pixels, (0.5, 99.5))
    grey = (np.clip((pixels - low) / (high - low), 0, 1) * 255).astype(np.uint8)
    image = Image.fromarray(grey)
    scale = size / max(image.size)
    image = image.resize((round(image.size[0] * scale), round(image.size[1] * scale)), Image.LANCZOS)
    buffer = io.BytesIO()
    image.save(buffer, "JPEG", quality=quality)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "rg1.jpg"
        path.write_bytes(buffer.getvalue())
        return load_radiograph(path, PA)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--png", help="write the lung fields drawn on the image here")
    args = parser.parse_args()
    radiograph_module.logger.setLevel(logging.ERROR)  # the load warnings are printed once, below
    paths = fetch_rg1()
    original = load_radiograph(paths["RG1_UNCR.dcm"], PA, spacing_mm=ASSUMED_SPACING_MM)
    print(f"RG1: {original.shape[1]} x {original.shape[0]} px at an assumed {ASSUMED_SPACING_MM} mm; "
          f"load warnings: {original.warnings or 'none'}")
    base, seconds = timed_fields(original)
    print(f"{'variant':>34} {'Dice vs 0.2 mm':>15} {'CPU s':>6}  plausibility")
    print(f"{'as stored (0.2 mm)':>34} {1.0:15.3f} {seconds:6.2f}  {plausibility(base)}")
    variants = []
    for spacing in (0.4, 0.7, 1.4):
        variants.append((f"resampled to {spacing} mm", original.resampled(spacing), False))
    lossy = load_radiograph(paths["RG1_J2KI.dcm"], PA, spacing_mm=ASSUMED_SPACING_MM)
    variants.append(("lossy JPEG 2000 (RG1_J2KI)", lossy, False))
    variants.append(("8-bit JPEG, 1024 px, no spacing", jpeg_export(original), False))
    variants.append(("mirrored (mask mirrored back) *", original.mirrored(), True))
    stored_inverted = Radiograph(original.pixels.max() - original.pixels, original.spacing_mm, PA, "inverted")
    variants.append(("stored inverted, read with invert", stored_inverted.inverted(), False))
    dices = []
    for name, radiograph, mirrored in variants:
        try:
            result, seconds = timed_fields(radiograph)
        except ValueError as exc:
            print(f"{name:>34} FAILED: {exc}")
            continue
        mask = result.mask[:, ::-1] if mirrored else result.mask
        score = agreement(base.mask, mask)
        if not mirrored:
            dices.append(score)
        print(f"{name:>34} {score:15.3f} {seconds:6.2f}  {plausibility(result)}")
    print(f"agreement: mean Dice {np.mean(dices):.3f}, worst {min(dices):.3f} over {len(dices)} variants (* not "
          "counted: the heart's and the mediastinum's priors are side-specific, a mirrored chest is not expected "
          "to give the mirrored fields)")
    for spacing in (0.4, 0.7, 1.4):
        radiograph = original.resampled(spacing)
        fields = segment_lung_fields(radiograph)
        seeds = propose_rib_seeds(radiograph.pixels, spacing, fields.mask)
        print(f"automatic rib seeds at {spacing} mm: {' '.join(sorted(seeds, key=lambda s: (s[0], int(s[1:]))))}")
    if args.png:
        from skimage.segmentation import find_boundaries

        pixels = original.resampled(0.7).pixels
        low, high = np.percentile(pixels, (1, 99))
        rgb = np.dstack([np.clip((pixels - low) / (high - low), 0, 1)] * 3)
        outline = ndimage.binary_dilation(find_boundaries(coarse(base.mask, pixels.shape)), iterations=1)
        rgb[outline] = (1.0, 0.3, 0.0)
        Image.fromarray((rgb * 255).astype(np.uint8)).save(args.png)
        print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
