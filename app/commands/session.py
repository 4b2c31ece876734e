"""``microbrdf session calibrate``: BRDF and V for a session after the run.

    microbrdf session calibrate SESSION.h5 [--reference FILE | --from STORE] [--dark FILE]
                                [--ior N]

For a session measured without a reference calibration (its BRDF and V are NaN), or to
re-compute them after a better calibration. ``--reference FILE``: a reference record (JSON, as
``microbrdf calibrate reference`` saves); ``--from STORE``: the newest reference of the session's
instrument in that calibration store folder (default: the usual store, see
docs/calibration.md), preferring one whose detector acceptance equals the plan's step. The dark
is ``--dark FILE``, else the session's own dark record, else (from a store) the store's newest.
The raw readings are kept untouched; the calibration applied and when go into
``/entry/calibration_applied`` (docs/session-format.md). Exit status: 0 done, 2 bad input.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from calibration.records import RECORD_MAX_BYTES as _RECORD_MAX_BYTES
from common import files
from estimation.errors import InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "session",
        help="work on a session file after the run (calibrate)",
        description="Operations on a stored session file.",
    )
    ops = p.add_subparsers(dest="operation", metavar="OPERATION", parser_class=type(p))
    c = ops.add_parser(
        "calibrate",
        help="compute BRDF and V of a session from its raw readings and a reference record",
        description=__doc__.split("\n\n", 2)[2].split("Exit status")[0].strip(),
    )
    c.add_argument("session", type=Path, help="session file (.h5)")
    src = c.add_mutually_exclusive_group()
    src.add_argument("--reference", type=Path, metavar="FILE", help="reference record (JSON)")
    src.add_argument(
        "--from", dest="store", type=Path, metavar="STORE", help="calibration store folder"
    )
    c.add_argument("--dark", type=Path, metavar="FILE", help="dark record (JSON)")
    c.add_argument("--ior", default=None, help="sample refractive index for V (default: the "
                   "session's, else F = 1)")  # fmt: skip
    c.set_defaults(func=run_calibrate)
    p.set_defaults(func=lambda _a: _missing_operation(p))


def _missing_operation(p: argparse.ArgumentParser) -> int:
    raise InputError("session: give an operation (calibrate); see `microbrdf session --help`")


def _pick_reference(store, instrument: str, step: float):
    """The newest reference of ``instrument``; of those, the newest whose acceptance is the
    plan's step if there is one."""
    from calibration.convert import reference_constants

    refs = [r for r in store.list("reference", instrument) if r.instrument == instrument]
    if not refs:
        return None
    if math.isfinite(step):
        same = [r for r in refs if abs(reference_constants(r)["acceptance_deg"] - step) <= 1e-9]
        if same:
            return same[-1]
    return refs[-1]


#: the most a calibration record file may hold (issue 27: bounded reads; the store's limit)
RECORD_MAX_BYTES = _RECORD_MAX_BYTES


def load_record(path: Path):
    """A calibration record file (``--reference``, ``--dark``): a regular file of at most
    RECORD_MAX_BYTES, read before it is parsed; InputError naming the file otherwise."""
    from calibration.records import CalibrationRecord

    try:
        text = files.read_text(path, RECORD_MAX_BYTES, "calibration record (JSON)")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read calibration record ({exc})") from None
    return CalibrationRecord.from_json(text, where=str(path))


def run_calibrate(args: argparse.Namespace) -> int:
    from app.session import read_session
    from app.session.calibrate import calibrate_session
    from calibration.records import CalibrationStore

    # the record files first: each is read bounded, and a bad one is named before the session
    dark = load_record(args.dark) if args.dark else None
    given_ref = load_record(args.reference) if args.reference is not None else None
    s = read_session(args.session)
    ior = None
    if args.ior:
        from estimation.fresnel import parse_index

        try:
            ior = parse_index(args.ior)
        except ValueError:
            raise InputError(f"--ior: {args.ior!r} is not a refractive index") from None
    if given_ref is not None:
        ref = given_ref
        source = f"--reference {args.reference.name}"
    else:
        store = CalibrationStore(args.store)
        instrument = str(s.instrument_attrs.get("name") or "")
        if not instrument:
            raise InputError(f"{args.session}: no instrument name stored; give --reference FILE")
        step = s.step_deg if isinstance(s.step_deg, float) else math.nan
        ref = _pick_reference(store, instrument, step)
        if ref is None:
            raise InputError(
                f"--from {store.root}: no reference calibration of instrument {instrument!r} "
                "(run `microbrdf calibrate reference`, or give --reference FILE)"
            )
        if dark is None and "dark" not in s.calibration:
            dark = store.latest("dark", instrument)
        source = f"--from {store.root}"
    rep = calibrate_session(args.session, ref, dark=dark, source=source, ior=ior)
    for w in rep.warnings:
        print(f"warning: {w}")
    verb = "re-calibrated" if rep.recalibrated else "calibrated"
    print(
        f"{rep.path}: {verb} with the reference of {rep.reference}"
        + (f" and the dark of {rep.dark}" if rep.dark else " (no dark record)")
        + f": {rep.converted} of {rep.points} points have BRDF and V"
    )
    return 0
