#-----------------------------------------------------------------------------
set(MODULE_NAME XrayRibLungRecon)

#-----------------------------------------------------------------------------
# Every file of the Lib package must be listed, or it is left out of the extension package.
set(MODULE_PYTHON_SCRIPTS
  ${MODULE_NAME}.py
  ${MODULE_NAME}Lib/__init__.py
  ${MODULE_NAME}Lib/errors.py
  ${MODULE_NAME}Lib/geometry.py
  ${MODULE_NAME}Lib/radiograph.py
  ${MODULE_NAME}Lib/scores.py
  ${MODULE_NAME}Lib/reference_ct.py
  ${MODULE_NAME}Lib/simulation.py
  ${MODULE_NAME}Lib/frame_volume.py
  ${MODULE_NAME}Lib/points.py
  ${MODULE_NAME}Lib/lung_fields.py
  ${MODULE_NAME}Lib/lateral_borders.py
  ${MODULE_NAME}Lib/ribs.py
  ${MODULE_NAME}Lib/cli.py
  ${MODULE_NAME}Lib/mrml.py
  ${MODULE_NAME}Lib/logic.py
  ${MODULE_NAME}Lib/compat.py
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
