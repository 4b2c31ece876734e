"""Interchange files (docs/conventions.md §4): profile CSV / plain text, in-plane BRDF CSV.

Readers check everything and raise :class:`InputError` with one line naming the file, the line and
what is wrong. Missing grid points are absent rows; an empty or NaN value is a failed sample and is
kept as NaN (not bad input).
"""

from __future__ import annotations

import csv
import io
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common import files
from common.numbers import NumberError, to_float
from estimation.errors import InputError
from estimation.grid import GRID_TOL, MAX_GRID
from estimation.profile import Profile

_PERIODIC = re.compile(r"^#\s*periodic\s*(?:[:=]\s*(\w+))?\s*$", re.IGNORECASE)
_TRUE = {"", "true", "yes", "1", "on"}
#: Largest |value| accepted in a BRDF file: beyond it the estimator's sums overflow.
MAX_VALUE = 1e150
#: the largest |value| must reach this: below it (denormal range) ratios under- and overflow
MIN_TOP_VALUE = 1e-150
#: Signed-zenith column pairs accepted instead of phi_i_deg,phi_r_deg (docs/conventions.md §3).
_ZENITH_PAIRS = (("theta_i_deg", "theta_o_deg"), ("theta_i_deg", "theta_r_deg"))
#: What a profile file may hold (issue 27: bounded reads, checked before parsing): far more
#: vertices than `forward` takes (MAX_FACET_DIRECTIONS over the coarsest grid), at ~40 bytes each
PROFILE_MAX_LINES = 1_000_000
PROFILE_MAX_BYTES = 64 * files.MiB
#: What a BRDF CSV may hold: a full grid at the finest step (MAX_GRID² rows) and then some,
#: at ~50 bytes a row
BRDF_MAX_LINES = 4_000_000
BRDF_MAX_BYTES = 256 * files.MiB


def _zenith_columns(header: list[str]) -> tuple[str, str] | None:
    if "phi_i_deg" in header:
        return None
    for pair in _ZENITH_PAIRS:
        if all(c in header for c in pair):
            return pair
    return None


def read_text(
    path: Path,
    max_bytes: int = PROFILE_MAX_BYTES,
    max_lines: int = PROFILE_MAX_LINES,
    what: str = "profile file",
) -> str:
    """The file's text: a regular file within the byte and line limits (common/files.py), UTF-8
    (a BOM allowed); InputError naming the file otherwise."""
    try:
        data = files.read_bytes(path, max_bytes, what)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, not a file") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot be read ({exc.strerror})") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(f"{path}: is not a text file (not UTF-8)") from None
    del data
    files.check_lines(path, text, max_lines, what)
    return text


def _number(cell: str, path: Path, line: int, name: str) -> float:
    text = cell.strip()
    if text == "":
        raise InputError(f"{path}: line {line}: {name} is empty")
    try:
        # the one number grammar of the command line and the readers (common/numbers.py):
        # ASCII only (float() takes '１' and other Unicode digits, and '1_0')
        return to_float(text)
    except NumberError:
        raise InputError(f"{path}: line {line}: {name} is not a number ({text!r})") from None


def read_profile(path: str | Path, periodic: bool | None = None) -> Profile:
    """Read a profile: CSV with header ``x,z`` (``#`` comments; ``# periodic`` declares one
    period of an infinite repetition) or plain two-column whitespace-separated text (x z).

    ``periodic`` overrides the file's declaration when not None.
    """
    path = Path(path)
    text = read_text(path)
    declared = False
    rows: list[tuple[int, list[str]]] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            m = _PERIODIC.match(line)
            if m:
                declared = (m.group(1) or "").lower() in _TRUE
            continue
        rows.append((number, line))
    if not rows:
        raise InputError(f"{path}: the file holds no vertices")
    first_line, first = rows[0]
    is_csv = "," in first or first.lower().replace(" ", "") in ("x,z", "xz")
    if is_csv:
        header = [c.strip().lower() for c in first.split(",")]
        if header[:1] and not _is_number(header[0]):
            missing = [c for c in ("x", "z") if c not in header]
            if missing:
                raise InputError(
                    f"{path}: line {first_line}: the header has no column {missing[0]!r} "
                    f"(expected 'x,z', got {first!r})"
                )
            ix, iz = header.index("x"), header.index("z")
            body = rows[1:]
        else:
            ix, iz, body = 0, 1, rows
        width = max(ix, iz) + 1
        split = [(n, [c for c in next(csv.reader(io.StringIO(r)))]) for n, r in body]
    else:
        ix, iz, width = 0, 1, 2
        split = [(n, r.split()) for n, r in rows]
    xs, zs = [], []
    for n, cells in split:
        if len(cells) < width:
            raise InputError(f"{path}: line {n}: expected 2 columns (x and z), found {len(cells)}")
        x = _number(cells[ix], path, n, "x")
        z = _number(cells[iz], path, n, "z")
        for name, v in (("x", x), ("z", z)):
            if not math.isfinite(v):
                raise InputError(f"{path}: line {n}: {name} is not finite ({v})")
        if xs and x <= xs[-1]:
            raise InputError(
                f"{path}: line {n}: x must increase strictly ({x:g} follows {xs[-1]:g})"
            )
        xs.append(x)
        zs.append(z)
    if len(xs) < 2:
        raise InputError(f"{path}: a profile needs at least two vertices, found {len(xs)}")
    use_periodic = declared if periodic is None else periodic
    try:
        return Profile(np.array(xs), np.array(zs), periodic=use_periodic)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None


_META = re.compile(r"^#\s*([A-Za-z_][\w-]*)\s*:\s*(.*?)\s*$")


def read_profile_comments(path: str | Path) -> dict[str, str]:
    """The ``# key: value`` comment lines of a profile file (what `estimate` writes there: the
    quantity, the refractive index, the diffuse albedo, the fitted scale), keys lower-cased."""
    out: dict[str, str] = {}
    for raw in read_text(Path(path)).splitlines():
        m = _META.match(raw.strip())
        if m:
            out[m.group(1).lower()] = m.group(2)
    return out


def _is_number(text: str) -> bool:
    try:
        to_float(text)
    except NumberError:
        return False
    return True


def write_profile(path: str | Path, profile: Profile, comments: list[str] | None = None) -> None:
    """Write a profile CSV (header ``x,z``; ``# periodic`` if periodic), full float precision."""
    lines = [f"# {c}" for c in (comments or [])]
    if profile.periodic:
        lines.append("# periodic")
    lines.append("x,z")
    lines += [f"{x:.17g},{z:.17g}" for x, z in zip(profile.x, profile.z, strict=True)]
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


@dataclass(frozen=True)
class BrdfTable:
    """An in-plane BRDF (or V) sampled on a grid; one row per attempted sample.

    ``value`` is NaN where a sample was attempted and failed. Angles in degrees.
    """

    phi_i: np.ndarray
    phi_r: np.ndarray
    value: np.ndarray
    theta: np.ndarray
    step_deg: float
    source: str = ""

    @property
    def planes(self) -> np.ndarray:
        return np.unique(self.theta)

    def plane(self, theta_deg: float) -> BrdfTable:
        keep = np.abs(self.theta - theta_deg) < 1e-9
        return BrdfTable(
            self.phi_i[keep],
            self.phi_r[keep],
            self.value[keep],
            self.theta[keep],
            self.step_deg,
            self.source,
        )

    def to_grid(self) -> np.ndarray:
        """A (G, G) array indexed [phi_i, phi_r] on the step's grid; NaN where not measured
        (absent rows and failed samples alike). One plane only."""
        g = int(round(180.0 / self.step_deg)) - 1
        out = np.full((g, g), np.nan)
        i = np.rint(self.phi_i / self.step_deg).astype(int) - 1
        j = np.rint(self.phi_r / self.step_deg).astype(int) - 1
        out[i, j] = self.value
        return out


def write_brdf(path: str | Path, phi_deg: np.ndarray, grid: np.ndarray, theta_deg=None) -> None:
    """Write a (G, G) grid as the in-plane BRDF CSV, every grid pair a row, full precision.
    NaN values are written as empty cells (failed samples)."""
    pi, pr = np.meshgrid(phi_deg, phi_deg, indexing="ij")
    out = io.StringIO()
    if theta_deg is None:
        out.write("phi_i_deg,phi_r_deg,value\n")
        for a, b, v in zip(pi.ravel(), pr.ravel(), grid.ravel(), strict=True):
            out.write(f"{a:.12g},{b:.12g},{'' if np.isnan(v) else format(v, '.17g')}\n")
    else:
        out.write("phi_i_deg,phi_r_deg,value,theta_deg\n")
        for a, b, v in zip(pi.ravel(), pr.ravel(), grid.ravel(), strict=True):
            cell = "" if np.isnan(v) else format(v, ".17g")
            out.write(f"{a:.12g},{b:.12g},{cell},{theta_deg:.12g}\n")
    Path(path).write_text(out.getvalue(), encoding="utf-8")


def read_brdf(path: str | Path, *, allow_negative_fraction: float = 0.01) -> BrdfTable:
    """Read an in-plane BRDF CSV (header ``phi_i_deg,phi_r_deg,value[,theta_deg]``).

    Checks: a header with the required columns; numeric, finite angles with 0 < phi < 180 and
    0 < theta < 180; one grid step shared by all planes that divides 180, with every angle on it;
    no duplicate samples; values finite or empty/NaN (a failed sample); not all zero; negative
    values only within the noise (no lower than ``allow_negative_fraction`` × the largest value).
    """
    path = Path(path)
    text = read_text(path, BRDF_MAX_BYTES, BRDF_MAX_LINES, "BRDF file")
    lines = [(n, raw) for n, raw in enumerate(text.splitlines(), 1) if raw.strip()]
    lines = [(n, raw) for n, raw in lines if not raw.lstrip().startswith("#")]
    if not lines:
        raise InputError(f"{path}: the file is empty")
    hn, hline = lines[0]
    header = [c.strip().lower() for c in next(csv.reader(io.StringIO(hline)))]
    zenith = _zenith_columns(header)
    names = ("phi_i_deg", "phi_r_deg") if zenith is None else zenith
    for col in (*names, "value"):
        if col not in header:
            raise InputError(
                f"{path}: line {hn}: the header has no column {col!r} (expected "
                "phi_i_deg,phi_r_deg,value or theta_i_deg,theta_o_deg,value)"
            )
    ci, cr, cv = header.index(names[0]), header.index(names[1]), header.index("value")
    ct = header.index("theta_deg") if "theta_deg" in header else None
    if len(lines) == 1:
        raise InputError(f"{path}: the file has a header but no samples")
    pis, prs, vals, ths, line_no = [], [], [], [], []
    for n, raw in lines[1:]:
        cells = next(csv.reader(io.StringIO(raw)))
        need = max(ci, cr, cv, ct if ct is not None else 0) + 1
        if len(cells) < need:
            raise InputError(f"{path}: line {n}: expected {need} columns, found {len(cells)}")
        a = _number(cells[ci], path, n, names[0])
        b = _number(cells[cr], path, n, names[1])
        if zenith is not None:
            for name, z in ((names[0], a), (names[1], b)):
                if not (-90 < z < 90):
                    raise InputError(f"{path}: line {n}: {name} = {z:g} is outside -90..90 (open)")
            a, b = 90.0 + a, 90.0 - b  # docs/conventions.md §3: signed zenith angles
        t = _number(cells[ct], path, n, "theta_deg") if ct is not None else 90.0
        for name, ang, lo, hi in (("phi_i_deg", a, 0, 180), ("phi_r_deg", b, 0, 180)):
            if not (lo < ang < hi):
                raise InputError(f"{path}: line {n}: {name} = {ang:g} is outside 0..180 (open)")
        if not (0 < t < 180):
            raise InputError(f"{path}: line {n}: theta_deg = {t:g} is outside 0..180 (open)")
        vtext = cells[cv].strip()
        if vtext == "" or vtext.lower() == "nan":
            v = math.nan
        else:
            v = _number(vtext, path, n, "value")
            if not math.isfinite(v):
                raise InputError(f"{path}: line {n}: value is not finite ({vtext})")
            if abs(v) > MAX_VALUE:
                raise InputError(
                    f"{path}: line {n}: value {v:g} is out of range (|value| <= {MAX_VALUE:g})"
                )
        pis.append(a)
        prs.append(b)
        vals.append(v)
        ths.append(t)
        line_no.append(n)
    phi_i, phi_r = np.array(pis), np.array(prs)
    value, theta = np.array(vals), np.array(ths)
    line_no = np.array(line_no)
    step = _common_step(path, phi_i, phi_r, theta, line_no)
    key = (
        np.rint(theta * 1e6).astype(np.int64) * 10**8
        + np.rint(phi_i / step).astype(np.int64) * 10**4
        + np.rint(phi_r / step).astype(np.int64)
    )
    order = np.argsort(key, kind="stable")
    dup = np.flatnonzero(np.diff(key[order]) == 0)
    if dup.size:
        a, b = line_no[order[dup[0]]], line_no[order[dup[0] + 1]]
        raise InputError(f"{path}: line {b}: duplicate sample (same angles as line {a})")
    finite = value[np.isfinite(value)]
    if finite.size == 0:
        raise InputError(f"{path}: no sample has a value (all are empty or NaN)")
    top = float(np.max(np.abs(finite)))
    if top == 0:
        raise InputError(f"{path}: every value is zero")
    if top < MIN_TOP_VALUE:  # all denormal-small: ratios and squares underflow to 0 or inf
        raise InputError(
            f"{path}: every value is below {MIN_TOP_VALUE:g} in magnitude (largest {top:g}); "
            "scale the data (e.g. `convert --scale`)"
        )
    low = np.flatnonzero(value < -allow_negative_fraction * max(float(finite.max()), 0.0))
    if low.size or finite.max() <= 0:
        k = low[0] if low.size else int(np.argmin(value))
        raise InputError(
            f"{path}: line {line_no[k]}: value {value[k]:g} is negative beyond the noise "
            f"(largest value {finite.max():g})"
        )
    return BrdfTable(phi_i, phi_r, value, theta, step, str(path))


def _common_step(path, phi_i, phi_r, theta, line_no) -> float:
    """The coarsest grid step s = 180°/n that holds every angle of every plane (any subset of
    the grid may be measured: a handful of incidence angles, one side only, gaps)."""
    phis = np.unique(np.concatenate([phi_i, phi_r]))
    if phis.size < 2:
        raise InputError(f"{path}: fewer than two distinct angles")
    d = float(np.min(np.diff(phis)))
    if d < 180.0 / (MAX_GRID + 1) * (1 - GRID_TOL):
        raise InputError(
            f"{path}: angles {d:g}° apart: finer than the finest grid step supported "
            f"({180.0 / (MAX_GRID + 1):g}°, {MAX_GRID} grid angles)"
        )
    n0 = max(2, int(np.floor(180.0 / d * (1 + GRID_TOL))))
    for n in range(n0, MAX_GRID + 2):
        q = phis * n / 180.0
        if np.all(np.abs(q - np.rint(q)) <= GRID_TOL * np.maximum(1.0, q)):
            break
    else:
        q = phis * n0 / 180.0
        bad = phis[int(np.argmax(np.abs(q - np.rint(q))))]
        rows = np.flatnonzero((phi_i == bad) | (phi_r == bad))
        raise InputError(
            f"{path}: line {line_no[rows[0]]}: angle {bad:g} is on no grid step that divides "
            f"180° together with the other angles (the closest are {d:g}° apart)"
        )
    return 180.0 / n
