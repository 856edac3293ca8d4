#-----------------------------------------------------------------------------
slicer_add_python_unittest(SCRIPT XrayRibLungReconModuleTest.py)
