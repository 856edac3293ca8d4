"""Offscreen VTK renderings of the rib cage and lungs from the paper's four views.

The views of the paper's result figure: anterior-lateral from the patient's left and
right, front, and side. Camera directions are in the image frame (RAS): the camera
looks at the models' centre from ``direction`` with the patient's head up.
"""

from __future__ import annotations

import io
import os

import numpy as np

VIEWS = {  # name -> direction from the centre to the camera (RAS)
    "anterior-left": (-1.0, 1.0, 0.15),
    "anterior-right": (1.0, 1.0, 0.15),
    "front": (0.0, 1.0, 0.0),
    "side (left)": (-1.0, 0.0, 0.0),
}
RIB_COLOR = (0.93, 0.88, 0.75)
LUNG_COLORS = {1: (0.35, 0.65, 0.95), 2: (0.95, 0.55, 0.35)}


def _render_window(size):
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    import vtkmodules.vtkRenderingOpenGL2  # noqa: F401  (registers the OpenGL back end)
    from vtkmodules.vtkRenderingCore import vtkRenderer, vtkRenderWindow

    renderer = vtkRenderer()
    renderer.SetBackground(1.0, 1.0, 1.0)
    window = vtkRenderWindow()
    window.SetOffScreenRendering(1)
    window.SetSize(int(size[0]), int(size[1]))
    window.AddRenderer(renderer)
    return window, renderer


def _actor(polydata, color, opacity=1.0):
    from vtkmodules.vtkFiltersCore import vtkPolyDataNormals
    from vtkmodules.vtkRenderingCore import vtkActor, vtkPolyDataMapper

    normals = vtkPolyDataNormals()
    normals.SetInputData(polydata)
    normals.SplittingOff()
    mapper = vtkPolyDataMapper()
    mapper.SetInputConnection(normals.GetOutputPort())
    mapper.ScalarVisibilityOff()
    actor = vtkActor()
    actor.SetMapper(mapper)
    actor.GetProperty().SetColor(*color)
    actor.GetProperty().SetOpacity(opacity)
    actor.GetProperty().SetSpecular(0.2)
    return actor


def _png_bytes(window) -> bytes:
    from PIL import Image
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkRenderingCore import vtkWindowToImageFilter

    grab = vtkWindowToImageFilter()
    grab.SetInput(window)
    grab.SetInputBufferTypeToRGB()
    grab.ReadFrontBufferOff()
    grab.Update()
    image = grab.GetOutput()
    width, height, _ = image.GetDimensions()
    pixels = vtk_to_numpy(image.GetPointData().GetScalars()).reshape(height, width, -1)[::-1]
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(pixels[:, :, :3])).save(buffer, format="PNG")
    return buffer.getvalue()


def render_models(ribs=None, lungs=None, size=(420, 480), lung_opacity=0.55) -> dict[str, bytes]:
    """PNG bytes of each of ``VIEWS``: ribs (bone colour) and lungs (per ``lung`` label colour)."""
    window, renderer = _render_window(size)
    bounds = []
    if ribs is not None and ribs.GetNumberOfPoints():
        renderer.AddActor(_actor(ribs, RIB_COLOR))
        bounds.append(ribs.GetBounds())
    if lungs is not None and lungs.GetNumberOfPoints():
        for label, mesh in _split_by_cell_array(lungs, "lung").items():
            renderer.AddActor(_actor(mesh, LUNG_COLORS.get(label, (0.6, 0.7, 0.9)), lung_opacity))
        bounds.append(lungs.GetBounds())
    if not bounds:
        raise ValueError("nothing to render: no rib or lung mesh")
    b = np.array(bounds)
    low, high = b[:, 0::2].min(axis=0), b[:, 1::2].max(axis=0)
    centre, radius = (low + high) / 2.0, float(np.linalg.norm(high - low)) / 2.0
    camera = renderer.GetActiveCamera()
    images = {}
    for name, direction in VIEWS.items():
        d = np.asarray(direction, float)
        d /= np.linalg.norm(d)
        camera.SetFocalPoint(*centre)
        camera.SetPosition(*(centre + 4.0 * radius * d))
        camera.SetViewUp(0.0, 0.0, 1.0)
        renderer.ResetCamera(low[0], high[0], low[1], high[1], low[2], high[2])  # fit, keeping the direction
        camera.Dolly(1.2)
        renderer.ResetCameraClippingRange()
        window.Render()
        images[name] = _png_bytes(window)
    window.Finalize()
    return images


def _split_by_cell_array(mesh, array_name: str) -> dict:
    """Sub-meshes of ``mesh`` per value of its integer cell array (the whole mesh under 0 without it)."""
    from vtkmodules.vtkFiltersCore import vtkThreshold
    from vtkmodules.vtkFiltersGeometry import vtkGeometryFilter

    array = mesh.GetCellData().GetArray(array_name)
    if array is None:
        return {0: mesh}
    from vtkmodules.util.numpy_support import vtk_to_numpy

    parts = {}
    for value in np.unique(vtk_to_numpy(array)):
        threshold = vtkThreshold()
        threshold.SetInputData(mesh)
        threshold.SetInputArrayToProcess(0, 0, 0, 1, array_name)  # 1 = cell data
        threshold.SetLowerThreshold(float(value))
        threshold.SetUpperThreshold(float(value))
        surface = vtkGeometryFilter()
        surface.SetInputConnection(threshold.GetOutputPort())
        surface.Update()
        parts[int(value)] = surface.GetOutput()
    return parts
