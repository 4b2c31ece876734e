"""An emulated Keithley 6485-style picoammeter behind a pty (docs/drivers-lamp-detector.md).

The code under test opens the pty's slave path with pyserial as it would open ``/dev/ttyUSB0``; a
background thread here reads commands from the master side, one line each (terminator LF; a CR
before it is ignored; several commands may share a line, separated by ``;``) and answers queries.
Set commands never answer. Headers follow SCPI rules: case-insensitive, short or long form
(``SENS`` or ``SENSE``), optional nodes in brackets, an optional leading colon.

Supported: ``*IDN?``, ``*RST``, ``*CLS``, ``CONFigure[:CURRent[:DC]]``,
``[SENSe:]CURRent[:DC]:RANGe[:UPPer] <A>|?``, ``[SENSe:]CURRent[:DC]:RANGe:AUTO ON|OFF|1|0|?``,
``[SENSe:]CURRent[:DC]:NPLCycles <n>|?``, ``SYSTem:ZCHeck[:STATe] ON|OFF|?``, ``READ?``,
``SYSTem:ERRor[:NEXT]?``. Errors go to a queue (10 deep, then -350) read by ``SYST:ERR?``:
-113 undefined header, -109 missing parameter, -224 illegal parameter value, -222 data out of
range. After ``*RST``: zero check ON (the input is shorted: a reading is noise only, as on the
6485), auto range OFF on the 20 mA range, NPLC 1.

``READ?`` answers ``<reading>A,<timestamp>,<status>``, each ``%+.6E`` (e.g.
``+1.234567E-09A,+1.234560E+01,+0.000000E+00``): the current in amps, the time in seconds since
``*RST`` (clock time), the status word as a number (bit 0 = overflow). An overflowed reading is
``+9.900000E+37A`` with status bit 0 set.

The reading: ``I = gain · signal_fn() + dark_a`` (``signal_fn`` the noise-free photocurrent from
the virtual world, in amps), plus Gaussian noise with variance
``read_noise_a² + (range_noise_fraction · range)² + 2 q |I| B`` (shot noise, bandwidth
``B = 1 / (2 T)``, ``T = NPLC / line_frequency_hz`` the integration time), from a seeded numpy
Generator. Each ``READ?`` advances the clock by ``T`` (fast mode: virtual time, no wall time; real
mode: the reply comes ``T`` later). Ranges are the 6485 decades 2 nA … 20 mA; a reading above
1.05 × range overflows. Auto range picks the best range for the present current before the
reading (the 6485 ranges internally). With ``autorange_lag=True`` it instead chooses the range
from the previous reading, like a slow auto-ranger: a step up in signal then gives one overflowed
reading, after which the range is right (the driver retries).

Fault injection (thread-safe): :meth:`ScpiDetectorEmulator.inject_garbage`,
:meth:`~ScpiDetectorEmulator.drop_replies`, :meth:`~ScpiDetectorEmulator.delay_replies`.
"""

from __future__ import annotations

import logging
import math
import os
import re
import select
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drivers.sim.clock import SimClock

log = logging.getLogger(__name__)

Q_E = 1.602176634e-19  # elementary charge, C
RANGES_A = tuple(2.0 * 10.0**k for k in range(-9, -1))  # 2 nA … 20 mA
OVERRANGE = 1.05
OVERFLOW_VALUE = 9.9e37
STATUS_OVERFLOW = 1
NPLC_MIN, NPLC_MAX = 0.01, 60.0
ERROR_QUEUE_DEPTH = 10

ERRORS = {
    -109: "Missing parameter",
    -113: "Undefined header",
    -222: "Data out of range",
    -224: "Illegal parameter value",
    -350: "Queue overflow",
}


@dataclass(frozen=True)
class DetectorEmulatorConfig:
    """The emulated meter (currents in A, frequencies in Hz)."""

    idn: str = "KEITHLEY INSTRUMENTS INC.,MODEL 6485,1234567,C01   Sep 01 2025 12:00:00/A02  /J"
    line_frequency_hz: float = 50.0
    gain: float = 1.0
    dark_a: float = 2e-13
    read_noise_a: float = 2e-14
    range_noise_fraction: float = 1e-6
    shot_noise: bool = True
    seed: int = 0
    zero_check_after_reset: bool = True
    autorange_lag: bool = False

    def quiet(self) -> DetectorEmulatorConfig:
        """The same meter with every noise source off."""
        return DetectorEmulatorConfig(
            idn=self.idn,
            line_frequency_hz=self.line_frequency_hz,
            gain=self.gain,
            dark_a=self.dark_a,
            read_noise_a=0.0,
            range_noise_fraction=0.0,
            shot_noise=False,
            seed=self.seed,
            zero_check_after_reset=self.zero_check_after_reset,
            autorange_lag=self.autorange_lag,
        )


# ------------------------------------------------------------------------------- SCPI headers
def _pattern(spec: str) -> list[tuple[str, str, bool]]:
    """``"[SENSe:]CURRent[:DC]:NPLCycles"`` → [(short, long, optional), …] (no ``?``)."""
    nodes: list[tuple[str, str, bool]] = []
    for m in re.finditer(r"\[:?([A-Za-z*]+):?\]|:?([A-Za-z*]+)", spec):
        word, optional = (m.group(1), True) if m.group(1) else (m.group(2), False)
        short = "".join(ch for ch in word if ch.isupper() or ch == "*")
        nodes.append((short or word.upper(), word.upper(), optional))
    return nodes


def _matches(tokens: list[str], nodes: list[tuple[str, str, bool]]) -> bool:
    if not nodes:
        return not tokens
    short, long, optional = nodes[0]
    if tokens and tokens[0] in (short, long) and _matches(tokens[1:], nodes[1:]):
        return True
    return optional and _matches(tokens, nodes[1:])


# (handler name, header pattern, is a query)
_COMMANDS: list[tuple[str, str, bool]] = [
    ("idn", "*IDN", True),
    ("rst", "*RST", False),
    ("cls", "*CLS", False),
    ("conf", "CONFigure[:CURRent][:DC]", False),
    ("range_auto", "[SENSe:]CURRent[:DC]:RANGe:AUTO", False),
    ("range_auto", "[SENSe:]CURRent[:DC]:RANGe:AUTO", True),
    ("range", "[SENSe:]CURRent[:DC]:RANGe[:UPPer]", False),
    ("range", "[SENSe:]CURRent[:DC]:RANGe[:UPPer]", True),
    ("nplc", "[SENSe:]CURRent[:DC]:NPLCycles", False),
    ("nplc", "[SENSe:]CURRent[:DC]:NPLCycles", True),
    ("zch", "SYSTem:ZCHeck[:STATe]", False),
    ("zch", "SYSTem:ZCHeck[:STATe]", True),
    ("read", "READ", True),
    ("err", "SYSTem:ERRor[:NEXT]", True),
]
_PATTERNS = [(name, _pattern(spec), query) for name, spec, query in _COMMANDS]


def _lookup(header: str) -> str | None:
    """The handler for a header (``_q`` appended for a query), or None if undefined."""
    h = header.strip().upper()
    query = h.endswith("?")
    h = h.rstrip("?").lstrip(":")
    tokens = h.split(":") if h else []
    if not tokens or any(not t for t in tokens):
        return None
    for name, nodes, is_query in _PATTERNS:
        if is_query == query and _matches(tokens, nodes):
            return name + "_q" * query
    return None


def _best_range(current: float) -> float:
    a = abs(current)
    for r in RANGES_A:
        if a <= r * OVERRANGE:
            return r
    return RANGES_A[-1]


# ------------------------------------------------------------------------------- the emulator
class ScpiDetectorEmulator:
    """A picoammeter on a pty; see the module docstring for the command set and the physics."""

    def __init__(
        self,
        clock: SimClock,
        signal_fn: Callable[[], float],
        config: DetectorEmulatorConfig | None = None,
    ) -> None:
        self.clock = clock
        self.signal_fn = signal_fn
        self.config = config or DetectorEmulatorConfig()
        self._rng = np.random.default_rng(self.config.seed)
        self._lock = threading.Lock()
        self._garbage = 0
        self._drop = 0
        self._delay_n = 0
        self._delay_s = 0.0
        self._master: int | None = None
        self._slave: int | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.slave_path = ""
        self.requests: list[str] = []  # every command line received (for tests and debugging)
        self._reset()

    # ----------------------------------------------------------------------------- state
    def _reset(self) -> None:
        self._nplc = 1.0
        self._auto = False
        self._range = RANGES_A[-1]
        self._zero_check = self.config.zero_check_after_reset
        self._t_reset = self.clock.now()
        self._errors: deque[int] = deque()

    @property
    def nplc(self) -> float:
        return self._nplc

    @property
    def range_a(self) -> float:
        return self._range

    @property
    def auto_range(self) -> bool:
        return self._auto

    @property
    def zero_check(self) -> bool:
        return self._zero_check

    def integration_time_s(self) -> float:
        """Integration time of one reading, T = NPLC / line frequency (s)."""
        return self._nplc / self.config.line_frequency_hz

    def noise_std(self, current: float) -> float:
        """Standard deviation (A) of one reading of a true current ``current`` (A) on the present
        range and NPLC (read, range and shot noise added in quadrature)."""
        c = self.config
        var = c.read_noise_a**2 + (c.range_noise_fraction * self._range) ** 2
        if c.shot_noise:
            bandwidth = 1.0 / (2.0 * self.integration_time_s())
            var += 2.0 * Q_E * abs(current) * bandwidth
        return math.sqrt(var)

    # ----------------------------------------------------------------------------- faults
    def inject_garbage(self, n: int = 1) -> None:
        """Answer the next ``n`` queries with a corrupted line."""
        with self._lock:
            self._garbage += n

    def drop_replies(self, n: int = 1) -> None:
        """Swallow the next ``n`` queries without answering (the reading is still taken)."""
        with self._lock:
            self._drop += n

    def delay_replies(self, n: int, seconds: float) -> None:
        """Answer the next ``n`` queries ``seconds`` of wall time late."""
        with self._lock:
            self._delay_n += n
            self._delay_s = seconds

    def clear_faults(self) -> None:
        """Cancel any pending injected faults."""
        with self._lock:
            self._garbage = self._drop = self._delay_n = 0

    # ----------------------------------------------------------------------------- lifecycle
    def start(self) -> str:
        """Open the pty and start answering; return the slave path to open with pyserial."""
        if self._thread is not None:
            raise RuntimeError("detector emulator already started")
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.slave_path = os.ttyname(self._slave)
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="scpi-detector", daemon=True)
        self._thread.start()
        return self.slave_path

    def stop(self) -> None:
        """Stop the thread and close the pty."""
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(5.0)
        self._thread = None
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None

    def __enter__(self) -> ScpiDetectorEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ----------------------------------------------------------------------------- I/O loop
    def _serve(self) -> None:
        assert self._master is not None
        buf = b""
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], 0.02)
            if not ready:
                continue
            try:
                chunk = os.read(self._master, 4096)
            except OSError:  # the slave side went away: keep waiting until stopped
                time.sleep(0.01)
                continue
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                self._handle_line(line.rstrip(b"\r").decode("ascii", errors="replace"))

    def _send(self, text: str) -> None:
        with self._lock:
            if self._drop > 0:
                self._drop -= 1
                log.debug("detector emulator: dropping reply %r", text)
                return
            garbage = self._garbage > 0
            if garbage:
                self._garbage -= 1
            delay = 0.0
            if self._delay_n > 0:
                self._delay_n -= 1
                delay = self._delay_s
        if garbage:
            text = "#\x15" + text[::-1][: max(3, len(text) // 2)] + "?E"
        if delay > 0:
            time.sleep(delay)
        data = (text + "\n").encode("ascii", errors="replace")
        if self._master is not None:
            os.write(self._master, data)

    def _handle_line(self, line: str) -> None:
        self.requests.append(line)
        for command in line.split(";"):
            if command.strip():
                self._handle(command.strip())

    def _error(self, code: int) -> None:
        if len(self._errors) >= ERROR_QUEUE_DEPTH:
            self._errors[-1] = -350
            return
        self._errors.append(code)

    def _handle(self, command: str) -> None:
        header, _, arg = command.partition(" ")
        arg = arg.strip()
        name = _lookup(header)
        if name is None:
            self._error(-113)
            return
        if name.endswith("_q") and arg:
            self._error(-113)
            return
        getattr(self, "_cmd_" + name)(arg)

    # ----------------------------------------------------------------------------- commands
    def _cmd_idn_q(self, _arg: str) -> None:
        self._send(self.config.idn)

    def _cmd_rst(self, _arg: str) -> None:
        self._reset()

    def _cmd_cls(self, _arg: str) -> None:
        self._errors.clear()

    def _cmd_conf(self, _arg: str) -> None:
        pass  # current is the only function of this meter

    def _cmd_err_q(self, _arg: str) -> None:
        code = self._errors.popleft() if self._errors else 0
        self._send(f'{code},"{ERRORS.get(code, "No error")}"')

    def _bool_arg(self, arg: str) -> bool | None:
        a = arg.upper()
        if not a:
            self._error(-109)
            return None
        if a in ("ON", "1"):
            return True
        if a in ("OFF", "0"):
            return False
        self._error(-224)
        return None

    def _number_arg(self, arg: str) -> float | None:
        if not arg:
            self._error(-109)
            return None
        try:
            value = float(arg)
        except ValueError:
            self._error(-224)
            return None
        if not math.isfinite(value):
            self._error(-224)
            return None
        return value

    def _cmd_range_auto(self, arg: str) -> None:
        v = self._bool_arg(arg)
        if v is not None:
            self._auto = v

    def _cmd_range_auto_q(self, _arg: str) -> None:
        self._send("1" if self._auto else "0")

    def _cmd_range(self, arg: str) -> None:
        v = self._number_arg(arg)
        if v is None:
            return
        if not 0 <= abs(v) <= RANGES_A[-1] * OVERRANGE:
            self._error(-222)
            return
        self._range = _best_range(v)
        self._auto = False

    def _cmd_range_q(self, _arg: str) -> None:
        self._send(f"{self._range:+.6E}")

    def _cmd_nplc(self, arg: str) -> None:
        v = self._number_arg(arg)
        if v is None:
            return
        if not NPLC_MIN <= v <= NPLC_MAX:
            self._error(-222)
            return
        self._nplc = v

    def _cmd_nplc_q(self, _arg: str) -> None:
        self._send(f"{self._nplc:+.6E}")

    def _cmd_zch(self, arg: str) -> None:
        v = self._bool_arg(arg)
        if v is not None:
            self._zero_check = v

    def _cmd_zch_q(self, _arg: str) -> None:
        self._send("1" if self._zero_check else "0")

    def _cmd_read_q(self, _arg: str) -> None:
        self.clock.advance(self.integration_time_s())
        c = self.config
        true = 0.0 if self._zero_check else c.gain * float(self.signal_fn()) + c.dark_a
        if self._auto and not c.autorange_lag:
            self._range = _best_range(true)
        value = true + float(self._rng.normal()) * self.noise_std(true)
        status = 0
        if abs(value) > self._range * OVERRANGE:
            value, status = OVERFLOW_VALUE, STATUS_OVERFLOW
            if self._auto:  # up-range for the next reading
                self._range = _best_range(true)
        elif self._auto:
            self._range = _best_range(value)
        stamp = self.clock.now() - self._t_reset
        self._send(f"{value:+.6E}A,{stamp:+.6E},{float(status):+.6E}")
