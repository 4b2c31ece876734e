"""The estimator is deterministic: its stops count work (estimation.budget), not the clock.

The same input gives the same output bit for bit, on an idle machine and under a CPU hog; a
small budget stops at the same place on every run; the wall-clock guard, the only clock left,
is reported when it fires."""

import subprocess
import sys
import time

import numpy as np
import pytest

from estimation.budget import WorkBudget, active, charge_forward, forward_cost
from estimation.estimator import EstimateOptions, estimate_profile
from estimation.experiment import random_section
from estimation.forward import visible_measure


def _section(seed: int, index: int):
    """Section ``index`` of ``microbrdf experiment --seed seed`` (its generator and seeds)."""
    s = np.random.SeedSequence(seed).generate_state(index + 1)[index]
    return random_section(np.random.default_rng(int(s)), 1.0)


def _outputs(est):
    """Everything an estimate decides (not its timings)."""
    p = est.profile
    return (
        p.x.copy(),
        p.z.copy(),
        None if est.V_model is None else est.V_model.copy(),
        est.order,
        est.residual_max,
        est.residual_rms,
        est.joins_found,
        est.joins_reproducing,
        est.refined,
        tuple(est.notes),
        est.work["work_units"],
    )


def _assert_same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        if isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y)
        else:
            assert x == y


# section 525 of seed 0: refined candidates and the second chance (~0.5 s); 179: it searches
# and relaxes fillers for ~500k units without reproducing V (the budget is what stops it)
CASES = [(0, 525), (0, 179)]


@pytest.fixture
def cpu_hog():
    """Busy loops on every core for at most 60 s (killed when the test ends)."""
    code = "import time\nt = time.time() + 60\nwhile time.time() < t:\n    pass\n"
    procs = [subprocess.Popen([sys.executable, "-c", code]) for _ in range(2)]
    time.sleep(0.2)
    yield procs
    for p in procs:
        p.kill()
        p.wait(timeout=10)


@pytest.mark.parametrize("seed,index", CASES)
def test_the_same_input_gives_the_same_output_twice_and_under_load(seed, index, cpu_hog):
    truth = _section(seed, index)
    V = visible_measure(truth, 1.0)
    opts = EstimateOptions(time_budget_s=5.0, guard_s=120.0)
    first = estimate_profile(V, 1.0, opts)
    assert not first.guard_fired
    assert 0 < first.work["work_units"] <= first.work["work_limit"] * 1.05
    # the hog is running now: the clock runs slower against the work, the output must not move
    assert all(p.poll() is None for p in cpu_hog)
    loaded = estimate_profile(V, 1.0, opts)
    assert not loaded.guard_fired
    _assert_same(_outputs(first), _outputs(loaded))


def test_noisy_input_gives_the_same_output_twice():
    rng = np.random.default_rng(3)
    truth = _section(1, 7)
    V = visible_measure(truth, 1.0)
    data = V * (1 + 0.01 * rng.standard_normal(V.shape)) + 1e-3 * V.max() * rng.standard_normal(
        V.shape
    )
    opts = EstimateOptions(time_budget_s=2.0, guard_s=60.0, uncertainty=True)
    a, b = (estimate_profile(data, 1.0, opts) for _ in range(2))
    _assert_same(_outputs(a), _outputs(b))
    np.testing.assert_array_equal(a.vertex_std, b.vertex_std)


def test_a_small_budget_stops_deterministically():
    """A budget far below what the section needs: the estimate stops on counted work, at the
    same place twice, and uses about its limit (the last step in flight may overrun it)."""
    V = visible_measure(_section(0, 179), 1.0)
    opts = EstimateOptions(time_budget_s=0.05, guard_s=60.0)
    full = estimate_profile(V, 1.0, EstimateOptions(time_budget_s=5.0, guard_s=60.0))
    a, b = (estimate_profile(V, 1.0, opts) for _ in range(2))
    _assert_same(_outputs(a), _outputs(b))
    assert not a.guard_fired
    limit = a.work["work_limit"]
    assert limit == pytest.approx(0.05 * 1e6 * 0.6)
    assert a.work["work_units"] < 0.1 * full.work["work_units"]
    assert a.work["work_units"] <= 2.0 * limit
    assert a.report()["work"]["work_limit"] == limit


def test_the_wall_clock_guard_is_reported_when_it_fires():
    V = visible_measure(_section(0, 179), 1.0)
    est = estimate_profile(V, 1.0, EstimateOptions(time_budget_s=5.0, guard_s=1e-6))
    assert est.guard_fired
    assert est.report()["work"]["wall_clock_guard_fired"] is True
    assert any("wall-clock guard fired" in n for n in est.notes)
    assert est.profile is not None  # a best estimate is still returned
    quiet = estimate_profile(V, 1.0, EstimateOptions(time_budget_s=5.0, guard_s=120.0))
    assert quiet.report()["work"]["wall_clock_guard_fired"] is False
    assert not any("wall-clock guard" in n for n in quiet.notes)


def test_work_budget_units_and_forward_charging():
    b = WorkBudget(2.0, guard_s=100.0)
    assert b.limit == pytest.approx(2.0 * 1e6 * 0.6)
    assert not b.exhausted(0.5)
    with active(b):
        charge_forward(10, 179, evaluations=3)
        visible_measure(_section(0, 3), 1.0)
    n = _section(0, 3).n_facets
    assert b.used == pytest.approx(forward_cost(10, 179, 3) + forward_cost(n, 179))
    charge_forward(10, 179)  # no budget active: nothing charged
    assert b.used == pytest.approx(forward_cost(10, 179, 3) + forward_cost(n, 179))
    level = b.mark(0.25)
    assert not b.past(level)
    b.charge(0.25 * b.limit)
    assert b.past(level) and not b.guard_fired
    assert WorkBudget(1.0, guard_s=0.0).exhausted(1.0)  # the guard, not the work
