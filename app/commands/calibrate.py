"""``microbrdf calibrate``: take calibrations and keep them in the calibration store.

    microbrdf calibrate dark|reference|mirror-zero|detector-range|direct-beam|all
                        (--simulated [--speed fast|real] [--zero-error L D] | --config FILE)
                        [--rho R] [--light-zero home|amplitude] [--store DIR]
                        [--yes | --standard-in-place | --mirror-in-place]

Each record is saved to the store (``$MICROBRDF_DATA_DIR/calibrations`` or the user data folder,
or ``--store DIR``) and printed with its uncertainties. ``all`` runs dark, mirror-zero, reference
(with the arm errors just found) and detector-range. The steps are the calibration service's
(:mod:`app.run.calibrations`, as the GUI's and a run's preparation): a lone ``reference`` uses
the stored dark and mirror zero of the instrument, as ``all`` uses the ones it just measured.
On hardware the operator is asked to place the standard and the mirror (Enter to go on); on a
terminal without an operator each question has a flag that answers it
(``--standard-in-place``, ``--mirror-in-place``, ``--yes`` for all), and a closed standard input
is one line of error (exit 2) naming the flag. The physics and the equations:
docs/calibration.md. Exit status: 0 done, 1 a device fault (lamp off), 2 bad input.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from common.numbers import float_arg
from estimation.errors import InputError

WHAT = ("dark", "reference", "mirror-zero", "detector-range", "direct-beam", "all")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate",
        help="dark, reference, mirror zero, detector range: measure and store calibrations",
        description=(
            "Measure a calibration on the simulated instrument (--simulated) or on hardware "
            "(--config FILE) and save it to the calibration store (docs/calibration.md)."
        ),
    )
    p.add_argument("what", choices=WHAT, help="which calibration (all: dark, mirror-zero, "
                   "reference, detector-range)")  # fmt: skip
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--simulated", action="store_true", help="the simulated instrument")
    src.add_argument("--config", type=Path, help="instrument config (TOML) for real hardware")
    p.add_argument("--speed", choices=("fast", "real"), default="fast", help="simulated clock")
    p.add_argument("--seed", type=int, default=None, help="simulated noise seed")
    p.add_argument("--noise", type=float, default=None, help="simulated relative noise")
    p.add_argument(
        "--zero-error", nargs=2, type=float_arg(-180.0, 180.0), metavar=("LIGHT", "DETECTOR"),
        default=None,
        help="simulated: true minus configured zero of the light and detector arms (deg)",
    )  # fmt: skip
    p.add_argument("--acceptance-deg", type=float, default=None,
                   help="detector acceptance (deg; simulated default 1)")  # fmt: skip
    p.add_argument("--rho", type=float, default=0.99, help="albedo of the diffuse standard")
    p.add_argument("--u-rho", type=float, default=0.0, help="standard uncertainty of --rho")
    p.add_argument("--light-zero", choices=("home", "amplitude"), default="home",
                   help="mirror zero: light arm's zero from its home (default) or the peak "
                   "heights")  # fmt: skip
    p.add_argument("--mirror-reflectance", type=float, default=1.0,
                   help="direct-beam: reflectance of the reference mirror")  # fmt: skip
    p.add_argument("--store", type=Path, default=None, help="calibration store folder")
    ask = p.add_argument_group("without an operator at the terminal (hardware)")
    ask.add_argument("--yes", action="store_true",
                     help="answer every placement question: the artefact is in place")  # fmt: skip
    ask.add_argument("--standard-in-place", action="store_true",
                     help="the diffuse standard is already in the beam: do not ask")  # fmt: skip
    ask.add_argument("--mirror-in-place", action="store_true",
                     help="the (reference) mirror is already in the beam: do not ask")  # fmt: skip
    p.set_defaults(func=run)


#: calibrations that need the detector's acceptance
NEEDS_ACCEPTANCE = ("reference", "mirror-zero", "direct-beam", "all")


def _instrument(args: argparse.Namespace) -> Any:
    from app.run.factory import build_instrument

    if args.simulated:
        if args.noise is not None and not 0 <= args.noise < 1:
            raise InputError(f"--noise: must be in [0, 1), not {args.noise}")
        zero = None
        if args.zero_error is not None:
            zero = {"light": args.zero_error[0], "detector": args.zero_error[1]}
        return build_instrument(
            backend="simulated",
            speed=args.speed,
            noise_rel=args.noise,
            zero_error_deg=zero,
            acceptance_deg=args.acceptance_deg,
            seed=args.seed,
        )
    return build_instrument(args.config)


def _answer_flag(message: str) -> str:
    """The flag that answers a placement question."""
    if "standard" in message:
        return "--standard-in-place"
    if "mirror" in message:
        return "--mirror-in-place"
    return "--yes"


def make_prompt(args: argparse.Namespace) -> Callable[[str], None]:
    """Ask the operator (Enter to go on), unless a flag answers the question; a closed standard
    input (no terminal) → InputError naming the flag that would answer it."""

    def prompt(message: str) -> None:
        flag = _answer_flag(message)
        if args.yes or getattr(args, flag[2:].replace("-", "_"), False):
            print(f"calibration: {message}: in place ({'--yes' if args.yes else flag})")
            return
        stdin = sys.stdin
        if stdin is None or stdin.closed:
            _no_operator(message, flag)
        try:
            input(f"calibration: {message}, then press Enter ")
        except EOFError:
            print(file=sys.stderr)
            _no_operator(message, flag)

    return prompt


#: The placement question each step asks the operator, and the flag that answers it.
_QUESTIONS = {
    "reference": ("place the diffuse standard", "--standard-in-place"),
    "mirror-zero": ("place the mirror", "--mirror-in-place"),
}


def _preflight(args: argparse.Namespace, steps: list[str]) -> None:
    """Before any device moves: a step that will ask the operator needs a terminal, or its flag.
    (Asked inside the engine's procedure, the refusal would come after a safe stop.)"""
    stdin = sys.stdin
    interactive = stdin is not None and not stdin.closed and stdin.isatty()
    if interactive or args.yes:
        return
    for step in steps:
        if step in _QUESTIONS:
            message, flag = _QUESTIONS[step]
            if not getattr(args, flag[2:].replace("-", "_"), False):
                _no_operator(message, flag)


def _no_operator(message: str, flag: str) -> None:
    raise InputError(
        f"calibration: cannot ask the operator to {message}: standard input is closed (no "
        f"terminal); do it, then pass {flag} (or --yes)"
    )


def _check_acceptance(args: argparse.Namespace, inst: Any) -> None:
    """The acceptance the calibration needs, named by its flag when it is missing or bad."""
    from calibration import procedures as P

    if args.acceptance_deg is not None or args.what not in NEEDS_ACCEPTANCE:
        return
    try:
        P.acceptance_of(inst, None)
    except InputError:
        raise InputError(
            "--acceptance-deg: the detector's angular acceptance is not known for this "
            "instrument; give it in degrees (the grid step of the plans it will measure)"
        ) from None


def _interruptible(hook: Any):
    """Ctrl-C or SIGTERM abort the sequence (its step at the next device command: lamp off,
    arms parked; no further step)."""
    from app.run.procedure import signals_abort

    return signals_abort(hook)


def run(args: argparse.Namespace) -> int:
    from app.run.calibrations import ALL, calibrate
    from app.run.procedure import ProcedureAborted, StepHook
    from calibration import procedures as P
    from calibration.records import CalibrationStore

    if not 0 < args.rho <= 1:
        raise InputError(f"--rho: must be in (0, 1], not {args.rho}")
    if not (math.isfinite(args.u_rho) and args.u_rho >= 0):
        raise InputError(f"--u-rho: must be finite and >= 0, not {args.u_rho}")
    if not 0 < args.mirror_reflectance <= 1:
        raise InputError(f"--mirror-reflectance: must be in (0, 1], not {args.mirror_reflectance}")
    acc = args.acceptance_deg
    if acc is not None and not (math.isfinite(acc) and acc > 0):
        raise InputError(f"--acceptance-deg: must be a positive number of degrees, not {acc}")
    store = CalibrationStore(args.store)
    inst = _instrument(args)
    prompt = None if args.simulated else make_prompt(args)
    params = {
        "prompt": prompt,
        "acceptance_deg": args.acceptance_deg,
        "rho": args.rho,
        "u_rho": args.u_rho,
        "light_zero": args.light_zero,
        "mirror_reflectance": args.mirror_reflectance,
    }
    steps = list(ALL) if args.what == "all" else [args.what.replace("-", "_")]
    done: dict[str, Any] = {}

    def printed(kind: str, rec: Any, path: Path) -> None:
        done[kind] = rec
        print(P.describe(rec))
        print(f"  saved {path}")

    hook = StepHook(f"calibrate {args.what}")
    with inst:
        _check_acceptance(args, inst)
        if prompt is not None:
            _preflight(args, [k.replace("_", "-") for k in steps])
        try:
            with _interruptible(hook), hook.active(inst):
                # the one calibration service (the GUI's tab and a run's preparation too):
                # the stored dark and mirror zero of this instrument reused where a step needs
                # them; one line saying what was reused and what was measured
                calibrate(
                    inst, measure=steps, store=store, params=params, hook=hook,
                    say=print, on_record=printed, unattended=False,
                )  # fmt: skip
        except ProcedureAborted as exc:
            print(f"microbrdf: {exc}: lamp off, arms parked", file=sys.stderr)
            raise KeyboardInterrupt from None
    if "mirror_zero" in done and not args.simulated:
        z = done["mirror_zero"].values
        if "light_zero_offset_deg" in z:
            print(
                "mirror zero: put these into the instrument config: "
                f"[goniometer.axes.light] zero_offset_deg = {z['light_zero_offset_deg']:.4f}, "
                f"[goniometer.axes.detector] zero_offset_deg = {z['detector_zero_offset_deg']:.4f}"
            )
    return 0
