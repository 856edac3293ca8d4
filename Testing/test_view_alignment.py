"""The lateral view's offset and scale estimated from the row profiles of the two views."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from XrayRibLungReconLib.errors import InputImageError
from XrayRibLungReconLib.radiograph import LATERAL, PA, load_radiograph
from XrayRibLungReconLib.view_alignment import estimate_view_alignment

SAMPLE = Path(__file__).resolve().parents[1] / "Resources" / "SampleData"


@pytest.fixture(scope="module")
def pair():
    pa = load_radiograph(SAMPLE / "XrayRibLungRecon-PA.nrrd", PA).pixels
    lateral = load_radiograph(SAMPLE / "XrayRibLungRecon-Lateral.nrrd", LATERAL).pixels
    return pa, lateral


def test_aligned_views_need_no_correction(pair):
    pa, lateral = pair
    alignment = estimate_view_alignment(pa, lateral, 0.7)
    assert alignment.trusted and not alignment.significant, alignment


@pytest.mark.parametrize("rows", [30, -40])
def test_a_vertical_offset_is_found(pair, rows):
    pa, lateral = pair
    shifted = lateral[rows:] if rows > 0 else np.pad(lateral, ((-rows, 0), (0, 0)), mode="edge")
    alignment = estimate_view_alignment(pa, shifted, 0.7)
    assert alignment.trusted
    assert alignment.offset_mm == pytest.approx(rows * 0.7, abs=1.5)
    assert alignment.scale == pytest.approx(1.0, abs=0.01)


def test_a_scale_between_the_views_is_found(pair):
    pa, lateral = pair
    alignment = estimate_view_alignment(pa, ndimage.zoom(lateral, 1.08, order=1), 0.7)
    assert alignment.trusted and alignment.scale == pytest.approx(1 / 1.08, abs=0.01)


def test_unrelated_images_are_not_trusted(pair):
    pa, _ = pair
    noise = np.random.default_rng(0).random(pa.shape)
    assert not estimate_view_alignment(pa, noise, 0.7).trusted


def test_a_constant_image_is_refused(pair):
    pa, _ = pair
    with pytest.raises(InputImageError, match="constant"):
        estimate_view_alignment(pa, np.ones_like(pa), 0.7)
