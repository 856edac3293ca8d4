"""The whole pipeline (``reconstruct``, ``demo``, batch, ``--scene``) on the sample pair, and its helpers."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from XrayRibLungReconLib.cli import main
from XrayRibLungReconLib.errors import GeometryError, MaskError
from XrayRibLungReconLib.geometry import ImageFrame
from XrayRibLungReconLib.pipeline import mask_on_frame, points_on_frame, split_lungs
from XrayRibLungReconLib.radiograph import LATERAL, PA, Radiograph

SAMPLE = Path(__file__).resolve().parents[1] / "Resources" / "SampleData"
PA_FILE, LATERAL_FILE = SAMPLE / "XrayRibLungRecon-PA.nrrd", SAMPLE / "XrayRibLungRecon-Lateral.nrrd"
TRUTH = SAMPLE / "truth"
TRUE_INPUTS = ["--lung-mask-pa", str(TRUTH / "lung_mask_pa.png"), "--rib-masks", str(TRUTH / "ribs"),
               "--lung-mask-lateral", str(TRUTH / "lung_mask_lateral.png"),
               "--lateral-points", str(TRUTH / "lateral_points.mrk.json")]


# --- helpers ------------------------------------------------------------------------------------

def test_split_lungs_labels_the_image_right_half_as_the_left_lung():
    mask = np.zeros((40, 60), bool)
    mask[5:30, 5:25] = True  # image left = patient's right
    mask[5:35, 35:55] = True
    labels = split_lungs(mask)
    assert labels[10, 10] == 2 and labels[10, 45] == 1 and labels[0, 0] == 0


@pytest.mark.parametrize("mask", [np.zeros((40, 60), bool), np.pad(np.ones((20, 20), bool), 10)[:40, :60]])
def test_split_lungs_refuses_an_empty_or_single_lung_mask(mask):
    with pytest.raises(MaskError):
        split_lungs(mask)


def _radiograph(shape, spacing, view=PA):
    """Noise of ``shape``, a different picture per view (the same picture twice is refused as a pair)."""
    seed = 0 if view == PA else 1
    return Radiograph(np.random.default_rng(seed).random(shape).astype(np.float32), (spacing, spacing), view, "test")


def test_masks_and_csv_points_on_the_original_image_map_to_the_frame(tmp_path):
    original = _radiograph((100, 80), 0.5)
    frame = ImageFrame(1.0, (50, 40), (50, 40))
    mask = np.zeros((100, 80), bool)
    mask[20:60, 10:30] = True
    on_frame = mask_on_frame(mask, original, frame, "lung mask")
    assert on_frame.shape == (50, 40)
    assert on_frame[20, 10] and not on_frame[40, 10]
    assert mask_on_frame(on_frame, original, frame, "lung mask") is not None  # already on the frame grid
    with pytest.raises(MaskError, match="lung mask is 10 x 10 px"):
        mask_on_frame(np.ones((10, 10), bool), original, frame, "lung mask")
    path = tmp_path / "seeds.csv"
    path.write_text("row,col,label\n39.5,19.5,L3\n")
    (row, col), = points_on_frame(path, original, frame, PA).values()
    assert row == pytest.approx(19.5) and col == pytest.approx(9.5)


def test_a_fine_pair_is_worked_on_at_the_finest_spacing_unless_a_common_spacing_is_given():
    from XrayRibLungReconLib.pipeline import ReconstructionOptions, place_pair

    pa, lateral = _radiograph((400, 300), 0.2), _radiograph((400, 300), 0.2, LATERAL)
    options = ReconstructionOptions(align_views=False)
    pa_frame, _, frame, _, _ = place_pair(pa, lateral, options)
    assert frame.spacing_mm == pytest.approx(0.5) and pa_frame.shape == (160, 120)
    for given in ({"common_spacing_mm": 0.2}, {"finest_spacing_mm": None}):
        assert place_pair(pa, lateral, ReconstructionOptions(align_views=False, **given))[2].spacing_mm == 0.2
    coarse = place_pair(_radiograph((100, 80), 0.8), _radiograph((100, 80), 0.8, LATERAL), options)[2]
    assert coarse.spacing_mm == pytest.approx(0.8)  # coarser pairs are never upsampled


def test_points_outside_the_image_are_refused_with_their_label(tmp_path):
    original = _radiograph((100, 80), 0.5, LATERAL)
    frame = ImageFrame(1.0, (50, 40), (50, 40))
    path = tmp_path / "points.csv"
    path.write_text("row,col,label\n10,10,P1\n500,10,P2\n")
    with pytest.raises(GeometryError, match="P2"):
        points_on_frame(path, original, frame, LATERAL)


# --- the command line ---------------------------------------------------------------------------

def test_reconstruct_needs_both_views(tmp_path, capsys):
    assert main(["--quiet", "reconstruct", "--pa", str(PA_FILE), "--out", str(tmp_path)]) == 2
    assert "two views" in capsys.readouterr().err


def test_reconstruct_refuses_rib_masks_of_another_image(tmp_path, capsys):
    from PIL import Image

    folder = tmp_path / "ribs"
    folder.mkdir()
    Image.fromarray(np.full((30, 30), 255, np.uint8)).save(folder / "rib_left_3.png")
    code = main(["--quiet", "reconstruct", "--pa", str(PA_FILE), "--lateral", str(LATERAL_FILE), "--rib-masks",
                 str(folder), "--lung-mask-pa", str(TRUTH / "lung_mask_pa.png"), "--out", str(tmp_path / "out")])
    assert code == 2
    assert "rib mask rib_left_3 is 30 x 30 px" in capsys.readouterr().err


@pytest.fixture(scope="module")
def reconstructed(tmp_path_factory):
    """``reconstruct`` on the sample pair from its true 2D inputs, with a scene bundle."""
    out = tmp_path_factory.mktemp("reconstructed")
    code = main(["--quiet", "reconstruct", "--pa", str(PA_FILE), "--lateral", str(LATERAL_FILE), *TRUE_INPUTS,
                 "--out", str(out), "--scene", str(out / "scene.mrb")])
    assert code == 0
    return out


def test_reconstruct_writes_every_output_of_the_contract(reconstructed):
    for name in ("lung_mask_pa.png", "lung_mask_lateral.png", "measurements.json", "lateral_borders.json",
                 "ribs.vtp", "lungs.vtp", "volume.nrrd", "volume_clipped.nrrd", "summary.json", "report.html",
                 "scene.mrb"):
        assert (reconstructed / name).is_file(), name
    assert sorted(p.name for p in (reconstructed / "ribs").glob("rib_*.png"))
    summary = json.loads((reconstructed / "summary.json").read_text())
    assert summary["sources"]["rib masks"] == "given" and summary["sources"]["lung fields"] == "given"
    assert summary["sources"]["lateral lung field"] == "given"
    for side in ("left", "right"):
        assert 300 < summary["lung_volumes_ml"][side] < 4000  # an adult lung, not a speck or a box
    assert set(summary["timings_s"]) >= {"rib cage", "lungs", "volume", "total"}
    assert summary["peak_memory_mb"] > 0


def test_meshes_carry_their_labels_and_the_clipped_volume_is_zero_outside(reconstructed):
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

    from XrayRibLungReconLib.frame_volume import read_frame_volume

    labels = {}
    for name, array in (("ribs.vtp", "rib"), ("lungs.vtp", "lung")):
        reader = vtkXMLPolyDataReader()
        reader.SetFileName(str(reconstructed / name))
        reader.Update()
        labels[array] = set(vtk_to_numpy(reader.GetOutput().GetCellData().GetArray(array)).tolist())
    assert labels["lung"] == {1, 2}
    assert len(labels["rib"]) >= 10 and labels["rib"] <= set(range(1, 25))
    volume, _ = read_frame_volume(reconstructed / "volume.nrrd")
    clipped, _ = read_frame_volume(reconstructed / "volume_clipped.nrrd")
    assert volume.shape == clipped.shape
    inside = clipped != 0
    assert 0.02 < inside.mean() < 0.5
    np.testing.assert_array_equal(clipped[inside], volume[inside])


def test_the_report_embeds_its_pictures(reconstructed):
    text = (reconstructed / "report.html").read_text()
    assert text.count("data:image/png;base64,") >= 4  # two radiographs, 3D views, volume projections
    assert "Rib measurements" in text and "mL" in text
    assert "<script" not in text and "http://" not in text.replace("http://www.w3.org/2000/svg", "")


def test_the_scene_bundle_reads_back_with_every_node(reconstructed, tmp_path):
    pytest.importorskip("slicer")
    from XrayRibLungReconLib.headless import HeadlessScene

    headless = HeadlessScene(cache_dir=tmp_path / "cache").install()
    try:
        assert headless.app_logic.OpenSlicerDataBundle(str(reconstructed / "scene.mrb"), str(_made(tmp_path / "x")))
        scene = headless.scene
        names = {scene.GetNthNode(i).GetName() for i in range(scene.GetNumberOfNodes())}
        for name in ("PA radiograph", "lateral radiograph", "Lung fields", "Ribs", "Lateral points", "Rear border",
                     "Rib cage", "Left lung", "Right lung", "Volume clipped to the lungs"):
            assert name in names, name
        ribs = scene.GetFirstNodeByName("Rib cage")
        assert ribs.GetPolyData().GetNumberOfCells() > 100
        segmentation = scene.GetFirstNodeByName("Ribs").GetSegmentation()
        assert segmentation.GetNumberOfSegments() >= 10
    finally:
        headless.close()


def _made(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    return path


def test_batch_reports_a_failing_case_and_runs_the_others(tmp_path, capsys):
    table = tmp_path / "pairs.csv"
    with open(table, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["case", "pa", "lateral"])
        writer.writerow(["missing", str(tmp_path / "nothing.png"), str(LATERAL_FILE)])
        writer.writerow(["single", str(PA_FILE), ""])
    code = main(["--quiet", "reconstruct", "--batch", str(table), "--out", str(tmp_path / "out")])
    assert code == 2
    with open(tmp_path / "out" / "summary.csv") as handle:
        rows = {row["case"]: row for row in csv.DictReader(handle)}
    assert rows["missing"]["status"] == "bad input" and "nothing.png" in rows["missing"]["reason"]
    assert rows["single"]["status"] == "bad input" and "lateral" in rows["single"]["reason"]


def test_a_lateral_exposed_higher_is_aligned_from_the_images(tmp_path):
    from XrayRibLungReconLib.radiograph import load_radiograph, save_radiograph

    lateral = load_radiograph(LATERAL_FILE, LATERAL)
    padded = np.pad(lateral.pixels, ((30, 0), (0, 0)), mode="edge")  # exposed 21 mm higher: its top shows more
    shifted = Radiograph(padded, lateral.spacing_mm, LATERAL, "shifted")
    save_radiograph(tmp_path / "lateral.nrrd", shifted)
    pa_inputs = TRUE_INPUTS[:4]  # the lateral lung mask and points belong to the unshifted image
    code = main(["--quiet", "reconstruct", "--pa", str(PA_FILE), "--lateral", str(tmp_path / "lateral.nrrd"),
                 *pa_inputs, "--no-volume", "--out", str(tmp_path / "out")])
    assert code == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["view_alignment"]["offset_mm"] == pytest.approx(-21.0, abs=1.5)
    assert summary["frame"]["lateral_offset_mm"] == pytest.approx(21.0, abs=1.5)
    assert any("estimated" in w for w in summary["warnings"])
    assert len(summary["ribs_reconstructed"]) >= 20
    # the lateral stages work on the lateral's own rows: its lung field is found (it needed the PA's rows) and the
    # automatic rear points lie at the ribs' heights, 30 rows down in this image (they were put 30 rows too high)
    assert summary["sources"]["lateral lung field"] == "automatic"
    proposed = json.loads((tmp_path / "out" / "lateral_borders.json").read_text())["rear"]["points_px"]
    true_rows = {row["label"]: float(row["row"]) for row in csv.DictReader(open(TRUTH / "lateral_points.csv"))}
    offsets = [proposed[label][0] - true_rows[label] for label in proposed if label in true_rows]
    assert len(offsets) >= 6 and abs(np.median(offsets) - 30.0) <= 6.0


def test_demo_runs_every_stage_on_the_sample_pair(tmp_path):
    assert main(["--quiet", "demo", "--out", str(tmp_path), "--no-volume"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["sources"] == {"lung fields": "automatic", "rib seeds": "given", "rib masks": "automatic",
                                  "lateral points": "given", "lateral lung field": "automatic"}
    assert len(summary["ribs_reconstructed"]) >= 10
    assert (tmp_path / "report.html").is_file() and (tmp_path / "lungs.vtp").is_file()


def test_a_batch_folder_holds_one_case_per_sub_folder(tmp_path, capsys):
    case = tmp_path / "cases" / "patient1"
    case.mkdir(parents=True)
    (case / "pa.png").write_bytes(b"not a png")
    (case / "lateral.png").write_bytes(b"not a png")
    (tmp_path / "cases" / "empty").mkdir()
    assert main(["--quiet", "reconstruct", "--batch", str(tmp_path / "cases"), "--out", str(tmp_path / "out")]) == 2
    with open(tmp_path / "out" / "summary.csv") as handle:
        rows = {row["case"]: row for row in csv.DictReader(handle)}
    assert rows["patient1"]["status"] == "bad input" and "pa.png" in rows["patient1"]["reason"]
    assert rows["empty"]["status"] == "bad input" and "one PA and one lateral" in rows["empty"]["reason"]


@pytest.mark.reference_ct
def test_validate_scores_every_stage_against_the_ct(reference_ct, tmp_path, capsys):
    assert main(["--quiet", "validate", "--out", str(tmp_path), "--spacing", "1.4", "--end-to-end-only",
                 "--no-volume"]) == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())["end to end"]
    assert {"lung fields (PA)", "rib masks (PA)", "rib measurements", "rib cage (3D)", "lungs (3D)"} <= set(metrics)
    assert 0.9 < metrics["lung fields (PA)"]["scores"]["accuracy"] <= 1.0
    assert 0.5 < metrics["lungs (3D)"]["scores"]["dice"] <= 1.0  # far from a box or a speck
    assert metrics["rib cage (3D)"]["scores"]["ribs_scored"] >= 10
    # end to end, only the targets the stage issues set end to end are shown
    assert metrics["rib cage (3D)"]["targets"] == {}
    assert set(metrics["rib measurements"]["targets"]) == {"rbar_error_pct", "Sr_mean_error_pct", "R_mean_error_pct"}
    assert "rbar_all_pairs_error_pct" in metrics["rib measurements"]["scores"]
    assert metrics["lungs (3D)"]["targets"] == {"dice": [">=", 0.75], "volume_error_pct": ["<=", 20.0]}
    report = (tmp_path / "report.html").read_text()
    assert "Scores against the CT" in report and report.count("<svg") >= 4
    assert "rib cage (3D): mean_surface_distance_mm" in capsys.readouterr().out


def test_an_implausible_lung_volume_names_the_spacing():
    """A JPEG pair without spacing is taken at 1 mm (geometry.md): 1024 px tall, its lungs came out at 52 and 59 L."""
    from XrayRibLungReconLib.pipeline import lung_volume_warning

    assert lung_volume_warning({"left": 1740.0, "right": 1953.0}) is None
    assert lung_volume_warning({"left": 250.0, "right": 300.0}) is None  # a small child
    big = lung_volume_warning({"left": 52055.0, "right": 58562.0})
    assert big and "110.6 L" in big and "--spacing" in big and "3 x an adult's" in big
    small = lung_volume_warning({"left": 60.0, "right": 70.0})
    assert small and "0.1 L" in small and "0.32 x" in small
