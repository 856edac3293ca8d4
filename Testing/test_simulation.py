"""Radiograph simulation on a synthetic phantom CT (no network) and on the reference CT."""

import json

import numpy as np
import pytest

from XrayRibLungReconLib import scores
from XrayRibLungReconLib.errors import InputImageError, ReferenceDataError, XrayReconError
from XrayRibLungReconLib.radiograph import load_mask_png, load_radiograph
from XrayRibLungReconLib.simulation import (
    CTVolume,
    SimulationSettings,
    attenuation,
    body_mask,
    load_ct,
    remove_contrast_medium,
    rotate_about_vertical,
    simulate,
    write_simulation,
)

NAMES = {1: "lung_upper_lobe_left", 2: "lung_upper_lobe_right", 3: "heart", 4: "liver",
         5: "rib_left_1", 6: "rib_right_1", 7: "vertebrae_T5"}


def ellipsoid(shape, centre, radii):
    grid = np.ogrid[tuple(slice(0, n) for n in shape)]
    return sum(((g - c) / r) ** 2 for g, c, r in zip(grid, centre, radii)) <= 1.0


@pytest.fixture(scope="module")
def phantom(tmp_path_factory):
    """A 2 mm phantom chest written as NIfTI in LPS order: body, lungs, heart, liver, spine, ribs, a table."""
    import SimpleITK as sitk

    shape = (60, 100, 80)  # frame order [i (S down), j (toward L), k (toward P)]
    hu = np.full(shape, -1000.0, np.float32)
    labels = np.zeros(shape, np.uint8)
    body = ellipsoid(shape, (30, 50, 38), (60, 42, 28))
    hu[body] = 40
    lung_left = ellipsoid(shape, (25, 68, 38), (20, 13, 18))  # patient's left = larger j
    lung_right = ellipsoid(shape, (25, 32, 38), (20, 13, 18))
    heart = ellipsoid(shape, (33, 57, 28), (9, 9, 8))
    liver = ellipsoid(shape, (52, 40, 38), (8, 20, 18))
    spine = ellipsoid(shape, (30, 50, 58), (40, 4, 4))
    for mask, value, number in ((lung_left, -850, 1), (lung_right, -850, 2), (heart, 40, 3), (liver, 60, 4),
                                (spine, 700, 7)):
        hu[mask] = value
        labels[mask] = number
    for number, j0 in ((5, 78), (6, 22)):  # one rib per side: a bar around the lateral lung
        rib = np.zeros(shape, bool)
        rib[14:17, j0 - 2:j0 + 2, 20:56] = True
        hu[rib] = 900
        labels[rib] = number
    hu[:, :, 70:73] = 100  # a table behind the patient, not touching the body
    hu[heart & (np.arange(shape[2]) < 26)[None, None, :]] = 300  # contrast-enhanced blood
    # frame [i, j, k] -> LPS array [z (S up), y (P), x (L)]
    def to_lps(array):
        return np.ascontiguousarray(array[::-1].transpose(0, 2, 1))
    folder = tmp_path_factory.mktemp("phantom")
    for name, array in (("ct.nii.gz", hu), ("labels.nii.gz", labels)):
        image = sitk.GetImageFromArray(to_lps(array))
        image.SetSpacing((2.0, 2.0, 2.0))
        image.SetOrigin((-100.0, -80.0, -120.0))
        sitk.WriteImage(image, str(folder / name))
    parts = dict(lung_left=labels == 1, lung_right=labels == 2, heart=heart, body=body)  # after overlaps
    return load_ct(folder / "ct.nii.gz", folder / "labels.nii.gz", NAMES), parts


def test_load_ct_orients_like_the_frame(phantom):
    ct, parts = phantom
    assert ct.hu.shape == (60, 100, 80)
    assert ct.spacing_mm == (2.0, 2.0, 2.0)
    assert np.array_equal(ct.labels == 1, parts["lung_left"])  # left lung stays on the larger j
    # corner: LPS origin (-100, -80, -120) is the centre of voxel x=0,y=0,z=0
    assert ct.corner_ras == pytest.approx((101.0, 81.0, -120 + 59 * 2 + 1))


def test_attenuation_scales_with_density_and_boosts_bone():
    settings = SimulationSettings(bone_gain=2.0)
    hu = np.array([[[-1000.0, 0.0, 1000.0, 150.0]]], np.float32)
    mu = attenuation(hu, np.ones_like(hu, bool), settings)
    water = settings.mu_water_per_mm
    assert mu.ravel() == pytest.approx([0.0, water, 2 * water + 2 * water * 0.85, 1.15 * water], rel=1e-5)
    assert attenuation(hu, np.zeros_like(hu, bool), settings).max() == 0


def test_body_mask_drops_the_table(phantom):
    ct, parts = phantom
    body = body_mask(ct.hu)
    assert not body[:, :, 70:73].any()
    assert scores.dice(body, parts["body"]) > 0.98


def test_contrast_medium_is_removed(phantom):
    ct, parts = phantom
    hu = remove_contrast_medium(ct.hu, ct.labels, ct)
    assert hu[parts["heart"]].max() <= 40
    assert hu[ct.labels == 7].max() == 700  # bone is kept


def test_rotation_turns_the_left_side_forward():
    volume = np.zeros((1, 41, 41), np.float32)
    volume[0, 35, 20] = 1  # patient's left (j > centre), mid depth
    turned = rotate_about_vertical(volume, 30.0, (20.0, 20.0), (1.0, 1.0), order=1)
    j, k = np.unravel_index(np.argmax(turned[0]), turned[0].shape)
    assert k < 20  # moved anterior
    assert (j - 20) == pytest.approx(15 * np.cos(np.radians(30)), abs=1)
    assert (20 - k) == pytest.approx(15 * np.sin(np.radians(30)), abs=1)


def test_settings_reject_bad_values():
    for bad in (dict(spacing_mm=0), dict(spacing_mm=float("nan")), dict(gamma=0), dict(noise=-1),
                dict(rotation_deg=float("inf")), dict(truth_voxel_mm=-1)):
        with pytest.raises(XrayReconError):
            SimulationSettings(**bad)


def test_phantom_simulation_looks_like_a_radiograph(phantom):
    ct, parts = phantom
    sim = simulate(ct, SimulationSettings(spacing_mm=1.0))
    assert sim.pa.shape == (120, 200) and sim.lateral.shape == (120, 160)
    pa = sim.pa.pixels
    field = sim.truth_masks["lung_mask_pa"]
    outside = np.zeros_like(field)
    outside[:, :5] = True  # air beside the body
    assert pa[field].mean() < pa[sim.truth_masks["lung_mask_pa_any"] & ~field].mean()  # lungs darker than heart/liver
    assert pa[outside].mean() < pa[field].mean()  # air darkest
    assert sim.truth_masks["lung_mask_pa_left"].nonzero()[1].mean() > 100  # patient's left on the image's right


def test_phantom_truth_masks(phantom):
    ct, parts = phantom
    sim = simulate(ct, SimulationSettings(spacing_mm=1.0))
    lungs = parts["lung_left"] | parts["lung_right"]
    expected_pa = np.repeat(np.repeat(lungs.any(axis=2), 2, axis=0), 2, axis=1)
    assert scores.dice(sim.truth_masks["lung_mask_pa_any"], expected_pa) > 0.97
    expected_lateral = np.repeat(np.repeat(lungs.any(axis=1), 2, axis=0), 2, axis=1)
    assert scores.dice(sim.truth_masks["lung_mask_lateral_any"], expected_lateral) > 0.97
    # the radiologist's field stops at the heart and the liver
    heart_pa = np.repeat(np.repeat(parts["heart"].any(axis=2), 2, axis=0), 2, axis=1)
    assert not (sim.truth_masks["lung_mask_pa"] & heart_pa).any()
    assert sim.truth_masks["lung_mask_pa"].sum() < sim.truth_masks["lung_mask_pa_any"].sum()
    assert 0 < sim.meta["lung_fraction_hidden_on_pa"] < 0.5
    # 3D truth in the frame at 1 mm: twice the CT's size per axis, label 1 = left lung
    assert sim.lungs_3d.shape == (120, 200, 160)
    left_volume_ml = (sim.lungs_3d == 1).sum() / 1000.0
    assert left_volume_ml == pytest.approx(parts["lung_left"].sum() * 8 / 1000.0, rel=0.01)


def test_phantom_ribs_seeds_and_points(phantom):
    ct, _ = phantom
    sim = simulate(ct, SimulationSettings(spacing_mm=1.0))
    assert sorted(sim.rib_masks) == ["rib_left_1", "rib_right_1"]
    for label, (row, col) in sim.rib_seeds.items():
        name = ("rib_left_" if label[0] == "L" else "rib_right_") + label[1:]
        assert sim.rib_masks[name][int(round(row)), int(round(col))], label
    rear_row, rear_col = sim.lateral_points["P1"]
    front_row, front_col = sim.lateral_points["A1"]
    assert rear_col == pytest.approx(111, abs=1.5) and front_col == pytest.approx(40, abs=1.5)
    assert 28 <= rear_row <= 34


def test_write_simulation_files(phantom, tmp_path):
    ct, _ = phantom
    sim = simulate(ct, SimulationSettings(spacing_mm=1.0, noise=0.01, photons=1e5))
    write_simulation(sim, tmp_path)
    for name in ("pa.png", "lateral.png", "pa.nrrd", "lateral.nrrd", "meta.json", "truth/lung_mask_pa.png",
                 "truth/lung_mask_pa_any.png", "truth/lung_mask_lateral.png", "truth/lung_mask_lateral_any.png",
                 "truth/ribs/rib_left_1.png", "truth/rib_cage_lateral.png", "truth/lungs.nrrd", "truth/ribs.nrrd",
                 "truth/lateral_points.mrk.json", "truth/rib_seeds.mrk.json"):
        assert (tmp_path / name).is_file(), name
    pa = load_radiograph(tmp_path / "pa.nrrd", "PA")
    assert pa.spacing_mm == (1.0, 1.0) and pa.shape == (120, 200)
    png = load_radiograph(tmp_path / "pa.png", "PA", spacing_mm=1.0)
    assert np.array_equal(png.pixels, pa.pixels)  # the 16-bit PNG keeps the values
    meta = json.loads((tmp_path / "meta.json").read_text())
    assert meta["frame"]["spacing_mm"] == 1.0
    mask = load_mask_png(tmp_path / "truth" / "lung_mask_pa.png", pa.shape)
    assert np.array_equal(mask, sim.truth_masks["lung_mask_pa"])


def test_noise_changes_the_image_reproducibly(phantom):
    ct, _ = phantom
    clean = simulate(ct, SimulationSettings(spacing_mm=1.5)).pa.pixels
    noisy = simulate(ct, SimulationSettings(spacing_mm=1.5, noise=0.05, seed=3)).pa.pixels
    again = simulate(ct, SimulationSettings(spacing_mm=1.5, noise=0.05, seed=3)).pa.pixels
    assert np.array_equal(noisy, again)
    assert 0.03 < np.std((noisy - clean) / 60000.0) < 0.07


def test_ct_without_body_is_refused():
    ct = CTVolume(np.full((4, 70, 70), -1000.0, np.float32), np.zeros((4, 70, 70), np.uint8),
                  (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), NAMES)
    with pytest.raises(InputImageError, match="no body"):
        simulate(ct)


def test_unreadable_ct_names_the_problem(tmp_path):
    bad = tmp_path / "ct.nii.gz"
    bad.write_bytes(b"not a volume")
    with pytest.raises(ReferenceDataError, match="cannot read the CT"):
        load_ct(bad, bad, NAMES)


@pytest.mark.reference_ct
def test_reference_radiographs_look_like_chest_radiographs(simulated_0p7):
    out = simulated_0p7
    pa = load_radiograph(out / "pa.nrrd", "PA").pixels
    lateral = load_radiograph(out / "lateral.nrrd", "lateral").pixels
    field = load_mask_png(out / "truth" / "lung_mask_pa.png")
    lateral_field = load_mask_png(out / "truth" / "lung_mask_lateral.png")
    rows, cols = pa.shape
    spine = pa[rows // 3: 2 * rows // 3, cols // 2 - 10: cols // 2 + 10]
    assert pa[field].mean() < 0.8 * spine.mean()  # dark lungs, bright spine/mediastinum
    assert lateral[lateral_field].mean() < lateral[lateral > 0].mean()
    assert 0.10 < field.mean() < 0.30  # lung fields cover a plausible share of the detector
    meta = json.loads((out / "meta.json").read_text())
    assert 0.2 < meta["lung_fraction_hidden_on_pa"] < 0.45
    assert len(meta["ribs_present"]) == 24
    points = meta["lateral_points_px"]
    rear_rows = [points[f"P{n}"][0] for n in range(1, 13)]
    assert rear_rows == sorted(rear_rows)  # rear border points descend with the rib number
