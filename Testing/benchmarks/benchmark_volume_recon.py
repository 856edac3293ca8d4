"""Benchmark of the two-view volume reconstruction and its clipping to the lungs (method.md section 6).

    OMP_NUM_THREADS=1 python Testing/benchmarks/benchmark_volume_recon.py [--quick]

Simulated radiographs of the reference CT (spacing, rotation, noise sweep), reconstructed at
1 mm by every method (``volume_recon.METHODS``), are scored against the CT resampled into
the image frame the way ``simulation.simulate`` places it (contrast removed, rotated about
the vertical axis, attenuation ``mu`` of ``simulation.attenuation`` divided by ``mu`` of water,
nearest-neighbour to 1 mm frame voxels, like ``simulation.frame_labels``).

Intensity normalization of PSNR: each volume (the reconstruction and the CT reference) is
mapped on its own to 0..1 by its 1st and 99th percentile (over the whole frame for the
unclipped volume, over the mask voxels for the clipped one), so no scale is fitted to the
truth; PSNR = 10 log10(1 / MSE). NCC is the Pearson correlation over the same voxels. The
clipped volume is compared with the CT reference clipped by the same mask.

Lung masks that clip the volume (the table says which):

- ``final``: the pipeline's lungs (its rib cage and lung stage, defaults) from the true 2D inputs (PA and
  lateral lung fields, rib masks, lateral points), as ``validate`` runs them: the issue's figure;
- ``l3d-pln``: the paper's plain construction (``lungs3d.reconstruct_lungs``, method plain) from the true
  PA and lateral lung fields, with the *true* rib voxels (every 7th) as the rib-cage interior points;
- ``hull``: stand-in, the paper's plain construction done here as voxels: the true PA lung field
  (``truth_masks['lung_mask_pa']``) extruded along A, intersected with the true lateral lung field
  (``truth_masks['lung_mask_lateral']``) extruded along R; turned into a mesh (marching cubes) and
  voxelized back by ``lung_mask_volume`` (with its default ``surface``, as the pipeline clips);
- ``hull-any``: the same with the PA mask of any lung on the ray (``lung_mask_pa_any``): what the
  construction could cover if the PA field included the lung behind the heart and diaphragm;
- ``truth``: the CT's own lungs (``lungs_3d``), an upper bound.

"Non-zero" voxels of a clipped volume are those with a value != 0 (exactly); ``pos in`` counts
only voxels > 0 (FBP has negative values inside the mask, which a viewer's transfer function hides).

Time and peak memory of reconstruction + clipping (``lung_mask_volume`` of the final lung
meshes, else of the hull mesh, and ``clip_volume``) are measured in a fresh subprocess
(peak resident memory ``VmHWM``; the imports and loaded inputs alone are reported as the
baseline) for the 512 px pair (0.7 mm spacing, 514 px wide) and a 2048 px class pair made by
resampling it to 0.7/4 mm (2056 px wide).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))

SWEEP = [(0.7, 0.0, 0.0), (1.0, 0.0, 0.02), (1.4, 10.0, 0.02)]
QUICK = [(1.4, 10.0, 0.02)]
VOXEL_MM = 1.0


# --- CT reference in the frame ----------------------------------------------------------------
def ct_attenuation_in_frame(ct, settings, voxel_mm: float) -> np.ndarray:
    """The CT's attenuation relative to water on the frame grid, placed as ``simulate`` places it."""
    from scipy import ndimage

    from XrayRibLungReconLib import simulation as sim

    body = sim.body_mask(ct.hu)
    centre = ndimage.center_of_mass(body.any(axis=0))
    hu = sim.remove_contrast_medium(ct.hu, ct.labels, ct)
    if settings.rotation_deg:
        hu = sim.rotate_about_vertical(np.where(body, hu, -1000.0), settings.rotation_deg, centre,
                                       ct.spacing_mm[1:], order=1)
        body = sim.rotate_about_vertical(body.astype(np.uint8), settings.rotation_deg, centre,
                                         ct.spacing_mm[1:], 0) > 0
    mu = sim.attenuation(hu, body, settings) / settings.mu_water_per_mm
    return sim.frame_labels(mu, ct.spacing_mm, voxel_mm)


def fit_shape(volume: np.ndarray, shape) -> np.ndarray:
    """Crop or zero-pad a volume to ``shape`` (frame grids may differ by a voxel of rounding)."""
    out = np.zeros(shape, volume.dtype)
    n = [min(a, b) for a, b in zip(shape, volume.shape)]
    out[: n[0], : n[1], : n[2]] = volume[: n[0], : n[1], : n[2]]
    return out


# --- scores -----------------------------------------------------------------------------------
def unit_range(values: np.ndarray) -> np.ndarray:
    lo, hi = np.percentile(values, [1, 99])
    return (values - lo) / max(hi - lo, 1e-12)


def psnr(recon: np.ndarray, reference: np.ndarray) -> float:
    mse = float(np.mean((unit_range(recon) - unit_range(reference)) ** 2))
    return 10.0 * np.log10(1.0 / max(mse, 1e-12))


def ncc(recon: np.ndarray, reference: np.ndarray) -> float:
    a = recon.ravel().astype(np.float64) - recon.mean()
    b = reference.ravel().astype(np.float64) - reference.mean()
    return float(a @ b / np.sqrt((a @ a) * (b @ b)))


def clipped_scores(clipped: np.ndarray, mask: np.ndarray, lungs: np.ndarray, reference: np.ndarray) -> dict:
    nonzero = clipped != 0
    positive = clipped > 0
    return {
        "nonzero_in": float(np.count_nonzero(nonzero & lungs) / max(np.count_nonzero(nonzero), 1)),
        "pos_in": float(np.count_nonzero(positive & lungs) / max(np.count_nonzero(positive), 1)),
        "covered": float(np.count_nonzero(nonzero & lungs) / np.count_nonzero(lungs)),
        "psnr": psnr(clipped[mask], reference[mask]),
        "ncc": ncc(clipped[mask], reference[mask]),
    }


# --- lung masks -------------------------------------------------------------------------------
def mask_to_mesh(mask: np.ndarray, voxel_mm: float):
    """Closed triangle mesh (frame RAS mm) of a frame mask (marching cubes at 0.5)."""
    from skimage.measure import marching_cubes

    from XrayRibLungReconLib.geometry import volume_index_to_ras
    from XrayRibLungReconLib.scores import polydata_from_arrays

    verts, faces, _, _ = marching_cubes(np.pad(mask.astype(np.float32), 1), level=0.5)
    return polydata_from_arrays(volume_index_to_ras(verts - 1.0, voxel_mm), faces)


def plain_hull_mask(sim, shape, voxel_mm: float, pa_field: str = "lung_mask_pa") -> np.ndarray:
    """Stand-in lungs: the true PA lung field (``truth_masks[pa_field]``) extruded along A intersected
    with the true lateral lung field extruded along R (the visual hull of the two fields), on the frame grid."""
    from XrayRibLungReconLib.geometry import resample_mask

    s = sim.frame.spacing_mm
    pa = fit_shape(resample_mask(sim.truth_masks[pa_field], s, voxel_mm)[..., None], (shape[0], shape[1], 1))
    lateral = fit_shape(resample_mask(sim.truth_masks["lung_mask_lateral"], s, voxel_mm)[..., None],
                        (shape[0], shape[2], 1))
    return pa[:, :, 0][:, :, None] & lateral[:, :, 0][:, None, :]


def pipeline_lungs(sim) -> list:
    """The pipeline's own lungs (``pipeline.reconstruct`` with its default rib cage and lung stage, no
    volume) from the true 2D inputs: PA and lateral lung fields, rib masks and lateral points, as
    ``validate`` runs them."""
    from XrayRibLungReconLib.pipeline import ReconstructionInputs, ReconstructionOptions, reconstruct
    from XrayRibLungReconLib.simulation import write_simulation

    with tempfile.TemporaryDirectory() as work:
        write_simulation(sim, work)
        truth = os.path.join(work, "truth")
        inputs = ReconstructionInputs(lung_mask_pa=os.path.join(truth, "lung_mask_pa.png"),
                                      lung_mask_lateral=os.path.join(truth, "lung_mask_lateral.png"),
                                      rib_masks=os.path.join(truth, "ribs"),
                                      lateral_points=os.path.join(truth, "lateral_points.mrk.json"))
        result = reconstruct(sim.pa, sim.lateral, inputs, ReconstructionOptions(volume=False))
    return list(result.lungs.meshes.values())


def lungs3d_meshes(sim) -> tuple[dict, dict]:
    """Lung masks from the lung stage: ``final``, the pipeline's lungs from the true 2D inputs
    (``pipeline_lungs``), and ``l3d-pln``, the paper's plain construction on the true PA and lateral
    lung fields with the *true* rib voxels as the rib-cage interior points:
    ({mask name: meshes}, {mask name: why it did not run})."""
    from XrayRibLungReconLib import lungs3d
    from XrayRibLungReconLib.geometry import volume_index_to_ras

    meshes, failures = {}, {}
    try:
        meshes["final"] = pipeline_lungs(sim)
    except Exception as exc:  # noqa: BLE001 - reported in the table, the other masks still run
        failures["final"] = f"{type(exc).__name__}: {exc}"
    ribs = np.argwhere(sim.ribs_3d > 0)[::7]
    points = volume_index_to_ras(ribs.astype(float), sim.meta["labels_3d"]["voxel_mm"])
    try:
        models = lungs3d.reconstruct_lungs(sim.truth_masks["lung_mask_pa"], points, sim.frame,
                                           pa_image=sim.pa.pixels, lateral_image=sim.lateral.pixels,
                                           options=lungs3d.LungOptions(method="plain"),
                                           lateral_lung_mask=sim.truth_masks["lung_mask_lateral"])
        meshes["l3d-pln"] = list(models.meshes.values())
    except Exception as exc:  # noqa: BLE001
        failures["l3d-pln"] = f"{type(exc).__name__}: {exc}"
    return meshes, failures


# --- time and memory in a subprocess -------------------------------------------------------------
def peak_rss_mb() -> float:
    """Peak resident memory (MB) of this process since its exec: ``VmHWM`` (``ru_maxrss`` of an exec'd
    child would start from the forking parent's peak on Linux), ``ru_maxrss`` where /proc is missing."""
    try:
        with open("/proc/self/status") as handle:
            for line in handle:
                if line.startswith("VmHWM:"):
                    return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def child(args) -> None:
    """Reconstruct + clip one saved pair; print JSON with seconds and peak memory."""
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

    from XrayRibLungReconLib.geometry import ImageFrame
    from XrayRibLungReconLib.volume_recon import clip_volume, lung_mask_volume, reconstruct_volume

    data = np.load(args.child)
    frame = ImageFrame.from_dict(json.loads(str(data["frame"])))
    reader = vtkXMLPolyDataReader()
    reader.SetFileName(args.mesh)
    reader.Update()
    mesh = reader.GetOutput()
    pa, lateral = data["pa"], data["lateral"]
    base_mb = peak_rss_mb()
    start = time.perf_counter()
    volume = reconstruct_volume(pa, lateral, frame, VOXEL_MM, args.method)
    recon_s = time.perf_counter() - start
    mask = lung_mask_volume(mesh, volume.shape, VOXEL_MM)
    clipped = clip_volume(volume, mask)
    total_s = time.perf_counter() - start
    peak_mb = peak_rss_mb()
    print(json.dumps({"recon_s": recon_s, "total_s": total_s, "peak_mb": peak_mb, "base_mb": base_mb,
                      "shape": list(clipped.shape), "pa_shape": list(pa.shape)}))


def timed_run(pa, lateral, frame, mesh_path, method: str, work: str) -> dict:
    path = os.path.join(work, f"pair_{pa.shape[0]}_{method}.npz")
    np.savez(path, pa=pa, lateral=lateral, frame=json.dumps(frame.to_dict()))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    result = subprocess.run([sys.executable, __file__, "--child", path, "--mesh", mesh_path, "--method", method],
                            capture_output=True, text=True, env=env, check=True)
    return json.loads(result.stdout.strip().splitlines()[-1])


def write_mesh(mesh, path: str) -> None:
    from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter

    writer = vtkXMLPolyDataWriter()
    writer.SetFileName(path)
    writer.SetInputData(mesh)
    writer.Write()


def merged(meshes):
    """One vtkPolyData of a mesh or a list of meshes."""
    from vtkmodules.vtkFiltersCore import vtkAppendPolyData

    if not isinstance(meshes, list):
        return meshes
    append = vtkAppendPolyData()
    for mesh in meshes:
        append.AddInputData(mesh)
    append.Update()
    return append.GetOutput()


def upsampled_pair(sim, factor: int):
    """The simulated pair resampled to ``spacing / factor`` (a synthetic high-resolution pair)."""
    from XrayRibLungReconLib.geometry import ImageFrame, resample_image

    s = sim.frame.spacing_mm
    fine = s / factor
    pa = np.round(resample_image(sim.pa.pixels, s, fine)).astype(np.uint16)
    lateral = np.round(resample_image(sim.lateral.pixels, s, fine)).astype(np.uint16)
    return pa, lateral, ImageFrame(fine, pa.shape, lateral.shape)


# --- main -----------------------------------------------------------------------------------------
def score_case(ct, spacing, rotation, noise, methods, rows_out):
    from XrayRibLungReconLib.simulation import SimulationSettings, simulate
    from XrayRibLungReconLib.volume_recon import (
        ReconOptions,
        clip_volume,
        line_integral_rows,
        lung_mask_volume,
        reconstruct_volume,
    )

    settings = SimulationSettings(spacing_mm=spacing, rotation_deg=rotation, noise=noise)
    sim = simulate(ct, settings)
    shape = sim.frame.volume_shape(VOXEL_MM)
    reference = fit_shape(ct_attenuation_in_frame(ct, settings, VOXEL_MM), shape)
    lungs = fit_shape(sim.lungs_3d, shape) > 0
    gamma = line_integral_rows(sim.pa.pixels, sim.lateral.pixels, sim.frame, VOXEL_MM, ReconOptions()).gamma
    meshes, failures = lungs3d_meshes(sim)
    masks = {name: lung_mask_volume(mesh, shape, VOXEL_MM) for name, mesh in meshes.items()}
    hull_mesh = mask_to_mesh(plain_hull_mask(sim, shape, VOXEL_MM), VOXEL_MM)
    masks["hull"] = lung_mask_volume(hull_mesh, shape, VOXEL_MM)
    any_mesh = mask_to_mesh(plain_hull_mask(sim, shape, VOXEL_MM, "lung_mask_pa_any"), VOXEL_MM)
    masks["hull-any"] = lung_mask_volume(any_mesh, shape, VOXEL_MM)
    masks["truth"] = lungs
    case = f"{spacing:.1f}mm rot {rotation:g} noise {noise:g}"
    print(f"\n{case}: PA {sim.pa.shape[1]}x{sim.pa.shape[0]} px, volume {shape}, estimated display gamma "
          f"{gamma:.3f} (simulated 1.3)")
    for name, reason in failures.items():
        print(f"  mask {name} not available: {reason}")
    print(f"{'method':>6} {'s':>5} {'PSNR':>6} {'NCC':>6} | {'mask':>8} {'nz in %':>8} {'pos in %':>8} "
          f"{'cover %':>8} {'PSNR':>6} {'NCC':>6}")
    for method in methods:
        start = time.perf_counter()
        volume = reconstruct_volume(sim.pa.pixels, sim.lateral.pixels, sim.frame, VOXEL_MM, method)
        seconds = time.perf_counter() - start
        whole = {"psnr": psnr(volume, reference), "ncc": ncc(volume, reference)}
        rows_out.append({"case": case, "method": method, "mask": "(none)", **whole})
        head = f"{method:>6} {seconds:5.2f} {whole['psnr']:6.2f} {whole['ncc']:6.3f}"
        for name, mask in masks.items():
            scores = clipped_scores(clip_volume(volume, mask), mask, lungs, reference)
            rows_out.append({"case": case, "method": method, "mask": name, **scores})
            print(f"{head} | {name:>8} {100 * scores['nonzero_in']:8.1f} {100 * scores['pos_in']:8.1f} "
                  f"{100 * scores['covered']:8.1f} {scores['psnr']:6.2f} {scores['ncc']:6.3f}")
            head = " " * len(head)
    return sim, meshes.get("final", hull_mesh)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one setting, no 2048 px pair")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--mesh", help=argparse.SUPPRESS)
    parser.add_argument("--method", default=None, help="timing runs: this method only (default: all)")
    args = parser.parse_args()
    if args.child:
        child(args)
        return
    from XrayRibLungReconLib.simulation import load_reference_ct
    from XrayRibLungReconLib.volume_recon import DEFAULT_METHOD, METHODS

    ct = load_reference_ct(log=lambda message: None)
    methods = [args.method] if args.method else list(METHODS)
    rows, sim_512, mesh_512 = [], None, None
    for spacing, rotation, noise in QUICK if args.quick else SWEEP:
        sim, mesh = score_case(ct, spacing, rotation, noise, methods, rows)
        if spacing == 0.7:
            sim_512, mesh_512 = sim, mesh
    print("\nmean over cases (mask (none) = unclipped volume):")
    for method in methods:
        for name in dict.fromkeys(r["mask"] for r in rows):
            sel = [r for r in rows if r["method"] == method and r["mask"] == name]
            if not sel:
                continue
            clipped = "" if name == "(none)" else (
                f"nz in {100 * np.mean([r['nonzero_in'] for r in sel]):5.1f} %, "
                f"covered {100 * np.mean([r['covered'] for r in sel]):5.1f} %, ")
            print(f"  {method:>6} {name:>8}: {clipped}PSNR {np.mean([r['psnr'] for r in sel]):5.2f}, "
                  f"NCC {np.mean([r['ncc'] for r in sel]):.3f}")
    if sim_512 is None:
        return
    print(f"\ntime and peak memory of reconstruction + clipping at {VOXEL_MM:g} mm (fresh subprocess, "
          f"OMP_NUM_THREADS=1; default method {DEFAULT_METHOD}; "
          "mask from the final lung meshes, else the 'hull' mesh):")
    with tempfile.TemporaryDirectory() as work:
        mesh_path = os.path.join(work, "lungs.vtp")
        write_mesh(merged(mesh_512), mesh_path)
        pairs = [(sim_512.pa.pixels, sim_512.lateral.pixels, sim_512.frame), upsampled_pair(sim_512, 4)]
        for pa, lateral, frame in pairs:
            for method in methods:
                result = timed_run(pa, lateral, frame, mesh_path, method, work)
                print(f"  {pa.shape[1]:>5} px pair ({frame.spacing_mm:.3f} mm) {method:>5}: reconstruction "
                      f"{result['recon_s']:5.2f} s, + clipping {result['total_s']:5.2f} s, peak "
                      f"{result['peak_mb']:6.0f} MB (imports and inputs {result['base_mb']:4.0f} MB), "
                      f"volume {tuple(result['shape'])}")


if __name__ == "__main__":
    main()
