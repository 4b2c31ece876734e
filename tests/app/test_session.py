"""Session files: round trip, SWMR live reading, kill -9, resume, truncation, recovery, version."""

from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from app.documents import EstimateDoc, LogDoc, PointDoc, StartDoc, StopDoc
from app.engine import RunEngine, RunSettings
from app.plans import Limits, check_plan, paper_plan
from app.session import (
    FORMAT_VERSION,
    SessionTail,
    SessionWriter,
    read_session,
    recover_session,
)
from estimation.errors import InputError
from tests.app.devices_for_tests import Det, Gonio, Lamp

ROOT = Path(__file__).resolve().parents[2]
PLAN = paper_plan(5.0)


def _point(i: int, seq: int) -> PointDoc:
    p = PLAN.points[i % len(PLAN)]
    return PointDoc(
        "uid",
        seq,
        1.7e9 + seq,
        p.index,
        p.theta_deg,
        {"tilt": p.theta_deg, "light": p.phi_i_deg, "detector": p.phi_r_deg},
        {"tilt": p.theta_deg + 0.01, "light": p.phi_i_deg - 0.02, "detector": p.phi_r_deg + 0.03},
        1e-6 * (1 + np.sin(i)),
        1e-9 * (1 + i % 7),
        4 + i % 3,
        2e-10,
        0.97 + 1e-4 * i,
        status=i % 2,
    )


def _write(path: Path, n: int) -> list[PointDoc]:
    w = SessionWriter.create(
        path,
        PLAN,
        limits=Limits(),
        config_toml="[lamp]\nport = 1\n",
        sample={"name": "brushed Al", "roughness_um": 0.4},
        instrument_attrs={"arm_radius_mm": 150.0},
        calibration={
            "dark": {"attrs": {"value_a": 2e-10, "n": 100}, "arrays": {"samples": np.arange(5.0)}}
        },
    )
    w(StartDoc("uid", 0, 1.7e9, PLAN.name, PLAN.to_toml(), "", {"operator": "kh"}, len(PLAN), n))
    docs = [_point(i, i + 1) for i in range(n)]
    for d in docs:
        w(d)
    w(LogDoc("uid", n + 1, 1.7e9 + n, "halfway there"))
    w(EstimateDoc("uid", n + 2, 1.7e9 + n, n, 90.0, (0.0, 1.0, 2.0), (0.0, 0.5, 0.0), 0.01))
    w(EstimateDoc("uid", n + 3, 1.7e9 + n, n, 90.0, (0.0, 2.0), (0.0, 0.0), 0.002))
    w(StopDoc("uid", n + 4, 1.7e9 + n + 1, "success"))
    return docs


def test_round_trip_values(tmp_path):
    path = tmp_path / "s.h5"
    docs = _write(path, 300)
    s = read_session(path)
    assert s.format_version == FORMAT_VERSION and s.exit_status == "success"
    assert s.exit_reason == "" and s.end_time and s.start_time
    assert s.plan_name == "paper" and s.step_deg == 5.0 and s.thetas_deg == (90.0,)
    assert s.planned_count == len(PLAN)
    check = check_plan(PLAN, Limits())
    assert int(s.planned["reachable"].sum()) == len(check.reachable)
    bad = {p.index: r for p, r in check.unreachable}
    for i in np.flatnonzero(~s.planned["reachable"]):
        assert s.planned["reason"][i] == bad[int(s.planned["index"][i])]
    assert len(s.points) == 300
    pts = s.points
    np.testing.assert_array_equal(pts["plan_index"], [d.plan_index for d in docs])
    np.testing.assert_array_equal(pts["phi_i"], [d.commanded["light"] for d in docs])
    np.testing.assert_array_equal(pts["phi_r_measured"], [d.measured["detector"] for d in docs])
    np.testing.assert_array_equal(pts["signal"], [d.signal_a for d in docs])
    np.testing.assert_array_equal(pts["signal_std"], [d.std_a for d in docs])
    np.testing.assert_array_equal(pts["n_average"], [d.n for d in docs])
    np.testing.assert_array_equal(pts["lamp_output"], [d.lamp_output for d in docs])
    np.testing.assert_array_equal(pts["time"], [d.time for d in docs])
    np.testing.assert_array_equal(pts["status"], [d.status for d in docs])
    assert np.isnan(pts["brdf"]).all() and np.isnan(pts["V"]).all()
    assert s.duplicates == 0 and len(s.completed) == 300
    assert s.sample == {"name": "brushed Al", "roughness_um": 0.4}
    assert s.metadata == {"operator": "kh"}
    assert s.config_toml.startswith("[lamp]")
    assert s.instrument_attrs["arm_radius_mm"] == 150.0
    assert s.calibration["dark"]["attrs"]["value_a"] == 2e-10
    np.testing.assert_array_equal(s.calibration["dark"]["arrays"]["samples"], np.arange(5.0))
    assert [m for _, _, m in s.log][-1] == "halfway there"
    assert len(s.estimates) == 2
    np.testing.assert_array_equal(s.estimates[0].z, [0.0, 0.5, 0.0])
    np.testing.assert_array_equal(s.estimates[1].x, [0.0, 2.0])
    assert s.estimates[1].point_count == 300


def test_nexus_layout(tmp_path):
    path = tmp_path / "s.h5"
    _write(path, 20)
    with h5py.File(path, "r") as f:
        assert f["entry"].attrs["NX_class"] == "NXentry"
        assert f["entry/instrument"].attrs["NX_class"] == "NXinstrument"
        assert f["entry/sample"].attrs["NX_class"] == "NXsample"
        data = f["entry/data"]
        assert data.attrs["NX_class"] == "NXdata" and data.attrs["signal"] == "signal"
        assert list(data.attrs["axes"]) == ["."]  # one row a point, phi_* as coordinates
        assert data.attrs["phi_i_indices"] == 0 and data.attrs["phi_r_indices"] == 0
        assert data["signal"].attrs["units"] == "A" and data["signal"].maxshape == (None,)
        assert data["signal"].chunks is not None
        # the default plot: V on theta x phi_i x phi_r (format 2)
        assert f["entry"].attrs["default"] == "V_map"
        vmap = f["entry/V_map"]
        assert vmap.attrs["signal"] == "V"
        assert list(vmap.attrs["axes"]) == ["theta", "phi_i", "phi_r"]
        assert vmap["V"].shape == (1, 35, 35) and vmap["phi_i"].attrs["units"] == "deg"
        # the map holds each stored point's V at its grid cell (NaN here: no reference)
        assert "without a reference" in vmap["V"].attrs["description"]


def test_engine_and_writer_together(tmp_path):
    path = tmp_path / "run.h5"
    plan = paper_plan(20.0)
    writer = SessionWriter.create(path, plan, limits=Limits())
    gonio = Gonio()
    eng = RunEngine(
        gonio,
        Lamp(),
        Det(gonio),
        plan,
        RunSettings(settle_s=0.0, dark_a=3e-10, config_toml="x = 1\n"),
    )
    seen = []
    eng.subscribe(lambda d: seen.append(d) if isinstance(d, PointDoc) else None)
    eng.subscribe(writer, critical=True)
    stop = eng.run(timeout=20)
    assert stop.exit_status == "success"
    s = read_session(path)
    assert s.exit_status == "success" and s.config_toml == "x = 1\n"
    assert len(s.points) == len(seen) == len(check_plan(plan, Limits()).reachable)
    np.testing.assert_array_equal(s.points["plan_index"], [d.plan_index for d in seen])
    np.testing.assert_allclose(s.points["dark"], 3e-10)
    assert any("started" in m for _, _, m in s.log)


def _child(path: Path, mode: str, step: float, settle: float, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tests.app.session_child",
            str(path),
            mode,
            str(step),
            str(settle),
            *extra,
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )


def test_swmr_reader_sees_points_while_writing(tmp_path):
    path = tmp_path / "live.h5"
    proc = _child(path, "new", 10.0, 0.01)
    try:
        assert proc.stdout.readline().startswith("stored")
        seen = []
        with SessionTail(path) as tail:
            deadline = time.monotonic() + 20
            while proc.poll() is None and time.monotonic() < deadline:
                new = tail.poll()
                if len(new):
                    seen.append(new)
                time.sleep(0.05)
            seen.append(tail.poll())
        out = proc.communicate(timeout=20)[0]
    finally:
        proc.kill()
        proc.wait()
    got = np.concatenate(seen)
    assert len([a for a in seen if len(a)]) >= 3  # several batches arrived during the run
    s = read_session(path)
    np.testing.assert_array_equal(got["plan_index"], s.points["plan_index"])
    assert "stop success" in out


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_kill9_keeps_every_stored_point_and_resume_has_no_duplicates(tmp_path, seed):
    rng = random.Random(seed)
    path = tmp_path / "k.h5"
    proc = _child(path, "new", 5.0, 0.0)
    stored = []
    target = rng.randint(1, 450)
    for line in proc.stdout:
        if line.startswith("stored"):
            stored.append(int(line.split()[1]))
            if len(stored) >= target:
                break
    time.sleep(rng.random() * 0.01)  # kill somewhere inside the next point
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    proc.stdout.close()
    s = read_session(path)
    assert s.exit_status == "running" and not s.closed
    assert set(stored) <= set(s.completed.tolist())
    assert s.duplicates == 0
    # resume: measure the rest, no duplicates, everything once
    proc = _child(path, "resume", 5.0, 0.0)
    out = proc.communicate(timeout=60)[0]
    assert "stop success" in out
    resumed = [int(x.split()[1]) for x in out.splitlines() if x.startswith("stored")]
    assert not set(resumed) & set(s.completed.tolist())
    final = read_session(path)
    reachable = {p.index for p in check_plan(paper_plan(5.0), Limits()).reachable}
    assert final.duplicates == 0 and set(final.completed.tolist()) == reachable
    assert final.exit_status == "success"
    np.testing.assert_array_equal(
        final.points["plan_index"][: len(s.points)], s.points["plan_index"]
    )


def test_resume_refuses_another_plan(tmp_path):
    path = tmp_path / "s.h5"
    _write(path, 10)
    with pytest.raises(InputError, match="differs from plan"):
        SessionWriter.resume(path, paper_plan(10.0))


def test_full_disk_is_a_safe_stop_and_the_points_survive(tmp_path):
    path = tmp_path / "full.h5"
    proc = _child(path, "new", 2.0, 0.0, str(650_000))  # ~2000 of 3403 points fit
    out = proc.communicate(timeout=60)[0]
    # 1: clean exit. HDF5 2.0 may crash (SIGSEGV, or SIGBUS) when Python frees the objects of a
    # file whose write failed — after the run has stopped safely and reported it (known gap).
    assert proc.returncode in (1, -signal.SIGSEGV, -signal.SIGBUS)
    last = out.splitlines()[-1]
    assert last.startswith("stop failed session writer failed") and "File too large" in last
    stored = [int(x.split()[1]) for x in out.splitlines() if x.startswith("stored")]
    assert stored
    try:
        s = read_session(path)
    except InputError as exc:  # the failed write left the file short of its recorded end
        assert "truncated" in str(exc)
        recover_session(path, tmp_path / "rec.h5")
        s = read_session(tmp_path / "rec.h5")
        assert s.exit_status == "failed"
    assert set(stored) <= set(s.completed.tolist())


def test_nearly_full_disk_stops_cleanly_with_status(tmp_path):
    path = tmp_path / "low.h5"
    plan = paper_plan(20.0)
    writer = SessionWriter.create(path, plan)
    gonio = Gonio()
    lamp = Lamp()
    eng = RunEngine(gonio, lamp, Det(gonio), plan, RunSettings(settle_s=0.0))
    n = {"points": 0}

    def shrink(doc):  # after 3 points, demand more free space than the disk has
        if isinstance(doc, PointDoc):
            n["points"] += 1
            if n["points"] == 3:
                writer.min_free_bytes = shutil.disk_usage(tmp_path).free * 10

    eng.subscribe(writer, critical=True)
    eng.subscribe(shrink)
    stop = eng.run(timeout=20)
    assert stop.exit_status == "failed" and "disk nearly full" in stop.reason
    assert not lamp.is_on
    s = read_session(path)
    assert len(s.points) == 3 and s.exit_status == "failed"
    assert "disk nearly full" in s.exit_reason


def test_truncated_file_is_refused_then_recovered(tmp_path):
    path = tmp_path / "s.h5"
    docs = _write(path, 1500)  # two chunks of rows
    cut = tmp_path / "cut.h5"
    shutil.copyfile(path, cut)
    size = cut.stat().st_size
    with open(cut, "r+b") as fh:
        fh.truncate(size // 2)
    with pytest.raises(InputError, match=r"cut\.h5: truncated"):
        read_session(cut)
    rep = recover_session(cut, tmp_path / "rec.h5")
    s = read_session(tmp_path / "rec.h5")
    assert rep.points == len(s.points) > 0
    assert s.exit_status == "success" and "recovered" in s.exit_reason
    # every recovered point equals the original one
    by_seq = {d.time: d for d in docs}
    for row in s.points:
        d = by_seq[row["time"]]
        assert row["plan_index"] == d.plan_index and row["signal"] == d.signal_a
    assert s.planned_count == len(PLAN)


def test_damaged_file_gives_input_error(tmp_path):
    path = tmp_path / "bad.h5"
    _write(path, 50)
    with open(path, "r+b") as fh:
        fh.write(b"\0" * 64)
    with pytest.raises(InputError, match=r"bad\.h5"):
        read_session(path)
    with pytest.raises(InputError, match=r"bad\.h5: cannot recover"):
        recover_session(path, tmp_path / "out.h5")
    (tmp_path / "text.h5").write_text("hello")
    with pytest.raises(InputError, match=r"text\.h5"):
        read_session(tmp_path / "text.h5")
    with pytest.raises(InputError, match="not found"):
        read_session(tmp_path / "missing.h5")


def test_newer_format_version_is_refused(tmp_path):
    path = tmp_path / "new.h5"
    _write(path, 5)
    with h5py.File(path, "r+") as f:
        f["entry"].attrs["format_version"] = FORMAT_VERSION + 1
    newer = rf"format version {FORMAT_VERSION + 1} is newer .* \({FORMAT_VERSION}\)"
    with pytest.raises(InputError, match=newer):
        read_session(path)


def test_create_refuses_existing_file(tmp_path):
    path = tmp_path / "s.h5"
    _write(path, 3)
    with pytest.raises(InputError, match="exists"):
        SessionWriter.create(path, PLAN)
