"""Height maps that metrology tools open: the Gwyddion Simple Field (``.gsf``) format.

A GSF file (Gwyddion ≥ 2.20, also read by SurfaceTopography and the ``gsffile`` package) is

1. the magic line ``Gwyddion Simple Field 1.0\\n``;
2. a text header of ``Name = value\\n`` lines (UTF-8): ``XRes``, ``YRes`` (mandatory, pixels),
   ``XReal``, ``YReal`` (the physical size of the whole field, > 0), ``XOffset``, ``YOffset``,
   ``XYUnits``, ``ZUnits`` (unit strings, e.g. ``m``), ``Title``, and any others;
3. one to four NUL bytes, so that the data start at a multiple of 4 bytes;
4. ``XRes · YRes`` little-endian IEEE float32 values, row by row (row-major), ``XRes`` a row.

Our height fields (estimation.forward3d.HeightField) are ``z[j, i]`` at (x, y) = (i·dx, j·dy),
rows along y, so row j of the file is y = j·dy (Gwyddion draws it from the top). GSF's XReal is
the pixel count times the pixel size (Gwyddion's pixels are cells: a pixel's value stands for a
square of XReal/XRes), so ``XReal = XRes · dx`` and, read back, ``dx = XReal / XRes``: the node
spacing survives a round trip exactly when it is representable, and float32 heights exactly
(:func:`write_gsf` stores float32: a height field made in float64 loses its last bits once).

Bounded read (issue 27): :func:`read_gsf` reads at most :data:`MAX_HEADER_BYTES` of header,
checks that ``XRes · YRes`` is at most the caller's limit and that the file holds exactly the
data the header announces *before* it allocates the array. Every defect is one
:class:`InputError` line naming the file.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from estimation.errors import InputError

MAGIC = b"Gwyddion Simple Field 1.0\n"
#: a header longer than this is not a GSF header (Gwyddion's own are a few hundred bytes)
MAX_HEADER_BYTES = 64 * 1024
#: the most pixels :func:`read_gsf` accepts unless told otherwise (4096 × 4096)
MAX_PIXELS = 4096 * 4096
_KNOWN = ("XRes", "YRes", "XReal", "YReal", "XOffset", "YOffset", "XYUnits", "ZUnits", "Title")


@dataclass(frozen=True, eq=False)
class GsfField:
    """One GSF channel: ``z`` (YRes, XRes) float32 in ``z_unit``; pixel sizes ``dx``, ``dy``
    (``XReal/XRes``, ``YReal/YRes``) in ``xy_unit``; offsets; the other header fields."""

    z: np.ndarray
    dx: float
    dy: float
    xy_unit: str = ""
    z_unit: str = ""
    x_offset: float = 0.0
    y_offset: float = 0.0
    title: str = ""
    extra: dict[str, str] = field(default_factory=dict)


def _clean(name: str, text: str) -> str:
    t = str(text)
    if "\n" in t or "\0" in t or "\r" in t:
        raise InputError(f"the GSF field {name} may not hold a line break or NUL: {t!r}")
    return t.strip()


def gsf_bytes(
    z,
    dx: float = 1.0,
    dy: float | None = None,
    *,
    xy_unit: str = "",
    z_unit: str = "",
    title: str = "",
    extra: dict[str, str] | None = None,
) -> bytes:
    """The bytes of a GSF file of the height field ``z[j, i]`` (rows along y) with node spacing
    ``dx``, ``dy`` (default ``dx``) in ``xy_unit`` and heights in ``z_unit``."""
    a = np.asarray(z)
    if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] < 1 or a.dtype.kind not in "biuf":
        raise InputError(f"a GSF height map is a 2-D array of numbers, got {a.dtype} {a.shape}")
    dy = dx if dy is None else dy
    for name, v in (("dx", dx), ("dy", dy)):
        if not (math.isfinite(v) and v > 0):
            raise InputError(f"the GSF pixel size {name} must be positive and finite, got {v!r}")
    data = np.ascontiguousarray(a, dtype="<f4")
    if not np.isfinite(data).all():
        raise InputError("a height is not finite in float32 (NaN, inf, or beyond 3.4e38)")
    ny, nx = data.shape
    lines = [
        f"XRes = {nx}",
        f"YRes = {ny}",
        f"XReal = {nx * float(dx)!r}",
        f"YReal = {ny * float(dy)!r}",
        "XOffset = 0",
        "YOffset = 0",
    ]
    if xy_unit:
        lines.append(f"XYUnits = {_clean('XYUnits', xy_unit)}")
    if z_unit:
        lines.append(f"ZUnits = {_clean('ZUnits', z_unit)}")
    if title:
        lines.append(f"Title = {_clean('Title', title)}")
    for k, v in (extra or {}).items():
        if not k.isidentifier() or k in _KNOWN:
            raise InputError(f"{k!r} is not a free GSF header field name")
        lines.append(f"{k} = {_clean(k, v)}")
    head = MAGIC + ("\n".join(lines) + "\n").encode("utf-8")
    pad = 4 - len(head) % 4  # one to four NULs
    return head + b"\0" * pad + data.tobytes()


def write_gsf(path: str | Path, z, dx: float = 1.0, dy: float | None = None, **kw) -> None:
    """Write :func:`gsf_bytes` to ``path``."""
    Path(path).write_bytes(gsf_bytes(z, dx, dy, **kw))


def _number(path, name: str, text: str, integer: bool = False):
    try:
        v = int(text) if integer else float(text)
    except ValueError:
        raise InputError(f"{path}: GSF header {name} = {text!r} is not a number") from None
    return v


def read_gsf(path: str | Path, max_pixels: int = MAX_PIXELS, max_bytes: int | None = None):
    """Read a GSF file (see the module docstring) into a :class:`GsfField`, the header checked
    (sizes, padding, file length) before the data are allocated."""
    from common import files

    path = Path(path)
    limit = max_bytes if max_bytes is not None else MAX_HEADER_BYTES + 4 * max_pixels + 4
    try:
        fd = files.open_regular(path, "height map (.gsf)", limit)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, not a file") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    with open(fd, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        head = fh.read(MAX_HEADER_BYTES)
        if not head.startswith(MAGIC):
            raise InputError(
                f"{path}: not a Gwyddion Simple Field (no 'Gwyddion Simple Field 1.0' magic line)"
            )
        end = head.find(b"\0")
        if end < 0:
            raise InputError(
                f"{path}: no NUL ends the GSF header within {MAX_HEADER_BYTES:,} bytes"
            )
        start = (end // 4 + 1) * 4  # the data start at the next multiple of 4
        if head[end:start] != b"\0" * (start - end) or start > len(head):
            raise InputError(f"{path}: the GSF header's NUL padding is not 1–4 NUL bytes")
        try:
            text = head[len(MAGIC) : end].decode("utf-8")
        except UnicodeDecodeError:
            raise InputError(f"{path}: the GSF header is not UTF-8 text") from None
        hdr: dict[str, str] = {}
        for k, line in enumerate(text.split("\n"), start=2):
            if not line.strip():
                continue
            if "=" not in line:
                raise InputError(f"{path}: GSF header line {k} is not 'name = value': {line!r}")
            name, value = line.split("=", 1)
            hdr[name.strip()] = value.strip()
        for name in ("XRes", "YRes"):
            if name not in hdr:
                raise InputError(f"{path}: the GSF header has no {name}")
        nx = _number(path, "XRes", hdr["XRes"], integer=True)
        ny = _number(path, "YRes", hdr["YRes"], integer=True)
        if nx < 1 or ny < 1:
            raise InputError(f"{path}: GSF XRes and YRes must be positive, got {nx} × {ny}")
        if nx * ny > max_pixels:
            raise InputError(
                f"{path}: the height map has {nx} × {ny} = {nx * ny:,} pixels, more than "
                f"{max_pixels:,} (resample it, e.g. in Gwyddion: Basic operations → Scale)"
            )
        need = start + 4 * nx * ny
        if size != need:
            raise InputError(
                f"{path}: {size:,} bytes, but its header ({nx} × {ny} float32) needs {need:,}"
            )
        real = []
        for name, n in (("XReal", nx), ("YReal", ny)):
            v = _number(path, name, hdr[name]) if name in hdr else float(n)
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"{path}: GSF {name} must be positive and finite, got {v!r}")
            real.append(v)
        offs = [
            _number(path, name, hdr[name]) if name in hdr else 0.0
            for name in ("XOffset", "YOffset")
        ]
        fh.seek(start)
        raw = fh.read(4 * nx * ny)
    if len(raw) != 4 * nx * ny:
        raise InputError(f"{path}: the file ended inside the GSF data")
    z = np.frombuffer(raw, dtype="<f4").reshape(ny, nx).copy()
    return GsfField(
        z,
        real[0] / nx,
        real[1] / ny,
        hdr.get("XYUnits", ""),
        hdr.get("ZUnits", ""),
        offs[0],
        offs[1],
        hdr.get("Title", ""),
        {k: v for k, v in hdr.items() if k not in _KNOWN},
    )
