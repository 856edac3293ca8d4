"""The CMake files ship every Lib file and every resource (a file missing from
MODULE_PYTHON_SCRIPTS is silently left out of the extension package)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODULE_DIR = ROOT / "XrayRibLungRecon"
LIB_DIR = MODULE_DIR / "XrayRibLungReconLib"


def cmake_list(cmake_file: Path, variable: str) -> list[str]:
    """Entries of ``set(<variable> ...)`` with ``${MODULE_NAME}`` expanded."""
    text = re.sub(r"#[^\n]*", "", cmake_file.read_text())
    module_name = re.search(r"set\(\s*MODULE_NAME\s+(\S+?)\s*\)", text).group(1)
    match = re.search(rf"set\(\s*{variable}\s+(.*?)\)", text, re.S)
    assert match, f"{cmake_file} has no set({variable} ...)"
    return [entry.replace("${MODULE_NAME}", module_name) for entry in match.group(1).split()]


def test_every_lib_file_is_listed_in_module_python_scripts():
    listed = set(cmake_list(MODULE_DIR / "CMakeLists.txt", "MODULE_PYTHON_SCRIPTS"))
    on_disk = {path.relative_to(MODULE_DIR).as_posix() for path in LIB_DIR.glob("*.py")}
    assert "XrayRibLungRecon.py" in listed
    assert "XrayRibLungReconLib/__init__.py" in on_disk
    missing = sorted(on_disk - listed)
    assert not missing, f"add to MODULE_PYTHON_SCRIPTS in XrayRibLungRecon/CMakeLists.txt: {missing}"


def test_every_listed_script_exists():
    listed = cmake_list(MODULE_DIR / "CMakeLists.txt", "MODULE_PYTHON_SCRIPTS")
    assert len(listed) == len(set(listed)), "MODULE_PYTHON_SCRIPTS lists a file twice"
    absent = [entry for entry in listed if not (MODULE_DIR / entry).is_file()]
    assert not absent, f"listed in MODULE_PYTHON_SCRIPTS but not found: {absent}"


def test_every_listed_resource_exists():
    listed = cmake_list(MODULE_DIR / "CMakeLists.txt", "MODULE_PYTHON_RESOURCES")
    assert {"Resources/Icons/XrayRibLungRecon.png", "Resources/UI/XrayRibLungRecon.ui",
            "Resources/requirements.txt"} <= set(listed)
    absent = [entry for entry in listed if not (MODULE_DIR / entry).is_file()]
    assert not absent, f"listed in MODULE_PYTHON_RESOURCES but not found: {absent}"


def test_module_cmake_registers_tests():
    text = (MODULE_DIR / "CMakeLists.txt").read_text()
    assert "WITH_GENERIC_TESTS" in text
    assert re.search(r"slicer_add_python_unittest\(\s*SCRIPT\s+\$\{MODULE_NAME\}\.py\s*\)", text)
    assert "add_subdirectory(Testing)" in text
    assert "add_subdirectory(Python)" in (MODULE_DIR / "Testing" / "CMakeLists.txt").read_text()
    python_cmake = (MODULE_DIR / "Testing" / "Python" / "CMakeLists.txt").read_text()
    scripts = re.findall(r"slicer_add_python_unittest\(\s*SCRIPT\s+(\S+?)\s*\)", python_cmake)
    assert scripts == ["XrayRibLungReconModuleTest.py"]
    for script in scripts:
        assert (MODULE_DIR / "Testing" / "Python" / script).is_file()


def test_extension_cmake_metadata():
    text = (ROOT / "CMakeLists.txt").read_text()
    assert re.search(r"^project\(XrayRibLungRecon\)", text, re.M)
    fields = dict(re.findall(r'set\((EXTENSION_\w+)\s+"([^"]*)"\)', text))
    assert fields["EXTENSION_HOMEPAGE"] == "https://github.com/xrayriblungrecon/SlicerXrayRibLungRecon"
    assert fields["EXTENSION_CATEGORY"] == "Chest Imaging Platform"
    assert fields["EXTENSION_DEPENDS"] == "NA"
    assert 20 < len(fields["EXTENSION_DESCRIPTION"]) < 400
    raw = "https://raw.githubusercontent.com/xrayriblungrecon/SlicerXrayRibLungRecon/main/"
    for key, path in (("EXTENSION_ICONURL", "Resources/XrayRibLungRecon.png"),
                      ("EXTENSION_SCREENSHOTURLS", "Resources/Screenshot.png")):
        assert fields[key] == raw + path
    assert (ROOT / "Resources" / "XrayRibLungRecon.png").is_file()
    lines = [line.strip() for line in text.splitlines()]
    assert lines.index("add_subdirectory(XrayRibLungRecon)") < lines.index("## NEXT_MODULE")
    assert [line for line in lines if line][-2:] == [
        "include(${Slicer_EXTENSION_GENERATE_CONFIG})", "include(${Slicer_EXTENSION_CPACK})"]


@pytest.mark.parametrize("icon", ["XrayRibLungRecon/Resources/Icons/XrayRibLungRecon.png",
                                  "Resources/XrayRibLungRecon.png"])
def test_icons_are_128_px(icon):
    from PIL import Image

    with Image.open(ROOT / icon) as image:
        assert image.format == "PNG"
        assert image.size == (128, 128)


def test_requirements_list_scikit_image_with_a_lower_bound():
    lines = [line.strip() for line in (MODULE_DIR / "Resources" / "requirements.txt").read_text().splitlines()
             if line.strip() and not line.startswith("#")]
    assert "scikit-image>=0.21" in lines
    assert not any("==" in line for line in lines), "use >= bounds, not pins"
