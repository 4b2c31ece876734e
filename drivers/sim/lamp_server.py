"""An emulated lamp controller: a real pymodbus TCP server on 127.0.0.1.

Register map and behaviour: docs/drivers-lamp-detector.md.

The server runs in a background thread with its own asyncio loop and serves one Modbus device
built with the pymodbus 3.16 simulator classes (``SimDevice`` with four separate blocks: coils,
discrete inputs, holding registers, input registers, each addressed from 0 like a real device).
A ``SimDevice`` action hook runs on every request: it writes the lamp's present state (computed
from the :class:`~drivers.sim.clock.SimClock`) into the block being read, and records the values
a client writes, so the Python state here is the single source of truth.

Physics (times in clock seconds, output as a fraction of full scale):
- after switch-on the output rises as ``setpoint · (1 − exp(−t/warmup_tau_s))``; the *ready* bit
  is set once the warm-up factor is within ``ready_tolerance`` of 1;
- a slow drift ``1 + drift_amplitude · sin(2π t / drift_period_s)`` multiplies the true output;
- the measured-output register adds Gaussian noise ``noise_std`` (seeded), quantised to
  ``output_scale``; :meth:`LampControllerEmulator.output` gives the noise-free true output that
  the virtual detector sees;
- interlock open or a fault: the lamp is forced off (output 0), the status bit is set, and a
  write of 1 to the on coil answers Modbus exception 4 (device failure).

Fast clock: nothing advances time by itself, so a driver polling for warm-up would wait forever.
Each read of an input register or discrete input while the lamp is still settling (on, and the
warm-up factor short of 1 by more than ``settle_epsilon``, default 1e-4, i.e. for about
9 warm-up time constants) advances the virtual clock by ``poll_advance_s`` (the poll period of a
real driver). Once settled, reads are free, so a scan that reads the lamp at every point does not
pay for it. In ``real`` mode no request advances the clock: the warm-up takes wall time.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass

import numpy as np
from pymodbus.constants import ExcCodes
from pymodbus.framer import FramerType
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice
from pymodbus.simulator.simutils import SimUtils

from drivers.sim.clock import SimClock

log = logging.getLogger(__name__)

# Modbus function codes by table.
_FC_COILS = (1, 5, 15)
_FC_DISCRETE = (2,)
_FC_HOLDING = (3, 6, 16, 22, 23)
_FC_INPUT = (4,)

_TABLE_SIZE = 16  # registers (and bits) defined in each table, addresses 0..15


@dataclass(frozen=True)
class LampRegisterMap:
    """Where the controller keeps what (wire addresses, from 0).

    Coils: ``on_coil`` (read/write, 1 = lamp on), ``fault_reset_coil`` (write 1 to clear a latched
    fault once its cause is gone; reads 0). Holding register ``setpoint_register``: intensity set
    point in counts of ``setpoint_scale`` (10000 counts = full scale). Input registers
    ``output_register`` (measured output, counts of ``output_scale``) and ``status_register``
    (bit field: ``on_bit``, ``ready_bit``, ``interlock_bit`` (1 = open), ``fault_bit``). The same
    status bits are mirrored as discrete inputs at the bit numbers (discrete input n = bit n).
    """

    on_coil: int = 0
    fault_reset_coil: int = 1
    setpoint_register: int = 0
    setpoint_scale: float = 1e-4
    output_register: int = 0
    status_register: int = 1
    output_scale: float = 1e-4
    on_bit: int = 0
    ready_bit: int = 1
    interlock_bit: int = 2
    fault_bit: int = 3


DEFAULT_MAP = LampRegisterMap()


@dataclass(frozen=True)
class LampPhysics:
    """Behaviour of the emulated lamp (times: clock seconds; levels: fractions of full scale)."""

    warmup_tau_s: float = 20.0
    ready_tolerance: float = 0.01
    drift_amplitude: float = 0.002
    drift_period_s: float = 900.0
    noise_std: float = 0.0005
    poll_advance_s: float = 0.5
    settle_epsilon: float = 1e-4
    seed: int = 0


class LampControllerEmulator:
    """A Modbus TCP lamp controller on 127.0.0.1 (see the module docstring).

    ``framer="rtu"`` serves RTU frames over the TCP socket instead (an RS-485 line behind a
    serial-to-Ethernet bridge): a pymodbus ``ModbusSerialClient("socket://host:port")`` talks to it,
    which is how the driver's ``transport = "rtu"`` is tested without hardware.

    >>> with LampControllerEmulator(SimClock("fast")) as lamp:   # doctest: +SKIP
    ...     host, port = lamp.address
    """

    def __init__(
        self,
        clock: SimClock,
        register_map: LampRegisterMap = DEFAULT_MAP,
        device_id: int = 1,
        physics: LampPhysics | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        framer: str = "socket",
    ) -> None:
        if framer not in ("socket", "rtu"):
            raise ValueError(f"framer must be 'socket' (Modbus TCP) or 'rtu', not {framer!r}")
        self.framer = framer
        self.clock = clock
        self.map = register_map
        self.device_id = device_id
        self.physics = physics or LampPhysics()
        self._host = host
        self._port = port
        self._rng = np.random.default_rng(self.physics.seed)
        self._lock = threading.RLock()
        # Lamp state (guarded by _lock).
        self._on = False
        self._t_on = 0.0
        self._setpoint_counts = 0
        self._interlock_open = False
        self._fault = False
        # Server thread.
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._server: ModbusTcpServer | None = None
        self._restart_handle: asyncio.TimerHandle | None = None
        self._up = False

    # ----------------------------------------------------------------------------- lifecycle
    def start(self) -> tuple[str, int]:
        """Start the server thread; return ``(host, port)`` it listens on."""
        if self._thread is not None:
            raise RuntimeError("lamp emulator already started")
        self._loop = asyncio.new_event_loop()
        ready = threading.Event()
        self._thread = threading.Thread(
            target=self._run_loop, args=(ready,), name="lamp-emulator", daemon=True
        )
        self._thread.start()
        ready.wait(5.0)
        try:
            self._call(self._serve(), timeout=5.0)
        except BaseException:
            self.stop()
            raise
        return self.address

    def stop(self) -> None:
        """Stop the server, close all connections and join the thread."""
        if self._loop is None:
            return
        if self._thread is not None and self._thread.is_alive():
            try:
                self._call(self._shutdown(), timeout=5.0)
            except Exception:  # noqa: BLE001 - best effort on the way out
                log.exception("lamp emulator: shutdown failed")
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(5.0)
        self._loop.close()
        self._loop = None
        self._thread = None

    def __enter__(self) -> LampControllerEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def address(self) -> tuple[str, int]:
        """``(host, port)`` the server listens on (the port is fixed at the first start)."""
        return self._host, self._port

    # ----------------------------------------------------------------------------- physics
    def _warm_factor(self, t: float) -> float:
        if not self._on:
            return 0.0
        dt = max(0.0, t - self._t_on)
        return 1.0 - math.exp(-dt / self.physics.warmup_tau_s)

    def _ready(self, t: float) -> bool:
        return self._on and self._warm_factor(t) >= 1.0 - self.physics.ready_tolerance

    def _settling(self, t: float) -> bool:
        """On and the warm-up factor still short of 1 by more than ``settle_epsilon``."""
        return self._on and self._warm_factor(t) < 1.0 - self.physics.settle_epsilon

    def _true_output(self, t: float) -> float:
        if not self._on:
            return 0.0
        p = self.physics
        drift = 1.0 + p.drift_amplitude * math.sin(2.0 * math.pi * t / p.drift_period_s)
        return self._setpoint_counts * self.map.setpoint_scale * self._warm_factor(t) * drift

    def output(self) -> float:
        """True optical output now (fraction of full scale, noise-free): what the sample sees."""
        with self._lock:
            return self._true_output(self.clock.now())

    def _status_word(self, t: float) -> int:
        m = self.map
        word = 0
        if self._on:
            word |= 1 << m.on_bit
        if self._ready(t):
            word |= 1 << m.ready_bit
        if self._interlock_open:
            word |= 1 << m.interlock_bit
        if self._fault:
            word |= 1 << m.fault_bit
        return word

    def _force_off(self) -> None:
        self._on = False

    # ----------------------------------------------------------------------------- test hooks
    @property
    def is_on(self) -> bool:
        with self._lock:
            return self._on

    @property
    def setpoint(self) -> float:
        """Present intensity set point (fraction of full scale)."""
        with self._lock:
            return self._setpoint_counts * self.map.setpoint_scale

    def open_interlock(self) -> None:
        """Open the safety interlock: the lamp goes off at once and cannot be switched on."""
        with self._lock:
            self._interlock_open = True
            self._force_off()

    def close_interlock(self) -> None:
        """Close the interlock again (the lamp stays off until switched on)."""
        with self._lock:
            self._interlock_open = False

    def inject_fault(self) -> None:
        """Latch a lamp fault (e.g. a blown bulb): lamp off, fault bit set until reset."""
        with self._lock:
            self._fault = True
            self._force_off()

    def disconnect_for(self, seconds: float) -> None:
        """Drop every connection and stop listening for ``seconds`` of wall time, then come back
        on the same port (the lamp state is kept, as a controller behind a flaky network)."""
        if self._loop is None:
            raise RuntimeError("lamp emulator not started")
        self._call(self._shutdown(), timeout=5.0)

        def restart() -> None:
            self._restart_handle = None
            asyncio.ensure_future(self._serve(), loop=self._loop)

        def schedule() -> None:
            self._restart_handle = self._loop.call_later(max(0.0, seconds), restart)

        self._loop.call_soon_threadsafe(schedule)

    @property
    def serving(self) -> bool:
        """True while the server accepts connections."""
        return self._up

    # ----------------------------------------------------------------------------- modbus side
    async def _action(
        self,
        func_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        """Runs inside the server on every request: sync the block with the lamp state."""
        m = self.map
        with self._lock:
            t = self.clock.now()
            if func_code in _FC_COILS:
                if set_values is not None:
                    for k, v in enumerate(set_values):
                        exc = self._write_coil(address + k, bool(v), t)
                        if exc is not None:
                            return exc
                    # Keep the reset coil reading 0 after the write lands.
                    set_values[:] = [
                        bool(v) and (address + k) != m.fault_reset_coil
                        for k, v in enumerate(set_values)
                    ]
                bits = [False] * (16 * len(registers))
                bits[m.on_coil - 16 * start_address] = self._on
                _pack_bits(registers, bits)
            elif func_code in _FC_HOLDING:
                if set_values is not None:
                    for k, v in enumerate(set_values):
                        if address + k == m.setpoint_register:
                            if not 0 <= int(v) <= round(1.0 / m.setpoint_scale):
                                return ExcCodes.ILLEGAL_VALUE
                            self._setpoint_counts = int(v)
                _put(registers, start_address, m.setpoint_register, self._setpoint_counts)
            elif func_code in _FC_INPUT or func_code in _FC_DISCRETE:
                if self.clock.speed == "fast" and self._settling(t):
                    self.clock.advance(self.physics.poll_advance_s)
                    t = self.clock.now()
                word = self._status_word(t)
                if func_code in _FC_INPUT:
                    measured = self._true_output(t)
                    if self._on and self.physics.noise_std > 0:
                        measured += self._rng.normal(0.0, self.physics.noise_std)
                    counts = min(0xFFFF, max(0, round(measured / m.output_scale)))
                    _put(registers, start_address, m.output_register, counts)
                    _put(registers, start_address, m.status_register, word)
                else:
                    bits = [bool(word >> b & 1) for b in range(16)]
                    bits += [False] * (16 * len(registers) - 16)
                    _pack_bits(registers, bits)
        return None

    def _write_coil(self, addr: int, value: bool, t: float) -> ExcCodes | None:
        m = self.map
        if addr == m.on_coil:
            if value and (self._interlock_open or self._fault):
                return ExcCodes.DEVICE_FAILURE
            if value and not self._on:
                self._t_on = t
            self._on = value
        elif addr == m.fault_reset_coil and value:
            self._fault = False
        return None

    def _device(self) -> SimDevice:
        blocks = (
            [SimData(0, count=_TABLE_SIZE, values=False, datatype=DataType.BITS)],
            [SimData(0, count=_TABLE_SIZE, values=False, datatype=DataType.BITS)],
            [SimData(0, count=_TABLE_SIZE, values=0, datatype=DataType.REGISTERS)],
            [SimData(0, count=_TABLE_SIZE, values=0, datatype=DataType.REGISTERS)],
        )
        return SimDevice(id=self.device_id, simdata=blocks, action=self._action)

    async def _serve(self) -> None:
        framer = FramerType.RTU if self.framer == "rtu" else FramerType.SOCKET
        server = ModbusTcpServer(self._device(), address=(self._host, self._port), framer=framer)
        await server.serve_forever(background=True)
        if self._port == 0:
            self._port = server.transport.sockets[0].getsockname()[1]
        self._server = server
        self._up = True
        log.debug("lamp emulator listening on %s:%d", self._host, self._port)

    async def _shutdown(self) -> None:
        if self._restart_handle is not None:
            self._restart_handle.cancel()
            self._restart_handle = None
        if self._server is not None:
            await self._server.shutdown()
            self._server = None
        self._up = False
        await asyncio.sleep(0)

    def _run_loop(self, ready: threading.Event) -> None:
        assert self._loop is not None
        asyncio.set_event_loop(self._loop)
        self._loop.call_soon(ready.set)
        self._loop.run_forever()
        # Let cancelled transports finish before the loop closes.
        pending = [t for t in asyncio.all_tasks(self._loop) if not t.done()]
        for task in pending:
            task.cancel()
        if pending:
            self._loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))

    def _call(self, coro, timeout: float):
        assert self._loop is not None
        fut = asyncio.run_coroutine_threadsafe(coro, self._loop)
        try:
            return fut.result(timeout)
        except FutureTimeout as exc:
            fut.cancel()
            raise RuntimeError("lamp emulator: server loop did not answer") from exc


def _put(registers: list[int], start_address: int, address: int, value: int) -> None:
    """Write ``value`` at wire ``address`` of a register block that starts at ``start_address``."""
    k = address - start_address
    if 0 <= k < len(registers):
        registers[k] = int(value)


def _pack_bits(registers: list[int], bits: list[bool]) -> None:
    """Store ``bits`` (bit 0 first) into a bit block's registers, 16 bits a register."""
    n = 16 * (len(registers) - 1)  # the last register is the simulator's end marker
    packed = SimUtils.bitsToRegisters(bits[:n])
    registers[: len(packed)] = packed
