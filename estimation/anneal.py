"""Order search by simulated annealing on the forward model (beyond the paper).

When the occluders cannot pin a join — many faces, several facets sharing a half-vector bin (real
surfaces), noise — the order of the main faces is searched directly: minimise the relative L2
distance ‖V(order) − V_data‖ / ‖V_data‖ over the measured samples, with moves that swap two faces,
move one, or reverse a run, accepted by the Metropolis rule at a temperature that falls
geometrically with the time used (2 % of the starting misfit to 1e-6 of that at the deadline).
Each step costs one forward model, O(G·N) (estimation.forward).
"""

from __future__ import annotations

import time

import numpy as np

from estimation.forward import visible_measure
from estimation.join import vertices_of
from estimation.profile import Profile


def order_cost(order, vectors, V, mask, step_deg) -> float:
    """Relative L2 misfit of the join ``order`` of face ``vectors`` against ``V`` on ``mask``."""
    v = vertices_of(order, vectors)
    Vm = visible_measure(Profile(v[:, 0], v[:, 1]), step_deg)
    return float(np.linalg.norm((Vm - V)[mask]) / np.linalg.norm(V[mask]))


def anneal_order(
    vectors, V, step_deg, order0, deadline: float, seed: int = 0, max_steps: int = 200_000
) -> tuple[tuple[int, ...], float, int]:
    """Improve ``order0`` until ``deadline`` (perf_counter s). Returns (order, cost, steps)."""
    mask = np.isfinite(V)
    Vz = np.where(mask, V, 0.0)
    rng = np.random.default_rng(seed)
    order = list(order0)
    n = len(order)
    cost = order_cost(order, vectors, Vz, mask, step_deg)
    best, best_cost = list(order), cost
    if n < 2:
        return tuple(order), cost, 0
    # the temperature falls with the time used, not the steps taken: from 2 % of the starting
    # cost to 1e-6 of that at the deadline, however many steps fit (a loaded machine fits fewer,
    # and a per-step schedule then stopped still hot: xy-1 6.4 % against 3.6 %)
    T0 = 0.02 * cost + 1e-12
    t_start = time.perf_counter()
    span = max(deadline - t_start, 1e-9)
    T = T0
    steps = 0
    while steps < max_steps:
        now = time.perf_counter()
        if now >= deadline:
            break
        T = T0 * 1e-6 ** ((now - t_start) / span)
        steps += 1
        trial = list(order)
        kind = rng.integers(3)
        i, j = sorted(rng.choice(n, 2, replace=False))
        if kind == 0:
            trial[i], trial[j] = trial[j], trial[i]
        elif kind == 1:
            trial[i : j + 1] = trial[i : j + 1][::-1]
        else:
            trial.insert(j, trial.pop(i))
        c = order_cost(trial, vectors, Vz, mask, step_deg)
        if c < cost or rng.random() < np.exp((cost - c) / T):
            order, cost = trial, c
            if c < best_cost:
                best, best_cost = list(trial), c
    return tuple(best), best_cost, steps
