"""Throughput of the detector and lamp drivers against their emulators (fast clock).

Prints readings per second through the pty (one ``READ?`` each), the cost of ``read(n)``, and lamp
``status()`` calls per second over Modbus TCP. Not a test: figures depend on the machine.
"""

from __future__ import annotations

import time

from drivers.detector import DetectorConfig, ScpiDetector
from drivers.light_source import LampConfig, ModbusLightSource
from drivers.sim.clock import SimClock
from drivers.sim.lamp_server import LampControllerEmulator
from drivers.sim.scpi_detector import DetectorEmulatorConfig, ScpiDetectorEmulator


def bench_detector(n: int = 2000) -> None:
    clock = SimClock("fast")
    with ScpiDetectorEmulator(clock, lambda: 1e-9, DetectorEmulatorConfig()) as emu:
        det = ScpiDetector(DetectorConfig.from_dict({"port": emu.slave_path}))
        det.connect()
        det.configure(nplc=0.01)
        t0 = time.perf_counter()
        for _ in range(n):
            det.read()
        dt = time.perf_counter() - t0
        print(f"detector: {n / dt:8.0f} readings/s  ({1e6 * dt / n:6.1f} µs per READ? round trip)")
        t0 = time.perf_counter()
        r = det.read(100)
        print(f"detector: read(100) {1e3 * (time.perf_counter() - t0):6.1f} ms, std {r.std:.3g} A")
        det.close()


def bench_lamp(n: int = 500) -> None:
    clock = SimClock("fast")
    with LampControllerEmulator(clock) as emu:
        host, port = emu.address
        lamp = ModbusLightSource(LampConfig.from_dict({"host": host, "port": port}))
        lamp.connect()
        t0 = time.perf_counter()
        for _ in range(n):
            lamp.status()
        dt = time.perf_counter() - t0
        print(
            f"lamp:     {n / dt:8.0f} status()/s   ({1e3 * dt / n:6.2f} ms, 3 Modbus requests each)"
        )
        lamp.close()


if __name__ == "__main__":
    bench_detector()
    bench_lamp()
