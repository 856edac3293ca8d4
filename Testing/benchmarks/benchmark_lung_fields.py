"""Benchmark of PA lung-field segmentation against the simulated truth, stage by stage.

    python Testing/benchmarks/benchmark_lung_fields.py [--quick] [--exact]

Simulates PA radiographs of the reference CT over a sweep of detector spacings
(0.35-1.4 mm), patient rotations, noise and display contrast curves, segments the
lung fields and scores every stage against ``lung_mask_pa`` (the lung field a
radiologist draws): pixel accuracy and Dice, with the source paper's accuracies
beside ours, the time per image, the final scores per contrast curve, spacing and
rotation, the final error by boundary part (apex, lateral wall, medial upper, heart border,
diaphragm: FP / FN shares and signed distance in mm), how much of the error lies in the truth's label notches
and below the visible left dome (``print_truth_artefacts``), and whether refinement ever lowered a score.
Last, the **real-style exports**:
the 0.7 mm simulations (each rotation, display gamma 1.3) saved as 8-bit JPEGs without
spacing, 256/512/1024 px high, plain (quality 90), with a 4 % dark border (quality 75), a
burned-in white text label (quality 60) or a saturated 5 % frame with a marker (quality 75),
loaded as a user's file would be and scored
against the truth resized to the export (nearest neighbour). These are not real radiographs.

The projection is the slow part and depends only on spacing and rotation, so by
default the CT is projected once per (spacing, rotation) at gamma 1 without noise and
the contrast curves and noise are applied to that image with the simulator's own
display formula (``simulation.display_radiograph``: ``(L / L_full) ** gamma + noise``,
the same seed); this differs from a direct simulation only by the 16-bit rounding of
the gamma-1 image. ``--exact`` simulates every setting directly instead (slower).
"""

import argparse
import itertools
import logging
import tempfile
import time
from pathlib import Path

import numpy as np

from XrayRibLungReconLib import scores
from XrayRibLungReconLib.lung_fields import segment_lung_fields
from XrayRibLungReconLib.radiograph import PA, Radiograph, load_radiograph
from XrayRibLungReconLib.simulation import SimulationSettings, load_reference_ct, simulate

PAPER_ACCURACY = {"initial": 0.9376, "paper_discretized": 0.9363, "paper_refined": 0.9428}
SPACINGS = (0.35, 0.7, 1.4)
ROTATIONS = (-8.0, 0.0, 8.0)
NOISE = (0.0, 0.03)
GAMMAS = (0.8, 1.3, 2.0)
FULL_SCALE = 60000.0  # simulation.display_radiograph's full-scale value


def sweep(quick: bool):
    if quick:
        return [(0.7, 0.0, 0.0, 1.3), (1.4, 8.0, 0.03, 2.0), (0.35, -8.0, 0.03, 0.8)]
    return list(itertools.product(SPACINGS, ROTATIONS, NOISE, GAMMAS))


def displayed(linear: Radiograph, noise: float, gamma: float, seed: int = 0) -> Radiograph:
    """The gamma-1, noise-free simulated PA shown with another contrast curve and noise, as the simulator does."""
    rng = np.random.default_rng(seed)
    shown = (linear.pixels.astype(np.float64) / FULL_SCALE) ** gamma
    if noise > 0:
        shown = shown + rng.normal(0.0, noise, shown.shape)
    pixels = np.round(np.clip(shown, 0.0, 1.0) * FULL_SCALE).astype(np.uint16)
    return Radiograph(pixels, linear.spacing_mm, linear.view, linear.source, list(linear.warnings))


def truth_sides(sim) -> dict[str, np.ndarray]:
    """The truth lung fields of a simulation: 'both' (``lung_mask_pa``), 'left' and 'right'."""
    return {"both": sim.truth_masks["lung_mask_pa"], "left": sim.truth_masks["lung_mask_pa_left"],
            "right": sim.truth_masks["lung_mask_pa_right"]}


BOUNDARY_PARTS = ("apex", "lateral wall", "medial upper", "heart border", "diaphragm")


def boundary_parts(side_truth: np.ndarray, side: str, spacing_mm: float) -> np.ndarray:
    """Each boundary pixel of one truth lung field labelled with its part (index into ``BOUNDARY_PARTS``,
    -1 elsewhere), from its outward normal (the truth smoothed 3 mm): medial (toward the image centre)
    above / below the field's mid-height, lateral, up or down."""
    from scipy import ndimage

    boundary = side_truth & ~ndimage.binary_erosion(side_truth)
    grad_r, grad_c = np.gradient(ndimage.gaussian_filter(side_truth.astype(float), 3.0 / spacing_mm))
    length = np.hypot(grad_r, grad_c) + 1e-9
    rows, cols = np.nonzero(boundary)
    toward_centre = -grad_c[rows, cols] / length[rows, cols] * (-1.0 if side == "left" else 1.0)
    downward = -grad_r[rows, cols] / length[rows, cols]
    span = np.flatnonzero(side_truth.any(axis=1))
    upper = rows < 0.5 * (span[0] + span[-1])
    part = np.where(toward_centre > 0.6, np.where(upper, 2, 3), np.where(toward_centre < -0.6, 1,
                    np.where(downward < 0, 0, 4)))
    labels = np.full(side_truth.shape, -1)
    labels[rows, cols] = part
    return labels


def part_errors(labels: np.ndarray, sides: dict, spacing_mm: float) -> dict:
    """Per (side, part): the share of the image wrongly inside ours (FP) and wrongly outside (FN), each error
    pixel given to the part of its nearest truth boundary pixel, and the signed distance (mm, + = ours
    outside the truth) of our border at the part's truth boundary pixels, mean and mean absolute."""
    from scipy import ndimage

    from XrayRibLungReconLib.lung_fields import LEFT, RIGHT

    out = {}
    for side, value in (("left", LEFT), ("right", RIGHT)):
        truth, ours = sides[side], labels == value
        parts = boundary_parts(truth, side, spacing_mm)
        _, nearest = ndimage.distance_transform_edt(parts < 0, return_indices=True)
        part_of = parts[nearest[0], nearest[1]]
        signed = np.where(ours, ndimage.distance_transform_edt(ours), -ndimage.distance_transform_edt(~ours))
        for index, name in enumerate(BOUNDARY_PARTS):
            at = parts == index
            mine = part_of == index
            out[(side, name)] = ((ours & ~truth & mine).mean(), (truth & ~ours & mine).mean(),
                                 signed[at].mean() * spacing_mm if at.any() else np.nan,
                                 np.abs(signed[at]).mean() * spacing_mm if at.any() else np.nan)
    return out


TRUTH_NOTCH_MM = 10.0  # the truth's upper notches: concavities a disk of this radius does not enter


def truth_notch_error(labels: np.ndarray, sides: dict, spacing_mm: float) -> float:
    """Share of the image that ours holds inside the truth's notches in the upper half of each lung field (the
    truth closed with a ``TRUTH_NOTCH_MM`` disk, minus the truth). On the reference CT these are mostly the vena
    cava's and the great vessels' labels wobbling between slices (the image shows no notch); some are real
    concavities. An upper bound of the error the truth's label notches cause."""
    from scipy import ndimage

    from XrayRibLungReconLib.lung_fields import LEFT, RIGHT

    share = 0.0
    for side, value in (("left", LEFT), ("right", RIGHT)):
        truth = sides[side]
        radius = TRUTH_NOTCH_MM / spacing_mm
        pad = int(radius) + 3
        padded = np.pad(truth, pad)
        closed = ndimage.distance_transform_edt(ndimage.distance_transform_edt(~padded) <= radius) > radius
        notches = closed[pad:-pad, pad:-pad] & ~truth
        span = np.flatnonzero(truth.any(axis=1))
        upper = (np.arange(truth.shape[0]) < 0.5 * (span[0] + span[-1]))[:, None]
        share += float((notches & upper & (labels == value)).mean())
    return share


def print_part_errors(errors: list[dict]) -> None:
    """The mean of ``part_errors`` over the sweep."""
    print("\nfinal stage error by boundary part (mean over the sweep; the patient's left lung is on the "
          "image's right)")
    print("  side   part            FP %    FN %   signed mm  |d| mm")
    for key in errors[0]:
        values = np.array([e[key] for e in errors])
        print(f"  {key[0]:<6} {key[1]:<13} {100 * values[:, 0].mean():6.2f}  {100 * values[:, 1].mean():6.2f}"
              f"   {np.nanmean(values[:, 2]):8.2f}  {np.nanmean(values[:, 3]):6.2f}")


def print_truth_artefacts(rows: np.ndarray) -> None:
    """Per rotation: the final error, the part of it inside the truth's upper notches (``truth_notch_error``) and the
    left diaphragm's FN share (the truth's left dome lies about 10 mm below the visible one: unlabelled soft tissue
    between the dome and the spleen and stomach is not an occluder in the simulator)."""
    print("\nerror share of the image (mean): all / ours inside the truth's upper notches / left diaphragm FN")
    for rotation in sorted(set(rows[:, 0])):
        part = rows[rows[:, 0] == rotation]
        print(f"  rot {rotation:+3.0f}: {100 * part[:, 1].mean():.2f} % / {100 * part[:, 2].mean():.2f} % / "
              f"{100 * part[:, 3].mean():.2f} %")


def simulated_cases(ct, settings_list, exact: bool):
    """Yield (setting, PA radiograph, truth masks (``truth_sides``), gamma-1 noise-free PA) for every setting
    of the sweep."""
    projected, seen = {}, set()
    for spacing, rotation, noise, gamma in settings_list:
        if exact:
            first = spacing == EXPORT_SPACING and (spacing, rotation) not in seen
            seen.add((spacing, rotation))
            sim = simulate(ct, SimulationSettings(spacing_mm=spacing, rotation_deg=rotation, noise=noise,
                                                  gamma=gamma))
            linear = simulate(ct, SimulationSettings(spacing_mm=spacing, rotation_deg=rotation, noise=0.0,
                                                     gamma=1.0)).pa if first else None
            yield (spacing, rotation, noise, gamma), sim.pa, truth_sides(sim), linear
            continue
        if (spacing, rotation) not in projected:
            projected.clear()
            sim = simulate(ct, SimulationSettings(spacing_mm=spacing, rotation_deg=rotation, noise=0.0, gamma=1.0))
            projected[(spacing, rotation)] = (sim.pa, truth_sides(sim))
        linear, sides = projected[(spacing, rotation)]
        yield (spacing, rotation, noise, gamma), displayed(linear, noise, gamma), sides, linear


EXPORT_HEIGHTS = (256, 512, 1024)
EXPORT_VARIANTS = {"plain": 90, "dark border": 75, "text label": 60, "bright frame": 75}  # variant -> JPEG quality
EXPORT_SPACING, EXPORT_GAMMA = 0.7, 1.3


def exported(pa: Radiograph, truth: np.ndarray, height: int, variant: str, folder: Path):
    """``pa`` saved as an 8-bit JPEG ``height`` px high (no spacing), with ``variant``; returns the
    loaded radiograph and the truth resized to it."""
    from PIL import Image, ImageDraw

    pixels = pa.pixels.astype(np.float64)
    scaled = np.uint8(np.round(255 * (pixels - pixels.min()) / (pixels.max() - pixels.min())))
    width = int(round(pa.shape[1] * height / pa.shape[0]))
    image = Image.fromarray(scaled).resize((width, height), Image.BILINEAR)
    if variant == "dark border":
        array = np.asarray(image).copy()
        border = max(2, int(0.04 * height))
        array[:border], array[-border:], array[:, :border], array[:, -border:] = 0, 0, 0, 0
        image = Image.fromarray(array)
    if variant == "text label":
        ImageDraw.Draw(image).rectangle([int(0.04 * width), int(0.04 * height), int(0.3 * width),
                                         int(0.1 * height)], fill=255)
    if variant == "bright frame":  # a collimator's unexposed band (saturated) with a side marker on the air inside
        array = np.asarray(image).copy()
        band = max(2, int(0.05 * height))
        array[:band], array[-band:], array[:, :band], array[:, -band:] = 255, 255, 255, 255
        array[band + 2 * band // 5:band + 4 * band // 5, band + band // 2:band + 3 * band // 2] = 255
        image = Image.fromarray(array)
    path = folder / f"pa_{height}_{variant.replace(' ', '_')}.jpg"
    image.save(path, quality=EXPORT_VARIANTS[variant])
    resized_truth = np.asarray(Image.fromarray(truth).resize((width, height), Image.NEAREST))
    return load_radiograph(path, PA), resized_truth


def real_style_exports(cases: dict) -> None:
    """Score the final stage on JPEG exports of ``cases`` ({rotation: (linear PA, truth)})."""
    if not cases:
        return
    logging.getLogger("XrayRibLungReconLib.radiograph").setLevel(logging.ERROR)  # "no pixel spacing": meant so
    print(f"\nreal-style exports ({EXPORT_SPACING} mm simulations, gamma {EXPORT_GAMMA}, JPEG, no spacing): "
          "final stage accuracy / Dice")
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for rotation, (linear, truth) in sorted(cases.items()):
            pa = displayed(linear, 0.0, EXPORT_GAMMA)
            line = []
            for height, variant in itertools.product(EXPORT_HEIGHTS, EXPORT_VARIANTS):
                image, resized = exported(pa, truth, height, variant, Path(folder))
                try:
                    mask = segment_lung_fields(image).mask
                except ValueError as exc:
                    line.append(f"{height} {variant}: FAILED ({exc})")
                    continue
                rows.append((rotation, scores.pixel_accuracy(mask, resized), scores.dice(mask, resized)))
                line.append(f"{height} {variant} {rows[-1][1]:.4f}/{rows[-1][2]:.4f}")
            print(f"  rot {rotation:+3.0f}: " + ", ".join(line))
    values = np.array(rows)
    for rotation in sorted(set(values[:, 0])):
        part = values[values[:, 0] == rotation]
        print(f"  rot {rotation:+3.0f} mean {part[:, 1].mean():.4f} / {part[:, 2].mean():.4f}")
    print(f"  all {len(values)} exports: accuracy mean {values[:, 1].mean():.4f} (min {values[:, 1].min():.4f}), "
          f"Dice mean {values[:, 2].mean():.4f} (min {values[:, 2].min():.4f})")


def summary(title: str, groups: dict) -> None:
    print(f"\nfinal stage by {title}: accuracy mean (min), Dice mean (min)")
    for key, pairs in sorted(groups.items()):
        accuracy, dice = np.array(pairs).T
        print(f"  {key:>6g}  {accuracy.mean():.4f} ({accuracy.min():.4f})  {dice.mean():.4f} ({dice.min():.4f})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="three settings only")
    parser.add_argument("--exact", action="store_true", help="simulate every setting directly (slower)")
    args = parser.parse_args()
    ct = load_reference_ct()
    settings_list = sorted(sweep(args.quick), key=lambda s: (s[0], s[1]))
    results, seconds, lowered, exports = {}, [], [], {}
    by = {"gamma": {}, "spacing mm": {}, "rotation deg": {}, "noise": {}}
    print(f"{'spacing':>7} {'rot':>4} {'noise':>5} {'gamma':>5} {'px':>9} {'cpu s':>6}  accuracy / Dice per stage")
    errors, notch_errors = [], []
    for (spacing, rotation, noise, gamma), pa, sides, linear in simulated_cases(ct, settings_list, args.exact):
        truth = sides["both"]
        setting = f"{spacing:7.2f} {rotation:4.0f} {noise:5.2f} {gamma:5.1f}"
        if linear is not None and spacing == EXPORT_SPACING and rotation not in exports:
            exports[rotation] = (linear, truth)
        if not seconds:  # warm-up, untimed: the first call also imports scikit-image
            try:
                segment_lung_fields(pa)
            except ValueError:
                pass
        start, cpu_start = time.perf_counter(), time.process_time()
        try:
            result = segment_lung_fields(pa)
        except ValueError as exc:
            print(f"{setting}  FAILED: {exc}")
            continue
        seconds.append((pa.shape, time.perf_counter() - start, time.process_time() - cpu_start))
        row, pairs = [], {}
        for stage, mask in result.stages.items():
            pairs[stage] = (scores.pixel_accuracy(mask, truth), scores.dice(mask, truth))
            results.setdefault(stage, []).append(pairs[stage])
            row.append(f"{stage} {pairs[stage][0]:.4f}/{pairs[stage][1]:.4f}")
        final = pairs[list(pairs)[-1]]
        errors.append(part_errors(result.labels, sides, spacing))
        notch_errors.append((rotation, 1.0 - final[0], truth_notch_error(result.labels, sides, spacing),
                             errors[-1][("left", "diaphragm")][1]))
        for name, value in zip(by, (gamma, spacing, rotation, noise)):
            by[name].setdefault(value, []).append(final)
        if final[0] < pairs["discretized"][0] or final[1] < pairs["discretized"][1]:
            lowered.append(setting)
        print(f"{setting} {pa.shape[1]:>4}x{pa.shape[0]:<4} {seconds[-1][2]:6.2f}  " + ", ".join(row), flush=True)
    print("\nstage               paper acc   our acc mean (min)   our Dice mean (min)")
    for stage, pairs in results.items():
        accuracy, dice = np.array(pairs).T
        paper = f"{PAPER_ACCURACY[stage]:.4f}" if stage in PAPER_ACCURACY else "   -  "
        print(f"{stage:<20} {paper:>8}   {accuracy.mean():.4f} ({accuracy.min():.4f})      "
              f"{dice.mean():.4f} ({dice.min():.4f})")
    for title, groups in by.items():
        summary(title, groups)
    if errors:
        print_part_errors(errors)
        print_truth_artefacts(np.array(notch_errors))
    print(f"\nrefinement (final vs discretized) lowered accuracy or Dice in {len(lowered)} of {len(seconds)} cases"
          + (": " + "; ".join(lowered) if lowered else ""))
    large = np.array([(wall, cpu) for shape, wall, cpu in seconds if max(shape) >= 1000])
    if len(large):
        print(f"time for a ~1024 px image ({len(large)} images, OMP_NUM_THREADS=1 advised): CPU mean "
              f"{large[:, 1].mean():.2f} s, max {large[:, 1].max():.2f} s; wall mean {large[:, 0].mean():.2f} s, "
              f"max {large[:, 0].max():.2f} s (wall time includes waiting for a shared CPU)")
    real_style_exports(exports)
    print("targets: accuracy >= 0.985 and Dice >= 0.96 after refinement; under 0.5 s per 1024 px image")


if __name__ == "__main__":
    main()
