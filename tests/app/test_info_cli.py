"""``microbrdf info``: text and JSON summaries; bad files exit 2 with one line."""

from __future__ import annotations

import json

import numpy as np

from app.cli import main
from app.documents import PointDoc, StartDoc, StopDoc
from app.plans import Limits, check_plan, paper_plan
from app.session import SessionWriter

PLAN = paper_plan(10.0)


def _session(path, n, *, dup=0, stop=True):
    w = SessionWriter.create(path, PLAN, limits=Limits(), sample={"name": "mirror", "ior": 1.5})
    w(StartDoc("u", 0, 1.7e9, PLAN.name, PLAN.to_toml(), planned=len(PLAN), to_do=n))
    idx = list(range(n)) + list(range(dup))
    for k, i in enumerate(idx):
        p = PLAN.points[i]
        w(
            PointDoc(
                "u",
                k + 1,
                1.7e9 + k,
                i,
                90.0,
                {"tilt": 90.0, "light": p.phi_i_deg, "detector": p.phi_r_deg},
                {"tilt": 90.0, "light": p.phi_i_deg, "detector": p.phi_r_deg},
                1e-6,
                1e-9,
                1,
                0.0,
                1.0,
            )
        )
    if stop:
        w(StopDoc("u", len(idx) + 1, 1.7e9 + 3725, "aborted", "operator pressed stop"))
    else:
        w.f.flush()
        return w
    return None


def test_info_json_contract(tmp_path, capsys):
    path = tmp_path / "s.h5"
    _session(path, 12, dup=2)
    assert main(["info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["planned"] == len(PLAN) == 136
    assert info["completed"] == 12 and info["duplicates"] == 2 and info["points"] == 14
    assert info["status"] == "aborted" and info["reason"] == "operator pressed stop"
    assert info["planes_deg"] == [90.0] and info["step_deg"] == 10.0
    assert info["reachable"] == len(check_plan(PLAN, Limits()).reachable)
    assert info["sample"] == {"name": "mirror", "ior": 1.5}
    assert info["start_time"] and info["end_time"]


def test_info_text(tmp_path, capsys):
    path = tmp_path / "s.h5"
    _session(path, 5)
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "136 planned" in out and "5 completed, 0 duplicates" in out
    assert "aborted: operator pressed stop" in out
    assert "theta = 90 deg" in out and "10 deg" in out and "mirror (ior=1.5)" in out


def test_info_on_a_file_being_written(tmp_path, capsys):
    path = tmp_path / "live.h5"
    w = _session(path, 7, stop=False)
    try:
        assert main(["info", str(path), "--json"]) == 0
        info = json.loads(capsys.readouterr().out)
        assert info["completed"] == 7 and info["status"] == "running" and not info["closed"]
    finally:
        w.finish("success")


def test_info_bad_files_exit_2_with_one_line(tmp_path, capsys):
    bad = tmp_path / "junk.h5"
    bad.write_bytes(np.random.default_rng(0).bytes(5000))
    for path in (bad, tmp_path / "missing.h5"):
        assert main(["info", str(path)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith(f"microbrdf: {path}")
