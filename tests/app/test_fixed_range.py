"""``[detector] fixed_range_a`` is honoured (issue 15): the meter is put in that range, the range
is stored per point, and a reading above it is stored as overflow, never as a valid value."""

from __future__ import annotations

import math

import numpy as np

from app.config import dump_toml, read_toml
from app.session import read_session

from .test_simserve import Server, acquire


def test_fixed_range_is_applied_stored_and_overflow_flagged(tmp_path):
    srv = Server(tmp_path)
    try:
        d = read_toml(srv.info["config"])
        d["detector"]["fixed_range_a"] = 2e-9
        cfg = tmp_path / "fixed.toml"
        cfg.write_text(dump_toml(d))
        out = tmp_path / "f.h5"
        r = acquire(tmp_path, "--config", str(cfg), "--plan", "paper", "--step-deg", "10",
                    "--out", str(out))  # fmt: skip
    finally:
        srv.stop()
    assert r.returncode == 0, r.stderr
    s = read_session(out)
    pts = s.points
    assert len(pts) > 0
    assert np.all(pts["range"] == 2e-9)  # stored per point
    over = pts["status"] == 1
    assert over.any(), "the lamp on the sample gives far more than 2 nA: some must overflow"
    assert np.all(np.isnan(pts["signal"][over]))  # never a value that looks valid
    ok = pts["status"] == 0
    assert np.all(np.abs(pts["signal"][ok]) <= 2e-9 * 1.05)
    assert not math.isnan(float(pts["range"][0]))


def test_auto_range_stores_nan_range(tmp_path):
    srv = Server(tmp_path)
    try:
        out = tmp_path / "a.h5"
        r = acquire(tmp_path, "--config", srv.info["config"], "--plan", "paper",
                    "--step-deg", "10", "--out", str(out))  # fmt: skip
    finally:
        srv.stop()
    assert r.returncode == 0, r.stderr
    pts = read_session(out).points
    assert np.all(np.isnan(pts["range"])) and np.all(pts["status"] == 0)
    assert float(pts["signal"].max()) > 1e-6
