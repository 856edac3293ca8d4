"""Rib segmentation from seeds and seed proposal, on small synthetic PA images (2 mm pixels)."""

import numpy as np
import pytest

from XrayRibLungReconLib.errors import GeometryError, InputImageError, MaskError
from XrayRibLungReconLib.rib_segmentation import (
    RibSegmentationOptions,
    check_seeds,
    estimate_midline,
    parse_seed_label,
    propose_rib_seeds,
    segment_ribs,
)
from XrayRibLungReconLib.scores import dice

SPACING = 2.0
SHAPE = (150, 170)  # 300 x 340 mm
# The phantoms' lung fields do not have a chest's proportions: tests of the tracking itself work on them as drawn
# (not mapped to the reference chest; test_a_small_chest_is_segmented_as_the_reference_one covers the mapping)
AS_DRAWN = RibSegmentationOptions(normalise_chest=False)
MIDLINE = 85.0
LEVEL = 12.5  # px between consecutive ribs (25 mm)


def lung_pair(half_height=55, half_width=30, offset=40, centre_row=75, shape=SHAPE, midline=MIDLINE):
    """Two elliptic lung fields (px) either side of ``midline``."""
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]].astype(float)
    lung = np.zeros(shape, bool)
    for sign in (1, -1):
        lung |= ((rows - centre_row) / half_height) ** 2 + ((cols - (midline + sign * offset)) / half_width) ** 2 <= 1
    return lung


def chest_image(lung, spine_col=MIDLINE, spine_half_px=8):
    """Lung 0.25, body 0.55, spine 0.8 (a column band of ``spine_half_px`` about ``spine_col``)."""
    image = np.where(lung, 0.25, 0.55)
    cols = np.arange(lung.shape[1])[None, :]
    image[np.broadcast_to(np.abs(cols - spine_col) < spine_half_px, lung.shape)] = 0.8
    return image


def disks_along(rows, cols, radius=2.5, shape=SHAPE):
    """Bool mask: disks of ``radius`` (px, one per point or one for all) centred on the points (rows, cols)."""
    grid_r, grid_c = np.mgrid[0:shape[0], 0:shape[1]].astype(float)
    mask = np.zeros(shape, bool)
    for rr, cc, radius_px in zip(rows, cols, np.broadcast_to(radius, np.shape(rows))):
        mask |= (grid_r - rr) ** 2 + (grid_c - cc) ** 2 <= radius_px ** 2
    return mask


def rib_arc(number, side):
    """Centreline of a synthetic rib: a C about its medial end, open toward the spine (px)."""
    sign = 1 if side == "left" else -1
    centre_row = 30 + number * LEVEL
    phi = np.deg2rad(np.linspace(-90, 35, 400))
    reach, drop = 48.0, 26.0
    return centre_row + drop * np.sin(phi), MIDLINE + sign * (15 + reach * np.cos(phi))


def synthetic_pa(noise=0.01, seed=0):
    lung = lung_pair()
    image = chest_image(lung)
    truth = {}
    for side in ("left", "right"):
        for number in (2, 3, 4, 5):
            mask = disks_along(*rib_arc(number, side))
            truth[f"rib_{side}_{number}"] = mask
            image = image + 0.25 * mask
    image = image + np.random.default_rng(seed).normal(0, noise, SHAPE)
    return image.astype(np.float32), truth, lung


def lateral_seeds(truth):
    """A click on each rib's lateral arc (its lateral-most centreline point)."""
    seeds = {}
    for name in truth:
        _, side, number = name.split("_")
        r, c = rib_arc(int(number), side)
        i = np.argmax(np.abs(c - MIDLINE))
        seeds[("L" if side == "left" else "R") + number] = (float(r[i]), float(c[i]))
    return seeds


@pytest.fixture(scope="module")
def phantom():
    return synthetic_pa()


def test_segments_each_seeded_rib(phantom):
    image, truth, lung = phantom
    masks = segment_ribs(image, SPACING, lateral_seeds(truth), lung_mask=lung)
    assert set(masks) == set(truth)
    for name, mask in masks.items():
        assert mask.shape == SHAPE and mask.dtype == bool
        assert dice(mask, truth[name]) > 0.6, name


def test_ribs_of_a_side_are_fitted_in_order(phantom):
    """Joint fit: consecutive ribs' posterior parts lie one rib level apart, none shares a band."""
    image, truth, lung = phantom
    masks = segment_ribs(image, SPACING, lateral_seeds(truth), lung_mask=lung)
    for side, sign in (("left", 1), ("right", -1)):
        col = int(MIDLINE + sign * 25)  # on the posterior parts, medial of the lateral arcs
        rows = [np.nonzero(masks[f"rib_{side}_{n}"][:, col])[0] for n in (2, 3, 4, 5)]
        tops = [r.min() for r in rows]  # the posterior part is each rib's upper-most band here
        assert np.all(np.abs(np.diff(tops) - LEVEL) <= 3), (side, tops)


def test_jittered_seeds_and_no_lung_mask(phantom):
    image, truth, _ = phantom
    rng = np.random.default_rng(1)
    seeds = {k: (r + rng.uniform(-1, 1), c + rng.uniform(-1, 1)) for k, (r, c) in lateral_seeds(truth).items()}
    masks = segment_ribs(image, SPACING, seeds)
    assert np.mean([dice(masks[n], truth[n]) for n in truth]) > 0.6


def test_single_seed(phantom):
    image, truth, lung = phantom
    masks = segment_ribs(image, SPACING, {"L4": lateral_seeds(truth)["L4"]}, lung_mask=lung)
    assert list(masks) == ["rib_left_4"]
    assert dice(masks["rib_left_4"], truth["rib_left_4"]) > 0.5


def test_midline(phantom):
    image, _, lung = phantom
    assert abs(estimate_midline(image, SPACING, lung) - MIDLINE) <= 2
    assert abs(estimate_midline(image, SPACING) - MIDLINE) <= 2


@pytest.mark.parametrize("seeds, words", [
    ({"L3": (500.0, 120.0)}, ["L3", "outside"]),
    ({"L3": (60.0, 30.0)}, ["L3", "wrong side"]),
    ({"R3": (60.0, 140.0)}, ["R3", "wrong side"]),
    ({"L3": (60.0, 130.0), "L03": (70.0, 130.0)}, ["L3", "L03", "two seeds"]),
    ({"X3": (60.0, 130.0)}, ["X3"]),
    ({"L13": (60.0, 130.0)}, ["L13"]),
    ({"L3": (float("nan"), 130.0)}, ["L3", "not finite"]),
    ({"L3": (60.0,)}, ["L3"]),
    ({}, ["no rib seeds"]),
])
def test_bad_seeds_name_the_seed(phantom, seeds, words):
    image, _, _ = phantom
    with pytest.raises(GeometryError) as info:
        segment_ribs(image, SPACING, seeds)
    for word in words:
        assert word in str(info.value)


def test_bad_images():
    with pytest.raises(InputImageError):
        segment_ribs(np.zeros((3, 4, 5)), 1.0, {"L3": (1, 1)})
    with pytest.raises(InputImageError):
        segment_ribs(np.ones((50, 50)), 1.0, {"L3": (10, 40)})
    with pytest.raises(MaskError):
        segment_ribs(np.random.rand(50, 50), 1.0, {"L3": (10, 40)}, lung_mask=np.ones((10, 10), bool))
    with pytest.raises(ValueError):
        segment_ribs(np.random.rand(50, 50), 0.0, {"L3": (10, 40)})


def test_labels():
    assert parse_seed_label("L3") == ("left", 3)
    assert parse_seed_label("R12") == ("right", 12)
    assert check_seeds({"R1": (5, 5)}, (10, 20), 10.0) == {("right", 1): (5.0, 5.0)}


def test_proposed_seeds_lie_in_ribs(phantom):
    image, truth, lung = phantom
    seeds = propose_rib_seeds(image, SPACING, lung)
    assert len(seeds) >= 4 and {label[0] for label in seeds} == {"L", "R"}
    inside = 0
    for label, (row, col) in seeds.items():
        side = "left" if label[0] == "L" else "right"
        assert (col > MIDLINE) == (side == "left")
        inside += any(mask[int(round(row)), int(round(col))] for name, mask in truth.items() if side in name)
    assert inside >= 0.75 * len(seeds)
    with pytest.raises(MaskError):
        propose_rib_seeds(image, SPACING, np.zeros(SHAPE, bool))


def test_the_path_turns_at_the_lateral_arc_instead_of_running_down_the_chest_wall(phantom):
    """A bright band continues from rib 3's lateral arc 90 mm down the chest wall (the lung's edge and
    the arcs of the ribs below look like this): the rib turns toward the front at its arc."""
    image, truth, lung = phantom
    seed = lateral_seeds(truth)["L3"]
    rows, cols = np.mgrid[0:SHAPE[0], 0:SHAPE[1]].astype(float)
    wall = (rows > seed[0]) & (rows < seed[0] + 45) & (np.abs(cols - seed[1]) <= 2.5)
    mask = segment_ribs(image + 0.25 * wall, SPACING, {"L3": seed}, lung_mask=lung, options=AS_DRAWN)["rib_left_3"]
    lowest = np.nonzero(mask[:, int(seed[1]) - 2:int(seed[1]) + 3].any(axis=1))[0].max()
    assert (lowest - seed[0]) * SPACING < 60  # without the arc rule: 75 mm down the wall
    assert dice(mask, truth["rib_left_3"]) > 0.6


def rib_with_flat_anterior(number, side):
    """A rib whose arc turns 30 deg below its medial end, then runs 60 mm medially 10 deg downward
    (an upper rib's anterior part in PA): (arc rows, cols), (anterior rows, cols) px."""
    sign = 1 if side == "left" else -1
    phi = np.deg2rad(np.linspace(-90, 30, 300))
    rows, cols = 30 + number * LEVEL + 26.0 * np.sin(phi), MIDLINE + sign * (15 + 48.0 * np.cos(phi))
    along = np.linspace(0, 30.0, 100)[1:]
    return (rows, cols), (rows[-1] + along * np.sin(np.deg2rad(10)), cols[-1] - sign * along * np.cos(np.deg2rad(10)))


def segmented_anterior_phantom(rib_centre_lines, front_brightness: float):
    """Ribs 2-5 on both sides, arcs 0.25 bright and anterior parts ``front_brightness``, segmented from a seed
    at each arc's lateral-most point: (masks, {name: the anterior part's pixels off the arc})."""
    lung = lung_pair(half_height=60, half_width=32)
    image = chest_image(lung)
    anterior, seeds = {}, {}
    for side in ("left", "right"):
        for number in (2, 3, 4, 5):
            (r, c), (ra, ca) = rib_centre_lines(number, side)
            arc, front = disks_along(r, c), disks_along(ra, ca)
            image = image + 0.25 * arc + front_brightness * (front & ~arc)
            anterior[f"rib_{side}_{number}"] = front & ~arc
            i = int(np.argmax(np.abs(c - MIDLINE)))
            seeds[("L" if side == "left" else "R") + str(number)] = (float(r[i]), float(c[i]))
    image = image + np.random.default_rng(0).normal(0, 0.01, SHAPE)
    return segment_ribs(image.astype(np.float32), SPACING, seeds, lung_mask=lung, options=AS_DRAWN), anterior


def test_the_anterior_part_is_followed_medially_from_the_arc():
    """The polar path about the medial end cannot follow a nearly horizontal anterior part leaving a
    low arc (its slope limit; without the branch the anterior recall of ribs 3-4 here is 0)."""
    masks, anterior = segmented_anterior_phantom(rib_with_flat_anterior, front_brightness=0.25)
    limit = RibSegmentationOptions().anterior_end_share * 63.0  # of the arcs' reach (px): the visible rib's end
    lateral = np.abs(np.arange(SHAPE[1]) - MIDLINE)[None, :] >= limit
    for side in ("left", "right"):
        for number in (3, 4):
            name = f"rib_{side}_{number}"
            visible = anterior[name] & lateral
            assert (masks[name] & visible).sum() >= 0.8 * visible.sum(), name


def test_a_first_rib_seed_is_on_its_arc_whatever_its_share_of_the_lung_width(phantom):
    """Rib 1 is all arc in PA (its posterior part lies above the lung apex): a click on it well inside the
    lung's width is still on the arc (one polar problem at its height), unlike the same click on rib 3
    (the posterior part: centres tried below it). Without the rule rib 1's path ran out along rib 2's arc."""
    from XrayRibLungReconLib.rib_segmentation import RibSegmentationOptions, _seed_variants, edge_features

    image, _, lung = phantom
    options = RibSegmentationOptions()
    features = edge_features(image, SPACING, options)
    seed = (40.0, MIDLINE + 30.0)  # 60 mm out, about half the lung's width on its row
    first = _seed_variants(features, SPACING, ("left", 1), seed, MIDLINE, lung, options)
    third = _seed_variants(features, SPACING, ("left", 3), seed, MIDLINE, lung, options)
    assert len(first) == 1 and first[0][0].on_arc
    assert len(third) > 1 and not any(candidate.on_arc for candidate, _ in third)


def test_a_posterior_click_near_the_apex_is_not_taken_for_an_arc_click(phantom):
    """Near the apex the lung is narrow: on its own row a click on rib 3's posterior part lies near the lung's side.
    The side is taken down to ``lung_side_below_mm`` below the click, where the lung has widened, so the click is on
    the posterior part (centres tried below it); a rib 2 click there is on the arc (``arc_seed_ribs``). Taken for an
    arc click, rib 3-4's path turned back after a few mm (reference CT, clicks on the posterior parts: rib Dice
    0.52 -> 0.59 on 6 settings, clicks on the arcs unchanged)."""
    from dataclasses import replace

    from XrayRibLungReconLib.rib_segmentation import _seed_variants, edge_features

    image, _, lung = phantom
    options = RibSegmentationOptions()
    features = edge_features(image, SPACING, options)
    seed = (28.0, MIDLINE + 48.0)  # 8 px below the apex: 86 % of the way to the lung's side on this row
    third = _seed_variants(features, SPACING, ("left", 3), seed, MIDLINE, lung, options)
    assert len(third) > 1 and not any(candidate.on_arc for candidate, _ in third)
    own_row = _seed_variants(features, SPACING, ("left", 3), seed, MIDLINE, lung,
                             replace(options, lung_side_below_mm=0))
    assert len(own_row) == 1 and own_row[0][0].on_arc
    second = _seed_variants(features, SPACING, ("left", 2), seed, MIDLINE, lung, options)
    assert len(second) == 1 and second[0][0].on_arc


def arc_with_front(front_px=30.0):
    """A rib 1 phantom whose followed path ends at its lateral-most point (45 px from ``MIDLINE``), with an anterior
    part running ``front_px`` down (30 deg) and medially from it: (features, path, arc end (row, col), front mask)."""
    from XrayRibLungReconLib.rib_segmentation import RibPath, RibSegmentationOptions, edge_features

    rows, cols = np.mgrid[0:SHAPE[0], 0:SHAPE[1]].astype(float)
    phi = np.deg2rad(np.arange(-90, 1, 2.0))
    arc_r, arc_c = 60 + 20 * np.sin(phi), MIDLINE + 15 + 30 * np.cos(phi)  # posterior part up to the arc
    along = np.linspace(0, front_px, int(2 * front_px))
    front_r, front_c = arc_r[-1] + along * np.sin(np.deg2rad(30)), arc_c[-1] - along * np.cos(np.deg2rad(30))
    image = np.full(SHAPE, 0.3)
    front = np.zeros(SHAPE, bool)
    for rr, cc in zip(np.r_[arc_r, front_r], np.r_[arc_c, front_c]):
        image[(rows - rr) ** 2 + (cols - cc) ** 2 <= 2.5 ** 2] = 0.6
    for rr, cc in zip(front_r[10:], front_c[10:]):
        front |= (rows - rr) ** 2 + (cols - cc) ** 2 <= 1.0
    features = edge_features(image.astype(np.float32), SPACING, RibSegmentationOptions())
    tangent = np.gradient(np.stack([arc_r, arc_c], 1), axis=0)
    normals = np.stack([tangent[:, 1], -tangent[:, 0]], 1) / np.linalg.norm(tangent, axis=1)[:, None]
    path = RibPath("rib_left_1", arc_r, arc_c, normals, np.full(len(phi), 2.5), np.ones(len(phi)),
                   np.ones(len(phi), bool))
    return features, path, (arc_r[-1], arc_c[-1]), front


def test_the_anterior_part_may_leave_the_arc_at_its_lateral_most_point():
    """A rib whose followed path ends at its lateral-most point (rib 1: the polar path fades there) still
    gets the anterior part running down and medially from that point."""
    from XrayRibLungReconLib.rib_segmentation import RibSegmentationOptions, _with_anterior

    features, path, arc_end, front = arc_with_front()
    out = _with_anterior(path, features, arc_end, True, SPACING, MIDLINE, 1, RibSegmentationOptions())
    assert "anterior_from" in out.meta
    kept = np.round(np.stack([out.rows[out.keep], out.cols[out.keep]], 1)).astype(int)
    reached = np.zeros(SHAPE, bool)
    reached[kept[:, 0], kept[:, 1]] = True
    assert (np.abs(out.cols[out.keep] - arc_end[1]) >= 15).any()  # 30 mm medially of the arc
    assert ndimage_dilate(reached, 3)[front].mean() > 0.7


def test_the_anterior_part_ends_half_way_to_the_midline():
    """A bright band running on from the anterior part to 6 px (12 mm) from the midline is not followed past
    ``anterior_end_share`` (0.5) of the lateral reach: the bony rib ends at the costochondral junction (on the
    reference CT the branch ran on medially, and the limit raised the rib Dice over 11 settings 0.635 -> 0.644)."""
    from XrayRibLungReconLib.rib_segmentation import RibSegmentationOptions, _with_anterior

    features, path, arc_end, _ = arc_with_front(front_px=45.0)
    reach = arc_end[1] - MIDLINE
    for share, nearest in ((0.5, 0.5 * reach), (0.0, 0.4 * reach)):
        out = _with_anterior(path, features, arc_end, True, SPACING, MIDLINE, 1,
                             RibSegmentationOptions(anterior_end_share=share))
        past = out.keep & (np.arange(len(out.rows)) > out.meta["anterior_from"])
        assert past.any()
        if share:
            assert (out.cols[past] - MIDLINE).min() >= nearest - 1e-9
        else:
            assert (out.cols[past] - MIDLINE).min() <= nearest  # without the limit it runs on


def ndimage_dilate(mask, iterations):
    from scipy import ndimage

    return ndimage.binary_dilation(mask, iterations=iterations)



def thin_rib_pa(half_mm, numbers=(3, 4, 5), spacing=1.0):
    """The phantom's left ribs ``numbers`` at ``spacing`` mm, each a band of ``half_mm`` half-thickness
    (mm) about its centreline; returns (image, truth masks, lung, seeds, centrelines px)."""
    scale = SPACING / spacing
    shape = (int(SHAPE[0] * scale), int(SHAPE[1] * scale))
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]].astype(float)
    midline = MIDLINE * scale
    lung = np.zeros(shape, bool)
    for sign in (1, -1):
        lung |= (((rows - 75 * scale) / (55 * scale)) ** 2
                 + ((cols - midline - sign * 40 * scale) / (30 * scale)) ** 2 <= 1)
    image = np.where(lung, 0.25, 0.55)
    image[np.abs(cols - midline) < 8 * scale] = 0.8  # spine
    truth, seeds, lines = {}, {}, {}
    for number in numbers:
        r, c = (v * scale for v in rib_arc(number, "left"))
        inside = np.zeros(shape, bool)
        for rr, cc in zip(r[::2], c[::2]):
            inside |= (rows - rr) ** 2 + (cols - cc) ** 2 <= (half_mm / spacing) ** 2
        name = f"rib_left_{number}"
        truth[name], lines[name] = inside, (r, c)
        image = image + 0.25 * inside
        i = int(np.argmax(c))
        seeds[f"L{number}"] = (float(r[i]), float(c[i]))
    image = image + np.random.default_rng(3).normal(0, 0.01, shape)
    return image.astype(np.float32), truth, lung, seeds, lines


def centreline_path(name, rows, cols, half_px):
    """A ``RibPath`` on a rib's true centreline with a constant half-height (px)."""
    from XrayRibLungReconLib.rib_segmentation import RibPath

    tangent = np.stack([np.gradient(rows), np.gradient(cols)], 1)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normals = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
    n = len(rows)
    return RibPath(name, rows, cols, normals, np.full(n, float(half_px)), np.ones(n), np.ones(n, bool))


@pytest.mark.parametrize("half_mm", [2.5, 3.5, 4.5])
def test_the_lateral_arc_gets_the_rib_thickness_measured_in_the_image(half_mm):
    """On a path along the rib's centre, the arc's half-height is measured from the image, so Sr (half
    the run inward from the mask's lateral-most pixel, ``measure_rib``) is within 10 % of the true
    mask's; the bound alone (``edge_on_max_half_mm`` on a coarse 5.5 mm half-height) is not."""
    from XrayRibLungReconLib.rib_segmentation import (
        RibSegmentationOptions,
        _fill,
        edge_features,
        fill_half_heights,
        fit_lateral_arc,
    )
    from XrayRibLungReconLib.ribs import measure_rib

    image, truth, _, _, lines = thin_rib_pa(half_mm, numbers=(4,))
    name = "rib_left_4"
    options = RibSegmentationOptions()
    features = edge_features(image, 1.0, options)
    midline = MIDLINE * SPACING
    expected = measure_rib(truth[name], name, 1.0).bone_radius_px
    path = fit_lateral_arc(centreline_path(name, *lines[name], 5.5), features, 1.0, midline, options)
    ours = measure_rib(_fill(path, image.shape), name, 1.0).bone_radius_px
    assert abs(ours - expected) <= 0.1 * expected, (ours, expected)
    bound = centreline_path(name, *lines[name], 5.5)
    bound.half_heights_px = fill_half_heights(bound, 1.0, options)
    if half_mm < 4:  # the bound alone misses a thin rib
        assert measure_rib(_fill(bound, image.shape), name, 1.0).bone_radius_px > 1.2 * expected


def test_thin_ribs_get_thin_masks_on_the_arc():
    """From lateral-arc clicks on 2.5 mm half-thick ribs, the masks' median Sr error is within 10 %
    (with the arc's half-height at least 4 mm, the coarse smallest, it is over 50 %)."""
    from XrayRibLungReconLib.ribs import measure_rib

    image, truth, lung, seeds, _ = thin_rib_pa(2.5)
    masks = segment_ribs(image, 1.0, seeds, lung_mask=lung)
    errors = [abs(measure_rib(masks[n], n, 1.0).bone_radius_px / measure_rib(t, n, 1.0).bone_radius_px - 1)
              for n, t in truth.items()]
    assert np.median(errors) <= 0.1, errors


def test_a_sharply_turning_path_leaves_no_notch_at_its_turn():
    """Rib 1 turns sharply at its lateral-most point (the anterior part leaves there): the mask is the
    band of the half-height about the path (round joins), so Sr there is within 10 % of the true band's;
    quads alone leave a notch on the outer side of the turn and Sr came out short."""
    from XrayRibLungReconLib.rib_segmentation import _fill
    from XrayRibLungReconLib.ribs import measure_rib

    shape, half = (120, 160), 8.0
    down = np.linspace(0.0, 1.0, 30)
    rows = np.concatenate([30 + 40 * down, 70 + 40 * down[1:]])  # 45 deg out and down, then 45 deg back in
    cols = np.concatenate([40 + 40 * down, 80 - 40 * down[1:]])
    path = centreline_path("rib_left_1", rows, cols, half)
    path.normals = np.where(np.arange(len(rows))[:, None] < 30, [[-1.0, 1.0]], [[1.0, 1.0]]) / np.sqrt(2.0)
    mask = _fill(path, shape)  # normals change at the turn, as where the anterior part leaves the arc
    r, c = np.mgrid[: shape[0], : shape[1]]
    band = np.zeros(shape, bool)
    for rr, cc in zip(rows, cols):
        band |= (r - rr) ** 2 + (c - cc) ** 2 <= half ** 2
    corner = (r - 70) ** 2 + (c - 80) ** 2 <= (0.9 * half) ** 2
    assert mask[corner].all()
    expected = measure_rib(band, "rib_left_1", 1.0).bone_radius_px
    ours = measure_rib(mask, "rib_left_1", 1.0).bone_radius_px
    assert abs(ours - expected) <= 0.1 * expected, (ours, expected)


def shifted_spine_pa(shift_px, numbers=(3, 4, 5), gap_px=16.5):
    """The phantom with its spine and ribs ``shift_px`` to the image's right of the lung fields' midline (as
    the spine of a rotated patient), the ribs' innermost pixels ``gap_px`` from the spine's axis (33 mm at
    2 mm pixels). Returns (image, truth masks, lung, lateral-arc seeds)."""
    spine = MIDLINE + shift_px
    lung = lung_pair()
    image = chest_image(lung, spine)
    truth, seeds = {}, {}
    phi = np.deg2rad(np.linspace(-90, 35, 400))
    for side, sign in (("left", 1), ("right", -1)):
        reach = 48.0 - sign * shift_px  # the lateral arcs stay with the lungs
        for number in numbers:
            r = 30 + number * LEVEL + 26.0 * np.sin(phi)
            c = spine + sign * (gap_px + 2.5 + reach * np.cos(phi))  # the band's round end: 2.5 px nearer
            mask = disks_along(r, c)
            truth[f"rib_{side}_{number}"] = mask
            image = image + 0.25 * mask
            i = int(np.argmax(sign * c))
            seeds[("L" if side == "left" else "R") + str(number)] = (float(r[i]), float(c[i]))
    image = image + np.random.default_rng(0).normal(0, 0.01, SHAPE)
    return image.astype(np.float32), truth, lung, seeds


def test_the_spine_axis_is_found_where_it_is_not_the_lung_fields_midline():
    """A spine 10 mm off the lung fields' midline, straight or tilted by 8 mm over the lungs' height, is
    found within 2 mm by ``spine_columns`` (mirror symmetry of the row bands), from which the ribs' medial
    ends are measured."""
    from XrayRibLungReconLib.rib_segmentation import RibSegmentationOptions, spine_columns

    cols = np.arange(SHAPE[1])[None, :].astype(float)
    lung = lung_pair(half_width=24, offset=52)
    lung_rows = np.nonzero(lung.any(axis=1))[0]
    for axis in (np.full(SHAPE[0], MIDLINE + 5.0), MIDLINE + 3.0 + 4.0 * np.arange(SHAPE[0]) / SHAPE[0]):
        image = np.where(lung, 0.25, 0.55)
        image[np.abs(cols - axis[:, None]) < 8] = 0.8  # vertebral bodies
        image[np.abs(np.abs(cols - axis[:, None]) - 12) < 2] += 0.1  # transverse processes
        image = image + np.random.default_rng(4).normal(0, 0.01, SHAPE)
        found = spine_columns(image.astype(np.float32), SPACING, MIDLINE, lung, RibSegmentationOptions())
        assert np.abs(found[lung_rows] - axis[lung_rows]).max() * SPACING <= 2.0


def test_the_spine_axis_is_not_extrapolated_beyond_its_search_range():
    from XrayRibLungReconLib.rib_segmentation import RibSegmentationOptions, spine_columns

    lung = lung_pair(half_height=20, half_width=24, offset=52)  # lung rows 55..95 only
    axis = MIDLINE + 0.5 * (np.arange(SHAPE[0]) - 75)  # a steep tilt: 10 px either way over the lung rows
    image = chest_image(lung, axis[:, None])
    image = image + np.random.default_rng(6).normal(0, 0.01, SHAPE)
    options = RibSegmentationOptions()
    found = spine_columns(image.astype(np.float32), SPACING, MIDLINE, lung, options)
    assert np.abs(found - MIDLINE).max() <= options.spine_search_mm / SPACING + 1e-9  # rows 0 and 149: 37 px off
    assert np.abs(found[60:90] - axis[60:90]).max() * SPACING <= 3.0


def test_rib_radius_from_masks_ending_at_the_spine():
    """The ribs' medial ends sit on the spine (not on the lung fields' midline, which a rotated patient's
    spine is off) and the mask stops ``medial_cut_mm`` from its axis: R (``measure_ribs``) is within 5 % of
    the true masks' on both sides of a phantom whose spine is 10 mm off the lungs' midline. Before, the
    fill's edges ran past the path's medial end, toward a midline taken from the lungs: 18-25 % off."""
    from XrayRibLungReconLib.ribs import measure_ribs

    image, truth, lung, seeds = shifted_spine_pa(5, numbers=(3, 4))
    masks = segment_ribs(image, SPACING, seeds, lung_mask=lung, options=AS_DRAWN)
    ours, true = measure_ribs(masks, SPACING), measure_ribs(truth, SPACING)
    errors = {n: abs(rib.rib_radius_px / true.ribs[n].rib_radius_px - 1) for n, rib in ours.ribs.items()}
    assert max(errors.values()) <= 0.05, errors
    for name, mask in masks.items():
        sign = 1 if "left" in name else -1
        assert (sign * (np.nonzero(mask)[1] - (MIDLINE + 5)) * SPACING >= 33.0 - SPACING).all(), name


def long_lower_arc_pa():
    """A lower rib whose lateral arc runs on down and out past the click (the chest widens below; 2 mm
    pixels) and the click on it 32 mm above the arc's lateral-most point (a user clicks where the rib is
    clear of its neighbours). Returns (image, truth mask, lung, seed)."""
    lung = lung_pair(half_height=60, half_width=32)
    image = chest_image(lung)
    phi = np.deg2rad(np.linspace(-90, 35, 500))
    out = 1.0 + 0.8 * np.clip((phi + np.deg2rad(20)) / np.deg2rad(55), 0, 1)  # the chest widens below
    r, c = 50.0 + 30.0 * out * np.sin(phi), MIDLINE + 16.5 + 35.0 * out * np.cos(phi)
    mask = disks_along(r, c)
    image = image + 0.25 * mask + np.random.default_rng(2).normal(0, 0.01, SHAPE)
    lateral = int(np.argmax(c))
    click = int(np.argmin(np.abs(r[:lateral] - (r[lateral] - 16.0))))
    return image.astype(np.float32), mask, lung, (float(r[click]), float(c[click]))


def test_a_lower_ribs_arc_is_followed_down_to_its_lateral_most_point():
    """Ribs from ``lower_arc_from`` (9) on: the lateral arc may run ``lower_arc_below_seed_deg`` below the
    click, so a click 32 mm above the lateral-most point still gives the mask's lateral-most point (``Sr``'s
    and ``R``'s anchor) within 6 mm of the true one; with the upper ribs' 5 deg it turns back toward the
    front about 18 mm too high."""
    from XrayRibLungReconLib.rib_segmentation import RibSegmentationOptions
    from XrayRibLungReconLib.ribs import measure_rib

    image, truth, lung, seed = long_lower_arc_pa()
    true_row = measure_rib(truth, "rib_left_9", SPACING).outermost_px[0]
    lower = segment_ribs(image, SPACING, {"L9": seed}, lung_mask=lung, options=AS_DRAWN)["rib_left_9"]
    assert abs(measure_rib(lower, "rib_left_9", SPACING).outermost_px[0] - true_row) * SPACING <= 6.0
    upper_rule = RibSegmentationOptions(lower_arc_from=13, normalise_chest=False)
    upper = segment_ribs(image, SPACING, {"L9": seed}, lung_mask=lung, options=upper_rule)["rib_left_9"]
    assert (true_row - measure_rib(upper, "rib_left_9", SPACING).outermost_px[0]) * SPACING > 10.0


def floating_rib_pa(share):
    """A floating rib 11 (2 mm pixels): from the spine a short rise, then 100 mm down and out to a free,
    tapering tip, with no anterior part; the click ``share`` of the way along. Returns (image, truth, lung,
    seed)."""
    lung = lung_pair(half_height=45, half_width=32, centre_row=60)
    image = chest_image(lung)
    t = np.linspace(0, 1, 300)
    heading = np.deg2rad(-20 + 55 * np.clip(t / 0.3, 0, 1))  # 20 deg up, turning to 35 deg down
    r, c = 95 + np.cumsum(np.sin(heading) / 6), MIDLINE + 19 + np.cumsum(np.cos(heading) / 6)
    half = 2.5 * np.clip((1 - t) / 0.2, 0.3, 1)  # the tip tapers
    mask = disks_along(r, c, half)
    image = image + 0.25 * mask + np.random.default_rng(5).normal(0, 0.01, SHAPE)
    k = int(share * len(t))
    return image.astype(np.float32), mask, lung, (float(r[k]), float(c[k]))


@pytest.mark.parametrize("share", [0.65, 0.8])
def test_a_floating_rib_ends_at_its_tip_without_a_hook(share):
    """Ribs 11-12 (``floating_ribs_from``) have no anterior part: the mask ends at the lateral tip (followed
    on past the path's end by ``_extend_tip``) with the arc's measured half-height, so the run ``Sr`` takes at
    its lateral-most point is within 1.5 px of the true tip's (1 px); the hook the anterior branch drew back
    medially doubled it (3.5-4 px)."""
    from XrayRibLungReconLib.ribs import measure_rib

    image, truth, lung, seed = floating_rib_pa(share)
    mask = segment_ribs(image, SPACING, {"L11": seed}, lung_mask=lung, options=AS_DRAWN)["rib_left_11"]
    ours, true = measure_rib(mask, "rib_left_11", SPACING), measure_rib(truth, "rib_left_11", SPACING)
    assert abs(ours.bone_radius_px - true.bone_radius_px) <= 1.5, (ours.bone_radius_px, true.bone_radius_px)
    assert dice(mask, truth) > 0.7


def rib_with_descending_anterior(number, side, angle_deg=30.0, length_px=25.0):
    """A rib whose arc turns 30 deg below its medial end, then runs ``length_px`` (50 mm) medially
    ``angle_deg`` downward (an anterior part in PA, crossing the posterior parts of the ribs below):
    (arc rows, cols), (anterior rows, cols) px."""
    sign = 1 if side == "left" else -1
    phi = np.deg2rad(np.linspace(-90, 30, 300))
    rows, cols = 30 + number * LEVEL + 26.0 * np.sin(phi), MIDLINE + sign * (15 + 48.0 * np.cos(phi))
    along = np.linspace(0, length_px, 100)[1:]
    angle = np.deg2rad(angle_deg)
    return (rows, cols), (rows[-1] + along * np.sin(angle), cols[-1] - sign * along * np.cos(angle))


def test_a_faint_anterior_part_is_followed_across_the_posterior_part_of_the_rib_below():
    """An anterior part half as bright as the rest of the rib (in PA the anterior parts are the fainter),
    descending 30 deg medially, crosses the posterior part of the rib below, where the other rib's mask is
    no evidence: the branch pays ``anterior_bias`` per mm there and must still carry on beyond it (the
    reference CT's anterior parts of ribs 2-5 cross one or two posterior parts). With a bias of 0.35 of the
    posterior part's median response rib 2's anterior part was dropped (recall 0 here)."""
    masks, anterior = segmented_anterior_phantom(rib_with_descending_anterior, front_brightness=0.125)
    for name, front in anterior.items():
        assert (masks[name] & front).sum() >= 0.8 * front.sum(), name


def test_the_anterior_branch_leaving_near_the_lateral_most_point_gets_the_arc_thickness():
    """Where the anterior part leaves the arc close to its lateral-most point, its first nodes are flat
    (half-height at least ``flat_min_half_mm``): unless they get the arc's measured half-height
    (``arc_lateral_mm``), their band bulges out past the arc and Sr came out 1.6x the true one here."""
    from XrayRibLungReconLib.rib_segmentation import RibSegmentationOptions, _fill, edge_features, fit_lateral_arc
    from XrayRibLungReconLib.ribs import measure_rib

    shape, midline, half = (140, 160), 20.0, 3.0  # 1 mm pixels
    phi = np.deg2rad(np.linspace(-90, 0, 120))
    down = np.linspace(0, 12, 13)[1:]
    along = np.linspace(0, 50, 50)[1:]
    rows = np.r_[70 + 30 * np.sin(phi), 70 + down, 82 + along * np.sin(np.deg2rad(20))]  # arc, then 20 deg down
    cols = np.r_[50 + 80 * np.cos(phi), np.full(down.shape, 130.0), 130 - along * np.cos(np.deg2rad(20))]
    truth = disks_along(rows, cols, half, shape)
    image = (0.3 + 0.25 * truth + np.random.default_rng(0).normal(0, 0.01, shape)).astype(np.float32)
    options = RibSegmentationOptions()
    name = "rib_left_5"
    path = fit_lateral_arc(centreline_path(name, rows, cols, 5.5), edge_features(image, 1.0, options), 1.0, midline,
                           options)
    expected = measure_rib(truth, name, 1.0).bone_radius_px
    assert abs(measure_rib(_fill(path, shape), name, 1.0).bone_radius_px - expected) <= 0.1 * expected


def test_a_path_off_its_numbered_band_is_refitted_through_it(phantom):
    """``_trust_band``: a path of rib 4 that runs along rib 3's posterior part (a level too high: the joint fit
    chose it) and only then reaches the seed on rib 4's arc is replaced by the best path through the seed and
    rib 4's numbered posterior band (``posterior_band_seeds``); a path on its band is kept."""
    from XrayRibLungReconLib.rib_segmentation import (
        RibSegmentationOptions,
        _band_row_offset_px,
        _solve_rib,
        _trace,
        _trust_band,
        edge_features,
    )

    image, truth, _ = phantom
    options = RibSegmentationOptions()
    features = edge_features(image, SPACING, options)
    seed = lateral_seeds(truth)["L4"]
    candidate = _solve_rib(features, SPACING, ("left", 4), seed, MIDLINE, seed[0], options)
    rib3_medial_row = rib_arc(3, "left")[0][0]
    finite = np.isfinite(candidate.start_value)
    wrong = int(np.argmin(np.where(finite, np.abs(candidate.medial_rows() - rib3_medial_row), np.inf)))
    rows, cols = rib_arc(4, "left")
    band = (float(rows[np.argmin(np.abs(cols - (MIDLINE + 39)))]), MIDLINE + 39)  # half way out
    tolerance = options.band_override_mm / SPACING

    def traced(c, j):
        return _trace(c.problem, c.nxt, c.nxt_phase, j)

    def offset(c, j):
        return _band_row_offset_px(traced(c, j), band, MIDLINE, 1)

    assert abs(offset(candidate, wrong)) > tolerance  # the premise: this path is on rib 3's band
    fixed, j = _trust_band(candidate, wrong, traced(candidate, wrong), features, SPACING, MIDLINE, band, options)
    assert abs(offset(fixed, j)) <= 2.0 / SPACING
    right = int(np.argmax(candidate.start_value))
    assert abs(offset(candidate, right)) <= tolerance
    assert _trust_band(candidate, right, traced(candidate, right), features, SPACING, MIDLINE, band,
                       options) == (candidate, right)


def test_a_seed_below_the_lung_field_is_still_guided_by_its_band(phantom):
    """A click on a lower rib's arc often lies below the lung field (the arcs run on down the chest wall past the
    costophrenic angle). Such a seed is on the arc: it gets the path through its numbered band as well as the free
    one (reference CT at 0.7 mm and +8 deg: without the band, the right ribs 5-8 lay one band too low; rib Dice over
    11 settings 0.622 -> 0.635)."""
    from XrayRibLungReconLib.rib_segmentation import _band_row_offset_px, _seed_variants, _trace, edge_features

    image, truth, lung = phantom
    options = RibSegmentationOptions()
    features = edge_features(image, SPACING, options)
    seed = lateral_seeds(truth)["L5"]
    above = lung.copy()
    above[int(seed[0]) - 8:] = False  # the lung field ends above the click
    rows, cols = rib_arc(5, "left")
    band = (float(rows[np.argmin(np.abs(cols - (MIDLINE + 39)))]), MIDLINE + 39)
    variants = _seed_variants(features, SPACING, ("left", 5), seed, MIDLINE, above, options, band)
    assert len(variants) == 2 and variants[0][1] == 0.0 < variants[1][1]  # the banded path, then the free one
    banded = variants[0][0]
    path = _trace(banded.problem, banded.nxt, banded.nxt_phase, int(np.argmax(banded.start_value)))
    assert abs(_band_row_offset_px(path, band, MIDLINE, 1)) <= 2.0 / SPACING


def test_faint_posterior_bands_are_numbered_too():
    """``posterior_band_seeds`` with ``min_peak_share`` 0.1 (the segmentation's ``band_min_share``) keeps a band
    15 % as prominent as the clearest one on its column (on the reference CT true posterior bands 0.13-0.18 as
    prominent, e.g. ribs 7-8, were dropped at 0.2); at 0.2 (the seed proposal's share) it is noise."""
    from XrayRibLungReconLib.rib_segmentation import LEVEL_MM, posterior_band_seeds

    spacing, shape, midline = 1.0, (260, 200), 100.0
    lung = lung_pair(half_height=110, half_width=40, offset=50, centre_row=130, shape=shape, midline=midline)
    apex = int(np.nonzero(lung.any(axis=1))[0].min())
    rows = np.arange(shape[0])[:, None]
    detail = np.zeros(shape)
    brightness = (1.0, 1.0, 0.15, 1.0)  # ribs 3-6 (the band at the apex is rib 3)
    for k, value in enumerate(brightness):
        detail = detail + value * np.exp(-0.5 * ((rows - (apex + 5 + k * LEVEL_MM)) / 4.0) ** 2) * np.ones(shape)
    faint = posterior_band_seeds(detail, spacing, lung, midline, min_peak_share=0.1)
    strict = posterior_band_seeds(detail, spacing, lung, midline, min_peak_share=0.2)
    assert {"L3", "L4", "L5", "L6"} <= set(faint) and "L5" not in strict
    assert abs(faint["L5"][0] - (apex + 5 + 2 * LEVEL_MM)) <= 2


def test_one_outstanding_band_does_not_hide_the_others():
    """The seed proposal takes the bands' noise share of the second clearest band (``reference_rank=2``): on medcv's
    real DX radiograph one band on the right was 4-7 times as prominent as those below it, and with the share of the
    clearest (the segmentation's own band guidance, rank 1) R5 and R6 were dropped."""
    from XrayRibLungReconLib.rib_segmentation import LEVEL_MM, posterior_band_seeds

    spacing, shape, midline = 1.0, (260, 200), 100.0
    lung = lung_pair(half_height=110, half_width=40, offset=50, centre_row=130, shape=shape, midline=midline)
    apex = int(np.nonzero(lung.any(axis=1))[0].min())
    rows = np.arange(shape[0])[:, None]
    detail = np.zeros(shape)
    for k, value in enumerate((1.0, 6.0, 0.9, 1.1)):  # ribs 3-6: rib 4 outstanding (the share of it kept rib 4 only)
        detail = detail + value * np.exp(-0.5 * ((rows - (apex + 5 + k * LEVEL_MM)) / 4.0) ** 2) * np.ones(shape)
    seeds = posterior_band_seeds(detail, spacing, lung, midline, min_peak_share=0.2, reference_rank=2)
    assert {"L3", "L4", "L5", "L6", "R3", "R4", "R5", "R6"} <= set(seeds)
    assert sorted(posterior_band_seeds(detail, spacing, lung, midline, min_peak_share=0.2)) == ["L4", "R4"]



def test_a_small_chest_is_segmented_as_the_reference_one():
    """The sample PA shrunk to 0.75 of its size at the same spacing (a small patient): its ribs are 0.75 as far
    apart, below the fit's least spacing, and the automatic seeds' numbers (one per 23 mm level from the apex)
    ran ahead. Mapped to the reference chest first (``normalise_chest``), Dice 0.67 (as drawn 0.28) and every
    proposed seed in its own rib (as drawn 1 of 7)."""
    import csv
    from pathlib import Path

    from scipy import ndimage

    from XrayRibLungReconLib.radiograph import load_mask_png, load_radiograph

    sample, zoom = Path(__file__).resolve().parents[1] / "Resources" / "SampleData", 0.75
    pa = load_radiograph(sample / "XrayRibLungRecon-PA.nrrd", "PA")
    spacing, image = pa.spacing_mm[0], ndimage.zoom(pa.pixels, zoom, order=1)

    def shrunk(path):
        return ndimage.zoom(load_mask_png(path).astype(np.float32), zoom, order=1) > 0.5

    lung = shrunk(sample / "truth" / "lung_mask_pa.png")
    truth = {path.stem: shrunk(path) for path in (sample / "truth" / "ribs").glob("rib_*.png")}
    seeds = {row["label"]: ((float(row["row"]) + 0.5) * zoom - 0.5, (float(row["col"]) + 0.5) * zoom - 0.5)
             for row in csv.DictReader(open(sample / "truth" / "rib_seeds.csv"))}

    def mean_dice(masks):
        return np.mean([dice(m & lung, truth[n] & lung) for n, m in masks.items() if (truth[n] & lung).sum() > 200])

    def own_rib(proposed):
        return sum(bool(truth[f"rib_{'left' if k[0] == 'L' else 'right'}_{int(k[1:])}"][int(round(r)), int(round(c))])
                   for k, (r, c) in proposed.items())

    mapped = segment_ribs(image, spacing, seeds, lung_mask=lung)
    assert mean_dice(mapped) > 0.6 and mean_dice(mapped) > mean_dice(segment_ribs(image, spacing, seeds, lung,
                                                                                  options=AS_DRAWN)) + 0.2
    proposed = propose_rib_seeds(image, spacing, lung)
    assert len(proposed) >= 6 and own_rib(proposed) == len(proposed)
    assert own_rib(propose_rib_seeds(image, spacing, lung, options=AS_DRAWN)) <= 3
