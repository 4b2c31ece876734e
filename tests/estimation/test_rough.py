"""The rough-surface path of the estimator (more main faces than the join search takes): faces
split into pieces, ordered on V by annealing, refined. Judged by the forward model against the
no-shadow baseline (every sample of a bin at its d(h)), which is what an estimate that gets the
shadowing wrong degrades to."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from estimation.csvio import read_profile
from estimation.estimator import EstimateOptions, estimate_profile, rough_pieces
from estimation.faces import half_vector_lines
from estimation.forward import visible_measure
from estimation.profile import Profile

REAL = Path(__file__).resolve().parents[2] / "config" / "examples" / "xy-1.txt"


def test_rough_pieces_follow_the_face_lengths_with_a_floor_of_two():
    d = np.array([1.0, 1.2, 0.9, 1.1, 12.0, 3.0])
    got = rough_pieces(d)
    ell = np.percentile(d, 25.0)
    np.testing.assert_array_equal(got, np.maximum(2, np.rint(d / ell)).astype(int))
    assert got[4] >= 10 and got[:4].tolist() == [2, 2, 2, 2]


def _no_shadow(V: np.ndarray, step_deg: float) -> np.ndarray:
    D = np.zeros_like(V)
    for line in half_vector_lines(V, step_deg):
        i = np.rint(line.phi_a / step_deg - 1).astype(int)
        j = np.rint(line.phi_b / step_deg - 1).astype(int)
        D[i, j] = D[j, i] = line.value.max()
    return D


def test_real_profile_piece_reproduces_the_shadowing():
    p0 = read_profile(REAL)
    p = Profile(p0.x[:40] - p0.x[0], p0.z[:40] - p0.z[0])  # 39 facets, 26 bins
    V = visible_measure(p, 1.0)
    est = estimate_profile(V, 1.0, EstimateOptions(time_budget_s=4.0))
    assert "pieces" in est.notes[0]
    rel = np.linalg.norm(est.V_model - V) / np.linalg.norm(V)
    base = np.linalg.norm(_no_shadow(V, 1.0) - V) / np.linalg.norm(V)
    assert base > 0.3  # the shadowing is a third of the signal
    assert rel < 0.1, rel  # measured 0.017–0.044 with 3–6 s on the 2-core machine
    # the estimate is made of mirror facets in the measured bins: no V in a bin the data has
    # none in
    ii, jj = np.indices(V.shape)
    empty = ~np.isin(ii + jj, np.unique((ii + jj)[V > 0]))
    assert np.all(est.V_model[empty] == 0)
