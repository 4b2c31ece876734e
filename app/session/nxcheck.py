"""Check a session file against its NeXus application definition (``NXmicrobrdf.nxdl.xml``,
package data of :mod:`app.session`, read with :mod:`importlib.resources` so that it is found in
an installed wheel too; ``docs/NXmicrobrdf.nxdl.xml`` is its documented copy, kept identical by
a test) and the NeXus rules for NXdata, without network access:

    python -m app.session.nxcheck SESSION.h5 [--nxdl OTHER.nxdl.xml]

prints one line per problem and exits 1 if there are any (0: the file conforms). What it checks,
from the NXDL: every required group (``minOccurs`` not 0) exists with its ``NX_class``; every
required field and attribute exists; a field's type (NX_CHAR, NX_INT, NX_FLOAT, NX_BOOLEAN,
NX_DATE_TIME), its enumeration and rank; a ``units`` attribute on each field the NXDL gives a
units category, with a unit of that category. For each NXdata group: ``@signal`` names a
dataset, ``@axes`` has one entry per dimension of the signal, each axis (and each
``AXISNAME_indices``) is a 1-D dataset as long as the signal's dimension it names. The public
validators (``punx``, ``nxvalidate``) could not be used here: punx needs PyQt5 and the
definitions from GitHub, nxvalidate is not packaged in Debian 12.
"""

from __future__ import annotations

import argparse
import sys
import xml.etree.ElementTree as ET
from datetime import datetime
from importlib.resources import files
from importlib.resources.abc import Traversable
from pathlib import Path

import h5py
import numpy as np

#: the application definition shipped with the package (a Path in a plain install)
NXDL: Traversable = files("app.session") / "NXmicrobrdf.nxdl.xml"
_NS = {"nx": "http://definition.nexusformat.org/nxdl/3.1"}

#: unit strings accepted for each NXDL units category (what this program writes, and SI kin)
UNITS = {
    "NX_ANGLE": {"deg", "degree", "degrees", "rad", "radian"},
    "NX_CURRENT": {"A", "nA", "pA", "uA", "mA"},
    "NX_TIME": {"s", "ms", "us", "ns"},
    "NX_FREQUENCY": {"Hz", "kHz"},
    "NX_DIMENSIONLESS": {"1", ""},
}


def _text(v) -> str:
    if isinstance(v, np.ndarray) and v.shape == ():
        v = v[()]
    if isinstance(v, bytes | np.bytes_):
        return bytes(v).rstrip(b"\0").decode("utf-8", "replace")
    return str(v)


def _required(el: ET.Element) -> bool:
    """Required unless ``minOccurs="0"`` (groups, fields) or ``optional="true"`` (attributes)."""
    return el.get("minOccurs", "1") != "0" and el.get("optional", "false") != "true"


def _check_type(ds: h5py.Dataset, nx_type: str) -> str | None:
    kind = ds.dtype.kind
    if nx_type == "NX_CHAR" and kind not in "SOU":
        return f"type {ds.dtype} is not a string"
    if nx_type == "NX_INT" and kind not in "iu":
        return f"type {ds.dtype} is not an integer"
    if nx_type == "NX_FLOAT" and kind != "f":
        return f"type {ds.dtype} is not a float"
    if nx_type == "NX_BOOLEAN" and kind not in "biu":
        return f"type {ds.dtype} is not a boolean"
    if nx_type == "NX_DATE_TIME":
        try:
            datetime.fromisoformat(_text(ds[()]))
        except ValueError:
            return f"{_text(ds[()])!r} is not an ISO 8601 time"
    return None


def _check_field(el: ET.Element, ds: h5py.Dataset, where: str, out: list[str]) -> None:
    problem = _check_type(ds, el.get("type", "NX_CHAR"))
    if problem:
        out.append(f"{where}: {problem}")
    cat = el.get("units")
    if cat and cat != "NX_UNITLESS":
        if "units" not in ds.attrs:
            out.append(f"{where}: no units attribute ({cat})")
        elif cat in UNITS and _text(ds.attrs["units"]) not in UNITS[cat]:
            out.append(f"{where}: units {_text(ds.attrs['units'])!r} are not {cat}")
    items = [i.get("value") for i in el.findall("nx:enumeration/nx:item", _NS)]
    if items and ds.shape == () and _text(ds[()]) not in items:
        out.append(f"{where}: {_text(ds[()])!r} is not one of {items}")
    dims = el.find("nx:dimensions", _NS)
    if dims is not None and dims.get("rank") and int(dims.get("rank")) != ds.ndim:
        out.append(f"{where}: rank {ds.ndim}, the definition says {dims.get('rank')}")
    for a in el.findall("nx:attribute", _NS):
        if _required(a) and a.get("name") not in ds.attrs:
            out.append(f"{where}: no @{a.get('name')}")


def _check_group(el: ET.Element, g: h5py.Group, where: str, out: list[str]) -> None:
    for a in el.findall("nx:attribute", _NS):
        name = a.get("name")
        if name not in g.attrs:
            if _required(a):
                out.append(f"{where}: no @{name}")
            continue
        items = [i.get("value") for i in a.findall("nx:enumeration/nx:item", _NS)]
        if items and _text(g.attrs[name]) not in items:
            out.append(f"{where}/@{name}: {_text(g.attrs[name])!r} is not one of {items}")
    for f in el.findall("nx:field", _NS):
        name = f.get("name")
        if name not in g:
            if _required(f):
                out.append(f"{where}/{name}: missing")
            continue
        if not isinstance(g[name], h5py.Dataset):
            out.append(f"{where}/{name}: a group, the definition says a field")
            continue
        _check_field(f, g[name], f"{where}/{name}", out)
    for sub in el.findall("nx:group", _NS):
        nx_class, name = sub.get("type"), sub.get("name")
        if name is not None:
            found = [name] if name in g and isinstance(g[name], h5py.Group) else []
        else:
            found = [k for k, v in g.items() if isinstance(v, h5py.Group)
                     and _text(v.attrs.get("NX_class", "")) == nx_class]  # fmt: skip
        if not found:
            if _required(sub):
                out.append(f"{where}/{name or nx_class}: missing ({nx_class})")
            continue
        for k in found:
            child = g[k]
            got = _text(child.attrs.get("NX_class", ""))
            if got != nx_class:
                out.append(f"{where}/{k}: NX_class {got!r}, the definition says {nx_class}")
            _check_group(sub, child, f"{where}/{k}", out)


def check_nxdata(g: h5py.Group, where: str, out: list[str]) -> None:
    """The NeXus NXdata rules: signal, axes, AXISNAME_indices."""
    sig = _text(g.attrs.get("signal", ""))
    if sig not in g or not isinstance(g[sig], h5py.Dataset):
        out.append(f"{where}: @signal {sig!r} names no dataset")
        return
    shape = g[sig].shape
    axes = g.attrs.get("axes", None)
    axes = [] if axes is None else [_text(a) for a in np.atleast_1d(axes)]
    if len(axes) != len(shape):
        out.append(f"{where}: @axes has {len(axes)} entries for a {len(shape)}-D signal")
    for i, a in enumerate(axes):
        if a == ".":
            continue
        if a not in g:
            out.append(f"{where}: axis {a!r} missing")
        elif g[a].ndim != 1 or i >= len(shape) or g[a].shape[0] != shape[i]:
            out.append(f"{where}: axis {a!r} of shape {g[a].shape} does not fit dimension {i}")
    for key in g.attrs:
        if not key.endswith("_indices"):
            continue
        a, idx = key[: -len("_indices")], np.atleast_1d(g.attrs[key])
        if a not in g:
            out.append(f"{where}: @{key} for a missing dataset")
            continue
        if len(idx) != g[a].ndim or any(not 0 <= int(k) < len(shape) for k in idx):
            out.append(f"{where}: @{key} = {idx.tolist()} does not fit the signal's rank")
            continue
        if any(g[a].shape[n] != shape[int(k)] for n, k in enumerate(idx)):
            out.append(f"{where}: {a} of shape {g[a].shape} does not match @{key}")


def check_file(path: str | Path, nxdl: str | Path | Traversable = NXDL) -> list[str]:
    """Problems of ``path`` against the application definition ``nxdl`` ([] if it conforms)."""
    with (Path(nxdl) if isinstance(nxdl, str) else nxdl).open("rb") as fh:
        root = ET.parse(fh).getroot()
    name = root.get("name")
    out: list[str] = []
    with h5py.File(path, "r") as f:
        entries = [k for k, v in f.items() if _text(v.attrs.get("NX_class", "")) == "NXentry"]
        if not entries:
            return [f"{path}: no NXentry group"]
        for k in entries:
            e = f[k]
            if "definition" not in e:
                out.append(f"/{k}: no application definition (/{k}/definition)")
                continue
            if _text(e["definition"][()]) != name:
                continue
            entry_el = root.find("nx:group[@type='NXentry']", _NS)
            _check_group(entry_el, e, f"/{k}", out)
            default = _text(e.attrs.get("default", ""))
            if default not in e:
                out.append(f"/{k}/@default: {default!r} names no group")
        f.visititems(
            lambda n, o: (
                check_nxdata(o, f"/{n}", out)
                if isinstance(o, h5py.Group) and _text(o.attrs.get("NX_class", "")) == "NXdata"
                else None
            )
        )
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m app.session.nxcheck", description=__doc__)
    p.add_argument("session", type=Path)
    p.add_argument("--nxdl", type=Path, default=NXDL, help="default: the packaged definition")
    args = p.parse_args(argv)
    problems = check_file(args.session, args.nxdl)
    for line in problems:
        print(line)
    if not problems:
        print(f"{args.session}: conforms to {args.nxdl.name}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
