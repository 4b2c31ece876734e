"""One emulated Dynamixel X-series servo (XM430-W350 class): control table and motion.

Control table: the X-series addresses 0–147 (PROTOCOLS.md table plus the gains and the other
items between them). Rules the servo enforces, as the e-manual describes them:

- the EEPROM area (address < 64) is locked while Torque Enable is 1 → access error;
- read-only items and undefined addresses cannot be written → access error; a write must start
  and end on item boundaries (a partial item → data length error);
- a value outside an item's range → data limit error (nothing written); Goal Position is limited
  to [Min, Max Position Limit] in position mode (3) and to ±1,048,575 in extended mode (4);
  Profile Velocity is limited by Velocity Limit;
- Torque Enable cannot be set to 1 while Hardware Error Status is non-zero → result fail;
- reads of gaps between items return 0, reads past address 147 → access error.

Motion: a Goal Position write with torque on starts a rest-to-rest trapezoidal profile from the
present position (:func:`drivers.motion.position_at`) with Profile Velocity (0 → Velocity Limit)
and Profile Acceleration (0 → unlimited), timed by the shared :class:`SimClock`. A new goal
during a move starts a new profile from the present position at rest (the real servo blends from
its present velocity; the emulator halts and restarts). Drive Mode is stored but its reverse and
time-based-profile bits are not emulated (the driver sets Drive Mode 0). Present Position =
shaft position + Homing Offset. A reboot loses the multi-turn count in extended position mode
(the shaft position is reduced to one turn), as the real servo does.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

from drivers.motion import ACCEL_UNIT_DEG_S2, VELOCITY_UNIT_DEG_S, move_time, position_at
from drivers.sim import dynamixel_packets as pk
from drivers.sim.clock import SimClock

COUNTS_PER_REV = 4096
DEG_PER_COUNT = 360.0 / COUNTS_PER_REV
EXTENDED_LIMIT = 1_048_575

# Hardware Error Status bits
HW_INPUT_VOLTAGE = 0x01
HW_OVERHEATING = 0x04
HW_ENCODER = 0x08
HW_ELECTRICAL_SHOCK = 0x10
HW_OVERLOAD = 0x20


@dataclass(frozen=True)
class Item:
    """One control-table item: address, size (bytes), name, writable, default, range, signed."""

    address: int
    size: int
    name: str
    writable: bool = True
    default: int = 0
    lo: int = 0
    hi: int = 0
    signed: bool = False


def _items() -> tuple[Item, ...]:
    r = False  # read-only marker for readability
    return (
        Item(0, 2, "model_number", r, 1020),
        Item(2, 4, "model_information", r, 0),
        Item(6, 1, "firmware_version", r, 46),
        Item(7, 1, "id", True, 1, 0, 252),
        Item(8, 1, "baud_rate", True, 1, 0, 7),
        Item(9, 1, "return_delay_time", True, 250, 0, 254),
        Item(10, 1, "drive_mode", True, 0, 0, 13),
        Item(11, 1, "operating_mode", True, 3, 0, 16),
        Item(12, 1, "secondary_id", True, 255, 0, 255),
        Item(13, 1, "protocol_type", True, 2, 1, 2),
        Item(20, 4, "homing_offset", True, 0, -1_044_479, 1_044_479, True),
        Item(24, 4, "moving_threshold", True, 10, 0, 1023),
        Item(31, 1, "temperature_limit", True, 80, 0, 100),
        Item(32, 2, "max_voltage_limit", True, 160, 95, 160),
        Item(34, 2, "min_voltage_limit", True, 95, 95, 160),
        Item(36, 2, "pwm_limit", True, 885, 0, 885),
        Item(38, 2, "current_limit", True, 1193, 0, 1193),
        Item(44, 4, "velocity_limit", True, 200, 0, 1023),
        Item(48, 4, "max_position_limit", True, 4095, 0, 4095),
        Item(52, 4, "min_position_limit", True, 0, 0, 4095),
        Item(60, 1, "startup_configuration", True, 0, 0, 3),
        Item(63, 1, "shutdown", True, 0x34, 0, 255),
        Item(64, 1, "torque_enable", True, 0, 0, 1),
        Item(65, 1, "led", True, 0, 0, 1),
        Item(68, 1, "status_return_level", True, 2, 0, 2),
        Item(69, 1, "registered_instruction", r, 0),
        Item(70, 1, "hardware_error_status", r, 0),
        Item(76, 2, "velocity_i_gain", True, 1920, 0, 16383),
        Item(78, 2, "velocity_p_gain", True, 100, 0, 16383),
        Item(80, 2, "position_d_gain", True, 0, 0, 16383),
        Item(82, 2, "position_i_gain", True, 0, 0, 16383),
        Item(84, 2, "position_p_gain", True, 800, 0, 16383),
        Item(88, 2, "feedforward_2nd_gain", True, 0, 0, 16383),
        Item(90, 2, "feedforward_1st_gain", True, 0, 0, 16383),
        Item(98, 1, "bus_watchdog", True, 0, 0, 127),
        Item(100, 2, "goal_pwm", True, 885, -885, 885, True),
        Item(102, 2, "goal_current", True, 1193, -1193, 1193, True),
        Item(104, 4, "goal_velocity", True, 0, -1023, 1023, True),
        Item(108, 4, "profile_acceleration", True, 0, 0, 32767),
        Item(112, 4, "profile_velocity", True, 0, 0, 32767),
        Item(116, 4, "goal_position", True, 0, -EXTENDED_LIMIT, EXTENDED_LIMIT, True),
        Item(120, 2, "realtime_tick", r, 0),
        Item(122, 1, "moving", r, 0),
        Item(123, 1, "moving_status", r, 0),
        Item(124, 2, "present_pwm", r, 0, signed=True),
        Item(126, 2, "present_current", r, 0, signed=True),
        Item(128, 4, "present_velocity", r, 0, signed=True),
        Item(132, 4, "present_position", r, 0, signed=True),
        Item(136, 4, "velocity_trajectory", r, 0, signed=True),
        Item(140, 4, "position_trajectory", r, 0, signed=True),
        Item(144, 2, "present_input_voltage", r, 120),
        Item(146, 1, "present_temperature", r, 35),
        Item(147, 1, "backup_ready", r, 0),
    )


ITEMS: tuple[Item, ...] = _items()
BY_NAME: dict[str, Item] = {it.name: it for it in ITEMS}
BY_ADDRESS: dict[int, Item] = {it.address: it for it in ITEMS}
TABLE_END = 148
EEPROM_END = 64
#: Addresses whose value is computed from the motion state at read time.
DYNAMIC_FIRST, DYNAMIC_END = 120, 144
#: Reads overlapping these addresses (Moving, Moving Status) are motion-status polls: they
#: advance a fast clock.
STATUS_FIRST, STATUS_END = 122, 124
_OPERATING_MODES = {0, 1, 3, 4, 5, 16}


class ServoError(Exception):
    """An instruction the servo refuses: ``code`` is the status error number (1–7)."""

    def __init__(self, code: int) -> None:
        super().__init__(code)
        self.code = code


class EmulatedServo:
    """Control table and motion of one servo. Thread-safe; times come from ``clock``.

    Public helpers for tests and the simulated instrument: :meth:`present_position`,
    :meth:`inject_hardware_error`, :meth:`value`, :meth:`set_shaft_position`.
    """

    def __init__(self, dxl_id: int, clock: SimClock, model_number: int = 1020,
                 position: int = 2048, name: str = "") -> None:  # fmt: skip
        self.clock = clock
        self.name = name
        self.model_number = model_number
        self._lock = threading.RLock()
        self._table = bytearray(TABLE_END)
        self._registered: tuple[int, bytes] | None = None
        for it in ITEMS:
            self._store(it, it.default)
        self._store(BY_NAME["model_number"], model_number)
        self._store(BY_NAME["id"], dxl_id)
        # Motion state, in shaft counts (float): rest at _p0 until _t0, then a profile to _p1.
        self._p0 = float(position)
        self._p1 = float(position)
        self._t0 = clock.now()
        self._dur = 0.0
        self._v = 1.0  # deg/s of the shaft, for the running profile
        self._a = math.inf
        self._store(BY_NAME["goal_position"], position)

    # ----------------------------------------------------------------- table access helpers
    @property
    def dxl_id(self) -> int:
        return self.value("id")

    def _store(self, item: Item, value: int) -> None:
        raw = value & ((1 << (8 * item.size)) - 1)
        self._table[item.address : item.address + item.size] = raw.to_bytes(item.size, "little")

    def _load(self, item: Item) -> int:
        raw = int.from_bytes(self._table[item.address : item.address + item.size], "little")
        if item.signed and raw >= 1 << (8 * item.size - 1):
            raw -= 1 << (8 * item.size)
        return raw

    def value(self, name: str) -> int:
        """The present value of a control-table item (dynamic items computed at the clock's now)."""
        item = BY_NAME[name]
        with self._lock:
            if DYNAMIC_FIRST <= item.address < DYNAMIC_END:
                image = self._dynamic_image(self.clock.now())
                off = item.address - DYNAMIC_FIRST
                raw = int.from_bytes(image[off : off + item.size], "little")
                if item.signed and raw >= 1 << (8 * item.size - 1):
                    raw -= 1 << (8 * item.size)
                return raw
            return self._load(item)

    @property
    def torque_enabled(self) -> bool:
        return bool(self._table[64])

    @property
    def hardware_error(self) -> int:
        return self._table[70]

    # ----------------------------------------------------------------- motion
    def _shaft_at(self, t: float) -> float:
        if self._dur <= 0.0 or t >= self._t0 + self._dur:
            return self._p1
        if t <= self._t0:
            return self._p0
        dist_deg = (self._p1 - self._p0) * DEG_PER_COUNT
        s = float(position_at(t - self._t0, dist_deg, self._v, self._a))
        return self._p0 + s / DEG_PER_COUNT

    def _velocity_at(self, t: float) -> float:
        """Shaft velocity (deg/s) by a central difference of the profile."""
        if self._dur <= 0.0 or t >= self._t0 + self._dur or t <= self._t0:
            return 0.0
        h = 1e-4
        return (self._shaft_at(t + h) - self._shaft_at(t - h)) * DEG_PER_COUNT / (2 * h)

    def _freeze(self, t: float) -> None:
        """End the running profile at the shaft position of time ``t``."""
        p = self._shaft_at(t)
        self._p0 = self._p1 = p
        self._t0 = t
        self._dur = 0.0

    def remaining(self, t: float | None = None) -> tuple[float, float]:
        """(seconds left in the running profile, its whole duration); (0, 0) at rest."""
        with self._lock:
            t = self.clock.now() if t is None else t
            if self._dur <= 0.0:
                return 0.0, 0.0
            return max(self._t0 + self._dur - t, 0.0), self._dur

    def present_position(self) -> int:
        """Present Position (counts, signed) at the clock's now."""
        with self._lock:
            return self._present(self.clock.now())

    def _present(self, t: float) -> int:
        return int(round(self._shaft_at(t))) + self._load(BY_NAME["homing_offset"])

    def set_shaft_position(self, counts: float) -> None:
        """Put the shaft at ``counts`` at rest (as if turned by hand with torque off)."""
        with self._lock:
            self._p0 = self._p1 = float(counts)
            self._t0 = self.clock.now()
            self._dur = 0.0

    def _start_move(self, goal_present: int, t: float) -> None:
        start = self._shaft_at(t)
        goal = float(goal_present - self._load(BY_NAME["homing_offset"]))
        pv = self._load(BY_NAME["profile_velocity"])
        pa = self._load(BY_NAME["profile_acceleration"])
        vlim = self._load(BY_NAME["velocity_limit"])
        v_units = pv if pv > 0 else max(vlim, 1)
        v = v_units * VELOCITY_UNIT_DEG_S
        a = pa * ACCEL_UNIT_DEG_S2 if pa > 0 else math.inf
        if abs(goal - start) < 1.0:
            # within one count of the shaft (a halt's Goal := Present, rounded): nothing to
            # move, as on a servo; a sub-count "move" would stay moving on the fast clock
            # until someone polled its motion status
            self._p0 = self._p1 = start
            self._t0, self._dur = t, 0.0
            return
        dist_deg = (goal - start) * DEG_PER_COUNT
        self._p0, self._p1, self._t0 = start, goal, t
        self._v, self._a = v, a
        self._dur = float(move_time(dist_deg, v, a)) if goal != start else 0.0

    def _dynamic_image(self, t: float) -> bytes:
        """Bytes of addresses 120–143 at time ``t``."""
        present = self._present(t)
        moving = self._dur > 0.0 and t < self._t0 + self._dur
        goal = self._load(BY_NAME["goal_position"])
        threshold = self._load(BY_NAME["moving_threshold"])
        status = 0
        if not moving and abs(goal - present) <= threshold and self.torque_enabled:
            status |= 0x01
        if moving:
            status |= 0x02
        if math.isinf(self._a):
            status |= 0x10  # rectangular profile
        else:
            status |= 0x30  # trapezoidal (or triangular, not distinguished)
        vel_units = int(round(self._velocity_at(t) / VELOCITY_UNIT_DEG_S))
        tick = int(t * 1000.0) % 32768
        out = bytearray()
        out += pk.u16(tick)
        out += bytes((int(moving), status))
        out += pk.u16(0)  # present PWM
        out += pk.u16(0)  # present current
        out += pk.u32(vel_units)
        out += pk.u32(present)
        out += pk.u32(vel_units)  # velocity trajectory
        out += pk.u32(int(round(self._p1)) + self._load(BY_NAME["homing_offset"]))
        return bytes(out)

    # ----------------------------------------------------------------- instructions
    def read(self, address: int, length: int) -> bytes:
        """READ: ``length`` bytes from ``address``; raises :class:`ServoError` on a bad range."""
        if length < 1 or address < 0 or address + length > TABLE_END:
            raise ServoError(pk.ERR_ACCESS)
        with self._lock:
            data = bytearray(self._table[address : address + length])
            # zero the gaps (undefined addresses read as 0)
            defined = bytearray(length)
            for it in ITEMS:
                lo = max(it.address, address)
                hi = min(it.address + it.size, address + length)
                for k in range(lo, hi):
                    defined[k - address] = 1
            for k in range(length):
                if not defined[k]:
                    data[k] = 0
            if address < DYNAMIC_END and address + length > DYNAMIC_FIRST:
                image = self._dynamic_image(self.clock.now())
                for k in range(max(address, DYNAMIC_FIRST), min(address + length, DYNAMIC_END)):
                    data[k - address] = image[k - DYNAMIC_FIRST]
            return bytes(data)

    def _check_write(self, address: int, data: bytes) -> list[tuple[Item, int]]:
        """Validate a write; return the (item, value) pairs it sets, or raise ServoError."""
        end = address + len(data)
        if not data or address < 0 or end > TABLE_END:
            raise ServoError(pk.ERR_ACCESS)
        pairs: list[tuple[Item, int]] = []
        a = address
        while a < end:
            item = BY_ADDRESS.get(a)
            if item is None:
                inside = any(it.address < a < it.address + it.size for it in ITEMS)
                raise ServoError(pk.ERR_DATA_LENGTH if inside else pk.ERR_ACCESS)
            if not item.writable:
                raise ServoError(pk.ERR_ACCESS)
            if a + item.size > end:
                raise ServoError(pk.ERR_DATA_LENGTH)
            raw = int.from_bytes(data[a - address : a - address + item.size], "little")
            if item.signed and raw >= 1 << (8 * item.size - 1):
                raw -= 1 << (8 * item.size)
            pairs.append((item, raw))
            a += item.size
        torque_on = self.torque_enabled
        for item, value in pairs:
            if item.address < EEPROM_END and torque_on:
                raise ServoError(pk.ERR_ACCESS)
            if not item.lo <= value <= item.hi:
                raise ServoError(pk.ERR_DATA_LIMIT)
            if item.name == "operating_mode" and value not in _OPERATING_MODES:
                raise ServoError(pk.ERR_DATA_LIMIT)
            if item.name == "profile_velocity":
                if value > self._pending(pairs, "velocity_limit"):
                    raise ServoError(pk.ERR_DATA_LIMIT)
            if item.name == "goal_position" and self._pending(pairs, "operating_mode") == 3:
                lo = self._pending(pairs, "min_position_limit")
                hi = self._pending(pairs, "max_position_limit")
                if not lo <= value <= hi:
                    raise ServoError(pk.ERR_DATA_LIMIT)
            if item.name == "torque_enable" and value == 1 and self.hardware_error:
                raise ServoError(pk.ERR_RESULT_FAIL)
        return pairs

    def _pending(self, pairs: list[tuple[Item, int]], name: str) -> int:
        for item, value in pairs:
            if item.name == name:
                return value
        return self._load(BY_NAME[name])

    def write(self, address: int, data: bytes) -> None:
        """WRITE: all-or-nothing; raises :class:`ServoError` with the status error number."""
        with self._lock:
            pairs = self._check_write(address, data)
            t = self.clock.now()
            for item, value in pairs:
                self._apply(item, value, t)

    def _apply(self, item: Item, value: int, t: float) -> None:
        if item.name == "torque_enable":
            was = self.torque_enabled
            self._store(item, value)
            if value and not was:
                # Enabling torque holds the present position (Goal Position := Present Position).
                self._freeze(t)
                self._store(BY_NAME["goal_position"], self._present(t))
            elif not value:
                self._freeze(t)  # freewheel: the emulated shaft stays where it is
            return
        if item.name == "homing_offset":
            self._store(item, value)
            return
        self._store(item, value)
        if item.name == "goal_position" and self.torque_enabled:
            self._start_move(value, t)
        elif item.name == "operating_mode":
            self._freeze(t)

    def register(self, address: int, data: bytes) -> None:
        """REG_WRITE: validate now, apply on ACTION."""
        with self._lock:
            self._check_write(address, data)
            self._registered = (address, bytes(data))
            self._table[69] = 1

    def action(self) -> None:
        """ACTION: apply a registered write, if any."""
        with self._lock:
            if self._registered is None:
                return
            address, data = self._registered
            self._registered = None
            self._table[69] = 0
            try:
                self.write(address, data)
            except ServoError:
                pass  # the state changed since REG_WRITE; the real servo ignores it too

    def reboot(self) -> None:
        """REBOOT: RAM to defaults, hardware error cleared, torque off; EEPROM kept."""
        with self._lock:
            t = self.clock.now()
            self._freeze(t)
            if self._load(BY_NAME["operating_mode"]) == 4:
                self._p0 = self._p1 = self._p0 % COUNTS_PER_REV  # multi-turn count is lost
            for it in ITEMS:
                if it.address >= EEPROM_END:
                    self._store(it, it.default)
            self._registered = None
            self._store(BY_NAME["goal_position"], self._present(t))

    def factory_reset(self, option: int) -> None:
        """FACTORY_RESET: 0xFF everything, 0x01 all but ID, 0x02 all but ID and baud rate."""
        with self._lock:
            if option not in (0x01, 0x02, 0xFF):
                raise ServoError(pk.ERR_DATA_RANGE)
            if self.torque_enabled:
                raise ServoError(pk.ERR_ACCESS)
            keep = {}
            if option in (0x01, 0x02):
                keep["id"] = self._load(BY_NAME["id"])
            if option == 0x02:
                keep["baud_rate"] = self._load(BY_NAME["baud_rate"])
            for it in ITEMS:
                self._store(it, it.default)
            self._store(BY_NAME["model_number"], self.model_number)
            for name, value in keep.items():
                self._store(BY_NAME[name], value)
            self._freeze(self.clock.now())

    def clear_multi_turn(self) -> None:
        """CLEAR (option 0x01): reduce the shaft position to one turn, at rest only."""
        with self._lock:
            t = self.clock.now()
            if self._dur > 0.0 and t < self._t0 + self._dur:
                raise ServoError(pk.ERR_RESULT_FAIL)
            self._freeze(t)
            self._p0 = self._p1 = self._p0 % COUNTS_PER_REV

    def inject_hardware_error(self, bits: int) -> None:
        """Set Hardware Error Status bits; bits in the Shutdown mask drop torque and stop the
        shaft where it is (e.g. ``HW_OVERLOAD``). Only REBOOT clears them."""
        with self._lock:
            t = self.clock.now()
            self._table[70] |= bits & 0xFF
            if bits & self._table[63]:
                self._freeze(t)
                self._table[64] = 0

    def error_byte(self) -> int:
        """The alert bit for status packets."""
        return pk.ERR_ALERT if self._table[70] else 0
