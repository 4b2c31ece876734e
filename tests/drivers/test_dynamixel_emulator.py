"""The emulated bus, driven by the real dynamixel_sdk over a pty."""

from __future__ import annotations

import time

import pytest
from dynamixel_sdk import (
    COMM_RX_CORRUPT,
    COMM_RX_TIMEOUT,
    COMM_SUCCESS,
    GroupBulkRead,
    GroupBulkWrite,
    GroupSyncRead,
    GroupSyncWrite,
    PacketHandler,
)

from drivers.dynamixel_port import WaitingPortHandler
from drivers.motion import ACCEL_UNIT_DEG_S2, VELOCITY_UNIT_DEG_S, move_time, position_at
from drivers.sim.clock import SimClock
from drivers.sim.dynamixel_bus import DynamixelBusEmulator
from drivers.sim.dynamixel_inprocess import InProcessPortHandler
from drivers.sim.dynamixel_servo import HW_OVERLOAD

ERR_RESULT_FAIL, ERR_DATA_LIMIT, ERR_ACCESS, ERR_DATA_LENGTH, ALERT = 1, 6, 7, 5, 0x80


class _Adapter(WaitingPortHandler):
    """The SDK's port with a 200 ms packet timeout instead of ~34 ms (a USB adapter with a long
    latency timer), waiting for bytes instead of spinning (:class:`WaitingPortHandler`).

    These tests check what the emulator answers, not how fast: on a loaded 2-core machine a reply
    can take longer than 34 ms to be scheduled, and the stock timeout then reads as a missing
    reply. Tests that expect a timeout still get one (200 ms later)."""

    def setPacketTimeout(self, packet_length):  # noqa: N802 (SDK name)
        super().setPacketTimeout(packet_length)
        self.packet_timeout = 200.0  # ms


@pytest.fixture
def bus():
    """(emulator, port, packet handler) with three servos at 2048 on a fast clock."""
    emu = DynamixelBusEmulator([1, 2, 3], SimClock("fast"))
    emu.start()
    port = _Adapter(emu.port)
    assert port.openPort() and port.setBaudRate(1_000_000)
    yield emu, port, PacketHandler(2.0)
    port.closePort()
    emu.stop()


def signed32(v: int) -> int:
    return v - (1 << 32) if v >= 1 << 31 else v


def test_ping_each_id_returns_model_1020_and_absent_id_times_out(bus):
    emu, port, ph = bus
    for dxl_id in (1, 2, 3):
        assert ph.ping(port, dxl_id) == (1020, COMM_SUCCESS, 0)
    model, result, _ = ph.ping(port, 9)
    assert (model, result) == (0, COMM_RX_TIMEOUT)
    found, result = ph.broadcastPing(port)
    assert result == COMM_SUCCESS and sorted(found) == [1, 2, 3]
    assert all(v[0] == 1020 for v in found.values())


def test_read_write_and_control_table_rules(bus):
    emu, port, ph = bus
    assert ph.read2ByteTxRx(port, 1, 0) == (1020, COMM_SUCCESS, 0)
    assert ph.read1ByteTxRx(port, 1, 11) == (3, COMM_SUCCESS, 0)  # position mode by default
    assert ph.write1ByteTxRx(port, 1, 65, 1) == (COMM_SUCCESS, 0)  # LED
    assert ph.read1ByteTxRx(port, 1, 65)[0] == 1
    # EEPROM writable with torque off, locked with torque on
    assert ph.write4ByteTxRx(port, 1, 48, 3000) == (COMM_SUCCESS, 0)
    assert ph.write1ByteTxRx(port, 1, 64, 1) == (COMM_SUCCESS, 0)
    assert ph.write4ByteTxRx(port, 1, 48, 3500) == (COMM_SUCCESS, ERR_ACCESS)
    assert ph.read4ByteTxRx(port, 1, 48)[0] == 3000
    assert ph.write1ByteTxRx(port, 1, 11, 4) == (COMM_SUCCESS, ERR_ACCESS)
    # read-only item, undefined address, partial item
    assert ph.write4ByteTxRx(port, 1, 132, 5) == (COMM_SUCCESS, ERR_ACCESS)
    assert ph.write1ByteTxRx(port, 1, 14, 5)[1] == ERR_ACCESS
    assert ph.write2ByteTxRx(port, 1, 116, 5)[1] == ERR_DATA_LENGTH
    # limits: Goal Position outside [Min, Max Position Limit] in position mode, nothing moves
    assert ph.write4ByteTxRx(port, 1, 116, 3001) == (COMM_SUCCESS, ERR_DATA_LIMIT)
    assert ph.read4ByteTxRx(port, 1, 116)[0] == 2048
    vlim = ph.read4ByteTxRx(port, 1, 44)[0]
    assert ph.write4ByteTxRx(port, 1, 112, vlim + 1)[1] == ERR_DATA_LIMIT
    assert ph.write4ByteTxRx(port, 1, 112, vlim) == (COMM_SUCCESS, 0)
    # status return level 1: writes get no reply, reads still do
    assert ph.write1ByteTxRx(port, 2, 68, 1) == (COMM_SUCCESS, 0)
    assert ph.write1ByteTxRx(port, 2, 65, 1)[0] == COMM_RX_TIMEOUT
    assert ph.read1ByteTxRx(port, 2, 65) == (1, COMM_SUCCESS, 0)


def test_motion_follows_the_profile_in_fast_time(bus):
    emu, port, ph = bus
    clock = emu.clock
    pv, pa = 50, 20
    ph.write4ByteTxRx(port, 1, 108, pa)
    ph.write4ByteTxRx(port, 1, 112, pv)
    ph.write1ByteTxRx(port, 1, 64, 1)
    t0 = clock.now()
    assert ph.write4ByteTxRx(port, 1, 116, 3072) == (COMM_SUCCESS, 0)
    v, a = pv * VELOCITY_UNIT_DEG_S, pa * ACCEL_UNIT_DEG_S2
    dist = 1024 * 360 / 4096
    duration = float(move_time(dist, v, a))
    # each status poll (one READ of Moving … Present Position) advances the virtual clock by
    # half the move; what it reports is consistent with the motion model at that time
    polls = 0
    while True:
        data, result, err = ph.readTxRx(port, 1, 122, 14)
        t = clock.now() - t0
        polls += 1
        assert result == COMM_SUCCESS and err == 0
        moving, status = data[0], data[1]
        vel = signed32(int.from_bytes(bytes(data[6:10]), "little"))
        pos = signed32(int.from_bytes(bytes(data[10:14]), "little"))
        expected = 2048 + float(position_at(t, dist, v, a)) * 4096 / 360
        assert abs(pos - expected) <= 1.0
        if not moving:
            break
        assert status & 0x02 and not status & 0x01  # profile ongoing, not in position
        expected_v = (position_at(t + 1e-4, dist, v, a) - position_at(t - 1e-4, dist, v, a)) / 2e-4
        assert abs(vel - expected_v / VELOCITY_UNIT_DEG_S) <= 1.0
    assert polls == 2  # one mid-move answer, then the end
    assert pos == 3072 and abs(t - duration) < 1e-6
    assert status & 0x01 and not status & 0x02 and vel == 0


def test_present_velocity_and_position_mid_move(bus):
    emu, port, ph = bus
    servo = emu.servos[2]
    ph.write4ByteTxRx(port, 2, 112, 100)
    ph.write4ByteTxRx(port, 2, 108, 0)  # unlimited acceleration: constant velocity
    ph.write1ByteTxRx(port, 2, 64, 1)
    ph.write4ByteTxRx(port, 2, 116, 4000)
    emu.clock.advance(0.05)
    vel = signed32(ph.read4ByteTxRx(port, 2, 128)[0])
    assert vel == 100
    assert 2048 < servo.present_position() < 4000


def test_sync_bulk_fast_reads_and_writes(bus):
    emu, port, ph = bus
    for i in (1, 2, 3):
        ph.write4ByteTxRx(port, i, 108, 0)
        ph.write4ByteTxRx(port, i, 112, 0)
        ph.write1ByteTxRx(port, i, 64, 1)
    sw = GroupSyncWrite(port, ph, 116, 4)
    for i, goal in ((1, 1000), (2, 2500), (3, 3900)):
        sw.addParam(i, list(goal.to_bytes(4, "little")))
    assert sw.txPacket() == COMM_SUCCESS
    sr = GroupSyncRead(port, ph, 122, 14)  # Moving … Present Position: a status poll
    for i in (1, 2, 3):
        sr.addParam(i)
    for _ in range(5):
        assert sr.txRxPacket() == COMM_SUCCESS
    assert [sr.getData(i, 132, 4) for i in (1, 2, 3)] == [1000, 2500, 3900]
    assert sr.fastSyncRead() == COMM_SUCCESS
    assert [sr.getData(i, 132, 4) for i in (1, 2, 3)] == [1000, 2500, 3900]
    bw = GroupBulkWrite(port, ph)
    bw.addParam(1, 65, 1, [1])
    bw.addParam(3, 116, 4, list((3000).to_bytes(4, "little")))
    assert bw.txPacket() == COMM_SUCCESS
    br = GroupBulkRead(port, ph)
    br.addParam(1, 65, 1)
    br.addParam(3, 122, 14)
    for _ in range(5):
        assert br.txRxPacket() == COMM_SUCCESS
    assert br.getData(1, 65, 1) == 1 and br.getData(3, 132, 4) == 3000
    # REG_WRITE then ACTION
    assert ph.regWriteTxRx(port, 2, 116, 4, list((2000).to_bytes(4, "little"))) == (0, 0)
    assert ph.read1ByteTxRx(port, 2, 69)[0] == 1
    assert emu.servos[2].value("goal_position") == 2500
    ph.action(port, 0xFE)
    time.sleep(0.02)
    assert emu.servos[2].value("goal_position") == 2000


def test_byte_stuffing_through_the_sdk_both_ways(bus):
    """Goal −131073 is 0xFFFDFFFF: FF FF FD on the wire both in the write and in the status."""
    emu, port, ph = bus
    assert ph.write1ByteTxRx(port, 1, 11, 4) == (COMM_SUCCESS, 0)  # extended position mode
    ph.write1ByteTxRx(port, 1, 64, 1)
    goal = -131073
    assert ph.write4ByteTxRx(port, 1, 116, goal & 0xFFFFFFFF) == (COMM_SUCCESS, 0)
    assert signed32(ph.read4ByteTxRx(port, 1, 116)[0]) == goal
    while ph.read1ByteTxRx(port, 1, 122)[0]:
        pass
    assert signed32(ph.read4ByteTxRx(port, 1, 132)[0]) == goal


def test_overload_drops_torque_sets_alert_and_only_reboot_clears(bus):
    emu, port, ph = bus
    ph.write1ByteTxRx(port, 1, 64, 1)
    ph.write4ByteTxRx(port, 1, 116, 3000)
    emu.servos[1].inject_hardware_error(HW_OVERLOAD)
    value, result, err = ph.read1ByteTxRx(port, 1, 70)
    assert (value, result, err) == (HW_OVERLOAD, COMM_SUCCESS, ALERT)
    assert ph.read1ByteTxRx(port, 1, 64)[0] == 0
    assert ph.write1ByteTxRx(port, 1, 64, 1) == (COMM_SUCCESS, ALERT | ERR_RESULT_FAIL)
    held = emu.servos[1].present_position()
    emu.clock.advance(5.0)
    assert emu.servos[1].present_position() == held  # torque off: no motion
    assert ph.reboot(port, 1)[0] == COMM_SUCCESS
    assert ph.read1ByteTxRx(port, 1, 70) == (0, COMM_SUCCESS, 0)
    assert ph.write1ByteTxRx(port, 1, 64, 1) == (COMM_SUCCESS, 0)


def test_factory_reset_and_clear_multi_turn(bus):
    emu, port, ph = bus
    ph.write4ByteTxRx(port, 2, 48, 3000)
    ph.write1ByteTxRx(port, 2, 7, 2)  # ID stays (option 0x01 keeps the ID)
    assert ph.factoryReset(port, 2, 0x01) == (COMM_SUCCESS, 0)
    assert ph.read4ByteTxRx(port, 2, 48)[0] == 4095
    emu.servos[3].set_shaft_position(4096 * 3 + 100)
    ph.write1ByteTxRx(port, 3, 11, 4)
    assert signed32(ph.read4ByteTxRx(port, 3, 132)[0]) == 4096 * 3 + 100
    assert ph.clearMultiTurn(port, 3) == (COMM_SUCCESS, 0)
    assert ph.read4ByteTxRx(port, 3, 132)[0] == 100


def test_faults_corrupt_drop_and_late(bus):
    emu, port, ph = bus
    emu.faults.corrupt_replies(1)
    assert ph.read4ByteTxRx(port, 1, 132)[1] == COMM_RX_CORRUPT
    assert ph.read4ByteTxRx(port, 1, 132) == (2048, COMM_SUCCESS, 0)
    emu.faults.drop_replies(1)
    assert ph.read4ByteTxRx(port, 1, 132)[1] == COMM_RX_TIMEOUT
    emu.faults.silence(2)
    assert ph.ping(port, 2)[1] == COMM_RX_TIMEOUT
    emu.faults.silence(2, False)
    assert ph.ping(port, 2)[1] == COMM_SUCCESS
    # a late reply arrives after the SDK gave up, and is taken for the next answer (the hazard
    # the driver guards against with wait + clearPort). With the 200 ms packet timeout, 300 ms
    # late is past the first window and inside the second with ±100 ms to spare (the stock 34 ms
    # timeout left a few ms, which a loaded machine misses).
    emu.faults.delay_replies(1, ms=300.0)
    assert ph.read1ByteTxRx(port, 1, 65)[1] == COMM_RX_TIMEOUT  # LED, reply late
    value, result, _ = ph.read1ByteTxRx(port, 1, 7)  # ID (1): gets the stale LED reply (0)
    assert result == COMM_SUCCESS and value == 0


def test_motion_in_real_time():
    emu = DynamixelBusEmulator([1], SimClock("real"))
    with emu:
        port = _Adapter(emu.port)
        port.openPort()
        ph = PacketHandler(2.0)
        ph.write4ByteTxRx(port, 1, 108, 100)
        ph.write4ByteTxRx(port, 1, 112, 150)
        ph.write1ByteTxRx(port, 1, 64, 1)
        dist = 600 * 360 / 4096
        expected = float(move_time(dist, 150 * VELOCITY_UNIT_DEG_S, 100 * ACCEL_UNIT_DEG_S2))
        t0 = time.monotonic()
        ph.write4ByteTxRx(port, 1, 116, 2648)
        while True:
            moving, result, _ = ph.read1ByteTxRx(port, 1, 122)
            assert result == COMM_SUCCESS
            if not moving:
                break
            time.sleep(0.001)
        elapsed = time.monotonic() - t0
        assert ph.read4ByteTxRx(port, 1, 132)[0] == 2648
        # The profile on the emulator's clock lasts exactly the model's time; in wall time the
        # move cannot end sooner, and is seen within a poll or two: a few ms on a quiet machine,
        # up to 0.15 s allowed for a loaded 2-core CI runner.
        assert emu.servos[1].remaining() == (0.0, pytest.approx(expected, abs=1e-6))
        assert expected - 1e-3 <= elapsed < expected + 0.15
        port.closePort()


def test_in_process_port_handler_runs_the_sdk_without_a_pty():
    emu = DynamixelBusEmulator([1, 2], SimClock("fast"))  # not started: no pty, no thread
    port = InProcessPortHandler(emu)
    assert port.openPort()
    ph = PacketHandler(2.0)
    assert ph.ping(port, 2) == (1020, COMM_SUCCESS, 0)
    ph.write1ByteTxRx(port, 1, 64, 1)
    ph.write4ByteTxRx(port, 1, 116, 1000)
    while ph.read1ByteTxRx(port, 1, 122)[0]:
        pass
    assert ph.read4ByteTxRx(port, 1, 132)[0] == 1000
    # 0.5 s late, far past the 34 ms timeout even if this thread is descheduled for a while
    # (the SDK takes a reply that is in when it next looks); no wall time is spent on it
    emu.faults.delay_replies(1, ms=500.0)
    assert ph.read4ByteTxRx(port, 1, 132)[1] == COMM_RX_TIMEOUT
    port.closePort()
