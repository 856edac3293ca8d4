"""Tests of the ``xrayriblungrecon`` command line (cli.md): exit codes, messages and ``check`` outputs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from XrayRibLungReconLib import __version__
from XrayRibLungReconLib.cli import main
from XrayRibLungReconLib.geometry import ImageFrame


def console_script() -> Path:
    for candidate in (Path(sys.executable).parent / "xrayriblungrecon", Path("/work/main/.venv/bin/xrayriblungrecon")):
        if candidate.is_file():
            return candidate
    pytest.skip("the xrayriblungrecon console script is not installed")


def write_nrrd(path, shape, spacing, seed=0, value=None):
    pixels = np.full(shape, value, np.float32) if value is not None else \
        np.random.default_rng(seed).random(shape).astype(np.float32)
    image = sitk.GetImageFromArray(pixels)
    image.SetSpacing((spacing, spacing))
    sitk.WriteImage(image, str(path))
    return str(path)


@pytest.fixture
def pair(tmp_path):
    """PA 160 x 128 px at 0.5 mm (80 x 64 mm) and lateral 100 x 90 px at 0.8 mm (80 x 72 mm)."""
    return (write_nrrd(tmp_path / "pa.nrrd", (160, 128), 0.5, seed=1),
            write_nrrd(tmp_path / "lateral.nrrd", (100, 90), 0.8, seed=2))


def error_line(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("error: ")
    assert "Traceback" not in err[0]
    return err[0]


def test_check_writes_summary(tmp_path, pair, capsys):
    out = tmp_path / "out"
    assert main(["check", "--pa", pair[0], "--lateral", pair[1], "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert "common spacing 0.8 mm" in stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["version"] == __version__
    frame = ImageFrame.from_dict(summary["frame"])
    assert frame.spacing_mm == 0.8  # the coarser of the two finest spacings (0.5 and 0.8)
    assert frame.pa_shape == (100, 80)  # 160 x 128 px at 0.5 mm -> 0.8 mm
    assert frame.lateral_shape == (100, 90)
    assert frame.lateral_offset_mm == 0.0
    np.testing.assert_allclose(summary["pa_ijk_to_ras"], frame.pa_ijk_to_ras(), atol=1e-6)
    np.testing.assert_allclose(summary["pa_ijk_to_ras"],
                               [[-0.8, 0, 0, -0.4], [0, 0, -0.8, -36.0], [0, -0.8, 0, -0.4], [0, 0, 0, 1]], atol=1e-6)
    np.testing.assert_allclose(summary["lateral_ijk_to_ras"], frame.lateral_ijk_to_ras(), atol=1e-6)
    assert summary["inputs"]["PA"]["shape_px"] == [100, 80]
    assert summary["inputs"]["PA"]["spacing_mm"] == [0.8, 0.8]
    assert summary["inputs"]["PA"]["size_mm"] == [80.0, 64.0]
    assert summary["inputs"]["lateral"]["size_mm"] == [80.0, 72.0]
    assert [w for w in summary["warnings"] if "spacing" in w] == []
    written = sitk.ReadImage(str(out / "pa.nrrd"))  # a one-slice volume in the coronal plane of the frame
    assert written.GetSize() == (80, 100, 1)
    assert written.GetSpacing() == pytest.approx((0.8, 0.8, 0.8))
    frame = ImageFrame.from_dict(summary["frame"])
    lps = np.array(written.TransformIndexToPhysicalPoint((7, 3, 0)))
    np.testing.assert_allclose(lps * [-1, -1, 1], frame.pa_pixel_to_ras(3, 7), atol=1e-6)


def test_check_with_spacing_options(tmp_path, pair):
    out = tmp_path / "out"
    argv = ["--quiet", "check", "--pa", pair[0], "--lateral", pair[1], "--out", str(out), "--pa-spacing", "0.4",
            "--lateral-spacing", "0.6", "--lateral-offset", "5"]
    assert main(argv) == 0
    frame = ImageFrame.from_dict(json.loads((out / "summary.json").read_text())["frame"])
    assert frame.spacing_mm == pytest.approx(0.6)
    assert frame.pa_shape == (round(160 * 0.4 / 0.6), round(128 * 0.4 / 0.6))  # (107, 85)
    assert frame.lateral_shape == (100, 90)
    assert frame.lateral_offset_mm == 5.0


def test_check_common_spacing_and_png_warning(tmp_path, capsys):
    from PIL import Image

    rng = np.random.default_rng(3)
    Image.fromarray(rng.integers(0, 256, (100, 80)).astype(np.uint8)).save(tmp_path / "pa.png")
    Image.fromarray(rng.integers(0, 256, (100, 90)).astype(np.uint8)).save(tmp_path / "lat.png")
    out = tmp_path / "out"
    argv = ["check", "--pa", str(tmp_path / "pa.png"), "--lateral", str(tmp_path / "lat.png"), "--out", str(out),
            "--common-spacing", "1.25"]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert err.count("warning:") == 2 and "1 mm" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frame"]["spacing_mm"] == 1.25
    assert summary["frame"]["pa_shape"] == [80, 64]
    assert len([w for w in summary["warnings"] if "spacing" in w]) == 2


def test_check_missing_file(tmp_path, pair, capsys):
    missing = str(tmp_path / "nothere.nrrd")
    assert main(["check", "--pa", pair[0], "--lateral", missing, "--out", str(tmp_path / "o")]) == 2
    line = error_line(capsys)
    assert "not found" in line and "nothere.nrrd" in line and "lateral" in line
    assert not (tmp_path / "o" / "summary.json").exists()


def test_check_constant_image(tmp_path, pair, capsys):
    flat = write_nrrd(tmp_path / "flat.nrrd", (100, 90), 0.8, value=3.0)
    assert main(["check", "--pa", flat, "--lateral", pair[1], "--out", str(tmp_path / "o")]) == 2
    assert "constant" in error_line(capsys)


@pytest.mark.parametrize("option, value", [("--spacing", "nan"), ("--spacing", "0"), ("--spacing", "-0.5"),
                                           ("--spacing", "inf"), ("--lateral-spacing", "-1"),
                                           ("--common-spacing", "-1"), ("--common-spacing", "nan")])
def test_check_bad_spacing(tmp_path, pair, capsys, option, value):
    argv = ["check", "--pa", pair[0], "--lateral", pair[1], "--out", str(tmp_path / "o"), option, value]
    assert main(argv) == 2
    assert "spacing" in error_line(capsys)


def test_check_zero_pa_spacing_is_refused(tmp_path, pair, capsys):
    argv = ["check", "--pa", pair[0], "--lateral", pair[1], "--out", str(tmp_path / "o"), "--pa-spacing", "0"]
    assert main(argv) == 2
    assert "spacing" in error_line(capsys)


def test_check_zero_common_spacing_is_refused(tmp_path, pair, capsys):
    argv = ["check", "--pa", pair[0], "--lateral", pair[1], "--out", str(tmp_path / "o"), "--common-spacing", "0"]
    assert main(argv) == 2
    assert "spacing" in error_line(capsys)


def test_check_bad_lateral_offset(tmp_path, pair, capsys):
    argv = ["check", "--pa", pair[0], "--lateral", pair[1], "--out", str(tmp_path / "o"), "--lateral-offset", "nan"]
    assert main(argv) == 2
    assert "offset" in error_line(capsys)


def test_simulate_ct_without_labels(tmp_path, capsys):
    assert main(["simulate", "--ct", str(tmp_path / "only.nii"), "--out", str(tmp_path / "o")]) == 2
    line = error_line(capsys)
    assert "--ct" in line and "--labels" in line


def test_missing_required_option_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["check", "--pa", "x.png", "--out", str(tmp_path)])
    assert info.value.code == 2
    assert "--lateral" in capsys.readouterr().err


def test_version_in_process(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"xrayriblungrecon {__version__}"


# --- the installed console script ---------------------------------------------------------------

def test_console_script_version():
    result = subprocess.run([str(console_script()), "--version"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0
    assert result.stdout.strip() == f"xrayriblungrecon {__version__}"


def test_console_script_prints_each_load_warning_once(tmp_path):
    """A load warning (no spacing in a PNG) is printed once per image, as "warning: ...", not logged again."""
    from PIL import Image

    rng = np.random.default_rng(4)
    for name, width in (("pa.png", 80), ("lat.png", 90)):
        Image.fromarray(rng.integers(0, 256, (100, width)).astype(np.uint8)).save(tmp_path / name)
    result = subprocess.run([str(console_script()), "--quiet", "check", "--pa", str(tmp_path / "pa.png"),
                             "--lateral", str(tmp_path / "lat.png"), "--out", str(tmp_path / "out")],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    lines = result.stderr.splitlines()
    assert result.stderr.count("has no pixel spacing") == 2
    assert all(line.startswith("warning: ") for line in lines) and len(set(lines)) == len(lines)


def test_console_script_bad_input(tmp_path, pair):
    missing = str(tmp_path / "absent.png")
    result = subprocess.run([str(console_script()), "check", "--pa", missing, "--lateral", pair[1],
                             "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error:")
    assert "not found" in lines[0] and "absent.png" in lines[0]
    assert "Traceback" not in result.stderr


def test_reconstruct_with_the_views_swapped_names_that_cause(tmp_path, capsys):
    """The lateral given as the PA: refused at the lung fields with the swap named, and without the appearance
    checks' guesses (the PA given as the lateral looks "mirrored") appended."""
    sample = Path(__file__).resolve().parents[1] / "Resources" / "SampleData"
    argv = ["reconstruct", "--pa", str(sample / "XrayRibLungRecon-Lateral.nrrd"),
            "--lateral", str(sample / "XrayRibLungRecon-PA.nrrd"), "--out", str(tmp_path / "out"), "--no-volume"]
    assert main(argv) == 2
    line = error_line(capsys)
    assert "not two lungs side by side" in line and "likely cause" not in line
