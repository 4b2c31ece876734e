"""Dynamixel Protocol 2.0 packet codec: CRC-16, byte stuffing, packet building and stream parsing.

Wire format (PROTOCOLS.md):

- instruction: ``FF FF FD 00 | ID | LEN_L LEN_H | INST | params | CRC_L CRC_H``
- status:      ``FF FF FD 00 | ID | LEN_L LEN_H | 55 | ERR | params | CRC_L CRC_H``

``LEN`` counts the bytes after it (instruction/status byte, parameters after stuffing, CRC).
Stuffing (``FF FF FD`` → ``FF FF FD FD``) applies from the instruction byte to the last parameter;
the CRC (polynomial 0x8005, initial 0, not reflected) is computed over the stuffed packet.
Pure functions and one small stateful parser; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
MAX_ID = 0xFC
STATUS = 0x55

# Instructions
PING = 0x01
READ = 0x02
WRITE = 0x03
REG_WRITE = 0x04
ACTION = 0x05
FACTORY_RESET = 0x06
REBOOT = 0x08
CLEAR = 0x10
SYNC_READ = 0x82
SYNC_WRITE = 0x83
FAST_SYNC_READ = 0x8A
BULK_READ = 0x92
BULK_WRITE = 0x93
FAST_BULK_READ = 0x9A

# Status error byte
ERR_RESULT_FAIL = 1
ERR_INSTRUCTION = 2
ERR_CRC = 3
ERR_DATA_RANGE = 4
ERR_DATA_LENGTH = 5
ERR_DATA_LIMIT = 6
ERR_ACCESS = 7
ERR_ALERT = 0x80

#: Longest packet accepted (the SDK's RXPACKET_MAX_LEN / TXPACKET_MAX_LEN).
MAX_PACKET_LEN = 1024


def _make_crc_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _make_crc_table()


def crc16(data: bytes | bytearray, crc: int = 0) -> int:
    """CRC-16/BUYPASS (poly 0x8005, init 0, no reflection) of ``data``, continuing from ``crc``."""
    table = _CRC_TABLE
    for byte in data:
        crc = ((crc << 8) ^ table[((crc >> 8) ^ byte) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes | bytearray) -> bytes:
    """Insert an extra ``FD`` after every ``FF FF FD`` in ``body`` (instruction to last param)."""
    out = bytearray()
    for byte in body:
        out.append(byte)
        if byte == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes | bytearray) -> bytes:
    """Inverse of :func:`stuff`: ``FF FF FD FD`` → ``FF FF FD``, scanning left to right."""
    out = bytearray()
    i = 0
    n = len(body)
    while i < n:
        byte = body[i]
        out.append(byte)
        if (
            byte == 0xFD
            and len(out) >= 3
            and out[-3] == 0xFF
            and out[-2] == 0xFF
            and i + 1 < n
            and body[i + 1] == 0xFD
        ):
            i += 1  # skip the stuffing byte
        i += 1
    return bytes(out)


def build_packet(dxl_id: int, body: bytes | bytearray, *, stuffing: bool = True) -> bytes:
    """Frame ``body`` (instruction or ``55 ERR`` plus params) with header, length and CRC."""
    payload = stuff(body) if stuffing else bytes(body)
    length = len(payload) + 2
    head = HEADER + bytes((dxl_id & 0xFF, length & 0xFF, length >> 8))
    packet = head + payload
    crc = crc16(packet)
    return packet + bytes((crc & 0xFF, crc >> 8))


def build_instruction(dxl_id: int, instruction: int, params: bytes | bytearray = b"") -> bytes:
    """An instruction packet, as a client sends it."""
    return build_packet(dxl_id, bytes((instruction,)) + bytes(params))


def build_status(dxl_id: int, error: int, params: bytes | bytearray = b"") -> bytes:
    """A status packet, as a servo answers."""
    return build_packet(dxl_id, bytes((STATUS, error & 0xFF)) + bytes(params))


@dataclass(frozen=True)
class Packet:
    """A received packet, unstuffed. ``crc_ok`` False means a damaged packet (no action)."""

    dxl_id: int
    instruction: int
    params: bytes
    crc_ok: bool = True
    raw: bytes = b""


class PacketParser:
    """Incremental parser for a byte stream: ``feed(data)`` returns the complete packets in it.

    Bytes before a header are skipped; a packet whose length field is impossible is dropped by
    skipping one byte and searching again, as a servo resynchronises on a noisy line.
    """

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[Packet]:
        self._buf.extend(data)
        packets: list[Packet] = []
        buf = self._buf
        while True:
            start = buf.find(HEADER)
            if start < 0:
                # keep a possible partial header at the end
                keep = 0
                for k in (3, 2, 1):
                    if len(buf) >= k and buf[-k:] == HEADER[:k]:
                        keep = k
                        break
                del buf[: len(buf) - keep]
                break
            if start:
                del buf[:start]
            if len(buf) < 7:
                break
            length = buf[5] | (buf[6] << 8)
            if length < 3 or length + 7 > MAX_PACKET_LEN:
                del buf[:1]
                continue
            total = 7 + length
            if len(buf) < total:
                break
            raw = bytes(buf[:total])
            del buf[:total]
            crc_ok = crc16(raw[:-2]) == (raw[-2] | (raw[-1] << 8))
            body = unstuff(raw[7:-2]) if crc_ok else raw[7:-2]
            packets.append(Packet(raw[4], body[0], bytes(body[1:]), crc_ok, raw))
        return packets

    def reset(self) -> None:
        self._buf.clear()


def u16(value: int) -> bytes:
    """Little-endian 2 bytes."""
    return (value & 0xFFFF).to_bytes(2, "little")


def u32(value: int) -> bytes:
    """Little-endian 4 bytes (two's complement for negative values)."""
    return (value & 0xFFFFFFFF).to_bytes(4, "little")
