"""The goniometer driver against the emulated bus (real dynamixel_sdk over a pty)."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest

from drivers.base import Goniometer
from drivers.errors import DeviceError, DeviceTimeout, LimitError
from drivers.goniometer import AxisConfig, DynamixelGoniometer, GoniometerConfig, MoveAborted
from drivers.goniometer_path import AxisMove, difference_range
from drivers.motion import position_at
from drivers.sim.clock import SimClock
from drivers.sim.dynamixel_bus import DynamixelBusEmulator
from drivers.sim.dynamixel_inprocess import InProcessPortHandler
from drivers.sim.dynamixel_servo import HW_OVERLOAD
from estimation.errors import InputError

from .conftest import DXL_IDS, DXL_START, counts_for, dxl_axes, dxl_config, dxl_start_counts

DEG = 360 / 4096


def quiet(emu: DynamixelBusEmulator) -> tuple[int, int]:
    time.sleep(0.02)  # anything sent would have reached the emulator by now
    return emu.instruction_count, emu.rx_byte_count


# ------------------------------------------------------------------ config
def test_config_from_dict_accepts_tables_and_validates_keys():
    d = {
        "port": "/dev/ttyUSB0",
        "min_separation_deg": 8,
        "axes": {
            "light": {"servo_id": 1, "min_deg": 5, "max_deg": 175, "zero_offset_deg": 90,
                      "velocity_deg_s": 60, "accel_deg_s2": 300},
            "detector": {"servo_id": 2, "direction": -1, "min_deg": 5, "max_deg": 175,
                         "velocity_deg_s": 60, "accel_deg_s2": 300},
            "tilt": {"servo_id": 3, "gear_ratio": 4.5, "min_deg": -80, "max_deg": 80,
                     "velocity_deg_s": 20, "accel_deg_s2": 50},
        },
    }  # fmt: skip
    cfg = GoniometerConfig.from_dict(d)
    assert cfg.min_separation_deg == 8.0 and cfg.baudrate == 1_000_000
    assert cfg.axis("tilt").gear_ratio == 4.5 and cfg.axis("detector").direction == -1
    assert cfg.axis("tilt").operating_mode == 4  # 160° × 4.5 needs more than one turn
    assert cfg.axis("light").operating_mode == 3
    as_list = {**d, "axes": [{"name": k, **v} for k, v in d["axes"].items()]}
    assert GoniometerConfig.from_dict(as_list) == cfg

    def bad(path, value, *fragments):
        import copy

        dd = copy.deepcopy(d)
        node = dd
        for k in path[:-1]:
            node = node[k]
        if value is KeyError:
            del node[path[-1]]
        else:
            node[path[-1]] = value
        with pytest.raises(InputError) as exc:
            GoniometerConfig.from_dict(dd)
        for f in fragments:
            assert f in str(exc.value)

    bad(("axes", "light", "servo_id"), 300, "[goniometer.axes.light]", "servo_id", "0–252")
    bad(("axes", "light", "min_deg"), 180, "[goniometer.axes.light]", "max_deg")
    bad(("axes", "tilt", "velocity_deg_s"), "fast", "velocity_deg_s", "number")
    bad(("axes", "tilt", "speed"), 1, "speed", "unknown key")
    bad(("axes", "detector", "direction"), 2, "direction", "1 or -1")
    bad(("axes", "detector", "servo_id"), 1, "[goniometer]", "servo_id 1")
    bad(("axes", "tilt"), KeyError, "axes", "'tilt' is missing")
    bad(("axes", "light", "accel_deg_s2"), KeyError, "accel_deg_s2", "missing")
    bad(("port",), 5, "[goniometer] port")
    bad(("baudrate",), 12345, "baudrate")
    bad(("min_separation_deg",), -1, "min_separation_deg")
    bad(("axes", "tilt", "gear_ratio"), 0, "gear_ratio", "> 0")
    with pytest.raises(InputError, match=r"\[goniometer\.axes\.tilt\] min_deg"):
        AxisConfig(name="tilt", servo_id=3, min_deg=float("nan"), max_deg=1.0,
                   velocity_deg_s=1.0, accel_deg_s2=1.0)  # fmt: skip


def test_profile_units_conversion():
    a = AxisConfig(name="tilt", servo_id=3, gear_ratio=3.0, min_deg=-10, max_deg=10,
                   velocity_deg_s=30.0, accel_deg_s2=200.0)  # fmt: skip
    # servo shaft: 90 deg/s = 65.5 units of 1.374 deg/s; 600 deg/s² = 27.96 units of 21.46
    assert a.velocity_units == round(90 / (0.229 * 6)) == 66
    assert a.accel_units == 28
    assert a.effective_accel_deg_s2 == pytest.approx(28 * 214.577 / 10 / 3)
    assert a.effective_velocity_deg_s == pytest.approx(a.velocity_units * 0.229 * 6 / 3)


# ------------------------------------------------------------------ connecting and moving
def test_connect_configures_servos_and_reads_degrees(dxl_emulator_fast, gonio_fast):
    emu, g = dxl_emulator_fast, gonio_fast
    assert isinstance(g, Goniometer)
    assert g.axes == ("light", "detector", "tilt")
    pos = g.positions()
    for name, deg in DXL_START.items():
        assert pos[name] == pytest.approx(deg, abs=DEG)
    for name, dxl_id in DXL_IDS.items():
        s = emu.servos[dxl_id]
        assert s.torque_enabled
        a = g.config.axis(name)
        assert s.value("profile_velocity") == a.velocity_units > 0
        assert s.value("profile_acceleration") == a.accel_units > 0
    assert emu.servos[1].value("operating_mode") == 3
    assert emu.servos[1].value("min_position_limit") == counts_for(g.config.axis("light"), 5.0)
    assert g.hardware_errors() == {"light": 0, "detector": 0, "tilt": 0}


def test_move_round_trip_with_gear_direction_and_offset(dxl_emulator_fast, gonio_fast):
    emu, g = dxl_emulator_fast, gonio_fast
    targets = {"light": 37.5, "detector": 141.25, "tilt": -22.0}
    got = g.move(targets)
    for name, deg in targets.items():
        a = g.config.axis(name)
        assert got[name] == pytest.approx(deg, abs=a.deg_per_count / 2 + 1e-9)
        assert emu.servos[a.servo_id].present_position() == counts_for(a, deg)
    # detector reversed: a larger angle means fewer counts; tilt geared 3:1
    assert emu.servos[2].present_position() < 2048
    assert emu.servos[3].present_position() == 2048 - round(3 * 22 * 4096 / 360)
    assert g.positions() == got
    states = g.read_states()
    assert not any(s.moving for s in states.values())
    assert states["tilt"].position_deg == pytest.approx(-22.0, abs=DEG / 3)


def test_fast_mode_move_cycle_is_cheap_in_wall_time(dxl_emulator_fast, gonio_fast):
    g = gonio_fast
    rng = np.random.default_rng(5)
    t0 = time.perf_counter()
    n = 100
    for _ in range(n):
        light = float(rng.uniform(10, 80))
        g.move({"light": light, "detector": float(rng.uniform(light + 10, 170)),
                "tilt": float(rng.uniform(-50, 50))})  # fmt: skip
    per_move = (time.perf_counter() - t0) / n
    assert per_move < 0.015  # a few ms (the benchmark prints the figure)


def test_soft_limit_refused_before_any_byte(dxl_emulator_fast, gonio_fast):
    emu, g = dxl_emulator_fast, gonio_fast
    before = quiet(emu)
    with pytest.raises(LimitError, match=r"axis 'tilt'.*outside the soft limits \[-60, 60\]"):
        g.move({"tilt": 61.0})
    with pytest.raises(LimitError, match="unknown axis 'azimuth'"):
        g.check_move({"azimuth": 1.0})
    with pytest.raises(LimitError, match="not finite"):
        g.move({"light": float("nan")})
    assert quiet(emu) == before


def test_collision_along_the_path_refused_though_endpoints_are_fine(dxl_emulator_fast, gonio_fast):
    """Light 60→120° (faster) and detector 70→160° (slower): 10° apart at the start, 40° at the
    end, but the light arm catches up with the detector on the way."""
    emu, g = dxl_emulator_fast, gonio_fast
    g.move({"detector": 70.0})
    light = g.config.axis("light")
    det = g.config.axis("detector")
    targets = {"light": 120.0, "detector": 160.0}
    m_l = AxisMove(60.0, 120.0, light.effective_velocity_deg_s, light.effective_accel_deg_s2)
    m_d = AxisMove(70.0, 160.0, det.effective_velocity_deg_s, det.effective_accel_deg_s2)
    t = np.linspace(0, max(m_l.duration, m_d.duration), 4001)
    gap = (70.0 + position_at(t, 90.0, m_d.velocity, m_d.accel)) - (
        60.0 + position_at(t, 60.0, m_l.velocity, m_l.accel)
    )
    assert gap[0] >= 6 and gap[-1] >= 6 and gap.min() < 0  # the premise: they would collide
    before = quiet(emu)
    with pytest.raises(LimitError, match="minimum separation is 6°"):
        g.check_move(targets)
    with pytest.raises(LimitError, match="s into the move"):
        g.move(targets)
    assert quiet(emu) == before  # nothing was sent
    assert emu.servos[1].present_position() == counts_for(light, 60.0)
    # the same end point reached with the detector moving first is fine
    g.move({"detector": 160.0})
    assert g.move({"light": 120.0})["light"] == pytest.approx(120.0, abs=DEG)
    # and an end point too close is refused too
    with pytest.raises(LimitError, match="at the end"):
        g.check_move({"light": 156.0})


def test_exact_separation_matches_dense_sampling():
    rng = np.random.default_rng(11)
    for _ in range(200):
        a = AxisMove(*rng.uniform(0, 180, 2), rng.uniform(5, 200), rng.uniform(10, 2000))
        b = AxisMove(*rng.uniform(0, 180, 2), rng.uniform(5, 200),
                     float(rng.choice([rng.uniform(10, 2000), np.inf])))  # fmt: skip
        lo, hi, _ = difference_range(a, b)
        t = np.linspace(0, max(a.duration, b.duration), 20001)
        d = (a.start + position_at(t, a.end - a.start, a.velocity, a.accel)) - (
            b.start + position_at(t, b.end - b.start, b.velocity, b.accel)
        )
        assert lo <= d.min() + 1e-9 and d.min() - lo < 5e-3
        assert hi >= d.max() - 1e-9 and hi - d.max() < 5e-3


# ------------------------------------------------------------------ bus faults
def test_corrupt_reply_is_retried_and_logged(dxl_emulator_fast, gonio_fast, caplog):
    emu, g = dxl_emulator_fast, gonio_fast
    expected = g.positions()
    emu.faults.corrupt_replies(1)
    with caplog.at_level(logging.DEBUG, logger="drivers.goniometer"):
        assert g.positions() == expected
    (rec,) = [r for r in caplog.records if "Incorrect status packet" in r.getMessage()]
    assert rec.levelno == logging.DEBUG  # retried and answered: not for the log panel
    assert not [r for r in caplog.records if r.levelno >= logging.INFO]
    assert "axis 'light' (ID 1)" in rec.getMessage() and "sync read" in rec.getMessage()
    assert "-3002" in rec.getMessage()


def test_dropped_reply_is_retried(dxl_emulator_fast, gonio_fast, caplog):
    emu, g = dxl_emulator_fast, gonio_fast
    emu.faults.drop_replies(2)  # the light's and detector's replies to the first poll
    with caplog.at_level(logging.DEBUG, logger="drivers.goniometer"):
        got = g.move({"light": 50.0})
    assert got["light"] == pytest.approx(50.0, abs=DEG)
    (rec,) = [r for r in caplog.records if "There is no status packet" in r.getMessage()]
    assert rec.levelno == logging.DEBUG
    assert "axis 'light' (ID 1)" in rec.getMessage() and "attempt 1 of 4" in rec.getMessage()


def test_persistent_silence_gives_device_timeout_naming_the_axis(dxl_emulator_fast, gonio_fast):
    emu, g = dxl_emulator_fast, gonio_fast
    emu.faults.silence(2)
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match=r"axis 'detector' \(ID 2\).*4 attempts") as exc:
        g.positions()
    # bounded retries: 4 attempts whose reply allowance doubles after each timeout
    # (34 + 68 + 136 + 272 ms) and 3 waits of 50 ms
    assert time.monotonic() - t0 < 2.0
    assert exc.value.device == "goniometer"
    emu.faults.silence(2, False)
    assert g.positions()["detector"] == pytest.approx(120.0, abs=DEG)


def test_late_reply_is_never_taken_as_a_fresh_answer(dxl_emulator_fast):
    emu = dxl_emulator_fast
    # The replies come 150 ms late, well after the SDK's 34 ms timeout; the driver waits 0.4 s
    # before it clears the port and asks again. Both margins are wide (a loaded machine may
    # delay the emulator's replies by tens of ms), and the late replies still land in the wait.
    g = DynamixelGoniometer(dxl_config(emu.port, retry_wait_s=0.4))
    g.connect()
    try:
        assert g.positions()["light"] == pytest.approx(60.0, abs=DEG)
        emu.faults.delay_replies(3, ms=150.0)  # all three replies of the next sync read
        result = {}
        reader = threading.Thread(target=lambda: result.update(g.positions()))
        reader.start()
        deadline = time.monotonic() + 5.0
        while emu.faults.delays_left and time.monotonic() < deadline:
            time.sleep(0.001)
        assert emu.faults.delays_left == 0  # the request is in; its (late) answer says 60°
        emu.servos[1].set_shaft_position(counts_for(g.config.axis("light"), 75.0))
        reader.join()
        assert result["light"] == pytest.approx(75.0, abs=DEG)
        for _ in range(3):  # and nothing stale is left over for the requests after it
            assert g.positions()["light"] == pytest.approx(75.0, abs=DEG)
    finally:
        g.close()


# ------------------------------------------------------------------ hardware errors
def test_overload_stops_safely_then_recover_by_reboot(dxl_emulator_fast, gonio_fast):
    emu, g = dxl_emulator_fast, gonio_fast
    emu.servos[2].inject_hardware_error(HW_OVERLOAD)
    with pytest.raises(
        DeviceError, match=r"axis 'detector' \(ID 2\): hardware error overload"
    ) as e:
        g.move({"light": 30.0, "detector": 150.0, "tilt": 40.0})
    assert "recover('detector')" in str(e.value)
    # (a round trip first: the halt is a broadcast, so its packet may still be on the wire)
    assert g.hardware_errors() == {"light": 0, "detector": HW_OVERLOAD, "tilt": 0}
    # the others were halted mid-move and hold with torque on
    tilt = emu.servos[3]
    assert tilt.torque_enabled and not emu.servos[2].torque_enabled
    assert 2048 < tilt.present_position() < counts_for(g.config.axis("tilt"), 40.0)
    assert tilt.value("goal_position") == tilt.present_position()
    g.recover("detector")
    assert g.hardware_errors() == {"light": 0, "detector": 0, "tilt": 0}
    assert emu.servos[2].torque_enabled
    assert emu.servos[2].value("profile_velocity") == g.config.axis("detector").velocity_units
    got = g.move({"light": 30.0, "detector": 150.0, "tilt": 40.0})
    assert got["detector"] == pytest.approx(150.0, abs=DEG)


def test_auto_recover_reboots_and_completes_the_move(dxl_emulator_fast):
    emu = dxl_emulator_fast
    with DynamixelGoniometer(dxl_config(emu.port, auto_recover=True)) as g:
        emu.servos[1].inject_hardware_error(HW_OVERLOAD)
        got = g.move({"light": 45.0})
        assert got["light"] == pytest.approx(45.0, abs=DEG)
        assert emu.servos[1].hardware_error == 0


def test_reboot_in_extended_mode_keeps_the_turn_count():
    tilt = {"gear_ratio": 10.0, "min_deg": -60.0, "max_deg": 60.0, "velocity_deg_s": 20.0}
    axes = dxl_axes(tilt=tilt)
    emu = DynamixelBusEmulator(DXL_IDS, SimClock("fast"), initial_positions=dxl_start_counts(axes))
    with emu, DynamixelGoniometer(dxl_config(emu.port, axes)) as g:
        assert emu.servos[3].value("operating_mode") == 4
        g.move({"tilt": 50.0})  # 5000/360 turns of the shaft
        assert emu.servos[3].present_position() > 4096
        emu.servos[3].inject_hardware_error(HW_OVERLOAD)
        g.recover("tilt")
        assert g.positions()["tilt"] == pytest.approx(50.0, abs=0.01)
        assert g.move({"tilt": -10.0})["tilt"] == pytest.approx(-10.0, abs=0.01)


# ------------------------------------------------------------------ real time
def test_move_time_matches_the_motion_model(dxl_emulator_real, gonio_real):
    emu, g = dxl_emulator_real, gonio_real
    targets = {"light": 80.0, "detector": 140.0, "tilt": 5.0}
    expected = g.predict_move_time(targets)
    assert 0.15 < expected < 0.6
    t0 = time.monotonic()
    g.move(targets)
    elapsed = time.monotonic() - t0
    # The servos' own profiles (the emulator's clock) last exactly the predicted time ...
    left, durations = zip(*(s.remaining() for s in emu.servos.values()), strict=True)
    assert max(durations) == pytest.approx(expected, abs=1e-6) and max(left) == 0.0
    # ... the move cannot be over sooner in wall time (the emulator runs in real time) ...
    assert elapsed >= expected - 1e-3
    # ... and the driver sees the arrival promptly (back-to-back polls around the predicted end):
    # a few ms on a quiet machine; 0.15 s leaves room for a loaded 2-core CI runner, where one
    # poll can wait tens of ms for the CPU.
    assert elapsed - expected < 0.15


def test_emergency_stop_halts_mid_move_with_torque_on(dxl_emulator_real, gonio_real):
    emu, g = dxl_emulator_real, gonio_real
    errors = []

    def run():
        try:
            g.move({"light": 30.0, "detector": 170.0})
        except DeviceError as exc:
            errors.append(exc)

    mover = threading.Thread(target=run)
    mover.start()
    # Stop once the light arm is seen 4° under way (~0.12 s into its 0.45 s move), not after a
    # fixed sleep: on a loaded machine the mover thread may start the move late.
    light = emu.servos[1]
    start = light.present_position()
    deadline = time.monotonic() + 5.0
    while abs(light.present_position() - start) < 4 / DEG and time.monotonic() < deadline:
        time.sleep(0.002)
    g.stop()
    mover.join(timeout=5.0)
    assert not mover.is_alive()
    assert len(errors) == 1 and isinstance(errors[0], MoveAborted)
    # Goal := Present lands a little after Present was read (one bus round trip, longer under
    # load), so a servo may come back by the distance it ran meanwhile: wait (generously) until
    # it reports Moving = 0, then it must hold exactly.
    deadline = time.monotonic() + 5.0
    while any(s.moving for s in g.read_states().values()):
        assert time.monotonic() < deadline, "the arms did not come to rest after the stop"
        time.sleep(0.005)
    held = g.positions()
    assert 30.0 + 1 < held["light"] < 60.0 - 1 and 120.0 + 1 < held["detector"] < 170.0 - 1
    time.sleep(0.1)
    assert g.positions() == held  # halted, holding
    assert all(s.torque_enabled for s in emu.servos.values())


def test_in_process_port_handler_drives_the_same_code():
    emu = DynamixelBusEmulator(
        DXL_IDS, SimClock("fast"), initial_positions=dxl_start_counts(dxl_axes())
    )
    g = DynamixelGoniometer(dxl_config("unused"), port_handler=InProcessPortHandler(emu))
    with g:
        got = g.move({"light": 20.0, "detector": 90.0, "tilt": 12.5})
        assert got["detector"] == pytest.approx(90.0, abs=DEG)
        assert emu.servos[3].present_position() == counts_for(g.config.axis("tilt"), 12.5)


def test_wrong_model_number_is_refused():
    emu = DynamixelBusEmulator(DXL_IDS, SimClock("fast"), model_number=1060,
                               initial_positions=dxl_start_counts(dxl_axes()))  # fmt: skip
    with emu:
        g = DynamixelGoniometer(dxl_config(emu.port))
        with pytest.raises(DeviceError, match=r"axis 'light' \(ID 1\): model number 1060"):
            g.connect()


def test_missing_servo_at_connect_names_it():
    emu = DynamixelBusEmulator({"light": 1, "detector": 2}, SimClock("fast"))
    with emu:
        g = DynamixelGoniometer(dxl_config(emu.port, retries=1, retry_wait_s=0.01))
        with pytest.raises(DeviceTimeout, match=r"axis 'tilt' \(ID 3\): ping"):
            g.connect()


# ------------------------------------------------------------------ reply timeout
def test_reply_allowance_is_four_round_trips_never_below_the_sdks(dxl_emulator_fast, gonio_fast):
    """The allowance is 4 × the slowest round trip less its wire time, clamped to [34, 500] ms
    (34 ms = the SDK's 2 × 16 ms latency timer + 2 ms: what a quick bus keeps)."""
    g = gonio_fast
    worst, allowance = g.bus.measure_round_trip([1, 2, 3], pings=4)
    wire = g.bus.port.tx_time_per_byte * 24
    assert allowance == pytest.approx(min(max(34.0, 4 * (worst - wire)), 500.0))
    assert g.bus.port.reply_allowance_ms == allowance
    assert 0 < worst < 1000


def test_reply_timeout_follows_the_measured_round_trip(dxl_emulator_fast, caplog):
    """A bus whose replies take 40 ms at connect (a loaded machine, a slow adapter) gets an
    allowance from that round trip, so a reply 100 ms late later needs no retry — where the
    SDK's fixed 34 ms would time out and retry."""
    import logging

    emu = dxl_emulator_fast
    g = DynamixelGoniometer(dxl_config(emu.port))
    n_ids = len(DXL_IDS)
    emu.faults.delay_replies(n_ids + 8 * n_ids, ms=40.0)  # the model pings and the timing pings
    try:
        g.connect()
        allowance = g.bus.port.reply_allowance_ms
        assert 4 * (40.0 - 1.0) <= allowance <= 500.0
        caplog.set_level(logging.DEBUG, logger="drivers")
        caplog.clear()
        emu.faults.delay_replies(1, ms=100.0)
        assert g.bus.ping(1) > 0
        assert not [r for r in caplog.records if "attempt" in r.getMessage()]
    finally:
        g.close()


def test_a_retry_after_a_timeout_waits_twice_as_long(dxl_emulator_fast, gonio_fast, caplog):
    """A reply later than the allowance (a burst of load) is timed out once, and the retry,
    with twice the allowance, gets its answer: one retry, no failure."""
    import logging

    emu, g = dxl_emulator_fast, gonio_fast
    g.bus.port.reply_allowance_ms = 34.0
    caplog.set_level(logging.DEBUG, logger="drivers")
    emu.faults.delay_replies(2, ms=55.0)  # the first try and its retry are both 55 ms late
    assert g.bus.ping(1) > 0
    retries = [r for r in caplog.records if "attempt" in r.getMessage()]
    assert len(retries) == 1 and "attempt 1 of 4" in retries[0].getMessage()
    assert g.bus.port.reply_allowance_ms == 34.0  # the measured allowance is kept
