"""The instrument: real drivers over the in-process emulators, lamp off on close, true zero
error, the in-process port handler, set_sample."""

from __future__ import annotations

import threading

import pytest

from app.run.sim_backend import SimulatedInstrument
from drivers.sim.virtual_sample import LambertianStandard, MirrorSample


def _threads() -> set[str]:
    return {t.name for t in threading.enumerate()}


def test_simulated_instrument_moves_reads_and_closes_lamp_off():
    before = _threads()
    inst = SimulatedInstrument(acceptance_deg=1.0, noise_rel=0.0)
    with inst:
        lamp_emu = inst.devices.lamp
        m = inst.gonio.move({"light": 40.0, "detector": 140.0})
        assert m["light"] == pytest.approx(40.0, abs=0.1)
        assert m["detector"] == pytest.approx(140.0, abs=0.1)
        true = inst.devices.true_angles()
        assert true["light"] == pytest.approx(m["light"], abs=1e-9)
        inst.lamp.on(1.0)
        inst.lamp.wait_ready(10.0)
        assert lamp_emu.is_on
        inst.set_sample(LambertianStandard(0.5))
        r = inst.detector.read(1)
        # signal of the standard: R·E·(rho/2)·sin·sin·Δ (A), 0.5 A/W, 1e-3 W per unit length
        import math

        expect = (
            0.5
            * 1e-3
            * 0.25
            * math.sin(math.radians(true["light"]))
            * math.sin(math.radians(true["detector"]))
            * math.radians(1.0)
            * lamp_emu.output()
        )
        assert r.value == pytest.approx(expect, rel=0.02)
        inst.set_sample(inst.sample_under_test)
    assert not lamp_emu.is_on  # switched off by close
    assert _threads() <= before | {"MainThread"}


def test_true_zero_error_shifts_the_specular_peak():
    err = {"light": 0.3, "detector": -0.1}
    with SimulatedInstrument(zero_error_deg=err, noise_rel=0.0, acceptance_deg=0.5) as inst:
        inst.set_sample(MirrorSample(beam_divergence_deg=0.05))
        inst.lamp.on(1.0)
        inst.lamp.wait_ready(10.0)
        m = inst.gonio.move({"light": 40.0, "detector": 140.0})
        true = inst.devices.true_angles()
        assert true["light"] - m["light"] == pytest.approx(0.3, abs=1e-9)
        assert true["detector"] - m["detector"] == pytest.approx(-0.1, abs=1e-9)
        # the driver's 140 is truly 139.9; with light truly 40.3 the peak sits at driver
        # detector = 180 - 40.3 + 0.1 = 139.8
        vals = {}
        for d in (139.4, 139.8, 140.2):
            inst.gonio.move({"detector": d})
            vals[d] = inst.detector.read(1).value
        assert vals[139.8] > vals[139.4] and vals[139.8] > vals[140.2]


def test_in_process_port_handler_path():
    with SimulatedInstrument(use_pty=False) as inst:
        assert inst.config.goniometer.port == "inprocess:dynamixel"
        m = inst.gonio.move({"light": 30.0, "detector": 100.0})
        assert m["detector"] == pytest.approx(100.0, abs=0.1)


def test_run_settings_follow_the_config():
    with SimulatedInstrument() as inst:
        s = inst.run_settings(dark_a=1e-12)
        assert s.settle_s == inst.config.run.settle_s and s.dark_a == 1e-12
        assert s.limits.axes["light"] == (5.0, 175.0) and s.limits.min_separation_deg == 6.0
        assert s.sleep is not None  # fast: the settle passes in simulated time
        assert "[goniometer]" in s.config_toml and inst.devices.dynamixel_port in s.config_toml
