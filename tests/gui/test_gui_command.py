"""``microbrdf gui --simulated --screenshot PNG --after-points N`` (offscreen) and bad input."""

from __future__ import annotations

import os
import subprocess
import sys

from PySide6.QtGui import QImage

from app.cli import main


def test_screenshot_command(tmp_path):
    png = tmp_path / "shot.png"
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen",
           "MICROBRDF_SESSION_DIR": str(tmp_path / "sessions"),
           "MICROBRDF_DATA_DIR": str(tmp_path / "data")}  # fmt: skip
    r = subprocess.run(
        [sys.executable, "-m", "app", "gui", "--simulated", "--screenshot", str(png),
         "--after-points", "40", "--timeout", "60"],
        env=env, capture_output=True, text=True, timeout=90,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "screenshot of" in r.stdout
    n = int(r.stdout.split("screenshot of ")[1].split()[0])
    assert n >= 40
    img = QImage(str(png))
    assert img.width() >= 800 and img.height() >= 600
    # not a blank image: many distinct colours (plots, heat map, text)
    small = img.scaled(200, 120)
    colours = {small.pixel(x, y) for x in range(200) for y in range(120)}
    assert len(colours) > 50
    # the aborted run left its session behind
    sessions = list((tmp_path / "sessions").glob("*.h5"))
    assert len(sessions) == 1


def test_gui_missing_files_exit_2(tmp_path, capsys):
    assert main(["gui", str(tmp_path / "none.h5")]) == 2
    assert "none.h5: session file not found" in capsys.readouterr().err
    assert main(["gui", "--config", str(tmp_path / "c.toml")]) == 2
    assert "c.toml: config file not found" in capsys.readouterr().err
