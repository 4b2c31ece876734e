"""``microbrdf calibrate`` on hardware without an operator at a terminal: the real command line
against `microbrdf sim serve` (the emulated devices on their real wire protocols), stdin closed.
Every question has a flag that answers it; a closed stdin is one line naming it, exit 2."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from app.cli import main
from tests.app.test_simserve import ROOT, Server, _env


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = Server(tmp_path_factory.mktemp("sim"))
    yield s
    s.stop()


def calibrate(tmp, server, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "app", "calibrate", *args, "--config", server.info["config"],
         "--store", str(tmp / "store")],
        cwd=ROOT, env=_env(tmp), capture_output=True, text=True, timeout=120,
        stdin=subprocess.DEVNULL,
    )  # fmt: skip


def test_closed_stdin_is_one_line_naming_the_flag(tmp_path, server):
    r = calibrate(tmp_path, server, "reference", "--acceptance-deg", "10")
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and "EOFError" not in r.stderr
    last = r.stderr.strip().splitlines()
    assert len(last) == 1, r.stderr
    assert "standard input is closed" in last[0] and "--standard-in-place" in last[0]


def test_flag_answers_the_question(tmp_path, server):
    r = calibrate(tmp_path, server, "reference", "--acceptance-deg", "10", "--standard-in-place")
    assert r.returncode == 0, r.stderr
    assert "place the diffuse standard" in r.stdout and "in place (--standard-in-place)" in r.stdout
    assert "saved " in r.stdout


def test_missing_acceptance_names_the_flag(tmp_path, server):
    r = calibrate(tmp_path, server, "reference", "--yes")
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("microbrdf: --acceptance-deg:")
    assert "acceptance_deg" not in r.stderr


@pytest.mark.parametrize(
    ("args", "flag"),
    [
        (["--acceptance-deg", "-1"], "--acceptance-deg"),
        (["--mirror-reflectance", "2"], "--mirror-reflectance"),
        (["--u-rho", "-0.1"], "--u-rho"),
    ],
)
def test_bad_values_name_the_flag(tmp_path, capsys, args, flag):
    rc = main(["calibrate", "reference", "--simulated", "--store", str(tmp_path), *args])
    assert rc == 2
    assert capsys.readouterr().err.startswith(f"microbrdf: {flag}:")


def test_hardware_session_without_reference_then_calibrated(tmp_path, server):
    """The dead end of issue 17: `acquire --config` with no reference stored says how to go on,
    `info` names the missing reference, and `session calibrate` makes the session estimable."""
    import json

    from app.session import read_session

    env = {**_env(tmp_path), "MICROBRDF_DATA_DIR": str(tmp_path / "empty")}
    out = tmp_path / "s.h5"

    def cli(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "app", *args], cwd=ROOT, env=env,
                              capture_output=True, text=True, timeout=120)  # fmt: skip

    r = cli("acquire", "--config", server.info["config"], "--step-deg", "20", "--out", str(out),
            "--no-progress")  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert f"afterwards: `microbrdf session calibrate {out}`" in r.stdout
    info = json.loads(cli("info", str(out), "--json").stdout)
    assert info["calibration_missing"] == ["dark", "reference"]
    assert cli("estimate", str(out), "--out", str(tmp_path / "e.csv")).returncode == 2
    # a reference taken at the step's acceptance (here on the simulated instrument)
    store = tmp_path / "store"
    assert main(["calibrate", "reference", "--simulated", "--acceptance-deg", "20",
                 "--store", str(store)]) == 0  # fmt: skip
    ref = next(store.rglob("reference_*.json"))
    r = cli("session", "calibrate", str(out), "--reference", str(ref))
    assert r.returncode == 0, r.stderr
    s = read_session(out)
    ok = s.points["status"] == 0
    assert ok.any() and np.isfinite(s.points["V"][ok]).all()
    info = json.loads(cli("info", str(out), "--json").stdout)
    assert info["calibration_missing"] == ["dark"]  # still none: the stored dark column is kept
    assert info["calibration_applied"][-1]["source"] == f"--reference {ref.name}"
    # estimable is the point: a short (counted-work) budget
    r = cli("estimate", str(out), "--out", str(tmp_path / "e.csv"), "--no-refine",
            "--time-budget", "3")  # fmt: skip
    assert r.returncode == 0, r.stderr
