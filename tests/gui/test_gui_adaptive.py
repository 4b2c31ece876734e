"""The adaptive plan's live panel (issue 16): a short adaptive run on the simulated instrument
through the main window; the panel shows the decisions as the engine's decision documents
arrive (through the Qt bridge), the worst vertex uncertainty against the target, the projected
time to stop and why the run stopped; a replayed session shows the same decisions."""

from __future__ import annotations

import math

from PySide6.QtCore import Qt

from app.gui.adaptive_panel import reason_kind
from app.plans.adaptive import decisions_from_table
from app.session import read_session
from tests.gui.conftest import connect_simulated


def test_adaptive_panel_shows_the_decisions_live(qtbot, window, messages, tmp_path):
    w = window
    connect_simulated(qtbot, w)
    w.plan_panel.select_builtin("adaptive@2")
    w.start_run()
    qtbot.waitUntil(lambda: w.run is not None and w.adaptive_panel.isVisible(), timeout=15_000)
    panel = w.adaptive_panel
    assert math.isclose(panel.target, 0.005)
    # live: the first batch (the survey) is shown while the run goes on
    qtbot.waitUntil(lambda: panel.tree.topLevelItemCount() >= 1, timeout=30_000)
    first = panel.tree.topLevelItem(0)
    assert first.text(0) == "1" and "survey" in first.text(2)
    assert int(first.text(1)) > 0
    qtbot.waitUntil(lambda: w.last_stop is not None, timeout=240_000)
    qtbot.waitUntil(lambda: not w.run.active, timeout=10_000)
    assert w.last_stop.exit_status == "success", messages.texts()
    s = read_session(w.last_session_path)
    rows = decisions_from_table(s.decisions)
    batches = sorted({r.batch for r in rows})
    # every batch the engine decided is in the panel, with its points and reasons
    assert panel.tree.topLevelItemCount() == len(batches) >= 3
    assert panel.points_decided == sum(r.is_point for r in rows) == len(s.points)
    shown = set()
    for k in range(panel.tree.topLevelItemCount()):
        top = panel.tree.topLevelItem(k)
        b = int(top.text(0))
        pts = [r for r in rows if r.batch == b and r.is_point]
        assert int(top.text(1)) == len(pts)
        for c in range(top.childCount()):
            shown.add(reason_kind(top.child(c).data(2, Qt.ItemDataRole.UserRole)))
    assert {"survey", "sweep"} <= shown
    assert {reason_kind(r.reason) for r in rows if r.is_point} <= shown
    # why it stopped, the uncertainty against the target, the projection finished
    text = panel.summary_text()
    assert rows[-1].reason.startswith("stop") and rows[-1].reason in text
    assert "plane 90 done" in text
    assert "target 0.5 %" in text and "of the width" in text
    assert "stopped" in panel.projected_label.text()
    assert f"of {int(s.planned['reachable'].sum())} candidates" in text
    img = tmp_path / "adaptive.png"
    assert w.views_split.grab().save(str(img))
    assert img.stat().st_size > 10_000

    # the same decisions when the session is opened again
    w.open_session(w.last_session_path, follow=False)
    qtbot.waitUntil(lambda: w.mode == "replay", timeout=10_000)
    qtbot.waitUntil(lambda: panel.tree.topLevelItemCount() == len(batches), timeout=10_000)
    assert panel.points_decided == len(s.points)
    assert rows[-1].reason in panel.summary_text()
