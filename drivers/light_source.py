"""Lamp controller on Modbus TCP or RTU (pymodbus 3.16.1; docs/drivers-lamp-detector.md).

The register map lives in the config (:class:`LampConfig`), so another controller can be used.
Safety: the lamp is switched off on :meth:`ModbusLightSource.close`, on an interlock or fault
report, and at interpreter exit (an ``atexit`` hook registered by :meth:`connect`); the run engine
calls ``close()`` on abort and at the end of a run.

Faults: a lost connection is retried with a bounded exponential back-off (reconnecting each time);
a Modbus exception response (``isError()``) is a :class:`DeviceError` naming the register; an open
interlock or a fault bit is a :class:`DeviceError` after the lamp has been switched off.
"""

from __future__ import annotations

import atexit
import logging
import math
import time
import weakref
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from typing import Any

from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.exceptions import ModbusException

from common.errors import InputError
from drivers.base import MAX_SERIAL_BAUD, LampStatus, lamp_problem
from drivers.device_lock import EndpointLock
from drivers.errors import DeviceError, DeviceTimeout

log = logging.getLogger(__name__)

DEVICE = "light source"


@dataclass(frozen=True)
class LampConfig:
    """Lamp controller settings. Addresses are wire addresses from 0; scales are fractions of full
    scale per register count; times in seconds; tolerances relative (fraction of the set point)."""

    transport: str = "tcp"  # "tcp" or "rtu"
    host: str = "127.0.0.1"
    port: int = 502
    serial_port: str = ""
    baudrate: int = 19200
    device_id: int = 1
    timeout_s: float = 1.0
    # Connection loss: attempts per request, back-off doubling from initial to max.
    reconnect_attempts: int = 5
    backoff_initial_s: float = 0.1
    backoff_max_s: float = 2.0
    # Register map.
    on_coil: int = 0
    fault_reset_coil: int | None = 1
    setpoint_register: int = 0
    setpoint_scale: float = 1e-4
    output_register: int = 0
    output_register_type: str = "input"  # "input" or "holding"
    output_scale: float = 1e-4
    status_register: int = 1
    status_register_type: str = "input"  # "input" or "holding"
    ready_bit: int = 1
    interlock_bit: int = 2
    fault_bit: int = 3
    # Readiness: warm-up bit, then the measured output steady within tolerance over a window.
    poll_interval_s: float = 0.2
    stability_tolerance: float = 0.005
    stability_window_s: float = 2.0
    stability_min_samples: int = 3
    off_at_exit: bool = True

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "[light_source]") -> LampConfig:
        """Build and validate from a config table; :class:`InputError` names the bad key."""
        if not isinstance(d, Mapping):
            raise InputError(f"{where}: expected a table, got {type(d).__name__}")
        known = {f.name: f for f in fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in d.items():
            if key not in known:
                raise InputError(f"{where}: unknown key {key!r}")
            default = known[key].default
            kwargs[key] = _coerce(where, key, value, default)
        cfg = cls(**kwargs)
        cfg._validate(where)
        return cfg

    def _validate(self, where: str) -> None:
        def bad(key: str, problem: str) -> InputError:
            return InputError(f"{where}: {key} {problem}")

        if self.transport not in ("tcp", "rtu"):
            raise bad("transport", f"must be 'tcp' or 'rtu', not {self.transport!r}")
        if self.transport == "tcp":
            if not self.host:
                raise bad("host", "must not be empty for transport 'tcp'")
            if not 0 < self.port < 65536:
                raise bad("port", f"must be 1..65535, not {self.port}")
        else:
            if not self.serial_port:
                raise bad("serial_port", "must be set for transport 'rtu'")
            if not 0 < self.baudrate <= MAX_SERIAL_BAUD:
                raise bad(
                    "baudrate",
                    f"must be 1…{MAX_SERIAL_BAUD} (a serial line rate), not {self.baudrate}",
                )
        if not 0 <= self.device_id <= 247:
            raise bad("device_id", f"must be 0..247, not {self.device_id}")
        for key in ("timeout_s", "backoff_initial_s", "backoff_max_s", "poll_interval_s"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0):
                raise bad(key, f"must be a finite number >= 0, not {v}")
        if self.timeout_s <= 0:
            raise bad("timeout_s", f"must be > 0, not {self.timeout_s}")
        if self.reconnect_attempts < 1:
            raise bad("reconnect_attempts", f"must be >= 1, not {self.reconnect_attempts}")
        for key in ("on_coil", "setpoint_register", "output_register", "status_register"):
            v = getattr(self, key)
            if not 0 <= v <= 0xFFFF:
                raise bad(key, f"must be a register address 0..65535, not {v}")
        if self.fault_reset_coil is not None and not 0 <= self.fault_reset_coil <= 0xFFFF:
            raise bad("fault_reset_coil", f"must be 0..65535, not {self.fault_reset_coil}")
        for key in ("output_register_type", "status_register_type"):
            if getattr(self, key) not in ("input", "holding"):
                raise bad(key, f"must be 'input' or 'holding', not {getattr(self, key)!r}")
        for key in ("ready_bit", "interlock_bit", "fault_bit"):
            if not 0 <= getattr(self, key) <= 15:
                raise bad(key, f"must be a bit number 0..15, not {getattr(self, key)}")
        bits = [self.ready_bit, self.interlock_bit, self.fault_bit]
        if len(set(bits)) != 3:
            raise bad("ready_bit", "interlock_bit and fault_bit must be three different bits")
        for key in ("setpoint_scale", "output_scale"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0):
                raise bad(key, f"must be a positive number, not {v}")
        if not 0 < self.stability_tolerance < 1:
            raise bad("stability_tolerance", f"must be in (0, 1), not {self.stability_tolerance}")
        if self.stability_window_s < 0:
            raise bad("stability_window_s", f"must be >= 0, not {self.stability_window_s}")
        if self.stability_min_samples < 2:
            raise bad("stability_min_samples", f"must be >= 2, not {self.stability_min_samples}")

    @property
    def lock_key(self) -> str:
        """What one client at a time may hold: ``tcp HOST:PORT`` (the host resolved, so
        ``localhost`` and ``127.0.0.1`` are one endpoint) or ``rtu SERIAL_PORT``."""
        if self.transport == "tcp":
            import socket

            try:
                host = socket.gethostbyname(self.host)
            except OSError:
                host = self.host
            return f"tcp {host}:{self.port}"
        return f"rtu {self.serial_port}"

    @property
    def endpoint(self) -> str:
        if self.transport == "tcp":
            return f"tcp {self.host}:{self.port} id {self.device_id}"
        return f"rtu {self.serial_port}@{self.baudrate} id {self.device_id}"


def _coerce(where: str, key: str, value: Any, default: Any) -> Any:
    """Type-check one config value against the field's default type."""
    if key == "fault_reset_coil":
        if value is None or value == -1:
            return None
        default = 0
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise InputError(f"{where}: {key} must be true or false, not {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{where}: {key} must be an integer, not {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise InputError(f"{where}: {key} must be a number, not {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise InputError(f"{where}: {key} must be a string, not {value!r}")
        return value
    return value


class ModbusLightSource:
    """A lamp controller implementing :class:`drivers.base.LightSource`."""

    def __init__(self, config: LampConfig) -> None:
        self.config = config
        self._client: ModbusTcpClient | ModbusSerialClient | None = None
        self._setpoint = 0.0
        self._atexit: Callable[[], None] | None = None
        self._lock: EndpointLock | None = None  # made at claim(): lock_key may resolve a name

    # ----------------------------------------------------------------------------- connection
    def _make_client(self) -> ModbusTcpClient | ModbusSerialClient:
        c = self.config
        if c.transport == "tcp":
            return ModbusTcpClient(c.host, port=c.port, timeout=c.timeout_s, retries=0)
        return ModbusSerialClient(
            c.serial_port, baudrate=c.baudrate, timeout=c.timeout_s, retries=0
        )

    def claim(self) -> None:
        """Take this endpoint's advisory lock (one client per endpoint, :mod:`drivers.device_lock`),
        sending nothing; :class:`drivers.errors.DeviceBusy` naming the endpoint and the holder's
        PID when another process holds it. Idempotent; :meth:`connect` calls it."""
        if self._lock is None:
            self._lock = EndpointLock(DEVICE, self.config.lock_key)
        self._lock.acquire()

    def connect(self) -> None:
        """Claim the endpoint, open the connection (bounded retries with back-off) and check the
        controller answers."""
        self.claim()
        if self._client is None:
            self._client = self._make_client()
        self._request("status register", self._read_status_word)
        if self.config.off_at_exit and self._atexit is None:
            ref = weakref.ref(self)

            def _off_at_exit() -> None:
                me = ref()
                if me is not None:
                    me.close()

            self._atexit = _off_at_exit
            atexit.register(_off_at_exit)

    def close(self) -> None:
        """Switch the lamp off (best effort, logged) and release the connection."""
        if self._client is not None:
            try:
                self.off()
            except DeviceError as exc:
                log.error("%s: could not switch the lamp off on close: %s", DEVICE, exc)
            self._client.close()
            self._client = None
        if self._lock is not None:
            self._lock.release()
        if self._atexit is not None:
            atexit.unregister(self._atexit)
            self._atexit = None

    def __enter__(self) -> ModbusLightSource:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _request(self, what: str, fn: Callable[[Any], Any]) -> Any:
        """Run ``fn(client)`` (one Modbus request); reconnect with back-off on a lost connection.

        A Modbus exception response raises :class:`DeviceError` naming ``what`` (the register).
        """
        c = self.config
        if self._client is None:
            raise DeviceError(DEVICE, f"not connected ({c.endpoint}); call connect() first")
        delay = c.backoff_initial_s
        last = ""
        for attempt in range(1, c.reconnect_attempts + 1):
            try:
                if not self._client.connected and not self._client.connect():
                    raise ConnectionError(f"cannot connect to {c.endpoint}")
                rr = fn(self._client)
            except (ModbusException, OSError) as exc:
                last = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                log.warning(
                    "%s: %s failed (attempt %d of %d, %s): %s",
                    DEVICE,
                    what,
                    attempt,
                    c.reconnect_attempts,
                    c.endpoint,
                    last,
                )
                self._client.close()
                if attempt < c.reconnect_attempts:
                    time.sleep(delay)
                    delay = min(c.backoff_max_s, 2 * delay if delay > 0 else 0.0)
                continue
            if rr.isError():
                code = getattr(rr, "exception_code", "?")
                msg = f"{what}: Modbus exception {code} ({_EXC_NAMES.get(code, 'unknown')})"
                log.error("%s: %s (%s), reply %r", DEVICE, msg, c.endpoint, rr)
                raise DeviceError(DEVICE, msg, request=what, reply=repr(rr))
            return rr
        raise DeviceTimeout(
            DEVICE,
            f"no connection to {c.endpoint} after {c.reconnect_attempts} attempts ({what}): {last}",
            request=what,
            reply=last,
        )

    # ----------------------------------------------------------------------------- registers
    def _read_reg(self, client: Any, address: int, kind: str) -> Any:
        if kind == "input":
            return client.read_input_registers(address, count=1, device_id=self.config.device_id)
        return client.read_holding_registers(address, count=1, device_id=self.config.device_id)

    def _read_status_word(self, client: Any) -> Any:
        return self._read_reg(client, self.config.status_register, self.config.status_register_type)

    def _write_coil(self, what: str, address: int, value: bool) -> None:
        self._request(
            f"{what} coil {address}",
            lambda cl: cl.write_coil(address, value, device_id=self.config.device_id),
        )

    # ----------------------------------------------------------------------------- protocol
    def status(self) -> LampStatus:
        """Read the lamp state (no exception for interlock/fault: see :meth:`check`)."""
        c = self.config
        coil = self._request(
            f"on coil {c.on_coil}",
            lambda cl: cl.read_coils(c.on_coil, count=1, device_id=c.device_id),
        )
        word = self._request(
            f"status {c.status_register_type} register {c.status_register}",
            self._read_status_word,
        ).registers[0]
        raw = self._request(
            f"output {c.output_register_type} register {c.output_register}",
            lambda cl: self._read_reg(cl, c.output_register, c.output_register_type),
        ).registers[0]
        return LampStatus(
            on=bool(coil.bits[0]),
            ready=bool(word >> c.ready_bit & 1),
            output=raw * c.output_scale,
            interlock_open=bool(word >> c.interlock_bit & 1),
            fault=bool(word >> c.fault_bit & 1),
        )

    def check(self) -> LampStatus:
        """Like :meth:`status`, but interlock or fault: lamp off, then :class:`DeviceError`."""
        st = self.status()
        self._raise_on_safety(st)
        return st

    def _raise_on_safety(self, st: LampStatus) -> None:
        if not (st.interlock_open or st.fault):
            return
        reason = lamp_problem(st, need_ready=False)
        try:
            self.off()
        except DeviceError as exc:
            log.error("%s: switching off after %s failed: %s", DEVICE, reason, exc)
        log.error("%s: %s (%s); lamp switched off", DEVICE, reason, self.config.endpoint)
        hint = "close the interlock" if st.interlock_open else "clear the fault (reset_fault())"
        raise DeviceError(DEVICE, f"{reason}; lamp switched off — {hint} and switch on again")

    def on(self, intensity: float = 1.0) -> None:
        """Set the intensity (fraction of full scale, 0 < intensity <= 1) and switch on."""
        c = self.config
        if not (isinstance(intensity, int | float) and 0.0 < intensity <= 1.0):
            raise ValueError(f"{DEVICE}: intensity must be in (0, 1], not {intensity!r}")
        self.check()
        counts = round(intensity / c.setpoint_scale)
        self._request(
            f"set point holding register {c.setpoint_register}",
            lambda cl: cl.write_register(c.setpoint_register, counts, device_id=c.device_id),
        )
        self._setpoint = counts * c.setpoint_scale
        self._write_coil("on", c.on_coil, True)

    def off(self) -> None:
        """Switch the lamp off."""
        self._write_coil("on", self.config.on_coil, False)

    def reset_fault(self) -> None:
        """Pulse the fault-reset coil (if the map has one)."""
        if self.config.fault_reset_coil is None:
            raise DeviceError(DEVICE, "no fault_reset_coil in the register map")
        self._write_coil("fault reset", self.config.fault_reset_coil, True)

    def wait_ready(self, timeout_s: float) -> LampStatus:
        """Wait (wall time) until the ready bit is set AND the measured output has stayed within
        ``stability_tolerance`` of its mean over ``stability_window_s`` and over at least
        ``stability_min_samples`` polls (the window stretches to cover that many). Raises
        :class:`DeviceTimeout` after ``timeout_s``, :class:`DeviceError` if the lamp is off, the
        interlock opens or a fault appears."""
        c = self.config
        deadline = time.monotonic() + timeout_s
        window: list[tuple[float, float]] = []
        st = self.status()
        while True:
            self._raise_on_safety(st)
            if not st.on:
                raise DeviceError(DEVICE, "lamp is off: switch it on before waiting for ready")
            now = time.monotonic()
            if not lamp_problem(st, need_ready=True):
                window.append((now, st.output))
                # Keep the newest sample at or before the window's start, so the span can reach
                # it, and never fewer than stability_min_samples: when a poll takes longer than
                # the window (a loaded machine, a slow link) the check spans the last few polls
                # instead of never being met.
                while (
                    len(window) > c.stability_min_samples
                    and window[1][0] <= now - c.stability_window_s
                ):
                    window.pop(0)
                values = [v for _, v in window]
                span = now - window[0][0]
                mean = sum(values) / len(values)
                if (
                    len(values) >= c.stability_min_samples
                    and span >= c.stability_window_s
                    and mean > 0
                    and max(values) - min(values) <= c.stability_tolerance * mean
                ):
                    return st
            else:
                window.clear()
            if now >= deadline:
                raise DeviceTimeout(
                    DEVICE,
                    f"not ready and stable within {timeout_s:g} s "
                    f"(ready={st.ready}, output={st.output:.4f})",
                )
            time.sleep(c.poll_interval_s)
            st = self.status()


_EXC_NAMES = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value",
    4: "device failure",
    5: "acknowledge",
    6: "device busy",
    10: "gateway path unavailable",
    11: "gateway target failed to respond",
}
