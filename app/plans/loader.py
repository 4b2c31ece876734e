"""Plans from TOML files and the built-in plans, validated with messages that name the file, the
key and the problem (:class:`estimation.errors.InputError`).

File format (docs/session-format.md shows it stored in sessions; config/plans/ has examples)::

    name = "coarse"                 # required
    description = "..."             # optional

    [[sweep]]
    kind = "half-vector"            # half-vector | grid | points
    theta_deg = [90.0]              # plane tilts, 0 < theta < 180
    step_deg = 5.0                  # grid step s: phi = s, 2s, … < 180
    sides = "lower"                 # lower (phi_i < phi_r) | upper | both
    h_min_deg = 20.0                # optional half-vector range (inclusive)
    h_max_deg = 160.0

    [[sweep]]
    kind = "grid"
    theta_deg = [60.0, 90.0]
    phi_i_deg = {start = 10.0, stop = 60.0, step = 10.0}   # or a list; stop inclusive
    phi_r_deg = [100.0, 120.0]

    [[sweep]]
    kind = "points"
    points = [[90.0, 30.0, 150.0], [90.0, 45.0, 135.0]]    # (theta, phi_i, phi_r)
"""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from app.plans.model import (
    SIDES,
    AdaptiveSettings,
    GridSweep,
    HalfVectorSweep,
    Plan,
    PointsSweep,
    Sweep,
    adaptive_plan,
    paper_plan,
)
from common.tomlfile import read_toml_text
from estimation.errors import InputError

_PAPER = re.compile(r"^paper(?:@(?P<step>[0-9.]+))?$")
_ADAPTIVE = re.compile(r"^adaptive(?:@(?P<step>[0-9.]+))?$")
#: Built-in plan names: ``paper`` (1° step), ``paper@S`` (step S degrees), ``adaptive`` and
#: ``adaptive@S`` (the adaptive plan on the step-S candidate grid).
BUILTIN_PLANS = ("paper", "adaptive")


def resolve_plan(spec: str) -> Plan:
    """A built-in plan name (``paper``, ``paper@5``) or the path of a plan TOML file."""
    for pattern, build in ((_PAPER, paper_plan), (_ADAPTIVE, adaptive_plan)):
        m = pattern.match(spec)
        if m:
            step = float(m.group("step")) if m.group("step") else 1.0
            if not 0 < step < 90:
                raise InputError(f"plan {spec!r}: step must be between 0 and 90 degrees")
            return build(step)
    return load_plan(spec)


def load_plan(path: str | Path) -> Plan:
    """Read and validate a plan TOML file: a regular file of at most 1 MiB
    (:data:`common.tomlfile.TOML_MAX_BYTES`), read before it is parsed (issue 27)."""
    path = Path(path)
    try:
        text = read_toml_text(path, "plan file (TOML)")
    except FileNotFoundError:
        raise InputError(f"{path}: plan file not found") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, not a plan file") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a plan file (not UTF-8 text)") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read plan file ({exc.strerror or exc})") from None
    return parse_plan(text, source=str(path))


def parse_plan(text: str, source: str = "<plan>") -> Plan:
    """Parse plan TOML ``text``; ``source`` names it in error messages."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{source}: not valid TOML ({exc})") from None
    return plan_from_dict(data, source)


def plan_from_dict(data: dict[str, Any], source: str = "<plan>") -> Plan:
    """Validate the parsed TOML table of a plan."""
    known = {"name", "description", "sweep", "adaptive"}
    _unknown(data, known, source, "")
    name = data.get("name")
    if not isinstance(name, str) or not name.strip():
        raise InputError(f"{source}: key 'name' is required and must be a non-empty string")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise InputError(f"{source}: key 'description' must be a string")
    raw_sweeps = data.get("sweep")
    if not isinstance(raw_sweeps, list) or not raw_sweeps:
        raise InputError(f"{source}: at least one [[sweep]] table is required")
    sweeps: list[Sweep] = []
    for i, raw in enumerate(raw_sweeps):
        where = f"sweep[{i}]"
        if not isinstance(raw, dict):
            raise InputError(f"{source}: {where} must be a table")
        sweeps.append(_sweep(raw, source, where))
    adaptive = None
    if "adaptive" in data:
        adaptive = _adaptive(data["adaptive"], source)
        if not all(isinstance(s, HalfVectorSweep) for s in sweeps):
            raise InputError(
                f"{source}: [adaptive]: the candidate grid must be half-vector sweeps only"
            )
    plan = Plan(
        name=name.strip(), sweeps=tuple(sweeps), description=description, source=source,
        adaptive=adaptive,
    )  # fmt: skip
    if len(plan) == 0:
        raise InputError(f"{source}: the plan has no points")
    return plan


def _sweep(raw: dict[str, Any], source: str, where: str) -> Sweep:
    kind = raw.get("kind")
    if kind == "half-vector":
        _unknown(
            raw, {"kind", "theta_deg", "step_deg", "sides", "h_min_deg", "h_max_deg"}, source, where
        )
        thetas = _thetas(raw, source, where)
        step = _number(raw, "step_deg", source, where, required=True)
        if not 0 < step < 90:
            raise InputError(
                f"{source}: {where}.step_deg must be between 0 and 90 degrees, not {step:g}"
            )
        sides = raw.get("sides", "lower")
        if sides not in SIDES:
            raise InputError(
                f"{source}: {where}.sides must be one of {', '.join(SIDES)}, not {sides!r}"
            )
        h_min = _number(raw, "h_min_deg", source, where, default=0.0)
        h_max = _number(raw, "h_max_deg", source, where, default=180.0)
        if h_min > h_max:
            raise InputError(
                f"{source}: {where}.h_min_deg ({h_min:g}) is above h_max_deg ({h_max:g})"
            )
        n_grid = 180.0 / step  # phi = s, 2s, … < 180; a plane has about n_grid² / 2 pairs
        _check_size(len(thetas) * n_grid * n_grid / (1 if sides == "both" else 2), source, where)
        return HalfVectorSweep(thetas, step, sides, h_min, h_max)
    if kind == "grid":
        _unknown(raw, {"kind", "theta_deg", "phi_i_deg", "phi_r_deg"}, source, where)
        thetas = _thetas(raw, source, where)
        pi, pr = _phis(raw, "phi_i_deg", source, where), _phis(raw, "phi_r_deg", source, where)
        _check_size(len(thetas) * len(pi) * len(pr), source, where)
        return GridSweep(thetas, pi, pr)
    if kind == "points":
        _unknown(raw, {"kind", "points"}, source, where)
        pts = raw.get("points")
        if not isinstance(pts, list) or not pts:
            raise InputError(
                f"{source}: {where}.points must be a non-empty list of "
                f"[theta_deg, phi_i_deg, phi_r_deg]"
            )
        _check_size(len(pts), source, where)
        out = []
        for j, p in enumerate(pts):
            key = f"{where}.points[{j}]"
            if not isinstance(p, list) or len(p) != 3 or not all(_is_num(v) for v in p):
                raise InputError(
                    f"{source}: {key} must be [theta_deg, phi_i_deg, phi_r_deg], not {p!r}"
                )
            t, pi, pr = (float(v) for v in p)
            _check_angle(t, source, f"{key} theta")
            _check_angle(pi, source, f"{key} phi_i")
            _check_angle(pr, source, f"{key} phi_r")
            out.append((t, pi, pr))
        return PointsSweep(tuple(out))
    raise InputError(
        f"{source}: {where}.kind must be 'half-vector', 'grid' or 'points', not {kind!r}"
    )


def _adaptive(raw: Any, source: str) -> AdaptiveSettings:
    """The ``[adaptive]`` table: target, max_points, max_minutes, sweep_every, batch_points."""
    where = "adaptive"
    if not isinstance(raw, dict):
        raise InputError(f"{source}: [adaptive] must be a table")
    _unknown(raw, {"target", "max_points", "max_minutes", "sweep_every", "batch_points"}, source,
             where)  # fmt: skip
    target = _number(raw, "target", source, where, default=0.005)
    if not 0 < target < 1:
        raise InputError(f"{source}: adaptive.target must be a fraction in (0, 1), not {target:g}")
    out: dict[str, Any] = {"target": target}
    for key, lo in (("max_points", 1), ("sweep_every", 1), ("batch_points", 1)):
        if key in raw:
            v = raw[key]
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise InputError(f"{source}: adaptive.{key} must be an integer >= {lo}, not {v!r}")
            out[key] = int(v)
    if "max_minutes" in raw:
        mm = _number(raw, "max_minutes", source, where)
        if not mm > 0:
            raise InputError(f"{source}: adaptive.max_minutes must be positive, not {mm:g}")
        out["max_minutes"] = mm
    return AdaptiveSettings(**out)


def _unknown(raw: dict, known: set[str], source: str, where: str) -> None:
    extra = sorted(set(raw) - known)
    if extra:
        prefix = f"{where}." if where else ""
        raise InputError(
            f"{source}: unknown key '{prefix}{extra[0]}' (expected one of "
            f"{', '.join(sorted(known))})"
        )


#: the most points a plan may hold (a 0.2° paper plan has ~400 000; more is a typo, and its
#: point table alone would not fit in memory)
MAX_PLAN_POINTS = 1_000_000


def _check_size(n: float, source: str, where: str) -> None:
    """Refuse a sweep of more than :data:`MAX_PLAN_POINTS` points before making them."""
    if not n <= MAX_PLAN_POINTS:
        raise InputError(
            f"{source}: {where} would have about {n:.3g} points, more than the "
            f"{MAX_PLAN_POINTS:,} a plan may hold (a coarser step or fewer planes)"
        )


def _is_num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _number(
    raw: dict,
    key: str,
    source: str,
    where: str,
    *,
    required: bool = False,
    default: float = math.nan,
) -> float:
    if key not in raw:
        if required:
            raise InputError(f"{source}: {where}.{key} is required")
        return default
    v = raw[key]
    if not _is_num(v):
        raise InputError(f"{source}: {where}.{key} must be a number, not {v!r}")
    return float(v)


def _check_angle(v: float, source: str, key: str) -> None:
    if not 0.0 < v < 180.0:
        raise InputError(f"{source}: {key} = {v:g} is outside 0 < angle < 180 degrees")


def _thetas(raw: dict, source: str, where: str) -> tuple[float, ...]:
    key = f"{where}.theta_deg"
    v = raw.get("theta_deg", [90.0])
    if _is_num(v):
        v = [v]
    if not isinstance(v, list) or not v or not all(_is_num(x) for x in v):
        raise InputError(f"{source}: {key} must be a non-empty list of degrees, not {v!r}")
    for x in v:
        _check_angle(float(x), source, key)
    if len(set(v)) != len(v):
        raise InputError(f"{source}: {key} lists a theta twice")
    return tuple(float(x) for x in v)


def _phis(raw: dict, key: str, source: str, where: str) -> tuple[float, ...]:
    full = f"{where}.{key}"
    if key not in raw:
        raise InputError(f"{source}: {full} is required")
    v = raw[key]
    if isinstance(v, dict):
        _unknown(v, {"start", "stop", "step"}, source, full)
        missing = [k for k in ("start", "stop", "step") if k not in v]
        if missing:
            raise InputError(
                f"{source}: {full} range needs start, stop and step (missing {missing[0]})"
            )
        if not all(_is_num(v[k]) for k in ("start", "stop", "step")):
            raise InputError(
                f"{source}: {full} start, stop and step must be finite numbers, not {v!r}"
            )
        start, stop, step = (float(v[k]) for k in ("start", "stop", "step"))
        if not step > 0 or stop < start:
            raise InputError(f"{source}: {full} needs step > 0 and stop >= start")
        _check_angle(start, source, full)
        _check_angle(stop, source, full)
        if (stop - start) / step > MAX_PLAN_POINTS:
            raise InputError(
                f"{source}: {full} step {step:g} gives more than {MAX_PLAN_POINTS:,} values"
            )
        n = int(math.floor((stop - start) / step + 1e-9)) + 1
        values = [round(start + k * step, 9) for k in range(n)]
    elif isinstance(v, list) and v and all(_is_num(x) for x in v):
        values = [float(x) for x in v]
    else:
        raise InputError(
            f"{source}: {full} must be a list of degrees or {{start, stop, step}}, not {v!r}"
        )
    for x in values:
        _check_angle(x, source, full)
    if len(set(values)) != len(values):
        raise InputError(f"{source}: {full} lists a value twice")
    return tuple(float(x) for x in np.asarray(values, dtype=float))
