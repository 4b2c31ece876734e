"""Reading and patching the HDF5 superblock (versions 2 and 3, 8-byte addresses) of a session.

Used by recovery, on a *copy*: a writer killed in SWMR mode leaves the file-consistency flags set,
which lets the file be opened only as a SWMR reader — and a SWMR reader retries every metadata
checksum failure many times, which makes a damaged file very slow to read. Clearing the flags
(and re-computing the superblock checksum, Jenkins lookup3 as HDF5 does) lets the copy be
opened normally, where damage fails fast.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

SIGNATURE = b"\x89HDF\r\n\x1a\n"
_M = 0xFFFFFFFF


@dataclass(frozen=True)
class Superblock:
    offset: int  # where the signature is
    version: int
    flags: int  # file consistency flags (non-zero: open for writing or killed)
    eof: int  # end-of-file address
    size: int  # superblock length in bytes, checksum included


def _rot(x: int, k: int) -> int:
    return ((x << k) | (x >> (32 - k))) & _M


def lookup3(data: bytes, initval: int = 0) -> int:
    """Bob Jenkins' lookup3 ``hashlittle`` (byte-wise), HDF5's metadata checksum."""
    n = len(data)
    a = b = c = (0xDEADBEEF + n + initval) & _M
    i = 0
    while n > 12:
        a = (a + int.from_bytes(data[i : i + 4], "little")) & _M
        b = (b + int.from_bytes(data[i + 4 : i + 8], "little")) & _M
        c = (c + int.from_bytes(data[i + 8 : i + 12], "little")) & _M
        a = (a - c) & _M
        a ^= _rot(c, 4)
        c = (c + b) & _M  # noqa: E702
        b = (b - a) & _M
        b ^= _rot(a, 6)
        a = (a + c) & _M  # noqa: E702
        c = (c - b) & _M
        c ^= _rot(b, 8)
        b = (b + a) & _M  # noqa: E702
        a = (a - c) & _M
        a ^= _rot(c, 16)
        c = (c + b) & _M  # noqa: E702
        b = (b - a) & _M
        b ^= _rot(a, 19)
        a = (a + c) & _M  # noqa: E702
        c = (c - b) & _M
        c ^= _rot(b, 4)
        b = (b + a) & _M  # noqa: E702
        n -= 12
        i += 12
    if n == 0:
        return c
    tail = data[i : i + n] + b"\0" * (12 - n)
    a = (a + int.from_bytes(tail[0:4], "little")) & _M
    b = (b + int.from_bytes(tail[4:8], "little")) & _M
    c = (c + int.from_bytes(tail[8:12], "little")) & _M
    c ^= b
    c = (c - _rot(b, 14)) & _M  # noqa: E702
    a ^= c
    a = (a - _rot(c, 11)) & _M  # noqa: E702
    b ^= a
    b = (b - _rot(a, 25)) & _M  # noqa: E702
    c ^= b
    c = (c - _rot(b, 16)) & _M  # noqa: E702
    a ^= c
    a = (a - _rot(c, 4)) & _M  # noqa: E702
    b ^= a
    b = (b - _rot(a, 14)) & _M  # noqa: E702
    c ^= b
    c = (c - _rot(b, 24)) & _M  # noqa: E702
    return c


def read_superblock(path: str | Path) -> Superblock | None:
    """The superblock of ``path`` if it is version 2/3 with 8-byte addresses, else None."""
    with open(path, "rb") as fh:
        head = fh.read(4096)
    pos = head.find(SIGNATURE)
    if pos < 0 or len(head) < pos + 48:
        return None
    version, size_off = head[pos + 8], head[pos + 9]
    if version not in (2, 3) or size_off != 8:
        return None
    (eof,) = struct.unpack_from("<Q", head, pos + 12 + 16)
    return Superblock(pos, version, head[pos + 11], int(eof), 12 + 4 * 8 + 4)


def clear_consistency_flags(path: str | Path) -> bool:
    """Zero the consistency flags of ``path`` in place (fixing the checksum); True if changed.
    Only ever on a copy, or on a file no process has open."""
    sb = read_superblock(path)
    if sb is None or sb.flags == 0:
        return False
    with open(path, "r+b") as fh:
        fh.seek(sb.offset)
        raw = bytearray(fh.read(sb.size))
        raw[11] = 0
        raw[-4:] = lookup3(bytes(raw[:-4])).to_bytes(4, "little")
        fh.seek(sb.offset)
        fh.write(raw)
    return True
