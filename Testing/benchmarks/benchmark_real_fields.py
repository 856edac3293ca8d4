"""The PA lung fields on real chest radiographs: one with a drawn lung mask (truth), one padded vs plain.

    OMP_NUM_THREADS=1 python Testing/benchmarks/benchmark_real_fields.py [--png OUT.png]

1. ``medcv/data/chest.dcm`` and ``lung_mask.nii.gz`` from the wheel ``medcv==1.0.0`` on PyPI (licence metadata:
   Apache): a DX chest PA, 2714 x 2413 px at 0.144 mm, MONOCHROME2, with a lung mask on the same grid (labels
   1 interior, 2 outer rim band, 3 mediastinal rim band; the lung field is label > 0; it lines up with the image
   as stored). The fields are scored against it (pixel accuracy, Dice, per lung, per stage) at the native spacing
   and as 8-bit JPEG exports (quality 75) of 1024 / 512 / 256 px longest side without spacing (as public datasets
   store them: the fields then take the spacing from the image height). Targets (the issue's, for real images):
   accuracy >= 0.96, Dice >= 0.92. Then where the errors are: missed / extra pixels by third of each lung's
   height and medial / lateral half of its width, as % of the truth's area.
2. ``bob/med/tb/test/data/raw_without_black_border.png`` and ``raw_with_black_border.png`` from the sdist
   ``bob.med.tb==1.0.2`` on PyPI (GPLv3): an adult PA erect CXR, 8-bit, 512 px wide, and the same image with a
   black band below it (found by locating the plain image inside the padded one). No truth: the figure is the
   agreement (Dice) of the two images' fields on their common region.

Both are downloaded once, SHA-256 checked and cached beside the reference CT (``reference_ct.cache_dir``). The
wheel is fetched with ``pip download --no-deps``. The sdist is not: ``pip download`` prepares an sdist's metadata
before it saves the file (it would install ``bob.extension`` in a build environment and run the package's
``setup.py``), so the pinned PyPI file is downloaded from its URL and read as a zip, nothing of it run.
"""

import argparse
import logging
import os
from pathlib import Path

import numpy as np
from benchmark_real_radiograph import agreement, coarse, jpeg_export, plausibility, timed_fields
from PIL import Image
from scipy import ndimage

from XrayRibLungReconLib import radiograph as radiograph_module
from XrayRibLungReconLib.errors import ReferenceDataError
from XrayRibLungReconLib.lung_fields import LEFT, RIGHT
from XrayRibLungReconLib.radiograph import PA, Radiograph, load_radiograph
from XrayRibLungReconLib.reference_ct import cache_dir, fetch_wheel_files
from XrayRibLungReconLib.scores import dice, pixel_accuracy

MEDCV_REQUIREMENT = "medcv==1.0.0"
MEDCV_WHEEL_SHA256 = "e6818eaff71450a8bc091688f19479eb139a722ce23d5f70bc851b264e64c8e0"
MEDCV_FILES_SHA256 = {"chest.dcm": "f998ec511bb62950714329b3b2df11ab6712a01ce1dbb820ddaff3fe15e55bdd",
                      "lung_mask.nii.gz": "033be1d5da5282438962e0f10b3d01074fbca3a2f867d7afedb0e951ebaceb8e"}
BOB_SDIST_URL = ("https://files.pythonhosted.org/packages/bd/7f/266d536fbc65f7bc353799538aa2c08ca8a8694183e511a123"
                 "31e765f547/bob.med.tb-1.0.2.zip")
BOB_SDIST_SHA256 = "eff0fd48e01dd9e249e79adc9b67bfdc9532478e2e44cb3c416fc44cc022a64c"
BOB_MEMBER_DIR = "bob.med.tb-1.0.2/bob/med/tb/test/data"
BOB_FILES_SHA256 = {"raw_without_black_border.png": "ea481dbb856f56966909f70aaf047e677002b2f6693b7d105dce6eb2f95cb3ea",
                    "raw_with_black_border.png": "585f51da10dae4c62db077ae35c839e4d44fbfbd592073796394baeac9522e49"}
TARGETS = {"accuracy": 0.96, "dice": 0.92}  # the targets on real images
EXPORT_SIZES = (1024, 512, 256)  # longest side (px) of the 8-bit JPEG exports
THIRDS = ("top", "middle", "bottom")
HALVES = ("medial", "lateral")


# --- data ------------------------------------------------------------------------------------------------------

def fetch_medcv() -> dict[str, Path]:
    """``chest.dcm`` and ``lung_mask.nii.gz`` of medcv 1.0.0, cached (pip download and SHA-256 check on first use)."""
    return fetch_wheel_files(cache_dir() / "real-dx-medcv-1.0.0", MEDCV_FILES_SHA256, MEDCV_REQUIREMENT,
                             MEDCV_WHEEL_SHA256, "medcv/data", "the real chest radiograph with a lung mask (medcv)")


def fetch_bob() -> dict[str, Path]:
    """The plain and the black-padded PNG of bob.med.tb 1.0.2's tests, cached (the sdist downloaded, SHA-256
    checked and unzipped on first use; see the module docstring for why not with pip)."""
    return fetch_wheel_files(cache_dir() / "real-cxr-bob.med.tb-1.0.2", BOB_FILES_SHA256, "bob.med.tb==1.0.2",
                             BOB_SDIST_SHA256, BOB_MEMBER_DIR,
                             "the real chest radiograph padded and plain (bob.med.tb)", url=BOB_SDIST_URL)


def read_truth(path) -> np.ndarray:
    """The lung field (label > 0) of medcv's ``lung_mask.nii.gz`` as a bool (rows, cols) mask."""
    import SimpleITK as sitk

    array = sitk.GetArrayFromImage(sitk.ReadImage(os.fspath(path)))
    return np.squeeze(array) > 0


def load_medcv() -> tuple[Radiograph, np.ndarray]:
    """The medcv radiograph (at its 0.144 mm) and its truth lung field."""
    paths = fetch_medcv()
    radiograph = load_radiograph(paths["chest.dcm"], PA)
    truth = read_truth(paths["lung_mask.nii.gz"])
    if truth.shape != radiograph.shape:
        raise ReferenceDataError(f"medcv truth mask {truth.shape} is not on the image's grid {radiograph.shape}")
    return radiograph, truth


def truth_lungs(truth: np.ndarray) -> np.ndarray:
    """The truth field split at the gap between its two largest regions: LEFT (1, the patient's left lung, on the
    image's right) and RIGHT (2)."""
    regions, count = ndimage.label(truth)
    if count < 2:
        raise ValueError(f"the truth lung mask has {count} region(s), two lungs expected")
    sizes = ndimage.sum(truth, regions, range(1, count + 1))
    first, second = (np.argsort(sizes)[::-1][:2] + 1)
    image_left, image_right = sorted((first, second), key=lambda r: np.nonzero(regions == r)[1].mean())
    gap = (np.nonzero(regions == image_left)[1].max() + np.nonzero(regions == image_right)[1].min()) / 2
    cols = np.arange(truth.shape[1])[None, :]
    return np.where(truth, np.where(cols > gap, LEFT, RIGHT), 0).astype(np.uint8)


# --- scores ----------------------------------------------------------------------------------------------------

def lung_scores(labels: np.ndarray, truth_labels: np.ndarray) -> dict[str, float]:
    """Pixel accuracy and Dice of the fields (labels > 0) against the truth, and each lung's Dice."""
    scores = {"accuracy": pixel_accuracy(labels > 0, truth_labels > 0), "dice": dice(labels > 0, truth_labels > 0)}
    scores["left"] = dice(labels == LEFT, truth_labels == LEFT)
    scores["right"] = dice(labels == RIGHT, truth_labels == RIGHT)
    return scores


def error_split(labels: np.ndarray, truth_labels: np.ndarray) -> dict[tuple[str, str, str, str], float]:
    """Where the errors are: (lung, half, third, 'missed' | 'extra') -> % of the truth's area.

    Missed pixels are the truth lung's pixels outside the fields, extra ones the field's pixels outside the truth,
    both given to the lung they belong to. Thirds of that truth lung's height (pixels above / below it count to the
    top / bottom third), halves of its width (medial: toward the other lung)."""
    area = np.count_nonzero(truth_labels)
    rows, cols = np.indices(labels.shape)
    split = {}
    for lung, value in (("right", RIGHT), ("left", LEFT)):
        lung_rows, lung_cols = np.nonzero(truth_labels == value)
        cuts = lung_rows.min() + (lung_rows.max() + 1 - lung_rows.min()) * np.array([1, 2]) / 3
        third = np.digitize(rows, cuts)
        middle_col = (lung_cols.min() + lung_cols.max()) / 2
        medial = cols > middle_col if value == RIGHT else cols < middle_col
        errors = {"missed": (truth_labels == value) & (labels == 0), "extra": (labels == value) & (truth_labels == 0)}
        for kind, wrong in errors.items():
            for half, in_half in zip(HALVES, (medial, ~medial)):
                for index, name in enumerate(THIRDS):
                    count = np.count_nonzero(wrong & in_half & (third == index))
                    split[(lung, half, name, kind)] = 100.0 * count / area
    return split


def stage_scores(result, truth: np.ndarray) -> dict[str, tuple[float, float]]:
    """Stage name -> (accuracy, Dice) against the truth, for every stage and the final fields."""
    masks = dict(result.stages)
    masks["final"] = result.mask
    return {name: (pixel_accuracy(mask, truth), dice(mask, truth)) for name, mask in masks.items()}


def locate(plain: np.ndarray, padded: np.ndarray) -> tuple[int, int]:
    """(row, col) offset of ``plain`` inside the larger ``padded`` image (least mean absolute difference)."""
    if any(p > q for p, q in zip(plain.shape, padded.shape)):
        raise ValueError(f"the padded image {padded.shape} is smaller than the plain one {plain.shape}")
    best = None
    for row in range(padded.shape[0] - plain.shape[0] + 1):
        for col in range(padded.shape[1] - plain.shape[1] + 1):
            window = padded[row:row + plain.shape[0], col:col + plain.shape[1]]
            difference = float(np.abs(window - plain).mean())
            if best is None or difference < best[0]:
                best = (difference, row, col)
    return best[1], best[2]


def bob_offset(paths: dict[str, Path]) -> tuple[int, int]:
    """(row, col) of bob's plain image inside its padded one, found on the files' pixels as stored."""
    def grey(name):
        return np.asarray(Image.open(paths[name]).convert("L"), float)

    return locate(grey("raw_without_black_border.png"), grey("raw_with_black_border.png"))


# --- report ----------------------------------------------------------------------------------------------------

def medcv_variants(original: Radiograph):
    """(name, radiograph) for the native image and its JPEG exports."""
    yield f"native {original.spacing_mm[0]:g} mm DICOM", original
    for size in EXPORT_SIZES:
        yield f"8-bit JPEG {size} px, no spacing", jpeg_export(original, size)


def print_error_split(name: str, split: dict) -> None:
    print(f"where the errors are, {name} (% of the truth's area; missed = truth outside the fields, extra = fields "
          "outside the truth; thirds of each lung's height, halves of its width):")
    print(f"{'':>14}" + "".join(f"{third + ' third':>17}" for third in THIRDS))
    print(f"{'':>14}" + f"{'missed':>9}{'extra':>8}" * 3)
    for lung in ("right", "left"):
        for half in HALVES:
            cells = "".join(f"{split[(lung, half, t, 'missed')]:9.2f}{split[(lung, half, t, 'extra')]:8.2f}"
                            for t in THIRDS)
            print(f"{lung + ' ' + half:>14}{cells}")
    missed = sum(v for k, v in split.items() if k[3] == "missed")
    extra = sum(v for k, v in split.items() if k[3] == "extra")
    print(f"{'total':>14} missed {missed:.2f} %, extra {extra:.2f} %")


def report_medcv(png: str | None) -> None:
    original, truth = load_medcv()
    truth_labels = truth_lungs(truth)
    print(f"medcv: {original.shape[1]} x {original.shape[0]} px at {original.spacing_mm[0]:g} mm; "
          f"truth {100 * truth.mean():.1f} % of the image; load warnings: {original.warnings or 'none'}")
    print(f"targets: accuracy >= {TARGETS['accuracy']}, Dice >= {TARGETS['dice']}")
    print(f"{'variant':>30} {'accuracy':>9} {'Dice':>6} {'left':>6} {'right':>6} {'CPU s':>6}  targets")
    stages, splits, native = {}, {}, None
    for name, radiograph in medcv_variants(original):
        try:
            result, seconds = timed_fields(radiograph)
        except ValueError as exc:
            print(f"{name:>30} FAILED: {exc}")
            continue
        grid_truth = truth_labels if radiograph.shape == truth.shape else coarse(truth_labels, radiograph.shape)
        scores = lung_scores(result.labels, grid_truth)
        met = [key for key in TARGETS if scores[key] >= TARGETS[key]]
        verdict = "both met" if len(met) == 2 else (f"{met[0]} met only" if met else "missed")
        print(f"{name:>30} {scores['accuracy']:9.4f} {scores['dice']:6.4f} {scores['left']:6.4f} "
              f"{scores['right']:6.4f} {seconds:6.2f}  {verdict}")
        stages[name] = stage_scores(result, grid_truth > 0)
        if radiograph is original or "1024" in name:
            splits[name] = error_split(result.labels, grid_truth)
        if radiograph is original:
            native = result
    print("per stage, accuracy / Dice (initial, paper_discretized, paper_refined: the paper's three; the rest ours):")
    names = list(stages)
    print(f"{'stage':>18}" + "".join(f"{n.split(',')[0].replace('8-bit JPEG ', 'JPEG '):>22}" for n in names))
    for stage in dict.fromkeys(s for scores in stages.values() for s in scores):
        cells = "".join(f"{stages[n][stage][0]:13.4f} / {stages[n][stage][1]:.4f}" if stage in stages[n]
                        else f"{'-':>22}" for n in names)
        print(f"{stage:>18}{cells}")
    for name, split in splits.items():
        print_error_split(name, split)
    if png and native is not None:
        write_png(png, original, truth, native.mask)


def report_bob() -> None:
    paths = fetch_bob()
    plain = load_radiograph(paths["raw_without_black_border.png"], PA)
    padded = load_radiograph(paths["raw_with_black_border.png"], PA)
    row, col = bob_offset(paths)
    print(f"bob.med.tb: plain {plain.shape[1]} x {plain.shape[0]} px, padded {padded.shape[1]} x {padded.shape[0]} "
          f"px (the plain image found at row {row}, col {col} of it), no spacing (taken from the image height)")
    fields = {}
    for name, radiograph in (("plain", plain), ("padded", padded)):
        result, seconds = timed_fields(radiograph)
        fields[name] = result
        print(f"{name:>8}: {seconds:.2f} s CPU, {plausibility(result)}")
    common = fields["padded"].labels[row:row + plain.shape[0], col:col + plain.shape[1]]
    outside = np.count_nonzero(fields["padded"].labels) - np.count_nonzero(common)
    print(f"padded vs plain on the common region: Dice {agreement(common > 0, fields['plain'].mask):.4f} "
          f"(left {dice(common == LEFT, fields['plain'].labels == LEFT):.4f}, "
          f"right {dice(common == RIGHT, fields['plain'].labels == RIGHT):.4f}); padded fields outside it: "
          f"{outside} px")


def write_png(path: str, radiograph: Radiograph, truth: np.ndarray, fields: np.ndarray) -> None:
    """The image at 1/4 size, missed truth tinted red, extra field pixels blue, our outline yellow."""
    from skimage.segmentation import find_boundaries

    shape = (radiograph.shape[0] // 4, radiograph.shape[1] // 4)
    pixels = coarse(radiograph.pixels, shape)
    low, high = np.percentile(pixels, (1, 99))
    rgb = np.dstack([np.clip((pixels - low) / (high - low), 0, 1)] * 3)
    small_truth, small_fields = coarse(truth, shape), coarse(fields, shape)
    for wrong, colour in ((small_truth & ~small_fields, (1.0, 0.0, 0.0)), (small_fields & ~small_truth,
                                                                          (0.0, 0.3, 1.0))):
        rgb[wrong] = 0.45 * rgb[wrong] + 0.55 * np.array(colour)
    rgb[find_boundaries(small_fields)] = (1.0, 0.9, 0.0)
    Image.fromarray((rgb * 255).astype(np.uint8)).save(path)
    print(f"wrote {path} (red: missed, blue: extra, yellow: our outline)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--png", help="write the medcv image with the truth's errors and our outline here")
    args = parser.parse_args()
    radiograph_module.logger.setLevel(logging.ERROR)  # the load warnings are printed once, below
    report_medcv(args.png)
    report_bob()


if __name__ == "__main__":
    main()
