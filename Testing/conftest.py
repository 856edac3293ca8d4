"""Shared pytest fixtures.

``mrml_scene``: a fresh MRML scene with the module logics (volumes, colours,
models, markups, segmentations, volume rendering), installed as
``slicer.mrmlScene`` for the duration of one test (see ``XrayRibLungReconLib/headless.py``).
Tests that use it are skipped, with the reason, when the ``slicer-core`` wheel
cannot be imported.
"""

from __future__ import annotations

import os
import sys

import pytest

pytest_plugins = ("sim_fixtures", "slicer_app_stubs")

TESTING_DIR = os.path.dirname(os.path.abspath(__file__))
if TESTING_DIR not in sys.path:
    sys.path.insert(0, TESTING_DIR)


@pytest.fixture
def headless_slicer(tmp_path):
    """A fresh ``HeadlessScene`` (scene + module logics) installed as ``slicer.mrmlScene`` (removed afterwards)."""
    try:
        import slicer  # noqa: F401  (slicer-core wheel)
    except ImportError as exc:
        pytest.skip(f"slicer-core is not importable ({exc}); install it with: pip install -e '.[test]'")
    from XrayRibLungReconLib.headless import HeadlessScene

    harness = HeadlessScene(cache_dir=tmp_path / "slicer-cache").install()
    try:
        yield harness
    finally:
        harness.close()


@pytest.fixture
def mrml_scene(headless_slicer):
    """A fresh ``vtkMRMLScene`` installed as ``slicer.mrmlScene`` (removed afterwards)."""
    return headless_slicer.scene
