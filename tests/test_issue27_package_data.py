"""Issue 27 follow-up: the NeXus application definition that ``app.session.nxcheck`` reads is
package data (``app/session/NXmicrobrdf.nxdl.xml``, read with importlib.resources), so an
installed wheel finds it; ``docs/NXmicrobrdf.nxdl.xml`` is its documented copy."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from app.session.nxcheck import NXDL

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("app", "common", "drivers", "estimation", "calibration", "config")


def test_the_documented_copy_is_the_packaged_definition():
    assert NXDL.is_file()
    assert (ROOT / "docs" / "NXmicrobrdf.nxdl.xml").read_bytes() == NXDL.read_bytes()


@pytest.mark.slow
def test_the_built_package_finds_its_definition(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    skip = shutil.ignore_patterns("__pycache__", "*.pyc")
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, src / pkg, ignore=skip)
    # what a wheel holds: setuptools' build_py copies the packages and their package data
    # (a wheel is that folder zipped; the venv's setuptools may lack bdist_wheel)
    site = tmp_path / "site"
    r = subprocess.run(
        [sys.executable, "-c", "from setuptools import setup; setup()", "-q", "build_py",
         "--build-lib", str(site)],
        cwd=src, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert (site / "app" / "session" / "NXmicrobrdf.nxdl.xml").is_file()
    assert not (site / "docs").exists()
    # from the built packages alone (no checkout, no docs/ folder beside it)
    code = (
        "import app.session.nxcheck as n, sys; "
        "assert n.__file__.startswith(sys.argv[1]), n.__file__; "
        "print(n.NXDL.is_file(), n.NXDL.read_bytes()[:5])"
    )
    r = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "site")], cwd=tmp_path,
        env={"PYTHONPATH": str(tmp_path / "site"), "PATH": "/usr/bin:/bin"},
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "True b'<?xml'", r.stdout
