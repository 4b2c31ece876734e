"""One acquisition pipeline (issue 14): the command line and the GUI prepare and run a run with
the same service, and one live estimator, one V grid and one merge rule serve live, offline and
replay.

- For the same plan and sample, ``acquire --simulated`` and ``gui --simulated ... --after-points
  end`` write sessions holding the same datasets, and ``info --json`` agrees on the planned,
  reachable, completed, duplicates, calibration, status and sample keys.
- In each session the live final estimate (stored), ``estimate SESSION.h5`` and the final
  estimate of ``replay`` are identical, and they recover the sample.
Subprocesses run the real command line and the real window (offscreen)."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from app.session import read_session
from estimation.csvio import read_profile

ROOT = Path(__file__).resolve().parents[2]
KEYS = ("planned", "reachable", "completed", "duplicates", "calibration", "status", "sample")


def _env(tmp: Path, data: str) -> dict[str, str]:
    return {**os.environ, "MICROBRDF_DATA_DIR": str(tmp / data), "QT_QPA_PLATFORM": "offscreen",
            "XDG_CONFIG_HOME": str(tmp / "config")}  # fmt: skip


def _run(tmp: Path, data: str, *args: str, timeout: float = 180.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "app", *args], cwd=ROOT, env=_env(tmp, data), capture_output=True,
        text=True, timeout=timeout,
    )  # fmt: skip


def _datasets(path: Path) -> dict[str, tuple]:
    out: dict[str, tuple] = {}
    with h5py.File(path) as f:
        f.visititems(
            lambda n, o: out.__setitem__(n, (type(o).__name__, str(getattr(o, "dtype", ""))))
        )
    return out


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pipeline")
    # normals on the 2.5 deg half-vector grid of a 5 deg plan: recoverable from it (561
    # points: the pipeline's agreement needs no finer plan)
    alphas, lengths = [75.0, 110.0, 85.0, 120.0, 67.5], [1.0, 0.8, 0.6, 0.5, 0.7]
    x, z = [0.0], [0.0]
    for a, L in zip(alphas, lengths, strict=True):
        x.append(x[-1] + L * np.sin(np.radians(a)))
        z.append(z[-1] - L * np.cos(np.radians(a)))
    x, z = np.array(x) / x[-1], np.array(z) / x[-1]
    prof = tmp / "p.csv"
    prof.write_text("x,z\n" + "".join(f"{a:.15g},{b:.15g}\n" for a, b in zip(x, z, strict=True)))
    cli, gui = tmp / "cli.h5", tmp / "gui.h5"
    # the two runs side by side: separate processes, data folders and session files
    runs = {
        "cli": ("data-cli", ["acquire", "--simulated", "--plan", "paper@5", "--sample",
                             str(prof), "--out", str(cli), "--no-progress"]),
        "gui": ("data-gui", ["gui", "--simulated", "--plan", "paper@5", "--sample", str(prof),
                             "--out", str(gui), "--screenshot", str(tmp / "gui.png"),
                             "--after-points", "end"]),
    }  # fmt: skip
    with contextlib.ExitStack() as stack:
        procs = {}
        for k, (data, argv) in runs.items():
            err = stack.enter_context(open(tmp / f"{k}.err", "w"))
            procs[k] = stack.enter_context(
                subprocess.Popen([sys.executable, "-m", "app", *argv], cwd=ROOT,
                                 env=_env(tmp, data), stdout=subprocess.DEVNULL, stderr=err)
            )  # fmt: skip
        # a failed assertion below: kill what still runs before the Popens are waited for
        stack.callback(lambda: [p.kill() for p in procs.values() if p.poll() is None])
        for k, p in procs.items():
            try:
                p.wait(timeout=240)
            except subprocess.TimeoutExpired:
                p.kill()
            assert p.returncode == 0, f"{k}: {(tmp / f'{k}.err').read_text()}"
    return tmp, (x, z), {"cli": cli, "gui": gui}


def test_cli_and_gui_sessions_agree(sessions):
    tmp, _, paths = sessions
    infos = {}
    for k, p in paths.items():
        r = _run(tmp, "data-cli", "info", str(p), "--json")
        assert r.returncode == 0, r.stderr
        infos[k] = json.loads(r.stdout)
    for key in KEYS:
        assert infos["cli"][key] == infos["gui"][key], key
    assert infos["cli"]["status"] == "success" and infos["cli"]["duplicates"] == 0
    assert infos["cli"]["completed"] == infos["cli"]["reachable"] > 400
    assert infos["cli"]["calibration"] == ["dark", "reference"]
    assert _datasets(paths["cli"]).keys() == _datasets(paths["gui"]).keys()
    assert _datasets(paths["cli"]) == _datasets(paths["gui"])
    assert infos["gui"]["sample"]["name"] == "p"  # the --sample profile was in the beam


def test_gui_headless_run_grabbed_at_least_1280_by_800(sessions):
    """`gui --simulated --plan P --sample P.csv --out S.h5 --screenshot PNG --after-points end`
    ran the whole plan (the session is closed, success) and grabbed the window."""
    from PySide6.QtGui import QImage

    tmp, _, paths = sessions
    s = read_session(paths["gui"])
    assert s.closed and s.exit_status == "success"
    img = QImage(str(tmp / "gui.png"))
    assert img.width() >= 1280 and img.height() >= 800


@pytest.mark.parametrize("which", ["cli", "gui"])
def test_live_offline_and_replay_estimates_are_identical(sessions, which):
    tmp, (x, z), paths = sessions
    path = paths[which]
    s = read_session(path)
    live = s.estimates[-1]
    assert live.point_count == len(s.points)  # the final live estimate saw every point
    out = tmp / f"{which}.csv"
    r = _run(tmp, "data-cli", "estimate", str(path), "--out", str(out))
    assert r.returncode == 0, r.stderr
    offline = read_profile(out)
    r = _run(tmp, "data-cli", "replay", str(path), "--json", "--no-progress")
    assert r.returncode == 0, r.stderr
    replayed = json.loads(r.stdout)["last_estimate"]
    assert replayed["point_count"] == len(s.points)
    np.testing.assert_allclose(offline.x, live.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(offline.z, live.z, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.array(replayed["x"]), live.x)
    np.testing.assert_array_equal(np.array(replayed["z"]), live.z)
    # and it recovers the sample
    assert offline.x.size == x.size
    assert np.max(np.hypot(offline.x - x, offline.z - z)) < 0.02
