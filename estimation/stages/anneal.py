"""Stage 5 of the estimator: when the occluders pinned no join that reproduces V, search the
order of the faces on V itself by simulated annealing (estimation.anneal)."""

from __future__ import annotations

import numpy as np

from estimation.budget import WorkBudget
from estimation.forward import visible_measure
from estimation.join import vertices_of
from estimation.profile import Profile
from estimation.stages.common import JoinCandidate, residual


def anneal_join(
    best: JoinCandidate,
    vectors: np.ndarray,
    V: np.ndarray,
    mask: np.ndarray,
    step_deg: float,
    grid_size: int,
    share: float,
    budget: WorkBudget,
) -> tuple[JoinCandidate, int] | None:
    """The order annealed from ``best``'s on ``share`` of the budget (at most what is left to
    75 %): (the annealed join with ``best``'s extensions, the steps taken) if it fits V better
    in rms, else None. ``vectors``: the faces' vectors as the join stage joined them."""
    from estimation.anneal import anneal_order, anneal_steps

    units = min(budget.left(0.75), share * budget.limit)
    steps = anneal_steps(units, len(vectors), grid_size)
    new_order, _, steps = anneal_order(vectors, V, step_deg, best.order, steps)
    verts = vertices_of(new_order, vectors)
    cand = Profile(verts[:, 0], verts[:, 1])
    Vc = visible_measure(cand, step_deg)
    cmax, crms = residual(Vc, V, mask)
    if crms < best.rms:
        return JoinCandidate(crms, cmax, new_order, cand, Vc, best.ext), steps
    return None
