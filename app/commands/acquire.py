"""``microbrdf acquire``: measure a plan on the simulated instrument or on hardware into a session.

    microbrdf acquire --simulated [--sample PROFILE.csv] [--plan paper|PLAN.toml] [--step-deg S]
                      [--speed fast|real] --out SESSION.h5
    microbrdf acquire --config FILE [--plan ...] [--step-deg S] --out SESSION.h5
    microbrdf acquire --resume SESSION.h5 [--config FILE | --yes]

A dry run comes first (points, unreachable ones listed, motion, ETA), then the devices are
connected, calibration records are picked (stored ones; on the simulated instrument a dark and a
reference are measured when none are stored), and the run engine measures every point with a
progress bar. Every point is stored with its raw signal, dark, lamp output, BRDF and V.

Exit status: 0 success; 1 a device fault, stopped safely (the session closed with its status and
reason); 2 bad input; 3 the run stopped but the lamp could not be switched off or read back off
("lamp state unknown (could not switch it off)": check it by hand); 130 interrupted (Ctrl-C or
SIGTERM: lamp off, arms parked, session closed).
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from app.config import load_config, parse_config
from app.documents import StopDoc
from app.plans import dry_run, resolve_plan
from app.plans.loader import parse_plan
from app.plans.model import Plan
from app.progress import ProgressConsumer
from common.numbers import float_arg
from drivers.errors import DeviceError
from estimation.errors import InputError

EXIT_OK, EXIT_FAULT, EXIT_INPUT, EXIT_LAMP_UNKNOWN, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "acquire",
        help="measure a plan into a session file (simulated instrument or hardware)",
        description=(
            "Run a measurement plan on the simulated instrument (--simulated) or on hardware "
            "(--config FILE), or resume an interrupted session (--resume). Exit status: 0 done, "
            "1 device fault stopped safely, 2 bad input, 3 lamp state unknown (could not switch it "
            "off), 130 interrupted."
        ),
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--simulated", action="store_true", help="the simulated instrument")
    src.add_argument("--resume", type=Path, metavar="SESSION.h5", help="resume this session")
    p.add_argument("--config", type=Path, help="instrument config (TOML) for real hardware")
    p.add_argument(
        "--yes",
        action="store_true",
        help="--resume of a hardware session without --config: open the devices that the "
        "config stored in the session names (they are printed first)",
    )
    p.add_argument("--out", type=Path, help="session file to write (.h5)")
    p.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=0,
        help="driver messages on stderr: -v every retried bus transaction's outcome, -vv each "
        "retry as it happens",
    )
    p.add_argument(
        "--plan",
        default="paper",
        help="'paper' (all half vectors, theta 90), 'adaptive' (only what the estimate needs, "
        "on the paper plan's grid; adaptive@S for step S) or a plan TOML file",
    )
    p.add_argument(
        "--target",
        type=float,
        default=None,
        help="adaptive: stop when every vertex's uncertainty is below this fraction of the "
        "width (0.005)",
    )
    p.add_argument("--max-points", type=int, default=None, help="adaptive: point budget")
    p.add_argument(
        "--max-minutes", type=float, default=None, help="adaptive: instrument-time budget (min)"
    )
    p.add_argument(
        "--step-deg",
        type=float_arg(0.0, 90.0, lo_open=True),
        default=None,
        help="grid step of 'paper' (deg; 1)",
    )
    p.add_argument("--sample", type=Path, default=None, help="profile CSV of the simulated sample")
    p.add_argument(
        "--speed",
        choices=("fast", "real"),
        default=None,
        help="simulated clock (default fast; on --resume the session's)",
    )
    p.add_argument("--noise", type=float, default=None, help="simulated relative noise (0.01)")
    p.add_argument("--seed", type=int, default=None, help="simulated noise seed")
    p.add_argument(
        "--zero-error",
        nargs=2,
        type=float_arg(-180.0, 180.0),
        metavar=("LIGHT", "DETECTOR"),
        default=None,
        help="simulated true zero error of the arms (deg)",
    )
    p.add_argument("--ior", default=None, help="sample refractive index for V (default F = 1)")
    p.add_argument("--estimate-every", type=int, default=None, help="live estimate period")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    p.add_argument("--dry-run", action="store_true", help="only print the dry run")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


# ------------------------------------------------------------------------------- inputs
def _plan(args: argparse.Namespace) -> Plan:
    spec = args.plan
    for name in ("paper", "adaptive"):
        if spec == name or spec.startswith(f"{name}@"):
            if args.step_deg is not None:
                if spec != name:
                    raise InputError(f"--step-deg: give either {name}@S or --step-deg, not both")
                spec = f"{name}@{args.step_deg:g}"
            return _adaptive_options(args, resolve_plan(spec))
    if args.step_deg is not None:
        raise InputError(
            "--step-deg: only for the built-in 'paper' and 'adaptive' plans (a plan file has "
            "its own)"
        )
    return _adaptive_options(args, resolve_plan(spec))


def _adaptive_options(args: argparse.Namespace, plan: Plan) -> Plan:
    """--target, --max-points and --max-minutes applied to an adaptive plan's settings."""
    from dataclasses import replace

    given = {
        k: v
        for k, v in (
            ("target", args.target),
            ("max_points", args.max_points),
            ("max_minutes", args.max_minutes),
        )
        if v is not None
    }
    if not given:
        return plan
    flag = "--" + next(iter(given)).replace("_", "-")
    if plan.adaptive is None:
        raise InputError(f"{flag}: only for an adaptive plan (--plan adaptive)")
    if "target" in given and not 0 < given["target"] < 1:
        raise InputError(f"--target: a fraction of the width in (0, 1), not {given['target']:g}")
    if "max_points" in given and given["max_points"] < 1:
        raise InputError(f"--max-points: must be at least 1, not {given['max_points']}")
    if "max_minutes" in given and not (
        math.isfinite(given["max_minutes"]) and given["max_minutes"] > 0
    ):
        raise InputError(f"--max-minutes: must be a positive number, not {given['max_minutes']:g}")
    return replace(plan, adaptive=replace(plan.adaptive, **given))


def _step(plan: Plan) -> float:
    s = plan.step_deg
    return float(s) if s is not None and math.isfinite(s) else math.nan


def _simulated(
    args: argparse.Namespace, step: float, meta: dict[str, Any] | None = None, session=None
):
    from app.run.factory import build_instrument
    from app.session.sample import resume_sample

    m = meta or {}
    # a resume measures the sample the session stores, never a path it names (issue 27 §6)
    stored = resume_sample(session, args.resume, args.sample) if session is not None else None
    sample_path = args.sample if stored is None else None
    acceptance = step if math.isfinite(step) else 1.0
    zero = m.get("zero_error_deg")
    if args.zero_error is not None:
        zero = {"light": args.zero_error[0], "detector": args.zero_error[1]}
    noise = args.noise if args.noise is not None else m.get("noise_rel")
    if noise is not None and not 0 <= noise < 1:
        raise InputError(f"--noise: must be in [0, 1), not {noise}")
    inst = build_instrument(
        backend="simulated",
        sample=sample_path,
        speed=args.speed or m.get("speed") or "fast",
        noise_rel=noise,
        zero_error_deg=zero,
        acceptance_deg=acceptance,
        seed=args.seed if args.seed is not None else m.get("seed"),
    )
    if stored is not None:
        inst.set_sample(stored.profile)
        inst.sample_name, inst.sample_path = stored.name, None
    return inst, inst.sample_name, inst.session_metadata()


def _hardware(config_path: Path | None, config_text: str = ""):
    from app.instrument import Instrument

    if config_path is not None:
        cfg = load_config(config_path)
    elif config_text:
        cfg = parse_config(config_text, "config stored in the session")
    else:
        raise InputError("--config FILE is required for hardware (or use --simulated)")
    return Instrument(cfg), {"simulated": False, "config_file": str(config_path or "")}


def _confirm_stored_config(config_text: str, session: Path, yes: bool) -> None:
    """A hardware resume never opens endpoints taken silently from a file (issue 15): the
    stored config's devices are printed, and used only with ``--yes``; else one line asks for
    ``--config`` (the operator's) or ``--yes``."""
    from app.instrument import Instrument

    if not config_text:
        raise InputError(f"{session}: no config stored; resume it with --config FILE")
    where = Instrument(parse_config(config_text, f"{session}: stored config")).describe()
    if not yes:
        raise InputError(
            f"{session}: a hardware session resumes with --config FILE (the devices to open), "
            f"or with --yes to open those its stored config names: {where}"
        )
    _say(f"resuming with the config stored in {session}: {where}")


def _show_config_changes(stored_text: str, config: Path, session: Path) -> None:
    """Resuming with the operator's ``--config``: say in which keys it differs from the config
    the session was measured with (the operator's is used)."""
    from app.config import config_differences

    try:
        from app.config import read_config_text

        local = read_config_text(config)
    except (OSError, UnicodeDecodeError, InputError):
        return  # load_config names the problem next
    if not stored_text:
        _say(f"{session} stores no config: resuming with {config}")
        return
    diff = config_differences(stored_text, local)
    if diff:
        _say(f"resuming with {config}; it differs from the config stored in {session} in:")
        for line in diff:
            _say(f"  {line}")
    else:
        _say(f"resuming with {config} (the same as the config stored in {session})")


# ------------------------------------------------------------------------------- the run
def _say(msg: str) -> None:
    print(msg, flush=True)


def _print_dry_run(plan: Plan, inst, skip: frozenset[int]) -> None:
    if plan.adaptive is not None:
        from app.plans.check import check_plan

        a = plan.adaptive
        n = len(check_plan(plan, inst.config.limits()).reachable)
        budget = []
        if a.max_points is not None:
            budget.append(f"at most {a.max_points} points")
        if a.max_minutes is not None:
            budget.append(f"at most {a.max_minutes:g} min")
        _say(
            f"plan '{plan.name}' (adaptive): candidates {len(plan)} points, {n} reachable, "
            f"{len(skip)} already done; stops at a vertex uncertainty of {100 * a.target:g} % "
            f"of the width"
            + (" or " + ", ".join(budget) if budget else "")
            + "; the points and the time depend on the sample (docs/benchmarks.md)"
        )
        return
    d = dry_run(plan, inst.config.limits(), inst.config.motion(), skip=skip)
    _say(f"plan '{plan.name}': {d.summary()}")
    if inst.simulated and inst.options.speed == "fast":
        _say("  (the ETA is instrument time; the fast simulated clock runs it much faster)")
    for p, why in d.unreachable[:5]:
        _say(f"  unreachable #{p.index} ({p.theta_deg:g}, {p.phi_i_deg:g}, {p.phi_r_deg:g}): {why}")
    if len(d.unreachable) > 5:
        _say(f"  ... and {len(d.unreachable) - 5} more unreachable (stored in /entry/plan)")


def _setup_logging(verbose: int = 0) -> None:
    """Driver warnings on stderr (``verbose``: 1 info, 2 debug, which names every retried bus
    transaction); the engine's own lines arrive as log documents (printed by the progress
    consumer), so its logger stays quiet here."""
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.WARNING, format="%(message)s")
    if verbose:
        logging.getLogger("drivers").setLevel(logging.DEBUG if verbose > 1 else logging.INFO)
    logging.getLogger("app.engine").setLevel(logging.CRITICAL)
    logging.getLogger("calibration.convert").setLevel(logging.ERROR)
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)


def run(args: argparse.Namespace) -> int:
    _setup_logging(getattr(args, "verbose", 0))
    lock = _lock_early(args)
    try:
        return _run(args, lock)
    finally:
        if lock is not None:
            lock.release()  # the writer released it already when it took it over


def _lock_early(args: argparse.Namespace):
    """The session's one-writer lock, taken before the file is read or touched, so that a
    session another process writes is refused before anything happens (app/session/lock.py)."""
    from app.session.lock import SessionLock

    target = args.resume if args.resume is not None else args.out
    if target is None or args.dry_run or not Path(target).parent.is_dir():
        return None  # no file yet to guard: the writer locks it when it creates it
    return SessionLock.acquire(target)


def _read_or_recover(path: Path):
    """The session to resume; one a crash left open (flags set, no live writer: we hold its
    lock) is first replaced by its recovered copy, the original kept as SESSION.h5.damaged."""
    from app.commands.recover import recover_in_place
    from app.session import read_session
    from app.session.reader import SessionLeftOpen

    try:
        return read_session(path)
    except SessionLeftOpen:
        report, kept = recover_in_place(path)
        _say(
            f"recovered {report.points} points of a session a crash left open "
            f"(the original kept as {kept})"
        )
        return read_session(path)


def _run(args: argparse.Namespace, lock) -> int:
    from app.run.service import RunRequest

    resumed = args.resume is not None
    session = None
    if resumed:
        if args.out is not None and Path(args.out).resolve() != Path(args.resume).resolve():
            raise InputError("--out: a resumed session is written in place (drop --out)")
        session = _read_or_recover(Path(args.resume))
        plan = parse_plan(session.plan_toml, f"{args.resume} /entry/plan")
        for flag in ("target", "max_points", "max_minutes"):
            if getattr(args, flag) is not None:
                raise InputError(
                    f"--{flag.replace('_', '-')}: a resumed session keeps its plan's settings"
                )
        step = _step(plan)
        meta = dict(session.metadata)
        out = Path(args.resume)
        if meta.get("simulated") and args.config is None:
            inst, _, meta = _simulated(args, step, meta, session)
        else:
            if args.config is None:
                _confirm_stored_config(session.config_toml, args.resume, args.yes)
            else:
                _show_config_changes(session.config_toml, args.config, args.resume)
            inst, meta = _hardware(args.config, session.config_toml)
    else:
        if args.out is None and not args.dry_run:
            raise InputError("--out SESSION.h5 is required")
        if not args.simulated and args.config is None:
            raise InputError("give --simulated, --config FILE or --resume SESSION.h5")
        plan = _plan(args)
        step = _step(plan)
        out = Path(args.out) if args.out else None
        if out is not None and out.exists() and not args.force and not args.dry_run:
            raise InputError(f"{out}: session file exists (resume it, --force, or another name)")
        if args.simulated:
            inst, _, meta = _simulated(args, step)
        else:
            inst, meta = _hardware(args.config)
    writer = None
    planner = None
    try:
        skip = frozenset(int(i) for i in session.completed) if session is not None else frozenset()
        _print_dry_run(plan, inst, skip)
        if args.dry_run:
            return EXIT_OK
        _say(f"connecting: {inst.describe()}")
        inst.connect()
        request = RunRequest(
            plan,
            out,
            calibration="session" if session is not None and session.calibration else "stored",
            resume=session,
            overwrite=args.force,
            metadata={k: v for k, v in meta.items() if k == "config_file"},
            ior=args.ior or str(meta.get("ior", "") if resumed else ""),
            estimate_every=args.estimate_every,
            lock=lock,
        )
        run_ = _prepare(inst, request)
        if run_ is None:
            return EXIT_INTERRUPTED
        writer = run_.writer
        progress = ProgressConsumer(
            eta=lambda: run_.engine.progress().eta_s, enabled=not args.no_progress
        )
        run_.subscribe(progress)
        try:
            status = _run_engine(run_.engine, progress, start=run_.start)
        finally:
            run_.close()
        stop = run_.engine.stop_doc
        planner = run_.planner
    finally:
        inst.close()
    if planner is not None:
        _report_adaptive(planner)
    return _report(stop, status, out, writer)


def _report_adaptive(planner) -> None:
    """Why an adaptive run stopped, its points, and per plane the uncertainty or what it lacks."""
    s = planner.summary()
    n, r = s["points_measured"], s["candidates_reachable"]
    frac = f" ({100 * n / r:.1f} % of the {r} reachable)" if r else ""
    _say(f"adaptive: {s['stop_reason'] or 'not stopped'}; {n} points measured{frac}")
    for t, st in s["planes"].items():
        if st["done"]:
            _say(f"  {st['done']}")
        elif math.isfinite(st["uncertainty"]):
            _say(
                f"  plane {t}: not done, worst vertex uncertainty "
                f"{100 * st['uncertainty']:.2f} % of the width"
            )


def _prepare(inst, request):
    """The run service's preparation with SIGINT/SIGTERM turned into an abort of it (the
    calibration step running ends, lamp off; no other step, no run); None when interrupted."""
    from app.run.procedure import ProcedureAborted, StepHook, signals_abort
    from app.run.service import prepare_run

    hook = request.hook = StepHook("the run's preparation")
    try:
        with signals_abort(hook):
            return prepare_run(inst, request, say=_say)
    except ProcedureAborted:
        print(
            f"microbrdf: {hook.reason} while the run was prepared: lamp off, no run started, "
            "no session written",
            file=sys.stderr,
        )
        return None


def _run_engine(engine, progress: ProgressConsumer, start=None) -> str:
    """Run with SIGINT/SIGTERM turned into an abort at the next point boundary (``start``:
    the prepared run's start, which hands it a stop given while it was prepared)."""
    interrupted = threading.Event()

    def on_signal(signum, _frame):
        if not interrupted.is_set():
            interrupted.set()
            name = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
            engine.abort(f"interrupted ({name})")
            progress.note(f"{name}: stopping at the next point (lamp off, arms parked)")

    in_main = threading.current_thread() is threading.main_thread()
    old = {}
    if in_main:
        for s in (signal.SIGINT, signal.SIGTERM):
            old[s] = signal.signal(s, on_signal)
    try:
        with progress:
            (start or engine.start)()
            while engine.wait(0.2) in ("running", "paused", "aborting", "idle"):
                pass
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return "interrupted" if interrupted.is_set() else engine.state


def _report(stop: StopDoc | None, state: str, out: Path, writer) -> int:
    n = writer.points_written
    if stop is None:
        print(
            f"microbrdf: run ended without a stop document; {out} keeps {n} points", file=sys.stderr
        )
        return EXIT_FAULT
    from app.engine import LAMP_UNKNOWN

    if LAMP_UNKNOWN in stop.reason:
        print(
            f"microbrdf: {stop.reason}: the lamp may still be on, check it by hand; {out} keeps "
            f"{n} points (continue with `microbrdf acquire --resume {out}`)",
            file=sys.stderr,
        )
        return EXIT_LAMP_UNKNOWN
    if stop.exit_status == "success" and state == "interrupted":
        # the signal came after the last point: the plan is complete, but the command was
        # interrupted, and an interrupted run is never reported as a success (issue 27)
        print(
            f"microbrdf: interrupted after the last point: all {stop.points} points measured, "
            f"lamp off; {out} holds {n} points",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    if stop.exit_status == "success":
        _say(f"done: {stop.points} points measured; {out} holds {n} points")
        return EXIT_OK
    if stop.exit_status == "aborted":
        print(
            f"microbrdf: {stop.reason}: lamp off, arms parked; {out} keeps {n} points "
            f"(continue with `microbrdf acquire --resume {out}`)",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    print(
        f"microbrdf: {stop.reason}; stopped safely (lamp off, motion halted); {out} keeps {n} "
        f"points (continue with `microbrdf acquire --resume {out}`)",
        file=sys.stderr,
    )
    return EXIT_FAULT


__all__ = ["DeviceError", "register", "run"]
