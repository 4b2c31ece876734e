"""A simulated instrument assembled from the real drivers and the wire-level emulators.

``make_rig(...)`` starts a Dynamixel bus on a pty, a Modbus lamp controller on 127.0.0.1 and a
SCPI picoammeter on a pty, wires them to a :class:`drivers.sim.world.SimWorld`, connects the real
drivers and returns a :class:`Rig` with ``.gonio``, ``.lamp``, ``.detector``, ``.set_sample()``,
``.sample``, ``.clock``, ``.world``, ``.acceptance_deg`` and ``.sleep`` — the interface the
calibration procedures need. ``zero_error_deg`` gives the arms a deliberate true zero error:
the world's angles come from the servos' counts through axis configs whose zero offsets are the
configured ones plus the error (true angle = driver angle + error). Everything a rig starts is
stopped at the end of the test.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator

import pytest

from drivers.detector import DetectorConfig, ScpiDetector
from drivers.goniometer import AxisConfig, DynamixelGoniometer, GoniometerConfig
from drivers.light_source import LampConfig, ModbusLightSource
from drivers.sim.clock import SimClock
from drivers.sim.dynamixel_bus import DynamixelBusEmulator
from drivers.sim.lamp_server import LampControllerEmulator, LampPhysics
from drivers.sim.sample_changer import SimSampleChanger
from drivers.sim.scpi_detector import DetectorEmulatorConfig, ScpiDetectorEmulator
from drivers.sim.virtual_sample import LambertianStandard
from drivers.sim.world import SimWorld
from tests.drivers.conftest import DXL_IDS, dxl_axes

IDS = DXL_IDS
START = {"light": 60.0, "detector": 120.0, "tilt": 0.0}


def axes(zero_error: dict[str, float] | None = None) -> tuple[AxisConfig, ...]:
    """The driver tests' standard axes (tests/drivers/conftest.py), with ``zero_error`` added to
    the zero offsets (for the TRUE axes of the world)."""
    base = {a.name: a.zero_offset_deg for a in dxl_axes()}
    err = zero_error or {}
    return dxl_axes(**{n: {"zero_offset_deg": base[n] + e} for n, e in err.items()})


class Rig:
    """The assembled instrument (see the module docstring)."""

    name = "test-rig"

    def __init__(
        self,
        *,
        zero_error_deg: dict[str, float] | None = None,
        quiet: bool = False,
        lamp_physics: LampPhysics | None = None,
        response: Callable[[float], float] | None = None,
        seed: int = 7,
    ) -> None:
        self.clock = SimClock("fast")
        configured = axes()
        self.true_axes = {a.name: a for a in axes(zero_error_deg)}
        start = {a.servo_id: a.to_counts(START[a.name]) for a in configured}
        self.bus = DynamixelBusEmulator(IDS, self.clock, initial_positions=start)
        physics = lamp_physics or LampPhysics(
            warmup_tau_s=0.2, ready_tolerance=0.01, drift_amplitude=0.0,
            noise_std=0.0 if quiet else 0.0005, seed=seed,
        )  # fmt: skip
        self.lamp_emu = LampControllerEmulator(self.clock, physics=physics)
        self.world = SimWorld.wire(
            self.clock, LambertianStandard(0.5), lamp=self.lamp_emu, angles_fn=self.true_angles,
            responsivity=0.5, irradiance=1e-3, acceptance_deg=1.0,
        )  # fmt: skip
        self.response = response
        self.sample_changer = SimSampleChanger(lambda: self.world.sample, self.set_sample)
        emu_cfg = DetectorEmulatorConfig(seed=seed)
        self.meter = ScpiDetectorEmulator(
            self.clock, self._signal, emu_cfg.quiet() if quiet else emu_cfg
        )
        self._started: list = []
        try:
            self.bus.start()
            self._started.append(self.bus)
            host, port = self.lamp_emu.start()
            self._started.append(self.lamp_emu)
            self.meter.start()
            self._started.append(self.meter)
            self.gonio = DynamixelGoniometer(
                GoniometerConfig(port=self.bus.port, axes=configured, retry_wait_s=0.03)
            )
            self.gonio.connect()
            self._started.append(self.gonio)
            self.lamp = ModbusLightSource(
                LampConfig.from_dict(
                    {
                        "host": host,
                        "port": port,
                        "timeout_s": 1.0,
                        "poll_interval_s": 0.001,
                        "stability_window_s": 0.005,
                        "stability_min_samples": 3,
                    }
                )  # fmt: skip
            )
            self.lamp.connect()
            self._started.append(self.lamp)
            self.detector = ScpiDetector(
                DetectorConfig.from_dict(
                    {"port": self.meter.slave_path, "timeout_s": 0.2, "flush_wait_s": 0.02}
                )
            )
            self.detector.connect()
            self.detector.configure()
            self._started.append(self.detector)
        except BaseException:
            self.close()
            raise

    def _signal(self) -> float:
        s = self.world.signal()
        return self.response(s) if self.response is not None else s

    def true_angles(self) -> dict[str, float]:
        """The arms' TRUE angles (deg) from the servos' present counts."""
        out = {}
        for name, a in self.true_axes.items():
            out[name] = a.to_deg(self.bus.servo(name).present_position())
        out["tilt"] = 90.0 + out["tilt"]
        return out

    @property
    def sample(self):
        return self.world.sample

    def set_sample(self, sample) -> None:
        self.world.sample = sample

    @property
    def acceptance_deg(self) -> float:
        return self.world.acceptance_deg

    @property
    def sleep(self) -> Callable[[float], None]:
        return self.clock.advance

    def close(self) -> None:
        for thing in reversed(self._started):
            try:
                if hasattr(thing, "stop") and not hasattr(thing, "close"):
                    thing.stop()
                else:
                    thing.close()
            except Exception:  # noqa: BLE001 - close everything
                pass
        self._started.clear()


@pytest.fixture
def make_rig() -> Iterator[Callable[..., Rig]]:
    rigs: list[Rig] = []

    def make(**kw) -> Rig:
        rig = Rig(**kw)
        rigs.append(rig)
        return rig

    yield make
    for r in rigs:
        r.close()
    alive = [
        t.name for t in threading.enumerate() if t.name in ("dxl-bus-emulator", "lamp-emulator")
    ]
    assert not alive, f"emulator threads left running: {alive}"


@pytest.fixture
def rig(make_rig) -> Rig:
    return make_rig()


@pytest.fixture
def quiet_rig(make_rig) -> Rig:
    return make_rig(quiet=True)
