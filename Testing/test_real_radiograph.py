"""The PA lung fields on a real chest radiograph (Clunie's CR "RG1", see benchmarks/benchmark_real_radiograph.py).

RG1 has a bright band along its top edge, 20 rows (4 mm) tall: the lung apices lie 25 mm below it. Its file stores
PixelSpacing 0, so it loads only with a spacing given.
"""

import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).parent / "benchmarks"))
from benchmark_real_radiograph import ASSUMED_SPACING_MM, fetch_rg1  # noqa: E402

from XrayRibLungReconLib.errors import SpacingError  # noqa: E402
from XrayRibLungReconLib.lung_fields import segment_lung_fields  # noqa: E402
from XrayRibLungReconLib.radiograph import PA, load_radiograph  # noqa: E402


@pytest.fixture(scope="module")
def rg1():
    path = fetch_rg1()["RG1_UNCR.dcm"]
    return load_radiograph(path, PA, spacing_mm=ASSUMED_SPACING_MM).resampled(0.7)


def test_rg1_needs_a_spacing():
    with pytest.raises(SpacingError, match="--spacing"):
        load_radiograph(fetch_rg1()["RG1_UNCR.dcm"], PA)


def test_rg1_fields_stay_clear_of_the_top_band_and_have_no_holes(rg1):
    labels = segment_lung_fields(rg1).labels
    for value in (1, 2):
        lung = labels == value
        top_mm = np.nonzero(lung.any(axis=1))[0].min() * rg1.spacing_mm[0]
        assert top_mm > 15.0, f"lung {value} reaches {top_mm:.0f} mm from the top edge (the band is 4 mm tall)"
        assert not (ndimage.binary_fill_holes(lung) & ~lung).any()
    area_cm2 = [(labels == v).sum() * rg1.spacing_mm[0] ** 2 / 100 for v in (1, 2)]
    assert all(120 < a < 350 for a in area_cm2)
