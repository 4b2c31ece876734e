"""A Dynamixel Protocol 2.0 bus emulator on the far end of a pseudo-terminal.

The real ``dynamixel_sdk`` opens the pty slave (``PortHandler(emulator.port)``) and talks to the
emulated servos as to a U2D2 adapter; the baud rate is ignored. A background thread reads the
master side, parses instruction packets (:mod:`drivers.sim.dynamixel_packets`), lets the addressed
servos (:mod:`drivers.sim.dynamixel_servo`) act, and writes their status packets back.

Instructions: PING, READ, WRITE, REG_WRITE, ACTION, FACTORY_RESET, REBOOT, CLEAR, SYNC_READ,
SYNC_WRITE, FAST_SYNC_READ, BULK_READ, BULK_WRITE. A packet with a bad CRC gets no action and,
when it is addressed to one servo, a status with the CRC error. Status Return Level is honoured.

Fast clock: in ``fast`` mode motion takes no wall time. Each motion-status poll (a read that
includes Moving (122) or Moving Status (123); reads of Present Position alone do not count) of
servos that are moving advances the shared clock by half the duration of the longest running
profile among the polled servos (at least 1 ms), capped at its end. A poller therefore sees any
move finish on its second poll, after one intermediate (mid-move) answer, so an e-stop can still
land mid-move. In ``real`` mode the clock is wall time.

Faults (:class:`BusFaults`, ``emulator.faults``): corrupt, drop or delay the next N status
packets; silence a servo (it never answers); per-servo hardware errors through
:meth:`EmulatedServo.inject_hardware_error`.
"""

from __future__ import annotations

import logging
import os
import select
import threading
import time
import tty
from collections.abc import Iterable, Mapping

from drivers.sim import dynamixel_packets as pk
from drivers.sim.clock import SimClock
from drivers.sim.dynamixel_servo import STATUS_END, STATUS_FIRST, EmulatedServo, ServoError

log = logging.getLogger(__name__)

#: Smallest clock step of a fast-mode status poll (s).
FAST_QUANTUM_S = 0.001


class BusFaults:
    """Fault injection on the replies (status packets) of the whole bus. Thread-safe.

    Each status packet sent consumes one count of the first active fault in the order
    drop → corrupt → delay.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._drop = 0
        self._corrupt = 0
        self._delay = 0
        self._delay_s = 0.0
        self.silent_ids: set[int] = set()

    def drop_replies(self, n: int = 1) -> None:
        """The next ``n`` status packets are not sent."""
        with self._lock:
            self._drop += n

    def corrupt_replies(self, n: int = 1) -> None:
        """The next ``n`` status packets are sent with a wrong CRC."""
        with self._lock:
            self._corrupt += n

    def delay_replies(self, n: int = 1, ms: float = 60.0) -> None:
        """The next ``n`` status packets are sent ``ms`` milliseconds late."""
        with self._lock:
            self._delay += n
            self._delay_s = ms / 1000.0

    @property
    def delays_left(self) -> int:
        """How many of the status packets ordered late by :meth:`delay_replies` are still to
        come (0: every one has been built and scheduled)."""
        with self._lock:
            return self._delay

    def silence(self, dxl_id: int, silent: bool = True) -> None:
        """A servo that hears everything but never answers (a broken data line)."""
        with self._lock:
            (self.silent_ids.add if silent else self.silent_ids.discard)(dxl_id)

    def clear(self) -> None:
        with self._lock:
            self._drop = self._corrupt = self._delay = 0
            self.silent_ids.clear()

    def apply(self, dxl_id: int, packet: bytes) -> tuple[float, bytes] | None:
        """(delay_s, bytes) to send for a status packet of ``dxl_id``, or None to drop it."""
        with self._lock:
            if dxl_id in self.silent_ids:
                return None
            if self._drop:
                self._drop -= 1
                return None
            if self._corrupt:
                self._corrupt -= 1
                return 0.0, packet[:-1] + bytes(((packet[-1] ^ 0x5A) & 0xFF,))
            if self._delay:
                self._delay -= 1
                return self._delay_s, packet
            return 0.0, packet


class DynamixelBusEmulator:
    """Servos on one Protocol 2.0 bus behind a pty. Use as a context manager or start()/stop().

    ``servo_ids``: a list of IDs, or a mapping name → ID (names are labels for messages and
    :meth:`servo`). ``initial_positions``: Present Position (counts) by ID or name, default 2048.
    """

    def __init__(
        self,
        servo_ids: Mapping[str, int] | Iterable[int],
        clock: SimClock,
        model_number: int = 1020,
        initial_positions: Mapping[int | str, int] | None = None,
    ) -> None:
        self.clock = clock
        names = dict(servo_ids) if isinstance(servo_ids, Mapping) else {}
        ids = list(names.values()) if names else [int(i) for i in servo_ids]
        if len(set(ids)) != len(ids):
            raise ValueError(f"duplicate servo IDs: {ids}")
        label = {v: k for k, v in names.items()}
        self.names: dict[str, int] = dict(names)
        initial = dict(initial_positions or {})
        self.servos: dict[int, EmulatedServo] = {}
        for dxl_id in ids:
            pos = initial.get(dxl_id, initial.get(label.get(dxl_id, ""), 2048))
            self.servos[dxl_id] = EmulatedServo(
                dxl_id, clock, model_number, int(pos), label.get(dxl_id, "")
            )
        self.faults = BusFaults()
        self.instruction_count = 0  #: instruction packets received (any CRC)
        self.rx_byte_count = 0  #: bytes received from the client
        self.crc_errors = 0
        self._lock = threading.RLock()
        self._parser = pk.PacketParser()
        self._master: int | None = None
        self._slave: int | None = None
        self._wake_r: int | None = None
        self._wake_w: int | None = None
        self._thread: threading.Thread | None = None
        self._running = False
        self.port: str | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> str:
        """Open the pty and start serving; returns the slave path (also ``.port``)."""
        if self._thread is not None:
            return self.port  # type: ignore[return-value]
        master, slave = os.openpty()
        tty.setraw(slave)
        tty.setraw(master)
        self._master, self._slave = master, slave
        self._wake_r, self._wake_w = os.pipe()
        self.port = os.ttyname(slave)
        self._running = True
        self._thread = threading.Thread(target=self._serve, name="dxl-bus-emulator", daemon=True)
        self._thread.start()
        return self.port

    def stop(self) -> None:
        """Stop the thread and close the pty."""
        if self._thread is None:
            return
        self._running = False
        os.write(self._wake_w, b"x")
        self._thread.join(timeout=5.0)
        self._thread = None
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = self._wake_r = self._wake_w = None

    def __enter__(self) -> DynamixelBusEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def servo(self, key: int | str) -> EmulatedServo:
        """A servo by ID or by name."""
        return self.servos[self.names[key] if isinstance(key, str) else key]

    # ------------------------------------------------------------------ transport
    def _serve(self) -> None:
        master, wake = self._master, self._wake_r
        pending: list[tuple[float, bytes]] = []  # (wall time due, bytes) for late replies
        while self._running:
            timeout = None
            if pending:
                timeout = max(0.0, min(due for due, _ in pending) - time.monotonic())
            ready, _, _ = select.select([master, wake], [], [], timeout)
            if wake in ready:
                break
            now = time.monotonic()
            due = [p for p in pending if p[0] <= now]
            if due:
                pending = [p for p in pending if p[0] > now]
                for _, data in due:
                    self._write(data)
            if master in ready:
                try:
                    data = os.read(master, 4096)
                except OSError:
                    continue
                # Replies due now go out in one write: each syscall gives up the GIL, and under
                # load every re-acquisition can cost a switch interval (5 ms) of reply latency.
                now_out = bytearray()
                for delay, reply in self.feed(data, self._parser):
                    if delay > 0.0 or pending:
                        # keep the wire order: nothing overtakes a late reply
                        due_at = max([time.monotonic() + delay] + [d for d, _ in pending])
                        pending.append((due_at, reply))
                    else:
                        now_out += reply
                if now_out:
                    self._write(bytes(now_out))

    def _write(self, data: bytes) -> None:
        try:
            os.write(self._master, data)
        except OSError as exc:  # the client closed the port
            log.debug("dynamixel emulator: write failed: %s", exc)

    # ------------------------------------------------------------------ protocol
    def feed(self, data: bytes, parser: pk.PacketParser) -> list[tuple[float, bytes]]:
        """Process client bytes; return the replies as (delay_s, bytes), in order."""
        out: list[tuple[float, bytes]] = []
        with self._lock:
            self.rx_byte_count += len(data)
            for packet in parser.feed(data):
                self.instruction_count += 1
                for dxl_id, status in self._handle(packet):
                    sent = self.faults.apply(dxl_id, status)
                    if sent is not None:
                        out.append(sent)
        return out

    def _status(self, servo: EmulatedServo, error: int, params: bytes = b"") -> bytes:
        return pk.build_status(servo.dxl_id, error | servo.error_byte(), params)

    def _reply_level_ok(self, servo: EmulatedServo, instruction: int) -> bool:
        level = servo.value("status_return_level")
        if instruction == pk.PING:
            return True
        if instruction == pk.READ:
            return level >= 1
        return level >= 2

    def _handle(self, p: pk.Packet) -> list[tuple[int, bytes]]:
        """Act on one instruction packet; return [(servo id, status packet bytes)]."""
        if not p.crc_ok:
            self.crc_errors += 1
            servo = self.servos.get(p.dxl_id)
            if servo is None:
                return []
            return [(p.dxl_id, self._status(servo, pk.ERR_CRC))]
        inst = p.instruction
        if inst in (pk.SYNC_READ, pk.FAST_SYNC_READ, pk.SYNC_WRITE):
            return self._sync(p)
        if inst in (pk.BULK_READ, pk.BULK_WRITE, pk.FAST_BULK_READ):
            return self._bulk(p)
        if p.dxl_id == pk.BROADCAST_ID:
            targets = sorted(self.servos.values(), key=lambda s: s.dxl_id)
            replies = []
            for servo in targets:
                status = self._single(servo, p)
                if status is not None and inst == pk.PING:
                    replies.append((servo.dxl_id, status))
            return replies
        servo = self.servos.get(p.dxl_id)
        if servo is None:
            return []
        reply = self._reply_level_ok(servo, inst)  # the level before this instruction applies
        status = self._single(servo, p)
        if status is None or not reply:
            return []
        return [(servo.dxl_id, status)]

    def _single(self, servo: EmulatedServo, p: pk.Packet) -> bytes | None:
        inst, prm = p.instruction, p.params
        try:
            if inst == pk.PING:
                return self._status(servo, 0, pk.u16(servo.model_number) + bytes((46,)))
            if inst == pk.READ:
                if len(prm) != 4:
                    raise ServoError(pk.ERR_DATA_LENGTH)
                addr, length = _u16(prm, 0), _u16(prm, 2)
                self._advance_fast([servo], addr, length)
                return self._status(servo, 0, servo.read(addr, length))
            if inst in (pk.WRITE, pk.REG_WRITE):
                if len(prm) < 3:
                    raise ServoError(pk.ERR_DATA_LENGTH)
                addr = _u16(prm, 0)
                if inst == pk.WRITE:
                    servo.write(addr, prm[2:])
                else:
                    servo.register(addr, prm[2:])
                return self._status(servo, 0)
            if inst == pk.ACTION:
                servo.action()
                return None if p.dxl_id == pk.BROADCAST_ID else self._status(servo, 0)
            if inst == pk.REBOOT:
                # the status goes out first, then the servo restarts; it keeps no alert bit
                servo.reboot()
                return self._status(servo, 0)
            if inst == pk.FACTORY_RESET:
                servo.factory_reset(prm[0] if prm else 0xFF)
                return self._status(servo, 0)
            if inst == pk.CLEAR:
                if prm[:1] != b"\x01" or prm[1:5] != b"\x44\x58\x4c\x22":
                    raise ServoError(pk.ERR_DATA_RANGE)
                servo.clear_multi_turn()
                return self._status(servo, 0)
            raise ServoError(pk.ERR_INSTRUCTION)
        except ServoError as err:
            return self._status(servo, err.code)
        except IndexError:
            return self._status(servo, pk.ERR_DATA_LENGTH)

    def _advance_fast(self, servos: list[EmulatedServo], addr: int, length: int) -> None:
        """Fast clock: a motion-status poll lets time pass toward the end of the moves."""
        if self.clock.speed != "fast" or addr >= STATUS_END or addr + length <= STATUS_FIRST:
            return
        left, dur = max((s.remaining() for s in servos), default=(0.0, 0.0))
        if left <= 0.0:
            return
        step = min(left, max(FAST_QUANTUM_S, dur / 2.0))
        self.clock.advance(step)

    def _sync(self, p: pk.Packet) -> list[tuple[int, bytes]]:
        prm = p.params
        if len(prm) < 4:
            return []
        addr, length = _u16(prm, 0), _u16(prm, 2)
        if p.instruction == pk.SYNC_WRITE:
            step = 1 + length
            for k in range(4, len(prm) - step + 1, step):
                servo = self.servos.get(prm[k])
                if servo is not None:
                    try:
                        servo.write(addr, prm[k + 1 : k + step])
                    except ServoError as err:
                        log.debug("sync write refused by ID %d: error %d", prm[k], err.code)
            return []
        ids = list(prm[4:])
        present = [self.servos[i] for i in ids if i in self.servos]
        self._advance_fast(present, addr, length)
        if p.instruction == pk.SYNC_READ:
            replies = []
            for i in ids:
                servo = self.servos.get(i)
                if servo is None:
                    continue
                replies.append((i, self._read_status(servo, addr, length)))
            return replies
        return self._fast_reply([(s, addr, length) for s in present])

    def _bulk(self, p: pk.Packet) -> list[tuple[int, bytes]]:
        prm = p.params
        if p.instruction == pk.BULK_WRITE:
            k = 0
            while k + 5 <= len(prm):
                dxl_id, addr, length = prm[k], _u16(prm, k + 1), _u16(prm, k + 3)
                servo = self.servos.get(dxl_id)
                if servo is not None:
                    try:
                        servo.write(addr, prm[k + 5 : k + 5 + length])
                    except ServoError as err:
                        log.debug("bulk write refused by ID %d: error %d", dxl_id, err.code)
                k += 5 + length
            return []
        reqs = []
        for k in range(0, len(prm) - 4, 5):
            servo = self.servos.get(prm[k])
            if servo is not None:
                reqs.append((servo, _u16(prm, k + 1), _u16(prm, k + 3)))
        for servo, addr, length in reqs:
            self._advance_fast([servo], addr, length)
        if p.instruction == pk.BULK_READ:
            return [(s.dxl_id, self._read_status(s, a, n)) for s, a, n in reqs]
        return self._fast_reply(reqs)

    def _read_status(self, servo: EmulatedServo, addr: int, length: int) -> bytes:
        try:
            return self._status(servo, 0, servo.read(addr, length))
        except ServoError as err:
            return self._status(servo, err.code)

    def _fast_reply(self, reqs: list[tuple[EmulatedServo, int, int]]) -> list[tuple[int, bytes]]:
        """FAST_SYNC_READ / FAST_BULK_READ: one status packet from the broadcast ID holding
        ``ERR ID DATA CRC`` per servo; each inner CRC is the running CRC of the packet so far and
        the last one is the packet CRC. Not stuffed (the SDK does not unstuff fast replies)."""
        if not reqs:
            return []
        blocks = []
        for servo, addr, length in reqs:
            try:
                data, err = servo.read(addr, length), 0
            except ServoError as e:
                data, err = bytes(length), e.code
            blocks.append(bytes((err | servo.error_byte(), servo.dxl_id)) + data)
        total_len = 1 + sum(len(b) + 2 for b in blocks)  # 0x55, then each block and its CRC
        head = pk.HEADER + bytes((pk.BROADCAST_ID, total_len & 0xFF, total_len >> 8, pk.STATUS))
        packet = bytearray(head)
        for block in blocks:
            packet += block
            crc = pk.crc16(packet)
            packet += bytes((crc & 0xFF, crc >> 8))
        return [(reqs[0][0].dxl_id, bytes(packet))]


def _u16(buf: bytes, k: int) -> int:
    return buf[k] | (buf[k + 1] << 8)
