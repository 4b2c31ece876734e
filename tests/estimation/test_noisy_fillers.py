"""With noise, fillers must earn their place (estimation.stages.refine.without_fillers_if_as_good).

Four noisy instrument sections of the experiment (`microbrdf experiment --seed 5 --noise 0.01 0
--instrument`, 300 sections: 12 recovered only with the rule, none lost by it) whose estimate,
without the rule, keeps hidden facets that only stand in for noisy occluders, and so misses the
true profile; with it the faces alone fit V as well and the true profile is recovered."""

from __future__ import annotations

import numpy as np
import pytest

import estimation.stages.refine as refine
from estimation.experiment import GeneratorSettings, section_job

SEEDS = [3839462014, 388738252, 2650269019, 4040341941]


def _job(seed: int) -> tuple:
    return (seed, 1.0, (0.01, 0.0), True, GeneratorSettings(), 5.0)


@pytest.mark.parametrize("seed", SEEDS)
def test_fillers_that_buy_no_fit_are_dropped_and_the_section_recovered(seed, monkeypatch):
    out = section_job(_job(seed))
    assert out.recovered and out.reproduced, out
    # the same section with fillers kept whatever they buy: not recovered
    monkeypatch.setattr(refine, "FILLER_CHI2", -np.inf)
    kept = section_job(_job(seed))
    assert not kept.recovered, kept
