"""``estimate`` on a partial session says so (warning line, report, figure), and refuses a
session whose measured points saw no light."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np

from app.session import read_session
from app.session_estimate import NO_SIGNAL_V, partial_note, session_state
from tests.cli_run import ROOT, run_cli

SESSION = ROOT / "tests" / "estimation" / "data" / "session-five-facets-2deg.h5"


def _cut(dst: Path, keep: int, status: str = "aborted", scale_v: float | None = None) -> Path:
    """A copy of the complete five-facet session holding its first ``keep`` points, ended with
    ``status`` (as an Abort leaves it); ``scale_v`` multiplies the stored V (no light: 1e-10)."""
    shutil.copy(SESSION, dst)
    with h5py.File(dst, "r+") as f:
        e = f["entry"]
        for k in list(e["data"]):
            e["data"][k].resize((keep,))
        if scale_v is not None:
            e["data"]["V"][...] = e["data"]["V"][...] * scale_v
        for name, text in (("exit_status", status), ("exit_reason", "aborted by the user")):
            del e[name]
            e[name] = np.bytes_(text)
    return dst


def test_complete_session_is_not_partial():
    s = read_session(SESSION)
    st = session_state(s)
    assert st["points_measured"] == st["reachable_planned"] == 3403
    assert st["exit_status"] == "success" and not st["partial"]
    assert partial_note(s) == ""


def test_partial_session_estimate_says_so_in_warning_report_and_figure(tmp_path):
    cut = _cut(tmp_path / "cut.h5", 1700)
    s = read_session(cut)
    st = session_state(s)
    assert st["partial"] and st["points_measured"] == 1700 and st["reachable_planned"] == 3403
    r = run_cli(tmp_path, "estimate", str(cut), "--out", "e.csv", "--report", "r.json",
                "--plot", "e.png")  # fmt: skip
    assert r.returncode == 0, r.stderr
    warn = [ln for ln in r.stderr.splitlines() if "partial session" in ln]
    assert len(warn) == 1
    assert "aborted: aborted by the user" in warn[0] and "1700 of 3403 reachable" in warn[0]
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["session"]["partial"] is True
    assert report["session"]["points_measured"] == 1700
    assert any("partial session" in f for f in report["flags"])
    # the figure's facet count is the console's
    n_console = int(r.stdout.split(" facets")[0].split()[-1])
    assert report["facets_found"] == n_console
    assert (tmp_path / "e.png").stat().st_size > 10_000


def test_complete_session_estimate_has_no_partial_warning(tmp_path):
    r = run_cli(tmp_path, "estimate", str(SESSION), "--out", "e.csv", "--report", "r.json")
    assert r.returncode == 0, r.stderr
    assert "partial" not in r.stderr
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["session"]["partial"] is False and "flags" not in report


def test_session_without_light_is_refused_in_one_line(tmp_path):
    dark = _cut(tmp_path / "dark.h5", 3403, status="success", scale_v=1e-10 / 0.9)
    v = read_session(dark).points["V"]
    assert np.nanmax(np.abs(v)) < NO_SIGNAL_V
    r = run_cli(tmp_path, "estimate", str(dark), "--out", "e.csv")
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "no light reached the detector" in r.stderr
    assert not (tmp_path / "e.csv").exists()
