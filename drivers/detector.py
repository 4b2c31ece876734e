"""SCPI picoammeter over RS-232 (pyserial), Keithley 6485 style (docs/drivers-lamp-detector.md).

The command strings and the reply formats are config (:class:`DetectorConfig`), so another meter
can be used. Rules kept here:

- set commands get no reply: they are written and never read after; queries always have a read
  timeout (``timeout_s`` plus the integration time ``nplc / line_frequency_hz``);
- replies are parsed strictly (``re.fullmatch`` of the configured pattern); anything else is
  garbage: logged with device, request and reply, the input buffer flushed and the query retried
  (bounded); persistent garbage is a :class:`DeviceError` that quotes the reply;
- no reply: the same bounded retry (after waiting ``flush_wait_s`` and flushing, so a late reply
  is not taken as the answer to the next query), then :class:`DeviceTimeout`;
- overflow (the 6485 reports ``+9.9E37``; or the status overflow bit): with auto range the
  reading is retried (the meter up-ranges), up to ``max_autorange_retries``; otherwise, or if it
  still overflows, the :class:`~drivers.base.Reading` has ``overflow=True`` and ``value`` NaN —
  never a number that looks valid;
- after configuration the error queue is read with ``SYST:ERR?`` until it is empty; any error is a
  :class:`DeviceError` naming the codes.

Default ``READ?`` reply (the emulator's, ``FORM:ELEM READ,TIME,STAT`` of a 6485)::

    +1.234567E-09A,+1.234560E+01,+0.000000E+00      reading with unit A, timestamp s, status
"""

from __future__ import annotations

import logging
import math
import re
import string
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from typing import Any, TypeVar

import serial

from common.errors import InputError
from drivers.base import MAX_SERIAL_BAUD, Reading
from drivers.device_lock import busy_text, flock_holder
from drivers.errors import DeviceBusy, DeviceError, DeviceTimeout

log = logging.getLogger(__name__)

DEVICE = "detector"

_NUM = r"[+-]\d\.\d{6}E[+-]\d{2}"
DEFAULT_READ_REGEX = rf"(?P<value>{_NUM})A,(?P<timestamp>{_NUM}),(?P<status>{_NUM})"
DEFAULT_ERROR_REGEX = r'(?P<code>[+-]?\d+),"(?P<message>[^"]*)"'

DEFAULT_COMMANDS: dict[str, Any] = {
    "idn": "*IDN?",
    "reset": "*RST",
    "clear": "*CLS",
    "configure": ["CONF:CURR"],
    "zero_check_off": "SYST:ZCH OFF",
    "auto_range_on": "SENS:CURR:RANG:AUTO ON",
    "auto_range_off": "SENS:CURR:RANG:AUTO OFF",
    "set_range": "SENS:CURR:RANG {range_a:.6E}",
    "set_nplc": "SENS:CURR:NPLC {nplc:g}",
    "read": "READ?",
    "error": "SYST:ERR?",
}
# Placeholders each command may use.
_PLACEHOLDERS = {"set_range": {"range_a": 2e-9}, "set_nplc": {"nplc": 1.0}}

T = TypeVar("T")


@dataclass(frozen=True)
class DetectorConfig:
    """Serial picoammeter settings (times in s, currents in A)."""

    port: str = ""
    baudrate: int = 9600
    timeout_s: float = 0.5
    write_terminator: str = "\n"
    read_terminator: str = "\n"
    retries: int = 3
    flush_wait_s: float = 0.05
    line_frequency_hz: float = 50.0
    nplc: float = 1.0
    fixed_range_a: float | None = None
    overflow_threshold: float = 9.0e37
    overflow_status_bit: int | None = 0
    max_autorange_retries: int = 8
    max_error_queue: int = 20
    read_regex: str = DEFAULT_READ_REGEX
    error_regex: str = DEFAULT_ERROR_REGEX
    commands: Mapping[str, Any] = field(default_factory=lambda: dict(DEFAULT_COMMANDS))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "[detector]") -> DetectorConfig:
        """Build and validate from a config table; :class:`InputError` names the bad key."""
        if not isinstance(d, Mapping):
            raise InputError(f"{where}: expected a table, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in d.items():
            if key not in known:
                raise InputError(f"{where}: unknown key {key!r}")
            kwargs[key] = value
        commands = dict(DEFAULT_COMMANDS)
        given = kwargs.pop("commands", {})
        if not isinstance(given, Mapping):
            raise InputError(f"{where}: commands must be a table of strings")
        for key, value in given.items():
            if key not in DEFAULT_COMMANDS:
                raise InputError(f"{where}: unknown command {key!r} in commands")
            commands[key] = value
        for key in ("fixed_range_a", "overflow_status_bit"):
            if kwargs.get(key, 0) in (-1, "none"):
                kwargs[key] = None
        for key, value in kwargs.items():
            _check_type(where, key, value, getattr(cls, key, None))
        cfg = cls(**kwargs, commands=commands)
        cfg._validate(where)
        return cfg

    def _validate(self, where: str) -> None:
        def bad(key: str, problem: str) -> InputError:
            return InputError(f"{where}: {key} {problem}")

        if not self.port:
            raise bad("port", "must be set (a serial device path or a pyserial URL)")
        if not 0 < self.baudrate <= MAX_SERIAL_BAUD:
            raise bad(
                "baudrate", f"must be 1…{MAX_SERIAL_BAUD} (a serial line rate), not {self.baudrate}"
            )
        for key in ("timeout_s", "line_frequency_hz", "nplc"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0):
                raise bad(key, f"must be a positive number, not {v}")
        if not (math.isfinite(self.flush_wait_s) and self.flush_wait_s >= 0):
            raise bad("flush_wait_s", f"must be >= 0, not {self.flush_wait_s}")
        for key in ("retries", "max_autorange_retries"):
            if getattr(self, key) < 0:
                raise bad(key, f"must be >= 0, not {getattr(self, key)}")
        if self.max_error_queue < 1:
            raise bad("max_error_queue", f"must be >= 1, not {self.max_error_queue}")
        if self.fixed_range_a is not None and not self.fixed_range_a > 0:
            raise bad("fixed_range_a", f"must be a positive current, not {self.fixed_range_a}")
        if self.overflow_status_bit is not None and not 0 <= self.overflow_status_bit <= 31:
            raise bad("overflow_status_bit", f"must be 0..31, not {self.overflow_status_bit}")
        for key in ("write_terminator", "read_terminator"):
            if not getattr(self, key):
                raise bad(key, "must not be empty")
        for key, groups in (("read_regex", {"value"}), ("error_regex", {"code"})):
            try:
                rx = re.compile(getattr(self, key))
            except re.error as exc:
                raise bad(key, f"is not a regular expression: {exc}") from None
            if not groups <= set(rx.groupindex):
                raise bad(key, f"needs the named group(s) {sorted(groups)}")
        for key, value in self.commands.items():
            if key == "configure":
                if not (isinstance(value, list) and all(isinstance(v, str) for v in value)):
                    raise bad("commands.configure", "must be a list of strings")
                continue
            if not isinstance(value, str):
                raise bad(f"commands.{key}", f"must be a string, not {value!r}")
            allowed = set(_PLACEHOLDERS.get(key, {}))
            try:
                fields_ = [f for _, f, _, _ in string.Formatter().parse(value) if f is not None]
            except ValueError as exc:
                raise bad(f"commands.{key}", f"has a bad placeholder: {exc}") from None
            for name in fields_:
                if name not in allowed:  # no attribute or index access: {range_a.__class__}
                    names = ", ".join("{" + a + "}" for a in sorted(allowed)) or "none"
                    raise bad(
                        f"commands.{key}",
                        f"has a bad placeholder {{{name}}} (allowed: {names})",
                    )
            try:
                value.format(**_PLACEHOLDERS.get(key, {}))
            except (KeyError, IndexError, ValueError) as exc:
                raise bad(f"commands.{key}", f"has a bad placeholder: {exc}") from None
        for key in ("idn", "read", "error"):
            if not self.commands[key]:
                raise bad(f"commands.{key}", "must not be empty")


def _check_type(where: str, key: str, value: Any, default: Any) -> None:
    if key in ("fixed_range_a", "overflow_status_bit") and value is None:
        return
    if key in ("fixed_range_a",):
        default = 1.0
    if key in ("overflow_status_bit",):
        default = 0
    if isinstance(default, bool) or default is None:
        return
    if isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
        kind = "an integer"
    elif isinstance(default, float):
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        kind = "a number"
    elif isinstance(default, str):
        ok = isinstance(value, str)
        kind = "a string"
    else:
        return
    if not ok:
        raise InputError(f"{where}: {key} must be {kind}, not {value!r}")


class _NoReply(Exception):
    def __init__(self, partial: bytes) -> None:
        super().__init__(partial)
        self.partial = partial


class ReplyFormatError(ValueError):
    """A reply that does not have the configured format (or is otherwise unusable)."""


class ScpiDetector:
    """A SCPI picoammeter implementing :class:`drivers.base.Detector`."""

    def __init__(self, config: DetectorConfig) -> None:
        self.config = config
        self._ser: serial.Serial | None = None
        self._read_rx = re.compile(config.read_regex)
        self._error_rx = re.compile(config.error_regex)
        self._nplc = config.nplc
        self._auto = True
        #: the fixed current range configured (A); NaN: auto range (or the meter's own)
        self.range_a = math.nan
        self.idn = ""

    # ----------------------------------------------------------------------------- connection
    def claim(self) -> None:
        """Open the port exclusively (pyserial ``exclusive=True``: ``flock``), sending nothing.

        :class:`DeviceBusy` names the port and the holder's PID when another process has it;
        idempotent. Called by :meth:`connect`, or first by an instrument that claims all its
        devices before it talks to any."""
        if self._ser is not None:
            return
        c = self.config
        try:
            self._ser = serial.serial_for_url(
                c.port,
                baudrate=c.baudrate,
                timeout=self._read_timeout(),
                write_timeout=2.0,
                exclusive=True,
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            if "exclusively lock" in str(exc):
                raise DeviceBusy(DEVICE, busy_text(c.port, flock_holder(c.port))) from None
            raise DeviceError(DEVICE, f"cannot open {c.port}: {exc}") from None
        self._ser.reset_input_buffer()

    def connect(self) -> None:
        """Claim the port and check that the meter identifies itself."""
        self.claim()
        self.idn = self.identify()
        log.info("%s: %s on %s", DEVICE, self.idn, self.config.port)

    def close(self) -> None:
        if self._ser is not None:
            self._ser.close()
            self._ser = None

    def __enter__(self) -> ScpiDetector:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _read_timeout(self) -> float:
        return self.config.timeout_s + 1.5 * self._nplc / self.config.line_frequency_hz

    # ----------------------------------------------------------------------------- wire
    def _port(self) -> serial.Serial:
        if self._ser is None:
            raise DeviceError(DEVICE, f"not connected ({self.config.port}); call connect() first")
        return self._ser

    def _write(self, command: str) -> None:
        """A set command: written, never answered."""
        ser = self._port()
        try:
            ser.write((command + self.config.write_terminator).encode("ascii"))
        except (serial.SerialException, OSError) as exc:
            raise DeviceError(
                DEVICE, f"write failed on {self.config.port}: {exc}", request=command
            ) from None

    def _query(self, command: str) -> str:
        ser = self._port()
        term = self.config.read_terminator.encode("ascii")
        try:
            ser.reset_input_buffer()  # nothing stale may be taken as this reply
            ser.write((command + self.config.write_terminator).encode("ascii"))
            raw = ser.read_until(term)
        except (serial.SerialException, OSError) as exc:
            raise DeviceError(
                DEVICE, f"I/O error on {self.config.port}: {exc}", request=command
            ) from None
        if not raw.endswith(term):
            raise _NoReply(raw)
        return raw[: -len(term)].decode("ascii", errors="replace").rstrip("\r")

    def _recover(self) -> None:
        """After a bad or missing reply: let a late reply arrive, then discard it."""
        time.sleep(self.config.flush_wait_s)
        if self._ser is not None:
            self._ser.reset_input_buffer()

    def _ask(self, command: str, parse: Callable[[str], T]) -> T:
        """Query with bounded retries on timeout and on a reply ``parse`` rejects."""
        c = self.config
        attempts = c.retries + 1
        last_reply: str | None = None
        timed_out = any_timeout = False
        for attempt in range(1, attempts + 1):
            try:
                reply = self._query(command)
            except _NoReply as exc:
                timed_out, last_reply = True, exc.partial.decode("ascii", errors="replace")
                any_timeout = True
                log.warning(
                    "%s (%s): no reply to %r within %.3g s (attempt %d of %d), partial %r",
                    DEVICE,
                    c.port,
                    command,
                    self._read_timeout(),
                    attempt,
                    attempts,
                    exc.partial,
                )
                self._recover()
                continue
            try:
                result = parse(reply)
            except ReplyFormatError as exc:
                timed_out, last_reply = False, reply
                log.warning(
                    "%s (%s): bad reply to %r (attempt %d of %d): %r — %s",
                    DEVICE,
                    c.port,
                    command,
                    attempt,
                    attempts,
                    reply,
                    exc,
                )
                self._recover()
                continue
            if any_timeout:
                # After a timeout the reply just taken may have been the late one: the retried
                # query's own answer may still be in flight. Discard it too.
                self._recover()
            return result
        if timed_out:
            raise DeviceTimeout(
                DEVICE,
                f"no reply to {command!r} within {self._read_timeout():.3g} s "
                f"({attempts} attempts)",
                request=command,
                reply=last_reply or "",
            )
        raise DeviceError(
            DEVICE,
            f"unreadable reply to {command!r} after {attempts} attempts: {last_reply!r}",
            request=command,
            reply=last_reply or "",
        )

    # ----------------------------------------------------------------------------- parsing
    def _parse_idn(self, reply: str) -> str:
        text = reply.strip()
        if not text or not text.isprintable():
            raise ReplyFormatError("identification must be one printable line")
        return text

    def _parse_error(self, reply: str) -> tuple[int, str]:
        m = self._error_rx.fullmatch(reply)
        if m is None:
            raise ReplyFormatError(f"not an error-queue entry (expected {self.config.error_regex})")
        message = m.groupdict().get("message") or ""
        return int(m["code"]), message

    def parse_reading(self, reply: str) -> tuple[float, bool]:
        """``(amps, overflow)`` from a ``READ?`` reply, strictly."""
        m = self._read_rx.fullmatch(reply)
        if m is None:
            raise ReplyFormatError(f"does not match {self.config.read_regex}")
        value = float(m["value"])
        if not math.isfinite(value):
            raise ReplyFormatError("reading is not finite")
        groups = m.groupdict()
        overflow = abs(value) >= self.config.overflow_threshold
        bit = self.config.overflow_status_bit
        if bit is not None and groups.get("status") is not None:
            status = float(groups["status"])
            if status != int(status) or status < 0:
                raise ReplyFormatError("status word is not a non-negative integer")
            overflow = overflow or bool(int(status) >> bit & 1)
        return value, overflow

    # ----------------------------------------------------------------------------- protocol
    def identify(self) -> str:
        """The meter's ``*IDN?`` line."""
        return self._ask(self.config.commands["idn"], self._parse_idn)

    def configure(self, nplc: float | None = None, auto_range: bool | None = None) -> None:
        """Reset and set up the meter: current, zero check off, NPLC (power-line cycles per
        reading; ``None``: the config's), auto range or the config's ``fixed_range_a``
        (``auto_range=None``: fixed when the config sets ``fixed_range_a``, else auto — so the
        config key is honoured, issue 15). Then the error queue must be empty, else
        :class:`DeviceError` with the codes."""
        cmd = self.config.commands
        if auto_range is None:
            auto_range = self.config.fixed_range_a is None
        nplc = self.config.nplc if nplc is None else float(nplc)
        if not (math.isfinite(nplc) and nplc > 0):
            raise ValueError(f"{DEVICE}: nplc must be a positive number, not {nplc!r}")
        sequence = [cmd["reset"], cmd["clear"], *cmd["configure"], cmd["zero_check_off"]]
        sequence.append(cmd["set_nplc"].format(nplc=nplc))
        if auto_range:
            sequence.append(cmd["auto_range_on"])
        else:
            sequence.append(cmd["auto_range_off"])
            if self.config.fixed_range_a is not None:
                sequence.append(cmd["set_range"].format(range_a=self.config.fixed_range_a))
        sequence = [s for s in sequence if s]
        for command in sequence:
            self._write(command)
        errors: list[tuple[int, str]] = []
        for _ in range(self.config.max_error_queue):
            code, message = self._ask(cmd["error"], self._parse_error)
            if code == 0:
                break
            errors.append((code, message))
        else:
            errors.append((0, f"error queue not empty after {self.config.max_error_queue} reads"))
        if errors:
            listed = "; ".join(f"{code} {message!r}" for code, message in errors)
            log.error(
                "%s (%s): configuration errors %s after %s",
                DEVICE,
                self.config.port,
                listed,
                sequence,
            )
            raise DeviceError(
                DEVICE,
                f"meter reported {listed} after configuration {sequence}",
                request="; ".join(sequence),
                reply=listed,
            )
        self._nplc = nplc
        self._auto = auto_range
        fixed = self.config.fixed_range_a
        self.range_a = fixed if (not auto_range and fixed is not None) else math.nan
        if self._ser is not None:
            self._ser.timeout = self._read_timeout()

    def _read_one(self) -> tuple[float, bool]:
        command = self.config.commands["read"]
        for retry in range(self.config.max_autorange_retries + 1):
            value, overflow = self._ask(command, self.parse_reading)
            if not overflow:
                return value, False
            log.warning(
                "%s (%s): overflow reading %r (auto range %s, retry %d)",
                DEVICE,
                self.config.port,
                value,
                self._auto,
                retry,
            )
            if not self._auto:
                break
        return math.nan, True

    def read(self, n_average: int = 1) -> Reading:
        """Mean of ``n_average`` readings (A), their sample standard deviation (A, 0 for one),
        the count, and the overflow flag (then ``value`` and ``std`` are NaN)."""
        if not (isinstance(n_average, int) and n_average >= 1):
            raise ValueError(f"{DEVICE}: n_average must be an integer >= 1, not {n_average!r}")
        values: list[float] = []
        for _ in range(n_average):
            value, overflow = self._read_one()
            if overflow:
                return Reading(
                    value=math.nan,
                    std=math.nan,
                    n=len(values) + 1,
                    overflow=True,
                    range_a=self.range_a,
                )
            values.append(value)
        mean = math.fsum(values) / n_average
        if n_average > 1:
            var = math.fsum((v - mean) ** 2 for v in values) / (n_average - 1)
            std = math.sqrt(var)
        else:
            std = 0.0
        return Reading(value=mean, std=std, n=n_average, range_a=self.range_a)
