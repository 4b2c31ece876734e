"""The simulated instrument's devices, started together: :class:`SimDevices`, and
``microbrdf sim serve`` (:func:`serve`), which keeps them running as standalone devices.

:class:`SimDevices` starts, in this process,

- the Dynamixel Protocol 2.0 bus emulator on a pty (or, where ptys do not exist, an
  :class:`~drivers.sim.dynamixel_inprocess.InProcessPortHandler` for the driver to use),
- the Modbus TCP lamp controller emulator on 127.0.0.1 at a free port,
- the SCPI picoammeter emulator on a pty,

and wires the virtual sample to the TRUE arm angles, computed from the emulated servos' counts
with the true zero offsets (the configured ones plus ``zero_error_deg``, so that a mirror-zero
calibration has something to find). :meth:`SimDevices.config_dict` is then an ordinary
instrument config pointing at these devices: the real drivers are built from it and cannot tell
the difference.

The physics knobs come from the ``[simulator]`` table (config/simulated.toml, docs/simulator.md).
"""

from __future__ import annotations

import argparse
import copy
import fcntl
import json
import math
import os
import signal
import sys
import tempfile
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.tomlfile import dump_toml, read_toml
from drivers.goniometer import COUNTS_PER_DEG, MID_COUNTS
from drivers.sim.clock import SimClock
from drivers.sim.dynamixel_bus import DynamixelBusEmulator
from drivers.sim.lamp_server import LampControllerEmulator, LampPhysics, LampRegisterMap
from drivers.sim.scpi_detector import DetectorEmulatorConfig, ScpiDetectorEmulator
from drivers.sim.virtual_sample import ProfileSample, VirtualSample
from drivers.sim.world import SimWorld
from estimation.csvio import read_profile
from estimation.errors import InputError
from estimation.profile import Profile

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
SIMULATED_CONFIG = CONFIG_DIR / "simulated.toml"
DEFAULT_SAMPLE = CONFIG_DIR / "examples" / "facets-half-degree.csv"


@dataclass(frozen=True)
class SimOptions:
    """The ``[simulator]`` table. ``speed``: ``fast`` (virtual time) or ``real``;
    ``noise_rel``: relative Gaussian noise of the photocurrent; ``acceptance_deg``: detector
    acceptance s (deg); ``responsivity_a_per_w`` (A/W) and ``irradiance`` (W per unit length at
    full output); ``lamp_warmup_tau_s`` (s); ``zero_error_deg``: axis → true minus configured
    zero offset (deg); ``park``: axis → true start angle (deg)."""

    speed: str = "fast"
    noise_rel: float = 0.01
    seed: int = 0
    acceptance_deg: float = 1.0
    responsivity_a_per_w: float = 0.5
    irradiance: float = 1e-3
    lamp_warmup_tau_s: float = 0.2
    zero_error_deg: Mapping[str, float] = field(default_factory=dict)
    park: Mapping[str, float] = field(
        default_factory=lambda: {"light": 20.0, "detector": 160.0, "tilt": 90.0}
    )

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "[simulator]") -> SimOptions:
        known = set(cls.__dataclass_fields__)
        extra = sorted(set(d) - known)
        if extra:
            raise InputError(
                f"{where} {extra[0]}: unknown key (allowed: {', '.join(sorted(known))})"
            )
        kw: dict[str, Any] = {}
        for k, v in d.items():
            if k == "speed":
                if v not in ("fast", "real"):
                    raise InputError(f"{where} speed: must be 'fast' or 'real', not {v!r}")
                kw[k] = v
            elif k in ("zero_error_deg", "park"):
                if not isinstance(v, Mapping) or not all(
                    isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
                    for x in v.values()
                ):
                    raise InputError(f"{where} {k}: must be a table axis = degrees, not {v!r}")
                kw[k] = {str(a): float(x) for a, x in v.items()}
            elif k == "seed":
                if isinstance(v, bool) or not isinstance(v, int):
                    raise InputError(f"{where} seed: must be an integer, not {v!r}")
                kw[k] = v
            else:
                if isinstance(v, bool) or not isinstance(v, int | float) or not v >= 0:
                    raise InputError(f"{where} {k}: must be a number >= 0, not {v!r}")
                kw[k] = float(v)
        opts = cls(**kw)
        if not opts.acceptance_deg > 0:
            raise InputError(f"{where} acceptance_deg: must be > 0")
        return opts


def load_sample(path: str | Path | None) -> tuple[Profile, str]:
    """A profile CSV scaled to unit width (geometric optics is scale-free; the reference standard
    and the mirror of the simulated instrument have unit width too), and its name."""
    p = Path(path) if path else DEFAULT_SAMPLE
    prof = read_profile(p)
    w = prof.width
    if not w > 0:
        raise InputError(f"{p}: profile has zero width")
    return Profile(prof.x / w, prof.z / w, prof.periodic), p.stem


class _NoisySignal:
    """world.signal with relative Gaussian noise (seeded): the photocurrent the meter sees."""

    def __init__(self, fn, noise_rel: float, seed: int) -> None:
        self.fn = fn
        self.noise_rel = float(noise_rel)
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()

    def __call__(self) -> float:
        s = float(self.fn())
        if self.noise_rel <= 0 or s == 0.0:
            return s
        with self._lock:
            return s * (1.0 + self.noise_rel * float(self._rng.standard_normal()))


class SimDevices:
    """The three emulated devices and the virtual world (see the module docstring).

    ``base``: a config dict (config/simulated.toml) whose ports are placeholders;
    ``sample``: what is in the beam; ``use_pty``: None → a pty where ``os.openpty`` exists.
    """

    def __init__(
        self,
        base: Mapping[str, Any],
        sample: VirtualSample,
        options: SimOptions | None = None,
        use_pty: bool | None = None,
    ) -> None:
        self.base = copy.deepcopy(dict(base))
        self.options = options or SimOptions.from_dict(self.base.get("simulator", {}))
        self.sample = sample
        self.use_pty = hasattr(os, "openpty") if use_pty is None else use_pty
        self.clock = SimClock(self.options.speed)  # type: ignore[arg-type]
        gon = self.base["goniometer"]
        self.axes: dict[str, dict[str, Any]] = {name: dict(t) for name, t in gon["axes"].items()}
        self.servo_ids = {name: int(t["servo_id"]) for name, t in self.axes.items()}
        self.bus: DynamixelBusEmulator | None = None
        self.lamp: LampControllerEmulator | None = None
        self.meter: ScpiDetectorEmulator | None = None
        self.world: SimWorld | None = None
        self.modbus_host = "127.0.0.1"
        self.modbus_port = 0
        self.modbus_device_id = int(self.base.get("light_source", {}).get("device_id", 1))
        self._started = False

    # ------------------------------------------------------------------ geometry
    def _true_zero(self, axis: str) -> float:
        t = self.axes[axis]
        return float(t.get("zero_offset_deg", 0.0)) + float(
            self.options.zero_error_deg.get(axis, 0.0)
        )

    def _k(self, axis: str) -> float:
        t = self.axes[axis]
        return float(t.get("direction", 1)) * float(t.get("gear_ratio", 1.0)) * COUNTS_PER_DEG

    def true_counts(self, axis: str, deg: float) -> int:
        """Servo counts at which ``axis`` truly points at ``deg``."""
        return MID_COUNTS + round(self._k(axis) * (deg - self._true_zero(axis)))

    def true_angles(self) -> dict[str, float]:
        """The arms' TRUE angles now (deg), from the emulated servos' present counts."""
        assert self.bus is not None
        return {
            axis: self._true_zero(axis)
            + (self.bus.servo(axis).present_position() - MID_COUNTS) / self._k(axis)
            for axis in self.axes
        }

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> SimDevices:
        if self._started:
            return self
        o = self.options
        initial = {
            axis: self.true_counts(axis, o.park[axis]) for axis in self.axes if axis in o.park
        }
        try:
            self.bus = DynamixelBusEmulator(self.servo_ids, self.clock, 1020, initial)
            if self.use_pty:
                self.bus.start()
            ls = self.base.get("light_source", {})
            reg = LampRegisterMap(
                on_coil=int(ls.get("on_coil", 0)),
                fault_reset_coil=int(ls.get("fault_reset_coil", 1) or 0),
                setpoint_register=int(ls.get("setpoint_register", 0)),
                output_register=int(ls.get("output_register", 0)),
                status_register=int(ls.get("status_register", 1)),
            )
            self.lamp = LampControllerEmulator(
                self.clock,
                reg,
                device_id=self.modbus_device_id,
                physics=LampPhysics(warmup_tau_s=max(o.lamp_warmup_tau_s, 1e-3), seed=o.seed),
            )
            self.modbus_host, self.modbus_port = self.lamp.start()
            self.world = SimWorld.wire(
                self.clock,
                self.sample,
                lamp=self.lamp,
                angles_fn=self.true_angles,
                responsivity=o.responsivity_a_per_w,
                irradiance=o.irradiance,
                acceptance_deg=o.acceptance_deg,
            )
            signal_fn = _NoisySignal(self.world.signal, o.noise_rel, o.seed + 1)
            self.meter = ScpiDetectorEmulator(
                self.clock, signal_fn, DetectorEmulatorConfig(seed=o.seed + 2)
            )
            self.meter.start()
        except Exception:
            self.stop()
            raise
        self._started = True
        return self

    def stop(self) -> None:
        """Stop every emulator (idempotent)."""
        for dev in (self.meter, self.lamp, self.bus):
            if dev is not None:
                try:
                    dev.stop()
                except Exception:  # noqa: BLE001 - best effort on the way out
                    pass
        self.meter = self.lamp = self.bus = None
        self._started = False

    def __enter__(self) -> SimDevices:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ what clients see
    def set_sample(self, sample: VirtualSample) -> None:
        """Put another virtual sample in the beam (mirror, standard, profile)."""
        self.sample = sample
        if self.world is not None:
            self.world.sample = sample

    def set_acceptance(self, acceptance_deg: float) -> None:
        """The detector's acceptance s (deg): the plan's grid step for conventional bins."""
        if not acceptance_deg > 0:
            raise ValueError("acceptance must be > 0")
        if self.world is not None:
            self.world.acceptance_deg = float(acceptance_deg)

    @property
    def dynamixel_port(self) -> str:
        assert self.bus is not None
        return self.bus.port or "inprocess:dynamixel"

    @property
    def detector_port(self) -> str:
        assert self.meter is not None
        return self.meter.slave_path

    def config_dict(self, *, drop_simulator: bool = False) -> dict[str, Any]:
        """An instrument config pointing at these devices (ports filled in)."""
        d = copy.deepcopy(self.base)
        d["goniometer"]["port"] = self.dynamixel_port
        d["light_source"]["host"] = self.modbus_host
        d["light_source"]["port"] = self.modbus_port
        d["light_source"]["transport"] = "tcp"
        d["detector"]["port"] = self.detector_port
        if drop_simulator:
            d.pop("simulator", None)
        return d

    def ready_info(self, config_path: str = "") -> dict[str, Any]:
        """The facts `sim serve` prints and writes to its ready file."""
        gon = self.base["goniometer"]
        return {
            "dynamixel_port": self.dynamixel_port,
            "baudrate": int(gon.get("baudrate", 1_000_000)),
            "servo_ids": dict(self.servo_ids),
            "model_number": 1020,
            "modbus_host": self.modbus_host,
            "modbus_port": self.modbus_port,
            "modbus_device_id": self.modbus_device_id,
            "detector_port": self.detector_port,
            "config": config_path,
            "speed": self.options.speed,
            "pid": os.getpid(),
        }


def simulator_base(
    path: str | Path | None = None,
    *,
    speed: str | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The simulated instrument's config dict (config/simulated.toml by default), with
    ``[simulator] speed`` and any other ``[simulator]`` keys overridden."""
    d = read_toml(path or SIMULATED_CONFIG)
    sim = dict(d.get("simulator", {}))
    if speed is not None:
        sim["speed"] = speed
    sim.update(overrides or {})
    d["simulator"] = sim
    return d


# ---------------------------------------------------------------------------- sim serve
class ReadyFileLock:
    """An exclusive ``flock`` on ``<ready file>.lock``, held while a server runs (released by
    the kernel even on SIGKILL), so a second server on the same ready file is refused."""

    def __init__(self, ready_file: Path) -> None:
        self.path = ready_file.with_name(ready_file.name + ".lock")
        self._fd: int | None = None

    def acquire(self) -> None:
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise InputError(f"{self.path}: cannot create lock file ({exc.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            other = os.read(fd, 64).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise InputError(
                f"{self.path.with_suffix('')}: another `microbrdf sim serve` (pid {other}) "
                "is using this ready file; stop it or choose another --ready-file"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            try:
                os.unlink(self.path)
            except OSError:
                pass
            os.close(self._fd)
            self._fd = None


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def serve(
    args: argparse.Namespace, validate: Callable[[dict[str, Any], str], object] | None = None
) -> int:
    """``microbrdf sim serve``: start the devices, announce them, run until SIGINT/SIGTERM.
    ``validate(config, source)``: the application's check of the generated config (raises
    InputError); the devices know no application config."""
    profile, name = load_sample(args.sample)
    base = simulator_base(getattr(args, "base_config", None), speed=args.speed)
    if getattr(args, "acceptance_deg", None):
        base["simulator"]["acceptance_deg"] = float(args.acceptance_deg)
    if getattr(args, "noise", None) is not None:
        base["simulator"]["noise_rel"] = float(args.noise)
    base.setdefault("sample", {})["name"] = name
    base["sample"]["profile"] = (
        str(Path(args.sample).resolve()) if args.sample else str(DEFAULT_SAMPLE)
    )
    options = SimOptions.from_dict(base["simulator"])
    ready = Path(args.ready_file) if args.ready_file else None
    lock = ReadyFileLock(ready) if ready else None
    if lock:
        lock.acquire()
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    devices = SimDevices(base, ProfileSample(profile), options, use_pty=True)
    tmpdir = None
    written: list[Path] = []
    try:
        devices.start()
        if ready:
            cfg_path = ready.with_name(ready.stem + ".config.toml")
        else:
            tmpdir = tempfile.mkdtemp(prefix="microbrdf-sim-")
            cfg_path = Path(tmpdir) / "instrument.toml"
        cfg = devices.config_dict(drop_simulator=True)
        if options.speed == "fast":
            # virtual time: a wall-clock settle in the client would not move the devices' clock
            cfg.setdefault("run", {})["settle_s"] = 0.0
        cfg["instrument"] = {"name": "sim-serve"}
        if validate is not None:  # the generated config must be valid
            validate(cfg, str(cfg_path))
        _atomic_write(
            cfg_path,
            dump_toml(
                cfg,
                "Generated by `microbrdf sim serve`: a real-hardware config pointing at the\n"
                f"emulated devices of process {os.getpid()}. Valid while it runs.",
            ),
        )
        written.append(cfg_path)
        info = devices.ready_info(str(cfg_path.resolve()))
        text = json.dumps(info, indent=2)
        if ready:
            _atomic_write(ready, text + "\n")
            written.append(ready)
        print(text, flush=True)
        print("sim serve: devices ready; Ctrl-C or SIGTERM stops them", file=sys.stderr, flush=True)
        while not stop.wait(0.5):
            pass
        print("sim serve: stopping", file=sys.stderr, flush=True)
    finally:
        devices.stop()
        for p in written:
            try:
                p.unlink()
            except OSError:
                pass
        if tmpdir:
            try:
                os.rmdir(tmpdir)
            except OSError:
                pass
        if lock:
            lock.release()
        for s, h in old.items():
            signal.signal(s, h)
    return 0
