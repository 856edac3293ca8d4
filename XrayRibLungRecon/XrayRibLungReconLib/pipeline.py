"""The whole reconstruction, stage by stage, outside Slicer (``cli.md``: ``reconstruct``).

One function per stage, each taking what the user gave (a mask, seeds, points) or,
without it, the automatic result, and saying which in ``Reconstruction.sources``. The
result holds every intermediate so the report, the Slicer logic and ``validate``
can show and score each stage. ``write_reconstruction`` writes the files of ``cli.md``.
"""

from __future__ import annotations

import json
import resource
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__
from .errors import GeometryError, MaskError
from .geometry import ImageFrame, common_spacing, resample_mask
from .radiograph import LATERAL, PA, Radiograph, check_distinct_views

GIVEN, AUTOMATIC = "given", "automatic"
STAGES = ("lung fields", "rib masks", "rib measurements", "lateral borders", "rib cage", "lungs", "volume")


@dataclass
class ReconstructionInputs:
    """Files that replace a stage's automatic result (any may be None)."""

    lung_mask_pa: str | None = None  # binary PNG on the PA image
    lung_mask_lateral: str | None = None  # binary PNG on the lateral image (lets the lungs reach behind the heart)
    rib_masks: str | None = None  # folder of rib_<side>_<n>.png or a .seg.nrrd
    rib_seeds: str | None = None  # .mrk.json / .csv, labels L<n> / R<n>
    lateral_points: str | None = None  # .mrk.json / .csv, labels P<n> / A<n>


@dataclass
class ReconstructionOptions:
    """Choices of the pipeline; None means the stage's own default."""

    common_spacing_mm: float | None = None
    # without a common spacing, finer pairs are resampled to this (mm): every stage works in mm and was
    # validated at 0.35-1.4 mm, and a 2048 px pair then runs as fast as a 700 px one; None: full resolution
    finest_spacing_mm: float | None = 0.5
    lateral_offset_mm: float | None = None  # None: estimated from the images (with the scale) when reliable
    align_views: bool = True  # estimate the lateral offset and scale (view_alignment.py) unless given
    reduction: float | None = None  # lung refinement polygon reduction fraction
    volume: bool = True  # run step 6 (volume reconstruction and clipping)
    lateral_lung_field: bool = True  # segment the lateral lung field (it lets the lungs reach behind the heart)
    voxel_mm: float = 1.0
    volume_method: str | None = None
    boolean_engine: str | None = None


@dataclass
class Reconstruction:
    """Every stage's result for one PA + lateral pair, in the image frame."""

    pa: Radiograph
    lateral: Radiograph
    frame: ImageFrame
    options: ReconstructionOptions
    lung_labels: np.ndarray | None = None  # uint8 PA image: 1 left, 2 right
    lung_contours_px: dict = field(default_factory=dict)
    lung_mask_lateral: np.ndarray | None = None  # bool lateral image, when given
    rib_seeds: dict = field(default_factory=dict)
    rib_masks: dict = field(default_factory=dict)
    measurements: object = None  # ribs.RibMeasurements
    lateral_points: dict = field(default_factory=dict)
    borders: dict = field(default_factory=dict)  # 'rear'/'front' -> BorderCurve
    rib_cage: object = None  # rib_cage.RibCage
    lungs: object = None  # lungs3d.LungModels
    volume: np.ndarray | None = None
    volume_clipped: np.ndarray | None = None
    alignment: object = None  # view_alignment.ViewAlignment when estimated
    sources: dict = field(default_factory=dict)  # stage -> GIVEN / AUTOMATIC
    warnings: list = field(default_factory=list)
    timings_s: dict = field(default_factory=dict)

    @property
    def lung_mask(self) -> np.ndarray:
        return self.lung_labels > 0


# --- inputs on the frame grid -------------------------------------------------------------

def place_pair(pa: Radiograph, lateral: Radiograph, options: ReconstructionOptions):
    """Both views resampled to the common spacing (not finer than ``options.finest_spacing_mm``):
    ``(pa, lateral, frame, lateral_used, alignment)``. The PA picture given twice is refused.

    Without a given lateral offset the offset and scale between the exposures are estimated
    from the images; a trusted estimate corrects the lateral spacing (``lateral_used``) and
    sets the frame's offset, an untrusted one is reported and not applied.
    """
    check_distinct_views(pa, lateral)
    spacing = common_spacing(pa.spacing_mm, lateral.spacing_mm, options.common_spacing_mm)
    if options.common_spacing_mm is None and options.finest_spacing_mm is not None:
        spacing = max(spacing, options.finest_spacing_mm)
    pa_frame, lateral_frame = pa.resampled(spacing), lateral.resampled(spacing)
    offset, alignment = options.lateral_offset_mm, None
    if offset is None and options.align_views:
        from dataclasses import replace

        from .view_alignment import estimate_view_alignment

        alignment = estimate_view_alignment(pa_frame.pixels, lateral_frame.pixels, spacing)
        if alignment.trusted and alignment.significant:
            scale = alignment.applied_scale
            if scale != 1.0:
                lateral = replace(lateral, spacing_mm=tuple(v * scale for v in lateral.spacing_mm),
                                  history=lateral.history + [alignment.describe()], warnings=list(lateral.warnings))
                lateral_frame = lateral.resampled(spacing)
            offset = -alignment.applied_offset_mm
    frame = ImageFrame(spacing, pa_frame.shape, lateral_frame.shape, offset or 0.0)
    return pa_frame, lateral_frame, frame, lateral, alignment


def mask_on_frame(mask: np.ndarray, original: Radiograph, frame: ImageFrame, what: str) -> np.ndarray:
    """A mask drawn on the original image (or already on the frame grid) on the frame grid."""
    frame_shape = frame.pa_shape if original.view == PA else frame.lateral_shape
    mask = np.asarray(mask) > 0
    if mask.shape == tuple(frame_shape):
        return mask
    if mask.shape != tuple(original.pixels.shape):
        raise MaskError(f"{what} is {mask.shape[1]} x {mask.shape[0]} px, but the {original.view} image is "
                        f"{original.shape[1]} x {original.shape[0]} px")
    resampled = resample_mask(mask, original.spacing_mm, frame.spacing_mm)
    out = np.zeros(frame_shape, bool)
    rows, cols = min(out.shape[0], resampled.shape[0]), min(out.shape[1], resampled.shape[1])
    out[:rows, :cols] = resampled[:rows, :cols]
    return out


def points_on_frame(path, original: Radiograph, frame: ImageFrame, view: str) -> dict:
    """Points of a ``.mrk.json`` (RAS of the frame) or CSV (pixels of the original image) in frame pixels."""
    from .points import read_points

    shape = frame.pa_shape if view == PA else frame.lateral_shape
    if str(path).lower().endswith(".json"):
        return read_points(path, frame, view, shape)
    points = read_points(path, frame, view, original.shape)
    rows_scale = original.spacing_mm[0] / frame.spacing_mm
    cols_scale = original.spacing_mm[1] / frame.spacing_mm
    return {label: ((row + 0.5) * rows_scale - 0.5, (col + 0.5) * cols_scale - 0.5)
            for label, (row, col) in points.items()}


# --- stages ----------------------------------------------------------------------------------

def stage_lung_fields(result: Reconstruction, inputs: ReconstructionInputs, original_pa: Radiograph, progress):
    from .lung_fields import TYPICAL_RIB_SPACING_MM, LungFieldParameters, segment_lung_fields, trace_lung_contours
    from .radiograph import load_mask_png

    if inputs.lung_mask_pa:
        mask = mask_on_frame(load_mask_png(inputs.lung_mask_pa), original_pa, result.frame,
                             f"lung mask {inputs.lung_mask_pa}")
        result.lung_labels = split_lungs(mask)
        vertex_px = (LungFieldParameters().vertex_spacing_rbar * TYPICAL_RIB_SPACING_MM
                     / result.frame.spacing_mm)  # as the segmentation does before ribs are known
        result.lung_contours_px = trace_lung_contours(result.lung_labels, vertex_px)
        result.sources["lung fields"] = GIVEN
        return
    fields = segment_lung_fields(result.pa, LungFieldParameters(), progress)
    result.lung_labels, result.lung_contours_px = fields.labels, fields.contours_px
    result.warnings += [w for w in fields.warnings if w not in result.warnings]
    result.sources["lung fields"] = AUTOMATIC


def split_lungs(mask: np.ndarray) -> np.ndarray:
    """A binary PA lung mask as labels: 1 = patient's left (image right half), 2 = right."""
    from scipy import ndimage

    components, count = ndimage.label(mask)
    if count == 0:
        raise MaskError("the lung mask is empty")
    sizes = ndimage.sum(mask, components, range(1, count + 1))
    order = np.argsort(sizes)[::-1][:2] + 1
    labels = np.zeros(mask.shape, np.uint8)
    middle = mask.shape[1] / 2.0
    for component in order:
        cols = np.nonzero(components == component)[1]
        labels[components == component] = 1 if cols.mean() >= middle else 2
    if not ((labels == 1).any() and (labels == 2).any()):
        raise MaskError("the lung mask does not hold two lungs, one on each side of the image's middle")
    return labels


def stage_rib_masks(result: Reconstruction, inputs: ReconstructionInputs, original_pa: Radiograph, progress):
    from .ribs import load_rib_masks

    if inputs.rib_masks:
        masks = load_rib_masks(inputs.rib_masks)
        result.rib_masks = {name: mask_on_frame(mask, original_pa, result.frame, f"rib mask {name}")
                            for name, mask in masks.items()}
        result.sources["rib masks"] = GIVEN
        return
    from .rib_segmentation import propose_rib_seeds, segment_ribs

    if inputs.rib_seeds:
        result.rib_seeds = points_on_frame(inputs.rib_seeds, original_pa, result.frame, PA)
        result.sources["rib seeds"] = GIVEN
    else:
        result.rib_seeds = propose_rib_seeds(result.pa.pixels, result.frame.spacing_mm, result.lung_mask)
        result.sources["rib seeds"] = AUTOMATIC
    result.rib_masks = segment_ribs(result.pa.pixels, result.frame.spacing_mm, result.rib_seeds, result.lung_mask,
                                    progress=progress)
    result.sources["rib masks"] = AUTOMATIC
    if not result.rib_masks:
        raise MaskError("no rib was segmented from the seeds: give rib seeds (--rib-seeds) or masks (--rib-masks)")


def stage_measurements(result: Reconstruction):
    from .ribs import measure_ribs

    result.measurements = measure_ribs(result.rib_masks, result.frame.spacing_mm)
    for name, reason in result.measurements.skipped.items():
        result.warnings.append(f"{name} left out of the measurements: {reason}")
    if not result.measurements.spacings_px:
        skipped = "; ".join(f"{name}: {reason}" for name, reason in result.measurements.skipped.items())
        raise MaskError("the rib spacing rbar needs two consecutive measured ribs on one side"
                        + (f" (left out: {skipped})" if skipped else ""))


def stage_lateral_borders(result: Reconstruction, inputs: ReconstructionInputs, original_lateral: Radiograph):
    from .lateral_borders import lateral_borders

    if inputs.lateral_points:
        result.lateral_points = points_on_frame(inputs.lateral_points, original_lateral, result.frame, LATERAL)
        result.sources["lateral points"] = GIVEN
    else:
        from .lateral_border_points import propose_lateral_points_from_pa

        result.lateral_points = propose_lateral_points_from_pa(result.lateral.pixels, result.frame,
                                                               result.measurements, result.lung_mask,
                                                               warn=result.warnings.append)
        result.sources["lateral points"] = AUTOMATIC
    result.borders = lateral_borders(result.lateral_points, result.frame.lateral_shape)


def stage_rib_cage(result: Reconstruction, progress):
    from .rib_cage import reconstruct_rib_cage

    result.rib_cage = reconstruct_rib_cage(result.rib_masks, result.measurements, result.borders, result.frame,
                                           progress=progress)
    for name, reason in result.rib_cage.skipped.items():
        result.warnings.append(f"{name} has no 3D model: {reason}")
    if not result.rib_cage.meshes:
        raise GeometryError("no rib could be reconstructed in 3D: " + "; ".join(result.rib_cage.skipped.values()))


def stage_lungs(result: Reconstruction, inputs: ReconstructionInputs, original_lateral: Radiograph, progress):
    from .lungs3d import LungOptions, reconstruct_lungs
    from .radiograph import load_mask_png

    if inputs.lung_mask_lateral:
        result.lung_mask_lateral = mask_on_frame(load_mask_png(inputs.lung_mask_lateral), original_lateral,
                                                 result.frame, f"lateral lung mask {inputs.lung_mask_lateral}")
        result.sources["lateral lung field"] = GIVEN
    elif result.options.lateral_lung_field:
        from .lateral_lung_field import segment_lateral_lung_field_or_none

        result.lung_mask_lateral = segment_lateral_lung_field_or_none(
            result.lateral.pixels, result.frame.spacing_mm, result.lung_mask, result.frame, warn=result.warnings.append)
        if result.lung_mask_lateral is not None:
            result.sources["lateral lung field"] = AUTOMATIC

    options = LungOptions()
    if result.options.reduction is not None:
        options.reduction = result.options.reduction
    if result.options.boolean_engine is not None:
        options.engine = result.options.boolean_engine
    result.lungs = reconstruct_lungs(result.lung_mask, result.rib_cage.all_interior_points(), result.frame,
                                     borders=result.borders, pa_image=result.pa.pixels,
                                     lateral_image=result.lateral.pixels, options=options, progress=progress,
                                     lateral_lung_mask=result.lung_mask_lateral, rotation=result.rib_cage.rotation)
    result.warnings += list(result.lungs.warnings)
    implausible = lung_volume_warning(result.lungs.volumes_ml)
    if implausible:
        result.warnings.append(implausible)


PLAUSIBLE_LUNGS_ML = (300.0, 12000.0)  # both lungs, from a small child to a large adult at full inspiration
TYPICAL_LUNGS_ML = 4000.0  # an adult's two lungs (the reference CT's: 3.7 L)


def lung_volume_warning(volumes_ml: dict) -> str | None:
    """A warning when both lungs together fall outside ``PLAUSIBLE_LUNGS_ML``: the pixel spacing is likely wrong
    (a PNG or JPEG without one is taken at 1 mm, geometry.md: a 1024 px pair then reads as a chest a metre tall,
    its lungs over 50 L each)."""
    total = float(sum(volumes_ml.values()))
    low, high = PLAUSIBLE_LUNGS_ML
    if low <= total <= high:
        return None
    scale = (total / TYPICAL_LUNGS_ML) ** (1.0 / 3.0)
    return (f"the lungs total {total / 1000:.1f} L, outside the plausible {low / 1000:g}-{high / 1000:g} L: the "
            f"pixel spacing is likely wrong (lengths look about {scale:.2g} x an adult's); give the real one with "
            "--spacing")


def stage_volume(result: Reconstruction, progress):
    from .volume_recon import clip_volume, lung_mask_volume, reconstruct_volume

    kwargs = {} if result.options.volume_method is None else {"method": result.options.volume_method}
    v = result.options.voxel_mm
    result.volume = reconstruct_volume(result.pa.pixels, result.lateral.pixels, result.frame, voxel_mm=v,
                                       progress=progress, **kwargs)
    mask = lung_mask_volume(result.lungs.merged(), result.volume.shape, v)
    result.volume_clipped = clip_volume(result.volume, mask)


def reconstruct(pa: Radiograph, lateral: Radiograph, inputs: ReconstructionInputs | None = None,
                options: ReconstructionOptions | None = None, progress=None, log=None) -> Reconstruction:
    """Run every stage on a PA + lateral pair (original images; resampled here to the frame)."""
    inputs, options = inputs or ReconstructionInputs(), options or ReconstructionOptions()
    report = progress or (lambda fraction, message: None)
    pa_frame, lateral_frame, frame, lateral, alignment = place_pair(pa, lateral, options)
    result = Reconstruction(pa_frame, lateral_frame, frame, options, alignment=alignment,
                            warnings=list(dict.fromkeys(pa.warnings + lateral.warnings)))
    if alignment is not None and (alignment.significant or not alignment.trusted):
        result.warnings.append(alignment.describe())
    steps = [
        ("lung fields", lambda sub: stage_lung_fields(result, inputs, pa, sub)),
        ("rib masks", lambda sub: stage_rib_masks(result, inputs, pa, sub)),
        ("rib measurements", lambda sub: stage_measurements(result)),
        ("lateral borders", lambda sub: stage_lateral_borders(result, inputs, lateral)),
        ("rib cage", lambda sub: stage_rib_cage(result, sub)),
        ("lungs", lambda sub: stage_lungs(result, inputs, lateral, sub)),
    ]
    if options.volume:
        steps.append(("volume", lambda sub: stage_volume(result, sub)))
    for index, (name, run) in enumerate(steps):
        start = time.perf_counter()
        report(index / len(steps), name)
        run(_sub_progress(report, index, len(steps), name))
        result.timings_s[name] = round(time.perf_counter() - start, 3)
        if log is not None:
            log(f"{name}: {result.timings_s[name]:.2f} s")
    report(1.0, "done")
    return result


def _sub_progress(report, index: int, count: int, name: str):
    def sub(fraction, message=""):
        report((index + min(max(float(fraction), 0.0), 1.0)) / count, f"{name}: {message}" if message else name)

    return sub


# --- outputs ---------------------------------------------------------------------------------

def peak_memory_mb() -> float:
    """Peak resident memory of this process (MB)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 1e6 if sys.platform == "darwin" else peak / 1e3


def summary(result: Reconstruction) -> dict:
    """``summary.json``: lung volumes (mL), timings (s), peak memory, parameters, sources, warnings."""
    document = {
        "version": __version__,
        "frame": result.frame.to_dict(),
        "inputs": {view.view: {"source": view.source, "spacing_mm": list(view.spacing_mm), "history": view.history}
                   for view in (result.pa, result.lateral)},
        "sources": result.sources,
        "view_alignment": None if result.alignment is None else vars(result.alignment),
        "options": {k: v for k, v in vars(result.options).items()},
        "timings_s": dict(result.timings_s, total=round(sum(result.timings_s.values()), 3)),
        "peak_memory_mb": round(peak_memory_mb(), 1),
        "warnings": result.warnings,
    }
    if result.measurements is not None and result.measurements.spacings_px:
        document["rbar_mm"] = round(result.measurements.rbar_mm, 3)
    if result.rib_cage is not None:
        document["ribs_reconstructed"] = sorted(result.rib_cage.meshes)
        document["ribs_skipped"] = result.rib_cage.skipped
    if result.lungs is not None:
        document["lung_volumes_ml"] = {k: round(float(v), 1) for k, v in result.lungs.volumes_ml.items()}
    return document


def write_reconstruction(result: Reconstruction, out_dir, report: bool = True) -> list[str]:
    """Write the ``reconstruct`` outputs of ``cli.md`` into ``out_dir``; return the paths written."""
    from .frame_volume import write_frame_volume
    from .lateral_borders import write_lateral_borders_json
    from .radiograph import save_mask_png

    out = Path(out_dir)
    (out / "ribs").mkdir(parents=True, exist_ok=True)
    written = []

    def done(path):
        written.append(str(path))
        return path

    save_mask_png(done(out / "lung_mask_pa.png"), result.lung_mask)
    if result.lung_mask_lateral is not None:
        save_mask_png(done(out / "lung_mask_lateral.png"), result.lung_mask_lateral)
    for name, mask in sorted(result.rib_masks.items()):
        save_mask_png(done(out / "ribs" / f"{name}.png"), mask)
    if result.rib_seeds:
        from .points import pixels_to_ras, write_markups_json

        write_markups_json(done(out / "rib_seeds.mrk.json"), pixels_to_ras(result.rib_seeds, result.frame, PA),
                           name="Rib seeds")
    if result.measurements is not None:
        result.measurements.write_json(done(out / "measurements.json"))
    if result.borders:
        from .points import pixels_to_ras, write_markups_json

        write_lateral_borders_json(done(out / "lateral_borders.json"), result.borders, result.frame)
        write_markups_json(done(out / "lateral_points.mrk.json"),
                           pixels_to_ras(result.lateral_points, result.frame, LATERAL), name="Lateral points")
    if result.rib_cage is not None:
        from .rib_cage import write_ribs_vtp

        write_ribs_vtp(done(out / "ribs.vtp"), result.rib_cage)
    if result.lungs is not None:
        from .lungs3d import write_lungs_vtp

        write_lungs_vtp(done(out / "lungs.vtp"), result.lungs)
    if result.volume is not None:
        write_frame_volume(done(out / "volume.nrrd"), result.volume, result.options.voxel_mm)
        write_frame_volume(done(out / "volume_clipped.nrrd"), result.volume_clipped, result.options.voxel_mm)
    with open(done(out / "summary.json"), "w") as handle:
        json.dump(summary(result), handle, indent=2)
    if report:
        from .report import write_report

        write_report(done(out / "report.html"), result)
    return written
