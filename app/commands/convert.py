"""``microbrdf convert``: an in-plane slice as labs and databases give it → the BRDF CSV.

Reads signed zenith angles (``theta_i_deg,theta_o_deg,value``: light at zenith θi on the −x side,
detector at signed zenith θo toward +x, so the specular pair has θo = θi) or any three columns
named with ``--columns``, finds the coarsest grid step dividing 180° that holds every angle, and
writes ``phi_i_deg,phi_r_deg,value[,theta_deg]`` rows (docs/conventions.md §3: φi = 90 + θi,
φr = 90 − θo). Only the measured samples are written; `estimate` reads either form directly.
"""

from __future__ import annotations

import argparse
import csv
import io
import tempfile
from pathlib import Path

import numpy as np

from estimation.csvio import BRDF_MAX_BYTES, BRDF_MAX_LINES, read_brdf, read_text
from estimation.errors import InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "convert",
        help="convert a lab's in-plane slice (signed zenith angles) to the BRDF CSV",
        description=__doc__.split("\n\n", 1)[1],
    )
    p.add_argument("input", type=Path, help="CSV with a header")
    p.add_argument("--out", type=Path, required=True, help="output BRDF CSV (phi_i_deg, ...)")
    p.add_argument(
        "--columns",
        default=None,
        metavar="IN,OUT,VALUE",
        help="the input's column names for the light's angle, the detector's and the value "
        "(default: theta_i_deg,theta_o_deg,value or phi_i_deg,phi_r_deg,value)",
    )
    p.add_argument(
        "--angles",
        choices=("zenith", "phi"),
        default="zenith",
        help="with --columns: the columns are signed zenith angles (default) or phi angles",
    )
    p.add_argument(
        "--scale",
        type=float,
        default=1.0,
        help="multiply every value by this (e.g. a calibration factor) (1)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """--out is written atomically, and never over the input (common/atomic.py)."""
    from common.atomic import run_with_outputs

    return run_with_outputs(args, {"out": "--out"}, [args.input], _run)


def _run(args: argparse.Namespace) -> int:
    if not (np.isfinite(args.scale) and args.scale > 0):
        raise InputError(f"--scale: {args.scale!r} must be a positive number")
    if args.columns is None:
        table = read_brdf(args.input)
    else:
        tmp = _renamed(args.input, args.columns, args.angles)
        try:
            table = read_brdf(tmp)
        except InputError as exc:
            raise InputError(str(exc).replace(str(tmp), str(args.input))) from None
        finally:
            tmp.unlink(missing_ok=True)
            tmp.parent.rmdir()
    out = io.StringIO()
    extra = table.planes.size > 1 or float(table.planes[0]) != 90.0
    out.write("phi_i_deg,phi_r_deg,value" + (",theta_deg" if extra else "") + "\n")
    s = table.step_deg
    for a, b, v, t in zip(table.phi_i, table.phi_r, table.value, table.theta, strict=True):
        a, b = s * round(a / s), s * round(b / s)  # exactly on the grid
        cell = "" if np.isnan(v) else format(v * args.scale, ".17g")
        out.write(f"{a:.12g},{b:.12g},{cell}" + (f",{t:.12g}" if extra else "") + "\n")
    try:
        args.out.write_text(out.getvalue(), encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{args.out}: cannot write ({exc.strerror})") from None
    print(
        f"{args.input}: {table.value.size} samples, grid step {s:.10g}°, "
        f"{np.unique(table.phi_i).size} incidence angles -> {args.final_outputs['out']}"
    )
    return 0


def _renamed(path: Path, columns: str, angles: str) -> Path:
    names = [c.strip().lower() for c in columns.split(",")]
    if len(names) != 3 or not all(names):
        raise InputError(f"--columns: expected three names IN,OUT,VALUE, got {columns!r}")
    text = read_text(path, BRDF_MAX_BYTES, BRDF_MAX_LINES, "BRDF file")  # bounded, or one line
    lines = text.splitlines()
    k = next((i for i, line in enumerate(lines) if line.strip() and line[:1] != "#"), None)
    if k is None:
        raise InputError(f"{path}: the file is empty")
    header = [c.strip().lower() for c in next(csv.reader(io.StringIO(lines[k])))]
    missing = [c for c in names if c not in header]
    if missing:
        raise InputError(f"{path}: --columns: the header has no column {missing[0]!r}")
    new = ("theta_i_deg", "theta_o_deg") if angles == "zenith" else ("phi_i_deg", "phi_r_deg")
    mapping = dict(zip(names, (*new, "value"), strict=True))
    header = [mapping.get(c, f"_{c}" if c in (*new, "value") else c) for c in header]
    lines[k] = ",".join(header)
    tmp = Path(tempfile.mkdtemp(prefix="microbrdf-convert-")) / path.name
    tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return tmp
