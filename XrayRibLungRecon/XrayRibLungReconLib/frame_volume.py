"""Read and write 3D volumes of the image frame (NRRD/NIfTI/MHA) with their RAS placement.

A frame volume is a numpy array ``volume[i, j, k]`` (rows/S, PA columns/R, lateral
columns/A) with isotropic voxels of ``voxel_mm``; see ``geometry.volume_ijk_to_ras``.
Files are written through SimpleITK (LPS on disk, as NRRD and Slicer expect), so they
open in 3D Slicer exactly where the meshes and markups of the same frame are.
"""

from __future__ import annotations

import numpy as np

from .errors import GeometryError
from .geometry import check_spacing, volume_ijk_to_ras

# ITK axes (x, y, z) = array axes (k, j, i); their LPS directions (columns of the matrix)
_DIRECTION_LPS = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def write_frame_volume(path, volume: np.ndarray, voxel_mm: float, compress: bool = True) -> None:
    """Write ``volume[i, j, k]`` so that voxel centre (i, j, k) lies at its frame RAS position."""
    import SimpleITK as sitk

    v = check_spacing(voxel_mm, "voxel spacing")[0]
    if volume.ndim != 3:
        raise GeometryError(f"a frame volume must be 3D, got shape {volume.shape}")
    array = volume.astype(np.uint8) if volume.dtype == bool else volume
    image = sitk.GetImageFromArray(np.ascontiguousarray(array))
    image.SetSpacing((v, v, v))
    image.SetDirection(tuple(_DIRECTION_LPS.ravel()))
    ras_origin = volume_ijk_to_ras(v)[:3, 3]
    image.SetOrigin((-ras_origin[0], -ras_origin[1], ras_origin[2]))
    sitk.WriteImage(image, str(path), compress)


def read_frame_volume(path) -> tuple[np.ndarray, float]:
    """Read a frame volume written by ``write_frame_volume`` (or any volume on the frame grid)."""
    import SimpleITK as sitk

    image = sitk.ReadImage(str(path))
    spacing = check_spacing(image.GetSpacing(), f"voxel spacing of {path}")
    if max(spacing) - min(spacing) > 1e-6 * max(spacing):
        raise GeometryError(f"{path}: voxels are not isotropic ({spacing})")
    direction = np.array(image.GetDirection()).reshape(3, 3)
    if not np.allclose(direction, _DIRECTION_LPS, atol=1e-6):
        raise GeometryError(f"{path}: not on the image frame grid (direction {direction.ravel().tolist()})")
    return sitk.GetArrayFromImage(image), spacing[0]


def write_placed_image(path, pixels: np.ndarray, ijk_to_ras: np.ndarray, compress: bool = True) -> None:
    """Write a 2D image as a one-slice volume placed by its 4x4 IJK-to-RAS (e.g. the PA
    image in the coronal plane, ``ImageFrame.pa_ijk_to_ras``), so that 3D Slicer shows it
    where the frame's meshes and markups are."""
    import SimpleITK as sitk

    matrix = np.asarray(ijk_to_ras, float)
    spacing = np.linalg.norm(matrix[:3, :3], axis=0)
    check_spacing(spacing, "image spacing")
    lps = np.diag([-1.0, -1.0, 1.0])
    direction = lps @ (matrix[:3, :3] / spacing)
    image = sitk.GetImageFromArray(np.ascontiguousarray(pixels[np.newaxis]))
    image.SetSpacing(tuple(float(v) for v in spacing))
    image.SetDirection(tuple(direction.ravel()))
    image.SetOrigin(tuple(lps @ matrix[:3, 3]))
    sitk.WriteImage(image, str(path), compress)
