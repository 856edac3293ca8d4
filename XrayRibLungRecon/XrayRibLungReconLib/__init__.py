"""XrayRibLungRecon core: 3D rib cage and lungs from a PA and a lateral chest radiograph.

Pure Python on numpy, scipy, scikit-image, SimpleITK and VTK; runs inside 3D Slicer
(the ``XrayRibLungRecon`` scripted module is a thin layer over it) and outside.
Only ``mrml.py`` touches MRML and is not imported here.
"""

from .errors import (
    GeometryError,
    InputImageError,
    MaskError,
    ReferenceDataError,
    SpacingError,
    XrayReconError,
)
from .geometry import ImageFrame, check_spacing, resample_image, volume_ijk_to_ras
from .radiograph import LATERAL, PA, Radiograph, load_radiograph

__version__ = "0.1.0"

__all__ = [
    "GeometryError",
    "ImageFrame",
    "InputImageError",
    "LATERAL",
    "MaskError",
    "PA",
    "Radiograph",
    "ReferenceDataError",
    "SpacingError",
    "XrayReconError",
    "check_spacing",
    "load_radiograph",
    "resample_image",
    "volume_ijk_to_ras",
]
