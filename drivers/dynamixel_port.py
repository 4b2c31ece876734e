"""Bus transactions on a Dynamixel Protocol 2.0 bus through ``dynamixel_sdk``, made safe to use.

One lock per bus (the SDK is not thread-safe), one lock-holding call per transaction. Timeouts
and corrupt replies are retried a bounded number of times; before each retry the port waits
``retry_wait_s`` and then clears its input (``clearPort()``), so that a late reply is thrown away
instead of being taken as the answer to the next request. Every fault is logged with the device,
the request and the result code or the servo's error byte. Giving up raises
:class:`drivers.errors.DeviceTimeout` (no answer) or :class:`drivers.errors.DeviceError`,
naming the servo by its label (e.g. ``axis 'light' (ID 1)``).

Counts and registers live here and in :mod:`drivers.goniometer`; nothing above sees them.
"""

from __future__ import annotations

import logging
import select
import threading
import time
from collections.abc import Callable, Mapping, Sequence

import serial
from dynamixel_sdk import (
    COMM_PORT_BUSY,
    COMM_RX_CORRUPT,
    COMM_RX_FAIL,
    COMM_RX_TIMEOUT,
    COMM_SUCCESS,
    COMM_TX_FAIL,
    GroupSyncRead,
    GroupSyncWrite,
    PacketHandler,
    PortHandler,
)
from dynamixel_sdk.port_handler import LATENCY_TIMER

from drivers.device_lock import busy_text, flock_holder
from drivers.errors import DeviceBusy, DeviceError, DeviceTimeout

log = logging.getLogger("drivers.goniometer")

ERR_ALERT = 0x80
#: the longest reply allowance (ms): measured round trips and retries after timeouts stop here
REPLY_ALLOWANCE_CAP_MS = 500.0
ERR_CRC = 3
_RETRYABLE = {COMM_RX_TIMEOUT, COMM_RX_CORRUPT, COMM_TX_FAIL, COMM_RX_FAIL, COMM_PORT_BUSY}
_ERROR_NAMES = {
    1: "result fail",
    2: "instruction error",
    3: "CRC error",
    4: "data range error",
    5: "data length error",
    6: "data limit error",
    7: "access error",
}


def describe_error(error: int) -> str:
    """Human text for a status error byte."""
    parts = []
    if error & 0x7F:
        parts.append(_ERROR_NAMES.get(error & 0x7F, f"error {error & 0x7F}"))
    if error & ERR_ALERT:
        parts.append("alert (hardware error)")
    return ", ".join(parts) or "no error"


def to_signed(value: int, size: int) -> int:
    """Two's complement of an unsigned ``size``-byte value."""
    bits = 8 * size
    value &= (1 << bits) - 1
    return value - (1 << bits) if value >= 1 << (bits - 1) else value


def to_bytes(value: int, size: int) -> list[int]:
    """Little-endian bytes of ``value`` (signed values wrap)."""
    return list((value & ((1 << (8 * size)) - 1)).to_bytes(size, "little"))


class WaitingPortHandler(PortHandler):
    """``PortHandler`` whose reads wait for bytes (at most ``read_wait_s``) instead of spinning.

    The SDK opens the port with ``timeout=0`` and calls ``readPort`` in a tight loop until a
    reply is complete or its packet timeout (about 34 ms) has passed. That busy wait burns a core
    and, inside one Python process, keeps other threads (a GUI, the bus emulator of the simulated
    instrument) from the GIL, so their replies come late exactly when a reply is awaited. Here a
    read blocks in the OS for at most ``read_wait_s`` (1 ms) for the bytes asked for, with the GIL
    released. The SDK still checks its timeout after every read, so a timeout is seen at most
    ``read_wait_s`` later than with the stock handler; a reply is taken as soon as it is in.
    """

    read_wait_s = 0.001
    #: time allowed for a reply beyond its bytes' time on the wire (ms): the SDK's own 2 × its
    #: 16 ms latency timer + 2; raised from the measured round trip by
    #: :meth:`DynamixelBus.measure_round_trip`
    reply_allowance_ms = 2.0 * LATENCY_TIMER + 2.0

    def setPacketTimeout(self, packet_length):  # noqa: N802 (SDK name)
        """The SDK's timeout (bytes on the wire at the baud rate + an allowance), with the
        allowance this bus measured instead of a constant."""
        self.packet_start_time = self.getCurrentTime()
        self.packet_timeout = self.tx_time_per_byte * packet_length + self.reply_allowance_ms

    def setupPort(self, cflag_baud):  # noqa: N802 (SDK name)
        """Open the port *exclusively* (pyserial ``exclusive=True``: ``flock(LOCK_EX|LOCK_NB)``),
        so a second process on the same bus is refused before it sends a byte; a baud-rate change
        on an open port reconfigures it in place instead of closing and reopening (the SDK's
        way), which would drop the lock for a moment."""
        ser = getattr(self, "ser", None)
        if self.is_open and ser is not None and ser.is_open:
            ser.baudrate = self.baudrate
        else:
            self.ser = serial.Serial(
                port=self.port_name,
                baudrate=self.baudrate,
                bytesize=serial.EIGHTBITS,
                timeout=0,
                exclusive=True,
            )
        self.is_open = True
        self.ser.reset_input_buffer()
        self.tx_time_per_byte = (1000.0 / self.baudrate) * 10.0
        return True

    def readPort(self, length):  # noqa: N802 (SDK name)
        data = self.ser.read(length)  # what is there now (the SDK's port has timeout 0)
        fd = getattr(self.ser, "fd", None)
        if len(data) < length and fd is not None:
            select.select([fd], [], [], self.read_wait_s)
            data += self.ser.read(length - len(data))
        return data


class _SyncRead(GroupSyncRead):
    """``GroupSyncRead`` that also keeps each servo's status error byte and the failing ID."""

    def rxPacket(self):  # noqa: N802 (SDK name)
        self.last_result = False
        self.errors: dict[int, int] = {}
        self.failed_id: int | None = None
        result = COMM_RX_FAIL
        for dxl_id in self.data_dict:
            data, result, error = self.ph.readRx(self.port, dxl_id, self.data_length)
            if result != COMM_SUCCESS:
                self.failed_id = dxl_id
                return result
            self.data_dict[dxl_id] = data
            self.errors[dxl_id] = error
        self.last_result = True
        return result


class DynamixelBus:
    """Transactions on one bus. ``labels`` maps servo ID → name used in messages.

    All methods are thread-safe (one lock) and raise :class:`DeviceError` /
    :class:`DeviceTimeout` after ``retries`` retries.
    """

    def __init__(
        self,
        port_handler: PortHandler,
        *,
        device: str = "goniometer",
        labels: Mapping[int, str] | None = None,
        retries: int = 3,
        retry_wait_s: float = 0.05,
    ) -> None:
        self.port = port_handler
        self.ph = PacketHandler(2.0)
        self.device = device
        self.labels = dict(labels or {})
        self.retries = retries
        self.retry_wait_s = retry_wait_s
        self.lock = threading.RLock()
        self._sync_reads: dict[tuple[int, int, tuple[int, ...]], _SyncRead] = {}
        #: Last status error byte seen from each servo (alert bit = hardware error).
        self.last_error: dict[int, int] = {}

    def label(self, dxl_id: int) -> str:
        name = self.labels.get(dxl_id)
        return f"axis '{name}' (ID {dxl_id})" if name else f"servo ID {dxl_id}"

    # ------------------------------------------------------------------ port
    def open(self, baudrate: int) -> None:
        """Open the port at ``baudrate``; DeviceError naming the port if that fails."""
        name = self.port.getPortName()
        try:
            ok = self.port.openPort()
        except Exception as exc:  # pyserial raises SerialException/OSError
            if "exclusively lock" in str(exc):
                raise DeviceBusy(self.device, busy_text(name, flock_holder(name))) from None
            raise DeviceError(self.device, f"cannot open port {name!r}: {exc}") from exc
        if not ok:
            raise DeviceError(self.device, f"cannot open port {name!r}")
        if not self.port.setBaudRate(baudrate):
            raise DeviceError(self.device, f"port {name!r}: baud rate {baudrate} not supported")

    def close(self) -> None:
        with self.lock:
            if getattr(self.port, "is_open", False):
                self.port.closePort()

    # ------------------------------------------------------------------ retry core
    def _transact(
        self,
        dxl_id: int | None,
        request: str,
        attempt: Callable[[], tuple[int, int, object]],
        failed_id: Callable[[], int | None] | None = None,
    ) -> tuple[int, object]:
        """Run ``attempt() -> (result, error, value)`` with retries; return (error, value).
        Each retry after a timeout doubles the reply allowance (up to REPLY_ALLOWANCE_CAP_MS):
        a reply late because the machine is busy gets the time it needs on the next attempt."""
        last_result = COMM_SUCCESS
        last_id = dxl_id
        waiting = isinstance(self.port, WaitingPortHandler)
        for k in range(self.retries + 1):
            with self.lock:
                base = self.port.reply_allowance_ms if waiting else 0.0
                try:
                    if waiting and k and last_result == COMM_RX_TIMEOUT:
                        self.port.reply_allowance_ms = min(base * 2**k, REPLY_ALLOWANCE_CAP_MS)
                    result, error, value = attempt()
                except (OSError, ValueError) as exc:  # port vanished / closed
                    raise DeviceError(
                        self.device, f"{self._who(dxl_id)}: {request}: port failure: {exc}",
                        request=request,
                    ) from exc  # fmt: skip
                finally:
                    if waiting:
                        self.port.reply_allowance_ms = base
                if result == COMM_SUCCESS and (error & 0x7F) == ERR_CRC:
                    result = COMM_RX_CORRUPT  # our instruction arrived damaged: send again
                if result == COMM_SUCCESS:
                    return error, value
                last_result = result
                last_id = failed_id() if failed_id is not None else dxl_id
                if last_id is None:
                    last_id = dxl_id
                reply = self.ph.getTxRxResult(result)
                # a retried fault is logged in full but at DEBUG (a busy bus retries often: at
                # INFO it flooded the GUI's log panel); the final failure is an error
                log.log(
                    logging.DEBUG if result in _RETRYABLE and k < self.retries else logging.WARNING,
                    "%s: %s: %s: %s (result %d), attempt %d of %d",
                    self.device, self._who(last_id), request, reply, result, k + 1,
                    self.retries + 1,
                )  # fmt: skip
                if result not in _RETRYABLE:
                    break
                # A late reply must not be taken as the answer to the next request.
                time.sleep(self.retry_wait_s)
                self.port.clearPort()
        reply = self.ph.getTxRxResult(last_result)
        msg = f"{self._who(last_id)}: {request}: {reply} after {self.retries + 1} attempts"
        log.error("%s: %s", self.device, msg)
        cls = DeviceTimeout if last_result == COMM_RX_TIMEOUT else DeviceError
        raise cls(self.device, msg, request=request, reply=reply)

    def _who(self, dxl_id: int | None) -> str:
        return "bus" if dxl_id is None else self.label(dxl_id)

    def _check_error(self, dxl_id: int, request: str, error: int) -> int:
        """Record the alert bit; raise DeviceError for an instruction the servo refused."""
        self.last_error[dxl_id] = error
        if error & 0x7F:
            text = describe_error(error)
            log.error(
                "%s: %s: %s: servo replied %s", self.device, self.label(dxl_id), request, text
            )
            raise DeviceError(
                self.device, f"{self.label(dxl_id)}: {request}: servo replied {text}",
                request=request, reply=f"error 0x{error:02X}",
            )  # fmt: skip
        return error

    # ------------------------------------------------------------------ timing
    def measure_round_trip(
        self,
        ids: Sequence[int],
        pings: int = 8,
        factor: float = 4.0,
        cap_ms: float | None = None,
    ) -> tuple[float, float]:
        """Ping each of ``ids`` ``pings`` times and set the reply allowance of the port's
        timeout to ``factor`` × the slowest round trip seen (less the ping's bytes on the wire),
        never below the SDK's own allowance nor above ``cap_ms``: a busy machine, a slow USB
        adapter or a long cable gets the time its replies take, and retries stay for faults.
        Measured with the allowance at ``cap_ms``, so a slow bus is measured, not timed out.
        Returns (slowest round trip, allowance) in ms. A no-op for a port handler without the
        allowance (a vendor ``PortHandler``)."""
        if not isinstance(self.port, WaitingPortHandler):
            return 0.0, 0.0
        cap_ms = REPLY_ALLOWANCE_CAP_MS if cap_ms is None else cap_ms
        base = type(self.port).reply_allowance_ms
        wire_ms = self.port.tx_time_per_byte * (10 + 14)  # ping instruction + status packet
        worst = 0.0
        self.port.reply_allowance_ms = cap_ms  # while measuring: a slow reply is a sample
        for dxl_id in ids:
            for _ in range(pings):
                t0 = time.perf_counter()
                self.ping(dxl_id)
                worst = max(worst, 1000.0 * (time.perf_counter() - t0))
        allowance = min(max(base, factor * max(worst - wire_ms, 0.0)), cap_ms)
        self.port.reply_allowance_ms = allowance
        log.info(
            "%s: bus round trip up to %.2f ms over %d pings: reply allowance %.1f ms",
            self.device, worst, pings * len(ids), allowance,
        )  # fmt: skip
        return worst, allowance

    # ------------------------------------------------------------------ single servo
    def ping(self, dxl_id: int) -> int:
        """Model number of ``dxl_id``."""
        req = "ping"
        error, model = self._transact(
            dxl_id, req, lambda: _reorder(self.ph.ping(self.port, dxl_id))
        )
        self._check_error(dxl_id, req, error)
        return int(model)

    def read(self, dxl_id: int, address: int, size: int, *, signed: bool = False) -> int:
        """Read a 1-, 2- or 4-byte item."""
        fn = {1: self.ph.read1ByteTxRx, 2: self.ph.read2ByteTxRx, 4: self.ph.read4ByteTxRx}[size]
        req = f"read {size} byte(s) at address {address}"
        error, value = self._transact(dxl_id, req, lambda: _reorder(fn(self.port, dxl_id, address)))
        self._check_error(dxl_id, req, error)
        return to_signed(int(value), size) if signed else int(value)

    def write(self, dxl_id: int, address: int, size: int, value: int) -> int:
        """Write a 1-, 2- or 4-byte item; returns the status error byte (alert bit only)."""
        fn = {1: self.ph.write1ByteTxRx, 2: self.ph.write2ByteTxRx, 4: self.ph.write4ByteTxRx}
        raw = value & ((1 << (8 * size)) - 1)
        req = f"write {value} ({size} byte(s)) at address {address}"

        def attempt() -> tuple[int, int, object]:
            result, error = fn[size](self.port, dxl_id, address, raw)
            return result, error, None

        error, _ = self._transact(dxl_id, req, attempt)
        return self._check_error(dxl_id, req, error)

    def reboot(self, dxl_id: int) -> None:
        req = "reboot"

        def attempt() -> tuple[int, int, object]:
            result, error = self.ph.reboot(self.port, dxl_id)
            return result, error, None

        error, _ = self._transact(dxl_id, req, attempt)
        self._check_error(dxl_id, req, error & 0x7F)

    # ------------------------------------------------------------------ groups
    def sync_read(self, ids: Sequence[int], address: int, length: int) -> dict[int, bytes]:
        """One SYNC_READ of ``length`` bytes at ``address`` from ``ids``; bytes by ID."""
        key = (address, length, tuple(ids))
        group = self._sync_reads.get(key)
        if group is None:
            group = _SyncRead(self.port, self.ph, address, length)
            for dxl_id in ids:
                group.addParam(dxl_id)
            self._sync_reads[key] = group
        req = f"sync read {length} byte(s) at address {address}"

        def attempt() -> tuple[int, int, object]:
            result = group.txRxPacket()
            if result == COMM_SUCCESS:
                for dxl_id in ids:
                    if group.errors.get(dxl_id, 0) & 0x7F == ERR_CRC:
                        group.failed_id = dxl_id  # our request arrived damaged: send again
                        return COMM_RX_CORRUPT, 0, None
                    if len(group.data_dict[dxl_id]) != length:
                        group.failed_id = dxl_id
                        if group.errors.get(dxl_id, 0) & 0x7F:
                            return COMM_SUCCESS, 0, None  # refused: reported below
                        return COMM_RX_CORRUPT, 0, None
            return result, 0, None

        self._transact(None, req, attempt, failed_id=lambda: getattr(group, "failed_id", None))
        out: dict[int, bytes] = {}
        for dxl_id in ids:
            self._check_error(dxl_id, req, group.errors.get(dxl_id, 0))
            out[dxl_id] = bytes(group.data_dict[dxl_id])
        return out

    def sync_write(self, address: int, size: int, values: Mapping[int, int]) -> None:
        """One SYNC_WRITE (broadcast, no reply) of ``size``-byte ``values`` by ID."""
        group = GroupSyncWrite(self.port, self.ph, address, size)
        for dxl_id, value in values.items():
            group.addParam(dxl_id, to_bytes(value, size))
        req = f"sync write {size} byte(s) at address {address} " + ", ".join(
            f"ID {i}={v}" for i, v in values.items()
        )
        self._transact(None, req, lambda: (group.txPacket(), 0, None))


def _reorder(t: tuple) -> tuple[int, int, object]:
    """SDK (value, result, error) → (result, error, value)."""
    value, result, error = t
    return result, error, value
