"""The simulation clock shared by the emulated devices.

``real``: emulated motion and integration take wall time, as on hardware.
``fast``: the clock is virtual; time advances only when a device says something takes time
(a move, an integration), so tests run at CPU speed while the physics stays the same.
"""

from __future__ import annotations

import threading
import time
from typing import Literal

Speed = Literal["real", "fast"]


class SimClock:
    """Monotonic simulated time in seconds."""

    def __init__(self, speed: Speed = "fast") -> None:
        if speed not in ("real", "fast"):
            raise ValueError(f"speed must be 'real' or 'fast', not {speed!r}")
        self.speed: Speed = speed
        self._t0 = time.monotonic()
        self._virtual = 0.0
        self._lock = threading.Lock()

    def now(self) -> float:
        """Seconds since the clock started (wall time in ``real``, virtual in ``fast``)."""
        if self.speed == "real":
            return time.monotonic() - self._t0
        with self._lock:
            return self._virtual

    def advance(self, seconds: float) -> None:
        """Let ``seconds`` pass: sleep in ``real``, jump the virtual clock in ``fast``."""
        if seconds <= 0:
            return
        if self.speed == "real":
            time.sleep(seconds)
        else:
            with self._lock:
                self._virtual += seconds
