"""``microbrdf calibrate`` on the simulated instrument of app/instrument.py."""

from __future__ import annotations

import pytest

from app.cli import main
from calibration.records import CalibrationStore


def test_calibrate_all_simulated(tmp_path, capsys):
    store = tmp_path / "store"
    rc = main(
        ["calibrate", "all", "--simulated", "--zero-error", "0", "0.25", "--noise", "0.002",
         "--seed", "3", "--store", str(store)]
    )  # fmt: skip
    out = capsys.readouterr().out
    assert rc == 0, out
    s = CalibrationStore(store)
    recs = {r.kind: r for r in s.list(instrument="simulated")}
    assert sorted(recs) == ["dark", "detector_range", "mirror_zero", "reference"]
    zero = recs["mirror_zero"]
    assert zero.value("detector_zero_error_deg") == pytest.approx(0.25, abs=0.01)
    ref = recs["reference"]
    # the simulator's responsivity 0.5 A/W and irradiance 1e-3 at full output, unit width
    assert ref.value("K_A") == pytest.approx(0.5 * 1e-3 * ref.value("lamp_ref"), rel=3e-3)
    assert ref.value("detector_zero_error_deg") == zero.value("detector_zero_error_deg")
    assert "K_A = " in out and " ± " in out and "saved " in out


def test_calibrate_needs_a_source(capsys):
    assert main(["calibrate", "dark"]) == 2
    assert "--simulated" in capsys.readouterr().err


def test_calibrate_bad_rho(tmp_path, capsys):
    rc = main(["calibrate", "reference", "--simulated", "--rho", "1.5", "--store", str(tmp_path)])
    assert rc == 2
    assert "--rho" in capsys.readouterr().err
