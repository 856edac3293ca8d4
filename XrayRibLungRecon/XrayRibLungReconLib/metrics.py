"""Scores of every stage of a reconstruction against the truth of a simulated pair (``validate``).

Each ``score_*`` returns ``{"scores": {...}, "targets": {name: (op, limit)}, "plot": {...}}``
for one stage; ``score_reconstruction`` collects them into ``metrics.json``. Targets are the
stage issues' (lung fields, ribs, rib cage, lungs, clipping); units are in the names.
"""

from __future__ import annotations

import numpy as np

from .scores import (
    dice,
    fraction_within,
    mask_scores_2d,
    mask_surface_points,
    mesh_surface_points,
    surface_distance_scores,
    volume_scores,
)

LUNG_LABELS = {"left": 1, "right": 2}


def _entry(scores: dict, targets: dict | None = None, plot: dict | None = None) -> dict:
    return {"scores": {k: (float(v) if isinstance(v, (float, np.floating, int, np.integer)) else v)
                       for k, v in scores.items()}, "targets": targets or {}, "plot": plot}


def score_lung_fields(result, truth_mask: np.ndarray) -> dict:
    scores = mask_scores_2d(result.lung_mask, truth_mask)
    return _entry({"accuracy": scores["accuracy"], "dice": scores["dice"], "jaccard": scores["jaccard"]},
                  {"accuracy": (">=", 0.985), "dice": (">=", 0.96)},
                  {"title": "PA lung fields: Dice", "values": {"Dice": scores["dice"]}, "target": 0.96})


def score_rib_masks(result, truth_masks: dict, lung_field: np.ndarray) -> dict:
    """Per-rib Dice on the ribs visible in the lung fields (truth rib overlapping the true lung field)."""
    per_rib = {}
    for name, truth in truth_masks.items():
        if not (truth & lung_field).any():
            continue
        pred = result.rib_masks.get(name)
        per_rib[name] = dice(pred, truth) if pred is not None and pred.any() else 0.0
    mean = float(np.mean(list(per_rib.values()))) if per_rib else float("nan")
    return _entry({"mean_rib_dice": mean, "ribs_scored": len(per_rib)}, {"mean_rib_dice": (">=", 0.80)},
                  {"title": "Rib mask Dice per rib", "values": per_rib, "target": 0.80})


def score_measurements(result, truth_masks: dict) -> dict:
    """Errors (%) of rbar, Sr and R against the same measurements on the true masks: Sr and R of the ribs both
    measure, rbar over the consecutive pairs both measure (and, untargeted, against all true pairs: with
    automatic seeds the ribs found are the middle ones, whose spacing differs from the mean)."""
    from .ribs import measure_ribs

    truth = measure_ribs(truth_masks, result.frame.spacing_mm)
    ours = result.measurements

    def relative_errors(attribute):
        common = sorted(set(truth.ribs) & set(ours.ribs))
        return [abs(getattr(ours.ribs[n], attribute) / getattr(truth.ribs[n], attribute) - 1.0) for n in common
                if getattr(truth.ribs[n], attribute) > 0]

    sr, r = relative_errors("bone_radius_px"), relative_errors("rib_radius_px")
    pairs = sorted(set(truth.spacings_px) & set(ours.spacings_px))  # rbar over the same rib pairs
    same_pairs = (np.mean([ours.spacings_px[p] for p in pairs]) / np.mean([truth.spacings_px[p] for p in pairs])
                  if pairs else float("nan"))
    scores = {
        "rbar_error_pct": 100 * abs(same_pairs - 1.0),
        "rbar_all_pairs_error_pct": 100 * abs(ours.rbar_px / truth.rbar_px - 1.0),  # against all true pairs
        "Sr_mean_error_pct": 100 * float(np.mean(sr)) if sr else float("nan"),
        "R_mean_error_pct": 100 * float(np.mean(r)) if r else float("nan"),
    }
    return _entry(scores, {"rbar_error_pct": ("<=", 5.0), "Sr_mean_error_pct": ("<=", 10.0),
                           "R_mean_error_pct": ("<=", 10.0)},
                  {"title": "Rib measurement errors (%)", "values": {"Sr": scores["Sr_mean_error_pct"],
                                                                    "R": scores["R_mean_error_pct"]},
                   "target": 10.0, "higher_is_better": False, "unit": " %"})


def border_distance_mm(curve, truth_curve, spacing_mm: float) -> float:
    """Mean horizontal distance (mm) between two lateral border curves over the rows both cover."""
    rows = np.intersect1d(np.round(curve.rows).astype(int), np.round(truth_curve.rows).astype(int))
    if rows.size == 0:
        return float("nan")
    ours = np.array([curve.col_at(r) for r in rows])
    truth = np.array([truth_curve.col_at(r) for r in rows])
    return float(np.nanmean(np.abs(ours - truth)) * spacing_mm)


def score_lateral_borders(result, truth_points: dict) -> dict:
    """Mean distance (mm) of automatic rear/front borders to the borders through the careful user's points."""
    from .lateral_borders import lateral_borders

    truth = lateral_borders(truth_points, result.frame.lateral_shape)
    scores = {f"{name}_border_mean_mm": border_distance_mm(result.borders[name], truth[name], result.frame.spacing_mm)
              for name in ("rear", "front") if name in result.borders and name in truth}
    return _entry(scores, {k: ("<=", 6.0) for k in scores},  # the target of automatic border points
                  {"title": "Automatic lateral borders: mean distance (mm)", "values": scores, "target": 6.0,
                   "higher_is_better": False, "unit": " mm"})


def score_rib_cage(result, ribs_3d: np.ndarray, voxel_mm: float, end_to_end: bool = False) -> dict:
    """Surface distances (mm) of the 3D ribs to the CT's rib surfaces and coverage within 5 mm.

    The targets (issue 5) hold for the true rib masks and points; end to end none is set.
    """
    from .ribs import parse_rib_name

    per_rib, pred_all, truth_all = {}, [], []
    for name, mesh in result.rib_cage.meshes.items():
        side, number = parse_rib_name(name)
        label = number if side == "left" else 12 + number
        truth_mask = ribs_3d == label
        if not truth_mask.any():
            continue
        pred_points, truth_points = mesh_surface_points(mesh), mask_surface_points(truth_mask, voxel_mm)
        pred_all.append(pred_points)
        truth_all.append(truth_points)
        per_rib[name] = surface_distance_scores(pred_points, truth_points)["mean_surface_distance_mm"]
    if not pred_all:
        return _entry({"ribs_scored": 0})
    pred_points, truth_points = np.concatenate(pred_all), np.concatenate(truth_all)
    overall = surface_distance_scores(pred_points, truth_points)
    scores = {"mean_surface_distance_mm": overall["mean_surface_distance_mm"],
              "surface_distance_95_mm": overall["hausdorff95_mm"],
              "coverage_within_5mm": fraction_within(truth_points, pred_points, 5.0),
              "ribs_scored": len(per_rib)}
    targets = {} if end_to_end else {"mean_surface_distance_mm": ("<=", 4.0), "surface_distance_95_mm": ("<=", 10.0),
                                     "coverage_within_5mm": (">=", 0.70)}
    return _entry(scores, targets, {"title": "Rib mean surface distance (mm)", "values": per_rib,
                                    "target": None if end_to_end else 4.0, "higher_is_better": False, "unit": " mm"})


def score_lungs(result, lungs_3d: np.ndarray, voxel_mm: float, targets=(0.80, 5.0, 15.0)) -> dict:
    """3D Dice, Jaccard, surface distances (mm) and volume error (%) of both lungs against the CT's.

    ``targets``: (Dice, mean distance in mm, volume error in %); None where none is set.
    """
    merged = result.lungs.merged()
    both = volume_scores(merged, lungs_3d, voxel_mm)
    scores = {"dice": both["dice"], "jaccard": both["jaccard"],
              "mean_surface_distance_mm": both["mean_surface_distance_mm"],
              "surface_distance_95_mm": both["hausdorff95_mm"],
              "volume_error_pct": 100 * abs(both["volume_ratio"] - 1.0)}
    per_lung = {}
    for side, label in LUNG_LABELS.items():
        mesh = result.lungs.meshes.get(side)
        if mesh is not None:
            per_lung[side] = volume_scores(mesh, lungs_3d, voxel_mm, label=label)["dice"]
            scores[f"dice_{side}"] = per_lung[side]
    dice_target, distance_target, volume_target = targets
    limits = {"dice": (">=", dice_target), "mean_surface_distance_mm": ("<=", distance_target),
              "volume_error_pct": ("<=", volume_target)}
    return _entry(scores, {name: limit for name, limit in limits.items() if limit[1] is not None},
                  {"title": "Lung Dice", "values": per_lung, "target": dice_target})


def score_clipping(result, lungs_3d: np.ndarray, voxel_mm: float, end_to_end: bool = False) -> dict:
    """Share of the clipped volume's non-zero voxels inside the CT lungs, and of the CT lungs covered.

    The targets (issue 7) hold for the lungs from the true 2D inputs; end to end none is set.
    """
    clipped = result.volume_clipped
    truth = lungs_3d > 0
    shape = tuple(min(a, b) for a, b in zip(clipped.shape, truth.shape))
    inside = clipped[: shape[0], : shape[1], : shape[2]] != 0
    truth = truth[: shape[0], : shape[1], : shape[2]]
    scores = {"inside_ct_lungs": float((inside & truth).sum() / max(inside.sum(), 1)),
              "ct_lungs_covered": float((inside & truth).sum() / max(truth.sum(), 1))}
    targets = {} if end_to_end else {"inside_ct_lungs": (">=", 0.85), "ct_lungs_covered": (">=", 0.80)}
    return _entry(scores, targets, {"title": "Clipped volume vs the CT lungs", "values": scores,
                                    "target": None if end_to_end else 0.80})


def score_reconstruction(result, simulation, end_to_end: bool = True) -> dict:
    """Every stage's scores against a ``simulation.Simulation``'s truth."""
    voxel_mm = float(simulation.meta["labels_3d"]["voxel_mm"])
    truth = simulation.truth_masks
    metrics = {}
    if result.sources.get("lung fields") != "given":
        metrics["lung fields (PA)"] = score_lung_fields(result, truth["lung_mask_pa"])
    if result.sources.get("rib masks") != "given":
        metrics["rib masks (PA)"] = score_rib_masks(result, simulation.rib_masks, truth["lung_mask_pa"])
        metrics["rib measurements"] = score_measurements(result, simulation.rib_masks)
    if result.sources.get("lateral points") != "given":  # given points are the truth's own: nothing to score
        metrics["lateral borders"] = score_lateral_borders(result, simulation.lateral_points)
    if result.rib_cage is not None:
        metrics["rib cage (3D)"] = score_rib_cage(result, simulation.ribs_3d, voxel_mm, end_to_end)
    if result.lungs is not None:  # issue 6: end to end, Dice and volume only
        targets = (0.75, None, 20.0) if end_to_end else (0.80, 5.0, 15.0)
        metrics["lungs (3D)"] = score_lungs(result, simulation.lungs_3d, voxel_mm, targets)
    if result.volume_clipped is not None:
        metrics["clipped volume"] = score_clipping(result, simulation.lungs_3d, voxel_mm, end_to_end)
    return metrics
