"""``reconstruct --scene out.mrb``: every output as MRML nodes in a 3D Slicer scene bundle.

The same nodes the Slicer module makes (``logic.py``): the two radiographs placed in
the image frame, lung fields and ribs as segmentations, the measurements table, the
lateral points and border curves, rib cage and lung models, and the volumes (the
clipped one volume-rendered). Needs ``slicer-core`` (``pip install slicer-core``) when
run outside Slicer.
"""

from __future__ import annotations

import os
from pathlib import Path

from .errors import XrayReconError
from .radiograph import LATERAL, PA


def _headless_scene():
    try:
        import vtk

        from .headless import HeadlessScene
    except ImportError as exc:
        raise XrayReconError(f"writing a Slicer scene needs slicer-core (pip install slicer-core): {exc}") from exc
    shown = vtk.vtkObject.GetGlobalWarningDisplay()
    vtk.vtkObject.GlobalWarningDisplayOff()  # no volume-rendering presets outside Slicer: a grey ramp is used
    try:
        return HeadlessScene()
    finally:
        vtk.vtkObject.SetGlobalWarningDisplay(shown)


def add_to_scene(result, scene) -> dict:
    """Add the nodes of a ``pipeline.Reconstruction`` to ``scene``; return them by role."""
    from . import mrml
    from .logic import LUNG_COLORS, RIB_COLOR, VIEW_ATTRIBUTE, _ribColors, ribTableRows

    frame = result.frame
    nodes = {}
    for role, image, matrix in ((PA, result.pa, frame.pa_ijk_to_ras()), (LATERAL, result.lateral,
                                                                          frame.lateral_ijk_to_ras())):
        node = mrml.radiographToVolumeNode(image.pixels, matrix, scene, f"{role} radiograph")
        mrml.setImageFrameAttribute(node, frame)
        node.SetAttribute(VIEW_ATTRIBUTE, role)
        nodes[role] = node
    lungs = {"lung_left": result.lung_labels == 1, "lung_right": result.lung_labels == 2}
    nodes["lung fields"] = mrml.masksToSegmentationNode(lungs, nodes[PA], scene, colors=LUNG_COLORS)
    nodes["lung fields"].SetName("Lung fields")
    if result.rib_masks:
        nodes["ribs"] = mrml.masksToSegmentationNode(result.rib_masks, nodes[PA], scene,
                                                     colors=_ribColors(result.rib_masks))
        nodes["ribs"].SetName("Ribs")
    if result.rib_seeds:
        nodes["rib seeds"] = mrml.pointsToMarkupsNode(result.rib_seeds, frame, PA, scene, "Rib seeds")
    if result.measurements is not None:
        nodes["measurements"] = mrml.tableFromRows(ribTableRows(result.measurements), scene, "Rib measurements")
    if result.lateral_points:
        nodes["lateral points"] = mrml.pointsToMarkupsNode(result.lateral_points, frame, LATERAL, scene,
                                                           "Lateral points")
    for name, curve in result.borders.items():
        nodes[f"{name} border"] = mrml.curveToMarkupsNode(curve.ras(frame), scene, f"{name.capitalize()} border")
    if result.rib_cage is not None:
        nodes["rib cage"] = mrml.polyDataToModelNode(result.rib_cage.merged(), scene, "Rib cage", color=RIB_COLOR)
    if result.lungs is not None:
        for side in ("left", "right"):
            if side in result.lungs.meshes:
                nodes[f"{side} lung"] = mrml.polyDataToModelNode(result.lungs.meshes[side], scene,
                                                                 f"{side.capitalize()} lung",
                                                                 color=LUNG_COLORS[f"lung_{side}"], opacity=0.6)
    if result.volume is not None:
        v = result.options.voxel_mm
        nodes["volume"] = mrml.frameVolumeToNode(result.volume, v, scene, "Two-view volume")
        nodes["clipped volume"] = mrml.frameVolumeToNode(result.volume_clipped, v, scene,
                                                         "Volume clipped to the lungs")
        mrml.showVolumeRendering(nodes["clipped volume"])
    return nodes


def write_scene(result, path) -> Path:
    """Write a ``.mrb`` scene bundle of a reconstruction (it opens in 3D Slicer with every node)."""
    path = Path(path)
    if path.suffix.lower() != ".mrb":
        raise XrayReconError(f"scene file {path}: give a .mrb name (a Slicer scene bundle)")
    headless = _headless_scene().install()
    try:
        scene = headless.scene
        nodes = add_to_scene(result, scene)
        path.parent.mkdir(parents=True, exist_ok=True)
        for node in nodes.values():  # models as .vtp (bundles default to .vtk)
            if node.IsA("vtkMRMLModelNode"):
                node.AddDefaultStorageNode()
                node.GetStorageNode().SetFileName(f"{node.GetName()}.vtp")
        if not scene.WriteToMRB(os.fspath(path)):
            raise XrayReconError(f"could not write the scene bundle {path}")
    finally:
        headless.close()
    return path
