"""Protocol 2.0 codec and wire conformance against the e-manual's example packets."""

from __future__ import annotations

import random
import time

import serial
from dynamixel_sdk import PacketHandler

from drivers.sim import dynamixel_packets as pk
from drivers.sim.clock import SimClock
from drivers.sim.dynamixel_bus import DynamixelBusEmulator

# e-manual examples (ID 1)
PING_1 = bytes.fromhex("FF FF FD 00 01 03 00 01 19 4E")
READ_PRESENT_POSITION = bytes.fromhex("FF FF FD 00 01 07 00 02 84 00 04 00 1D 15")
STATUS_POSITION_166 = bytes.fromhex("FF FF FD 00 01 08 00 55 00 A6 00 00 00 8C C0")
WRITE_GOAL_512 = bytes.fromhex("FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89")


def test_crc_and_builders_match_the_manual():
    assert pk.build_instruction(1, pk.PING) == PING_1
    assert pk.build_instruction(1, pk.READ, pk.u16(132) + pk.u16(4)) == READ_PRESENT_POSITION
    assert pk.build_status(1, 0, pk.u32(166)) == STATUS_POSITION_166
    assert pk.build_instruction(1, pk.WRITE, pk.u16(116) + pk.u32(512)) == WRITE_GOAL_512
    assert pk.crc16(PING_1[:-2]) == 0x4E19


def test_crc_matches_the_sdk_table_on_random_data():
    ph = PacketHandler(2.0)
    rng = random.Random(7)
    for _ in range(200):
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 60)))
        assert pk.crc16(data) == ph.updateCRC(0, list(data), len(data))


def test_byte_stuffing_round_trip_and_sdk_agreement():
    body = bytes([pk.WRITE, 0x74, 0x00, 0xFF, 0xFF, 0xFD, 0xFF])
    stuffed = pk.stuff(body)
    assert stuffed == bytes([pk.WRITE, 0x74, 0x00, 0xFF, 0xFF, 0xFD, 0xFD, 0xFF])
    assert pk.unstuff(stuffed) == body
    packet = pk.build_instruction(1, pk.WRITE, body[1:])
    assert packet[5] == len(stuffed) + 2  # LEN counts stuffed bytes
    # the SDK stuffs and checksums the same packet identically
    ph = PacketHandler(2.0)
    tx = [0xFF, 0xFF, 0xFD, 0x00, 1, len(body) + 2, 0, *body, 0, 0]
    tx = ph.addStuffing(tx)
    crc = ph.updateCRC(0, tx, len(tx) - 2)
    tx[-2:] = [crc & 0xFF, crc >> 8]
    assert bytes(tx) == packet
    rng = random.Random(3)
    for _ in range(300):
        body = bytes(rng.choice([0xFF, 0xFD, 0x00, rng.randrange(256)]) for _ in range(12))
        assert pk.unstuff(pk.stuff(body)) == body
        assert b"\xff\xff\xfd\x00" not in pk.stuff(body)  # no false header inside


def test_parser_handles_split_garbage_and_bad_crc():
    parser = pk.PacketParser()
    stream = b"\x00\x13" + WRITE_GOAL_512 + PING_1
    got = []
    for k in range(0, len(stream), 3):
        got += parser.feed(stream[k : k + 3])
    assert [(p.dxl_id, p.instruction, p.params) for p in got] == [
        (1, pk.WRITE, pk.u16(116) + pk.u32(512)),
        (1, pk.PING, b""),
    ]
    bad = PING_1[:-1] + b"\x00"
    (p,) = parser.feed(bad)
    assert not p.crc_ok
    stuffed = pk.build_instruction(2, pk.WRITE, pk.u16(116) + bytes([0xFF, 0xFF, 0xFD, 0xFF]))
    (p,) = parser.feed(stuffed)
    assert p.crc_ok and p.params == pk.u16(116) + bytes([0xFF, 0xFF, 0xFD, 0xFF])


def _exchange(port: serial.Serial, request: bytes, expect_len: int) -> bytes:
    port.reset_input_buffer()
    port.write(request)
    deadline = time.monotonic() + 1.0
    data = b""
    while len(data) < expect_len and time.monotonic() < deadline:
        data += port.read(expect_len - len(data))
    return data


def test_emulator_answers_the_manual_packets_byte_for_byte():
    with DynamixelBusEmulator([1], SimClock("fast"), initial_positions={1: 166}) as emu:
        with serial.Serial(emu.port, 1_000_000, timeout=0.2) as port:
            ping_reply = _exchange(port, PING_1, 14)
            assert ping_reply == pk.build_status(1, 0, pk.u16(1020) + bytes([46]))
            assert _exchange(port, READ_PRESENT_POSITION, 15) == STATUS_POSITION_166
            # torque off: Goal Position is stored, the servo acknowledges with an empty status
            assert _exchange(port, WRITE_GOAL_512, 11) == pk.build_status(1, 0)
            assert emu.servos[1].value("goal_position") == 512
            # a damaged instruction gets no action, and a CRC error status
            before = emu.servos[1].value("goal_position")
            bad = pk.build_instruction(1, pk.WRITE, pk.u16(116) + pk.u32(700))[:-1] + b"\x00"
            assert _exchange(port, bad, 11) == pk.build_status(1, pk.ERR_CRC)
            assert emu.servos[1].value("goal_position") == before
            assert emu.crc_errors == 1
