"""The Modbus lamp driver against the emulated controller: a real pymodbus client and server."""

from __future__ import annotations

import time

import pytest
from pymodbus.client import ModbusTcpClient

from drivers.base import LightSource
from drivers.errors import DeviceError, DeviceTimeout
from drivers.light_source import LampConfig, ModbusLightSource
from drivers.sim.clock import SimClock
from drivers.sim.lamp_server import DEFAULT_MAP, LampControllerEmulator, LampPhysics
from estimation.errors import InputError

FAST = {
    "timeout_s": 0.5,
    "reconnect_attempts": 4,
    "backoff_initial_s": 0.05,
    "backoff_max_s": 0.2,
    "poll_interval_s": 0.002,
    "stability_window_s": 0.02,
    "stability_tolerance": 0.002,
}


@pytest.fixture
def clock() -> SimClock:
    return SimClock("fast")


@pytest.fixture
def emulator(clock):
    physics = LampPhysics(
        warmup_tau_s=5.0,
        ready_tolerance=0.05,
        drift_amplitude=0.0,
        noise_std=0.0002,
        poll_advance_s=0.5,
        seed=1,
    )
    with LampControllerEmulator(clock, physics=physics) as emu:
        yield emu


def _config(emu: LampControllerEmulator, **over) -> LampConfig:
    host, port = emu.address
    return LampConfig.from_dict({"host": host, "port": port, **FAST, **over})


@pytest.fixture
def lamp(emulator):
    src = ModbusLightSource(_config(emulator))
    src.connect()
    yield src
    src.close()


@pytest.fixture
def probe(emulator):
    """A plain pymodbus client, independent of the driver."""
    host, port = emulator.address
    client = ModbusTcpClient(host, port=port, timeout=1.0, retries=0)
    assert client.connect()
    yield client
    client.close()


def _coil(probe) -> bool:
    return bool(probe.read_coils(DEFAULT_MAP.on_coil, count=1, device_id=1).bits[0])


# ------------------------------------------------------------------------------------ config
def test_config_rejects_unknown_key_and_bad_values():
    with pytest.raises(InputError, match=r"\[light_source\]: unknown key 'prot'"):
        LampConfig.from_dict({"prot": 502})
    with pytest.raises(InputError, match="transport must be 'tcp' or 'rtu'"):
        LampConfig.from_dict({"transport": "udp"})
    with pytest.raises(InputError, match="serial_port must be set"):
        LampConfig.from_dict({"transport": "rtu"})
    with pytest.raises(InputError, match="port must be an integer"):
        LampConfig.from_dict({"port": "502"})
    with pytest.raises(InputError, match=r"\[lamp\]: ready_bit must be a bit number"):
        LampConfig.from_dict({"ready_bit": 16}, where="[lamp]")
    cfg = LampConfig.from_dict({"transport": "rtu", "serial_port": "/dev/ttyUSB0", "timeout_s": 2})
    assert cfg.timeout_s == 2.0 and cfg.endpoint == "rtu /dev/ttyUSB0@19200 id 1"
    assert LampConfig.from_dict({"fault_reset_coil": -1}).fault_reset_coil is None


def test_driver_defaults_match_emulator_map():
    cfg = LampConfig()
    m = DEFAULT_MAP
    assert (cfg.on_coil, cfg.setpoint_register, cfg.output_register, cfg.status_register) == (
        m.on_coil,
        m.setpoint_register,
        m.output_register,
        m.status_register,
    )
    assert (cfg.ready_bit, cfg.interlock_bit, cfg.fault_bit) == (
        m.ready_bit,
        m.interlock_bit,
        m.fault_bit,
    )
    assert cfg.setpoint_scale == m.setpoint_scale and cfg.output_scale == m.output_scale


# ------------------------------------------------------------------------------------ on/off
def test_on_off_via_coil_and_setpoint(lamp, emulator, probe):
    assert isinstance(lamp, LightSource)
    assert not _coil(probe)
    lamp.on(0.75)
    assert _coil(probe)
    assert probe.read_holding_registers(0, count=1, device_id=1).registers[0] == 7500
    assert emulator.setpoint == pytest.approx(0.75)
    st = lamp.status()
    assert st.on and not st.interlock_open and not st.fault
    lamp.off()
    assert not _coil(probe)
    assert emulator.output() == 0.0
    with pytest.raises(ValueError, match="intensity"):
        lamp.on(1.5)


def test_warm_up_then_ready_and_stable(lamp, emulator, clock):
    lamp.on(0.8)
    st0 = lamp.status()
    assert not st0.ready and st0.output < 0.4
    st = lamp.wait_ready(timeout_s=10.0)
    assert st.ready and st.on
    # The ready bit comes at 95 % of the set point; stability (0.2 % over the window) only later.
    factor = emulator.output() / 0.8
    assert factor > 0.99
    assert clock.now() > 5.0 * 3.0  # more than the 3 tau the ready bit alone would need
    assert st.output == pytest.approx(0.8, rel=0.01)


def test_wait_ready_when_a_poll_takes_longer_than_the_window(emulator, clock):
    """A window shorter than one poll (a loaded machine, a slow link; here 0 s) still needs
    stability_min_samples stable polls, and is met: it used to shrink to one sample, never ready."""
    src = ModbusLightSource(_config(emulator, stability_window_s=0.0))
    src.connect()
    try:
        src.on(0.8)
        st = src.wait_ready(timeout_s=10.0)
        assert st.ready and st.on
        # three polls (1 s of lamp clock apart) within 0.2 %: well past the ready bit's 3 tau
        assert emulator.output() / 0.8 > 0.99
        assert clock.now() > 5.0 * 3.0
    finally:
        src.close()


def test_wait_ready_times_out(clock):
    slow = LampPhysics(warmup_tau_s=1e9, drift_amplitude=0.0, noise_std=0.0)
    with LampControllerEmulator(clock, physics=slow) as emu:
        src = ModbusLightSource(_config(emu))
        src.connect()
        try:
            src.on(1.0)
            t0 = time.monotonic()
            with pytest.raises(DeviceTimeout, match="not ready and stable within 0.05 s"):
                src.wait_ready(timeout_s=0.05)
            assert 0.05 <= time.monotonic() - t0 < 2.0
        finally:
            src.close()


def test_wait_ready_on_a_lamp_that_is_off(lamp):
    with pytest.raises(DeviceError, match="lamp is off"):
        lamp.wait_ready(1.0)


# ------------------------------------------------------------------------------------ safety
def test_interlock_opens_error_and_lamp_off(lamp, emulator, probe):
    lamp.on(1.0)
    emulator.open_interlock()
    with pytest.raises(
        DeviceError, match="light source: safety interlock is open; lamp switched off"
    ):
        lamp.wait_ready(5.0)
    assert not _coil(probe)
    with pytest.raises(DeviceError, match="interlock is open"):
        lamp.on(1.0)
    assert not _coil(probe)
    st = lamp.status()
    assert st.interlock_open and not st.on and st.output == 0.0
    emulator.close_interlock()
    lamp.on(1.0)
    assert _coil(probe)


def test_fault_bit_is_an_error_and_reset_clears_it(lamp, emulator, probe):
    lamp.on(1.0)
    emulator.inject_fault()
    with pytest.raises(DeviceError, match="controller reports a fault; lamp switched off"):
        lamp.check()
    assert not _coil(probe)
    assert lamp.status().fault
    lamp.reset_fault()
    assert not lamp.status().fault
    lamp.on(0.5)
    assert _coil(probe)


def test_exception_response_names_the_register(emulator):
    src = ModbusLightSource(_config(emulator, output_register=40))
    src.connect()
    try:
        with pytest.raises(DeviceError, match=r"output input register 40: Modbus exception 2"):
            src.status()
    finally:
        src.close()


def test_switch_on_refused_by_the_device_names_the_coil(emulator, probe):
    # Bypass the driver's own interlock check: write the coil while the interlock is open.
    emulator.open_interlock()
    rr = probe.write_coil(0, True, device_id=1)
    assert rr.isError() and rr.exception_code == 4


# ------------------------------------------------------------------------------------ network
def test_reconnects_with_backoff_after_a_disconnect(lamp, emulator, probe):
    lamp.on(0.6)
    emulator.disconnect_for(0.3)
    assert not emulator.serving
    t0 = time.monotonic()
    st = lamp.status()  # retried with back-off 0.05, 0.1, 0.2 … until the server is back
    elapsed = time.monotonic() - t0
    assert st.on and elapsed >= 0.25
    assert emulator.serving
    assert emulator.setpoint == pytest.approx(0.6)


def test_server_gone_for_good_raises_after_bounded_retries(emulator):
    src = ModbusLightSource(_config(emulator, reconnect_attempts=3, backoff_initial_s=0.02))
    src.connect()
    emulator.stop()
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match=r"no connection to tcp 127\.0\.0\.1:\d+ id 1 after 3"):
        src.status()
    assert time.monotonic() - t0 < 3.0
    src.close()  # the off() inside fails, is logged, and close still releases the client


def test_connect_to_nothing_fails_cleanly():
    cfg = LampConfig.from_dict({"port": 1, **FAST, "reconnect_attempts": 2})
    src = ModbusLightSource(cfg)
    with pytest.raises(DeviceTimeout, match="after 2 attempts"):
        src.connect()


def test_close_switches_the_lamp_off(emulator, probe):
    src = ModbusLightSource(_config(emulator))
    src.connect()
    src.on(1.0)
    assert _coil(probe)
    src.close()
    assert not _coil(probe)
    assert not emulator.is_on
    src.close()  # idempotent


def test_rtu_transport_over_a_socket_bridge(clock):
    """transport = "rtu": pymodbus's serial client with RTU framing (via a socket:// URL)."""
    with LampControllerEmulator(clock, framer="rtu") as emu:
        host, port = emu.address
        cfg = LampConfig.from_dict(
            {"transport": "rtu", "serial_port": f"socket://{host}:{port}", **FAST}
        )
        src = ModbusLightSource(cfg)
        src.connect()
        try:
            src.on(0.4)
            assert emu.is_on and emu.setpoint == pytest.approx(0.4)
            assert src.status().on
        finally:
            src.close()
        assert not emu.is_on


def test_real_clock_warm_up_takes_wall_time():
    clock = SimClock("real")
    physics = LampPhysics(warmup_tau_s=0.05, ready_tolerance=0.05, drift_amplitude=0.0,
                          noise_std=0.0)  # fmt: skip
    with LampControllerEmulator(clock, physics=physics) as emu:
        src = ModbusLightSource(_config(emu, poll_interval_s=0.01, stability_window_s=0.05))
        src.connect()
        try:
            t0 = time.monotonic()
            src.on(1.0)
            st = src.wait_ready(5.0)
            assert st.ready and time.monotonic() - t0 >= 0.05 * 3.0  # ready at 95 %: 3 tau
            assert emu.output() > 0.99
        finally:
            src.close()
