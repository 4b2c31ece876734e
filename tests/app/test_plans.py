"""Plans: grid counts against brute force, reachability with reasons, dry-run ETA, ordering."""

from __future__ import annotations

import itertools
import math
import time
from pathlib import Path

import numpy as np
import pytest

from app.plans import (
    AxisMotion,
    HalfVectorSweep,
    Limits,
    MotionParams,
    Plan,
    check_plan,
    coords,
    dry_run,
    load_plan,
    move_crosses,
    paper_plan,
    parse_plan,
    points_plan,
    resolve_plan,
)
from app.plans.ordering import order_points, raster
from drivers.motion import simultaneous_move_time
from estimation.errors import InputError

ROOT = Path(__file__).resolve().parents[2]
MOTION = MotionParams()
LIMITS = Limits()


def brute(step: float, side: str = "lower"):
    phis = []
    k = 1
    while k * step < 180 - 1e-9:
        phis.append(round(k * step, 9))
        k += 1
    pairs = [
        (a, b)
        for a, b in itertools.product(phis, phis)
        if (side == "both") or (side == "lower" and a < b) or (side == "upper" and a > b)
    ]
    reach = {(a, b) for a, b in pairs if 5 <= a <= 175 and 5 <= b <= 175 and abs(a - b) >= 6}
    return pairs, reach


@pytest.mark.parametrize("step", [10.0, 5.0, 1.0])
def test_paper_counts_match_brute_force(step):
    plan = paper_plan(step)
    pairs, reach = brute(step)
    assert len(plan) == len(pairs)
    assert {(p.phi_i_deg, p.phi_r_deg) for p in plan.points} == set(pairs)
    assert [p.index for p in plan.points] == list(range(len(plan)))
    assert all(p.theta_deg == 90.0 for p in plan.points)
    check = check_plan(plan, LIMITS)
    assert {(p.phi_i_deg, p.phi_r_deg) for p in check.reachable} == reach
    assert len(check.reachable) + len(check.unreachable) == len(plan)
    # every half vector h on the s/2 grid that a reachable pair can have is there
    hs = {p.h_deg for p in check.reachable}
    assert hs == {(a + b) / 2 for a, b in reach}


def test_paper_sizes():
    # 1° grid: 179 angles, 179·178/2 pairs with phi_i < phi_r, 13,695 inside 5–175° and ≥ 6° apart
    assert len(paper_plan(1.0)) == 15931
    assert len(check_plan(paper_plan(1.0), LIMITS).reachable) == 13695
    both = Plan("b", (HalfVectorSweep((90.0,), 10.0, "both"),))
    assert len(both) == 17 * 17


def test_half_vector_canonical_order():
    plan = paper_plan(10.0)
    h = [p.h_deg for p in plan.points]
    assert h == sorted(h)  # sweeps in ascending h
    for _, group in itertools.groupby(plan.points, key=lambda p: p.h_deg):
        g = list(group)
        assert [p.phi_i_deg for p in g] == sorted(p.phi_i_deg for p in g)
        assert all(math.isclose(p.phi_i_deg + p.phi_r_deg, 2 * p.h_deg) for p in g)


def test_unreachable_points_are_listed_with_reasons():
    plan = points_plan("x", [(90, 30, 33), (90, 3, 60), (90, 100, 178), (90, 40, 80)])
    check = check_plan(plan, LIMITS)
    reasons = {p.index: r for p, r in check.unreachable}
    assert [p.index for p in check.reachable] == [3]
    assert reasons[0] == "arm separation 3 deg < minimum 6 deg"
    assert reasons[1] == "light 3 deg outside soft limits [5, 175]"
    assert reasons[2] == "detector 178 deg outside soft limits [5, 175]"


def _independent_eta(route, motion, start=None):
    axes = ("tilt", "light", "detector")
    pos = (
        [start[a] for a in axes]
        if start
        else [route[0].theta_deg, route[0].phi_i_deg, route[0].phi_r_deg]
    )
    total = 0.0
    for p in route:
        nxt = [p.theta_deg, p.phi_i_deg, p.phi_r_deg]
        total += simultaneous_move_time(
            [abs(b - a) for a, b in zip(pos, nxt, strict=True)],
            [motion.axes[a].velocity_deg_s for a in axes],
            [motion.axes[a].accel_deg_s2 for a in axes],
        )
        total += motion.settle_s + motion.integration_s + motion.overhead_s
        pos = nxt
    return total


def test_dry_run_eta_equals_sum_of_moves():
    motion = MotionParams(
        axes={
            "tilt": AxisMotion(20.0, 40.0),
            "light": AxisMotion(50.0, 100.0),
            "detector": AxisMotion(45.0, 200.0),
        },
        settle_s=0.15,
        integration_s=0.05,
        overhead_s=0.01,
    )
    plan = Plan("two planes", (HalfVectorSweep((60.0, 90.0), 10.0, "lower"),))
    start = {"tilt": 90.0, "light": 20.0, "detector": 160.0}
    dr = dry_run(plan, LIMITS, motion, start=start)
    route = order_points(check_plan(plan, LIMITS).reachable, motion, LIMITS, start=start).points
    assert dr.points == len(plan) and dr.reachable == len(route)
    assert dr.eta_s == pytest.approx(_independent_eta(route, motion, start), rel=1e-12)
    c = np.vstack([[90.0, 20.0, 160.0], coords(route)])
    travel = np.abs(np.diff(c, axis=0)).sum(axis=0)
    assert dr.motion_deg["tilt"] == pytest.approx(travel[0])
    assert dr.motion_deg["light"] == pytest.approx(travel[1])
    assert dr.side_changes == 0
    # an explicit order and a skip set
    order = [p.index for p in route][::-1]
    dr2 = dry_run(plan, LIMITS, motion, order=order, skip=order[:5])
    kept = [p for p in route[::-1] if p.index not in set(order[:5])]
    assert dr2.skipped == 5
    assert dr2.eta_s == pytest.approx(_independent_eta(kept, motion), rel=1e-12)
    assert "ETA" in dr2.summary()


def _assert_route_ok(route, points):
    assert sorted(p.index for p in route) == sorted(p.index for p in points)  # each once
    c = coords(route)
    crossings = move_crosses(c[:-1], c[1:], LIMITS, MOTION)
    return int(crossings.sum())


@pytest.mark.parametrize("step", [10.0, 5.0, 1.0])
def test_ordering_beats_raster_and_never_crosses(step):
    reach = check_plan(paper_plan(step), LIMITS).reachable
    t0 = time.perf_counter()
    o = order_points(reach, MOTION, LIMITS)
    elapsed = time.perf_counter() - t0
    assert _assert_route_ok(o.points, reach) == 0 == o.side_changes
    assert o.move_s < o.raster_move_s
    raster_route = raster(reach)
    from app.plans import route_time

    assert route_time(raster_route, MOTION)[0] == pytest.approx(o.raster_move_s)
    assert elapsed < 15.0  # seconds, not minutes (about 1 s for 1°)
    # lower bound: every move changes at least one arm by one step
    t_step = 2 * math.sqrt(step / MOTION.axes["light"].accel_deg_s2) if step < 30 else None
    if t_step:
        assert o.move_s >= (len(reach) - 1) * t_step - 1e-9
        assert o.move_s <= 1.02 * (len(reach) - 1) * t_step


def test_ordering_of_random_points_improves_and_keeps_sides_apart():
    rng = np.random.default_rng(7)
    pts = []
    while len(pts) < 600:
        a, b = rng.uniform(5, 175, 2).round(1)
        if abs(a - b) >= 6:
            pts.append((float(rng.choice([60.0, 90.0])), float(a), float(b)))
    plan = points_plan("random", pts)
    reach = check_plan(plan, LIMITS).reachable
    plain = order_points(reach, MOTION, LIMITS, improve=False)
    better = order_points(reach, MOTION, LIMITS)
    assert better.move_s < 0.8 * plain.move_s
    assert better.gain > 0.3
    # both sides present: exactly one move changes side, where the halves meet
    assert _assert_route_ok(better.points, reach) == 1 == better.side_changes
    sides = [p.side for p in better.points]
    assert sum(1 for a, b in zip(sides, sides[1:], strict=False) if a != b) == 1


def test_crossing_along_the_path_with_unequal_arm_speeds():
    a = np.array([[90.0, 10.0, 30.0]])
    b = np.array([[90.0, 100.0, 120.0]])  # same sign and separation at both ends
    same = MotionParams()
    fast_light = MotionParams(
        axes={
            "tilt": AxisMotion(30, 60),
            "light": AxisMotion(60, 120),
            "detector": AxisMotion(10, 20),
        }
    )
    assert not move_crosses(a, b, LIMITS, same)[0]
    assert move_crosses(a, b, LIMITS, fast_light)[0]  # the light arm overtakes mid-move


def test_toml_round_trip_and_examples():
    plan = Plan(
        "mix",
        (HalfVectorSweep((45.0, 90.0), 7.5, "upper", 20.0, 150.0),)
        + points_plan("p", [(90.0, 30.0, 150.0)]).sweeps,
    )
    again = parse_plan(plan.to_toml())
    assert again.points == plan.points and again.name == "mix"
    files = sorted((ROOT / "config" / "plans").glob("*.toml"))
    assert len(files) >= 3
    for f in files:
        p = load_plan(f)
        assert len(p) > 0 and p.source == str(f)
    assert len(resolve_plan("paper")) == 15931
    assert len(resolve_plan("paper@10")) == len(paper_plan(10.0))


def test_grid_sweep_from_range():
    p = parse_plan(
        'name = "g"\n[[sweep]]\nkind = "grid"\ntheta_deg = [90]\n'
        "phi_i_deg = {start = 10, stop = 30, step = 10}\nphi_r_deg = [100, 120]\n"
    )
    assert [(q.phi_i_deg, q.phi_r_deg) for q in p.points] == [
        (10, 100),
        (10, 120),
        (20, 100),
        (20, 120),
        (30, 100),
        (30, 120),
    ]
    assert p.step_deg == 10.0


@pytest.mark.parametrize(
    "text, match",
    [
        ('name = "x"\n[[sweep]]\nkind = "half-vector"\nstep_deg = 0\n', r"sweep\[0\]\.step_deg"),
        (
            'name = "x"\n[[sweep]]\nkind = "half-vector"\nstep_deg = 5\nsides = "left"\n',
            r"sweep\[0\]\.sides must be one of",
        ),
        ('name = "x"\n[[sweep]]\nkind = "spiral"\n', r"sweep\[0\]\.kind"),
        ('[[sweep]]\nkind = "half-vector"\nstep_deg = 5\n', r"key 'name' is required"),
        (
            'name = "x"\n[[sweep]]\nkind = "half-vector"\nstep_deg = 5\nstep = 3\n',
            r"unknown key 'sweep\[0\]\.step'",
        ),
        (
            'name = "x"\n[[sweep]]\nkind = "points"\npoints = [[90, 30]]\n',
            r"sweep\[0\]\.points\[0\] must be",
        ),
        (
            'name = "x"\n[[sweep]]\nkind = "points"\npoints = [[90, 30, 190]]\n',
            r"points\[0\] phi_r = 190 is outside",
        ),
        ('name = "x"\n[[sweep]]\nkind = "grid"\nphi_i_deg = [10]\n', r"sweep\[0\]\.phi_r_deg"),
        (
            'name = "x"\n[[sweep]]\nkind = "half-vector"\nstep_deg = 5\ntheta_deg = [0]\n',
            r"theta_deg = 0 is outside",
        ),
        ('name = "x"\n', r"at least one \[\[sweep\]\]"),
        ("name = \n", r"not valid TOML"),
    ],
)
def test_plan_errors_name_file_and_key(tmp_path, text, match):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(InputError, match=match) as info:
        load_plan(f)
    assert str(info.value).startswith(f"{f}: ")


def test_missing_plan_file():
    with pytest.raises(InputError, match="plan file not found"):
        resolve_plan("/nonexistent/plan.toml")
