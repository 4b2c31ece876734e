"""The GUI's lifecycle and looks (issue 14), each checked with a test that failed before the fix:
SIGTERM closes the session with its status, the recent-files list holds absolute paths, the
elapsed time stops with the run, a sensible first size on 1920 x 1080 and 1280 x 800 screens,
plain axis labels, noise, the estimate text and the heat map's triangle. (The whole plan run
headless is tests/app/test_one_pipeline.py.)"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.session import read_session
from tests.gui.conftest import connect_simulated

ROOT = Path(__file__).resolve().parents[2]


def _env(tmp_path: Path) -> dict[str, str]:
    return {**os.environ, "QT_QPA_PLATFORM": "offscreen",
            "MICROBRDF_DATA_DIR": str(tmp_path / "data"),
            "XDG_CONFIG_HOME": str(tmp_path / "config")}  # fmt: skip


def _points(path: Path) -> int:
    try:
        return len(read_session(path).points)
    except Exception:  # noqa: BLE001 - not created yet
        return 0


def test_sigterm_closes_the_session_aborted(tmp_path):
    out = tmp_path / "s.h5"
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "gui", "--simulated", "--plan", "paper@2", "--out",
         str(out), "--screenshot", str(tmp_path / "x.png"), "--after-points", "end"],
        cwd=ROOT, env=_env(tmp_path), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while _points(out) < 20 and time.monotonic() < deadline:
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()
    assert rc == 130
    s = read_session(out)
    assert s.closed and s.exit_status == "aborted", (s.exit_status, s.exit_reason)
    assert 20 <= len(s.points) < 3403


def test_recent_files_are_absolute(qtbot, window, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    window.replay_ctl.add_recent("relative.h5")
    assert window.recent_files()[0] == str(tmp_path / "relative.h5")


def test_default_size_fits_the_screen():
    from PySide6.QtCore import QRect

    from app.gui.main_window import default_size

    class Screen:
        def __init__(self, w: int, h: int) -> None:
            self.rect = QRect(0, 0, w, h)

        def availableGeometry(self) -> QRect:  # noqa: N802 - Qt API
            return self.rect

    assert default_size(Screen(1920, 1040)) == (1600, 936)
    w, h = default_size(Screen(1280, 770))
    assert w <= 1280 and h <= 770 and w >= 1100 and h >= 650


def test_elapsed_time_stops_with_the_run(qtbot, window):
    w = window
    connect_simulated(qtbot, w)
    w.plan_panel.select_builtin("paper@10")
    w.start_run()
    # the stop document follows the final estimate, made in the estimator's process (spawned
    # with the window, its first estimate compiles): on two loaded CPUs that took over 30 s
    qtbot.waitUntil(lambda: w.last_stop is not None and w.run_closed, timeout=90_000)
    e1 = w.run.progress().elapsed_s
    qtbot.wait(400)
    assert w.run.progress().elapsed_s == e1
    w.update_status()
    assert "done" in w.state_label.text()
    # after the run: the Session tab describes the session, the Calibration tab lists the dark
    # and the reference measured (and saved) before it
    qtbot.waitUntil(lambda: "status: success" in w.session_text.toPlainText(), timeout=10_000)
    qtbot.waitUntil(lambda: w.calibration_panel.table.rowCount() >= 2, timeout=10_000)


def test_plain_axis_labels_and_noise_not_magnified(qtbot, window):
    from app.gui.rundata import RunData

    views = window.views
    views.redraw(force=True)
    for plot in (views.slice, views.dh, views.dm, views.heat):
        for name in ("left", "bottom"):
            assert "x0.0" not in plot.getAxis(name).labelString()
    data = RunData(10.0, (90.0,), 136)
    rng = np.random.default_rng(0)
    for i in range(1, 18):
        for j in range(i + 1, 18):
            data.add(90.0, 10.0 * i, 10.0 * j, 1e-12, 1.0, visible=1e-12 * rng.normal())
    views.show_data(data)
    views.set_slice_h(90.0)
    views.redraw(force=True)
    lo, hi = views.slice.getViewBox().viewRange()[1]
    assert hi - lo >= 1e-3  # pure noise stays flat, it is not scaled up to look like data
    assert "e-12" not in views.slice.getAxis("left").labelString()


@pytest.mark.parametrize("size", [(236, 330), (236, 420)])
def test_colour_bar_labels_fit_inside_a_narrow_heat_map(qtbot, size):
    """A narrow residual map (the adaptive screenshot's column): every tick label of the
    colour bar lies inside the widget. The title had set the view's minimum width, which
    pushed the bar's labels past the right edge ("0.00" for 0.005)."""
    from app.gui.views import HeatMap

    phi = np.arange(0.5, 180.0, 1.0)
    grid = np.full((180, 180), np.nan)
    rng = np.random.default_rng(0)
    grid[rng.integers(0, 180, 100), rng.integers(0, 180, 100)] = rng.normal(0, 0.003, 100)
    grid[10, 10] = 0.00619
    hm = HeatMap("residual V_model - V", "CET-D1", symmetric=True)
    qtbot.addWidget(hm)
    hm.resize(*size)
    hm.set_grid(phi, grid)
    hm.show()
    qtbot.waitExposed(hm)
    axis = hm.bar.axis
    right = hm.mapFromScene(axis.mapToScene(axis.boundingRect().topRight())).x()
    assert right <= hm.width(), (right, hm.width())
    assert axis.geometry().width() >= 54  # its fixed width was kept, not squeezed


@pytest.mark.parametrize("size", [(240, 530), (600, 300)])
def test_a_heat_map_fills_its_cell_whatever_its_shape(qtbot, size):
    """The V map in a tall narrow cell (the adaptive window) or a wide short one shows the
    angles 0°–180° on both axes across the whole view. Aspect-locked, the narrow map padded its
    height to φ_i from about −300° to 480°, the data a thin diagonal in the middle."""
    from app.gui.views import HeatMap

    phi = np.arange(0.5, 180.0, 1.0)
    grid = np.where(phi[:, None] < phi[None, :], 0.1, np.nan)
    hm = HeatMap("V", "viridis")
    qtbot.addWidget(hm)
    hm.resize(*size)
    hm.set_grid(phi, grid)
    hm.show()
    qtbot.waitExposed(hm)
    for lo, hi in hm.getViewBox().viewRange():
        assert -10 <= lo <= 0 and 180 <= hi <= 190, (lo, hi)


def test_estimate_text_while_estimating_and_stored(qtbot, window):
    from app.gui.rundata import RunData, StoredEstimate

    views = window.views
    data = RunData(10.0, (90.0,), 136)
    for i in range(1, 18):
        for j in range(i + 1, 18):
            data.add(90.0, 10.0 * i, 10.0 * j, 1e-6, 1.0, visible=0.1)
    data.estimates.append(StoredEstimate(100, 90.0, np.array([0.0, 1.0]), np.zeros(2), 0.01))
    views.show_data(data)
    views.estimating = True
    views.redraw(force=True)
    text = views.info.text()
    assert "estimating" in text and "needs" not in text
    assert "stored estimate after 100 points" in text


def test_heat_map_is_the_command_lines_way_round(qtbot, window):
    from app.gui.rundata import RunData

    views = window.views
    data = RunData(10.0, (90.0,), 136)
    data.add(90.0, 20.0, 150.0, 1e-6, 1.0, visible=0.2)  # phi_i < phi_r: the "lower" side
    views.show_data(data)
    views.redraw(force=True)
    img = views.heat.image.image  # indexed [x, y]
    x, y = np.argwhere(np.isfinite(img))[0]
    # phi_i across, phi_r up, as the command line's figures (app/plots.py): the cell of
    # (20, 150) is above the diagonal, in the upper-left triangle
    assert x < y
    assert views.heat.getAxis("bottom").labelText == "phi_i (deg)"
    assert views.heat.getAxis("left").labelText == "phi_r (deg)"
