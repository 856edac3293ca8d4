"""Tests of the 3D lungs (lungs3d): extrusion, hull, Booleans, refinement, the whole stage, bad input."""

import numpy as np
import pytest
from vtkmodules.util.numpy_support import vtk_to_numpy

from XrayRibLungReconLib import lungs3d
from XrayRibLungReconLib.errors import GeometryError, MaskError
from XrayRibLungReconLib.geometry import ImageFrame

S = 2.0  # mm per pixel of the synthetic frame
FRAME = ImageFrame(S, (100, 120), (100, 100))


def box_points(lo, hi, per_axis=4):
    """Points (RAS mm) on the surface grid of an axis-aligned box."""
    axes = [np.linspace(a, b, per_axis) for a, b in zip(lo, hi)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    on_face = np.any(np.isclose(grid, lo) | np.isclose(grid, hi), axis=1)
    return grid[on_face]


def box_mesh(lo, hi):
    return lungs3d.cage_hull(box_points(lo, hi, 2))


def disk_mask(shape, centre, radius):
    rows, cols = np.mgrid[: shape[0], : shape[1]]
    return (rows - centre[0]) ** 2 + (cols - centre[1]) ** 2 <= radius**2


def lateral_box(rows, cols):
    """A lateral lung field: the box of lateral image ``rows`` x ``cols`` (px, half-open ranges)."""
    lateral = np.zeros(FRAME.lateral_shape, bool)
    lateral[rows[0]:rows[1], cols[0]:cols[1]] = True
    return lateral


def two_lung_mask():
    """PA mask: the patient's right lung on the image's left half, the left lung on the right half."""
    return disk_mask(FRAME.pa_shape, (50, 35), 15) | disk_mask(FRAME.pa_shape, (50, 85), 15)


NO_PRIORS = dict(heart_depth_fraction=0.0, posterior_medial_mm=0.0, posterior_down_fraction=0.0,
                 recess_medial_mm=0.0)  # plain support


def cage_points():
    """A box-shaped rib cage (RAS mm) around both disks: R -230..-10, A -180..-20, S -170..-30."""
    return box_points((-230.0, -180.0, -170.0), (-10.0, -20.0, -30.0), 5)


# --- pieces ------------------------------------------------------------------------------

def test_extrusion_is_a_closed_prism_of_the_field_area_times_depth():
    contour = lungs3d.field_contour_px(disk_mask(FRAME.pa_shape, (50, 35), 15), 1.0)
    prism = lungs3d.extrude_contour(contour, FRAME, (-150.0, -50.0))
    assert lungs3d.is_watertight(prism)
    area_mm2 = np.pi * (15 * S) ** 2
    assert lungs3d.mesh_volume_ml(prism) == pytest.approx(area_mm2 * 100.0 / 1000.0, rel=0.03)


def test_hull_is_closed_and_holds_the_box_volume():
    hull = lungs3d.cage_hull(cage_points())  # many coplanar points: Delaunay slivers
    assert lungs3d.is_consistently_oriented(hull)
    assert lungs3d.mesh_volume_ml(hull) == pytest.approx(220 * 160 * 140 / 1000.0, rel=1e-3)


@pytest.mark.parametrize("engine", ["manifold", "vtk"])
def test_boolean_intersection_of_two_boxes(engine):
    if engine == "manifold" and lungs3d.manifold3d is None:
        pytest.skip("manifold3d not installed")
    a = box_mesh((0.0, 0.0, 0.0), (10.0, 10.0, 10.0))
    b = box_mesh((5.0, 2.0, -3.0), (20.0, 8.0, 7.0))
    result = lungs3d.boolean_intersection(a, b, engine)
    assert lungs3d.is_watertight(result)
    assert lungs3d.mesh_volume_ml(result) == pytest.approx(5 * 6 * 7 / 1000.0, rel=1e-3)


@pytest.mark.parametrize("engine", ["manifold", "vtk"])
def test_failed_boolean_raises(engine):
    if engine == "manifold" and lungs3d.manifold3d is None:
        pytest.skip("manifold3d not installed")
    a = box_mesh((0.0, 0.0, 0.0), (10.0, 10.0, 10.0))
    b = box_mesh((50.0, 50.0, 50.0), (60.0, 60.0, 60.0))
    with pytest.raises(GeometryError, match="empty"):
        lungs3d.boolean_intersection(a, b, engine)


def test_boolean_refuses_open_input_and_unknown_engine():
    closed = box_mesh((0.0, 0.0, 0.0), (10.0, 10.0, 10.0))
    points, triangles = lungs3d.arrays_from_polydata(closed)
    open_mesh = lungs3d.polydata_from_arrays(points, triangles[:-1])
    if lungs3d.manifold3d is not None:
        with pytest.raises(GeometryError, match="not a closed manifold"):
            lungs3d.boolean_intersection(open_mesh, closed, "manifold")
    with pytest.raises(GeometryError, match="engine"):
        lungs3d.boolean_intersection(closed, closed, "cgal")


def test_refiner_smooths_a_closed_mesh_and_checks_its_input():
    box = box_mesh((0.0, 0.0, 0.0), (40.0, 30.0, 20.0))
    refiner = lungs3d.LungRefiner(box, subdivisions=1)
    coarse, fine = refiner.refine(0.9), refiner.refine(0.0)
    for mesh in (coarse, fine):
        assert lungs3d.is_watertight(mesh)
    assert coarse.GetNumberOfPolys() < fine.GetNumberOfPolys()
    # Loop subdivision shrinks the box's corners but keeps its bulk
    assert 0.6 * 24.0 < lungs3d.mesh_volume_ml(fine) < 24.0
    with pytest.raises(GeometryError, match="reduction"):
        refiner.refine(1.0)
    with pytest.raises(GeometryError, match="subdivisions"):
        lungs3d.LungRefiner(box, subdivisions=-1)
    points, triangles = lungs3d.arrays_from_polydata(box)
    with pytest.raises(GeometryError, match="not closed"):
        lungs3d.LungRefiner(lungs3d.polydata_from_arrays(points, triangles[:-2]))


def test_split_puts_the_patients_left_lung_on_the_images_right():
    fields = lungs3d.split_lung_mask(two_lung_mask(), FRAME)
    assert np.nonzero(fields["left"])[1].min() > 60
    assert np.nonzero(fields["right"])[1].max() < 60
    one_region = np.zeros(FRAME.pa_shape, bool)
    one_region[30:70, 20:100] = True
    fields = lungs3d.split_lung_mask(one_region, FRAME)
    assert fields["left"].sum() == fields["right"].sum() == 40 * 40


# --- the stage ------------------------------------------------------------------------------

@pytest.mark.parametrize("method", ["plain", "support"])
def test_reconstruct_lungs_gives_two_closed_lungs_of_the_right_size(method, tmp_path):
    models = lungs3d.reconstruct_lungs(two_lung_mask(), cage_points(), FRAME,
                                       options=lungs3d.LungOptions(method=method, **NO_PRIORS))
    cylinder_ml = np.pi * (15 * S) ** 2 * 160.0 / 1000.0  # disk extruded over the cage depth (A -180..-20)
    for side in lungs3d.SIDES:
        assert lungs3d.is_watertight(models.meshes[side])
        assert models.volumes_ml[side] == pytest.approx(cylinder_ml, rel=0.12)
        assert lungs3d.mesh_volume_ml(models.stages["intersection"][side]) == pytest.approx(cylinder_ml, rel=0.03)
    # the patient's left lung has the smaller R (more negative: toward the patient's left)
    centre = {side: vtk_to_numpy(models.meshes[side].GetPoints().GetData()).mean(axis=0) for side in lungs3d.SIDES}
    assert centre["left"][0] < centre["right"][0]
    assert {"extrusion", "hull", "intersection", "refined"} <= set(models.stages)
    merged = models.merged()
    labels = vtk_to_numpy(merged.GetCellData().GetArray("lung"))
    assert set(np.unique(labels)) == {1, 2}
    path = tmp_path / "lungs.vtp"
    lungs3d.write_lungs_vtp(path, models)
    assert path.stat().st_size > 1000


def notched_field():
    """PA field of the patient's left lung (image's right half) with a cardiac notch on its medial side."""
    field = np.zeros(FRAME.pa_shape, bool)
    field[20:70, 65:100] = True
    field[40:65, 65:80] = False  # the notch: the heart's border is further lateral low down
    return field


def test_medial_as_drawn_keeps_the_notch_and_the_lateral_hull():
    field = notched_field()
    field[30:40, 100:103] = True  # a lateral bump: the hull fills below it on the lateral side
    hull = lungs3d.convex_hull_image(field)
    kept = lungs3d.medial_as_drawn(field, hull, "left")
    assert not kept[52, 70]  # the notch stays open
    assert kept[45, 101]  # lateral fill kept
    assert hull[52, 70]
    mirrored = lungs3d.medial_as_drawn(field[:, ::-1], hull[:, ::-1], "right")
    assert np.array_equal(mirrored, kept[:, ::-1])


def test_continue_down_stops_at_the_bottom_row():
    region = disk_mask(FRAME.pa_shape, (50, 35), 10)
    down = lungs3d.continue_down(region, bottom_row=70)
    assert down[70, 35] and not down[71, 35]
    assert lungs3d.continue_down(region)[99, 35]


def test_anterior_part_is_the_front_fraction_of_each_line():
    cage = np.zeros((2, 2, 10), bool)
    cage[:, :, 2:8] = True  # 6 voxels deep
    front = lungs3d.anterior_part(cage, 0.5)
    assert front[0, 0].tolist() == [False, False, True, True, True, False, False, False, False, False]


def _mask_of(models, side):
    grid = lungs3d.work_grid(FRAME, 2.0)
    return lungs3d.voxelize_mesh(models.meshes[side], grid.shape, grid.voxel_mm)


def test_priors_carve_the_heart_in_front_and_reach_down_at_the_back():
    right = disk_mask(FRAME.pa_shape, (50, 35), 15)
    pa = right | notched_field()
    plain = lungs3d.reconstruct_lungs(pa, cage_points(), FRAME, options=lungs3d.LungOptions(**NO_PRIORS))
    priors = lungs3d.reconstruct_lungs(pa, cage_points(), FRAME)
    # grid index (i: S down, j: R down, k: A down) of 2 mm voxels = PA px here; cage k 10..90 (A -20..-180)
    p, q = _mask_of(plain, "left"), _mask_of(priors, "left")
    assert p[52, 72, 25] and not q[52, 72, 25]  # notch, front: the heart
    assert q[52, 72, 75]  # notch, back: lung behind the heart
    assert not p[74, 85, 75] and q[74, 85, 75]  # below the field (bottom row 69) at the back: the recess
    assert not q[74, 85, 25] and not q[81, 85, 75]  # not in front, not beyond 15 mm below the field
    lateral = lateral_box((10, 95), (5, 95))  # a lateral field reaching low: the deeper margin applies
    deep = _mask_of(lungs3d.reconstruct_lungs(pa, cage_points(), FRAME, lateral_lung_mask=lateral), "left")
    assert deep[78, 85, 75] and not deep[86, 85, 75]  # 18 mm below the field yes, 34 mm no (25 mm margin)
    p, q = _mask_of(plain, "right"), _mask_of(priors, "right")
    assert not p[50, 53, 75] and q[50, 53, 75]  # medial band at the back (field edge at column 50)
    assert not q[50, 53, 25]  # not in front


def test_lateral_field_carves_the_support():
    lateral = lateral_box((35, 65), (20, 60))  # A -120..-40 mm: half the cage depth
    full = lungs3d.reconstruct_lungs(two_lung_mask(), cage_points(), FRAME)
    carved = lungs3d.reconstruct_lungs(two_lung_mask(), cage_points(), FRAME, lateral_lung_mask=lateral)
    for side in lungs3d.SIDES:
        assert carved.volumes_ml[side] < 0.7 * full.volumes_ml[side]


def test_depth_fraction_runs_from_front_to_back_of_each_line():
    cage = np.zeros((1, 1, 10), bool)
    cage[:, :, 2:8] = True  # 6 voxels deep
    depth = lungs3d.depth_fraction(cage)[0, 0]
    assert depth[2] == pytest.approx(0.5 / 6) and depth[7] == pytest.approx(5.5 / 6)
    assert np.all(np.diff(depth[2:8]) > 0)


def test_medial_distance_is_measured_toward_the_midline_of_each_side():
    region = np.zeros((2, 12), bool)
    region[0, 5:9] = True  # row 1 has no region
    left = lungs3d.medial_distance_mm(region, "left", 2.0)  # the left lung's medial side is smaller j
    assert left[0, 3] == pytest.approx(4.0) and left[0, 6] == 0.0 and np.isinf(left[0, 10])
    right = lungs3d.medial_distance_mm(region, "right", 2.0)
    assert right[0, 10] == pytest.approx(4.0) and np.isinf(right[0, 3])
    assert np.isinf(left[1]).all() and np.isinf(right[1]).all()


def test_anterior_wedge_widens_the_field_medially_in_front_only():
    grid = lungs3d.work_grid(FRAME, 2.0)  # voxels = PA px; cage k 10..89 (A -20..-180)
    cage = lungs3d.hull_mask(lungs3d.cage_hull(cage_points()), grid)
    right = disk_mask(FRAME.pa_shape, (50, 35), 15)  # medial edge (larger j) at column 50 in row 50
    wedge = lungs3d.anterior_medial_wedge(right, "right", FRAME, grid, cage, 25.0, 0.35)
    assert wedge[50, 60, 11]  # 20 mm medial at the front
    assert not wedge[50, 63, 11]  # 26 mm: beyond the reach
    assert not wedge[50, 55, 40]  # deeper than 35 % of the cage
    assert wedge[50, 35, 11]  # the field itself
    assert not wedge[50, 15, 11] and not wedge[20, 45, 11]  # lateral of the field / rows without the field


def test_recess_widens_the_field_medially_at_mid_depth_only():
    grid = lungs3d.work_grid(FRAME, 2.0)  # voxels = PA px; cage k 10..89 (A -20..-180)
    cage = lungs3d.hull_mask(lungs3d.cage_hull(cage_points()), grid)
    right = disk_mask(FRAME.pa_shape, (50, 35), 15)  # medial edge (larger j) at column 50 in row 50
    recess = lungs3d.medial_recess(right, "right", FRAME, grid, cage, 40.0, (0.35, 0.85))
    middle = 10 + int(0.6 * 80)  # depth fraction 0.6: the full reach
    assert recess[50, 68, middle] and not recess[50, 72, middle]  # 36 mm medial yes, 44 mm no
    assert not recess[50, 60, 12] and not recess[50, 60, 88]  # in front of / behind the depth window
    assert recess[50, 35, middle] and not recess[50, 15, middle]  # the field itself; not lateral of it
    with pytest.raises(GeometryError, match="recess_depth"):
        lungs3d.LungOptions(recess_depth=(0.8, 0.3))
    with pytest.raises(GeometryError, match="recess_medial_mm"):
        lungs3d.LungOptions(recess_medial_mm=-1.0)
    with pytest.raises(GeometryError, match="recess_sides"):
        lungs3d.LungOptions(recess_sides=("middle",))


def test_medial_shift_follows_the_patients_rotation():
    cage = np.zeros((1, 1, 20), bool)
    cage[:, :, 5:15] = True  # mid-depth at k = 9.5 (voxel centres), 2 mm voxels
    assert lungs3d.medial_shift_mm(cage, "right", 0.0, 2.0) == 0.0
    right = lungs3d.medial_shift_mm(cage, "right", -10.0, 2.0)[0, 0]  # the right side turned forward
    left = lungs3d.medial_shift_mm(cage, "left", -10.0, 2.0)[0, 0]
    front_mm = (9.5 - 5) * 2.0
    assert right[5] == pytest.approx(front_mm * np.sin(np.radians(10.0)), rel=1e-5)  # front: toward the left
    assert right[14] < 0 and left[5] == pytest.approx(-right[5]) and abs(right[9] + right[10]) < 1e-6
    assert lungs3d.medial_shift_mm(cage, "right", 10.0, 2.0)[0, 0, 5] == pytest.approx(-right[5])


def test_anterior_wedge_reaches_further_medially_on_the_side_turned_forward():
    lateral = lateral_box((10, 90), (5, 95))

    def right_lung(angle):
        options = lungs3d.LungOptions(prior_rotation=angle, recess_medial_mm=0.0)
        return _mask_of(lungs3d.reconstruct_lungs(two_lung_mask(), cage_points(), FRAME, lateral_lung_mask=lateral,
                                                  options=options), "right")

    straight, turned = right_lung(0.0), right_lung(-10.0)  # -10 deg: the right side forward, its front medial
    assert turned[50, 61, 12] and not straight[50, 61, 12]  # 22 mm medial of the field at the front
    assert turned.sum() > straight.sum()
    assert lungs3d.LungOptions().prior_rotation == "from_cage"


def test_paravertebral_band_follows_the_rotation_on_both_sides():
    def left_lung(angle):
        options = lungs3d.LungOptions(prior_rotation=angle)
        return _mask_of(lungs3d.reconstruct_lungs(two_lung_mask(), cage_points(), FRAME, options=options), "left")

    straight, turned, other_way = left_lung(0.0), left_lung(-10.0), left_lung(10.0)
    # the left field's medial edge is column 70 in row 50; at -10 deg the back of the chest (k 85, 70 mm behind
    # the cage's middle) moves about 12 mm toward the patient's right, medially for the left lung
    assert turned[50, 66, 85] and not straight[50, 66, 85] and not other_way[50, 66, 85]
    assert not turned[50, 66, 20]  # not in front


def test_posterior_recess_reaches_below_the_lateral_fields_bottom():
    lateral = lateral_box((10, 60), (5, 95))  # the lateral field ends above the PA fields' bottom (row 65)
    on = lungs3d.reconstruct_lungs(two_lung_mask(), cage_points(), FRAME, lateral_lung_mask=lateral)
    off = lungs3d.reconstruct_lungs(two_lung_mask(), cage_points(), FRAME, lateral_lung_mask=lateral,
                                    options=lungs3d.LungOptions(recess_below_dome=False))
    q, p = _mask_of(on, "left"), _mask_of(off, "left")
    # column 75: the disk ends at row 61 there, its lowest row is 65; the lateral field ends at row 59
    assert q[63, 75, 80] and not p[63, 75, 80]  # below the lateral field and the column, at the back
    assert not q[63, 75, 20]  # not in front
    assert not q[68, 75, 80]  # not below the lung's own PA field


def test_pa_field_rays_reach_below_the_lateral_fields_dome():
    lateral = lateral_box((10, 70), (10, 90))
    lateral[40:70, 30:70] = False  # the dome's top seen from the side, at mid depth
    off = lungs3d.LungOptions(pa_rays_below_dome=False, anterior_medial_mm=0.0)
    on = lungs3d.LungOptions(anterior_medial_mm=0.0)
    below = lungs3d.reconstruct_lungs(two_lung_mask(), cage_points(), FRAME, options=on, lateral_lung_mask=lateral)
    cut = lungs3d.reconstruct_lungs(two_lung_mask(), cage_points(), FRAME, options=off, lateral_lung_mask=lateral)
    q, p = _mask_of(below, "right"), _mask_of(cut, "right")
    assert q[55, 35, 50] and not p[55, 35, 50]  # in the PA field (rows 35..65), under the lateral dome
    assert not q[75, 35, 50]  # not below the PA field
    assert below.volumes_ml["right"] > 1.1 * cut.volumes_ml["right"]


def test_anterior_wedge_needs_the_lateral_field():
    lateral = lateral_box((10, 90), (5, 95))
    wedge = lungs3d.reconstruct_lungs(two_lung_mask(), cage_points(), FRAME, lateral_lung_mask=lateral)
    none = lungs3d.reconstruct_lungs(two_lung_mask(), cage_points(), FRAME, lateral_lung_mask=lateral,
                                     options=lungs3d.LungOptions(anterior_medial_mm=0.0))
    assert _mask_of(wedge, "right")[50, 57, 12] and not _mask_of(none, "right")[50, 57, 12]
    without_lateral = lungs3d.reconstruct_lungs(two_lung_mask(), cage_points(), FRAME)
    assert not _mask_of(without_lateral, "right")[50, 57, 12]


def test_surface_level_below_a_half_moves_the_surface_outward():
    lateral = lateral_box((10, 90), (5, 95))
    default = lungs3d.reconstruct_lungs(two_lung_mask(), cage_points(), FRAME, lateral_lung_mask=lateral)
    boundary = lungs3d.reconstruct_lungs(two_lung_mask(), cage_points(), FRAME, lateral_lung_mask=lateral,
                                         options=lungs3d.LungOptions(surface_level=0.5))
    for side in lungs3d.SIDES:  # with a lateral field the default level is LEVEL_WITH_LATERAL (< 0.5)
        assert default.volumes_ml[side] > 1.01 * boundary.volumes_ml[side]


@pytest.mark.parametrize("mask, points, match", [
    (np.zeros(FRAME.pa_shape, bool), cage_points(), "empty"),
    (np.ones((10, 10), bool), cage_points(), "shape"),
    (disk_mask(FRAME.pa_shape, (50, 35), 15), cage_points(), "no left lung"),
    (two_lung_mask(), np.zeros((10, 2)), r"\(N, 3\)"),
    (two_lung_mask(), np.zeros((3, 3)), "do not span"),
    (two_lung_mask(), np.full((10, 3), np.nan), "NaN"),
])
def test_bad_input_is_named(mask, points, match):
    with pytest.raises((MaskError, GeometryError), match=match):
        lungs3d.reconstruct_lungs(mask, points, FRAME)


def test_bad_options_and_lateral_mask_are_named():
    with pytest.raises(GeometryError, match="method"):
        lungs3d.LungOptions(method="magic")
    with pytest.raises(GeometryError, match="reduction"):
        lungs3d.LungOptions(reduction=1.5)
    with pytest.raises(GeometryError, match="heart_depth_fraction"):
        lungs3d.LungOptions(heart_depth_fraction=2.0)
    with pytest.raises(GeometryError, match="heart_sides"):
        lungs3d.LungOptions(heart_sides=("middle",))
    with pytest.raises(GeometryError, match="bottom_margin_mm"):
        lungs3d.LungOptions(bottom_margin_mm=-1.0)
    with pytest.raises(GeometryError, match="bottom_margin_lateral_mm"):
        lungs3d.LungOptions(bottom_margin_lateral_mm=-1.0)
    with pytest.raises(GeometryError, match="surface_level"):
        lungs3d.LungOptions(surface_level=1.0)
    with pytest.raises(GeometryError, match="anterior_medial_mm"):
        lungs3d.LungOptions(anterior_medial_mm=-5.0)
    with pytest.raises(GeometryError, match="anterior_medial_fraction"):
        lungs3d.LungOptions(anterior_medial_fraction=1.5)
    with pytest.raises(MaskError, match="lateral lung mask"):
        lungs3d.reconstruct_lungs(two_lung_mask(), cage_points(), FRAME, lateral_lung_mask=np.ones((5, 5), bool))


def test_cage_away_from_the_fields_is_reported():
    far_cage = box_points((-230.0, -180.0, -400.0), (-10.0, -20.0, -300.0), 4)  # below the image
    with pytest.raises(GeometryError):
        lungs3d.reconstruct_lungs(two_lung_mask(), far_cage, FRAME)


class _Border:
    """A stand-in lateral border curve at a fixed column (px)."""

    def __init__(self, col):
        self.col = col

    def col_at(self, row):
        return float(self.col) if 10 <= row <= 90 else float("nan")


def test_lateral_borders_widen_the_extrusion_depth():
    borders = {"front": _Border(2), "rear": _Border(98)}  # A -5 .. -197 mm, beyond the cage's -20 .. -180
    models = lungs3d.reconstruct_lungs(two_lung_mask(), cage_points(), FRAME, borders=borders,
                                       options=lungs3d.LungOptions(method="plain", depth_margin_mm=0.0))
    bounds = models.stages["extrusion"]["left"].GetBounds()
    assert bounds[2] == pytest.approx(-197.0) and bounds[3] == pytest.approx(-5.0)


# --- the patient's rotation (LungOptions.rotation) -------------------------------------------

def _rotation_lateral():
    lateral = lateral_box((20, 80), (20, 60))  # A -120..-40 mm; rows 35..65 also hold both PA fields
    return lateral


def test_lateral_fields_per_lung_cut_the_front_lung_from_behind_and_the_back_lung_in_front():
    # +10 deg turns the left side forward; the fields' centres are 100 mm apart (columns 85 and 35, 2 mm px):
    # the left lung lies 100 sin(10 deg) = 17.4 mm (9 px) in front of the right
    fields = lungs3d.split_lung_mask(two_lung_mask(), FRAME)
    parts = lungs3d.lateral_fields_per_lung(_rotation_lateral(), fields, FRAME, 10.0)
    left, right = parts["left"], parts["right"]
    assert left[50, 20:51].all() and not left[50, 51:].any()  # shares the front, stops 9 px short of the back
    assert right[50, 29:60].all() and not right[50, :29].any()  # shares the back, stops 9 px behind the front
    assert left[25, 20:60].all() and right[25, 20:60].all()  # rows above the other lung's field: not cut
    unturned = lungs3d.lateral_fields_per_lung(_rotation_lateral(), fields, FRAME, 0.0)
    assert all(np.array_equal(unturned[side], _rotation_lateral()) for side in lungs3d.SIDES)


def test_shift_depth_moves_toward_the_front():
    mask = np.zeros((1, 10), bool)
    mask[0, 5] = True
    assert lungs3d.shift_depth(mask, 4.0, 2.0)[0, 3]  # 2 px toward smaller columns (larger A)
    assert lungs3d.shift_depth(mask, -4.0, 2.0)[0, 7]


def test_rotation_option_takes_the_cage_estimate_or_an_angle():
    from XrayRibLungReconLib.rib_cage import PatientRotation

    def run(rotation_option, rotation=None):
        options = lungs3d.LungOptions(rotation=rotation_option, prior_rotation="none")
        return lungs3d.reconstruct_lungs(two_lung_mask(), cage_points(), FRAME, lateral_lung_mask=_rotation_lateral(),
                                         options=options, rotation=rotation)

    turned = PatientRotation(angle_deg=10.0)
    none = run("none", turned)
    from_cage = run("from_cage", turned)
    angle = run(10.0)
    assert lungs3d.LungOptions().rotation == "none"  # measured worse on the benchmark: off by default
    assert from_cage.volumes_ml["left"] == pytest.approx(angle.volumes_ml["left"])
    assert from_cage.volumes_ml["left"] < 0.9 * none.volumes_ml["left"]
    assert _mask_of(none, "left")[50, 85, 55] and not _mask_of(from_cage, "left")[50, 85, 55]  # the back cut
    assert _mask_of(from_cage, "right")[50, 35, 55]  # the right lung keeps the back
    assert run("from_cage", None).volumes_ml["left"] == pytest.approx(none.volumes_ml["left"])  # no estimate: 0


@pytest.mark.parametrize("value", ["guess", float("nan"), 90.0, True, None])
@pytest.mark.parametrize("name", ["rotation", "prior_rotation"])
def test_bad_rotation_option_is_named(name, value):
    with pytest.raises(GeometryError, match=name):
        lungs3d.LungOptions(**{name: value})


def test_rotation_without_an_angle_is_named():
    with pytest.raises(GeometryError, match="angle_deg"):
        lungs3d.reconstruct_lungs(two_lung_mask(), cage_points(), FRAME, rotation=object(),
                                  options=lungs3d.LungOptions(rotation="from_cage"))


# --- a rib cage that does not reach over the lung fields ----------------------------------

def slanted_slab(shape=(40, 10, 20), descent=12):
    """A work-grid cage of two 'ribs' descending ``descent`` rows from the back (k = 19) to the front (k = 0):
    rows 14..26 hold it, the back at the top, the front at the bottom."""
    cage = np.zeros(shape, bool)
    for top in (14, 16):
        for k in range(shape[2]):
            row = top + int(round(descent * (shape[2] - 1 - k) / (shape[2] - 1)))
            cage[row - 1:row + 2, :, k] = True
    return cage


def test_cage_over_fields_completes_a_slab_and_keeps_a_cage_reaching_over_the_fields():
    cage = slanted_slab()
    rows = np.zeros(cage.shape[0], bool)
    rows[5:35] = True  # the lung fields reach above and below the slab
    done = lungs3d.cage_over_fields(cage, rows, descent_rows=12)
    assert not cage[14, :, :5].any() and done[14, :, :5].all()  # the front at the slab's top
    assert not cage[28, :, -5:].any() and done[28, :, -5:].all()  # the back at its bottom
    assert done[5].any() and done[34].any()  # over every row of the fields
    within = np.zeros(cage.shape[0], bool)
    within[15:25] = True
    assert lungs3d.cage_over_fields(cage, within, descent_rows=12) is cage


def test_rib_descent_is_the_drop_from_the_back_to_the_front():
    a = np.linspace(-200.0, -20.0, 50)  # back to front
    points = np.stack([np.full_like(a, -100.0), a, -50.0 - 0.5 * (a + 200.0)], axis=1)  # 90 mm drop
    assert lungs3d.rib_descent_mm(points) == pytest.approx(73.0, abs=2.0)  # from fifth to fifth: 0.8 of it
    assert lungs3d.rib_descent_mm(points * [1, 1, -1]) == 0.0  # front higher than back: no descent


def test_lungs_reach_over_a_cage_of_the_middle_ribs_only():
    full = cage_points()
    middle = box_points((-230.0, -180.0, -170.0), (-10.0, -20.0, -30.0), 17)
    middle = middle[(middle[:, 2] > -110.0) & (middle[:, 2] < -90.0)]  # ribs found only at S -109..-91
    mask = two_lung_mask()  # rows 35..65: S -131..-71
    options = lungs3d.LungOptions(**NO_PRIORS)
    whole = lungs3d.reconstruct_lungs(mask, full, FRAME, options=options)
    part = lungs3d.reconstruct_lungs(mask, middle, FRAME, options=options)
    for side in lungs3d.SIDES:
        assert part.volumes_ml[side] == pytest.approx(whole.volumes_ml[side], rel=0.1)
    assert any("rib cage ends" in w for w in part.warnings) and not any("rib cage ends" in w for w in whole.warnings)


def test_each_side_reaches_over_its_field_when_only_the_other_side_has_ribs_there():
    """Ribs over the whole height on the right, only at S -109..-91 on the left: the hull of both spans every row, so
    the whole-cage completion sees nothing missing, but its left half is a thin sliver above and below the left
    ribs. The left half is completed from its own ribs (``sides_over_fields``), and the left side is warned about."""
    right = box_points((-60.0, -180.0, -170.0), (-10.0, -20.0, -30.0), 5)
    left = box_points((-230.0, -180.0, -104.0), (-150.0, -20.0, -96.0), 5)
    mask = two_lung_mask()
    options = lungs3d.LungOptions(**NO_PRIORS)
    whole = lungs3d.reconstruct_lungs(mask, cage_points(), FRAME, options=options)
    lopsided = lungs3d.reconstruct_lungs(mask, np.vstack([right, left]), FRAME, options=options)
    assert lopsided.volumes_ml["left"] > 0.93 * whole.volumes_ml["left"]  # 0.91 without the completion by side
    assert any("rib cage on the left ends" in w for w in lopsided.warnings)
    assert not any("rib cage on the right" in w for w in lopsided.warnings)
