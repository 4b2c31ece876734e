"""The calibration service's rule (app/run/calibrations.py), on the real simulated instrument:
a reference made at another acceptance is not reused; a mirror zero whose corrected offsets
are already the config's is not applied twice; a stop between two steps starts no further one."""

from __future__ import annotations

import pytest

from app.run.calibrations import MemoryStore, calibrate, valid, zero_in_config
from app.run.procedure import ProcedureAborted, StepHook
from app.run.sim_backend import SimulatedInstrument
from calibration.records import CalibrationRecord


@pytest.fixture
def inst():
    with SimulatedInstrument(acceptance_deg=2.0, noise_rel=0.0) as i:
        yield i


def test_a_reference_of_another_acceptance_is_measured_again(inst):
    store = MemoryStore()
    lines: list[str] = []
    first = calibrate(inst, need=("dark", "reference"), store=store, say=lines.append)
    assert first.measured == ["dark", "reference"]
    again = calibrate(inst, need=("dark", "reference"), store=store, say=lines.append)
    assert again.measured == [] and again.reused == ["dark", "reference"]
    inst.set_acceptance(5.0)
    other = calibrate(inst, need=("dark", "reference"), store=store, say=lines.append)
    assert other.reused == ["dark"] and other.measured == ["reference"]
    assert other.records["reference"].values["acceptance_deg"] == 5.0
    assert not valid(first.records["reference"], inst.name, 5.0)
    assert lines[-1].startswith("calibration at acceptance 5 deg: reused dark of ")
    assert "measured reference (acceptance 5 deg; no mirror zero)" in lines[-1]


def _zero(inst, error: float, corrected: float) -> CalibrationRecord:
    return CalibrationRecord(
        kind="mirror_zero",
        instrument=inst.name,
        values={
            "sum_error_deg": error,
            "light_zero_error_deg": 0.0,
            "detector_zero_error_deg": error,
            "detector_zero_offset_deg": corrected,
            "acceptance_deg": 2.0,
        },
    )


def test_a_mirror_zero_already_in_the_config_is_not_applied_twice(inst):
    now = float(inst.gonio.config.axis("detector").zero_offset_deg)
    store = MemoryStore()
    # measured against another config (corrected offset = now + 0.5): applied
    store.save(_zero(inst, 0.5, now + 0.5))
    lines: list[str] = []
    applied = calibrate(inst, measure=("reference",), store=store, say=lines.append)
    assert applied.records["reference"].values["detector_zero_error_deg"] == 0.5
    assert "mirror zero of" in lines[-1] and "applied" in lines[-1]
    # the operator put the corrected offset into the config: not applied again
    store.save(_zero(inst, 0.5, now))
    assert zero_in_config(store.latest("mirror_zero", inst.name), inst)
    skipped = calibrate(inst, measure=("reference",), store=store, say=lines.append)
    assert skipped.records["reference"].values["detector_zero_error_deg"] == 0.0
    assert "already in the config" in lines[-1]


def test_a_stopped_sequence_measures_nothing_more(inst):
    store = MemoryStore()
    hook = StepHook()

    def stop_after_dark(kind, rec, path):
        if kind == "dark":
            hook.abort("operator pressed Abort")

    with pytest.raises(ProcedureAborted):
        calibrate(
            inst, measure=("dark", "mirror_zero", "reference"), store=store, hook=hook,
            on_record=stop_after_dark,
        )  # fmt: skip
    assert [r.kind for r in store.records] == ["dark"]
    assert inst.devices.lamp.is_on is False
