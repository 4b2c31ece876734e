"""The instrument: the three real drivers built from one config, connected and closed together.

- :class:`Instrument` — ``DynamixelGoniometer``, ``ModbusLightSource`` and ``ScpiDetector`` from an
  :class:`app.config.InstrumentConfig`. :meth:`~Instrument.connect` opens all three (on a failure
  it closes what it opened and raises the DeviceError naming the device); :meth:`~Instrument.close`
  switches the lamp OFF first, then halts the arms and closes the ports, and runs at interpreter
  exit too (``atexit``) if nobody called it.
  The drivers are seen through :class:`DeviceGuard`, which turns an I/O error escaping a driver
  unwrapped into a DeviceError naming the device.
  Its capabilities are checked once, here: the sample changer (:class:`drivers.base.SampleChanger`:
  the operator on hardware) and, when the goniometer has them, the servo diagnostics
  (:class:`drivers.base.ServoDiagnostics`, or None).

The simulated instrument (:class:`app.run.sim_backend.SimulatedInstrument`) is built only where
the command line or the GUI builds an instrument; nothing here imports the simulator.
"""

from __future__ import annotations

import atexit
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

from app.config import InstrumentConfig
from app.engine import DeviceOwner, RunSettings
from drivers.base import OperatorSampleChanger, SampleChanger, ServoDiagnostics
from drivers.detector import ScpiDetector
from drivers.errors import DeviceBusy, DeviceError
from drivers.goniometer import DynamixelGoniometer
from drivers.light_source import ModbusLightSource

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
        self.sample_changer: SampleChanger = self._sample_changer()
        if not isinstance(self.sample_changer, SampleChanger):
            raise TypeError(f"{type(self.sample_changer).__name__} is not a sample changer")
        #: the servos' diagnostics and torque switch (None: this goniometer has none)
        self.servo_diagnostics: ServoDiagnostics | None = (
            self.gonio if isinstance(self.gonio.driver, ServoDiagnostics) else None
        )
        #: the engine that holds the devices now: runs, calibration steps and device commands
        #: (app/run/commands.py) take it in turn
        self.owner = DeviceOwner()
        self._connected: list[str] = []
        self._closed = False
        atexit.register(self.close)

    # ------------------------------------------------------------------ lifecycle
    def connect(self) -> Instrument:
        """Claim all three devices first (exclusive ports, the lamp endpoint's lock), sending
        nothing, so that devices another process holds are refused (:class:`DeviceBusy`) before
        a byte reaches any of them; then open the lamp (switched off), the detector (configured)
        and the goniometer."""
        try:
            self.claim()
        except Exception:
            self.close()  # releases the claims; nothing was connected, so nothing is sent
            raise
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

    def claim(self) -> None:
        """Take every device exclusively, talking to none (see :meth:`connect`)."""
        for dev in (self.gonio, self.detector, self.lamp):
            dev.claim()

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

    def _sample_changer(self) -> SampleChanger:
        """Hardware: the operator places calibration artefacts."""
        return OperatorSampleChanger()

    #: The detector's angular acceptance (deg) when the instrument knows it (hardware: the
    #: calibration is given it).
    acceptance_deg: float | None = None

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


def open_instrument(config_path: str | Path) -> Instrument:
    """An (unconnected) instrument from a config file."""
    from app.config import load_config

    return Instrument(load_config(config_path))


__all__ = ["DeviceBusy", "DeviceError", "DeviceGuard", "Instrument", "open_instrument"]
