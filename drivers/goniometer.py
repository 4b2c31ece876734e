"""The goniometer driver: Dynamixel X-series servos (Protocol 2.0) on one bus via ``dynamixel_sdk``.

Axes: ``light`` (phi_i), ``detector`` (phi_r), sample ``tilt`` (plane theta), optional ``azimuth``.
Degrees in, degrees out; counts stay here and in :mod:`drivers.dynamixel_port`.

Angle convention (per axis, ``c`` = Present/Goal Position in counts, 4096 counts = 360° of the
servo shaft, 2048 = mid-range)::

    axis_deg = zero_offset_deg + direction * (c - 2048) * (360 / 4096) / gear_ratio
    c        = 2048 + round(direction * gear_ratio * (axis_deg - zero_offset_deg) * 4096 / 360)

So ``zero_offset_deg`` is the axis angle at mid-range, ``gear_ratio`` is servo turns per axis
turn and ``direction`` (+1/−1) flips the sense. An axis whose soft limits map inside 0…4095 runs
in position mode (3, with Min/Max Position Limit set to the soft limits as a hardware backstop);
otherwise in extended position mode (4).

Moves: all axes start together (one SYNC_WRITE of Goal Position) and are polled together (one
SYNC_READ of Goal Position…Present Position) until Moving is 0 and each axis is within
``position_tolerance_deg`` of its goal. A move is refused with :class:`LimitError` before any byte
is sent if a target is outside the soft limits or if the light and detector arms would come closer
than ``min_separation_deg`` at any time of the joint move (exact, :mod:`drivers.goniometer_path`).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from dynamixel_sdk import PortHandler

from common.errors import InputError
from drivers.base import AxisState
from drivers.dynamixel_port import ERR_ALERT, DynamixelBus, WaitingPortHandler, to_signed
from drivers.errors import DeviceError, DeviceTimeout, LimitError
from drivers.goniometer_path import AxisMove, difference_range
from drivers.motion import ACCEL_UNIT_DEG_S2, VELOCITY_UNIT_DEG_S

log = logging.getLogger("drivers.goniometer")

DEVICE = "goniometer"
AXIS_NAMES = ("light", "detector", "tilt", "azimuth")
REQUIRED_AXES = ("light", "detector", "tilt")
COUNTS_PER_REV = 4096
COUNTS_PER_DEG = COUNTS_PER_REV / 360.0
MID_COUNTS = 2048
EXTENDED_LIMIT = 1_048_575
PROFILE_MAX_UNITS = 32767
BAUD_RATES = (9600, 57600, 115200, 1_000_000, 2_000_000, 3_000_000, 4_000_000, 4_500_000)
SDK_BAUD_RATES = (
    9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 576000, 921600, 1000000, 1152000,
    2000000, 2500000, 3000000, 3500000, 4000000,
)  # fmt: skip

# Control table (X series)
ADDR_DRIVE_MODE = 10
ADDR_OPERATING_MODE = 11
ADDR_HOMING_OFFSET = 20
ADDR_VELOCITY_LIMIT = 44
ADDR_MAX_POSITION_LIMIT = 48
ADDR_MIN_POSITION_LIMIT = 52
ADDR_TORQUE_ENABLE = 64
ADDR_HARDWARE_ERROR = 70
ADDR_PROFILE_ACCELERATION = 108
ADDR_PROFILE_VELOCITY = 112
ADDR_GOAL_POSITION = 116
ADDR_MOVING = 122
ADDR_PRESENT_POSITION = 132
#: The poll block: Goal Position (116) … Present Position (132–135).
POLL_ADDR, POLL_LEN = 116, 20
MODE_POSITION, MODE_EXTENDED = 3, 4

_HW_BITS = {
    0x01: "input voltage",
    0x04: "overheating",
    0x08: "motor encoder",
    0x10: "electrical shock",
    0x20: "overload",
}


def describe_hardware_error(bits: int) -> str:
    """Names of the Hardware Error Status bits, e.g. ``'overload (0x20)'``."""
    names = [name for bit, name in _HW_BITS.items() if bits & bit]
    return f"{', '.join(names) or 'unknown'} (0x{bits:02X})"


class MoveAborted(DeviceError):
    """A move ended by :meth:`DynamixelGoniometer.stop` before arrival."""


# ---------------------------------------------------------------------- config validation
#: physical bounds of an axis's angles (degrees): an arm of this goniometer turns less than one
#: revolution either way, so a zero offset or a soft limit beyond ±360° is a typo
AXIS_BOUNDS_DEG = {
    "zero_offset_deg": (-360.0, 360.0),
    "min_deg": (-360.0, 360.0),
    "max_deg": (-360.0, 360.0),
}


def _fail(where: str, key: str, problem: str) -> InputError:
    return InputError(f"{where} {key}: {problem}")


def _number(d: Mapping[str, Any], key: str, where: str, default: Any = None) -> float:
    if key not in d:
        if default is None:
            raise _fail(where, key, "missing (a number is required)")
        return default
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise _fail(where, key, f"must be a number, not {v!r}")
    if not math.isfinite(v):
        raise _fail(where, key, f"must be finite, not {v!r}")
    return float(v)


def _integer(d: Mapping[str, Any], key: str, where: str, default: Any = None) -> int:
    if key not in d:
        if default is None:
            raise _fail(where, key, "missing (an integer is required)")
        return default
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, int):
        raise _fail(where, key, f"must be an integer, not {v!r}")
    return int(v)


def _unknown(d: Mapping[str, Any], allowed: set[str], where: str) -> None:
    extra = sorted(set(d) - allowed)
    if extra:
        raise _fail(where, extra[0], f"unknown key (allowed: {', '.join(sorted(allowed))})")


@dataclass(frozen=True, kw_only=True)
class AxisConfig:
    """One axis. Angles in degrees of the axis, speeds in axis deg/s and deg/s².

    ``gear_ratio``: servo turns per axis turn (> 0). ``direction``: +1 or −1.
    ``zero_offset_deg``: the axis angle at servo mid-range (2048 counts), from calibration.
    ``min_deg``/``max_deg``: soft limits. ``velocity_deg_s``/``accel_deg_s2``: the move profile,
    rounded to the servo's units (0.229 rev/min, 214.577 rev/min²) inside the driver.
    """

    name: str
    servo_id: int
    gear_ratio: float = 1.0
    direction: int = 1
    zero_offset_deg: float = 0.0
    min_deg: float
    max_deg: float
    velocity_deg_s: float
    accel_deg_s2: float

    def __post_init__(self) -> None:
        _check_axis(self, f"[goniometer.axes.{self.name}]")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "[goniometer]") -> AxisConfig:
        """Build from a TOML table; :class:`InputError` naming the key and the problem."""
        if not isinstance(d, Mapping):
            raise InputError(f"{where}: must be a table, not {d!r}")
        keys = {f.name for f in cls.__dataclass_fields__.values()}  # type: ignore[attr-defined]
        _unknown(d, keys, where)
        name = d.get("name")
        if not isinstance(name, str):
            raise _fail(where, "name", f"must be a string, not {name!r}")
        values = dict(
            name=name,
            servo_id=_integer(d, "servo_id", where),
            gear_ratio=_number(d, "gear_ratio", where, 1.0),
            direction=_integer(d, "direction", where, 1),
            zero_offset_deg=_number(d, "zero_offset_deg", where, 0.0),
            min_deg=_number(d, "min_deg", where),
            max_deg=_number(d, "max_deg", where),
            velocity_deg_s=_number(d, "velocity_deg_s", where),
            accel_deg_s2=_number(d, "accel_deg_s2", where),
        )
        try:
            return cls(**values)
        except InputError as exc:
            # re-raise with the caller's location
            msg = str(exc).split("] ", 1)[-1]
            raise InputError(f"{where} {msg}") from None

    # ---- derived values (servo units)
    def to_counts(self, deg: float) -> int:
        """Servo counts for an axis angle (deg)."""
        return MID_COUNTS + round(
            self.direction * self.gear_ratio * (deg - self.zero_offset_deg) * COUNTS_PER_DEG
        )

    def to_deg(self, counts: int) -> float:
        """Axis angle (deg) for servo counts."""
        return self.zero_offset_deg + self.direction * (counts - MID_COUNTS) / (
            self.gear_ratio * COUNTS_PER_DEG
        )

    @property
    def count_range(self) -> tuple[int, int]:
        a, b = self.to_counts(self.min_deg), self.to_counts(self.max_deg)
        return min(a, b), max(a, b)

    @property
    def operating_mode(self) -> int:
        lo, hi = self.count_range
        return MODE_POSITION if lo >= 0 and hi <= COUNTS_PER_REV - 1 else MODE_EXTENDED

    @property
    def velocity_units(self) -> int:
        return max(1, round(self.velocity_deg_s * self.gear_ratio / VELOCITY_UNIT_DEG_S))

    @property
    def accel_units(self) -> int:
        return max(1, round(self.accel_deg_s2 * self.gear_ratio / ACCEL_UNIT_DEG_S2))

    @property
    def effective_velocity_deg_s(self) -> float:
        """The axis velocity the servo really runs (after rounding to its units)."""
        return self.velocity_units * VELOCITY_UNIT_DEG_S / self.gear_ratio

    @property
    def effective_accel_deg_s2(self) -> float:
        return self.accel_units * ACCEL_UNIT_DEG_S2 / self.gear_ratio

    @property
    def deg_per_count(self) -> float:
        return 1.0 / (self.gear_ratio * COUNTS_PER_DEG)


def _check_axis(a: AxisConfig, where: str) -> None:
    if a.name not in AXIS_NAMES:
        raise _fail(where, "name", f"{a.name!r} is not an axis (one of {', '.join(AXIS_NAMES)})")
    if (
        isinstance(a.servo_id, bool)
        or not isinstance(a.servo_id, int)
        or not 0 <= a.servo_id <= 252
    ):
        raise _fail(where, "servo_id", f"must be an integer 0–252, not {a.servo_id!r}")
    if not (math.isfinite(a.gear_ratio) and a.gear_ratio > 0):
        raise _fail(where, "gear_ratio", f"must be > 0, not {a.gear_ratio!r}")
    if a.direction not in (1, -1) or isinstance(a.direction, bool):
        raise _fail(where, "direction", f"must be 1 or -1, not {a.direction!r}")
    for key, (lo, hi) in AXIS_BOUNDS_DEG.items():
        v = getattr(a, key)
        if not (math.isfinite(v) and lo <= v <= hi):
            raise _fail(where, key, f"must be in [{lo:g}, {hi:g}] degrees, not {v!r}")
    if not a.min_deg < a.max_deg:
        raise _fail(where, "max_deg", f"must be greater than min_deg ({a.min_deg} ≥ {a.max_deg})")
    for key in ("velocity_deg_s", "accel_deg_s2"):
        v = getattr(a, key)
        if not (math.isfinite(v) and v > 0):
            raise _fail(where, key, f"must be > 0, not {v!r}")
    lo, hi = a.count_range
    if lo < -EXTENDED_LIMIT or hi > EXTENDED_LIMIT:
        raise _fail(
            where, "max_deg", f"soft limits need counts {lo}…{hi}, beyond ±{EXTENDED_LIMIT}"
        )
    if a.velocity_units > PROFILE_MAX_UNITS:
        raise _fail(where, "velocity_deg_s", f"{a.velocity_deg_s} is too fast for the servo")
    if a.accel_units > PROFILE_MAX_UNITS:
        raise _fail(where, "accel_deg_s2", f"{a.accel_deg_s2} is too high for the servo")


@dataclass(frozen=True, kw_only=True)
class GoniometerConfig:
    """The goniometer bus and its axes.

    ``port``: serial port path (U2D2). ``min_separation_deg``: least angle between the light and
    detector arms at any time. ``move_timeout_s``: time allowed beyond the motion model's duration
    before a move counts as stuck. ``retries``/``retry_wait_s``: bounded retries of a bus
    transaction after a timeout or a corrupt reply, and the wait (then ``clearPort()``) before each
    one. ``poll_interval_s``: sleep between arrival polls (≤ 1 ms keeps overhead low).
    ``position_tolerance_deg``: arrival tolerance. ``model_numbers``: accepted servo models.
    ``auto_recover``: on a hardware error during a move, reboot that servo and retry once.
    """

    port: str
    baudrate: int = 1_000_000
    axes: tuple[AxisConfig, ...]
    min_separation_deg: float = 6.0
    move_timeout_s: float = 2.0
    retries: int = 3
    retry_wait_s: float = 0.05
    poll_interval_s: float = 0.001
    position_tolerance_deg: float = 0.5
    model_numbers: tuple[int, ...] = (1020,)
    auto_recover: bool = False
    _by_name: dict[str, AxisConfig] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _check_gonio(self, "[goniometer]")
        object.__setattr__(self, "_by_name", {a.name: a for a in self.axes})

    def axis(self, name: str) -> AxisConfig:
        return self._by_name[name]

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "[goniometer]") -> GoniometerConfig:
        """Build from the ``[goniometer]`` TOML table. ``axes`` is a table of tables keyed by axis
        name (``[goniometer.axes.light]``) or an array of tables with ``name``."""
        if not isinstance(d, Mapping):
            raise InputError(f"{where}: must be a table")
        keys = {f for f in cls.__dataclass_fields__ if not f.startswith("_")}  # type: ignore[attr-defined]
        _unknown(d, keys, where)
        port = d.get("port")
        if not isinstance(port, str) or not port:
            raise _fail(where, "port", f"must be a non-empty string, not {port!r}")
        raw_axes = d.get("axes")
        axes: list[AxisConfig] = []
        if isinstance(raw_axes, Mapping):
            for name, table in raw_axes.items():
                sub = (
                    f"{where[:-1]}.axes.{name}]" if where.endswith("]") else f"{where}.axes.{name}"
                )
                if not isinstance(table, Mapping):
                    raise InputError(f"{sub}: must be a table")
                if "name" in table and table["name"] != name:
                    raise _fail(sub, "name", f"{table['name']!r} differs from the table name")
                axes.append(AxisConfig.from_dict({**table, "name": name}, sub))
        elif isinstance(raw_axes, list):
            for k, table in enumerate(raw_axes):
                axes.append(AxisConfig.from_dict(table, f"{where} axes[{k}]"))
        else:
            raise _fail(where, "axes", "missing (a table of axis tables is required)")
        models = d.get("model_numbers", [1020])
        if (
            not isinstance(models, list | tuple)
            or not models
            or not all(isinstance(m, int) and not isinstance(m, bool) for m in models)
        ):
            raise _fail(where, "model_numbers", f"must be a list of integers, not {models!r}")
        auto = d.get("auto_recover", False)
        if not isinstance(auto, bool):
            raise _fail(where, "auto_recover", f"must be true or false, not {auto!r}")
        values = dict(
            port=port,
            baudrate=_integer(d, "baudrate", where, 1_000_000),
            axes=tuple(axes),
            min_separation_deg=_number(d, "min_separation_deg", where, 6.0),
            move_timeout_s=_number(d, "move_timeout_s", where, 2.0),
            retries=_integer(d, "retries", where, 3),
            retry_wait_s=_number(d, "retry_wait_s", where, 0.05),
            poll_interval_s=_number(d, "poll_interval_s", where, 0.001),
            position_tolerance_deg=_number(d, "position_tolerance_deg", where, 0.5),
            model_numbers=tuple(models),
            auto_recover=auto,
        )
        try:
            return cls(**values)
        except InputError as exc:
            msg = str(exc).split("] ", 1)[-1]
            raise InputError(f"{where} {msg}") from None


def _check_gonio(c: GoniometerConfig, where: str) -> None:
    if c.baudrate not in SDK_BAUD_RATES:
        raise _fail(where, "baudrate", f"{c.baudrate} is not a supported rate")
    names = [a.name for a in c.axes]
    for req in REQUIRED_AXES:
        if req not in names:
            raise _fail(where, "axes", f"axis {req!r} is missing")
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise _fail(where, "axes", f"axis {sorted(dup)[0]!r} is given twice")
    ids = [a.servo_id for a in c.axes]
    dup_ids = {i for i in ids if ids.count(i) > 1}
    if dup_ids:
        raise _fail(where, "axes", f"servo_id {sorted(dup_ids)[0]} is used by two axes")
    checks = (
        ("min_separation_deg", c.min_separation_deg, 0.0, 180.0),
        ("move_timeout_s", c.move_timeout_s, 0.0, 3600.0),
        ("retry_wait_s", c.retry_wait_s, 0.0, 10.0),
        ("poll_interval_s", c.poll_interval_s, 0.0, 1.0),
        ("position_tolerance_deg", c.position_tolerance_deg, 0.0, 45.0),
    )
    for key, v, lo, hi in checks:
        if not (math.isfinite(v) and lo <= v <= hi):
            raise _fail(where, key, f"must be in [{lo}, {hi}], not {v!r}")
    if not 0 <= c.retries <= 20:
        raise _fail(where, "retries", f"must be in 0–20, not {c.retries!r}")


# ---------------------------------------------------------------------- the driver
class DynamixelGoniometer:
    """The goniometer (:class:`drivers.base.Goniometer`) on a Dynamixel bus.

    ``port_handler``: an SDK ``PortHandler`` (or subclass) to use instead of
    ``WaitingPortHandler(config.port)`` (the SDK's ``PortHandler`` without its busy wait,
    :mod:`drivers.dynamixel_port`). Call :meth:`connect` first (or use ``with``).
    """

    def __init__(self, config: GoniometerConfig, port_handler: PortHandler | None = None) -> None:
        self.config = config
        self.axes: tuple[str, ...] = tuple(a.name for a in config.axes)
        self._cfg = {a.name: a for a in config.axes}
        self._ids = [a.servo_id for a in config.axes]
        handler = port_handler if port_handler is not None else WaitingPortHandler(config.port)
        self.bus = DynamixelBus(
            handler,
            device=DEVICE,
            labels={a.servo_id: a.name for a in config.axes},
            retries=config.retries,
            retry_wait_s=config.retry_wait_s,
        )
        self._known: dict[str, float] | None = None  # last measured angles, at rest
        self._counts: dict[str, int] = {}  # last measured counts
        self._stop = threading.Event()
        self._move_lock = threading.Lock()
        self._torque = False
        self._connected = False
        self._claimed = False

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> DynamixelGoniometer:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def claim(self) -> None:
        """Open the bus port exclusively at the configured baud rate, sending nothing.

        :class:`drivers.errors.DeviceBusy` when another process holds the port. Idempotent;
        :meth:`connect` calls it, an instrument calls it first for all its devices."""
        if not self._claimed:
            self.bus.open(self.config.baudrate)
            self._claimed = True

    def connect(self) -> None:
        """Claim the port, ping each servo and check its model, reboot a servo that reports a
        hardware error, set drive mode, operating mode, position limits and the profile with
        torque off, then enable torque holding the present position."""
        if self._connected:
            return
        self.claim()
        self._connected = True
        try:
            # the reply timeout from the baud rate and the measured round trip
            self.bus.measure_round_trip([a.servo_id for a in self.config.axes])
            for a in self.config.axes:
                model = self.bus.ping(a.servo_id)
                if model not in self.config.model_numbers:
                    raise DeviceError(
                        DEVICE,
                        f"{self.bus.label(a.servo_id)}: model number {model}, expected "
                        f"{' or '.join(map(str, self.config.model_numbers))}",
                    )
            for a in self.config.axes:
                hw = self.bus.read(a.servo_id, ADDR_HARDWARE_ERROR, 1)
                if hw:
                    log.warning(
                        "%s: %s: hardware error %s at connect; rebooting it",
                        DEVICE, self.bus.label(a.servo_id), describe_hardware_error(hw),
                    )  # fmt: skip
                    self._reboot(a)
                self._configure(a)
            self._torque = True
            self._read_positions()
        except Exception:
            self.bus.close()
            self._connected = self._claimed = False
            raise

    def close(self) -> None:
        """Halt any motion and close the port. Torque is left as it is (the arms keep holding).
        A port only claimed (never connected) is closed without a byte sent."""
        if not self._connected:
            if self._claimed:
                self.bus.close()
                self._claimed = False
            return
        try:
            self.stop()
        except DeviceError as exc:
            log.warning("%s: stop at close failed: %s", DEVICE, exc)
        finally:
            self.bus.close()
            self._connected = self._claimed = False

    def _require(self) -> None:
        if not self._connected:
            raise DeviceError(DEVICE, "not connected (call connect() first)")

    def _configure(self, a: AxisConfig) -> None:
        """Torque off, EEPROM settings (written only when they differ), profile, torque on."""
        i = a.servo_id
        bus = self.bus
        bus.write(i, ADDR_TORQUE_ENABLE, 1, 0)
        present = bus.read(i, ADDR_PRESENT_POSITION, 4, signed=True)
        mode = a.operating_mode
        if bus.read(i, ADDR_DRIVE_MODE, 1) != 0:
            bus.write(i, ADDR_DRIVE_MODE, 1, 0)  # velocity-based profile, normal direction
        if bus.read(i, ADDR_OPERATING_MODE, 1) != mode:
            bus.write(i, ADDR_OPERATING_MODE, 1, mode)
        if mode == MODE_POSITION:
            lo, hi = a.count_range
            if not lo <= present <= hi:
                log.warning(
                    "%s: %s: present angle %.3f° is outside the soft limits [%g, %g]",
                    DEVICE, bus.label(i), a.to_deg(present), a.min_deg, a.max_deg,
                )  # fmt: skip
                lo, hi = max(0, min(lo, present)), min(COUNTS_PER_REV - 1, max(hi, present))
            if bus.read(i, ADDR_MIN_POSITION_LIMIT, 4) != lo:
                bus.write(i, ADDR_MIN_POSITION_LIMIT, 4, lo)
            if bus.read(i, ADDR_MAX_POSITION_LIMIT, 4) != hi:
                bus.write(i, ADDR_MAX_POSITION_LIMIT, 4, hi)
        vlim = bus.read(i, ADDR_VELOCITY_LIMIT, 4)
        if a.velocity_units > vlim:
            raise DeviceError(
                DEVICE,
                f"{bus.label(i)}: velocity_deg_s {a.velocity_deg_s} needs Profile Velocity "
                f"{a.velocity_units} but the servo's Velocity Limit is {vlim} "
                f"({vlim * VELOCITY_UNIT_DEG_S / a.gear_ratio:.1f} axis deg/s)",
            )
        bus.write(i, ADDR_PROFILE_ACCELERATION, 4, a.accel_units)
        bus.write(i, ADDR_PROFILE_VELOCITY, 4, a.velocity_units)
        bus.write(i, ADDR_GOAL_POSITION, 4, present)
        bus.write(i, ADDR_TORQUE_ENABLE, 1, 1)

    # ------------------------------------------------------------------ reading
    def _read_block(self) -> dict[str, dict[str, int]]:
        """One SYNC_READ of the poll block for all axes: goal, moving, present (counts)."""
        data = self.bus.sync_read(self._ids, POLL_ADDR, POLL_LEN)
        out = {}
        for a in self.config.axes:
            d = data[a.servo_id]
            out[a.name] = {
                "goal": to_signed(int.from_bytes(d[0:4], "little"), 4),
                "moving": d[ADDR_MOVING - POLL_ADDR],
                "present": to_signed(int.from_bytes(d[16:20], "little"), 4),
                "alert": self.bus.last_error.get(a.servo_id, 0) & ERR_ALERT,
            }
        return out

    def _read_positions(self) -> dict[str, float]:
        data = self.bus.sync_read(self._ids, ADDR_PRESENT_POSITION, 4)
        self._counts = {
            a.name: to_signed(int.from_bytes(data[a.servo_id], "little"), 4)
            for a in self.config.axes
        }
        angles = {n: self._cfg[n].to_deg(c) for n, c in self._counts.items()}
        self._known = dict(angles)
        return angles

    def positions(self) -> dict[str, float]:
        """Present angles of all axes (degrees), read together in one sync read."""
        self._require()
        return self._read_positions()

    def hardware_errors(self) -> dict[str, int]:
        """Hardware Error Status bits of each axis (0 = healthy), in one sync read."""
        self._require()
        data = self.bus.sync_read(self._ids, ADDR_HARDWARE_ERROR, 1)
        return {a.name: data[a.servo_id][0] for a in self.config.axes}

    def read_states(self) -> dict[str, AxisState]:
        """Angle, moving flag and hardware error bits of every axis."""
        self._require()
        block = self._read_block()
        hw = self.hardware_errors()
        return {
            n: AxisState(self._cfg[n].to_deg(b["present"]), bool(b["moving"]), hw[n])
            for n, b in block.items()
        }

    # ------------------------------------------------------------------ planning
    def _goals(self, targets: Mapping[str, float]) -> dict[str, float]:
        """Validated targets, quantised to counts and back (deg)."""
        goals = {}
        for name, value in targets.items():
            if name not in self._cfg:
                raise LimitError(DEVICE, f"unknown axis {name!r} (axes: {', '.join(self.axes)})")
            a = self._cfg[name]
            try:
                v = float(value)
            except (TypeError, ValueError):
                raise LimitError(
                    DEVICE, f"axis '{name}': target {value!r} is not a number"
                ) from None
            if not math.isfinite(v):
                raise LimitError(DEVICE, f"axis '{name}': target {value!r} is not finite")
            eps = 1e-9
            if not a.min_deg - eps <= v <= a.max_deg + eps:
                raise LimitError(
                    DEVICE,
                    f"axis '{name}': target {v:g}° is outside the soft limits "
                    f"[{a.min_deg:g}, {a.max_deg:g}]°",
                )
            goals[name] = a.to_deg(a.to_counts(v))
        return goals

    def _start(self) -> dict[str, float]:
        return dict(self._known) if self._known is not None else self._read_positions()

    def _moves(self, goals: Mapping[str, float], start: Mapping[str, float]) -> dict[str, AxisMove]:
        out = {}
        for n, a in self._cfg.items():
            s = start[n]
            out[n] = AxisMove(
                s, goals.get(n, s), a.effective_velocity_deg_s, a.effective_accel_deg_s2
            )
        return out

    def check_move(self, targets: Mapping[str, float]) -> None:
        """Raise :class:`LimitError` if the move to ``targets`` breaks a soft limit or brings the
        light and detector arms closer than ``min_separation_deg`` at any time of the joint move.
        Uses the last measured positions (reads them only if unknown)."""
        goals = self._goals(targets)
        if "light" not in self._cfg or "detector" not in self._cfg:
            return
        self._require()
        moves = self._moves(goals, self._start())
        self._check_separation(moves["light"], moves["detector"])

    def _check_separation(self, light: AxisMove, det: AxisMove) -> None:
        sep = self.config.min_separation_deg
        if sep <= 0:
            return
        tol = max(self._cfg["light"].deg_per_count, self._cfg["detector"].deg_per_count)
        d0 = light.start - det.start
        lo, hi, t = difference_range(light, det)
        closest = lo if d0 >= 0 else -hi
        if abs(d0) < sep - tol:
            raise LimitError(
                DEVICE,
                f"light and detector arms are {abs(d0):.2f}° apart now, less than the minimum "
                f"separation {sep:g}°; move one arm away by hand first",
            )
        if closest < sep - tol:
            where = (
                "at the end"
                if t >= max(light.duration, det.duration) - 1e-9
                else (f"{t:.3f} s into the move")
            )
            raise LimitError(
                DEVICE,
                f"move refused: light {light.start:.2f}→{light.end:.2f}° and detector "
                f"{det.start:.2f}→{det.end:.2f}° come within {max(closest, 0.0):.2f}° "
                f"({where}); the minimum separation is {sep:g}°",
            )

    def predict_move_time(self, targets: Mapping[str, float]) -> float:
        """Motion-model duration (s) of the move from the last measured positions to ``targets``."""
        self._require()
        moves = self._moves(self._goals(targets), self._start())
        return max(m.duration for m in moves.values())

    # ------------------------------------------------------------------ moving
    def move(
        self, targets: Mapping[str, float], timeout_s: float | None = None
    ) -> dict[str, float]:
        """Start all axes together, wait for arrival, return the measured angles (degrees).

        ``timeout_s``: wall-clock limit of the wait; default the motion-model duration plus
        ``config.move_timeout_s``. Raises :class:`LimitError` (refused, nothing sent),
        :class:`MoveAborted` (e-stop), :class:`DeviceTimeout` (no arrival or no answer),
        :class:`DeviceError` (hardware error: the other axes are halted, torque stays on).
        """
        self._require()
        with self._move_lock:
            try:
                return self._move(targets, timeout_s)
            except _HardwareFault as fault:
                if not self.config.auto_recover:
                    raise fault.error from None
                log.warning("%s: %s; auto_recover: rebooting and retrying", DEVICE, fault.error)
                self.recover(fault.axis)
                try:
                    return self._move(targets, timeout_s)
                except _HardwareFault as again:
                    raise again.error from None

    def _move(self, targets: Mapping[str, float], timeout_s: float | None) -> dict[str, float]:
        goals = self._goals(targets)
        if not self._torque:
            raise DeviceError(DEVICE, "torque is off: call torque(True) before moving")
        moves = self._moves(goals, self._start())
        if "light" in moves and "detector" in moves:
            self._check_separation(moves["light"], moves["detector"])
        duration = max(m.duration for m in moves.values())
        limit = timeout_s if timeout_s is not None else duration + self.config.move_timeout_s
        counts = {n: self._cfg[n].to_counts(v) for n, v in goals.items()}
        by_id = {self._cfg[n].servo_id: c for n, c in counts.items()}
        self._stop.clear()
        self._known = None  # positions are unknown until the move ends
        if by_id:
            self.bus.sync_write(ADDR_GOAL_POSITION, 4, by_id)
        t_start = time.monotonic()
        deadline = t_start + limit
        resends = 0
        tol = {n: self.config.position_tolerance_deg / self._cfg[n].deg_per_count for n in counts}
        while True:
            block = self._read_block()
            if self._stop.is_set():
                raise MoveAborted(DEVICE, "move aborted by emergency stop")
            alerts = [n for n, b in block.items() if b["alert"]]
            if alerts:
                self._hardware_fault(alerts[0])
            lost = {n for n, c in counts.items() if block[n]["goal"] != c}
            if lost:
                if resends >= self.config.retries:
                    names = ", ".join(f"{self.bus.label(self._cfg[n].servo_id)}" for n in lost)
                    self._halt()
                    raise DeviceError(DEVICE, f"{names}: Goal Position not accepted")
                resends += 1
                log.warning("%s: goal not received by %s; resending", DEVICE, sorted(lost))
                self.bus.sync_write(
                    ADDR_GOAL_POSITION, 4, {self._cfg[n].servo_id: counts[n] for n in lost}
                )
            elif not any(b["moving"] for b in block.values()):
                off = [n for n, c in counts.items() if abs(block[n]["present"] - c) > tol[n]]
                if not off:
                    break
                if time.monotonic() - t_start > 0.05:  # a real servo may start a tick late
                    hw = self.hardware_errors()
                    bad = [n for n in off if hw[n]]
                    if bad:
                        self._hardware_fault(bad[0], hw[bad[0]])
                    self._halt()
                    n = off[0]
                    raise DeviceError(
                        DEVICE,
                        f"{self.bus.label(self._cfg[n].servo_id)}: stopped at "
                        f"{self._cfg[n].to_deg(block[n]['present']):.3f}° short of its goal "
                        f"{goals[n]:.3f}° (no hardware error reported)",
                    )
            if time.monotonic() > deadline:
                self._halt()
                slow = [n for n, b in block.items() if b["moving"]] or list(counts)
                raise DeviceTimeout(
                    DEVICE,
                    f"{self.bus.label(self._cfg[slow[0]].servo_id)}: did not arrive within "
                    f"{limit:.2f} s (motion model {duration:.2f} s); motion halted",
                )
            # Poll every poll_interval_s; around the predicted arrival (from 2 ms before to 5 ms
            # after it) poll back to back, so arrival is seen within one round trip.
            elapsed = time.monotonic() - t_start
            if (
                self.config.poll_interval_s > 0
                and not duration - 0.002 < elapsed < duration + 0.005
            ):
                time.sleep(self.config.poll_interval_s)
        self._counts = {n: b["present"] for n, b in block.items()}
        angles = {n: self._cfg[n].to_deg(c) for n, c in self._counts.items()}
        self._known = dict(angles)
        return angles

    def _hardware_fault(self, axis: str, bits: int | None = None) -> None:
        """Halt the other axes and raise :class:`_HardwareFault` for ``axis``."""
        a = self._cfg[axis]
        if bits is None:
            bits = self.bus.read(a.servo_id, ADDR_HARDWARE_ERROR, 1)
        self._halt()
        err = DeviceError(
            DEVICE,
            f"{self.bus.label(a.servo_id)}: hardware error {describe_hardware_error(bits)}; its "
            f"torque is off and the other axes were halted; remove the cause, then call "
            f"recover('{axis}')",
            reply=f"hardware error status 0x{bits:02X}",
        )
        log.error("%s", err)
        raise _HardwareFault(axis, err)

    def _halt(self) -> None:
        """Goal Position := Present Position on every axis (torque unchanged)."""
        data = self.bus.sync_read(self._ids, ADDR_PRESENT_POSITION, 4)
        self.bus.sync_write(
            ADDR_GOAL_POSITION,
            4,
            {i: to_signed(int.from_bytes(d, "little"), 4) for i, d in data.items()},
        )
        self._known = None

    def stop(self) -> None:
        """Emergency stop: every axis holds where it is now (Goal := Present), torque stays on.

        Safe to call from another thread while :meth:`move` waits; that move then raises
        :class:`MoveAborted`."""
        self._require()
        self._stop.set()
        with self.bus.lock:
            self._halt()
        log.info("%s: emergency stop: motion halted, torque on", DEVICE)

    # ------------------------------------------------------------------ torque and recovery
    @property
    def torque_enabled(self) -> bool:
        """Whether the driver last enabled torque on the axes (the emergency stop keeps it on)."""
        return bool(self._torque)

    def torque(self, on: bool) -> None:
        """Enable or disable torque on all axes (enabling holds the present position)."""
        self._require()
        for a in self.config.axes:
            if on:
                present = self.bus.read(a.servo_id, ADDR_PRESENT_POSITION, 4, signed=True)
                self.bus.write(a.servo_id, ADDR_GOAL_POSITION, 4, present)
            self.bus.write(a.servo_id, ADDR_TORQUE_ENABLE, 1, 1 if on else 0)
        self._torque = bool(on)
        self._known = None

    def _reboot(self, a: AxisConfig) -> None:
        """REBOOT, wait for the servo to answer again, check its hardware error is cleared."""
        before = self._counts.get(a.name)
        self.bus.reboot(a.servo_id)
        deadline = time.monotonic() + 3.0
        while True:
            try:
                self.bus.ping(a.servo_id)
                break
            except DeviceTimeout:
                if time.monotonic() > deadline:
                    raise
        hw = self.bus.read(a.servo_id, ADDR_HARDWARE_ERROR, 1)
        if hw:
            raise DeviceError(
                DEVICE,
                f"{self.bus.label(a.servo_id)}: hardware error {describe_hardware_error(hw)} "
                "persists after reboot; torque is off",
            )
        if a.operating_mode == MODE_EXTENDED and before is not None:
            # a reboot loses the multi-turn count: restore it with the Homing Offset
            present = self.bus.read(a.servo_id, ADDR_PRESENT_POSITION, 4, signed=True)
            turns = round((before - present) / COUNTS_PER_REV)
            if turns:
                offset = self.bus.read(a.servo_id, ADDR_HOMING_OFFSET, 4, signed=True)
                self.bus.write(a.servo_id, ADDR_HOMING_OFFSET, 4, offset + turns * COUNTS_PER_REV)

    def recover(self, axis: str) -> None:
        """Reboot ``axis``'s servo (clears its hardware error), restore its settings and turn
        count, and enable its torque again holding the present position."""
        self._require()
        if axis not in self._cfg:
            raise DeviceError(DEVICE, f"unknown axis {axis!r}")
        a = self._cfg[axis]
        log.warning("%s: recovering %s by reboot", DEVICE, self.bus.label(a.servo_id))
        self._reboot(a)
        self._configure(a)
        self._known = None


class _HardwareFault(Exception):
    def __init__(self, axis: str, error: DeviceError) -> None:
        super().__init__(str(error))
        self.axis = axis
        self.error = error
