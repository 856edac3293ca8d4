"""The PA lung fields on real chest radiographs (see benchmarks/benchmark_real_fields.py for the data and figures).

medcv's DX chest PA with its drawn lung mask, exported as public datasets store it (8-bit JPEG, 1024 px, no
spacing): accuracy 0.9452, Dice 0.9217, left lung 0.9042, right lung 0.9358 (0.9394 / 0.9098 / 0.8747 / 0.9358
before the symmetric apex prior completed the left apex; the issue's real-image targets, accuracy >= 0.96 and
Dice >= 0.92, are not both met). The floors below are 2-5 points under these figures (the left lung's fails the
code without the apex prior): the paper's initial stage (0.885, 0.814, 0.773, 0.843), a lost lung or swapped sides
fail them, a 15 px dilation of the fields passes.
bob.med.tb's CXR padded with a black band below vs plain: Dice 0.9935 on their common region (floor 0.95).
A failed download fails the tests with the fetch error.
"""

import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).parent / "benchmarks"))
from benchmark_real_fields import bob_offset, fetch_bob, load_medcv, locate, lung_scores, truth_lungs  # noqa: E402
from benchmark_real_radiograph import coarse, jpeg_export  # noqa: E402

from XrayRibLungReconLib.lung_fields import LEFT, RIGHT, segment_lung_fields  # noqa: E402
from XrayRibLungReconLib.radiograph import PA, load_radiograph  # noqa: E402
from XrayRibLungReconLib.scores import dice  # noqa: E402


@pytest.fixture(scope="module")
def medcv_1024():
    """The lung fields of medcv's image as an 8-bit 1024 px JPEG without spacing, and the truth on its grid."""
    original, truth = load_medcv()
    export = jpeg_export(original, 1024)
    return segment_lung_fields(export).labels, coarse(truth_lungs(truth), export.shape)


def test_medcv_fields_are_two_plausible_lungs(medcv_1024):
    labels, _ = medcv_1024
    width = labels.shape[1]
    for value in (LEFT, RIGHT):
        lung = labels == value
        assert ndimage.label(lung)[1] == 1, f"lung {value} is not one region"
        assert not (ndimage.binary_fill_holes(lung) & ~lung).any(), f"lung {value} has holes"
        assert 0.08 < lung.mean() < 0.3, f"lung {value} covers {100 * lung.mean():.0f} % of the image"
    centre = {value: np.nonzero(labels == value)[1].mean() / width for value in (LEFT, RIGHT)}
    assert centre[RIGHT] < 0.45 < 0.55 < centre[LEFT], f"the lungs' centres (share of the width): {centre}"


def test_medcv_fields_match_the_drawn_mask(medcv_1024):
    labels, truth = medcv_1024
    scores = lung_scores(labels, truth)
    assert scores["accuracy"] > 0.92, scores
    assert scores["dice"] > 0.88, scores
    assert scores["left"] > 0.88, scores  # 0.8747 before the symmetric apex prior
    assert scores["right"] > 0.89, scores


def test_bob_padding_does_not_move_the_fields():
    paths = fetch_bob()
    plain = load_radiograph(paths["raw_without_black_border.png"], PA)
    padded = load_radiograph(paths["raw_with_black_border.png"], PA)
    row, col = bob_offset(paths)
    assert padded.shape[0] > plain.shape[0] and (row, col) == (0, 0), "the band is below the image"
    plain_labels = segment_lung_fields(plain).labels
    padded_labels = segment_lung_fields(padded).labels
    common = padded_labels[row:row + plain.shape[0], col:col + plain.shape[1]]
    assert np.count_nonzero(common) == np.count_nonzero(padded_labels), "a field reaches into the black band"
    assert dice(common > 0, plain_labels > 0) > 0.95


def test_locate_finds_an_offset_and_refuses_a_smaller_image():
    plain = np.random.default_rng(0).random((20, 30))
    padded = np.zeros((27, 34))
    padded[5:25, 3:33] = plain
    assert locate(plain, padded) == (5, 3)
    with pytest.raises(ValueError, match="smaller than the plain one"):
        locate(padded, plain)


def test_truth_lungs_needs_two_regions():
    one = np.zeros((10, 10), bool)
    one[2:8, 2:8] = True
    with pytest.raises(ValueError, match="1 region"):
        truth_lungs(one)
    two = one.copy()
    two[:, 4:6] = False
    labels = truth_lungs(two)
    assert (labels[:, :4][two[:, :4]] == RIGHT).all() and (labels[:, 6:][two[:, 6:]] == LEFT).all()
