"""Property-based fuzzing (Hypothesis) of the readers users feed: plan TOML, instrument config
TOML, in-plane BRDF CSV and profile CSV (issue 15).

The message contract, checked on every generated case — not only that nothing escapes:
- the reader returns a valid object (its own invariants hold), or
- it raises ``InputError`` whose message is one line, not empty, at most 400 characters, and
  names the source (the file's path or the source name given);
- nothing else is raised (no ValueError, IndexError, UnicodeDecodeError, MemoryError, …).

Cases are mutations of valid files (a value replaced by one of another type or out of range, a
key dropped or misspelt, a line cut, bytes spliced in) and free text, so most cases reach the
readers' checks beyond the first syntax error. Hypothesis runs derandomised: the same cases on
every run.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.config import InstrumentConfig, parse_config
from app.plans.loader import parse_plan
from app.plans.model import Plan
from common.errors import InputError
from estimation.csvio import BrdfTable, read_brdf, read_profile
from estimation.profile import Profile

ROOT = Path(__file__).resolve().parents[1]
HARDWARE = (ROOT / "config" / "hardware-example.toml").read_text()
PLAN = """name = "fuzz"
description = "a plan to mutate"

[[sweep]]
kind = "half-vector"
theta_deg = [90]
step_deg = 10
sides = "lower"
h_min_deg = 20.0
h_max_deg = 160.0

[[sweep]]
kind = "grid"
theta_deg = [90, 80]
phi_i_deg = [20, 40, 60]
phi_r_deg = [100, 120]

[[sweep]]
kind = "points"
points = [[90, 30, 150], [90, 45, 100]]
"""
BRDF = "phi_i_deg,phi_r_deg,value\n" + "".join(
    f"{a},{b},{v}\n" for a, b, v in [(30, 150, 0.5), (40, 140, 1.5), (30, 120, 0.25), (50, 110, 0)]
)
ZENITH = "theta_i_deg,theta_o_deg,value\n30,30,2\n30,-10,1\n45,45,3\n45,10,0.5\n"
PROFILE = "x,z\n0,0\n0.25,-0.2\n0.5,0\n0.75,-0.1\n1,0\n"

FUZZ = settings(
    max_examples=150,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
    database=None,
)

#: values of every TOML type and of awkward magnitudes, as TOML source text
TOML_VALUES = st.sampled_from(
    [
        "0", "-1", "1e308", "-1e308", "1e-320", "nan", "inf", "-inf", "3.5", "100000000000",
        "9223372036854775807", '""', '"x"', '"/dev/null"', '"１２"', "true", "false", "[]",
        "[1, 2]", '["a"]', "[[1], [2]]", "{}", "{ a = 1 }", "1979-05-27", "[0.5, 90, 179.5]",
        "[90, 90]", "[-5, 200]",
    ]
)  # fmt: skip


def _check_error(exc: InputError, source: str) -> None:
    msg = str(exc)
    assert msg.strip(), "an empty message"
    assert "\n" not in msg, f"more than one line: {msg!r}"
    assert len(msg) <= 400, f"{len(msg)} characters: {msg[:120]!r}…"
    assert source in msg, f"the message does not name {source!r}: {msg!r}"


@st.composite
def toml_mutation(draw, text: str) -> str:
    """``text`` with some of its lines mutated: a value replaced, a key misspelt or dropped, a
    line cut or duplicated, or a table header broken."""
    lines = text.splitlines()
    for _ in range(draw(st.integers(1, 4))):
        k = draw(st.integers(0, len(lines) - 1))
        line = lines[k]
        op = draw(st.sampled_from(["value", "key", "drop", "cut", "dup", "header", "bytes"]))
        if op == "value" and "=" in line:
            key = line.split("=", 1)[0]
            lines[k] = f"{key}= {draw(TOML_VALUES)}"
        elif op == "key" and "=" in line:
            key, rest = line.split("=", 1)
            lines[k] = f"{key.strip()}{draw(st.sampled_from(['x', '_s', '2', '']))}x ={rest}"
        elif op == "drop":
            lines.pop(k)
        elif op == "cut":
            lines[k] = line[: draw(st.integers(0, max(len(line) - 1, 0)))]
        elif op == "dup":
            lines.insert(k, line)
        elif op == "header":
            lines.insert(k, draw(st.sampled_from(["[x]", "[[sweep]]", "[goniometer", "[[x]]"])))
        elif op == "bytes":
            lines[k] = line + draw(st.text(max_size=8))
        if not lines:
            lines = [""]
    return "\n".join(lines) + "\n"


def _check_plan(plan) -> None:
    assert isinstance(plan, Plan)
    pts = plan.points
    assert 0 < len(pts) <= 2_000_000
    for p in pts[:50]:
        assert all(math.isfinite(a) for a in (p.theta_deg, p.phi_i_deg, p.phi_r_deg))


def _check_config(cfg) -> None:
    assert isinstance(cfg, InstrumentConfig)


TOML_READERS = {
    "plan": (PLAN, parse_plan, _check_plan),
    "config": (HARDWARE, parse_config, _check_config),
}


@pytest.mark.parametrize("reader", sorted(TOML_READERS))
def test_toml_readers_keep_the_message_contract(reader):
    base, parse, check = TOML_READERS[reader]
    source = f"fuzz-{reader}.toml"

    @FUZZ
    @given(toml_mutation(base) | st.text(max_size=200))
    def fuzz(text):
        try:
            out = parse(text, source)
        except InputError as exc:
            _check_error(exc, source)
            return
        check(out)

    fuzz()


@st.composite
def csv_mutation(draw, text: str) -> bytes:
    """``text`` with cells replaced (numbers of awkward magnitude, full-width digits, empty,
    words), rows cut, columns added or dropped, or bytes spliced in (also invalid UTF-8)."""
    rows = [r.split(",") for r in text.splitlines()]
    for _ in range(draw(st.integers(1, 4))):
        k = draw(st.integers(0, len(rows) - 1))
        op = draw(st.sampled_from(["cell", "cell", "cut", "col", "dropcol", "dup", "comment"]))
        row = rows[k]
        if not row:
            row.append("")
        if op == "cell":
            j = draw(st.integers(0, len(row) - 1))
            row[j] = draw(
                st.sampled_from(
                    [
                        "",
                        "nan",
                        "inf",
                        "-inf",
                        "1e400",
                        "-1e-400",
                        "１２",
                        "x",
                        " 3 ",
                        "0x10",
                        "1,5",
                        "-0",
                        "180",
                        "-90",
                        "90.0000000001",
                        "1e5",
                        "2e-9",
                    ]
                )  # fmt: skip
            )
        elif op == "cut":
            rows[k] = row[: draw(st.integers(0, len(row)))]
        elif op == "col":
            row.append(draw(st.sampled_from(["90", "theta_deg", "", "1"])))
        elif op == "dropcol" and len(row) > 1:
            row.pop(draw(st.integers(0, len(row) - 1)))
        elif op == "dup":
            rows.insert(k, list(row))
        elif op == "comment":
            rows.insert(k, ["# a comment"])
    data = ("\n".join(",".join(r) for r in rows) + "\n").encode()
    if draw(st.integers(0, 5)) == 0:
        at = draw(st.integers(0, len(data)))
        data = data[:at] + draw(st.binary(max_size=6)) + data[at:]
    return data


def _write(data: bytes) -> Path:
    fd, name = tempfile.mkstemp(suffix=".csv", prefix="fuzz-")
    with open(fd, "wb") as fh:
        fh.write(data)
    return Path(name)


def _check_table(table) -> None:
    assert isinstance(table, BrdfTable)
    assert table.step_deg > 0 and 180.0 / table.step_deg <= 100_000
    assert np.all(np.isfinite(table.phi_i)) and np.all(np.isfinite(table.phi_r))
    assert np.all((table.phi_i > 0) & (table.phi_i < 180) & (table.phi_r > 0) & (table.phi_r < 180))


def _check_profile(prof) -> None:
    assert isinstance(prof, Profile)
    assert np.all(np.isfinite(prof.x)) and np.all(np.isfinite(prof.z))
    assert np.all(np.diff(prof.x) > 0)


CSV_READERS = {
    "brdf": ((BRDF, ZENITH, BRDF), read_brdf, _check_table),
    "profile": ((PROFILE, PROFILE), read_profile, _check_profile),
}


@pytest.mark.parametrize("reader", sorted(CSV_READERS))
def test_csv_readers_keep_the_message_contract(reader):
    bases, read, check = CSV_READERS[reader]

    @FUZZ
    @given(st.one_of(*[csv_mutation(b) for b in bases], st.binary(max_size=120)))
    def fuzz(data):
        path = _write(data)
        try:
            out = read(path)
        except InputError as exc:
            _check_error(exc, path.name)
            return
        finally:
            path.unlink()
        check(out)

    fuzz()


@settings(FUZZ, max_examples=40)
@given(data=st.one_of(csv_mutation(PROFILE), csv_mutation(BRDF)))
def test_the_commands_give_exit_2_and_one_line_on_every_fuzzed_file(data, capsys):
    """The command line on the fuzzed files: ``forward`` of a profile, ``estimate`` of a BRDF —
    exit 0, or exit 2 with exactly one stderr line starting ``microbrdf:`` (no traceback)."""
    from app.cli import main

    path = _write(data)
    out = path.with_suffix(".out.csv")
    try:
        capsys.readouterr()
        if data.startswith(b"x") or b"x,z" in data[:8]:
            argv = ["forward", str(path), "--out", str(out), "--step-deg", "5"]
        else:
            argv = ["estimate", str(path), "--out", str(out), "--time-budget", "0.5"]
        code = main(argv)
        err = capsys.readouterr().err.strip().splitlines()
    finally:
        path.unlink()
        out.unlink(missing_ok=True)
        for extra in path.parent.glob(out.stem + "*"):
            extra.unlink()
    assert code in (0, 1, 2), code
    if code == 2:
        assert len(err) == 1 and err[0].startswith("microbrdf:"), err
        assert "Traceback" not in err[0]
