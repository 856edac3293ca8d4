"""Warnings for radiographs that look inverted or mirrored (on the simulated sample pair, offline)."""

from pathlib import Path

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
