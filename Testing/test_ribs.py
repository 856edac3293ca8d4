"""Rib measurements of method.md section 1 on synthetic rib masks with known answers, and mask loading."""

import json
from pathlib import Path

import numpy as np
import pytest

from XrayRibLungReconLib.errors import MaskError, SpacingError
from XrayRibLungReconLib.radiograph import save_mask_png
from XrayRibLungReconLib.ribs import load_rib_masks, measure_ribs

SAMPLE = Path(__file__).resolve().parents[1] / "Resources" / "SampleData"
SHAPE = (200, 260)


def l_shaped_rib(top, side, shape=SHAPE, spine=130, reach=80, thickness=8, drop=40):
    """A posterior bar from 10 px beside the spine out to the lateral arc, then the arc going down.

    Left ribs lie on the image's right. The lateral-most column is spine +/- (reach + 10);
    the run inward at the arc is 9 px (Sr = 4.5); the posterior part's innermost column is
    spine +/- 10, so R = reach - Sr.
    """
    mask = np.zeros(shape, bool)
    sign = 1 if side == "left" else -1
    inner, outer = spine + sign * 10, spine + sign * (reach + 10)
    lo, hi = sorted((inner, outer))
    mask[top:top + thickness, lo:hi + 1] = True  # posterior part
    arc_lo, arc_hi = sorted((outer, outer - sign * 8))
    mask[top:top + drop, arc_lo:arc_hi + 1] = True  # lateral arc: 9 px wide
    return mask


def synthetic_ribs():
    masks = {}
    for number, top in ((1, 20), (2, 45), (3, 70)):
        masks[f"rib_left_{number}"] = l_shaped_rib(top, "left")
        masks[f"rib_right_{number}"] = l_shaped_rib(top, "right")
    return masks


def test_known_measurements():
    result = measure_ribs(synthetic_ribs(), spacing_mm=0.5)
    rib = result.ribs["rib_left_2"]
    assert rib.outermost_px == (45 + 20, 220)  # the middle row of the arc (rows 45-84) at its lateral-most column
    assert rib.bone_radius_px == pytest.approx(4.5)
    assert rib.innermost_posterior_px[1] == 140
    assert rib.rib_radius_px == pytest.approx(80 - 4.5)
    right = result.ribs["rib_right_2"]
    assert right.outermost_px[1] == 40 and right.innermost_posterior_px[1] == 120
    assert result.spacings_px == {f"{s}_{a}_{a + 1}": 25.0 for s in ("left", "right") for a in (1, 2)}
    assert result.rbar_px == pytest.approx(25.0) and result.rbar_mm == pytest.approx(12.5)
    document = result.to_dict()
    assert document["ribs"]["rib_left_2"]["Sr_mm"] == pytest.approx(2.25)
    assert document["ribs"]["rib_left_2"]["R_mm"] == pytest.approx(37.75)
    assert document["inter_rib_distances"]["left_1_2"]["mm"] == pytest.approx(12.5)
    # the lateral points' rows: the rib's back beside the spine (its bar, rows 45-52), not its arc's middle
    assert 45 <= result.posterior_rows()["rib_left_2"] < 45 + 8 and rib.outermost_px[0] == 65


def test_a_rib_whose_anterior_part_rises_keeps_its_posterior_innermost_pixel():
    """A steep first rib: out and down from the spine to the lateral arc, then its anterior part back up
    toward the sternum, above the lateral-most row. The posterior part is found along the mask (geodesic
    from its higher end), so R runs to the posterior medial end (col 155), not to the anterior one (140)."""
    mask = np.zeros(SHAPE, bool)
    for col in range(155, 201):  # posterior part: rows 20 -> 60
        row = int(round(20 + (col - 155) * 40 / 45))
        mask[row:row + 8, col] = True
    mask[60:70, 193:201] = True  # the lateral arc
    for col in range(140, 194):  # anterior part: back medially and up to row 45
        row = int(round(62 - (193 - col) * 17 / 53))
        mask[row:row + 6, col] = True
    rib = measure_ribs({"rib_left_1": mask}, 0.5).ribs["rib_left_1"]
    assert rib.outermost_px[1] == 200
    assert rib.innermost_posterior_px[1] == 155
    assert rib.rib_radius_px == pytest.approx(45 - rib.bone_radius_px)


def test_lateral_point_and_sr_ignore_a_one_pixel_bump_and_specks():
    masks = synthetic_ribs()
    bumped = masks["rib_left_2"].copy()
    bumped[50, 221] = True  # one pixel sticks out of the arc (rows 45-84, cols 212-220)
    bumped[120, 250] = True  # a speck further out: not part of the rib
    rib = measure_ribs({"rib_left_2": bumped}, 0.5).ribs["rib_left_2"]
    assert abs(rib.outermost_px[0] - 65) <= 1  # still the middle of the arc's outer edge
    assert rib.bone_radius_px == pytest.approx(4.5)  # the arc's run, not the bump's


def test_cut_off_and_tiny_ribs_are_reported_and_left_out():
    masks = synthetic_ribs()
    cut = np.zeros(SHAPE, bool)
    cut[120:130, 150:260] = True  # reaches the image's right edge
    masks["rib_left_5"] = cut
    speck = np.zeros(SHAPE, bool)
    speck[150:152, 100:103] = True
    masks["rib_right_5"] = speck
    result = measure_ribs(masks, spacing_mm=0.5)
    assert "rib_left_5" not in result.ribs and "edge" in result.skipped["rib_left_5"]
    assert "rib_right_5" not in result.ribs and "small" in result.skipped["rib_right_5"]
    assert result.rbar_px == pytest.approx(25.0)  # the skipped ribs do not enter rbar


def test_bad_inputs():
    with pytest.raises(MaskError, match="no rib masks"):
        measure_ribs({}, 0.5)
    with pytest.raises(MaskError, match="rib_middle_2"):
        measure_ribs({"rib_middle_2": l_shaped_rib(20, "left")}, 0.5)
    with pytest.raises(SpacingError):
        measure_ribs(synthetic_ribs(), float("nan"))
    one = measure_ribs({"rib_left_1": l_shaped_rib(20, "left")}, 0.5)
    with pytest.raises(MaskError, match="two consecutive ribs"):
        _ = one.rbar_px
    with pytest.raises(MaskError, match="none of the rib masks"):
        measure_ribs({"rib_left_1": np.zeros(SHAPE, bool)}, 0.5)


def test_masks_from_a_png_folder_and_from_a_segmentation(tmp_path):
    import SimpleITK as sitk

    masks = synthetic_ribs()
    for name, mask in masks.items():
        save_mask_png(tmp_path / f"{name}.png", mask)
    loaded = load_rib_masks(tmp_path, SHAPE)
    assert sorted(loaded) == sorted(masks) and all(np.array_equal(loaded[n], masks[n]) for n in masks)
    with pytest.raises(MaskError, match="px"):
        load_rib_masks(tmp_path, (100, 100))
    # a Slicer-style .seg.nrrd: one slice, one label value per segment
    labels = np.zeros(SHAPE, np.uint8)
    names = ["rib_left_1", "rib_right_1", "lung_left"]
    for value, name in enumerate(names, start=1):
        labels[masks.get(name, np.zeros(SHAPE, bool))] = value
    image = sitk.GetImageFromArray(labels[np.newaxis])
    for index, name in enumerate(names):
        image.SetMetaData(f"Segment{index}_Name", name)
        image.SetMetaData(f"Segment{index}_LabelValue", str(index + 1))
        image.SetMetaData(f"Segment{index}_Layer", "0")
    sitk.WriteImage(image, str(tmp_path / "ribs.seg.nrrd"))
    segments = load_rib_masks(tmp_path / "ribs.seg.nrrd", SHAPE)
    assert sorted(segments) == ["rib_left_1", "rib_right_1"]  # other segments are ignored
    assert np.array_equal(segments["rib_right_1"], masks["rib_right_1"])
    with pytest.raises(MaskError):
        load_rib_masks(tmp_path / "nothing.seg.nrrd")


def test_true_rib_masks_of_the_sample_give_an_adult_rib_spacing(tmp_path):
    result = measure_ribs(load_rib_masks(SAMPLE / "truth" / "ribs"), spacing_mm=0.7)
    assert 18 < result.rbar_mm < 32  # adult rib spacing at the lateral arcs is about 2-3 cm
    assert len(result.ribs) >= 20
    for rib in result.ribs.values():
        assert 0.5 < rib.bone_radius_px * 0.7 < 15  # half a rib's width: a few mm
        assert 10 < rib.rib_radius_px * 0.7 < 160  # up to half the chest's width
    result.write_json(tmp_path / "measurements.json")
    assert "rbar_mm" in json.loads((tmp_path / "measurements.json").read_text())


def test_measure_ribs_command(tmp_path):
    from XrayRibLungReconLib.cli import main

    for name, mask in synthetic_ribs().items():
        save_mask_png(tmp_path / f"{name}.png", mask)
    out = tmp_path / "out"
    assert main(["--quiet", "measure-ribs", "--rib-masks", str(tmp_path), "--spacing", "0.5", "--out", str(out)]) == 0
    assert json.loads((out / "measurements.json").read_text())["rbar_mm"] == pytest.approx(12.5)
    assert main(["--quiet", "measure-ribs", "--rib-masks", str(tmp_path / "none"), "--spacing", "0.5",
                 "--out", str(out)]) == 2
    assert main(["--quiet", "measure-ribs", "--rib-masks", str(tmp_path), "--spacing", "0", "--out", str(out)]) == 2
