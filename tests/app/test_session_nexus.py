"""A fresh session as other tools see it: Debian 12's HDF5 1.10 tools (h5dump, h5stat), silx (a
generic NeXus viewer: its default plot is the V map), and the application definition
docs/NXmicrobrdf.nxdl.xml (app/session/nxcheck.py)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from app.session.nxcheck import NXDL, check_file
from estimation.csvio import read_profile

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "tests" / "app" / "data" / "two-facets.csv"  # the profile in the beam
FORMAT1 = Path(__file__).parent / "data" / "session-format1.h5"
H5DUMP = shutil.which("h5dump")
H5STAT = shutil.which("h5stat")
NO_TOOLS = "h5dump/h5stat (Debian package hdf5-tools) not installed: scripts/ensure-system-deps.sh"


def _cli(env: dict[str, str], *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "app", *args],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip


@pytest.fixture(scope="module")
def fresh(tmp_path_factory) -> dict:
    """A session of the simulated instrument at 20 deg, and the same calibrated afterwards
    (written again by the session rewriter)."""
    tmp = tmp_path_factory.mktemp("nexus")
    env = {**os.environ, "MICROBRDF_DATA_DIR": str(tmp / "data")}
    out = tmp / "s.h5"
    # a two-facet sample: its live estimate at 20 deg is a quick join search (the bundled
    # sample's takes ~20 s of annealing); the file's layout is what these tests read
    r = _cli(env, "acquire", "--simulated", "--step-deg", "20", "--sample", str(SAMPLE),
             "--out", str(out), "--no-progress")  # fmt: skip
    assert r.returncode == 0, r.stderr
    again = tmp / "again.h5"
    shutil.copy(out, again)
    r = _cli(env, "session", "calibrate", str(again), "--from", str(tmp / "data" / "calibrations"))
    assert r.returncode == 0, r.stderr
    return {"session": out, "rewritten": again}


@pytest.mark.skipif(H5DUMP is None or H5STAT is None, reason=NO_TOOLS)
@pytest.mark.parametrize("which", ["session", "rewritten"])
def test_debian_hdf5_110_tools_read_a_fresh_session(fresh, which):
    path = fresh[which]
    r = subprocess.run([H5DUMP, "-H", str(path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert 'GROUP "V_map"' in r.stdout and 'DATASET "signal"' in r.stdout
    r = subprocess.run([H5DUMP, "-d", "/entry/V_map/phi_i", str(path)], capture_output=True,
                       text=True, timeout=60)  # fmt: skip
    assert r.returncode == 0 and "20, 40, 60" in r.stdout
    r = subprocess.run([H5STAT, str(path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "File information" in r.stdout


@pytest.mark.skipif(H5DUMP is None, reason=NO_TOOLS)
def test_format1_is_what_they_could_not_read():
    """The defect: format 1 (libver latest with HDF5 2.0) stops Debian 12's h5dump."""
    r = subprocess.run([H5DUMP, "-H", str(FORMAT1)], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0


def test_conforms_to_the_application_definition(fresh):
    for path in fresh.values():
        assert check_file(path) == []
    with h5py.File(fresh["session"], "r") as f:
        assert f["entry/definition"][()].decode() == "NXmicrobrdf"
    problems = check_file(FORMAT1)
    assert "/entry: no application definition (/entry/definition)" in problems


def test_checker_catches_what_breaks_the_definition(fresh, tmp_path):
    bad = tmp_path / "bad.h5"
    shutil.copy(fresh["session"], bad)
    with h5py.File(bad, "r+") as f:
        del f["entry/data/signal"].attrs["units"]
        f["entry/V_map"].attrs["axes"] = ["phi_i", "phi_r"]
        f["entry/instrument/detector/acceptance_angle"].attrs["units"] = "A"
        del f["entry/instrument/tilt"]
    problems = check_file(bad)
    assert "/entry/data/signal: no units attribute (NX_CURRENT)" in problems
    assert "/entry/V_map: @axes has 2 entries for a 3-D signal" in problems
    assert "/entry/instrument/detector/acceptance_angle: units 'A' are not NX_ANGLE" in problems
    assert "/entry/instrument/tilt: missing (NXpositioner)" in problems
    r = subprocess.run([sys.executable, "-m", "app.session.nxcheck", str(bad)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 1 and "no units attribute" in r.stdout
    assert NXDL.is_file()


def test_silx_opens_it_and_its_default_plot_is_the_v_map(fresh):
    silx_io = pytest.importorskip("silx.io")
    from silx.io.nxdata import get_default

    with silx_io.open(str(fresh["session"])) as f:
        nxd = get_default(f)
        assert nxd is not None and nxd.is_valid
        assert nxd.group.name == "/entry/V_map" and nxd.signal.name == "/entry/V_map/V"
        assert nxd.signal_is_3d and nxd.interpretation == "image"
        assert nxd.axes_dataset_names == ["theta", "phi_i", "phi_r"]
        V = nxd.signal[()]
        assert V.shape == (1, 8, 8) and np.isfinite(V).sum() == 28 and np.nanmax(V) > 0
        assert nxd.signal.attrs["units"] == "1"
        np.testing.assert_array_equal(nxd.axes[2][()], 20.0 * np.arange(1, 9))
        raw = get_default(f["entry/data"])  # the raw readings are their own NXdata
        assert raw.signal.name == "/entry/data/signal" and raw.signal.attrs["units"] == "A"


def test_units_everywhere_and_true_descriptions(fresh):
    missing = []

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset) and obj.dtype.kind in "iuf":
            if "units" not in obj.attrs and not name.startswith("entry/calibration/"):
                missing.append(name)

    with h5py.File(fresh["session"], "r") as f:
        f.visititems(visit)
        assert missing == []
        for k in ("V", "brdf"):
            desc = f[f"entry/data/{k}"].attrs["description"]
            assert "NaN" not in desc and "calibration/reference" in desc
        assert "reference" in f["entry/V_map/V"].attrs["description"]


def test_instrument_and_sample_by_the_book(fresh):
    with h5py.File(fresh["session"], "r") as f:
        inst = f["entry/instrument"]
        assert inst["source"].attrs["NX_class"] == "NXsource"
        assert inst["source/probe"][()].decode() == "visible light"
        det = inst["detector"]
        assert det.attrs["NX_class"] == "NXdetector"
        assert det["nplc"][()] == 1.0 and det["count_time"][()] == pytest.approx(0.02)
        acc = det["acceptance_angle"]
        assert acc[()] == 20.0 and acc.attrs["units"] == "deg"
        assert det["range_mode"][()].decode() == "auto"
        for arm in ("light_arm", "detector_arm", "tilt"):
            assert inst[arm].attrs["NX_class"] == "NXpositioner"
            assert inst[f"{arm}/zero_offset"][()] == 90.0
        assert inst["light_arm/soft_limit_min"][()] == 5.0
        assert inst["light_arm/soft_limit_max"][()] == 175.0
        assert "[goniometer.axes.light]" in inst["config"][()].decode()  # the TOML beside
        prof = f["entry/sample/profile"]
        assert prof.attrs["file_name"] == SAMPLE.name
        ref = read_profile(SAMPLE)
        np.testing.assert_array_equal(prof["x"][()], ref.x)
        np.testing.assert_array_equal(prof["z"][()], ref.z)
        assert "/" not in str(f["entry/sample/profile"].attrs["file_name"])  # no machine path
