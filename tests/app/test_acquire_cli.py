"""`microbrdf acquire` end to end on the simulated instrument: sessions, V, estimate, resume
after kill -9, Ctrl-C, bad input. Subprocesses run the real command line."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.session import read_session
from estimation.csvio import read_profile

ROOT = Path(__file__).resolve().parents[2]
#: the sample of runs whose point is not the sample: its estimates are quick join searches at
#: 10 deg (the bundled sample's take ~15 s of annealing each, live and offline)
QUICK_SAMPLE = ROOT / "tests" / "app" / "data" / "two-facets.csv"
#: the same with three facets (for a test that wants at least three), measured at fast speed
QUICK_SAMPLE_3 = ROOT / "tests" / "app" / "data" / "three-facets.csv"


_DATA: dict[str, Path] = {}


@pytest.fixture(scope="module", autouse=True)
def calibrated_store(tmp_path_factory):
    """A calibration store holding a dark and a reference of the simulated instrument at 10 deg
    acceptance (what a first run measures and saves), so real-speed runs start at once."""
    from app.calibration_use import calibrate_simulated
    from app.run.sim_backend import SimulatedInstrument
    from calibration.records import CalibrationStore

    root = tmp_path_factory.mktemp("data")
    store = CalibrationStore(root / "calibrations")
    with SimulatedInstrument(acceptance_deg=10.0) as inst:
        for rec in calibrate_simulated(inst, say=lambda _m: None).values():
            store.save(rec)
    _DATA["root"] = root
    old = os.environ.get("MICROBRDF_DATA_DIR")
    os.environ["MICROBRDF_DATA_DIR"] = str(root)
    yield root
    if old is None:
        os.environ.pop("MICROBRDF_DATA_DIR", None)
    else:
        os.environ["MICROBRDF_DATA_DIR"] = old


def _env(tmp_path: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["MICROBRDF_DATA_DIR"] = str(_DATA["root"])
    env["PYTHONUNBUFFERED"] = "1"
    return env


def cli(tmp_path: Path, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "app", *args],
        cwd=ROOT,
        env=_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def info(path: Path) -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "app", "info", str(path), "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=30, check=True,
    )  # fmt: skip
    return json.loads(out.stdout)


def _points_in(path: Path) -> int:
    try:
        return len(read_session(path).points)
    except Exception:  # noqa: BLE001 - not created yet / being created
        return 0


@pytest.fixture(scope="module")
def paper10(calibrated_store, tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    """One `acquire --simulated --step-deg 10` session (the real command line), read by the
    tests below (none writes to it)."""
    tmp = tmp_path_factory.mktemp("paper10")
    out = tmp / "s.h5"
    r = cli(tmp, "acquire", "--simulated", "--step-deg", "10", "--sample", str(QUICK_SAMPLE),
            "--out", str(out))  # fmt: skip
    assert r.returncode == 0, r.stderr
    return out, r


def test_simulated_paper_10deg_stores_calibrated_points(paper10):
    out, r = paper10
    assert "136 points, 136 reachable" in r.stdout  # the dry run
    # the store's records are used (the calibration service's one line)
    assert "calibration at acceptance 10 deg: reused dark of" in r.stdout
    assert "reference of" in r.stdout and "measured dark" not in r.stdout
    i = info(out)
    assert i["completed"] == i["planned"] == 136 and i["duplicates"] == 0
    assert i["status"] == "success" and i["calibration"] == ["dark", "reference"]
    s = read_session(out)
    p = s.points
    assert np.all(p["status"] == 0)
    assert np.all(np.isfinite(p["brdf"])) and np.all(np.isfinite(p["V"]))
    assert np.all(p["dark"] == pytest.approx(2e-13, rel=0.5))
    assert np.all(np.abs(p["lamp_output"] - 1.0) < 0.01)
    # V is consistent with the stored f (docs/conventions.md §3 with W = 1, F = 1)
    from estimation.brdf import visible_from_brdf

    V = visible_from_brdf(p["brdf"], p["phi_i"], p["phi_r"], 10.0, width=1.0, n=None)
    assert np.allclose(V, p["V"], rtol=1e-9, atol=1e-15)
    assert s.metadata["simulated"] is True


def test_estimate_from_session_recovers_profile(tmp_path):
    # normals on the 2.5 deg half-vector grid of a 5 deg plan: recoverable from it
    prof = tmp_path / "p.csv"
    alphas, lengths = [75.0, 110.0, 85.0, 120.0, 67.5], [1.0, 0.8, 0.6, 0.5, 0.7]
    x, z = [0.0], [0.0]
    for a, L in zip(alphas, lengths, strict=True):
        x.append(x[-1] + L * np.sin(np.radians(a)))
        z.append(z[-1] - L * np.cos(np.radians(a)))
    x, z = np.array(x) / x[-1], np.array(z) / x[-1]
    prof.write_text(
        "x,z\n" + "\n".join(f"{a:.15g},{b:.15g}" for a, b in zip(x, z, strict=True)) + "\n"
    )
    out = tmp_path / "s.h5"
    r = cli(tmp_path, "acquire", "--simulated", "--sample", str(prof), "--step-deg", "5",
            "--out", str(out), "--noise", "0.01")  # fmt: skip
    assert r.returncode == 0, r.stderr
    est = tmp_path / "e.csv"
    assert (
        main(["estimate", str(out), "--out", str(est), "--report", str(tmp_path / "r.json")]) == 0
    )
    got = read_profile(est)
    assert got.x.size == x.size
    err = np.max(np.hypot(got.x - x, got.z - z))
    assert err < 0.02  # within 2 % of the width
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["width"] == 1.0 and rep["input"]["step_deg"] == 5.0


def test_kill9_then_resume_completes_without_duplicates(tmp_path):
    out = tmp_path / "k.h5"
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "acquire", "--simulated", "--speed", "real",
         "--step-deg", "10", "--sample", str(QUICK_SAMPLE), "--out", str(out), "--no-progress"],
        cwd=ROOT, env=_env(tmp_path), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 30
        while _points_in(out) < 5 and time.monotonic() < deadline:
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.2)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()
    before = read_session(out)
    kept = set(int(i) for i in before.points["plan_index"])
    assert 5 <= len(kept) < 136 and not before.closed
    r = cli(tmp_path, "acquire", "--resume", str(out), "--speed", "fast", "--no-progress")
    assert r.returncode == 0, r.stderr
    i = info(out)
    assert i["completed"] == i["planned"] == 136
    assert i["duplicates"] == 0 and i["status"] == "success"
    after = read_session(out)
    # every point stored before the kill is still there, unchanged
    old = {int(p["plan_index"]): float(p["signal"]) for p in before.points}
    new = {int(p["plan_index"]): float(p["signal"]) for p in after.points}
    assert all(new[k] == v for k, v in old.items())
    # the live estimator of the resumed run saw every point of the session, not only the new
    # ones: its final estimate counts them all and equals the offline estimate
    assert after.estimates and after.estimates[-1].point_count == len(after.points) == 136
    est = tmp_path / "k.csv"
    assert main(["estimate", str(out), "--out", str(est)]) == 0
    np.testing.assert_allclose(read_profile(est).x, after.estimates[-1].x, atol=1e-12)


def test_ctrl_c_aborts_safely(tmp_path):
    out = tmp_path / "c.h5"
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "acquire", "--simulated", "--speed", "real",
         "--step-deg", "10", "--sample", str(QUICK_SAMPLE), "--out", str(out), "--no-progress"],
        cwd=ROOT, env=_env(tmp_path), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 30
        while _points_in(out) < 3 and time.monotonic() < deadline:
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "lamp off, arms parked" in err
    s = read_session(out)
    assert s.exit_status == "aborted" and s.closed
    assert any("arms parked" in m for _, _, m in s.log)
    assert 3 <= len(s.points) < 136


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--simulated"], "--out"),
        (["--out", "x.h5"], "--simulated"),
        (
            [
                "--simulated",
                "--plan",
                "config/plans/quick-check.toml",
                "--step-deg",
                "5",
                "--out",
                "x.h5",
            ],
            "--step-deg",
        ),  # fmt: skip
        (["--simulated", "--sample", "nope.csv", "--out", "x.h5"], "nope.csv"),
        (["--config", "nope.toml", "--out", "x.h5"], "nope.toml"),
        (["--resume", "nope.h5"], "nope.h5"),
    ],
)
def test_bad_input_exit_2(tmp_path, capsys, args, needle):
    os.chdir(ROOT)
    args = [a.replace("x.h5", str(tmp_path / "x.h5")) for a in args]
    assert main(["acquire", *args]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1


def test_existing_session_refused(tmp_path, capsys):
    out = tmp_path / "x.h5"
    out.write_bytes(b"")
    assert main(["acquire", "--simulated", "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err


def test_missing_port_in_config_stops_with_device_message(tmp_path, capsys):
    from app.config import dump_toml, read_toml

    d = read_toml(ROOT / "config" / "hardware-example.toml")
    d["detector"]["port"] = str(tmp_path / "no-such-tty")
    d["light_source"].update(host="127.0.0.1", port=9, reconnect_attempts=1, backoff_max_s=0.1)
    cfg = tmp_path / "c.toml"
    cfg.write_text(dump_toml(d))
    out = tmp_path / "s.h5"
    rc = main(["acquire", "--config", str(cfg), "--step-deg", "10", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1
    # ports are claimed before any device is talked to: the first one missing is named
    assert any(dev in err for dev in ("goniometer", "light source", "detector"))
    assert len(err.strip().splitlines()) == 1, err
    assert not out.exists()  # nothing measured, no session made


def test_simulated_without_records_calibrates_and_says_so(tmp_path):
    env_root = tmp_path / "fresh"
    r = subprocess.run(
        [sys.executable, "-m", "app", "acquire", "--simulated", "--plan",
         "config/plans/quick-check.toml", "--out", str(tmp_path / "q.h5"), "--no-progress"],
        cwd=ROOT, env={**os.environ, "MICROBRDF_DATA_DIR": str(env_root)},
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "measuring them" in r.stdout
    assert "measured dark, reference (acceptance" in r.stdout and "saved in" in r.stdout
    assert len(list((env_root / "calibrations").rglob("*.json"))) == 2
    s = read_session(tmp_path / "q.h5")
    assert sorted(s.calibration) == ["dark", "reference"]


def test_replay_streams_points_through_the_live_estimator(paper10, capsys):
    out, _ = paper10
    capsys.readouterr()
    assert main(["replay", str(out), "--json", "--no-progress", "--estimate-every", "50"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["points"] == 136 and summary["status"] == "success"
    # every 50 points (a request while the worker is busy replaces the waiting one) and at the end
    assert 1 <= summary["estimates"] <= 3
    last = summary["last_estimate"]
    assert last["point_count"] == 136 and last["x"][0] == 0.0


def test_live_estimator_never_blocks_and_publishes():
    import math

    from app.documents import PointDoc, StartDoc, StopDoc
    from app.plans import paper_plan
    from app.run.live_estimate import LiveEstimator
    from estimation.forward import visible_measure
    from estimation.profile import Profile

    prof = Profile(np.array([0.0, 0.5, 1.0]), np.array([0.0, -0.2, 0.0]))
    V = visible_measure(prof, 10.0)
    got = []
    live = LiveEstimator(lambda *a: got.append(a), every=40, step_deg=10.0)
    plan = paper_plan(10.0)
    live(StartDoc("u", 0, 0.0, plan.name, plan.to_toml(), planned=len(plan), to_do=len(plan)))
    t0 = time.perf_counter()
    worst = 0.0
    for k, p in enumerate(plan.points):
        v = V[round(p.phi_i_deg / 10) - 1, round(p.phi_r_deg / 10) - 1]
        doc = PointDoc("u", k + 1, 0.0, p.index, 90.0, {"light": p.phi_i_deg,
                       "detector": p.phi_r_deg, "tilt": 90.0}, {}, 1e-6, 0.0, 1, 0.0, 1.0,
                       visible=v)  # fmt: skip
        t = time.perf_counter()
        live(doc)
        worst = max(worst, time.perf_counter() - t)
    assert worst < 0.01  # a point never waits for an estimate
    assert live.wait_idle(30)
    live(StopDoc("u", 999, 0.0, "success"))
    live.close()
    assert got and got[-1][0] == 120 and math.isclose(got[-1][1], 90.0)
    x = np.array(got[-1][2])
    assert x[0] == 0.0 and len(x) == 3  # two facets found
    assert time.perf_counter() - t0 < 30
