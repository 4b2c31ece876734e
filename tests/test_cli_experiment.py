"""The experiment command and its generator (docs/experiments.md)."""

from __future__ import annotations

import numpy as np

from app.cli import main
from estimation.experiment import GeneratorSettings, random_section


def test_generator_normals_on_and_off_the_bin_centres():
    for on_grid in (True, False):
        rng = np.random.default_rng(9)
        gen = GeneratorSettings(on_grid=on_grid)
        for _ in range(50):
            p = random_section(rng, 1.0, gen)
            m = np.floor(2 * p.alpha_deg + 0.5).astype(int)
            assert len(set(m)) == p.n_facets  # one facet a half-vector bin
            assert np.all(np.abs(p.alpha_deg - m / 2.0) <= 0.25 + 1e-9)  # inside its bin
            assert np.all((p.alpha_deg >= 15.0 - 1e-9) & (p.alpha_deg <= 165.0 + 1e-9))
            off = np.abs(p.alpha_deg - m / 2.0)
            if on_grid:
                assert off.max() < 1e-9
            else:
                assert off.min() > 0


def test_experiment_command_prints_its_table(capsys):
    assert main(["experiment", "--sections", "4", "--seed", "3", "--time-budget", "2"]) == 0
    out = capsys.readouterr().out
    assert "4 sections" in out and "BRDF reproduced" in out
    assert "wall-clock guard fired in 0 section(s)" in out
    assert main(["experiment", "--sections", "3", "--seed", "3", "--off-grid-normals"]) == 0
    assert "3 sections" in capsys.readouterr().out


def test_normals_pinned_tells_a_free_normal_from_a_pinned_one():
    """A lone facet is fully lit and shadows nothing: V is the same for any normal in its bin.
    In a V-groove each wall shadows the other, so turning either changes V."""
    from estimation.experiment import normals_pinned
    from estimation.forward import visible_measure
    from estimation.profile import Profile

    flat = Profile(np.array([0.0, 1.0]), np.array([0.0, 0.2]))
    assert not normals_pinned(flat, visible_measure(flat, 1.0), 1.0)
    groove = Profile(np.array([0.0, 1.0, 2.0]), np.array([0.0, -1.0, 0.0]))
    assert normals_pinned(groove, visible_measure(groove, 1.0), 1.0)
