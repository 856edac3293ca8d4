"""Lung-field segmentation (method.md section 3) on synthetic PA radiographs with known lungs."""

import json
from pathlib import Path

import numpy as np
import pytest

from XrayRibLungReconLib import lung_fields as lf
from XrayRibLungReconLib import scores
from XrayRibLungReconLib.cli import main
from XrayRibLungReconLib.errors import XrayReconError
from XrayRibLungReconLib.radiograph import LATERAL, PA, Radiograph, load_mask_png, save_radiograph


def ellipse(shape, centre, radii):
    rows, cols = np.ogrid[: shape[0], : shape[1]]
    return ((rows - centre[0]) / radii[0]) ** 2 + ((cols - centre[1]) / radii[1]) ** 2 <= 1


def synthetic_pa(spacing_mm=1.0, noise=0.02, seed=0):
    """A 360 x 330 mm PA phantom: body, two dark lungs, a bright spine and heart, ribs across the lungs."""
    shape = (int(round(360 / spacing_mm)), int(round(330 / spacing_mm)))
    scale = 1.0 / spacing_mm
    image = np.zeros(shape, np.float32)
    body = ellipse(shape, (200 * scale, 165 * scale), (230 * scale, 150 * scale))
    image[body] = 0.6
    right = ellipse(shape, (160 * scale, 100 * scale), (110 * scale, 55 * scale))  # patient's right: image left
    left = ellipse(shape, (160 * scale, 230 * scale), (110 * scale, 55 * scale))
    image[right | left] = 0.25
    for row in np.arange(70, 280, 23) * scale:  # ribs: bright bands across the lungs
        band = (np.abs(np.arange(shape[0])[:, None] - row) < 4 * scale) & (right | left | body)
        image[band] += 0.08
    spine = (np.abs(np.arange(shape[1]) - 165 * scale) < 15 * scale)[None, :] & body
    image[spine] = 0.85
    image += np.random.default_rng(seed).normal(0, noise, shape).astype(np.float32)
    radiograph = Radiograph(image * 1000, (spacing_mm, spacing_mm), PA, "synthetic")
    return radiograph, left, right


@pytest.mark.parametrize("spacing", [0.5, 1.0, 2.0])
def test_finds_both_lungs_at_every_resolution(spacing):
    radiograph, left, right = synthetic_pa(spacing)
    result = lf.segment_lung_fields(radiograph)
    assert scores.dice(result.labels == lf.LEFT, left) > 0.95
    assert scores.dice(result.labels == lf.RIGHT, right) > 0.95
    assert scores.pixel_accuracy(result.mask, left | right) > 0.97  # sharp synthetic steps (see below)
    assert result.rbar_px == pytest.approx(lf.TYPICAL_RIB_SPACING_MM / spacing)


def test_every_stage_is_kept_and_refinement_does_not_hurt():
    radiograph, left, right = synthetic_pa(1.0)
    result = lf.segment_lung_fields(radiograph)
    assert list(result.stages) == ["initial", "paper_discretized", "paper_refined", "discretized", "refined",
                                   "mediastinum", "closed"]
    snapped = lf.segment_lung_fields(radiograph, lf.LungFieldParameters(edge_snap=True))
    assert "edges" in snapped.stages and scores.dice(snapped.stages["edges"], left | right) > 0.95
    truth = left | right
    dice = {name: scores.dice(mask, truth) for name, mask in result.stages.items()}
    # on this phantom's sharp steps the chest-wall rule (made for ramps) moves the border out by about 1 mm
    assert dice["refined"] >= dice["discretized"] - 0.015
    assert dice["mediastinum"] >= dice["refined"] - 0.002  # uniform dark lung next to the spine is kept
    assert dice["closed"] >= dice["refined"] - 0.002  # these ellipses have no notch to close
    assert np.array_equal(result.stages["closed"], result.mask)
    unclosed = lf.segment_lung_fields(radiograph, lf.LungFieldParameters(notch_closing_mm=0, apex_convex_mm=0,
                                                                         costophrenic_recess_mm=0, apex_symmetry_mm=0))
    assert "closed" not in unclosed.stages and np.array_equal(unclosed.stages["mediastinum"], unclosed.mask)
    no_prior = lf.segment_lung_fields(radiograph, lf.LungFieldParameters(right_mediastinum_mm=0, left_mediastinum_mm=0))
    assert "mediastinum" not in no_prior.stages and "closed" in no_prior.stages


def test_close_notches_fills_narrow_notches_only():
    labels = np.zeros((120, 200), np.uint8)
    labels[10:110, 10:90] = lf.RIGHT
    labels[50:70, 60:90] = 0  # a notch 20 px wide, 30 px deep: filled by a disk of 15 px radius
    labels[10:110, 110:190] = lf.LEFT
    labels[30:100, 110:160] = 0  # a bay 50 px wide, 70 px high: stays open
    closed = lf.close_notches(labels, 15.0)
    assert (closed[50:70, 60:80] == lf.RIGHT).all() and (closed[50:70, 60:90] == lf.RIGHT).mean() > 0.85
    assert (closed[45:85, 115:150] == 0).all()
    assert (closed[labels == lf.LEFT] == lf.LEFT).all() and (closed[labels == lf.RIGHT] == lf.RIGHT).all()
    assert not (closed[:, 90:110] > 0).any()  # the lungs are not bridged
    assert closed[10, 10] == lf.RIGHT  # convex corners are kept


def test_close_notches_leaves_the_pixels_kept_free_open():
    """What the superior mediastinum prior took off is not filled back by the closing."""
    labels = np.zeros((120, 100), np.uint8)
    labels[10:110, 10:90] = lf.RIGHT
    labels[50:70, 60:90] = 0  # a notch 20 px wide: closed by a 15 px disk ...
    keep_free = np.zeros(labels.shape, bool)
    keep_free[50:70, 75:90] = True  # ... but its medial part was taken off by the prior
    closed = lf.close_notches(labels, 15.0, keep_free)
    assert not (closed[keep_free] > 0).any() and (closed[50:70, 60:72] == lf.RIGHT).all()
    assert np.array_equal(lf.close_notches(labels, 15.0, None), lf.close_notches(labels, 15.0))


def test_traced_contours_rasterize_back_to_the_same_region():
    """Contour -> polygon is exact, with no half-pixel shift (it moved every border down and to the image's right)."""
    from skimage import measure

    region = np.zeros((60, 60), bool)
    region[10:50, 12:40] = True
    region[20:30, 30:40] = False  # a notch from the right
    contour = max(measure.find_contours(np.pad(region.astype(np.float32), 1), 0.5), key=len)[:-1] - 1.0
    assert np.array_equal(lf.polygon_mask(contour, region.shape), region)
    square = lf.polygon_mask(np.array([[9.6, 11.6], [9.6, 20.4], [20.4, 20.4], [20.4, 11.6]]), (30, 30))
    assert np.array_equal(np.flatnonzero(square.any(axis=1))[[0, -1]], [10, 20])
    assert np.array_equal(np.flatnonzero(square.any(axis=0))[[0, -1]], [12, 20])


def test_convex_apices_fill_the_dent_of_a_rib_in_the_apex_only():
    from XrayRibLungReconLib.lung_field_priors import convex_apices

    rows, cols = np.mgrid[0:200, 0:200]
    right = ((rows - 100) / 80.0) ** 2 + ((cols - 50) / 40.0) ** 2 <= 1  # apex at row 20
    left = ((rows - 100) / 80.0) ** 2 + ((cols - 150) / 40.0) ** 2 <= 1
    labels = np.zeros((200, 200), np.uint8)
    labels[right], labels[left] = lf.RIGHT, lf.LEFT
    from scipy import ndimage

    # a rib's bright edge cut 5 px into the apex's lateral slope, and a bay low in the other lung
    dent = right & ~ndimage.binary_erosion(right, iterations=5) & (cols > 55) & (cols < 75) & (rows < 33)
    low = left & (rows > 120) & (cols > 175)
    labels[dent | low] = 0
    out = convex_apices(labels, 15.0)
    inner = ndimage.binary_erosion(right, iterations=2)  # the hull's chords cut the arc by about 1 px
    assert dent.sum() > 40 and (out[dent & inner] == lf.RIGHT).all()  # the dent near the apex is filled
    assert (out[low] == 0).all()  # below the apex nothing changes
    assert (out[labels > 0] == labels[labels > 0]).all() and not (out[:, 95:105] > 0).any()
    assert np.array_equal(convex_apices(labels, 0.0), labels)


def lungs_beside_a_spine(tilt_deg=0.0, size=240):
    """Labels of two mirror-image elliptic lung fields either side of a spine (bright band), and the image; the
    whole phantom turned by ``tilt_deg`` in the image plane (apices 40 px below the top)."""
    rows, cols = np.mgrid[0:size, 0:size].astype(float)
    turn = np.deg2rad(tilt_deg)
    r = (rows - 120) * np.cos(turn) + (cols - 120) * np.sin(turn) + 120
    c = -(rows - 120) * np.sin(turn) + (cols - 120) * np.cos(turn) + 120
    right = ((r - 120) / 80.0) ** 2 + ((c - 70) / 35.0) ** 2 <= 1
    left = ((r - 120) / 80.0) ** 2 + ((c - 170) / 35.0) ** 2 <= 1
    labels = np.zeros((size, size), np.uint8)
    labels[right], labels[left] = lf.RIGHT, lf.LEFT
    image = np.full((size, size), 0.6, np.float32)
    image[labels > 0] = 0.25
    image[np.abs(c - 120) <= 12] = 0.85
    return labels, image, r


def test_symmetric_apices_complete_a_lost_apex_from_the_other_side():
    from XrayRibLungReconLib.lung_field_priors import symmetric_apices

    labels, image, _ = lungs_beside_a_spine()
    lost = (labels == lf.LEFT) & (np.arange(240)[:, None] < 85)  # the top 45 px of the left field (the clavicle)
    cut = np.where(lost, 0, labels).astype(np.uint8)
    out, warning = symmetric_apices(image, cut, 1.0, 25.0)
    assert warning is not None and "left lung field's top lay 45 mm lower" in warning
    assert scores.dice(out == lf.LEFT, labels == lf.LEFT) > 0.97  # the mirror of the right apex is the left's
    assert (out[cut > 0] == cut[cut > 0]).all() and np.array_equal(out == lf.RIGHT, cut == lf.RIGHT)
    # within the margin (a real asymmetry: the reference CT's apices lie 15 mm apart) nothing changes
    slight = np.where((labels == lf.LEFT) & (np.arange(240)[:, None] < 60), 0, labels).astype(np.uint8)
    kept, none = symmetric_apices(image, slight, 1.0, 25.0)
    assert none is None and np.array_equal(kept, slight)
    assert symmetric_apices(image, cut, 1.0, 0.0)[1] is None
    # two regions as far apart as a lateral image's are left for check_plausible to refuse
    far = np.where((labels == lf.LEFT) & (np.arange(240)[:, None] < 110), 0, labels).astype(np.uint8)
    assert symmetric_apices(image, far, 1.0, 25.0, max_share=0.3)[1] is None


@pytest.mark.parametrize("tilt", [-12.0, 12.0])
def test_symmetric_apices_take_heights_along_the_spine(tilt):
    """A chest tilted 12 deg in the image has its apices 21 px apart in rows, level along the spine: no completion;
    one cut 45 px down the spine is completed along it."""
    from XrayRibLungReconLib.lung_field_priors import symmetric_apices

    labels, image, along = lungs_beside_a_spine(tilt)
    tops = [np.flatnonzero((labels == v).any(axis=1))[0] for v in (lf.LEFT, lf.RIGHT)]
    assert abs(tops[0] - tops[1]) > 18
    assert symmetric_apices(image, labels, 1.0, 10.0)[1] is None
    cut = np.where((labels == lf.LEFT) & (along < 85), 0, labels).astype(np.uint8)
    out, warning = symmetric_apices(image, cut, 1.0, 25.0)
    assert warning is not None and scores.dice(out == lf.LEFT, labels == lf.LEFT) > 0.95


@pytest.mark.parametrize("name, value", [("notch_closing_mm", -1.0), ("right_mediastinum_mm", -5.0),
                                         ("left_mediastinum_mm", float("nan")), ("mediastinum_extent", 1.5),
                                         ("mediastinum_evidence", -0.1), ("apex_convex_mm", -2.0),
                                         ("costophrenic_recess_mm", -1.0), ("left_mediastinum_evidence", 1.2),
                                         ("apex_symmetry_mm", -1.0),
                                         ("apex_extent", -0.1)])
def test_bad_lengths_and_shares_are_refused(name, value):
    with pytest.raises(XrayReconError, match=name):
        lf.LungFieldParameters(**{name: value})


def recess_phantom(spacing_mm=1.0, recess=True):
    """A 200 x 200 mm image: two dark lung fields (labelled) in bright surroundings and, if ``recess``, below each
    field's lateral lower corner a dark wedge 5 mm wide and 25 mm long, narrowing to 3 mm (a costophrenic recess the
    labels do not hold). Returns the image, the labels and the wedge (bool)."""
    scale = 1.0 / spacing_mm
    rows, cols = np.mgrid[0:int(200 * scale), 0:int(200 * scale)] * spacing_mm
    labels = np.zeros(rows.shape, np.uint8)
    labels[(rows >= 30) & (rows < 140) & (cols >= 20) & (cols < 85)] = lf.RIGHT  # patient's right: image left
    labels[(rows >= 30) & (rows < 140) & (cols >= 115) & (cols < 180)] = lf.LEFT
    width = 5 - 2 * (rows - 140) / 25
    beside_walls = ((cols >= 20) & (cols < 20 + width)) | ((cols < 180) & (cols >= 180 - width))
    wedge = (rows >= 140) & (rows < 165) & beside_walls
    image = np.full(rows.shape, 0.6, np.float32)
    image[(labels > 0) | (wedge & recess)] = 0.25
    return image, labels, wedge


@pytest.mark.parametrize("spacing", [0.7, 1.0, 1.4])
def test_costophrenic_recesses_are_followed_down_their_valley(spacing):
    from scipy import ndimage

    from XrayRibLungReconLib.lung_field_priors import costophrenic_recesses

    image, labels, wedge = recess_phantom(spacing)
    out = costophrenic_recesses(image, labels, spacing, 40.0)
    assert (out[labels > 0] == labels[labels > 0]).all()
    image_left = (np.arange(labels.shape[1]) < labels.shape[1] / 2)[None, :]
    assert (out[wedge & image_left] == lf.RIGHT).mean() > 0.8  # each recess is added to its own lung
    assert (out[wedge & ~image_left] == lf.LEFT).mean() > 0.8
    near = ndimage.binary_dilation(wedge, iterations=max(1, int(round(2 / spacing))))
    assert not (out[(labels == 0) & ~near] > 0).any()  # and nothing else
    assert np.array_equal(costophrenic_recesses(image, labels, spacing, 0.0), labels)  # 0 mm: off
    short = costophrenic_recesses(image, labels, spacing, 10.0)  # followed for at most 10 mm
    assert not (short[int(round(152 / spacing)):] > 0).any()


def test_no_recess_without_a_dark_valley():
    from XrayRibLungReconLib.lung_field_priors import costophrenic_recesses

    image, labels, _ = recess_phantom(1.0, recess=False)
    assert np.array_equal(costophrenic_recesses(image, labels, 1.0, 40.0), labels)
    noisy = image + np.random.default_rng(0).normal(0, 0.02, image.shape).astype(np.float32)
    assert (costophrenic_recesses(noisy, labels, 1.0, 40.0) != labels).sum() <= 10  # noise is no valley


def mediastinum_phantom(tilt=0.0, cava_from_mm=12):
    """1 mm grid, 300 x 300 mm: two dark lungs, a bright spine whose centre runs at col 150 + tilt * row, and
    beside it on the patient's right (image left) a faint vertical band ``cava_from_mm``-38 mm from it (a vena
    cava; from 12 mm it borders the lung field's medial edge, as the vena cava borders the mediastinum)."""
    rows, cols = np.mgrid[0:300, 0:300].astype(float)
    centre = 150 + tilt * rows
    image = np.full((300, 300), 0.6, np.float32)
    labels = np.zeros((300, 300), np.uint8)
    lungs = (rows > 40) & (rows < 260)
    labels[lungs & (cols < centre - 12) & (cols > 30)] = lf.RIGHT
    labels[lungs & (cols > centre + 12) & (cols < 270)] = lf.LEFT
    image[labels > 0] = 0.25
    image[np.abs(cols - centre) <= 12] = 0.85
    cava = (labels == lf.RIGHT) & (cols > centre - 38) & (cols < centre - cava_from_mm) & (rows < 120)
    image[cava] = 0.32
    return image, labels, cava, centre


@pytest.mark.parametrize("tilt", [0.0, 0.05])
def test_spine_centre_line_follows_a_tilted_spine(tilt):
    from XrayRibLungReconLib.lung_field_priors import spine_centre_line

    image, labels, _, centre = mediastinum_phantom(tilt)
    slope, intercept = spine_centre_line(image, labels, 1.0)
    assert slope == pytest.approx(tilt, abs=0.01) and intercept == pytest.approx(150, abs=1.5)
    assert spine_centre_line(image, np.where(labels == lf.LEFT, 0, labels).astype(np.uint8), 1.0) is None


def test_superior_mediastinum_prior_takes_off_the_vena_cava_only():
    from XrayRibLungReconLib.lung_field_priors import superior_mediastinum_prior

    image, labels, cava, centre = mediastinum_phantom(0.02)
    kept = superior_mediastinum_prior(image, labels, 1.0, 30.0, 15.0, 0.4, 0.05)
    cols, rows = np.arange(300)[None, :], np.arange(300)[:, None]
    near = cava & (cols > centre - 29) & (rows < 105)  # 15 mm from the band's end
    assert near.any() and not (kept[near] > 0).any()  # the faint band within 30 mm of the spine is taken off
    assert (kept[cava & (cols < centre - 31)] == lf.RIGHT).all()  # farther out it stays
    from scipy import ndimage

    dark = (labels > 0) & ~ndimage.binary_dilation(cava, iterations=3) & ~(np.abs(cols - centre) < 15)
    assert (kept[dark] == labels[dark]).all()  # dark lung stays, but for 3 mm at the band's and the spine's edges
    assert (kept[200:] == labels[200:]).all()  # below the superior mediastinum nothing changes
    off = superior_mediastinum_prior(image, labels, 1.0, 0.0, 0.0, 0.4, 0.05)
    assert np.array_equal(off, labels)


def test_superior_mediastinum_prior_keeps_a_bright_band_apart_from_the_mediastinum():
    """A faint band with dark lung between it and the mediastinum is a vessel, not the vena cava's shoulder."""
    from XrayRibLungReconLib.lung_field_priors import superior_mediastinum_prior

    image, labels, band, _ = mediastinum_phantom(0.02, cava_from_mm=20)
    kept = superior_mediastinum_prior(image, labels, 1.0, 45.0, 15.0, 0.4, 0.05)
    assert band.any() and (kept[band] == lf.RIGHT).all()


def test_superior_mediastinum_prior_compares_each_row_with_its_own_lung():
    """Bright apices raise the upper lung fields' median above the shoulder lower down: each row's own lung
    is the reference, so the shoulder is taken off on the darker rows too."""
    from XrayRibLungReconLib.lung_field_priors import superior_mediastinum_prior

    image, labels, cava, centre = mediastinum_phantom(0.0)
    rows, cols = np.mgrid[0:300, 0:300]
    apex_rows = (rows < 100) & (labels > 0)
    image[apex_rows] = 0.35  # apices brighter than the lung below them
    image[cava & (rows < 100)] = 0.39
    image[cava & (rows >= 100)] = 0.29  # 0.04 above its own row's lung (0.25), below the apices
    kept = superior_mediastinum_prior(image, labels, 1.0, 45.0, 15.0, 0.4, 0.05)
    lower_shoulder = cava & (rows >= 104) & (rows < 112) & (cols > centre - 36)  # 1-2 mm off its blurred ends
    assert lower_shoulder.any() and not (kept[lower_shoulder] > 0).any()
    assert (kept[apex_rows & ~cava & (np.abs(cols - centre) > 45)] == labels[apex_rows & ~cava
                                                                         & (np.abs(cols - centre) > 45)]).all()


def test_superior_mediastinum_prior_asks_its_own_evidence_on_the_left():
    """A faint band bordering the left lung's medial edge (0.07 above the lung: 12 % of the spine-lung contrast
    of 0.6) is taken off at an evidence share of 0.05 and kept at 0.2 (the aortic knob is a dense silhouette)."""
    from XrayRibLungReconLib.lung_field_priors import superior_mediastinum_prior

    image, labels, _, centre = mediastinum_phantom(0.0)
    rows, cols = np.mgrid[0:300, 0:300]
    band = (labels == lf.LEFT) & (cols < centre + 22) & (rows < 120)
    image[band] = 0.32
    same = superior_mediastinum_prior(image, labels, 1.0, 0.0, 25.0, 0.4, 0.05)
    stricter = superior_mediastinum_prior(image, labels, 1.0, 0.0, 25.0, 0.4, 0.05, left_evidence=0.2)
    inner = band & (cols < centre + 19) & (rows > 50) & (rows < 100)
    assert inner.any() and not (same[inner] > 0).any()
    assert (stricter[inner] == lf.LEFT).all()
    assert np.array_equal(stricter[labels == lf.RIGHT], labels[labels == lf.RIGHT])  # the right side is left alone


def test_upward_facing_border_below_the_apex_is_a_silhouette():
    """An up-facing point is the apex (ramp rule) only in the top ``apex_extent`` of the points' height; lower down
    (the lower edge of a notch or hilar vessel) it takes the silhouette rule ('medial'). Without rows: by normal
    only."""
    normals = np.array([[-1.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    rows = np.array([0.0, 80.0, 100.0, 50.0])
    assert list(lf.boundary_classes(normals, "right")) == ["up", "up", "down", "medial"]
    assert list(lf.boundary_classes(normals, "right", rows, 0.4)) == ["up", "medial", "down", "medial"]
    assert list(lf.boundary_classes(normals, "left", rows, 0.4)) == ["up", "medial", "down", "lateral"]


def test_rank_transform_ignores_the_contrast_curve():
    """Ranks in [0, 1], ties at their middle rank, and the same ranks for any increasing contrast curve."""
    image = np.random.default_rng(1).random((40, 50)).astype(np.float32)
    ranks = lf.rank_transform(image)
    assert ranks.min() == 0.0 and ranks.max() == pytest.approx(1.0)
    assert np.array_equal(np.argsort(ranks, axis=None), np.argsort(image, axis=None))
    for curve in (lambda x: x ** 2.0, lambda x: x ** 0.5, lambda x: np.log1p(9 * x)):
        assert np.allclose(lf.rank_transform(curve(image).astype(np.float32)), ranks, atol=1e-6)
    ties = lf.rank_transform(np.array([[0.0, 0.5, 0.5, 1.0]], np.float32))
    assert np.allclose(ties, [[0.0, 0.5, 0.5, 1.0]])


def test_segmentation_does_not_depend_on_the_display_gamma():
    """With the default rank transform, the phantom shown with display gamma 0.6 or 2.0 gives the same lung fields;
    on the scaled image alone (``equalize=False``) the gamma-2 fields differ."""
    radiograph, left, right = synthetic_pa(1.5)
    pixels = np.clip(radiograph.pixels / radiograph.pixels.max(), 0.0, 1.0)

    def shown(gamma):
        return Radiograph(1000 * pixels ** gamma, radiograph.spacing_mm, PA, "synthetic")

    base = lf.segment_lung_fields(shown(1.0)).labels
    for gamma in (0.6, 2.0):
        assert np.array_equal(lf.segment_lung_fields(shown(gamma)).labels, base)
    plain = lf.LungFieldParameters(equalize=False)
    assert not np.array_equal(lf.segment_lung_fields(shown(2.0), plain).labels,
                              lf.segment_lung_fields(shown(1.0), plain).labels)


def test_contours_are_discretized_every_half_rbar_from_the_top():
    radiograph, left, _ = synthetic_pa(1.0)
    result = lf.segment_lung_fields(radiograph)
    vertices = result.contours_px["left"]
    steps = np.hypot(*np.diff(np.vstack([vertices, vertices[:1]]), axis=0).T)
    assert np.median(steps) == pytest.approx(0.5 * result.rbar_px, rel=0.25)
    assert vertices[0, 0] == pytest.approx(vertices[:, 0].min(), abs=1.0)  # starts at the top-most point
    assert vertices[:, 1].mean() > radiograph.shape[1] / 2  # the patient's left lung is on the image's right


def test_the_paper_steps_one_by_one():
    radiograph, left, right = synthetic_pa(1.0, noise=0.0)
    image = lf.normalize_intensity(radiograph.pixels)
    threshold = lf.mean_threshold(image)
    seeds = lf.find_seeds(image, threshold, 160, 5)
    assert abs(seeds["spine"][1] - 165) < 3
    assert right[seeds["right"]] and left[seeds["left"]]
    lowered = lf.lower_threshold(image, threshold, seeds, 0.005)
    assert lowered <= threshold
    dark = lf.clear_border(image < lowered)
    assert not dark[0].any() and not dark[:, 0].any()
    labels = lf.two_largest_regions(lf.smooth_mask(dark, 3.0), seeds)
    assert set(np.unique(labels)) == {0, lf.LEFT, lf.RIGHT}


def test_profile_placement_rules():
    offsets = np.arange(-10, 10.5, 0.5)
    ramp = np.clip((offsets + 2) / 4, 0, 1) * 0.5 + 0.2  # lung 0.2 until -2, rises to 0.7 at +2
    assert lf.place_boundary(ramp, offsets, "lateral", 0.1, 0.001) == pytest.approx(2, abs=1)  # top of the ramp
    assert lf.place_boundary(ramp, offsets, "medial", 0.1, 0.001) == pytest.approx(-1.5, abs=1)  # first rise
    assert lf.place_boundary(np.full_like(offsets, 0.3), offsets, "up", 0.1, 0.001) is None  # no edge
    spiked = ramp.copy()
    spiked[-1] = 3.0  # a vertebra at the far end of the profile does not raise the outside level
    assert lf.place_boundary(spiked, offsets, "medial", 0.1, 0.001) == pytest.approx(-1.5, abs=1)


def test_lateral_and_blank_images_are_refused():
    radiograph, _, _ = synthetic_pa(1.0)
    lateral = Radiograph(radiograph.pixels, radiograph.spacing_mm, LATERAL, "lateral")
    with pytest.raises(XrayReconError, match="PA image"):
        lf.segment_lung_fields(lateral)
    flat = Radiograph(np.random.default_rng(0).normal(500, 1, (200, 200)), (1.0, 1.0), PA, "noise")
    with pytest.raises(XrayReconError):
        lf.segment_lung_fields(flat)


def test_inverted_image_is_refused():
    radiograph, _, _ = synthetic_pa(1.0)
    inverted = Radiograph(radiograph.pixels.max() - radiograph.pixels, radiograph.spacing_mm, PA, "inverted")
    with pytest.raises(XrayReconError):
        lf.segment_lung_fields(inverted)


def test_one_lung_only_is_refused():
    radiograph, left, right = synthetic_pa(1.0, noise=0.0)
    pixels = radiograph.pixels.copy()
    pixels[left] = 600  # the left lung is white (e.g. a full effusion)
    with pytest.raises(XrayReconError):
        lf.segment_lung_fields(Radiograph(pixels, radiograph.spacing_mm, PA, "one lung"))


def test_segment_lungs_command(tmp_path):
    radiograph, left, right = synthetic_pa(1.0)
    save_radiograph(tmp_path / "pa.nrrd", radiograph)
    out = tmp_path / "out"
    assert main(["--quiet", "segment-lungs", str(tmp_path / "pa.nrrd"), "--out", str(out)]) == 0
    mask = load_mask_png(out / "lung_mask_pa.png", radiograph.shape)
    assert scores.dice(mask, left | right) > 0.95
    contours = json.loads((out / "lung_contours.json").read_text())
    vertices_px = np.array(contours["contours"]["left"]["vertices_px"])
    vertices_mm = np.array(contours["contours"]["left"]["vertices_mm"])
    np.testing.assert_allclose(vertices_mm[:, 0], -(vertices_px[:, 1] + 0.5) * 1.0, atol=1e-2)  # R = -(j+.5)s
    np.testing.assert_allclose(vertices_mm[:, 2], -(vertices_px[:, 0] + 0.5) * 1.0, atol=1e-2)  # S = -(i+.5)s
    assert main(["--quiet", "segment-lungs", str(tmp_path / "missing.png"), "--out", str(out)]) == 2


@pytest.mark.reference_ct
def test_reference_pa_lung_fields_reach_the_papers_level(simulated_0p7):
    """On the simulated reference PA the pipeline beats the paper's reported accuracy (0.9428)."""
    from XrayRibLungReconLib.radiograph import load_radiograph

    pa = load_radiograph(simulated_0p7 / "pa.nrrd", PA)
    truth = load_mask_png(simulated_0p7 / "truth" / "lung_mask_pa.png", pa.shape)
    result = lf.segment_lung_fields(pa)
    assert scores.pixel_accuracy(result.mask, truth) > 0.9428
    assert scores.dice(result.mask, truth) > 0.85
    # regression guard (measured 0.978 / 0.937): refinement and notch closing each help here
    assert scores.pixel_accuracy(result.mask, truth) > 0.972 and scores.dice(result.mask, truth) > 0.925
    dice = {name: scores.dice(mask, truth) for name, mask in result.stages.items()}
    assert dice["closed"] >= dice["refined"] >= dice["discretized"]


def test_fine_images_are_segmented_at_the_working_spacing_and_mapped_back():
    radiograph, left, right = synthetic_pa(0.5)
    mapped = lf.segment_lung_fields(radiograph)  # segmented at 1 mm
    direct = lf.segment_lung_fields(radiograph, lf.LungFieldParameters(working_spacing_mm=None))
    assert mapped.labels.shape == radiograph.shape
    assert scores.dice(mapped.mask, direct.mask) > 0.97
    assert mapped.rbar_px == pytest.approx(direct.rbar_px, rel=1e-6)
    vertices = mapped.contours_px["left"]  # in the fine image's pixels
    from scipy import ndimage

    region = mapped.labels == lf.LEFT
    to_boundary = ndimage.distance_transform_edt(region) + ndimage.distance_transform_edt(~region)
    rows = np.clip(np.round(vertices[:, 0]).astype(int), 0, radiograph.shape[0] - 1)
    cols = np.clip(np.round(vertices[:, 1]).astype(int), 0, radiograph.shape[1] - 1)
    assert np.median(to_boundary[rows, cols]) <= 2.0  # the contour runs along the left lung's border


def test_an_image_without_spacing_is_scaled_from_its_height(tmp_path):
    from PIL import Image

    from XrayRibLungReconLib.radiograph import load_radiograph

    radiograph, left, right = synthetic_pa(0.4)  # 900 x 825 px, stored as a PNG without spacing
    pixels = radiograph.pixels
    Image.fromarray(np.uint8(255 * (pixels - pixels.min()) / (pixels.max() - pixels.min()))).save(tmp_path / "pa.png")
    png = load_radiograph(tmp_path / "pa.png", PA)
    assert png.spacing_mm == (1.0, 1.0) and any("no pixel spacing" in w for w in png.warnings)
    result = lf.segment_lung_fields(png)
    assert result.labels.shape == png.shape
    assert scores.dice(result.mask, left | right) > 0.93
    assert "image height" in result.rbar_source
    assert result.rbar_px == pytest.approx(png.shape[0] / lf.RIB_SPACINGS_PER_IMAGE_HEIGHT, rel=0.02)
    # an export's black band below the image is no part of the chest's height (a real CXR padded so: bob.med.tb)
    padded = np.pad(np.asarray(Image.open(tmp_path / "pa.png")), ((0, 200), (0, 0)))
    Image.fromarray(padded).save(tmp_path / "padded.png")
    banded = lf.segment_lung_fields(load_radiograph(tmp_path / "padded.png", PA))
    assert banded.rbar_px == pytest.approx(result.rbar_px, rel=0.01)
    assert scores.dice(banded.mask[:png.shape[0]], result.mask) > 0.99 and not banded.mask[png.shape[0]:].any()


SAMPLE = Path(__file__).resolve().parents[1] / "Resources" / "SampleData"


@pytest.mark.parametrize("variant", ["plain", "dark border", "text label", "contrast curve"])
def test_sample_pa_as_a_real_export(tmp_path, variant):
    """The sample PA exported like a public-dataset image: 8-bit JPEG, no spacing, and a dark
    border, a burned-in text label or another contrast curve."""
    from PIL import Image, ImageDraw

    from XrayRibLungReconLib.radiograph import load_radiograph

    pa = load_radiograph(SAMPLE / "XrayRibLungRecon-PA.nrrd", PA)
    truth = load_mask_png(SAMPLE / "truth" / "lung_mask_pa.png", pa.shape)
    pixels = (pa.pixels - pa.pixels.min()) / (pa.pixels.max() - pa.pixels.min())
    if variant == "contrast curve":
        pixels = pixels ** 0.6
    image = np.uint8(255 * pixels)
    if variant == "dark border":
        image[:15], image[-15:], image[:, :15], image[:, -15:] = 0, 0, 0, 0
    exported = Image.fromarray(image)
    if variant == "text label":
        ImageDraw.Draw(exported).rectangle([20, 20, 140, 45], fill=255)
    exported.save(tmp_path / "pa.jpg", quality=70)
    result = lf.segment_lung_fields(load_radiograph(tmp_path / "pa.jpg", PA))
    assert scores.pixel_accuracy(result.mask, truth) > 0.96
    assert scores.dice(result.mask, truth) > 0.89


@pytest.mark.parametrize("cut", [50, 90])
def test_apices_cut_off_by_the_top_edge_are_kept_with_a_warning(cut):
    """The sample PA with its top ``cut`` rows (35 / 63 mm) removed: the lungs reach the top edge, so step 3 found
    them joined to the border at every threshold ("cannot be separated from the outside of the body"). The top
    edge is then not taken as outside the body, and the fields match the truth below the cut."""
    from XrayRibLungReconLib.radiograph import load_radiograph

    pa = load_radiograph(SAMPLE / "XrayRibLungRecon-PA.nrrd", PA)
    pa.pixels = pa.pixels[cut:].copy()
    result = lf.segment_lung_fields(pa)
    truth = load_mask_png(SAMPLE / "truth" / "lung_mask_pa.png")[cut:]
    assert scores.dice(result.mask, truth) > 0.93
    assert any("apices are cut off" in w for w in result.warnings)
    assert result.mask[0].any()  # the fields run up to the edge


# --- the profiles stop at the image's border margin; holes are filled -------------------------

def test_profiles_stop_before_the_border_margin():
    """A profile running up into a bright band at the top edge is held flat from the margin on, both ways."""
    offsets = np.arange(-10.0, 10.5, 0.5)
    centre = int(np.argmin(np.abs(offsets)))
    points = np.stack([20.0 - offsets, np.full(offsets.size, 50.0)], axis=1)[None]  # upward from row 20
    profile = np.linspace(0.0, 1.0, offsets.size)[None]
    held = lf.stopped_at_border(profile, points, (100, 100), 12.0, centre)
    within = points[0, :, 0] >= 12.0
    np.testing.assert_array_equal(held[0, within], profile[0, within])  # rows 12 and below: as sampled
    assert np.all(held[0, ~within] == profile[0, within][-1])  # nearer the edge: the last value before it
    assert np.array_equal(lf.stopped_at_border(profile, points, (100, 100), 0.0, centre), profile)


def test_an_apex_below_a_bright_top_band_stays_below_it():
    """An apex that thins out over rows 70 to 50 (a gentle ramp) 40 px below a 10 px band with a sharp edge (as
    on a real CR): without the margin the apex rule takes the band's steeper edge for the lung's end."""
    pixels = np.full((200, 160), 0.8, np.float32)
    pixels[:10] = 1.0
    pixels[70:170, 30:70] = 0.3
    pixels[50:70, 30:70] = np.linspace(0.8, 0.3, 20)[:, None]
    lung = np.zeros(pixels.shape, bool)
    lung[60:170, 30:70] = True  # the first outline: halfway up the ramp
    kwargs = dict(spacing_px=2.0, length_px=55.0, sigma_px=1.0, rise_fraction=0.1, min_rise=0.001)
    free = lf.refine_by_profiles(pixels, lung, "right", **kwargs)
    kept = lf.refine_by_profiles(pixels, lung, "right", **kwargs, border_px=12.0)
    assert np.nonzero(free.any(axis=1))[0].min() < 20
    assert 45 <= np.nonzero(kept.any(axis=1))[0].min() <= 60


def test_fill_holes_fills_each_lung_and_keeps_the_rest():
    labels = np.zeros((30, 40), np.uint8)
    labels[5:25, 2:15], labels[5:25, 25:38] = lf.LEFT, lf.RIGHT
    labels[10:12, 6:8] = 0  # a hole in the left lung
    labels[0:3, 18:22] = 0
    filled = lf.fill_holes(labels)
    assert np.all(filled[10:12, 6:8] == lf.LEFT)
    assert np.array_equal(filled[:, 15:25], labels[:, 15:25])  # the gap between the lungs stays free


def test_a_lateral_image_given_as_the_pa_is_refused():
    """In a lateral view the spaces behind the sternum and behind the heart look like two dark lungs, but their tops
    lie 39 % of the taller one's height apart here (68 % with the exactly black air counted in the mean threshold;
    PA apices: 0-16 % on 70 simulated and perturbed images and a real CR)."""
    sample = Path(__file__).resolve().parents[1] / "Resources" / "SampleData" / "XrayRibLungRecon-Lateral.nrrd"
    from XrayRibLungReconLib.radiograph import load_radiograph

    lateral = load_radiograph(sample, PA)
    with pytest.raises(XrayReconError, match="not two lungs side by side"):
        lf.segment_lung_fields(lateral)


@pytest.mark.parametrize("pad", [40, 90])
def test_a_black_frame_around_the_image_is_left_out_of_the_mean_threshold(pad):
    """Padding added by an export (a uniform black frame) would draw the paper's mean threshold below the lungs and
    both seeds into the frame; it is left out of the mean (``uniform_frame``)."""
    radiograph, _, _ = synthetic_pa(1.5)
    base = lf.segment_lung_fields(radiograph).mask
    padded = Radiograph(np.pad(radiograph.pixels, pad, constant_values=float(radiograph.pixels.min())),
                        radiograph.spacing_mm, PA, "padded")
    mask = lf.segment_lung_fields(padded).mask
    assert scores.dice(mask[pad:-pad, pad:-pad], base) > 0.97 and not mask[:pad].any()


def test_uniform_frame_is_the_edge_rows_and_columns_at_the_darkest_value():
    pixels = np.full((400, 300), 10.0)
    pixels[60:360, 40:290] = np.random.default_rng(2).uniform(20, 200, (300, 250))
    pixels[100, 20] = 150.0  # a stray pixel (a quarter of a percent of its column) does not stop it
    frame = lf.uniform_frame(pixels)
    assert frame[:60].all() and frame[360:].all() and frame[:, :40].all() and frame[:, 290:].all()
    assert not frame[60:360, 40:290].any()
    assert not lf.uniform_frame(np.random.default_rng(3).uniform(0, 1, (50, 50))).any()
