"""An in-process ``PortHandler`` wired straight to a :class:`DynamixelBusEmulator`.

For machines without pseudo-terminals (Windows): the simulated-instrument factory passes
``InProcessPortHandler(emulator)`` to ``DynamixelGoniometer(config, port_handler=...)``. The driver
code is unchanged: it still calls the SDK, which still builds, stuffs and checksums every packet;
only the bytes travel through a buffer instead of a pty. Late replies (fault injection) are held
back until their time, as on the pty.
"""

from __future__ import annotations

import threading
import time

from dynamixel_sdk import PortHandler

from drivers.sim.dynamixel_bus import DynamixelBusEmulator
from drivers.sim.dynamixel_packets import PacketParser


class InProcessPortHandler(PortHandler):
    """A ``PortHandler`` whose far end is ``emulator`` (no serial port involved)."""

    def __init__(self, emulator: DynamixelBusEmulator, name: str = "inprocess:dynamixel") -> None:
        super().__init__(name)
        self._emulator = emulator
        self._parser = PacketParser()
        self._rx = bytearray()
        self._pending: list[tuple[float, bytes]] = []
        self._lock = threading.Lock()

    def setupPort(self, cflag_baud):  # noqa: N802 (SDK name)
        self.is_open = True
        self.tx_time_per_byte = (1000.0 / self.baudrate) * 10.0
        with self._lock:
            self._rx.clear()
        return True

    def closePort(self):  # noqa: N802
        self.is_open = False

    def _release(self) -> None:
        now = time.monotonic()
        while self._pending and self._pending[0][0] <= now:
            self._rx.extend(self._pending.pop(0)[1])

    def clearPort(self):  # noqa: N802
        with self._lock:
            self._release()
            self._rx.clear()

    def getBytesAvailable(self):  # noqa: N802
        with self._lock:
            self._release()
            return len(self._rx)

    def readPort(self, length):  # noqa: N802
        with self._lock:
            self._release()
            data = bytes(self._rx[:length])
            del self._rx[:length]
        return data

    def writePort(self, packet):  # noqa: N802
        data = bytes(packet)
        replies = self._emulator.feed(data, self._parser)
        with self._lock:
            last = self._pending[-1][0] if self._pending else 0.0
            now = time.monotonic()
            for delay, reply in replies:
                due = max(now + delay, last)
                last = due
                if due <= now and not self._pending:
                    self._rx.extend(reply)
                else:
                    self._pending.append((due, reply))
        return len(data)
