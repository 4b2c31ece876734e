"""Small in-test devices implementing the drivers.base protocols (for the engine unit tests;
end-to-end tests with the wire-level emulators live elsewhere)."""

from __future__ import annotations

import math
import threading

from drivers.base import LampStatus, Reading
from drivers.errors import DeviceError, DeviceTimeout, LimitError


class Gonio:
    axes = ("tilt", "light", "detector")

    def __init__(self, min_sep: float = 6.0, fail_on_move: int | None = None) -> None:
        self.pos = {"tilt": 90.0, "light": 20.0, "detector": 160.0}
        self.min_sep = min_sep
        self.fail_on_move = fail_on_move
        self.moves: list[dict[str, float]] = []
        self.stops = 0
        self.closed = False
        self.lock = threading.Lock()

    def check_move(self, targets):
        new = {**self.pos, **targets}
        for axis in ("light", "detector"):
            if not 5.0 <= new[axis] <= 175.0:
                raise LimitError("goniometer", f"{axis} {new[axis]:g} deg outside [5, 175]")
        s0 = self.pos["light"] - self.pos["detector"]
        s1 = new["light"] - new["detector"]
        if abs(s1) < self.min_sep or math.copysign(1, s0) != math.copysign(1, s1):
            raise LimitError("goniometer", f"arm separation broken moving to {targets}")

    def move(self, targets, timeout_s=None):
        with self.lock:
            if self.fail_on_move is not None and len(self.moves) == self.fail_on_move:
                raise DeviceTimeout("goniometer", "servo 2 did not answer", request="ping 2")
            self.check_move(targets)
            self.moves.append(dict(targets))
            self.pos.update({k: float(v) for k, v in targets.items()})
            # measured: a deterministic small offset, as an encoder would show
            return {k: v + 0.01 for k, v in self.pos.items()}

    def positions(self):
        return dict(self.pos)

    def stop(self):
        self.stops += 1

    def close(self):
        self.closed = True


class Lamp:
    def __init__(self, fault_after_status: int | None = None) -> None:
        self.is_on = False
        self.history: list[str] = []
        self.n_status = 0
        self.fault_after_status = fault_after_status

    def on(self, intensity: float = 1.0) -> None:
        self.is_on = True
        self.history.append("on")

    def off(self) -> None:
        self.is_on = False
        self.history.append("off")

    def wait_ready(self, timeout_s: float) -> LampStatus:
        return LampStatus(on=self.is_on, ready=self.is_on, output=0.98)

    def status(self) -> LampStatus:
        self.n_status += 1
        fault = self.fault_after_status is not None and self.n_status > self.fault_after_status
        return LampStatus(on=self.is_on, ready=self.is_on, output=0.98, fault=fault)

    def close(self) -> None:
        self.off()


class Det:
    """Signal = a smooth function of the arm angles, in amperes."""

    def __init__(
        self, gonio: Gonio, fail_on_read: int | None = None, overflow_on_read: int | None = None
    ) -> None:
        self.gonio = gonio
        self.reads = 0
        self.fail_on_read = fail_on_read
        self.overflow_on_read = overflow_on_read

    def configure(self, nplc=None, auto_range=True) -> None:
        pass

    def read(self, n_average: int = 1) -> Reading:
        k = self.reads
        self.reads += 1
        if self.fail_on_read is not None and k == self.fail_on_read:
            raise DeviceError("detector", "overrange error -222", request="READ?", reply="-222")
        p = self.gonio.pos
        value = 1e-6 * (1.0 + math.cos(math.radians(p["light"] + p["detector"] - 180.0)))
        return Reading(value, 1e-9, n_average, overflow=(k == self.overflow_on_read))

    def close(self) -> None:
        pass


def expected_signal(phi_i: float, phi_r: float) -> float:
    return 1e-6 * (1.0 + math.cos(math.radians(phi_i + phi_r - 180.0)))
