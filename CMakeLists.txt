cmake_minimum_required(VERSION 3.28.0...3.28.0)

project(XrayRibLungRecon)

#-----------------------------------------------------------------------------
# Extension meta-information
set(EXTENSION_HOMEPAGE "https://github.com/xrayriblungrecon/SlicerXrayRibLungRecon")
set(EXTENSION_CATEGORY "Chest Imaging Platform")
set(EXTENSION_CONTRIBUTORS "XrayRibLungRecon developers")
set(EXTENSION_DESCRIPTION "Patient-specific 3D models of the rib cage and the lungs from one PA and one lateral chest radiograph, following the knowledge-assisted method of Koehler and Wischgoll (IEEE CG&A 2010).")
set(EXTENSION_ICONURL "https://raw.githubusercontent.com/xrayriblungrecon/SlicerXrayRibLungRecon/main/Resources/XrayRibLungRecon.png")
set(EXTENSION_SCREENSHOTURLS "https://raw.githubusercontent.com/xrayriblungrecon/SlicerXrayRibLungRecon/main/Resources/Screenshot.png")
set(EXTENSION_DEPENDS "NA") # Specified as a list or "NA" if no dependencies

#-----------------------------------------------------------------------------
# Extension dependencies
find_package(Slicer REQUIRED)
include(${Slicer_USE_FILE})

#-----------------------------------------------------------------------------
# Extension modules
add_subdirectory(XrayRibLungRecon)
## NEXT_MODULE

#-----------------------------------------------------------------------------
include(${Slicer_EXTENSION_GENERATE_CONFIG})
include(${Slicer_EXTENSION_CPACK})
