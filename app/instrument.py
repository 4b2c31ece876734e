"""The instrument: the three real drivers built from one config, connected and closed together.

- :class:`Instrument` — ``DynamixelGoniometer``, ``ModbusLightSource`` and ``ScpiDetector`` from an
  :class:`app.config.InstrumentConfig`. :meth:`~Instrument.connect` opens all three (on a failure
  it closes what it opened and raises the DeviceError naming the device); :meth:`~Instrument.close`
  switches the lamp OFF first, then halts the arms and closes the ports, and runs at interpreter
  exit too (``atexit``) if nobody called it.
  The drivers are seen through :class:`DeviceGuard`, which turns an I/O error escaping a driver
  unwrapped into a DeviceError naming the device.
- :class:`SimulatedInstrument` — starts the emulators in this process
  (:class:`app.simserve.SimDevices`: Dynamixel bus on a pty, Modbus lamp on 127.0.0.1, SCPI meter
  on a pty), writes their ports into a config and then builds the SAME real drivers from it. Only
  :meth:`~SimulatedInstrument.set_sample` (what is in the beam) and the settle clock differ; the
  drivers cannot tell. ``zero_error_deg`` puts a deliberate true zero error on the arms (the true
  angle is the configured one plus the error) for a mirror-zero calibration to find.
"""

from __future__ import annotations

import atexit
import logging
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from app.config import InstrumentConfig, config_from_dict, dump_toml
from app.engine import RunSettings
from drivers.detector import ScpiDetector
from drivers.errors import DeviceError
from drivers.goniometer import DynamixelGoniometer
from drivers.light_source import ModbusLightSource
from drivers.sim.virtual_sample import ProfileSample, VirtualSample
from estimation.profile import Profile

log = logging.getLogger(__name__)


def _io_errors() -> tuple[type[BaseException], ...]:
    import termios

    import serial

    return (OSError, termios.error, serial.SerialException)


class DeviceGuard:
    """A driver seen through a guard: an I/O error that escapes the driver unwrapped (a pty or
    socket that vanished: ``OSError``, ``termios.error``, ``serial.SerialException``) becomes a
    :class:`DeviceError` naming the device, so a run stops with a message that says which one.
    Everything else (attributes, DeviceError itself) passes through; ``.driver`` is the driver."""

    def __init__(self, driver: Any, device: str) -> None:
        object.__setattr__(self, "driver", driver)
        object.__setattr__(self, "device", device)
        object.__setattr__(self, "_errors", _io_errors())

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self.driver, name)
        if not callable(attr) or name.startswith("__"):
            return attr
        errors, device = self._errors, self.device

        def guarded(*args: Any, **kw: Any) -> Any:
            try:
                return attr(*args, **kw)
            except DeviceError:
                raise
            except errors as exc:
                text = " ".join(str(exc).split()) or type(exc).__name__
                raise DeviceError(device, f"{name}: I/O error: {text} (device gone?)") from exc

        return guarded

    def __setattr__(self, name: str, value: Any) -> None:
        setattr(self.driver, name, value)


class Instrument:
    """Goniometer, lamp and detector of one config (``.gonio``, ``.lamp``, ``.detector``)."""

    simulated = False

    def __init__(self, config: InstrumentConfig, *, port_handler: Any = None) -> None:
        self.config = config
        self.name = config.name
        self.gonio = DeviceGuard(
            DynamixelGoniometer(config.goniometer, port_handler=port_handler), "goniometer"
        )
        self.lamp = DeviceGuard(ModbusLightSource(config.light_source), "light source")
        self.detector = DeviceGuard(ScpiDetector(config.detector), "detector")
        self._connected: list[str] = []
        self._closed = False
        atexit.register(self.close)

    # ------------------------------------------------------------------ lifecycle
    def connect(self) -> Instrument:
        """Open the lamp (switched off), the detector (configured) and the goniometer."""
        try:
            self.lamp.connect()
            self._connected.append("lamp")
            self.lamp.off()
            self.detector.connect()
            self._connected.append("detector")
            self.detector.configure()
            self.gonio.connect()
            self._connected.append("gonio")
        except Exception:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Lamp OFF, arms halted, ports closed; each step attempted whatever the others do."""
        if self._closed:
            return
        self._closed = True
        atexit.unregister(self.close)
        for name, fn in (
            ("light source", self.lamp.close),  # switches the lamp off
            ("goniometer", self.gonio.close),
            ("detector", self.detector.close),
        ):
            try:
                fn()
            except Exception as exc:  # noqa: BLE001 - the rest must still be closed
                log.warning("%s: close failed: %s", name, exc)

    def __enter__(self) -> Instrument:
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ running
    @property
    def sleep(self) -> Callable[[float], None] | None:
        """How the engine waits the settle time (None: wall-clock)."""
        return None

    def run_settings(self, **overrides: Any) -> RunSettings:
        """Run settings from the config's ``[run]`` table, limits and motion model."""
        c = self.config
        r = c.run
        kw: dict[str, Any] = dict(
            settle_s=r.settle_s,
            n_average=r.n_average,
            lamp_intensity=r.lamp_intensity,
            lamp_timeout_s=r.lamp_timeout_s,
            move_timeout_s=r.move_timeout_s,
            park=dict(r.park) if r.park else None,
            limits=c.limits(),
            motion=c.motion(),
            config_toml=c.text,
            sleep=self.sleep,
        )
        kw.update(overrides)
        return RunSettings(**kw)

    def prepare_for(self, plan: Any) -> None:
        """Ready the instrument for a plan before a run (hardware: nothing to do)."""

    def session_metadata(self) -> dict[str, Any]:
        """What a session records about how this instrument was made."""
        return {"simulated": False, "config_file": self.config.source}

    def sample_info(self) -> dict[str, Any]:
        """The session's sample group: the config's ``[sample]`` name."""
        return {"name": self.config.sample.name or "unnamed"}

    def describe(self) -> str:
        c = self.config
        return (
            f"goniometer {c.goniometer.port} (IDs "
            + ", ".join(f"{a.name}={a.servo_id}" for a in c.goniometer.axes)
            + f"), lamp {c.light_source.endpoint}, detector {c.detector.port}"
        )


class SimulatedInstrument(Instrument):
    """The emulated devices started in this process, reached through the real drivers.

    ``sample``: a profile (or any virtual sample; None: the bundled default); ``speed``:
    ``fast`` (virtual time) or ``real``; ``noise_rel``: relative photocurrent noise;
    ``zero_error_deg``: axis → true minus configured zero (deg); ``acceptance_deg``: detector
    acceptance s (deg; set it to the plan's step); ``base``: a config dict
    (default config/simulated.toml); ``use_pty``: None → a pty where the OS has them, else the
    in-process port handler.
    """

    simulated = True

    def __init__(
        self,
        sample: Profile | VirtualSample | None = None,
        *,
        speed: str | None = None,
        noise_rel: float | None = None,
        zero_error_deg: Mapping[str, float] | None = None,
        acceptance_deg: float | None = None,
        seed: int | None = None,
        base: Mapping[str, Any] | None = None,
        use_pty: bool | None = None,
        sample_name: str = "",
        sample_path: str | Path | None = None,
    ) -> None:
        from app.simserve import SimDevices, SimOptions, load_sample, simulator_base

        over: dict[str, Any] = {}
        for k, v in (
            ("noise_rel", noise_rel),
            ("zero_error_deg", dict(zero_error_deg) if zero_error_deg else None),
            ("acceptance_deg", acceptance_deg),
            ("seed", seed),
        ):
            if v is not None:
                over[k] = v
        if base is None:
            d = simulator_base(speed=speed, overrides=over)
        else:
            d = dict(base)
            d["simulator"] = {**dict(d.get("simulator", {})), **over}
            if speed is not None:
                d["simulator"]["speed"] = speed
        if sample is None:
            from app.simserve import DEFAULT_SAMPLE

            sample_path = sample_path or DEFAULT_SAMPLE
            prof, name = load_sample(sample_path)
            sample = prof
            sample_name = sample_name or name
        self.sample_path = Path(sample_path).resolve() if sample_path else None
        self.sample_name = sample_name
        self.sample_under_test: VirtualSample = (
            ProfileSample(sample) if isinstance(sample, Profile) else sample
        )
        d.setdefault("sample", {})
        if sample_name:
            d["sample"]["name"] = sample_name
        options = SimOptions.from_dict(d.get("simulator", {}))
        self.devices = SimDevices(d, self.sample_under_test, options, use_pty=use_pty)
        self.devices.start()
        try:
            cfg_dict = self.devices.config_dict()
            config = config_from_dict(cfg_dict, "<simulated instrument>", dump_toml(cfg_dict))
            handler = None
            if not self.devices.use_pty:
                from drivers.sim.dynamixel_inprocess import InProcessPortHandler

                handler = InProcessPortHandler(self.devices.bus)
            super().__init__(config, port_handler=handler)
        except Exception:
            self.devices.stop()
            raise

    @property
    def options(self):
        return self.devices.options

    @property
    def clock(self):
        return self.devices.clock

    @property
    def world(self):
        """The virtual world (sample, acceptance) the emulated detector measures."""
        return self.devices.world

    @property
    def sample(self) -> VirtualSample:
        """What is in the beam now."""
        return self.devices.sample

    @property
    def acceptance_deg(self) -> float:
        """The emulated detector's acceptance s (deg)."""
        return float(self.devices.world.acceptance_deg)

    @property
    def sleep(self) -> Callable[[float], None] | None:
        # fast: the settle passes in virtual time (what the devices' clock measures)
        return self.devices.clock.advance if self.devices.options.speed == "fast" else None

    def prepare_for(self, plan: Any) -> None:
        """The emulated detector's acceptance is set to the plan's step (the grid convention)."""
        step = plan.step_deg
        if step is not None and math.isfinite(step):
            self.set_acceptance(float(step))

    def session_metadata(self) -> dict[str, Any]:
        o = self.devices.options
        meta: dict[str, Any] = {
            "simulated": True,
            "speed": o.speed,
            "noise_rel": o.noise_rel,
            "seed": o.seed,
            "zero_error_deg": dict(o.zero_error_deg),
            "acceptance_deg": float(self.devices.world.acceptance_deg),
        }
        if self.sample_path is not None:
            meta["sample_profile"] = str(self.sample_path)
        return meta

    def sample_info(self) -> dict[str, Any]:
        info: dict[str, Any] = {"name": self.sample_name or "unnamed"}
        if self.sample_path is not None:
            info["profile"] = str(self.sample_path)
        return info

    def set_sample(self, sample: Profile | VirtualSample) -> None:
        """Put a simulated mirror / standard / profile in the beam."""
        self.devices.set_sample(ProfileSample(sample) if isinstance(sample, Profile) else sample)

    def restore_sample(self) -> None:
        """Put the sample under test back in the beam (after a calibration)."""
        self.devices.set_sample(self.sample_under_test)

    def set_acceptance(self, acceptance_deg: float) -> None:
        self.devices.set_acceptance(acceptance_deg)

    def close(self) -> None:
        if self._closed:
            return
        try:
            super().close()
        finally:
            self.devices.stop()


def open_instrument(config_path: str | Path) -> Instrument:
    """An (unconnected) instrument from a config file."""
    from app.config import load_config

    return Instrument(load_config(config_path))


__all__ = ["DeviceError", "DeviceGuard", "Instrument", "SimulatedInstrument", "open_instrument"]
