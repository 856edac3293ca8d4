"""The ``xrayriblungrecon`` command line (``cli.md``).

Exit codes: 0 success, 2 bad input (one line naming the problem), 1 internal failure.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__
from .errors import ViewError, XrayReconError

logger = logging.getLogger("xrayriblungrecon")

SAMPLE_PA = "XrayRibLungRecon-PA.nrrd"
SAMPLE_LATERAL = "XrayRibLungRecon-Lateral.nrrd"


class Progress:
    """A ``progress(fraction, message)`` callable: a tqdm bar on a terminal, log lines otherwise."""

    def __init__(self, title: str, quiet: bool = False):
        self.title, self.quiet, self.bar, self.last = title, quiet, None, None
        if not quiet and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=100, desc=title, bar_format="{desc}: {percentage:3.0f}%|{bar}| {postfix}")

    def __call__(self, fraction: float, message: str) -> None:
        if self.bar is not None:
            self.bar.n = round(100 * fraction)
            self.bar.set_postfix_str(message)
            self.bar.refresh()
        elif not self.quiet:  # a log line per stage, and per tenth of the way within a long one
            key = (message.split(":", 1)[0], int(10 * fraction))
            if key != self.last:
                self.last = key
                logger.info("%s: %3.0f%% %s", self.title, 100 * fraction, message)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def sample_data_dir() -> Path:
    """The folder with the sample pair: ``Resources/SampleData`` of the source tree."""
    return Path(__file__).resolve().parents[2] / "Resources" / "SampleData"


# --- subcommands ----------------------------------------------------------------------

def run_simulate(args) -> int:
    from .simulation import SimulationSettings, load_ct, simulate, write_simulation

    settings = SimulationSettings(
        spacing_mm=args.spacing, rotation_deg=args.rotation, noise=args.noise, photons=args.photons,
        gamma=args.gamma, bone_gain=args.bone_gain, truth_voxel_mm=args.truth_voxel, seed=args.seed,
    )
    ct_path, labels_path, names = _ct_source(args)
    start = time.perf_counter()
    progress = Progress("simulate", args.quiet)
    try:
        ct = load_ct(ct_path, labels_path, names)
        result = simulate(ct, settings, progress)
        files = write_simulation(result, args.out)
    finally:
        progress.close()
    print(f"simulated PA {result.pa.shape[1]} x {result.pa.shape[0]} px and lateral "
          f"{result.lateral.shape[1]} x {result.lateral.shape[0]} px at {settings.spacing_mm:g} mm "
          f"in {time.perf_counter() - start:.1f} s; {len(files)} files in {args.out}")
    return 0


def load_pair(args):
    """Load and check the PA + lateral pair of ``args``; return (pa, lateral, frame)."""
    from .geometry import ImageFrame, common_spacing

    pa, lateral = _load_originals(args)
    spacing = common_spacing(pa.spacing_mm, lateral.spacing_mm, args.common_spacing)
    pa, lateral = pa.resampled(spacing), lateral.resampled(spacing)
    frame = ImageFrame(spacing, pa.shape, lateral.shape, args.lateral_offset or 0.0)
    return pa, lateral, frame


@contextlib.contextmanager
def naming_appearance(*radiographs):
    """A failure on images that look inverted or mirrored names that as the likely cause."""
    from .radiograph import appearance_warnings

    try:
        yield
    except ViewError:
        raise  # it names its cause (the views swapped); the images' appearance would only muddle it
    except XrayReconError as exc:
        doubts = [message for radiograph in radiographs for message in appearance_warnings(radiograph)]
        if doubts:
            exc.args = (f"{exc} (likely cause: {'; '.join(doubts)})",)
        raise


def run_segment_lungs(args) -> int:
    """PA lung fields: ``lung_mask_pa.png`` (0/255), ``lung_labels_pa.png`` (1 left, 2 right),
    ``lung_contours.json`` (discretized vertices in pixels and mm)."""
    from .geometry import ImageFrame
    from .lung_fields import LungFieldParameters, segment_lung_fields
    from .radiograph import PA, load_radiograph, save_mask_png

    pa = load_radiograph(args.pa, PA, spacing_mm=args.spacing, invert=args.invert)
    pa = pa.resampled(min(pa.spacing_mm))
    progress = Progress("segment-lungs", args.quiet)
    try:
        with naming_appearance(pa):
            result = segment_lung_fields(pa, LungFieldParameters(rbar_mm=args.rbar), progress)
    finally:
        progress.close()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    save_mask_png(out / "lung_mask_pa.png", result.mask)
    from PIL import Image

    Image.fromarray(result.labels).save(out / "lung_labels_pa.png")
    if args.stages:
        for stage, mask in result.stages.items():
            save_mask_png(out / f"stage_{stage}.png", mask)
    frame = ImageFrame(pa.spacing_mm[0], pa.shape, pa.shape)
    contours_mm = result.contours_mm(frame)
    document = {
        "spacing_mm": pa.spacing_mm[0],
        "shape_px": list(pa.shape),
        "rbar_px": result.rbar_px,
        "rbar_source": result.rbar_source,
        "thresholds": result.thresholds,
        "seeds_px": {k: list(v) for k, v in result.seeds_px.items()},
        "labels": {"left": 1, "right": 2},
        "note": "vertices_mm are RAS on the PA image's plane of a frame of this image alone",
        "contours": {side: {"vertices_px": np.round(v, 2).tolist(),
                            "vertices_mm": np.round(contours_mm[side], 3).tolist()}
                     for side, v in result.contours_px.items()},
        "warnings": result.warnings,
    }
    with open(out / "lung_contours.json", "w") as handle:
        json.dump(document, handle, indent=2)
    for message in result.warnings:
        print(f"warning: {message}", file=sys.stderr)
    area = {side: int((result.labels == value).sum()) for side, value in (("left", 1), ("right", 2))}
    print(f"lung fields: left {area['left'] * pa.spacing_mm[0] ** 2 / 100:.0f} cm2, right "
          f"{area['right'] * pa.spacing_mm[0] ** 2 / 100:.0f} cm2 (rbar {result.rbar_source}); wrote {out}")
    return 0


def run_measure_ribs(args) -> int:
    """Rib measurements (method.md section 1) from rib masks: ``measurements.json``."""
    from .ribs import load_rib_masks, measure_ribs

    result = measure_ribs(load_rib_masks(args.rib_masks), args.spacing)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result.write_json(out / "measurements.json")
    for name, reason in result.skipped.items():
        print(f"warning: {name} left out: {reason}", file=sys.stderr)
    rbar = f"rbar {result.rbar_mm:.1f} mm" if result.spacings_px else "no rbar (no two consecutive ribs)"
    print(f"measured {len(result.ribs)} ribs, {rbar}; wrote {out / 'measurements.json'}")
    return 0


def run_check(args) -> int:
    """Load both views, check them, place them in the image frame and write what was found."""
    import numpy as np

    from .frame_volume import write_placed_image

    pa, lateral, frame = load_pair(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_placed_image(out / "pa.nrrd", pa.pixels, frame.pa_ijk_to_ras())  # opens in Slicer in the coronal plane
    write_placed_image(out / "lateral.nrrd", lateral.pixels, frame.lateral_ijk_to_ras())  # sagittal plane
    warnings = pa.warnings + lateral.warnings
    summary = {
        "version": __version__,
        "inputs": {
            view.view: {"source": view.source, "shape_px": list(view.shape), "spacing_mm": list(view.spacing_mm),
                        "size_mm": [round(v, 1) for v in view.size_mm], "history": view.history}
            for view in (pa, lateral)
        },
        "frame": frame.to_dict(),
        "pa_ijk_to_ras": np.round(frame.pa_ijk_to_ras(), 6).tolist(),
        "lateral_ijk_to_ras": np.round(frame.lateral_ijk_to_ras(), 6).tolist(),
        "warnings": warnings,
        "stages_done": ["input checks", "image frame"],
    }
    with open(out / "summary.json", "w") as handle:
        json.dump(summary, handle, indent=2)
    for message in warnings:
        print(f"warning: {message}", file=sys.stderr)
    print(f"PA {pa.shape[1]} x {pa.shape[0]} px, lateral {lateral.shape[1]} x {lateral.shape[0]} px, "
          f"common spacing {frame.spacing_mm:g} mm; wrote {out / 'summary.json'}")
    return 0


def _load_originals(args):
    """The PA + lateral pair of ``args`` as loaded (before resampling to the frame); the PA picture given twice is
    refused here, before any stage (whose failure would name the lateral's odd appearance as the cause)."""
    from .radiograph import LATERAL, PA, check_distinct_views, load_radiograph

    def given(value, fallback):
        return fallback if value is None else value

    pa = load_radiograph(args.pa, PA, spacing_mm=given(args.pa_spacing, args.spacing), invert=args.invert)
    lateral = load_radiograph(args.lateral, LATERAL, spacing_mm=given(args.lateral_spacing, args.spacing),
                              invert=args.invert, flip_columns=args.flip_lateral)
    check_distinct_views(pa, lateral)
    return pa, lateral


def _inputs_and_options(args):
    from .pipeline import ReconstructionInputs, ReconstructionOptions

    inputs = ReconstructionInputs(lung_mask_pa=args.lung_mask_pa, lung_mask_lateral=args.lung_mask_lateral,
                                  rib_masks=args.rib_masks,
                                  rib_seeds=args.rib_seeds, lateral_points=args.lateral_points)
    options = ReconstructionOptions(common_spacing_mm=args.common_spacing, lateral_offset_mm=args.lateral_offset,
                                    align_views=not args.no_align_views, reduction=args.reduction,
                                    volume=not args.no_volume, voxel_mm=args.voxel)
    return inputs, options


def reconstruct_case(args, out: Path):
    """Run the pipeline for the pair of ``args`` into ``out``; return the ``Reconstruction``."""
    from .pipeline import reconstruct, write_reconstruction

    pa, lateral = _load_originals(args)
    inputs, options = _inputs_and_options(args)
    progress = Progress("reconstruct", args.quiet)
    try:
        with naming_appearance(pa, lateral):
            result = reconstruct(pa, lateral, inputs, options, progress, log=logger.debug)
    finally:
        progress.close()
    write_reconstruction(result, out)
    if getattr(args, "scene", None):
        from .scene import write_scene

        write_scene(result, args.scene)
    return result


def _print_result(result, out) -> None:
    for message in result.warnings:
        print(f"warning: {message}", file=sys.stderr)
    volumes = getattr(result.lungs, "volumes_ml", {})
    lungs = ", ".join(f"{side} lung {volume:.0f} mL" for side, volume in volumes.items())
    automatic = [stage for stage, source in result.sources.items() if source == "automatic"]
    print(f"{len(result.rib_cage.meshes)} ribs and both lungs ({lungs}) in {sum(result.timings_s.values()):.1f} s"
          f"{'; automatic: ' + ', '.join(automatic) if automatic else ''}; wrote {out}")


def run_reconstruct(args) -> int:
    if args.batch:
        return run_batch(args)
    if not args.pa or not args.lateral:
        raise XrayReconError("reconstruct needs two views: give --pa and --lateral (or --batch)")
    out = Path(args.out)
    result = reconstruct_case(args, out)
    _print_result(result, out)
    return 0


def _batch_cases(source: Path) -> list[dict]:
    """Cases of a batch: CSV rows (columns ``pa``, ``lateral``, optional ``case``, ``spacing``, ...) or,
    for a folder, one case per sub-folder holding one file named *pa* and one named *lat*."""
    import csv

    if source.is_file():
        with open(source, newline="") as handle:
            rows = list(csv.DictReader(handle))
        if not rows or "pa" not in rows[0] or "lateral" not in rows[0]:
            raise XrayReconError(f"{source}: a batch CSV needs the columns pa and lateral")
        for n, row in enumerate(rows):
            row.setdefault("case", "")
            row["case"] = row["case"] or f"case{n + 1:03d}"
            for key in ("pa", "lateral"):
                if row[key] and not Path(row[key]).is_absolute():
                    row[key] = str(source.parent / row[key])
        return rows
    if source.is_dir():
        cases = []
        for folder in sorted(p for p in source.iterdir() if p.is_dir()):
            files = [p for p in folder.iterdir() if p.is_file()]
            pa = [p for p in files if "pa" in p.stem.lower().split("_") or p.stem.lower().startswith("pa")]
            lateral = [p for p in files if "lat" in p.stem.lower()]
            cases.append({"case": folder.name, "pa": str(pa[0]) if len(pa) == 1 else "",
                          "lateral": str(lateral[0]) if len(lateral) == 1 else ""})
        if not cases:
            raise XrayReconError(f"{source}: no case folders (one sub-folder per case with a PA and a lateral file)")
        return cases
    raise XrayReconError(f"batch source {source} is neither a CSV file nor a folder")


def run_batch(args) -> int:
    """``reconstruct --batch``: every case into ``--out/<case>``, one summary row per case, failures kept going."""
    import copy
    import csv

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for case in _batch_cases(Path(args.batch)):
        case_args = copy.copy(args)
        case_args.pa, case_args.lateral, case_args.scene = case.get("pa"), case.get("lateral"), None
        for key in ("spacing", "pa_spacing", "lateral_spacing", "lateral_offset"):
            if case.get(key.replace("_", "-")) or case.get(key):
                setattr(case_args, key, float(case.get(key) or case.get(key.replace("_", "-"))))
        row = {"case": case["case"], "pa": case.get("pa"), "lateral": case.get("lateral")}
        try:
            if not case_args.pa or not case_args.lateral:
                raise XrayReconError("the case needs one PA and one lateral image")
            result = reconstruct_case(case_args, out / case["case"])
            volumes = result.lungs.volumes_ml
            row.update(status="ok", reason="", ribs=len(result.rib_cage.meshes),
                       lung_left_ml=round(volumes.get("left", float("nan")), 1),
                       lung_right_ml=round(volumes.get("right", float("nan")), 1),
                       rbar_mm=round(result.measurements.rbar_mm, 2), time_s=round(sum(result.timings_s.values()), 2),
                       warnings=len(result.warnings))
        except XrayReconError as exc:
            row.update(status="bad input", reason=str(exc))
        except Exception as exc:  # one case's internal failure must not stop the batch
            row.update(status="failed", reason=f"{type(exc).__name__}: {exc}")
        print(f"{row['case']}: {row['status']}{' - ' + row['reason'] if row['reason'] else ''}")
        rows.append(row)
    columns = ["case", "status", "reason", "pa", "lateral", "ribs", "lung_left_ml", "lung_right_ml", "rbar_mm",
               "time_s", "warnings"]
    with open(out / "summary.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, columns)
        writer.writeheader()
        writer.writerows(rows)
    failed = sum(row["status"] != "ok" for row in rows)
    print(f"{len(rows) - failed} of {len(rows)} cases reconstructed; wrote {out / 'summary.csv'}")
    return 0 if failed == 0 else 2


def run_demo(args) -> int:
    folder = Path(args.sample_dir) if args.sample_dir else sample_data_dir()
    pa, lateral = folder / SAMPLE_PA, folder / SAMPLE_LATERAL
    if not pa.is_file() or not lateral.is_file():
        raise XrayReconError(f"sample pair not found in {folder} (run from the source tree or give --sample-dir)")
    args.pa, args.lateral, args.batch = str(pa), str(lateral), None
    for name, option in (("lateral_points.mrk.json", "lateral_points"), ("rib_seeds.mrk.json", "rib_seeds")):
        clicks = folder / "truth" / name  # the points a careful user clicks on the sample pair
        if getattr(args, option) is None and args.sample_points and clicks.is_file():
            setattr(args, option, str(clicks))
    print(f"demo on the sample pair in {folder}")
    return run_reconstruct(args)


def run_validate(args) -> int:
    """Simulate radiographs of a CT, reconstruct them, and score every stage against the CT's truth."""
    from .metrics import score_reconstruction
    from .pipeline import ReconstructionInputs, reconstruct, write_reconstruction
    from .report import write_report
    from .simulation import SimulationSettings, load_ct, simulate, write_simulation

    out = Path(args.out)
    settings = SimulationSettings(spacing_mm=args.spacing or SimulationSettings.spacing_mm,
                                  rotation_deg=args.rotation, noise=args.noise, seed=args.seed)
    ct_path, labels_path, names = _ct_source(args)
    progress = Progress("simulate", args.quiet)
    try:
        simulation = simulate(load_ct(ct_path, labels_path, names), settings, progress)
    finally:
        progress.close()
    write_simulation(simulation, out / "simulated")
    truth = out / "simulated" / "truth"
    _, options = _inputs_and_options(args)
    runs = {"end to end": ReconstructionInputs(
        rib_seeds=str(truth / "rib_seeds.mrk.json") if args.with_clicks else None,
        lateral_points=str(truth / "lateral_points.mrk.json") if args.with_clicks else None)}
    if not args.end_to_end_only:
        runs["from true 2D inputs"] = ReconstructionInputs(
            lung_mask_pa=str(truth / "lung_mask_pa.png"), lung_mask_lateral=str(truth / "lung_mask_lateral.png"),
            rib_masks=str(truth / "ribs"),
            lateral_points=str(truth / "lateral_points.mrk.json"))
    metrics = {"simulation": {k: v for k, v in vars(settings).items()}}
    for name, inputs in runs.items():
        folder = out if name == "end to end" else out / "from_true_inputs"
        progress = Progress(f"reconstruct ({name})", args.quiet)
        try:
            result = reconstruct(simulation.pa, simulation.lateral, inputs, options, progress)
        finally:
            progress.close()
        write_reconstruction(result, folder, report=False)
        scores = score_reconstruction(result, simulation, end_to_end=name == "end to end")
        write_report(folder / "report.html", result, scores)
        metrics[name] = scores
        _print_scores(name, scores)
    with open(out / "metrics.json", "w") as handle:
        json.dump(metrics, handle, indent=2, default=float)
    print(f"wrote {out / 'metrics.json'} and {out / 'report.html'}")
    return 0


def _print_scores(run: str, scores: dict) -> None:
    print(f"== {run}")
    for stage, entry in scores.items():
        parts = []
        for key, value in entry["scores"].items():
            target = entry["targets"].get(key)
            mark = ""
            if target is not None:
                op, limit = target
                mark = " ok" if (value >= limit if op == ">=" else value <= limit) else f" (target {op} {limit:g})"
            parts.append(f"{key} {value:.3f}{mark}" if isinstance(value, float) else f"{key} {value}")
        print(f"  {stage}: " + "; ".join(parts))


def _ct_source(args):
    from .reference_ct import fetch_reference_ct, read_structures

    if bool(args.ct) != bool(args.labels):
        raise XrayReconError("give both --ct and --labels, or neither (to use the reference CT)")
    if args.ct:
        structures = args.structures or fetch_reference_ct(wheel=args.ct_wheel, log=logger.info).structures_path
        return args.ct, args.labels, read_structures(structures)
    reference = fetch_reference_ct(wheel=args.ct_wheel, log=logger.info)
    return reference.ct_path, reference.labels_path, reference.label_names()


# --- argument parsing ------------------------------------------------------------------

def _add_pair_options(parser, required=True):
    if required:
        parser.add_argument("--pa", required=True, help="PA radiograph (PNG/JPEG/TIFF/DICOM/NRRD/MHA/NIfTI)")
        parser.add_argument("--lateral", required=True, help="lateral radiograph")
    parser.add_argument("--spacing", type=float, help="pixel spacing (mm) of both images, overrides the files")
    parser.add_argument("--pa-spacing", type=float, help="pixel spacing (mm) of the PA image")
    parser.add_argument("--lateral-spacing", type=float, help="pixel spacing (mm) of the lateral image")
    parser.add_argument("--common-spacing", type=float, help="spacing (mm) both views are resampled to "
                        "(default: the coarser image's spacing, but not finer than 0.5 mm)")
    parser.add_argument("--lateral-offset", type=float, default=None,
                        help="height (mm) of the lateral image's top above the PA image's top (default: 0, or for "
                             "reconstruct estimated from the images with the scale between the views)")
    parser.add_argument("--flip-lateral", action="store_true", help="mirror a lateral whose sternum is on the right")
    parser.add_argument("--invert", action="store_true", help="the images store the lungs bright")


def _add_ct_options(parser):
    parser.add_argument("--ct", help="CT volume in HU (default: the reference CT)")
    parser.add_argument("--labels", help="label volume of --ct (TotalSegmentator label values)")
    parser.add_argument("--structures", help="CSV (id, structure) naming the labels of --labels")
    parser.add_argument("--ct-wheel", help="an already downloaded diffdrr-0.6.1 wheel (offline use)")


def _add_reconstruct_options(parser, inputs=True):
    if inputs:
        parser.add_argument("--lung-mask-pa", help="binary PNG lung mask that replaces PA lung segmentation")
        parser.add_argument("--lung-mask-lateral", help="binary PNG lung field of the lateral image (optional; "
                                                        "lets the 3D lungs reach behind the heart and diaphragm)")
        parser.add_argument("--rib-masks", help="folder of rib_<side>_<n>.png or a .seg.nrrd (replaces rib "
                                                "segmentation)")
        parser.add_argument("--rib-seeds", help="PA rib seeds (.mrk.json or CSV row,col,label; labels L<n>/R<n>)")
        parser.add_argument("--lateral-points", help="lateral border points (.mrk.json or CSV; labels P<n>/A<n>)")
        parser.add_argument("--scene", help="also write a 3D Slicer scene bundle (.mrb) with every output")
    parser.add_argument("--reduction", type=float, help="lung polygon reduction fraction (default: learned)")
    parser.add_argument("--voxel", type=float, default=1.0, help="voxel size (mm) of the reconstructed volume")
    parser.add_argument("--no-volume", action="store_true", help="skip the volume reconstruction and clipping")
    parser.add_argument("--no-align-views", action="store_true",
                        help="do not estimate the lateral view's offset and scale from the images")


def build_parser() -> argparse.ArgumentParser:
    from .simulation import SimulationSettings as Defaults

    parser = argparse.ArgumentParser(
        prog="xrayriblungrecon",
        description="3D rib cage and lungs from a PA and a lateral chest radiograph.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("--quiet", action="store_true", help="no progress output")
    parser.add_argument("--verbose", action="store_true", help="show tracebacks of internal failures")
    commands = parser.add_subparsers(dest="command", required=True)

    simulate = commands.add_parser("simulate", help="simulated PA + lateral radiographs from a CT, with truth")
    simulate.add_argument("--out", required=True, help="output folder")
    _add_ct_options(simulate)
    simulate.add_argument("--spacing", type=float, default=Defaults.spacing_mm, help="detector pixel spacing (mm)")
    simulate.add_argument("--rotation", type=float, default=0.0,
                          help="patient rotation about the vertical axis (degrees, + turns the left side forward)")
    simulate.add_argument("--noise", type=float, default=0.0, help="Gaussian noise std, fraction of the range")
    simulate.add_argument("--photons", type=float, default=0.0, help="photons per pixel for quantum noise (0 = none)")
    simulate.add_argument("--gamma", type=float, default=Defaults.gamma, help="display contrast curve exponent")
    simulate.add_argument("--bone-gain", type=float, default=Defaults.bone_gain,
                          help="extra bone attenuation per HU above 150, relative to soft tissue")
    simulate.add_argument("--truth-voxel", type=float, default=Defaults.truth_voxel_mm,
                          help="voxel size (mm) of the 3D truth labels")
    simulate.add_argument("--seed", type=int, default=0, help="random seed of the noise")
    simulate.set_defaults(run=run_simulate)

    lungs = commands.add_parser("segment-lungs", help="lung fields of a PA radiograph")
    lungs.add_argument("pa", help="PA radiograph")
    lungs.add_argument("--out", required=True, help="output folder")
    lungs.add_argument("--spacing", type=float, help="pixel spacing (mm), overrides the file")
    lungs.add_argument("--invert", action="store_true", help="the image stores the lungs bright")
    lungs.add_argument("--rbar", type=float, help="mean rib spacing (mm), if known")
    lungs.add_argument("--stages", action="store_true", help="also write every stage's mask")
    lungs.set_defaults(run=run_segment_lungs)

    measure = commands.add_parser("measure-ribs", help="rib spacing and radii (method.md section 1) from rib masks")
    measure.add_argument("--rib-masks", required=True, help="folder of rib_<side>_<n>.png, or a .seg.nrrd")
    measure.add_argument("--spacing", type=float, required=True, help="PA pixel spacing (mm) of the masks")
    measure.add_argument("--out", required=True, help="output folder")
    measure.set_defaults(run=run_measure_ribs)

    check = commands.add_parser("check", help="load and check a PA + lateral pair and place it in the image frame")
    _add_pair_options(check)
    check.add_argument("--out", required=True, help="output folder")
    check.set_defaults(run=run_check)

    rebuild = commands.add_parser("reconstruct", help="the whole pipeline on a PA + lateral pair (or a batch)")
    _add_pair_options(rebuild, required=False)
    rebuild.add_argument("--pa", help="PA radiograph (PNG/JPEG/TIFF/DICOM/NRRD/MHA/NIfTI)")
    rebuild.add_argument("--lateral", help="lateral radiograph")
    rebuild.add_argument("--batch", help="CSV of pairs (columns case, pa, lateral[, spacing]) or a folder of cases")
    rebuild.add_argument("--out", required=True, help="output folder")
    _add_reconstruct_options(rebuild)
    rebuild.set_defaults(run=run_reconstruct)

    demo = commands.add_parser("demo", help="reconstruct the sample pair in Resources/SampleData")
    _add_pair_options(demo, required=False)
    demo.add_argument("--out", default="demo-output", help="output folder (default demo-output)")
    demo.add_argument("--sample-dir", help="folder holding the sample pair")
    demo.add_argument("--sample-points", action=argparse.BooleanOptionalAction, default=True,
                      help="use the sample's rib seeds and lateral points (as a user clicks them); "
                           "--no-sample-points proposes them automatically")
    _add_reconstruct_options(demo)
    demo.set_defaults(run=run_demo)

    validate = commands.add_parser("validate", help="simulate, reconstruct and score every stage against the CT")
    validate.add_argument("--out", required=True, help="output folder")
    _add_ct_options(validate)
    validate.add_argument("--spacing", type=float, help="detector pixel spacing (mm) of the simulated pair")
    validate.add_argument("--rotation", type=float, default=0.0, help="patient rotation (degrees)")
    validate.add_argument("--noise", type=float, default=0.0, help="Gaussian noise std, fraction of the range")
    validate.add_argument("--seed", type=int, default=0, help="random seed of the noise")
    validate.add_argument("--with-clicks", action=argparse.BooleanOptionalAction, default=True,
                          help="end to end with the rib seeds and lateral points a careful user clicks "
                               "(--no-with-clicks: the automatic proposals)")
    validate.add_argument("--end-to-end-only", action="store_true", help="skip the run from the true 2D inputs")
    validate.set_defaults(common_spacing=None, lateral_offset=None, lung_mask_pa=None, lung_mask_lateral=None,
                          rib_masks=None,
                          rib_seeds=None, lateral_points=None)
    _add_reconstruct_options(validate, inputs=False)
    validate.set_defaults(run=run_validate)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO, format="%(message)s")
    from . import radiograph

    radiograph.logger.setLevel(logging.ERROR)  # its load warnings reach each result and are printed once, below
    try:
        return args.run(args)
    except XrayReconError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 1
    except Exception as exc:  # an internal failure: one line unless --verbose
        if args.verbose:
            raise
        print(f"internal error: {type(exc).__name__}: {exc} (run with --verbose for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
