"""The virtual sample and world: the detector's reading is the forward model's physics.

V is computed independently here: a closed form for a symmetric V-groove (a finite profile in
empty space) and Fresnel from the textbook formula for a real index.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.detector import DetectorConfig, ScpiDetector
from drivers.light_source import LampConfig, ModbusLightSource
from drivers.sim.clock import SimClock
from drivers.sim.lamp_server import LampControllerEmulator, LampPhysics
from drivers.sim.scpi_detector import DetectorEmulatorConfig, ScpiDetectorEmulator
from drivers.sim.virtual_sample import LambertianStandard, MirrorSample, ProfileSample
from drivers.sim.world import SimWorld
from estimation.profile import Profile

BETA = 30.0  # V-groove facet slope, degrees
WIDTH = 2.0
RESP, E0, ACC, LAMP = 0.45, 2e-3, 1.0, 0.8


def vgroove() -> Profile:
    d = 0.5 * WIDTH * math.tan(math.radians(BETA))
    return Profile(np.array([0.0, 0.5 * WIDTH, WIDTH]), np.array([0.0, -d, 0.0]))


def _lit_from_top(phi: float) -> float:
    """Lit (or seen) fraction of the LEFT facet, measured from its top, for direction phi."""
    if phi >= 180.0 - BETA:  # facet (alpha = 90 − beta) faces away
        return 0.0
    if phi >= 90.0:
        return 1.0
    t = math.tan(math.radians(phi))
    return min(1.0, 2.0 * t / (math.tan(math.radians(BETA)) + t))


def v_closed_form(phi_i: float, phi_r: float) -> float:
    """V of the V-groove for a pair whose half vector lands exactly on one facet's alpha."""
    length = 0.5 * WIDTH / math.cos(math.radians(BETA))
    h = 0.5 * (phi_i + phi_r)
    if math.isclose(h, 90.0 - BETA):
        return length * min(_lit_from_top(phi_i), _lit_from_top(phi_r))
    if math.isclose(h, 90.0 + BETA):  # the right facet is the mirror image
        return length * min(_lit_from_top(180.0 - phi_i), _lit_from_top(180.0 - phi_r))
    raise ValueError("pair not on a facet")


def fresnel_dielectric(theta: float, n: float) -> float:
    ci = math.cos(theta)
    ct = math.sqrt(1.0 - (math.sin(theta) / n) ** 2)
    rs = (ci - n * ct) / (ci + n * ct)
    rp = (n * ci - ct) / (n * ci + ct)
    return 0.5 * (rs * rs + rp * rp)


class Arms:
    """Settable true angles, standing in for the goniometer emulator."""

    def __init__(self, light: float = 60.0, detector: float = 120.0, tilt: float = 90.0) -> None:
        self.angles = {"light": light, "detector": detector, "tilt": tilt}

    def set(self, light: float, detector: float) -> None:
        self.angles.update(light=light, detector=detector)

    def __call__(self) -> dict[str, float]:
        return dict(self.angles)


def _world(sample, arms: Arms, lamp=lambda: LAMP) -> SimWorld:
    return SimWorld(SimClock("fast"), sample, lamp, arms, RESP, E0, ACC)


PAIRS_LEFT = [(30.0, 90.0), (40.0, 80.0), (80.0, 40.0), (20.0, 100.0), (110.0, 10.0), (10.0, 110.0)]
PAIRS_RIGHT = [(150.0, 90.0), (100.0, 140.0), (170.0, 70.0), (125.0, 115.0)]


@pytest.mark.parametrize("ior", [None, 1.5])
@pytest.mark.parametrize("pair", PAIRS_LEFT + PAIRS_RIGHT)
def test_signal_equals_the_physics_of_a_v_groove(pair, ior):
    phi_i, phi_r = pair
    arms = Arms(phi_i, phi_r)
    world = _world(ProfileSample(vgroove(), ior=ior), arms)
    theta_d = math.radians(0.5 * (phi_i - phi_r))
    F = 1.0 if ior is None else fresnel_dielectric(abs(theta_d), ior)
    V = v_closed_form(phi_i, phi_r)
    assert V > 0
    expected = RESP * E0 * F * V * math.cos(theta_d) * LAMP
    assert world.signal() == pytest.approx(expected, rel=1e-12, abs=0)


def test_off_facet_pairs_see_nothing():
    arms = Arms(45.0, 85.0)  # h = 65: no facet there
    assert _world(ProfileSample(vgroove()), arms).signal() == 0.0


def test_the_flatland_brdf_of_the_profile_is_the_conventions_formula():
    """P / (E · W · sin φi sin φr · Δ) is f = F · V · cos θd / (W sin φi sin φr Δ)."""
    sample = ProfileSample(vgroove(), ior=1.5)
    for phi_i, phi_r in PAIRS_LEFT:
        p = sample.power(phi_i, phi_r, irradiance=E0, acceptance_deg=ACC)
        td = math.radians(0.5 * (phi_i - phi_r))
        si, sr = math.sin(math.radians(phi_i)), math.sin(math.radians(phi_r))
        f_meas = p / (E0 * WIDTH * si * sr * math.radians(ACC))
        f_conv = (fresnel_dielectric(abs(td), 1.5) * v_closed_form(phi_i, phi_r) * math.cos(td)
                  / (WIDTH * si * sr * math.radians(ACC)))  # fmt: skip
        assert f_meas == pytest.approx(f_conv, rel=1e-12)


def test_mirror_without_divergence_matches_a_flat_profile():
    flat = ProfileSample(Profile(np.array([0.0, 3.0]), np.array([0.0, 0.0])))
    mirror = MirrorSample(width=3.0, beam_divergence_deg=0.0)
    phi_i = np.array([30.0, 30.0, 30.0, 70.0, 70.0, 120.0])
    phi_r = np.array([150.0, 150.4, 151.0, 110.0, 109.2, 60.0])
    kw = {"irradiance": E0, "acceptance_deg": ACC}
    p_flat = flat.power(phi_i, phi_r, **kw)
    p_mirror = mirror.power(phi_i, phi_r, **kw)
    on_peak = np.isclose(phi_i + phi_r, 180.0)
    # On the specular line cos θd = sin φi exactly; in the bin but off it they differ by cos θd.
    np.testing.assert_allclose(p_mirror[on_peak], p_flat[on_peak], rtol=1e-12)
    np.testing.assert_array_equal(p_mirror > 0, p_flat > 0)


def test_mirror_peak_is_at_the_specular_angle():
    mirror = MirrorSample(width=1.0, beam_divergence_deg=0.4)
    arms = Arms()
    world = _world(mirror, arms)
    for phi_i in (35.0, 62.5, 110.0):
        phi_r = np.arange(180.0 - phi_i - 3.0, 180.0 - phi_i + 3.0 + 1e-9, 0.02)
        s = []
        for pr in phi_r:
            arms.set(phi_i, float(pr))
            s.append(world.signal())
        s = np.array(s)
        centroid = float((phi_r * s).sum() / s.sum())
        assert phi_r[np.argmax(s)] == pytest.approx(180.0 - phi_i, abs=0.011)
        assert centroid == pytest.approx(180.0 - phi_i, abs=1e-3)
        # The whole reflected beam is caught once the window is swept over it: ∫ P dφr = P0 · s.
        total = s.sum() * 0.02
        p0 = RESP * E0 * math.sin(math.radians(phi_i)) * LAMP
        assert total == pytest.approx(p0 * ACC, rel=1e-3)
        # Peak shape: a box of width s convolved with the beam divergence: peak below P0.
        assert s.max() == pytest.approx(p0 * math.erf(0.5 * ACC / (0.4 * math.sqrt(2))), rel=1e-3)


def test_lambertian_standard_gives_rho_over_two():
    std = LambertianStandard(rho=0.95, width=WIDTH)
    arms = Arms()
    world = _world(std, arms)
    for phi_i, phi_r in [(30.0, 100.0), (60.0, 150.0), (120.0, 45.0), (85.0, 20.0)]:
        arms.set(phi_i, phi_r)
        si, sr = math.sin(math.radians(phi_i)), math.sin(math.radians(phi_r))
        f = world.signal() / (RESP * LAMP * E0 * WIDTH * si * sr * math.radians(ACC))
        assert f == pytest.approx(0.95 / 2, rel=1e-12)


def test_arms_too_close_block_the_beam():
    arms = Arms(60.0, 62.0)
    world = _world(LambertianStandard(rho=1.0), arms)
    assert world.signal() == 0.0
    arms.set(60.0, 65.0)
    assert world.signal() > 0.0


def test_detector_reads_the_world_through_the_wire():
    clock = SimClock("fast")
    arms = Arms(40.0, 80.0)
    world = SimWorld(clock, ProfileSample(vgroove()), lambda: LAMP, arms, RESP, E0, ACC)
    cfg = DetectorEmulatorConfig(dark_a=3e-13).quiet()
    with ScpiDetectorEmulator(clock, world.signal, cfg) as emu:
        det = ScpiDetector(DetectorConfig.from_dict({"port": emu.slave_path, "timeout_s": 0.2}))
        det.connect()
        try:
            det.configure(nplc=1.0)
            for phi_i, phi_r in PAIRS_LEFT[:4]:
                arms.set(phi_i, phi_r)
                td = math.radians(0.5 * (phi_i - phi_r))
                physics = RESP * E0 * v_closed_form(phi_i, phi_r) * math.cos(td) * LAMP + 3e-13
                # The reply has 7 significant digits: 5e-7 relative at most.
                assert det.read().value == pytest.approx(physics, rel=6e-7)
            arms.set(60.0, 61.0)  # blocked: dark current only
            assert det.read().value == pytest.approx(3e-13, rel=1e-6)
        finally:
            det.close()


def test_lamp_detector_and_world_together():
    """Lamp emulator → world → detector emulator, driven by the real drivers."""
    clock = SimClock("fast")
    physics = LampPhysics(warmup_tau_s=2.0, ready_tolerance=0.02, drift_amplitude=0.0,
                          noise_std=0.0001)  # fmt: skip
    with LampControllerEmulator(clock, physics=physics) as lamp_emu:
        arms = Arms(50.0, 110.0)
        world = SimWorld.wire(clock, LambertianStandard(0.5), lamp_emu, arms, RESP, E0, ACC)
        with ScpiDetectorEmulator(
            clock, world.signal, DetectorEmulatorConfig(dark_a=0).quiet()
        ) as m:
            host, port = lamp_emu.address
            lamp = ModbusLightSource(LampConfig.from_dict({
                "host": host, "port": port, "poll_interval_s": 0.001,
                "stability_window_s": 0.01, "stability_tolerance": 0.002,
            }))  # fmt: skip
            det = ScpiDetector(DetectorConfig.from_dict({"port": m.slave_path, "timeout_s": 0.2}))
            lamp.connect()
            det.connect()
            try:
                det.configure()
                assert det.read().value == 0.0  # lamp off
                lamp.on(0.5)
                lamp.wait_ready(10.0)
                assert lamp_emu.output() == pytest.approx(0.5, rel=0.01)
                # Ready and stable is not fully settled: the lamp may still creep up by ~1e-5
                # per 20 ms of integration, and how far it is when wait_ready returns depends on
                # how many (wall-time) polls fit the stability window, i.e. on the machine's
                # load. So compare with the lamp output at the reading's own (clock) time: the
                # reading advanced the shared clock, and nothing else has since.
                value = det.read().value
                lamp_then = lamp_emu.output()
                si, sr = math.sin(math.radians(50.0)), math.sin(math.radians(110.0))
                expected = RESP * E0 * 0.25 * si * sr * math.radians(ACC) * lamp_then
                assert value == pytest.approx(expected, rel=1e-6)
            finally:
                det.close()
                lamp.close()
            assert not lamp_emu.is_on
