"""The lateral lung field (lateral_lung_field.py): a synthetic side view with a diaphragm dome, the
sample pair in Resources/SampleData, and bad input."""

from pathlib import Path

import numpy as np
import pytest

from XrayRibLungReconLib.errors import InputImageError, MaskError, SpacingError
from XrayRibLungReconLib.geometry import ImageFrame
from XrayRibLungReconLib.lateral_border_points import lateral_lung_field
from XrayRibLungReconLib.lateral_lung_field import segment_lateral_lung_field

SPACING = 2.0
SHAPE = (160, 150)
CENTRE, HALF = (75.0, 75.0), (55.0, 40.0)  # the lung's ellipse (px): centre row/col, half rows/cols
CAGE_PX = 4.0
SAMPLE = Path(__file__).resolve().parents[1] / "Resources" / "SampleData"


def dice(a, b):
    return 2.0 * (a & b).sum() / (a.sum() + b.sum())


def synthetic_lateral(noise=0.01):
    """Body, a bright rib-cage band, a dark lung above a dome; bright liver below the dome."""
    rows, cols = np.mgrid[0:SHAPE[0], 0:SHAPE[1]].astype(float)

    def ellipse(grow):
        return ((rows - CENTRE[0]) / (HALF[0] + grow)) ** 2 + ((cols - CENTRE[1]) / (HALF[1] + grow)) ** 2 <= 1

    dome = CENTRE[0] + 15.0 + 0.012 * (cols - CENTRE[1]) ** 2  # lower toward front and back
    body, cage, inside = ellipse(CAGE_PX + 12), ellipse(CAGE_PX), ellipse(0)
    lung = inside & (rows <= dome)
    image = np.where(body, 0.45, 0.0) + 0.3 * (cage & ~inside) - 0.2 * lung + 0.1 * (inside & ~lung)
    image = image + np.random.default_rng(0).normal(0, noise, SHAPE)
    pa = np.zeros(SHAPE, bool)
    pa[lung.any(axis=1).nonzero()[0].min():int(CENTRE[0] + 15 + 0.5 * 0.012 * HALF[1] ** 2), 30:120] = True
    return image.astype(np.float32), lung, pa


def test_synthetic_field_follows_the_dome():
    image, lung, pa = synthetic_lateral()
    found = segment_lateral_lung_field(image, SPACING, pa)
    assert found.dtype == bool and found.shape == SHAPE
    assert dice(found, lung) > 0.9
    middle = int(CENTRE[1])
    assert abs(found[:, middle].nonzero()[0].max() - lung[:, middle].nonzero()[0].max()) <= 3  # the dome's top


def test_without_pa_mask():
    image, lung, _ = synthetic_lateral()
    assert dice(segment_lateral_lung_field(image, SPACING), lung) > 0.85


def test_sample_pair_beats_the_earlier_field():
    from XrayRibLungReconLib.radiograph import load_mask_png, load_radiograph

    lateral = load_radiograph(SAMPLE / "XrayRibLungRecon-Lateral.nrrd", "lateral")
    truth = load_mask_png(SAMPLE / "truth" / "lung_mask_lateral.png")
    pa = load_mask_png(SAMPLE / "truth" / "lung_mask_pa.png")
    spacing = lateral.spacing_mm[0]
    ours = segment_lateral_lung_field(lateral.pixels, spacing, pa)
    assert dice(ours, truth) > 0.9
    assert dice(ours, truth) > dice(lateral_lung_field(lateral.pixels, spacing), truth) + 0.1


@pytest.mark.parametrize("image, spacing, error, words", [
    (np.zeros(SHAPE), SPACING, InputImageError, "blank"),
    (np.zeros((4, 5, 6)), SPACING, InputImageError, "2D"),
    (None, 0.0, SpacingError, "spacing"),
    (None, float("nan"), SpacingError, "spacing"),
])
def test_bad_image_or_spacing(image, spacing, error, words):
    image = synthetic_lateral()[0] if image is None else image
    with pytest.raises(error, match=words):
        segment_lateral_lung_field(image, spacing)


def test_bad_pa_mask():
    image, _, pa = synthetic_lateral()
    with pytest.raises(MaskError, match="empty"):
        segment_lateral_lung_field(image, SPACING, np.zeros_like(pa))
    with pytest.raises(MaskError, match="rows"):
        segment_lateral_lung_field(image, SPACING, pa[:-10])
    with pytest.raises(MaskError, match="2D"):
        segment_lateral_lung_field(image, SPACING, pa[None])


def test_frame_shape_checked():
    image, _, pa = synthetic_lateral()
    frame = ImageFrame(spacing_mm=SPACING, pa_shape=(SHAPE[0], SHAPE[1] + 2), lateral_shape=(SHAPE[0], SHAPE[1] + 2))
    with pytest.raises(InputImageError, match="shape"):
        segment_lateral_lung_field(image, SPACING, pa, frame)


def test_a_lateral_view_taller_and_offset_from_the_pa_uses_the_frame():
    """A lateral image 20 rows taller, its content 20 rows lower (its top 20 px x 2 mm above the PA's): with the
    frame's offset the field is the same field 20 rows down. (This failed: "the rows of both views must be
    shared", and the 3D lungs lost the lateral field whenever the views' scales or offsets differed.)"""
    image, lung, pa = synthetic_lateral()
    taller = np.pad(image, ((20, 0), (0, 0)), mode="edge")
    frame = ImageFrame(spacing_mm=SPACING, pa_shape=SHAPE, lateral_shape=taller.shape, lateral_offset_mm=20 * SPACING)
    found = segment_lateral_lung_field(taller, SPACING, pa, frame)
    assert found.shape == taller.shape
    assert dice(found[20:], segment_lateral_lung_field(image, SPACING, pa)) > 0.98
    wrong = ImageFrame(spacing_mm=SPACING, pa_shape=SHAPE, lateral_shape=taller.shape, lateral_offset_mm=-60 * SPACING)
    with pytest.raises(MaskError, match="outside the lateral image"):
        segment_lateral_lung_field(taller, SPACING, pa, wrong)
