""".npy / .npz headers checked before a single array byte is allocated (issue 27).

``numpy.load`` trusts the header: a ``.npy`` that claims 100000 × 100000 makes it try 74.5 GiB,
an object array in a ``.npz`` only fails (with a traceback) when the member is accessed, and a
``.npz`` member may inflate far beyond the file's size. :func:`check_npy_header` reads a header
(format 1, 2 or 3) and refuses what the reader does not take: object or structured dtypes, dtypes
that are not real numbers, the wrong number of dimensions, more elements than the reader allows,
a file shorter than the header says. :func:`check_npz` does it for every member of a ``.npz``,
with the members' uncompressed sizes bounded too. Every refusal is an :class:`InputError`
naming the file (and the member) and the limit.
"""

from __future__ import annotations

import zipfile
from collections.abc import Iterable
from pathlib import Path
from typing import BinaryIO

import numpy as np

from common.errors import InputError

NPY_MAGIC = b"\x93NUMPY"
ZIP_MAGIC = b"PK\x03\x04"
#: a .npy header is a few hundred bytes; numpy's own default limit
MAX_HEADER_BYTES = 10_000
MAX_MEMBERS = 16


def _header(fh: BinaryIO, where: str) -> tuple[tuple[int, ...], bool, np.dtype]:
    fmt = np.lib.format
    try:
        version = fmt.read_magic(fh)
        if version == (1, 0):
            return fmt.read_array_header_1_0(fh, max_header_size=MAX_HEADER_BYTES)
        if version == (2, 0):
            return fmt.read_array_header_2_0(fh, max_header_size=MAX_HEADER_BYTES)
        reader = getattr(fmt, "_read_array_header", None)
        if version == (3, 0) and reader is not None:
            return reader(fh, version, max_header_size=MAX_HEADER_BYTES)
        raise ValueError(f"unsupported .npy format version {version}")
    except (ValueError, OSError, EOFError, SyntaxError) as exc:
        raise InputError(f"{where}: not a readable .npy array ({exc})") from None


def check_npy_header(
    fh: BinaryIO,
    where: str,
    *,
    ndims: Iterable[int],
    max_elements: int,
    kinds: str = "biuf",
    available: int | None = None,
) -> tuple[tuple[int, ...], np.dtype]:
    """Read and check the header at ``fh``'s position; (shape, dtype). ``available``: the bytes
    the array's data may take (the rest of the file, or the member's size)."""
    start = fh.tell()
    shape, _fortran, dtype = _header(fh, where)
    if dtype.hasobject or dtype.fields is not None:
        raise InputError(
            f"{where}: holds an array of dtype {dtype} (objects or records); only plain numbers "
            "are read (never pickled objects)"
        )
    if dtype.kind not in kinds:
        raise InputError(f"{where}: the array's dtype {dtype} is not a real number type")
    ndims = tuple(ndims)
    if len(shape) not in ndims:
        want = " or ".join(f"{n}-D" for n in ndims)
        raise InputError(f"{where}: the array must be {want}, got {len(shape)}-D {shape}")
    count = 1
    for n in shape:
        count *= int(n)
    if count > max_elements:
        raise InputError(
            f"{where}: too large: the header claims {' × '.join(str(n) for n in shape)} = "
            f"{count:,} numbers, more than the {max_elements:,} read"
        )
    if available is not None:
        need = count * dtype.itemsize
        have = available - (fh.tell() - start)
        if need > have:
            raise InputError(
                f"{where}: truncated: the header claims {need:,} bytes of data, the file holds "
                f"{max(have, 0):,}"
            )
    return tuple(int(n) for n in shape), dtype


def check_npz(
    path: Path,
    *,
    max_elements: int,
    max_member_bytes: int,
    ndims: Iterable[int] = (1, 2),
) -> None:
    """Check every member of the ``.npz`` at ``path`` (see the module docstring)."""
    ndims = tuple(ndims)
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            if len(infos) > MAX_MEMBERS:
                raise InputError(
                    f"{path}: the .npz holds {len(infos)} arrays, more than {MAX_MEMBERS}"
                )
            for info in infos:
                where = f"{path}: array {info.filename.removesuffix('.npy')!r}"
                if info.file_size > max_member_bytes:
                    raise InputError(
                        f"{where}: too large: {info.file_size:,} bytes uncompressed, more "
                        f"than the {max_member_bytes:,} read"
                    )
                with zf.open(info) as fh:
                    check_npy_header(
                        fh,  # type: ignore[arg-type]
                        where,
                        ndims=ndims,
                        max_elements=max_elements,
                        available=info.file_size,
                    )
    except (zipfile.BadZipFile, zipfile.LargeZipFile, NotImplementedError, OSError) as exc:
        raise InputError(f"{path}: not a readable .npz archive ({exc})") from None
