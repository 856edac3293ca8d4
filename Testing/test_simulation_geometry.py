"""An independent implementation of the simulation geometry, checked against ``truth/``.

It resamples the reference CT's lung labels with SimpleITK straight into the image
frame defined in ``geometry.md`` (the CT's right-anterior-superior corner at the
frame origin, as ``meta.json`` records), projects them with ``any`` and compares with
the masks ``xrayriblungrecon simulate`` wrote.
"""

import json

import numpy as np
import pytest

from XrayRibLungReconLib import scores
from XrayRibLungReconLib.radiograph import load_mask_png

pytestmark = pytest.mark.reference_ct


def _independent_masks(labels_path, corner_ras, spacing, pa_shape, lateral_shape):
    import SimpleITK as sitk

    labels = sitk.ReadImage(str(labels_path))
    lung = sitk.BinaryThreshold(labels, 10, 14, 1, 0)  # the five lung lobes
    rows, cols, depth = pa_shape[0], pa_shape[1], lateral_shape[1]
    # Output grid: ITK axes x = column j (toward L), y = lateral column k (toward P), z = row i (toward F).
    # Frame RAS of voxel centre: R = -(j+.5)s, A = -(k+.5)s, S = -(i+.5)s; CT RAS = frame RAS + corner.
    # In LPS: L = -R, P = -A.
    origin_ras = np.array(corner_ras) + np.array([-0.5 * spacing, -0.5 * spacing, -0.5 * spacing])
    resampler = sitk.ResampleImageFilter()
    resampler.SetOutputOrigin((-origin_ras[0], -origin_ras[1], origin_ras[2]))
    resampler.SetOutputSpacing((spacing, spacing, spacing))
    resampler.SetOutputDirection((1, 0, 0, 0, 1, 0, 0, 0, -1))
    resampler.SetSize((cols, depth, rows))
    resampler.SetInterpolator(sitk.sitkNearestNeighbor)
    frame = sitk.GetArrayFromImage(resampler.Execute(lung)).astype(bool)  # [i, k, j]
    return frame.any(axis=1), frame.any(axis=2)


def test_truth_masks_match_an_independent_projection(simulated_0p7):
    out = simulated_0p7
    meta = json.loads((out / "meta.json").read_text())
    from XrayRibLungReconLib.reference_ct import fetch_reference_ct

    reference = fetch_reference_ct()
    spacing = meta["frame"]["spacing_mm"]
    pa_shape, lateral_shape = meta["frame"]["pa_shape"], meta["frame"]["lateral_shape"]
    pa_any, lateral_any = _independent_masks(reference.labels_path, meta["ct"]["corner_ras_mm"], spacing,
                                             pa_shape, lateral_shape)
    ours_pa = load_mask_png(out / "truth" / "lung_mask_pa_any.png", pa_shape)
    ours_lateral = load_mask_png(out / "truth" / "lung_mask_lateral_any.png", lateral_shape)
    assert scores.dice(ours_pa, pa_any) >= 0.98
    assert scores.dice(ours_lateral, lateral_any) >= 0.98
    # and the orientation: the heart side (patient's left) is on the image's right
    field = load_mask_png(out / "truth" / "lung_mask_pa.png", pa_shape)
    left = load_mask_png(out / "truth" / "lung_mask_pa_left.png", pa_shape)
    assert np.nonzero(left)[1].mean() > pa_shape[1] / 2
    assert field.sum() < ours_pa.sum()
