"""Fixtures for the goniometer tests: an emulated Dynamixel bus on a pty and the real driver."""

from __future__ import annotations

import threading

import pytest

from drivers.goniometer import AxisConfig, DynamixelGoniometer, GoniometerConfig
from drivers.sim.clock import SimClock
from drivers.sim.dynamixel_bus import DynamixelBusEmulator

#: name -> servo ID of the standard test bus
DXL_IDS = {"light": 1, "detector": 2, "tilt": 3}


def dxl_axes(**overrides: dict) -> tuple[AxisConfig, ...]:
    """The standard axes: light and detector arms around 90° (detector reversed), a geared tilt."""
    base = {
        "light": dict(zero_offset_deg=90.0, min_deg=5.0, max_deg=175.0,
                      velocity_deg_s=120.0, accel_deg_s2=600.0),
        "detector": dict(direction=-1, zero_offset_deg=90.0, min_deg=5.0, max_deg=175.0,
                         velocity_deg_s=90.0, accel_deg_s2=400.0),
        "tilt": dict(gear_ratio=3.0, zero_offset_deg=0.0, min_deg=-60.0, max_deg=60.0,
                     velocity_deg_s=30.0, accel_deg_s2=200.0),
    }  # fmt: skip
    axes = []
    for name, kw in base.items():
        kw = {**kw, **overrides.get(name, {})}
        axes.append(AxisConfig(name=name, servo_id=DXL_IDS[name], **kw))
    return tuple(axes)


def dxl_config(port: str, axes: tuple[AxisConfig, ...] | None = None, **kw) -> GoniometerConfig:
    kw.setdefault("retry_wait_s", 0.03)
    return GoniometerConfig(port=port, axes=axes or dxl_axes(), **kw)


def counts_for(axis: AxisConfig, deg: float) -> int:
    """Servo counts of an axis angle, written out from the documented convention (not the
    driver's code): c = 2048 + direction * gear * (deg - zero) * 4096 / 360."""
    return 2048 + round(
        axis.direction * axis.gear_ratio * (deg - axis.zero_offset_deg) * 4096 / 360
    )


#: start: light at 60°, detector at 120°, tilt at 0°
DXL_START = {"light": 60.0, "detector": 120.0, "tilt": 0.0}


def dxl_start_counts(axes: tuple[AxisConfig, ...]) -> dict[int, int]:
    return {a.servo_id: counts_for(a, DXL_START[a.name]) for a in axes}


@pytest.fixture(autouse=True)
def dxl_no_leaked_emulator_threads():
    """Every emulator a test starts is stopped and its thread joined by the end of the test."""
    yield
    alive = [t for t in threading.enumerate() if t.name == "dxl-bus-emulator"]
    assert not alive, f"{len(alive)} Dynamixel emulator thread(s) left running"


@pytest.fixture
def dxl_emulator_fast():
    clock = SimClock("fast")
    emu = DynamixelBusEmulator(DXL_IDS, clock, initial_positions=dxl_start_counts(dxl_axes()))
    emu.start()
    yield emu
    emu.stop()


@pytest.fixture
def dxl_emulator_real():
    clock = SimClock("real")
    emu = DynamixelBusEmulator(DXL_IDS, clock, initial_positions=dxl_start_counts(dxl_axes()))
    emu.start()
    yield emu
    emu.stop()


@pytest.fixture
def gonio_fast(dxl_emulator_fast):
    g = DynamixelGoniometer(dxl_config(dxl_emulator_fast.port))
    g.connect()
    yield g
    g.close()


@pytest.fixture
def gonio_real(dxl_emulator_real):
    g = DynamixelGoniometer(dxl_config(dxl_emulator_real.port))
    g.connect()
    yield g
    g.close()
