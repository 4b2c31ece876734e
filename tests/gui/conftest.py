"""GUI test fixtures: an isolated QSettings file, a message collector, the main window."""

from __future__ import annotations

import threading

import pytest
from PySide6.QtCore import QSettings

from app.gui.main_window import MainWindow


class Messages(list):
    """Collects (level, title, text) from the window instead of showing message boxes."""

    def __call__(self, level: str, title: str, text: str) -> None:
        self.append((level, title, text))

    def texts(self) -> str:
        return "\n".join(f"{lv} {t}: {x}" for lv, t, x in self)


@pytest.fixture
def messages() -> Messages:
    return Messages()


@pytest.fixture
def settings(tmp_path) -> QSettings:
    return QSettings(str(tmp_path / "gui.ini"), QSettings.Format.IniFormat)


@pytest.fixture
def window(qtbot, tmp_path, settings, messages, monkeypatch):
    monkeypatch.setenv("MICROBRDF_DATA_DIR", str(tmp_path / "data"))
    before = set(threading.enumerate())
    w = MainWindow(settings=settings, message_fn=messages, session_dir=tmp_path / "sessions")
    qtbot.addWidget(w)
    w.resize(1400, 900)
    w.show()
    yield w
    w.shutdown()
    # every thread the window started (engine, estimator, tasks, emulators) is joined
    left = [t for t in threading.enumerate() if t not in before and t.is_alive()]
    for t in left:
        t.join(5.0)
    assert not [t for t in left if t.is_alive()], [t.name for t in left if t.is_alive()]


def connect_simulated(qtbot, w: MainWindow) -> None:
    w.connect_instrument(True, "")
    qtbot.waitUntil(lambda: w.link is not None or not w.instrument_ctl.connecting, timeout=10_000)
    assert w.link is not None, w.messages
