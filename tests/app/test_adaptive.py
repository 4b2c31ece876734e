"""The adaptive plan (issue 16): the planner's rules on a virtual sample, the plan file, and
`microbrdf acquire --plan adaptive` end to end on the simulated instrument — accuracy with a
fraction of the raster's points, the decisions recorded, resume after kill -9 continuing the same
decisions, replay, bad input."""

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

from app.plans.adaptive import AdaptivePlanner, decisions_from_table, decisions_table, run_virtual
from app.plans.check import Limits
from app.plans.loader import parse_plan, resolve_plan
from app.plans.model import AdaptiveSettings, adaptive_plan
from app.session import read_session
from estimation.csvio import read_profile
from estimation.experiment import bin_fidelity, rough_section
from estimation.forward import visible_measure

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "config" / "examples" / "facets-half-degree.csv"


def _vertex_error(est, truth) -> float:
    e, t = est.normalised(), truth.normalised()
    a = np.stack([t.x - t.x[0], t.z - t.z[0]], 1)
    b = np.stack([e.x - e.x[0], e.z - e.z[0]], 1)
    return float(np.abs(a - b).max()) if a.shape == b.shape else float("inf")


def _measure_fn(prof, noise_rel=0.0, seed=0):
    V = visible_measure(prof, 1.0)
    n = np.random.default_rng(seed).standard_normal(V.shape)

    def measure(p):
        i, j = int(round(p.phi_i_deg)) - 1, int(round(p.phi_r_deg)) - 1
        return float(V[i, j] * (1 + noise_rel * n[i, j]))

    return measure


# ---------------------------------------------------------------------------- the plan
def test_adaptive_plan_round_trips_through_toml():
    plan = adaptive_plan(1.0, (60.0, 90.0), AdaptiveSettings(target=0.01, max_points=700))
    again = parse_plan(plan.to_toml(), "x")
    assert again.adaptive == plan.adaptive
    assert again.table().tobytes() == plan.table().tobytes()
    assert resolve_plan("adaptive").adaptive == AdaptiveSettings()
    assert resolve_plan("adaptive@2").step_deg == 2.0


@pytest.mark.parametrize(
    "table, msg",
    [
        ("target = 2.0", "adaptive.target"),
        ("max_points = 0", "adaptive.max_points"),
        ("max_minutes = -1.0", "adaptive.max_minutes"),
        ("colour = 1", "unknown key 'adaptive.colour'"),
    ],
)
def test_bad_adaptive_table_is_one_line(table, msg):
    from estimation.errors import InputError

    text = (
        'name = "a"\n[[sweep]]\nkind = "half-vector"\ntheta_deg = [90.0]\nstep_deg = 1.0\n'
        f"[adaptive]\n{table}\n"
    )
    with pytest.raises(InputError, match=msg.replace(".", r"\.")):
        parse_plan(text, "p.toml")


# ---------------------------------------------------------------------------- the planner
def test_planner_on_the_bundled_sample_reaches_the_target_with_few_points():
    prof = read_profile(SAMPLE)
    planner = AdaptivePlanner(adaptive_plan(1.0), Limits())
    route = run_virtual(planner, _measure_fn(prof, 0.01, seed=1))
    st = planner.status[90.0]
    assert planner.stopped and planner.stop_reason.startswith("stop: every plane done")
    assert len(route) <= 0.10 * planner.reachable_count
    assert len({p.index for p in route}) == len(route)  # no point twice
    assert _vertex_error(st.estimate.profile, prof) <= 0.02
    reasons = {d.reason.split(" ")[0] for d in planner.decisions}
    assert {"survey", "sweep", "edge"} <= reasons
    # the survey is one point a half-vector bin, nearest retro-reflection
    survey = [d for d in planner.decisions if d.reason.startswith("survey")]
    assert all(abs(d.phi_r - d.phi_i) <= 7.0 + 1e-9 for d in survey)


def test_resumed_planner_makes_the_same_decisions():
    """A planner rebuilt from the recorded decisions and the points measured so far (a kill in
    the middle of a batch) continues with exactly the decisions of an uninterrupted one."""
    prof = read_profile(SAMPLE)
    measure = _measure_fn(prof, 0.01, seed=2)
    plan = adaptive_plan(1.0)
    whole = AdaptivePlanner(plan, Limits())
    route = run_virtual(whole, measure)
    for cut in (100, 350, len(route) - 5):
        head = route[:cut]
        done = {p.index for p in head}
        batches = {d.batch for d in whole.decisions if d.is_point and d.index in done}
        recorded = [d for d in whole.decisions if d.batch <= max(batches)]
        table = decisions_table(recorded)  # through the session's row layout
        rows = np.zeros(len(head), [("plan_index", "<i8"), ("V", "<f8"), ("status", "<i1")])
        rows["plan_index"] = [p.index for p in head]
        rows["V"] = [measure(p) for p in head]
        again = AdaptivePlanner(plan, Limits())
        again.preload(decisions_from_table(table), rows)
        # where the uncertainty rule's motion costs start: from the decisions, not the arms
        assert again.last_position.index == [d.index for d in recorded if d.is_point][-1]
        # the engine orders what is left of the batch from where the arms stopped: any order
        rest = run_virtual(again, measure, order=lambda todo: todo[::-1])
        assert sorted(p.index for p in head + rest) == sorted(p.index for p in route)
        key = [(d.batch, d.index, d.reason) for d in again.decisions]
        assert key == [(d.batch, d.index, d.reason) for d in whole.decisions]


def test_point_budget_stops_the_run_and_says_so():
    prof = read_profile(SAMPLE)
    plan = adaptive_plan(1.0, settings=AdaptiveSettings(max_points=200))
    planner = AdaptivePlanner(plan, Limits())
    route = run_virtual(planner, _measure_fn(prof))
    assert len(route) == 200
    assert planner.stop_reason == "stop: point budget reached (200 points)"


def test_flat_mirror_has_one_face_and_stops():
    """A single facet: the survey finds one bin, its sweep is flat, the estimate is one facet."""
    from estimation.profile import Profile

    prof = Profile(np.array([0.0, 1.0]), np.array([0.0, 0.0]))
    planner = AdaptivePlanner(adaptive_plan(1.0), Limits())
    route = run_virtual(planner, _measure_fn(prof))
    assert planner.stopped
    assert len(route) < 400
    swept = {d.reason for d in planner.decisions if d.reason.startswith("sweep")}
    assert swept == {"sweep h=90"}


def test_undecidable_sample_is_reported_with_what_would_decide_it():
    """Two facets whose order only the pairs near retro-reflection (|phi_i - phi_r| < 6°) or
    outside the arms' range would tell: the plane is reported undecided, naming them, not a
    confident answer."""
    from estimation.profile import Profile

    # a symmetric V-groove and its mirror give the same V everywhere: nothing decides it
    a = np.radians(40.0)
    prof = Profile(np.array([0.0, np.sin(a), 2 * np.sin(a)]), np.array([0.0, -np.cos(a), 0.0]))
    from estimation.experiment import determined, instrument_mask

    # the oracle (every order of the true facets, on the arms' pairs): not determined
    assert not determined(prof, visible_measure(prof, 1.0), 1.0, mask=instrument_mask(1.0))
    planner = AdaptivePlanner(adaptive_plan(1.0), Limits())
    run_virtual(planner, _measure_fn(prof))
    st = planner.status[90.0]
    assert planner.stopped and "(undecided: plane 90)" in planner.stop_reason
    assert st.undecided and "undecided" in st.done_reason
    # and it says why: joins the reachable pairs cannot tell apart, or a facet they never see
    # whole (its length unmeasured)
    assert "joins reproduce V" in st.done_reason or "never lit and seen whole" in st.done_reason


# ---------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    from app.calibration_use import calibrate_simulated
    from app.run.sim_backend import SimulatedInstrument
    from calibration.records import CalibrationStore

    root = tmp_path_factory.mktemp("adaptive-data")
    store = CalibrationStore(root / "calibrations")
    with SimulatedInstrument(acceptance_deg=1.0) as inst:
        for rec in calibrate_simulated(inst, say=lambda _m: None).values():
            store.save(rec)
    return root


def _cli(data_dir: Path, *args: str, timeout: float = 240.0):
    env = dict(os.environ, MICROBRDF_DATA_DIR=str(data_dir), PYTHONPATH=str(ROOT))
    return subprocess.run(
        [sys.executable, "-m", "app", *args], cwd=ROOT, env=env, capture_output=True,
        text=True, timeout=timeout,
    )  # fmt: skip


def _decisions(path: Path) -> list[tuple[int, int, str]]:
    s = read_session(path)
    return [(d.batch, d.index, d.reason) for d in decisions_from_table(s.decisions)]


def test_acquire_adaptive_end_to_end_resume_after_kill_and_replay(data_dir, tmp_path):
    """acquire --plan adaptive on the simulated instrument: the estimate within 2 % of the width
    with at most 10 % of the raster's points; kill -9 in the middle, --resume: the decisions
    recorded before the kill kept as they are (and the uninterrupted run's, whose process read
    the same values up to there), every decided point measured once, the same stop; replay and
    info say why it stopped.

    After the restart the simulated lamp's flicker and the detector's reading noise are new
    draws, as on a real instrument, so the later decisions may differ where a rule sits on a
    threshold; that a resumed planner decides as an uninterrupted one on the same values is
    test_resumed_planner_makes_the_same_decisions's."""
    from app.run.estimate_job import estimate_plane
    from app.session_estimate import session_grids

    # the uninterrupted run and the one killed and resumed run side by side (two processes)
    whole, cut = tmp_path / "whole.h5", tmp_path / "cut.h5"
    env = dict(os.environ, MICROBRDF_DATA_DIR=str(data_dir), PYTHONPATH=str(ROOT))
    acquire = [sys.executable, "-m", "app", "acquire", "--simulated", "--plan", "adaptive",
               "--noise", "0", "--no-progress", "--out"]  # fmt: skip
    first = subprocess.Popen([*acquire, str(whole)], cwd=ROOT, env=env, text=True,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    proc = subprocess.Popen([*acquire, str(cut)], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    from app.session.reader import SessionTail

    # An outer guard only: on one CPU with a cold numba cache, two processes compiling side by
    # side take minutes before the first point (CI saw none within 120 s).
    deadline = time.monotonic() + 900
    n = 0
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                with SessionTail(cut) as tail:
                    n = max(n, len(tail.poll()))
            except Exception:
                pass  # the file is not yet there, or mid-write: read it again
            if n >= 380:  # past the survey, inside a later batch
                break
            time.sleep(0.02)
        ended = proc.poll()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    how = "ended" if ended is not None else "timed out"
    assert n >= 380, f"the run to kill had {n} points when it {how}"
    before = _decisions(cut)
    r2 = _cli(data_dir, "acquire", "--resume", str(cut), "--no-progress", timeout=900)
    out, err = first.communicate(timeout=900)
    assert first.returncode == 0, err
    assert "adaptive: stop: every plane done" in out
    s = read_session(whole)
    reachable = int(s.planned["reachable"].sum())
    assert len(s.points) <= 0.10 * reachable and s.duplicates == 0
    step, grids = session_grids(s)
    est = estimate_plane(grids[90.0], step)
    assert _vertex_error(est.profile, read_profile(SAMPLE)) <= 0.02

    assert 0 < n < len(s.points)
    assert 0 < len(before) and before == _decisions(whole)[: len(before)]
    assert r2.returncode == 0, r2.stderr
    after = _decisions(cut)
    assert after[: len(before)] == before and len(after) > len(before)
    assert after[-1][2] == "stop: every plane done"
    c = read_session(cut)
    decided = {i for _b, i, _r in after if i >= 0}
    assert c.duplicates == 0 and set(c.points["plan_index"].tolist()) == decided

    rp = _cli(data_dir, "replay", str(cut), "--no-estimate", "--json")
    assert rp.returncode == 0, rp.stderr
    summary = json.loads(rp.stdout)
    assert summary["adaptive"]["stopped"].startswith("stop: every plane done")
    info = _cli(data_dir, "info", str(cut))
    assert "adaptive" in info.stdout and "points decided" in info.stdout


@pytest.mark.parametrize(
    "args, msg",
    [
        (["--plan", "paper", "--target", "0.01"], "--target: only for an adaptive plan"),
        (["--plan", "adaptive", "--target", "5"], "--target: a fraction"),
        (["--plan", "adaptive", "--max-points", "0"], "--max-points: must be at least 1"),
        (["--plan", "adaptive", "--max-minutes", "-2"], "--max-minutes: must be a positive"),
    ],
)
def test_bad_adaptive_options_exit_2_in_one_line(data_dir, tmp_path, args, msg):
    r = _cli(data_dir, "acquire", "--simulated", *args, "--out", str(tmp_path / "x.h5"),
             timeout=60)  # fmt: skip
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and msg in lines[0]
    assert not (tmp_path / "x.h5").exists()


def test_gui_plan_tab_makes_the_adaptive_plan(qtbot):
    """The GUI's plan tab: the paper page with 'adaptive' checked gives the adaptive plan the
    run service runs (the same as `--plan adaptive`)."""
    from app.gui.plan_panel import PlanPanel

    panel = PlanPanel()
    qtbot.addWidget(panel)
    panel.select_builtin("adaptive@1")
    panel.adaptive_target.setValue(1.0)
    panel.adaptive_points.setValue(600)
    plan = panel.plan()
    assert plan.adaptive == AdaptiveSettings(target=0.01, max_points=600)
    assert plan.table().tobytes() == adaptive_plan(1.0).table().tobytes()


def test_rough_sample_stops_with_d_and_v_within_the_noise():
    """The rough stop rule (issue 16): on a rough virtual sample with 1 % noise the plane is
    done as 'rough' (no join search), and what was measured gives, on every bin that holds
    signal, d(h) — the largest V along the bin — and V along the bin (interpolated between the
    measured points in phi_i) within the noise of the truth at every reachable pair."""
    prof = rough_section(np.random.default_rng(3))
    V = visible_measure(prof, 1.0)
    planner = AdaptivePlanner(adaptive_plan(1.0), Limits())
    route = run_virtual(planner, _measure_fn(prof, 0.01, seed=1))
    st = planner.status[90.0]
    assert planner.stopped and planner.stop_reason.startswith("stop: every plane done")
    assert "rough" in st.done_reason and not st.undecided
    assert len(route) < 0.2 * planner.reachable_count  # not the raster
    d_err, v_err = bin_fidelity(planner.grid(90.0), V, planner.bin_cells(90.0), 1.0)
    assert len(d_err) >= 40  # a continuum of bins
    # 1 % noise: one sample's sigma is 1 % of its V; measured 3.2 % worst, 1.9 % median
    assert max(d_err) <= 0.045 and float(np.median(d_err)) <= 0.025, (max(d_err), d_err)
    assert max(v_err) <= 0.05 and float(np.median(v_err)) <= 0.03, (max(v_err), v_err)


def test_second_plane_survey_is_seeded_from_the_first_planes_estimate():
    """Several planes (the 3-D structure, §3.6): the second plane's first batch sweeps at once
    the bins of the facets of the first plane's estimate ("seed from plane 90: sweep h=…"; here
    the sample's own facets, the estimate being right), so it needs no sweep batch of its own
    for them; both planes reach an estimate within 2 % of the width."""
    from estimation.grid import half_vector_bin

    prof = read_profile(SAMPLE)
    plan = adaptive_plan(1.0, (90.0, 60.0))
    planner = AdaptivePlanner(plan, Limits())
    measure = _measure_fn(prof, 0.01, seed=3)
    route = run_virtual(planner, measure)
    assert planner.stopped and planner.stop_reason.startswith("stop: every plane done")
    assert [t for t in planner.thetas] == [90.0, 60.0]
    first = [d for d in planner.decisions if d.theta == 90.0 and d.is_point]
    second = [d for d in planner.decisions if d.theta == 60.0 and d.is_point]
    swept90 = {d.reason.split("h=")[1] for d in first if d.reason.startswith("sweep h=")}
    facets = {f"{m * 0.5:g}" for m in half_vector_bin(prof.alpha_deg, 1.0).tolist()}
    b0 = min(d.batch for d in second)
    seeds = [d for d in second if d.batch == b0 and d.reason.startswith("seed from plane 90")]
    assert seeds and {d.reason.split("h=")[1] for d in seeds} == facets
    # plane 90 is done before plane 60 starts; plane 60 sweeps no bin plane 90 seeded
    assert max(d.batch for d in first) < b0
    assert not {d.reason.split("h=")[1] for d in second if d.reason.startswith("sweep h=")} & (
        swept90
    )
    for theta in (90.0, 60.0):
        st = planner.status[theta]
        assert st.state == "done" and st.estimate is not None
        assert _vertex_error(st.estimate.profile, prof) <= 0.02, theta
    assert len(route) <= 0.10 * planner.reachable_count
    # resumed after plane 90's last point (a planner that never made plane 90's estimates):
    # the same seeds, the same decisions
    head = [p for p in route if p.theta_deg == 90.0]
    recorded = [d for d in planner.decisions if d.batch < b0]
    rows = np.zeros(len(head), [("plan_index", "<i8"), ("V", "<f8"), ("status", "<i1")])
    rows["plan_index"] = [p.index for p in head]
    rows["V"] = [measure(p) for p in head]
    again = AdaptivePlanner(plan, Limits())
    again.preload(decisions_from_table(decisions_table(recorded)), rows)
    run_virtual(again, measure)
    key = [(d.batch, d.index, d.reason) for d in again.decisions]
    assert key == [(d.batch, d.index, d.reason) for d in planner.decisions]
