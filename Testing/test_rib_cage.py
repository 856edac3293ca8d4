"""Tests of the 3D rib cage from half-torus templates (rib_cage.py).

A synthetic rib cage (elliptical tubes descending from the spine to the front, radius 4 mm)
is projected into PA rib masks and lateral border points; the reconstruction must come back
within a few mm of the tubes' surfaces, as closed manifold meshes, with no NaN.
"""

import numpy as np
import pytest

from XrayRibLungReconLib.errors import GeometryError, MaskError
from XrayRibLungReconLib.geometry import ImageFrame
from XrayRibLungReconLib.lateral_borders import lateral_borders
from XrayRibLungReconLib.rib_cage import (
    ROTATION_REFERENCES,
    STEP_NAMES,
    RibCage,
    RibCageOptions,
    analyse_rib_mask,
    estimate_rotation,
    make_template,
    posterior_to_spine,
    reconstruct_rib_cage,
    rib_label,
    tube_mesh,
    write_ribs_vtp,
)
from XrayRibLungReconLib.ribs import measure_ribs

SPACING = 1.5
FRAME = ImageFrame(SPACING, (220, 240), (220, 200))
TUBE_MM = 4.0
RIBS = range(1, 9)


def synthetic_rib_surface(side: str, number: int, samples: int = 400) -> np.ndarray:
    """(N, 3) RAS points (mm) on one synthetic rib tube: a half ellipse (lateral semi-axis a,
    depth semi-axis b) from the spine at the rear to 0.8 pi, descending 45 mm."""
    a, b = 60.0 + 8.0 * number, 50.0 + 5.0 * number
    t = np.linspace(0.0, 0.8 * np.pi, samples)[:, None]
    phi = np.linspace(0.0, 2 * np.pi, 24, endpoint=False)[None, :]
    sign = -1.0 if side == "left" else 1.0
    centre_r, rear_a, top_s = -180.0 + sign * 6.0, -250.0, -25.0 - 20.0 * number
    r = centre_r + sign * a * np.sin(t)
    depth = rear_a + b * (1.0 - np.cos(t))
    s = top_s - 70.0 * (t / np.pi) ** 2
    radial = np.stack([sign * np.sin(t), -np.cos(t)], -1)[..., 0, :]  # (samples, 2) in (R, A)
    ring_r = r + TUBE_MM * np.cos(phi) * radial[:, 0:1]
    ring_a = depth + TUBE_MM * np.cos(phi) * radial[:, 1:2]
    ring_s = s + TUBE_MM * np.sin(phi)
    return np.stack([ring_r.ravel(), ring_a.ravel(), ring_s.ravel()], -1)


CAGE_AXIS_RA = (-180.0, -200.0)  # the synthetic cage's vertical axis (R, A mm)


def rotated_about_vertical(points: np.ndarray, angle_deg: float) -> np.ndarray:
    """Turn RAS points about the cage's vertical axis; + turns the left side (R < axis) toward A,
    as ``simulation.rotate_about_vertical``."""
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    r, a = points[:, 0] - CAGE_AXIS_RA[0], points[:, 1] - CAGE_AXIS_RA[1]
    return np.stack([CAGE_AXIS_RA[0] + c * r + s * a, CAGE_AXIS_RA[1] - s * r + c * a, points[:, 2]], -1)


def synthetic_case(rotation_deg: float = 0.0):
    from scipy import ndimage

    masks, surfaces, lateral = {}, {}, {}
    for side in ("left", "right"):
        for number in RIBS:
            name = f"rib_{side}_{number}"
            surface = rotated_about_vertical(synthetic_rib_surface(side, number), rotation_deg)
            surfaces[name] = surface
            pixels = np.round(FRAME.ras_to_pa_pixel(surface)).astype(int)
            mask = np.zeros(FRAME.pa_shape, bool)
            mask[pixels[:, 0], pixels[:, 1]] = True
            masks[name] = ndimage.binary_fill_holes(ndimage.binary_closing(mask, iterations=2))
            lateral[name] = FRAME.ras_to_lateral_pixel(surface)
    points = {}
    for number in RIBS:
        both = np.concatenate([lateral[f"rib_left_{number}"], lateral[f"rib_right_{number}"]])
        rear, front = both[np.argmax(both[:, 1])], both[np.argmin(both[:, 1])]
        points[f"P{number}"] = (float(rear[0]), float(rear[1]))
        points[f"A{number}"] = (float(front[0]), float(front[1]))
    return masks, surfaces, points


@pytest.fixture(scope="module")
def case():
    masks, surfaces, points = synthetic_case()
    measurements = measure_ribs(masks, SPACING)
    borders = lateral_borders(points, FRAME.lateral_shape)
    return masks, surfaces, measurements, borders


@pytest.fixture(scope="module")
def cage(case):
    masks, _, measurements, borders = case
    return reconstruct_rib_cage(masks, measurements, borders, FRAME)


def _mean_distance(mesh, surface) -> float:
    from XrayRibLungReconLib.scores import mesh_surface_points, surface_distance_scores

    return surface_distance_scores(mesh_surface_points(mesh, 1.0), surface)["mean_surface_distance_mm"]


def test_every_rib_is_reconstructed_near_its_tube(case, cage):
    _, surfaces, _, _ = case
    assert not cage.skipped
    assert set(cage.meshes) == set(surfaces)
    distances = {name: _mean_distance(cage.meshes[name], surfaces[name]) for name in surfaces}
    assert np.mean(list(distances.values())) < 2.5, distances
    assert max(distances.values()) < 4.0, distances


def test_plain_method_variants_also_fit(case):
    masks, surfaces, measurements, borders = case
    for options in (RibCageOptions(sections="circular", depth_reference="border_at_height"),
                    RibCageOptions(depth="lateral_slope"), RibCageOptions(lateral_arc="column", rotation="none")):
        result = reconstruct_rib_cage(masks, measurements, borders, FRAME, options)
        mean = np.mean([_mean_distance(result.meshes[n], surfaces[n]) for n in surfaces])
        assert mean < 4.0, (options, mean)


def test_meshes_are_closed_manifold_and_outward(cage):
    from vtkmodules.vtkFiltersCore import vtkFeatureEdges

    from XrayRibLungReconLib.scores import signed_volume, triangle_arrays

    for name, mesh in cage.meshes.items():
        edges = vtkFeatureEdges()
        edges.SetInputData(mesh)
        edges.BoundaryEdgesOn()
        edges.NonManifoldEdgesOn()
        edges.FeatureEdgesOff()
        edges.ManifoldEdgesOff()
        edges.Update()
        assert edges.GetOutput().GetNumberOfCells() == 0, name
        points, triangles = triangle_arrays(mesh)
        assert np.all(np.isfinite(points)), name
        assert signed_volume(points, triangles) > 0, name
        directed = {(int(a), int(b)) for tri in triangles for a, b in zip(tri, np.roll(tri, -1))}
        assert len(directed) == 3 * len(triangles), f"{name}: inconsistent orientation"


def test_interior_points_face_the_cage_centre(cage):
    """The interior cluster (v = pi) lies on the inner side of each rib: nearer the template's centre."""
    for name, template in cage.templates.items():
        interior = cage.interior_points[name]
        assert interior.shape == (len(template.t), 3)
        middle = template.centres[:, :2].mean(0)
        inner = np.linalg.norm(interior[:, :2] - middle, axis=1)
        outer = np.linalg.norm(template.centres[:, :2] - middle, axis=1)
        assert np.median(inner - outer) < 0, name
    assert cage.all_interior_points().shape == (sum(len(t.t) for t in cage.templates.values()), 3)


def test_diagnostics_and_merged_labels(cage, tmp_path):
    for info in cage.diagnostics.values():
        assert info["rings"] >= 3 and info["rings_dropped"] >= 1  # the tubes end at 0.8 pi
        assert info["misfit_px"] < 1.0
        assert info["steps"] == list(STEP_NAMES)
    merged = cage.merged()
    from vtkmodules.util.numpy_support import vtk_to_numpy

    labels = set(vtk_to_numpy(merged.GetCellData().GetArray("rib")).tolist())
    assert labels == {rib_label(s, n) for s in ("left", "right") for n in RIBS}
    path = tmp_path / "ribs.vtp"
    write_ribs_vtp(path, cage)
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

    reader = vtkXMLPolyDataReader()
    reader.SetFileName(str(path))
    reader.Update()
    assert reader.GetOutput().GetNumberOfCells() == merged.GetNumberOfCells()


def test_pa_projection_matches_the_masks_after_step_4(case, cage):
    from XrayRibLungReconLib.rib_cage import pa_dice

    masks, _, measurements, borders = case
    before = reconstruct_rib_cage(masks, measurements, borders, FRAME, RibCageOptions(steps=2))
    for name, template in cage.templates.items():
        assert pa_dice(template, masks[name], FRAME) > 0.8, name
        assert pa_dice(before.templates[name], masks[name], FRAME) < pa_dice(template, masks[name], FRAME), name


def test_each_step_can_be_shown_on_its_own(case):
    masks, _, measurements, borders = case
    previous = None
    for steps in range(len(STEP_NAMES) + 1):
        result = reconstruct_rib_cage(masks, measurements, borders, FRAME, RibCageOptions(steps=steps))
        template = result.templates["rib_left_5"]
        assert list(template.steps_done) == list(STEP_NAMES[:steps])
        vertices = template.vertices()
        assert np.all(np.isfinite(vertices))
        if previous is not None and steps != 1:  # step 1 only drops rings
            assert previous.shape != vertices.shape or not np.allclose(previous, vertices)
        previous = vertices


def test_template_is_the_half_torus_of_the_measurements(case):
    masks, _, measurements, _ = case
    rbar = measurements.rbar_px
    for name in ("rib_left_4", "rib_right_4"):
        m = measurements.ribs[name]
        template = make_template(name, m, rbar, FRAME)
        assert len(template.t) == int(np.ceil(rbar)) + 1  # u steps of pi / rbar
        u = template.u
        assert (u.min(), u.max()) == ((0.0, np.pi) if name.startswith("rib_left") else (np.pi, 2 * np.pi))
        distance = np.linalg.norm(template.centres[:, :2] - template.centres[0, :2] - template.radial[0, :2]
                                  / np.linalg.norm(template.radial[0]) * -template.rib_radius_mm, axis=1)
        assert np.allclose(distance, template.rib_radius_mm)
        assert np.allclose(np.linalg.norm(template.radial, axis=1), m.bone_radius_px * SPACING)
        outline = analyse_rib_mask(masks[name], m, name)
        assert outline.centreline.shape[1] == 2 and 0 < outline.outer_index < len(outline.centreline) - 1


def test_bad_inputs_name_the_problem(case):
    masks, _, measurements, borders = case
    with pytest.raises(MaskError, match="rib_left_1: mask is 10 x 10 px"):
        reconstruct_rib_cage({**masks, "rib_left_1": np.zeros((10, 10), bool)}, measurements, borders, FRAME)
    with pytest.raises(MaskError, match="no rib masks"):
        reconstruct_rib_cage({}, measurements, borders, FRAME)
    with pytest.raises(GeometryError, match="'front'"):
        reconstruct_rib_cage(masks, measurements, {"rear": borders["rear"]}, FRAME)
    with pytest.raises(GeometryError, match="spacing|mm"):
        reconstruct_rib_cage(masks, measurements, borders, ImageFrame(1.0, FRAME.pa_shape, FRAME.lateral_shape))
    for bad in (dict(vertices_per_ring=7), dict(steps=6), dict(sections="square"), dict(depth="x"),
                dict(rings_per_rbar=float("nan")), dict(depth_reference="y"), dict(rotation="sideways"),
                dict(rotation=45.0), dict(rotation=float("nan")), dict(lateral_arc="zigzag"),
                dict(spine_ends="yes"), dict(spine_offset_mm=-1.0), dict(spine_offset_mm=float("nan")),
                dict(spine_offset_mm=100.0)):
        with pytest.raises(GeometryError):
            RibCageOptions(**bad)


def test_unusable_rib_is_skipped_not_a_spike(case):
    masks, _, measurements, borders = case
    broken = dict(masks)
    speck = np.zeros(FRAME.pa_shape, bool)
    speck[5:8, 5:8] = True
    broken["rib_left_8"] = speck  # too small to measure
    split = masks["rib_right_3"].copy()
    cols = np.nonzero(split.any(0))[0]
    split[:, cols.min() + 10: cols.min() + 14] = False  # the lateral arc cut off from the posterior part
    broken["rib_right_3"] = split
    result = reconstruct_rib_cage(broken, measure_ribs(broken, SPACING), borders, FRAME)
    assert "rib_left_8" in result.skipped and "rib_left_8" not in result.meshes
    # the part connected to the lateral arc is modelled; the rest is reported, not bridged by a spike
    assert result.diagnostics["rib_right_3"]["unreached_mask_fraction"] > 0.05
    assert any("rib_right_3" in warning for warning in result.warnings)
    for mesh in result.meshes.values():
        from XrayRibLungReconLib.scores import triangle_arrays

        assert np.all(np.isfinite(triangle_arrays(mesh)[0]))


def test_tube_mesh_of_a_straight_tube_is_closed():
    rings = np.stack([np.stack([np.full(8, z), np.cos(np.linspace(0, 2 * np.pi, 8, endpoint=False)),
                                np.sin(np.linspace(0, 2 * np.pi, 8, endpoint=False))], -1) for z in range(4)])
    mesh = tube_mesh(rings)
    assert mesh.GetNumberOfPoints() == 4 * 8 + 2
    assert mesh.GetNumberOfCells() == 2 * 3 * 8 + 2 * 8
    assert isinstance(RibCage({}, {}, {}, {}).all_interior_points(), np.ndarray)


@pytest.fixture(scope="module")
def rotated_case():
    masks, surfaces, points = synthetic_case(rotation_deg=8.0)
    return masks, surfaces, measure_ribs(masks, SPACING), lateral_borders(points, FRAME.lateral_shape)


def _outlines(masks, measurements):
    return {name: analyse_rib_mask(masks[name], measurements.ribs[name], name) for name in measurements.ribs}


def test_rotation_is_estimated_from_the_pa_masks(case, rotated_case):
    masks, _, measurements, borders = case
    still = estimate_rotation(_outlines(masks, measurements), borders, FRAME)
    assert abs(still.angle_deg) < 1.5, still
    masks, _, measurements, borders = rotated_case
    turned = estimate_rotation(_outlines(masks, measurements), borders, FRAME)
    assert 6.0 < turned.angle_deg < 10.0, turned  # truth: +8 deg (left side turned forward)
    assert len(turned.per_rib) >= 4
    # only one side segmented: no rib pair, so no estimate, and the reason is given
    left_only = {n: o for n, o in _outlines(masks, measurements).items() if "left" in n}
    none = estimate_rotation(left_only, borders, FRAME)
    assert none.angle_deg == 0.0 and not none.per_rib and "no rib pair" in none.source


def test_rotation_from_the_lateral_arcs_survives_missing_anterior_parts(rotated_case):
    masks, _, measurements, borders = rotated_case
    outlines = _outlines(masks, measurements)
    for reference in ROTATION_REFERENCES:  # whole masks: both references see the +8 deg
        assert 6.0 < estimate_rotation(outlines, borders, FRAME, reference).angle_deg < 10.0, reference
    cut = {}  # each rib stopped below its lateral-most pixel, as a segmentation that loses the anterior part
    for name, outline in outlines.items():
        cut[name] = masks[name].copy()
        cut[name][outline.outermost_px[0] + 3:] = False
    cut_measurements = measure_ribs(cut, SPACING)
    cut_outlines = _outlines(cut, cut_measurements)
    assert 6.0 < estimate_rotation(cut_outlines, borders, FRAME).angle_deg < 10.0
    assert estimate_rotation(cut_outlines, borders, FRAME, "anterior_ends").angle_deg < 5.0  # the old one: half
    with pytest.raises(GeometryError, match="rotation reference"):
        estimate_rotation(outlines, borders, FRAME, "sternum")
    with pytest.raises(GeometryError, match="rotation_reference"):
        RibCageOptions(rotation_reference="sternum")


def test_rotated_chest_each_side_gets_its_own_depth(rotated_case):
    masks, surfaces, measurements, borders = rotated_case
    means = {}
    for rotation in ("none", "from_pa"):
        result = reconstruct_rib_cage(masks, measurements, borders, FRAME, RibCageOptions(rotation=rotation))
        assert not result.skipped
        means[rotation] = np.mean([_mean_distance(result.meshes[n], surfaces[n]) for n in surfaces])
    assert means["from_pa"] < means["none"] - 0.2, means
    assert result.rotation is not None and result.rotation.angle_deg > 0
    # the side turned forward (left) stops in front of the rear border point, the other side reaches it
    assert result.templates["rib_left_5"].info["rotation_rear_shift_mm"] > 1.0
    assert result.templates["rib_right_5"].info["rotation_rear_shift_mm"] == pytest.approx(0.0)


def test_posterior_to_spine_puts_the_head_in_front_of_the_angle(case):
    masks, _, measurements, _ = case
    name = "rib_left_5"
    template = make_template(name, measurements.ribs[name], measurements.rbar_px, FRAME)
    moved = posterior_to_spine(template, head_offset_mm=9.0, angle_mm=20.0)
    angle = np.arcsin(20.0 / template.rib_radius_mm)
    before, after = template.t < angle, template.t >= angle
    assert before.sum() >= 1 and after.sum() >= 2
    assert np.allclose(moved.centres[:, [0, 2]], template.centres[:, [0, 2]])  # PA column and height kept
    assert np.allclose(moved.centres[after], template.centres[after])  # the torus beyond the angle is kept
    rear_at_angle = np.interp(angle, template.t, template.vertices()[:, :, 1].min(axis=1))
    assert moved.centres[0, 1] - rear_at_angle == pytest.approx(9.0, abs=1e-6)
    assert np.all(np.diff(moved.centres[: before.sum() + 1, 1]) <= 1e-9)  # from the head back to the angle
    with pytest.raises(GeometryError):
        RibCageOptions(spine_ends=True, spine_offset_mm=-5.0)


def test_spine_ends_option_moves_the_head_forward_and_the_angle_onto_the_border(case):
    masks, surfaces, measurements, borders = case
    plain = reconstruct_rib_cage(masks, measurements, borders, FRAME, RibCageOptions(rotation="none"))
    spine = reconstruct_rib_cage(masks, measurements, borders, FRAME,
                                 RibCageOptions(rotation="none", spine_ends=True, spine_offset_mm=12.0))
    assert not spine.skipped
    for name in ("rib_left_3", "rib_right_6"):
        number = int(name.split("_")[-1])
        rear_a = FRAME.lateral_pixel_to_ras(*borders["rear"].points_px[f"P{number}"])[1]
        before, after = plain.templates[name], spine.templates[name]
        assert after.vertices()[:, :, 1].min() == pytest.approx(rear_a, abs=0.5)  # still on the rear border
        assert after.info["spine_head_offset_mm"] == pytest.approx(12.0, abs=0.5)
        assert after.centres[0, 1] - rear_a > before.centres[0, 1] - rear_a + 4.0  # the head came forward
        assert after.centres[0, 0] == pytest.approx(before.centres[0, 0])  # at the same PA column
    mean = np.mean([_mean_distance(spine.meshes[n], surfaces[n]) for n in surfaces])
    assert mean < 4.0, mean  # the synthetic ribs are rear-most at their heads, so this costs a little only


def test_border_depth_is_read_at_the_lateral_row_of_the_same_height():
    """The lateral image's top 20 mm above the PA's (offset +20 mm at 1 mm): PA row r lies at lateral row r + 20.
    (The offset was applied with the wrong sign, reading the border 40 rows off.)"""
    from XrayRibLungReconLib.lateral_borders import BorderCurve
    from XrayRibLungReconLib.rib_cage import border_a_mm

    rows = np.arange(50.0, 71.0)
    border = BorderCurve("rear", rows, 100.0 + rows, {})  # column = 100 + lateral row
    frame = ImageFrame(1.0, (120, 100), (140, 200), lateral_offset_mm=20.0)
    assert float(frame.lateral_rows_of_pa_rows(35.0)) == 55.0
    assert frame.lateral_pixel_to_ras(55.0, 0.0)[2] == pytest.approx(frame.pa_pixel_to_ras(35.0, 0.0)[2])
    assert border_a_mm(border, 35.0, frame, tolerance_px=0.0) == pytest.approx(-(155.0 + 0.5))
    assert np.isnan(border_a_mm(border, 55.0, frame, tolerance_px=0.0))  # lateral row 75: below the border


def test_a_rib_whose_own_depth_scale_is_implausible_takes_its_neighbours(case, monkeypatch):
    """A template that would need a depth scale outside ``DEPTH_SCALE_RANGE`` to meet the borders is not clamped
    (that kept the misfit) but takes the scale of the nearest rib that fits, as a rib short of the front border."""
    from XrayRibLungReconLib import rib_cage

    masks, _, measurements, borders = case
    own = reconstruct_rib_cage(masks, measurements, borders, FRAME)
    scales = {name: info["depth_scale"] for name, info in own.diagnostics.items()}
    middle = float(np.median(list(scales.values())))
    monkeypatch.setattr(rib_cage, "DEPTH_SCALE_RANGE", (middle - 0.02, middle + 0.02))
    narrow = reconstruct_rib_cage(masks, measurements, borders, FRAME)
    refused = [name for name, scale in scales.items() if abs(scale - middle) > 0.02]
    assert refused and set(narrow.meshes) == set(own.meshes)
    for name in refused:
        info = narrow.diagnostics[name]
        assert "depth_scale_from" in info and abs(info["depth_scale"] - middle) <= 0.02 + 1e-9
