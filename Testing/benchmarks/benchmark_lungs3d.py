"""Benchmark of the 3D lungs (method.md section 5): per case, per input and per stage.

    OMP_NUM_THREADS=1 python Testing/benchmarks/benchmark_lungs3d.py [--quick | --held-out]

Cases are simulated radiographs of the reference CT (spacing mm, rotation deg, noise).
Inputs per case:

- ``plain/silhouette``: the paper's construction from the true PA lung silhouette
  (``lung_mask_pa_any``, any lung on the ray) -- the issue's reference figure;
- ``plain/field``: the paper's construction from the true PA lung field (``lung_mask_pa``,
  what a radiologist draws: stops at the heart and the diaphragm);
- ``support/field``: beyond the paper, convex fields inside the cage with the anatomical priors of
  ``LungOptions`` (heart's notch in front, posterior recess below the field, paravertebral band);
- ``support/field+lat``: the same with the true lateral lung field (``lung_mask_lateral``);
- ``plain/field+lat``: the paper's construction cut by the lateral field as well;
- ``support/f+lat+rot``: the same with ``LungOptions(rotation="from_cage")``: each lung cut to its part of
  the lateral field by the rib cage's rotation estimate (``RibCage.rotation``, printed per case);
- ``prev support/f+lat``: the support as it was before the anterior wedge and the dome-free PA rays
  (``anterior_medial_mm=0, pa_rays_below_dome=False, surface_level=0.5``), for the before/after comparison;
- ``e2e/...``: end to end from the images: lung fields by ``segment_lung_fields``, ribs by
  ``segment_ribs`` from the simulated user's seeds, lateral borders from the simulated clicks;
  ``e2e support/f+autolat`` adds the automatic lateral lung field (``segment_lateral_lung_field``,
  as the pipeline does by default), ``e2e support/f+autolat+rot`` the rotation as well.

Rib-cage interior points: the real rib stage (``rib_cage.reconstruct_rib_cage`` from the true
rib masks, their measurements and the true lateral border points); ``stand-in`` rows use the
voxels of the true 3D ribs instead (a dev stand-in: the hull of the true ribs).

Scores per stage (intersection = the paper's Boolean result, final = refined output):
Dice and Jaccard with the CT's lungs (both lungs, mean of left/right), mean and 95 %
surface distance (mm), volume error (%), and voxel-wise (both lungs together, final rows) the
fraction of our lung mask inside the CT lungs (``inside``) and of the CT lungs covered (``cover``);
for the support inputs, where the mean distance
comes from (``distance_by_region``: height x medial/lateral, mean mm and share). Then:
the Boolean engines (manifold3d vs VTK: time, success, watertight result, Dice), the
refinement reduction sweep that sets the default (the reduction with the best mean Dice over
all cases and support inputs), and the slider update time (decimation + Loop subdivision, both lungs, median of 15).

``--held-out`` runs only the default (``support/field+lat``, true inputs) on settings no default was chosen on
(``HELD_OUT``, up to +-10 deg) and prints their scores against the issue's targets.
``--automatic`` runs the whole pipeline with nothing clicked (automatic rib seeds and lateral points, as a user
who gives only the two images) on ``CASES`` and ``HELD_OUT`` and prints the lungs against the end-to-end targets.
"""

import argparse
import faulthandler
import multiprocessing
import statistics
import time

import numpy as np

from XrayRibLungReconLib import lungs3d
from XrayRibLungReconLib.errors import XrayReconError
from XrayRibLungReconLib.geometry import volume_index_to_ras
from XrayRibLungReconLib.lateral_borders import lateral_borders
from XrayRibLungReconLib.lung_fields import segment_lung_fields
from XrayRibLungReconLib.rib_cage import reconstruct_rib_cage
from XrayRibLungReconLib.ribs import measure_ribs
from XrayRibLungReconLib.scores import volume_scores
from XrayRibLungReconLib.simulation import SimulationSettings, load_reference_ct, simulate

CASES = [(1.0, 0.0, 0.0), (1.4, 5.0, 0.02), (0.7, -5.0, 0.0), (1.0, -8.0, 0.02)]  # the last not used for defaults
QUICK = [(1.0, 0.0, 0.0)]
HELD_OUT = [(0.7, 0.0, 0.0), (1.4, -5.0, 0.0), (1.0, 8.0, 0.0), (0.9, 10.0, 0.0), (1.2, -10.0, 0.01)]
REDUCTIONS = (0.0, 0.5, 0.7, 0.8, 0.9, 0.95)
PREVIOUS = {"method": "support", "anterior_medial_mm": 0.0, "pa_rays_below_dome": False,
            "surface_level": 0.5}  # the support's defaults before the anterior wedge, dome-free rays and level
ROTATED = {"method": "support", "rotation": "from_cage"}  # each lung its part of the lateral field (RibCage.rotation)
DICE_TOLERANCE = 0.001  # the default is the largest reduction within this of the best mean Dice (smoother)


def lung_scores(meshes: dict, sim, voxelwise: bool = False) -> dict:
    """Both lungs against the truth: mean Dice/Jaccard/distances of the two sides, total volume error; with
    ``voxelwise`` also the share of our lung voxels inside the CT lungs and of the CT lungs covered (both lungs)."""
    v = sim.meta["labels_3d"]["voxel_mm"]
    per = [volume_scores(meshes[side], sim.lungs_3d, v, label=lungs3d.LUNG_LABELS[side]) for side in lungs3d.SIDES]
    pred = sum(s["pred_volume_ml"] for s in per)
    truth = sum(s["truth_volume_ml"] for s in per)
    out = {"dice": np.mean([s["dice"] for s in per]), "jaccard": np.mean([s["jaccard"] for s in per]),
           "msd": np.mean([s["mean_surface_distance_mm"] for s in per]),
           "hd95": np.mean([s["hausdorff95_mm"] for s in per]), "vol_err": 100.0 * (pred / truth - 1.0)}
    if voxelwise:
        from XrayRibLungReconLib.scores import voxelize_mesh

        ct = sim.lungs_3d > 0
        ours = np.zeros(ct.shape, bool)
        for side in lungs3d.SIDES:
            ours |= voxelize_mesh(meshes[side], ct.shape, v)
        both = np.count_nonzero(ours & ct)
        out["inside"] = both / max(np.count_nonzero(ours), 1)
        out["cover"] = both / max(np.count_nonzero(ct), 1)
    return out


def distance_by_region(meshes: dict, sim) -> str:
    """Where the mean surface distance comes from: per lung, the mean distance (mm) of the prediction's and
    the truth's surface points to the other surface, split by height (base < 20 % of the truth's height <
    mid < 80 % < apex) and medial/lateral of the truth's centre, each with its share (%) of the sum."""
    from scipy.spatial import cKDTree

    from XrayRibLungReconLib.scores import mask_surface_points, mesh_surface_points

    v = sim.meta["labels_3d"]["voxel_mm"]
    parts = []
    for side in lungs3d.SIDES:
        truth = mask_surface_points(sim.lungs_3d == lungs3d.LUNG_LABELS[side], v)
        pred = mesh_surface_points(meshes[side], 0.5)
        low, high = truth[:, 2].min(), truth[:, 2].max()
        centre = truth[:, 0].mean()
        for name, pts, other in (("pred", pred, truth), ("truth", truth, pred)):
            dist = cKDTree(other).query(pts)[0]
            height = (pts[:, 2] - low) / (high - low)
            lateral = pts[:, 0] < centre if side == "left" else pts[:, 0] > centre
            cells = []
            for hname, hsel in (("base", height < 0.2), ("mid", (height >= 0.2) & (height < 0.8)),
                                ("apex", height >= 0.8)):
                for mname, msel in (("med", ~lateral), ("lat", lateral)):
                    sel = hsel & msel
                    if sel.any():
                        share = 100 * dist[sel].sum() / dist.sum()
                        cells.append(f"{hname}/{mname} {dist[sel].mean():4.1f}({share:2.0f}%)")
            parts.append(f"{'':>16}   {side:>5} {name:>5}->other mean {dist.mean():4.1f}: {'  '.join(cells)}")
    return "\n".join(parts)


def row(case, inputs, stage, scores, seconds="") -> str:
    voxelwise = f" {scores['inside']:6.3f} {scores['cover']:6.3f}" if "inside" in scores else ""
    return (f"{case:>16} {inputs:>24} {stage:>12} {scores['dice']:6.3f} {scores['jaccard']:6.3f} "
            f"{scores['msd']:6.2f} {scores['hd95']:6.1f} {scores['vol_err']:+7.1f} {seconds:>8}{voxelwise}")


def stand_in_points(sim, count: int = 6000) -> np.ndarray:
    """DEV STAND-IN: voxel centres (RAS mm) of the true 3D ribs, a random subset."""
    index = np.argwhere(sim.ribs_3d > 0)
    rng = np.random.default_rng(0)
    index = index[rng.choice(len(index), min(count, len(index)), replace=False)]
    return volume_index_to_ras(index.astype(float), sim.meta["labels_3d"]["voxel_mm"])


def rib_stage(sim, rib_masks):
    """The rib stage's ``RibCage`` from ``rib_masks`` and the true lateral border points."""
    measurements = measure_ribs(rib_masks, sim.frame.spacing_mm)
    return reconstruct_rib_cage(rib_masks, measurements, lateral_borders(sim.lateral_points), sim.frame)


def rib_stage_points(sim, rib_masks) -> np.ndarray:
    return rib_stage(sim, rib_masks).all_interior_points()


def end_to_end_inputs(sim):
    """Lung fields, rib masks and the lateral lung field segmented from the simulated images (seeds as a user
    clicks them); the lateral field is None when its segmentation gives up."""
    from XrayRibLungReconLib.lateral_lung_field import segment_lateral_lung_field_or_none
    from XrayRibLungReconLib.rib_segmentation import segment_ribs

    fields = segment_lung_fields(sim.pa)
    ribs = segment_ribs(sim.pa.pixels, sim.frame.spacing_mm, sim.rib_seeds, lung_mask=fields.mask)
    lateral = segment_lateral_lung_field_or_none(sim.lateral.pixels, sim.frame.spacing_mm, fields.mask, sim.frame)
    return fields.mask, ribs, lateral


def _one_engine(sim, points, engine, queue) -> None:
    """Both lungs by one Boolean engine; puts (seconds, ok, watertight, dice, failures) on the queue."""
    fields = lungs3d.split_lung_mask(sim.truth_masks["lung_mask_pa"], sim.frame)
    hull = lungs3d.cage_hull(points)
    a_range = (points[:, 1].min() - 5.0, points[:, 1].max() + 5.0)
    step = 3.0 / sim.frame.spacing_mm
    meshes, seconds, failures, closed = {}, 0.0, [], 0
    for side in lungs3d.SIDES:
        extrusion = lungs3d.extrude_contour(lungs3d.field_contour_px(fields[side], step), sim.frame, a_range)
        start = time.perf_counter()
        try:
            meshes[side] = lungs3d.boolean_intersection(extrusion, hull, engine)
            closed += lungs3d.is_watertight(meshes[side])
        except lungs3d.GeometryError as exc:
            failures.append(f"{side}: {exc}")
        seconds += time.perf_counter() - start
    dice = lung_scores(meshes, sim)["dice"] if len(meshes) == 2 else float("nan")
    queue.put((seconds, len(meshes), closed, dice, failures))


def engine_rows(sim, points, case) -> list[str]:
    """Both Boolean engines on the plain construction's inputs, each in a child process (VTK's filter
    can crash: a crash counts as a failure of both lungs)."""
    context = multiprocessing.get_context("fork")
    out = []
    for engine in lungs3d.ENGINES:
        queue = context.Queue()
        child = context.Process(target=_one_engine, args=(sim, points, engine, queue))
        child.start()
        child.join(300)
        if child.is_alive():
            child.kill()
        if queue.empty():
            out.append(f"{case:>16} {engine:>9} CRASHED (exit code {child.exitcode}): ok 0/2")
            continue
        seconds, ok, closed, dice, failures = queue.get()
        out.append(f"{case:>16} {engine:>9} {seconds * 1000:9.1f} ms  ok {ok}/2  watertight {closed}/2  "
                   f"dice {dice:.3f}  {'; '.join(failures)[:120]}")
    return out


class Printing(list):
    """A list of lines that prints each line as it is added."""

    def append(self, line):
        print(line, flush=True)
        super().append(line)


def held_out(ct) -> None:
    """The default lung stage from the true inputs (PA and lateral fields, rib stage on the true rib masks and
    points) on ``HELD_OUT``, against the issue's targets."""
    print(f"{'case':>16} {'dice':>6} {'msd':>6} {'hd95':>6} {'vol%':>7}  rotation estimate", flush=True)
    worst = {"dice": 1.0, "msd": 0.0, "vol_err": 0.0}
    for spacing, rotation, noise in HELD_OUT:
        sim = simulate(ct, SimulationSettings(spacing_mm=spacing, rotation_deg=rotation, noise=noise))
        cage = rib_stage(sim, sim.rib_masks)
        models = lungs3d.reconstruct_lungs(sim.truth_masks["lung_mask_pa"], cage.all_interior_points(), sim.frame,
                                           lateral_lung_mask=sim.truth_masks["lung_mask_lateral"],
                                           rotation=cage.rotation)
        s = lung_scores(models.meshes, sim)
        print(f"{spacing:g}mm {rotation:+g}deg n{noise:g}".rjust(16)
              + f" {s['dice']:6.3f} {s['msd']:6.2f} {s['hd95']:6.1f} {s['vol_err']:+7.1f}  "
              f"{cage.rotation.angle_deg:+.1f} deg", flush=True)
        worst = {"dice": min(worst["dice"], s["dice"]), "msd": max(worst["msd"], s["msd"]),
                 "vol_err": max(worst["vol_err"], abs(s["vol_err"]))}
    print(f"worst: dice {worst['dice']:.3f} (target >= 0.80), mean distance {worst['msd']:.2f} mm (target <= 5), "
          f"volume error {worst['vol_err']:.1f} % (target <= 15)")


def automatic(ct) -> None:
    """The lungs of ``pipeline.reconstruct`` from the two images alone (no seeds, no points) against the
    end-to-end targets; the ribs it found and the warnings on the cage."""
    from XrayRibLungReconLib.pipeline import ReconstructionInputs, ReconstructionOptions, reconstruct

    print(f"{'case':>16} {'dice':>6} {'msd':>6} {'hd95':>6} {'vol%':>7} {'ribs':>5}  warnings on the cage", flush=True)
    worst = {"dice": 1.0, "vol_err": 0.0}
    failed = 0
    for spacing, rotation, noise in CASES + HELD_OUT:
        sim = simulate(ct, SimulationSettings(spacing_mm=spacing, rotation_deg=rotation, noise=noise))
        try:
            result = reconstruct(sim.pa, sim.lateral, ReconstructionInputs(), ReconstructionOptions(volume=False))
        except XrayReconError as exc:  # the pipeline's clear refusal: a miss, and the next case still runs
            failed += 1
            print(f"{spacing:g}mm {rotation:+g}deg n{noise:g}".rjust(16) + f"  FAILED: {exc}", flush=True)
            continue
        s = lung_scores(result.lungs.meshes, sim)
        cage_warnings = [w.split(" (")[0] for w in result.warnings if "rib cage ends" in w]
        print(f"{spacing:g}mm {rotation:+g}deg n{noise:g}".rjust(16)
              + f" {s['dice']:6.3f} {s['msd']:6.2f} {s['hd95']:6.1f} {s['vol_err']:+7.1f} "
              f"{len(result.rib_cage.meshes):5d}  {'; '.join(cage_warnings)}", flush=True)
        worst = {"dice": min(worst["dice"], s["dice"]), "vol_err": max(worst["vol_err"], abs(s["vol_err"]))}
    print(f"worst: dice {worst['dice']:.3f} (target >= 0.75), volume error {worst['vol_err']:.1f} % (target <= 20)"
          + (f"; {failed} case(s) FAILED" if failed else ""))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="one case")
    mode.add_argument("--held-out", action="store_true", help="the default on the held-out settings only")
    mode.add_argument("--automatic", action="store_true", help="the whole pipeline with nothing clicked")
    args = parser.parse_args()
    faulthandler.enable()  # VTK's Boolean filter can crash: say where
    ct = load_reference_ct()
    if args.held_out or args.automatic:
        (held_out if args.held_out else automatic)(ct)
        return
    options = lungs3d.LungOptions()
    print(f"defaults: method {options.method}, engine {options.engine}, reduction {options.reduction}, "
          f"subdivisions {options.subdivisions}, voxel {options.voxel_mm} mm, manifold3d "
          f"{'yes' if lungs3d.manifold3d is not None else 'NO'}")
    header = (f"{'case':>16} {'inputs':>24} {'stage':>12} {'dice':>6} {'jacc':>6} {'msd':>6} {'hd95':>6} "
              f"{'vol%':>7} {'time s':>8} {'inside':>6} {'cover':>6}")
    print(header, flush=True)
    results, engines, sweep, slider = Printing(), [], {r: [] for r in REDUCTIONS}, []
    for spacing, rotation, noise in QUICK if args.quick else CASES:
        case = f"{spacing:g}mm {rotation:+g}deg n{noise:g}"
        sim = simulate(ct, SimulationSettings(spacing_mm=spacing, rotation_deg=rotation, noise=noise))
        masks = sim.truth_masks
        start = time.perf_counter()
        cage = rib_stage(sim, sim.rib_masks)
        points = cage.all_interior_points()
        rib_seconds = time.perf_counter() - start
        rotations = {"true": cage.rotation}
        lat = masks["lung_mask_lateral"]
        runs = [("plain/silhouette", masks["lung_mask_pa_any"], None, "plain", points),
                ("plain/field", masks["lung_mask_pa"], None, "plain", points),
                ("plain/field+lat", masks["lung_mask_pa"], lat, "plain", points),
                ("support/field", masks["lung_mask_pa"], None, "support", points),
                ("prev support/f+lat", masks["lung_mask_pa"], lat, PREVIOUS, points),
                ("support/field+lat", masks["lung_mask_pa"], lat, "support", points),
                ("support/f+lat+rot", masks["lung_mask_pa"], lat, ROTATED, points)]
        if not results:  # the dev stand-in, first case only
            runs += [("stand-in plain/field", masks["lung_mask_pa"], None, "plain", stand_in_points(sim)),
                     ("stand-in support/f+lat", masks["lung_mask_pa"], lat, "support", stand_in_points(sim))]
        try:
            e2e_mask, e2e_ribs, e2e_lat = end_to_end_inputs(sim)
            e2e_cage = rib_stage(sim, e2e_ribs)
            e2e_points = e2e_cage.all_interior_points()
            rotations["e2e"] = e2e_cage.rotation
            runs.append(("e2e support/field", e2e_mask, None, "support", e2e_points))
            if e2e_lat is not None:
                runs.append(("e2e support/f+autolat", e2e_mask, e2e_lat, "support", e2e_points))
                runs.append(("e2e support/f+autolat+rot", e2e_mask, e2e_lat, ROTATED, e2e_points))
            else:
                results.append(f"{case:>16} the automatic lateral lung field gave up")
            runs.append(("e2e plain/field", e2e_mask, None, "plain", e2e_points))
        except Exception as exc:  # report, keep benchmarking
            results.append(f"{case:>16} end to end failed: {type(exc).__name__}: {exc}")
        results.append(f"{case:>16} rib stage (interior points from true rib masks): {len(points)} points, "
                       f"{rib_seconds:.2f} s; rotation estimate "
                       + ", ".join(f"{k} {r.angle_deg:+.1f} deg" for k, r in rotations.items() if r is not None))
        for inputs, pa_mask, lat_mask, method, pts in runs:
            run_options = lungs3d.LungOptions(**method) if isinstance(method, dict) else lungs3d.LungOptions(method)
            method = run_options.method
            try:
                models = lungs3d.reconstruct_lungs(pa_mask, pts, sim.frame, options=run_options,
                                                   lateral_lung_mask=lat_mask,
                                                   rotation=rotations["e2e" if inputs.startswith("e2e") else "true"])
            except lungs3d.GeometryError as exc:
                results.append(f"{case:>16} {inputs:>24} FAILED: {exc}")
                continue
            timing = models.timings_s
            if method == "plain":  # the support runs share this stage with the plain ones
                results.append(row(case, inputs, "intersection", lung_scores(models.stages["intersection"], sim),
                                   f"{timing['intersection']:.2f}"))
            if method == "support":
                results.append(row(case, inputs, "support", lung_scores(models.stages["support"], sim),
                                   f"{timing['support']:.2f}"))
            results.append(row(case, inputs, "final", lung_scores(models.meshes, sim, voxelwise=True),
                               f"{timing['total']:.2f}"))
            if inputs in ("support/field", "support/field+lat"):
                results.append(distance_by_region(models.meshes, sim))
            if models.warnings:
                results.append(f"{'':>16} warnings: {'; '.join(models.warnings)}")
            if inputs in ("support/field", "support/field+lat"):
                raw = models.stages["support"]
                refiners = {side: lungs3d.LungRefiner(raw[side], options.subdivisions) for side in lungs3d.SIDES}
                for reduction in REDUCTIONS:
                    meshes = {side: r.refine(reduction) for side, r in refiners.items()}
                    sweep[reduction].append(lung_scores(meshes, sim)["dice"])
                times = []
                for _ in range(15):
                    start = time.perf_counter()
                    for refiner in refiners.values():
                        refiner.refine(options.reduction)
                    times.append(time.perf_counter() - start)
                slider.append(statistics.median(times))
        engines.extend(engine_rows(sim, points, case))

    print("\nBoolean engines (plain construction, true PA field, real rib stage), both lungs:")
    print("\n".join(engines))
    print("\nReduction sweep (support inputs, real rib stage): mean Dice over cases")
    for reduction, values in sweep.items():
        print(f"  reduction {reduction:4.2f}: dice {np.mean(values):.4f} (n={len(values)})")
    best = max(sweep, key=lambda r: np.mean(sweep[r]))
    chosen = max(r for r in sweep if np.mean(sweep[r]) >= np.mean(sweep[best]) - DICE_TOLERANCE)
    print(f"  best reduction {best:.2f}; largest within {DICE_TOLERANCE} Dice of it: {chosen:.2f} "
          f"(default in LungOptions: {options.reduction})")
    print(f"\nslider update (decimation + Loop, both lungs, reduction {options.reduction}): median "
          f"{1000 * statistics.median(slider):.1f} ms over cases (per case: "
          f"{', '.join(f'{1000 * s:.1f}' for s in slider)} ms)")


if __name__ == "__main__":
    main()
