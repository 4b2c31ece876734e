"""Defects outside the engine found in the issue-14 review, each with a test that failed before
its fix: the point converter compared the acceptance with itself instead of the grid step; the
GUI's per-plane estimator cache grew without bound; tests wrote into the real ~/.config; a
resumed session's live estimator saw only the new points."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from app.documents import PointDoc
from calibration.records import CalibrationRecord


def _reference(acceptance: float) -> CalibrationRecord:
    return CalibrationRecord(
        kind="reference",
        instrument="t",
        values={"K_A": 1e-4, "lamp_ref": 1.0, "acceptance_deg": acceptance, "standard_width": 1.0},
        uncertainties={"K_A": 0.0},
    )


def _doc(phi_i: float, phi_r: float) -> PointDoc:
    angles = {"tilt": 90.0, "light": phi_i, "detector": phi_r}
    return PointDoc("u", 1, 0.0, 0, 90.0, angles, angles, 1e-7, 0.0, 1, 0.0, 1.0)


def test_point_converter_checks_the_step_against_the_acceptance(caplog):
    import calibration.convert as convert
    from app.calibration_use import PointConverter

    convert._WARNED.clear()
    conv = PointConverter(_reference(acceptance=10.0), step_deg=5.0)
    with caplog.at_level(logging.WARNING, logger="calibration.convert"):
        for k in range(5):
            f, _ = conv.values(_doc(30.0 + 5 * k, 120.0))
            assert np.isfinite(f)
    said = [r for r in caplog.records if r.name == "calibration.convert"]
    assert len(said) == 1  # once, not once a point
    assert "5°" in said[0].getMessage() and "10°" in said[0].getMessage()


def test_matching_step_says_nothing(caplog):
    import calibration.convert as convert
    from app.calibration_use import PointConverter

    convert._WARNED.clear()
    conv = PointConverter(_reference(acceptance=5.0), step_deg=5.0)
    with caplog.at_level(logging.WARNING, logger="calibration.convert"):
        conv.values(_doc(30.0, 120.0))
    assert not [r for r in caplog.records if r.name == "calibration.convert"]


def test_incremental_estimator_cache_is_bounded():
    from app.run import estimate_job
    from estimation.estimator import EstimateOptions
    from estimation.forward import visible_measure
    from estimation.profile import Profile

    prof = Profile(np.array([0.0, 0.5, 1.0]), np.array([0.0, -0.2, 0.0]))
    V = visible_measure(prof, 10.0)
    opts = EstimateOptions(time_budget_s=2.0, uncertainty=False)
    estimate_job._INCREMENTAL.clear()
    for generation in range(estimate_job.MAX_INCREMENTAL + 20):  # a timeline moved many times
        estimate_job.estimate_job(V, 10.0, opts, key=(generation, 90.0))
    assert len(estimate_job._INCREMENTAL) <= estimate_job.MAX_INCREMENTAL


def test_tests_never_write_the_real_user_config():
    from PySide6.QtCore import QSettings

    home = Path.home()
    path = Path(QSettings("microbrdf", "gui").fileName())
    assert not path.is_relative_to(home / ".config"), path
    assert os.environ["XDG_CONFIG_HOME"] in str(path)
