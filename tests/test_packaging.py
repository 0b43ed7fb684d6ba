"""The wheel installs one top-level name, `reccodec`, with formats/ and cli/ inside it."""

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), str(ROOT)],
        check=True,
        capture_output=True,
    )
    return next(out.glob("reccodec-*.whl"))


def test_single_top_level_name(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith((".dist-info", ".data"))}
    assert tops == {"reccodec"}
    assert "reccodec/formats/__init__.py" in names
    assert "reccodec/cli/__init__.py" in names
    assert not any(n.startswith(("formats/", "cli/", "tests/")) for n in names)


def test_every_subpackage_ships(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for init in (ROOT / "reccodec").rglob("__init__.py"):
        rel = init.relative_to(ROOT).as_posix()
        assert rel in names, f"{rel} missing from the wheel (pyproject packages list)"
        for mod in init.parent.glob("*.py"):
            assert mod.relative_to(ROOT).as_posix() in names
    assert any(n.startswith("reccodec/weights/") and n.endswith(".npz") for n in names)


def test_console_script_declared(wheel):
    z = zipfile.ZipFile(wheel)
    ep = next(n for n in z.namelist() if n.endswith("entry_points.txt"))
    assert "reccodec = reccodec.cli:main" in z.read(ep).decode()
