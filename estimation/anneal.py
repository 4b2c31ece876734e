"""Order search by simulated annealing on the forward model (beyond the paper).

When the occluders cannot pin a join — many faces, several facets sharing a half-vector bin (real
surfaces), noise — the order of the main faces is searched directly: minimise the relative L2
distance ‖V(order) − V_data‖ / ‖V_data‖ over the measured samples, with moves that swap two faces,
move one, or reverse a run, accepted by the Metropolis rule at a temperature that falls
geometrically with the steps taken (2 % of the starting misfit to 1e-6 of that at the last step).
Each step costs one forward model, O(G·N) (estimation.forward); the number of steps is fixed
before the first one (:func:`anneal_steps`, from a share of the work budget), so the result does
not depend on the clock. Only the work budget's wall-clock guard (estimation.budget) may stop it
early, and the estimate's report then says so.
"""

from __future__ import annotations

import numpy as np

from estimation import budget as work
from estimation import linalg
from estimation.forward import visible_measure
from estimation.join import vertices_of
from estimation.profile import Profile

#: Units of one annealing step besides its forward model: the move, the profile, the misfit's
#: norm over the grid (per grid cell; benchmarks/budget.py).
_STEP_CELL_UNITS = 0.006


def step_cost(n_facets: int, n_directions: int) -> float:
    """Work units of one annealing step of ``n_facets`` faces on a grid of ``n_directions``."""
    return work.forward_cost(n_facets, n_directions) + _STEP_CELL_UNITS * n_directions**2


def anneal_steps(units: float, n_facets: int, n_directions: int, max_steps: int = 200_000) -> int:
    """How many steps ``units`` of work buy (at least 1, at most ``max_steps``)."""
    return int(min(max_steps, max(1, units // step_cost(n_facets, n_directions))))


def order_cost(order, vectors, V, mask, step_deg, norm_v: float | None = None) -> float:
    """Relative L2 misfit of the join ``order`` of face ``vectors`` against ``V`` on ``mask``
    (``norm_v``: ‖V[mask]‖, if the caller has it)."""
    v = vertices_of(order, vectors)
    Vm = visible_measure(Profile(v[:, 0], v[:, 1]), step_deg)
    if norm_v is None:
        norm_v = linalg.norm(V[mask])
    return linalg.norm((Vm - V)[mask]) / norm_v


def anneal_order(
    vectors, V, step_deg, order0, steps: int, seed: int = 0
) -> tuple[tuple[int, ...], float, int]:
    """Improve ``order0`` with ``steps`` annealing steps. Returns (order, cost, steps taken):
    fewer than ``steps`` only when the active work budget's wall-clock guard fired."""
    mask = np.isfinite(V)
    Vz = np.where(mask, V, 0.0)
    rng = np.random.default_rng(seed)
    order = list(order0)
    n = len(order)
    norm_v = linalg.norm(Vz[mask])
    cost = order_cost(order, vectors, Vz, mask, step_deg, norm_v)
    best, best_cost = list(order), cost
    if n < 2 or steps < 1:
        return tuple(order), cost, 0
    budget = work.current()
    extra = _STEP_CELL_UNITS * V.size
    # the temperature falls with the steps taken: from 2 % of the starting cost to 1e-6 of that
    # at the last step, the same schedule however loaded the machine
    T0 = 0.02 * cost + 1e-12
    taken = 0
    for k in range(steps):
        if budget is not None:
            if k % 64 == 0 and budget.guard():
                break
            budget.charge(extra)
        T = T0 * 1e-6 ** (k / steps)
        taken += 1
        trial = list(order)
        kind = rng.integers(3)
        i, j = sorted(rng.choice(n, 2, replace=False))
        if kind == 0:
            trial[i], trial[j] = trial[j], trial[i]
        elif kind == 1:
            trial[i : j + 1] = trial[i : j + 1][::-1]
        else:
            trial.insert(j, trial.pop(i))
        c = order_cost(trial, vectors, Vz, mask, step_deg, norm_v)
        if c < cost or rng.random() < np.exp((cost - c) / T):
            order, cost = trial, c
            if c < best_cost:
                best, best_cost = list(trial), c
    return tuple(best), best_cost, taken
