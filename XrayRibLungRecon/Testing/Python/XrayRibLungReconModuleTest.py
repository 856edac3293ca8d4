"""In-Slicer tests of the XrayRibLungRecon module on synthetic data (no network).

Registered with ``slicer_add_python_unittest``; run inside 3D Slicer, e.g.::

    Slicer --no-splash --testing --additional-module-paths XrayRibLungRecon \\
      --python-code "import slicer.testing; slicer.testing.runUnitTest(['XrayRibLungRecon/Testing/Python'], \\
      'XrayRibLungReconModuleTest')"

The headless pytest suite in the repository's top-level ``Testing/`` covers the
same logic with slicer-core; these tests add what needs the real application:
module discovery, the widget, its parameter node binding and the Apply button.
"""

import json
import os
import unittest

import numpy as np
import SimpleITK as sitk
import slicer
import vtk


def _ijkToRas(volumeNode):
    matrix = vtk.vtkMatrix4x4()
    volumeNode.GetIJKToRASMatrix(matrix)
    return slicer.util.arrayFromVTKMatrix(matrix)


def _syntheticRadiograph(rows, cols, seed):
    """A chest-like test image: dark lung fields, bright horizontal 'ribs', noise."""
    rng = np.random.default_rng(seed)
    r, c = np.mgrid[0:rows, 0:cols]
    image = 200.0 + 20.0 * rng.random((rows, cols))
    lungs = ((r - rows * 0.5) / (rows * 0.35)) ** 2 + ((np.abs(c - cols * 0.5) - cols * 0.2) / (cols * 0.15)) ** 2 < 1
    image[lungs] -= 120.0
    image[(r % 12) < 3] += 60.0
    return image.astype(np.float32)


def _writeNrrd(path, pixels, spacingRowColMm):
    image = sitk.GetImageFromArray(pixels)
    image.SetSpacing((float(spacingRowColMm[1]), float(spacingRowColMm[0])))  # ITK: (x = columns, y = rows)
    sitk.WriteImage(image, path)


class XrayRibLungReconModuleTest(unittest.TestCase):
    def setUp(self):
        slicer.mrmlScene.Clear()
        self.tempDir = os.path.join(slicer.app.temporaryPath, "XrayRibLungReconModuleTest")
        os.makedirs(self.tempDir, exist_ok=True)

    def test_moduleIsRegistered(self):
        self.assertTrue(hasattr(slicer.modules, "xrayriblungrecon"))
        self.assertIn("XrayRibLungRecon", slicer.selfTests)

    def test_loadRadiographPairThroughLogic(self):
        """A PA (0.4 mm) and a lateral (0.5 mm) NRRD file land in a 0.5 mm image frame."""
        from XrayRibLungReconLib.geometry import ImageFrame
        from XrayRibLungReconLib.logic import FRAME_ATTRIBUTE, XrayRibLungReconLogic

        paPath = os.path.join(self.tempDir, "pa.nrrd")
        lateralPath = os.path.join(self.tempDir, "lateral.nrrd")
        _writeNrrd(paPath, _syntheticRadiograph(150, 125, 1), (0.4, 0.4))
        _writeNrrd(lateralPath, _syntheticRadiograph(120, 100, 2), (0.5, 0.5))

        logic = XrayRibLungReconLogic()
        progress = []
        logic.progressCallback = lambda fraction, message: progress.append(fraction)
        paNode, lateralNode, frame = logic.loadRadiographPair(paPath, lateralPath, lateralOffsetMm=-3.0)

        self.assertAlmostEqual(frame.spacing_mm, 0.5)
        self.assertEqual(tuple(frame.pa_shape), (120, 100))  # 150 x 0.4 / 0.5, 125 x 0.4 / 0.5
        self.assertEqual(tuple(frame.lateral_shape), (120, 100))
        self.assertEqual(progress[-1], 1.0)
        np.testing.assert_allclose(_ijkToRas(paNode), frame.pa_ijk_to_ras(), atol=1e-9)
        np.testing.assert_allclose(_ijkToRas(lateralNode), frame.lateral_ijk_to_ras(), atol=1e-9)
        self.assertEqual(ImageFrame.from_dict(json.loads(paNode.GetAttribute(FRAME_ATTRIBUTE))), frame)
        self.assertEqual(ImageFrame.from_dict(json.loads(lateralNode.GetAttribute(FRAME_ATTRIBUTE))), frame)

        # The PA lies in the coronal plane A = -(lateral width / 2), the lateral in the sagittal plane
        # R = -(PA width / 2); the lateral is 3 mm lower (offset -3 mm).
        paCorner = _ijkToRas(paNode) @ np.array([0, 0, 0, 1.0])
        lateralCorner = _ijkToRas(lateralNode) @ np.array([0, 0, 0, 1.0])
        np.testing.assert_allclose(paCorner[:3], [-0.25, -25.0, -0.25], atol=1e-9)
        np.testing.assert_allclose(lateralCorner[:3], [-25.0, -0.25, -3.25], atol=1e-9)

    def test_widgetPlacesSelectedVolumes(self):
        """Select two volumes in the widget, click the button, check the placement."""
        paNode = slicer.util.addVolumeFromArray(_syntheticRadiograph(100, 90, 3)[np.newaxis],
                                                np.diag([0.6, 0.6, 0.6, 1.0]), name="WidgetPA")
        lateralNode = slicer.util.addVolumeFromArray(_syntheticRadiograph(140, 150, 4)[np.newaxis],
                                                     np.diag([0.3, 0.3, 0.3, 1.0]), name="WidgetLateral")
        slicer.util.selectModule("XrayRibLungRecon")
        widget = slicer.util.getModuleWidget("XrayRibLungRecon")
        parameterNode = widget._parameterNode
        parameterNode.paVolume = paNode
        parameterNode.lateralVolume = None
        self.assertFalse(widget.ui.applyButton.enabled)  # a single view is not enough
        parameterNode.lateralVolume = paNode
        self.assertFalse(widget.ui.applyButton.enabled)  # the same volume twice
        parameterNode.lateralVolume = lateralNode
        parameterNode.lateralOffsetMm = 2.0
        self.assertTrue(widget.ui.applyButton.enabled)
        self.assertIs(widget.ui.lateralVolumeSelector.currentNode(), lateralNode)

        widget.ui.applyButton.click()
        slicer.app.processEvents()

        from XrayRibLungReconLib.logic import XrayRibLungReconLogic

        frame = XrayRibLungReconLogic.imageFrameFromNode(paNode)
        self.assertIsNotNone(frame)
        self.assertAlmostEqual(frame.spacing_mm, 0.6)  # the coarser of 0.6 and 0.3
        self.assertAlmostEqual(frame.lateral_offset_mm, 2.0)
        self.assertEqual(tuple(frame.lateral_shape), (70, 75))  # 140 x 0.3 / 0.6, 150 x 0.3 / 0.6
        np.testing.assert_allclose(_ijkToRas(paNode), frame.pa_ijk_to_ras(), atol=1e-9)
        placedLateral = parameterNode.lateralVolume  # resampled: a new node, the user's one is kept
        self.assertIsNot(placedLateral, lateralNode)
        self.assertEqual(slicer.util.arrayFromVolume(lateralNode).shape, (1, 140, 150))
        np.testing.assert_allclose(_ijkToRas(placedLateral), frame.lateral_ijk_to_ras(), atol=1e-9)
        self.assertEqual(slicer.util.arrayFromVolume(placedLateral).shape, (1, 70, 75))
        self.assertTrue(widget.ui.applyButton.enabled)
        self.assertEqual(widget.ui.applyButton.text, "Place in image frame")

    def test_inModuleSelfTest(self):
        """The short test in XrayRibLungRecon.py passes too."""
        slicer.selfTests["XrayRibLungRecon"](msec=0)
