"""Sessions in the GUI: open and replay with the timeline, refuse damaged files and newer
format versions with a message (the window keeps working), follow a file being written."""

from __future__ import annotations

import shutil

import h5py
import numpy as np
import pytest

from app.session import read_session
from tests.gui.sessions import record_session


@pytest.fixture(scope="module")
def session_file(tmp_path_factory):
    return record_session(tmp_path_factory.mktemp("s") / "paper10.h5", "paper@10", every=40)


def _opened(w, n_before=0):
    return lambda: w.mode == "replay" and w.source is not None and len(w.messages) >= n_before


def test_open_and_replay(qtbot, window, messages, session_file):
    w = window
    s = read_session(session_file)
    n = len(s.points)
    assert n > 100
    w.open_session(session_file)
    qtbot.waitUntil(lambda: w.mode == "replay" and w.source is not None, timeout=10_000)
    assert not messages, messages.texts()
    assert len(w.source) == n
    assert w.timeline_bar.isVisibleTo(w) and w.timeline.maximum() == n
    assert str(session_file) in w.recent_files()
    text = w.session_text.toPlainText()
    assert "plan: paper (136 points planned, " in text and "reachable, step 10 deg" in text
    # at the end of the timeline: every point, and an estimate of the whole data arrives
    assert w.views.current_grid().count == n
    qtbot.waitUntil(lambda: 90.0 in w.views.results, timeout=20_000)
    res = w.views.results[90.0]
    assert res.point_count == n and res.estimate is not None, res.error
    assert len(res.estimate.faces) >= 1
    # the whole session: the full estimator, the same profile as `estimate SESSION.h5`
    from app.run.estimate_job import estimate_plane
    from app.session_estimate import session_grids

    step, grids = session_grids(s)
    offline = estimate_plane(grids[90.0], step).profile.normalised()
    assert res.final
    np.testing.assert_allclose(res.x, offline.x, atol=1e-12)
    np.testing.assert_allclose(res.z, offline.z, atol=1e-12)

    # move the timeline back: the data (and the estimate) are as they were at that point
    k = 57
    w.timeline.setValue(k)
    assert len(w.data) == k
    g = w.views.current_grid()
    assert g.count == k
    first = s.points[:k]
    for r in first[:5]:
        c = g.cell(r["phi_i"], r["phi_r"])
        assert c is not None and np.isfinite(g.V[c])
    late = s.points[k:]
    c = g.cell(late[-1]["phi_i"], late[-1]["phi_r"])
    assert c is not None and np.isnan(g.V[c])  # a later point is not shown yet
    # stored estimates made after k points are not shown at k
    assert all(e.point_count <= k for e in w.data.estimates)
    assert [e.point_count for e in w.data.estimates] == [40]
    # the live estimator's budget counts work, not seconds: on two CPUs shared with the rest of
    # the suite (and other work) this estimate took over 20 s of wall time
    qtbot.waitUntil(
        lambda: 90.0 in w.views.results and w.views.results[90.0].point_count == k,
        timeout=60_000,
    )
    w.views.redraw(force=True)
    assert int(np.isfinite(w.views.heat.image.image).sum()) == k
    assert f"point {k} of {n}" in w.timeline_label.text()


def test_damaged_session_refused(qtbot, window, messages, session_file, tmp_path):
    w = window
    bad = tmp_path / "truncated.h5"
    data = session_file.read_bytes()
    bad.write_bytes(data[: len(data) // 3])
    w.open_session(bad)
    qtbot.waitUntil(lambda: len(messages) >= 1, timeout=10_000)
    level, title, text = messages[-1]
    assert level == "error" and title == "Cannot open session"
    assert str(bad) in text and ("truncated" in text or "damaged" in text)
    assert w.mode == "none"  # nothing was loaded, and the window keeps working:
    w.open_session(session_file)
    qtbot.waitUntil(lambda: w.mode == "replay", timeout=10_000)
    assert len(w.source) == len(read_session(session_file).points)

    garbage = tmp_path / "garbage.h5"
    garbage.write_bytes(b"not an hdf5 file at all\n" * 10)
    w.open_session(garbage)
    qtbot.waitUntil(lambda: len(messages) >= 2, timeout=10_000)
    assert str(garbage) in messages[-1][2]


def test_newer_format_version_refused(qtbot, window, messages, session_file, tmp_path):
    w = window
    newer = tmp_path / "newer.h5"
    shutil.copy(session_file, newer)
    with h5py.File(newer, "r+") as f:
        f["entry"].attrs["format_version"] = 99
    w.open_session(newer)
    qtbot.waitUntil(lambda: len(messages) >= 1, timeout=10_000)
    level, title, text = messages[-1]
    assert level == "error"
    assert str(newer) in text and "version 99" in text and "newer" in text
    assert w.mode == "none"


def test_follow_session_being_written(qtbot, window, messages, tmp_path):
    """A session open while its run is still writing it grows in the window (SessionTail)."""
    from app.engine import RunEngine
    from app.plans import resolve_plan
    from app.run.sim_backend import SimulatedInstrument
    from app.session import SessionWriter

    w = window
    path = tmp_path / "live.h5"
    plan = resolve_plan("paper@5")
    inst = SimulatedInstrument()
    inst.connect()
    try:
        inst.set_acceptance(plan.step_deg)
        settings = inst.run_settings()
        engine = RunEngine(inst.gonio, inst.lamp, inst.detector, plan, settings)
        writer = SessionWriter.create(path, plan, limits=settings.limits)
        engine.subscribe(writer, critical=True)
        engine.start()
        qtbot.waitUntil(lambda: writer.points_written >= 20, timeout=10_000)
        engine.pause()
        qtbot.waitUntil(lambda: engine.state == "paused", timeout=5_000)
        w.open_session(path)
        qtbot.waitUntil(
            lambda: w.mode == "replay" and w.replay_ctl.tail is not None, timeout=10_000
        )
        first = len(w.source)
        assert first >= 20
        engine.resume()
        qtbot.waitUntil(lambda: len(w.source) >= first + 50, timeout=15_000)
        assert w.timeline.maximum() == len(w.source)
        engine.abort()
        engine.wait(10)
    finally:
        inst.close()
    assert not [m for m in messages if m[0] == "error"], messages.texts()


def test_follow_adaptive_session_updates_the_decisions(qtbot, window, messages, tmp_path):
    """An adaptive session written by another process: the adaptive panel follows its
    decisions batch by batch (SessionTail.poll_decisions), up to the stop."""
    import subprocess
    import sys
    from pathlib import Path

    from tests.gui.decision_writer import STOP

    root = Path(__file__).resolve().parents[2]
    path = tmp_path / "adaptive-live.h5"
    child = subprocess.Popen(
        [sys.executable, "-m", "tests.gui.decision_writer", str(path)],
        cwd=root, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip

    def say(line: str) -> None:
        child.stdin.write(line + "\n")
        child.stdin.flush()
        assert child.stdout.readline().strip() == "ok"

    w = window
    panel = w.adaptive_panel
    try:
        say("batch 1 12")
        w.open_session(path)
        qtbot.waitUntil(
            lambda: w.mode == "replay" and w.replay_ctl.tail is not None, timeout=10_000
        )
        qtbot.waitUntil(lambda: panel.isVisible() and panel.points_decided == 12, timeout=5_000)
        assert panel.tree.topLevelItemCount() == 1
        say("batch 2 5")
        qtbot.waitUntil(lambda: panel.points_decided == 17, timeout=5_000)
        assert panel.tree.topLevelItemCount() == 2
        assert panel.tree.topLevelItem(1).text(1) == "5"
        assert "2.00 %" in panel.summary_text()
        say("stop")
        qtbot.waitUntil(lambda: STOP in panel.summary_text(), timeout=5_000)
        assert panel.points_decided == 17 and "stopped" in panel.projected_label.text()
        say("quit")
        assert child.wait(10) == 0
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(10)
    assert not [m for m in messages if m[0] == "error"], messages.texts()
