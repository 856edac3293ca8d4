"""Radiograph appearance on the simulated sample pair (offline): inverted or mirrored images are warned about, a
bright frame and burned-in labels are painted over, the PA picture given as the lateral is refused."""

from pathlib import Path

import numpy as np
import pytest

from XrayRibLungReconLib.radiograph import LATERAL, PA, load_radiograph, save_radiograph

SAMPLE = Path(__file__).resolve().parents[1] / "Resources" / "SampleData"


@pytest.mark.parametrize("view, name", [(PA, "XrayRibLungRecon-PA.nrrd"), (LATERAL, "XrayRibLungRecon-Lateral.nrrd")])
def test_sample_pair_has_no_warnings(view, name):
    assert load_radiograph(SAMPLE / name, view).warnings == []


@pytest.mark.parametrize("view, name", [(PA, "XrayRibLungRecon-PA.nrrd"), (LATERAL, "XrayRibLungRecon-Lateral.nrrd")])
@pytest.mark.parametrize("change", ["inverted", "mirrored"])
def test_inverted_or_mirrored_images_are_warned_about(tmp_path, view, name, change):
    radiograph = load_radiograph(SAMPLE / name, view)
    pixels = radiograph.pixels
    radiograph.pixels = pixels.max() - pixels if change == "inverted" else pixels[:, ::-1].copy()
    save_radiograph(tmp_path / "changed.nrrd", radiograph)
    warnings = load_radiograph(tmp_path / "changed.nrrd", view).warnings
    assert len(warnings) == 1
    assert ("inverted" in warnings[0]) or ("mirrored" in warnings[0])
    # saying so (--invert / --flip-lateral) silences the check
    assert load_radiograph(tmp_path / "changed.nrrd", view, invert=True, flip_columns=True).warnings == []


def test_failure_on_an_inverted_image_names_the_likely_cause(tmp_path, capsys):
    from XrayRibLungReconLib.cli import main

    radiograph = load_radiograph(SAMPLE / "XrayRibLungRecon-PA.nrrd", PA)
    radiograph.pixels = radiograph.pixels.max() - radiograph.pixels
    save_radiograph(tmp_path / "inverted.nrrd", radiograph)
    assert main(["--quiet", "segment-lungs", str(tmp_path / "inverted.nrrd"), "--out", str(tmp_path / "out")]) == 2
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert error.startswith("error: ") and "likely cause: PA image inverted.nrrd looks inverted" in error
    # the same file said to be inverted segments
    assert main(["--quiet", "segment-lungs", str(tmp_path / "inverted.nrrd"), "--invert",
                 "--out", str(tmp_path / "out")]) == 0


def framed_with_labels(pixels, frame_px=20, bright=None):
    """``pixels`` inside a saturated frame (a collimator's unexposed band), with a burned-in label (a white text
    block) on the dark air of the top-left corner, as on exported radiographs."""
    bright = float(pixels.max()) * 1.6 if bright is None else bright
    out = pixels.copy()
    out[:frame_px], out[-frame_px:], out[:, :frame_px], out[:, -frame_px:] = bright, bright, bright, bright
    out[frame_px + 10:frame_px + 22, frame_px + 8:frame_px + 60] = bright
    return out


def test_bright_frame_and_burned_in_label_are_painted_over(tmp_path):
    from XrayRibLungReconLib.radiograph import burned_in_masks

    radiograph = load_radiograph(SAMPLE / "XrayRibLungRecon-PA.nrrd", PA)
    radiograph.pixels = framed_with_labels(radiograph.pixels)
    frame, labels = burned_in_masks(radiograph.pixels)
    assert frame.sum() == radiograph.pixels.size - (radiograph.shape[0] - 40) * (radiograph.shape[1] - 40)
    assert labels[30:42, 28:80].all() and labels.sum() < 2 * 12 * 52 + 500
    save_radiograph(tmp_path / "framed.nrrd", radiograph)
    loaded = load_radiograph(tmp_path / "framed.nrrd", PA)
    assert any(step.startswith("painted over a bright frame") and "burned-in labels" in step for step in loaded.history)
    assert loaded.pixels[frame].max() <= loaded.pixels[~frame].max() * 0.1  # the frame reads as air now
    assert loaded.pixels[30:42, 28:80].max() < 0.25 * radiograph.pixels.max()  # the label took the air around it


def test_clipped_anatomy_is_not_taken_for_a_label():
    """The lateral view's shoulders saturate and roll off into bright surroundings: no label, no frame."""
    from XrayRibLungReconLib.radiograph import burned_in_masks

    radiograph = load_radiograph(SAMPLE / "XrayRibLungRecon-Lateral.nrrd", LATERAL)
    pixels = radiograph.pixels.copy()
    pixels = np.minimum(pixels, np.percentile(pixels, 99.0))  # clip the brightest 1 %: a saturated export
    frame, labels = burned_in_masks(pixels)
    assert not frame.any() and not labels.any()
    assert load_radiograph(SAMPLE / "XrayRibLungRecon-PA.nrrd", PA).history == []  # the sample pair is left as it is


def test_lung_fields_of_a_framed_radiograph_with_a_label(tmp_path):
    """A saturated frame enclosed the air outside the body and the label set the intensity range: the lung fields
    failed ("found 1 lung region"); painted over, they match those of the plain image."""
    from XrayRibLungReconLib.lung_fields import segment_lung_fields
    from XrayRibLungReconLib.scores import dice

    plain = load_radiograph(SAMPLE / "XrayRibLungRecon-PA.nrrd", PA)
    framed = load_radiograph(SAMPLE / "XrayRibLungRecon-PA.nrrd", PA)
    framed.pixels = framed_with_labels(framed.pixels)
    save_radiograph(tmp_path / "framed.nrrd", framed)
    inside = np.zeros(plain.shape, bool)
    inside[20:-20, 20:-20] = True
    expected = segment_lung_fields(plain).mask & inside
    assert dice(segment_lung_fields(load_radiograph(tmp_path / "framed.nrrd", PA)).mask, expected) > 0.97


@pytest.mark.parametrize("copy", ["same", "mirrored"])
def test_the_pa_picture_given_as_lateral_is_refused(tmp_path, capsys, copy):
    from XrayRibLungReconLib.cli import main
    from XrayRibLungReconLib.errors import InputImageError
    from XrayRibLungReconLib.radiograph import check_distinct_views

    pa = load_radiograph(SAMPLE / "XrayRibLungRecon-PA.nrrd", PA)
    check_distinct_views(pa, load_radiograph(SAMPLE / "XrayRibLungRecon-Lateral.nrrd", LATERAL))  # a real pair
    twice = load_radiograph(SAMPLE / "XrayRibLungRecon-PA.nrrd", LATERAL)
    if copy == "mirrored":
        twice.pixels = twice.pixels[:, ::-1].copy()
    with pytest.raises(InputImageError, match="same picture as the PA image"):
        check_distinct_views(pa, twice)
    save_radiograph(tmp_path / "lateral.nrrd", twice)
    code = main(["--quiet", "reconstruct", "--pa", str(SAMPLE / "XrayRibLungRecon-PA.nrrd"), "--lateral",
                 str(tmp_path / "lateral.nrrd"), "--out", str(tmp_path / "out"), "--no-volume"])
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert code == 2 and "same picture as the PA image" in error and "a single view is not enough" in error
    assert "likely cause" not in error


def test_an_off_centre_patient_is_judged_about_its_own_midline(tmp_path):
    """The PA checks are taken about the patient's midline (the profile's mirror axis), not the image's centre:
    a patient lying 15 % of the width off-centre drew "looks inverted" when the bands were fixed to the image."""
    from XrayRibLungReconLib.radiograph import _column_profile, appearance_warnings, body_midline

    radiograph = load_radiograph(SAMPLE / "XrayRibLungRecon-PA.nrrd", PA)
    shift = int(0.15 * radiograph.shape[1])
    radiograph.pixels = np.pad(radiograph.pixels, ((0, 0), (0, shift)), mode="edge")[:, shift:].copy()
    assert abs(body_midline(_column_profile(radiograph.pixels, (0.3, 0.6))) - (0.5 * radiograph.shape[1] - shift)) < 8
    assert appearance_warnings(radiograph) == []
    for change, words in (("inverted", "looks inverted"), ("mirrored", "may be mirrored")):
        changed = load_radiograph(SAMPLE / "XrayRibLungRecon-PA.nrrd", PA)
        changed.pixels = radiograph.pixels.max() - radiograph.pixels if change == "inverted" else \
            radiograph.pixels[:, ::-1].copy()
        assert any(words in w for w in appearance_warnings(changed))
