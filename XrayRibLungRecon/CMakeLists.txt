#-----------------------------------------------------------------------------
set(MODULE_NAME XrayRibLungRecon)

#-----------------------------------------------------------------------------
# Every file of the Lib package must be listed, or it is left out of the extension package.
set(MODULE_PYTHON_SCRIPTS
  ${MODULE_NAME}.py
  XrayRibLungReconLib/__init__.py
  XrayRibLungReconLib/errors.py
  XrayRibLungReconLib/geometry.py
  XrayRibLungReconLib/radiograph.py
  XrayRibLungReconLib/scores.py
  XrayRibLungReconLib/reference_ct.py
  XrayRibLungReconLib/simulation.py
  XrayRibLungReconLib/frame_volume.py
  XrayRibLungReconLib/points.py
  XrayRibLungReconLib/lung_fields.py
  XrayRibLungReconLib/lung_field_priors.py
  XrayRibLungReconLib/lateral_borders.py
  XrayRibLungReconLib/ribs.py
  XrayRibLungReconLib/cli.py
  XrayRibLungReconLib/mrml.py
  XrayRibLungReconLib/logic.py
  XrayRibLungReconLib/compat.py
  XrayRibLungReconLib/headless.py
  XrayRibLungReconLib/chest_size.py
  XrayRibLungReconLib/rib_segmentation.py
  XrayRibLungReconLib/lateral_border_points.py
  XrayRibLungReconLib/lateral_lung_field.py
  XrayRibLungReconLib/rib_cage.py
  XrayRibLungReconLib/lungs3d.py
  XrayRibLungReconLib/volume_recon.py
  XrayRibLungReconLib/view_alignment.py
  XrayRibLungReconLib/pipeline.py
  XrayRibLungReconLib/metrics.py
  XrayRibLungReconLib/render.py
  XrayRibLungReconLib/report.py
  XrayRibLungReconLib/scene.py
  )

set(MODULE_PYTHON_RESOURCES
  Resources/Icons/${MODULE_NAME}.png
  Resources/UI/${MODULE_NAME}.ui
  Resources/requirements.txt
  )

#-----------------------------------------------------------------------------
slicerMacroBuildScriptedModule(
  NAME ${MODULE_NAME}
  SCRIPTS ${MODULE_PYTHON_SCRIPTS}
  RESOURCES ${MODULE_PYTHON_RESOURCES}
  WITH_GENERIC_TESTS
  )

#-----------------------------------------------------------------------------
if(BUILD_TESTING)

  # Register the unittest subclass in the main script as a ctest.
  # Note that the test will also be available at runtime.
  slicer_add_python_unittest(SCRIPT ${MODULE_NAME}.py)

  # Additional build-time testing
  add_subdirectory(Testing)
endif()
