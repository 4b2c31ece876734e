"""Issue 27 §7-8: one number parser (ASCII only, finite, within range) for the command line and
the readers, every listed option's range checked, and Ctrl-C clean at every moment.

Property-based (Hypothesis) for the parser and for the agreement between the command line and
the CSV reader; the real command line in subprocesses for the listed inputs and the signals.
"""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.numbers import (
    _FLOAT,
    _INT,
    NumberError,
    parse_float,
    parse_int,
    to_float,
    to_int,
)
from tests.cli_run import cli_env, run_cli

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "config" / "examples" / "v-groove.csv"

#: Unicode decimal digits that are not ASCII: float() and int() take every one of them
UNICODE_DIGITS = st.characters(categories=["Nd"]).filter(lambda c: not c.isascii())


# ------------------------------------------------------------------ the parser, by property
@given(st.from_regex(_FLOAT, fullmatch=True))
def test_every_number_of_the_grammar_parses_as_float_does(text):
    assert to_float(text) == float(text) or math.isnan(float(text))


@given(st.floats(allow_nan=False, allow_infinity=False))
def test_every_finite_float_round_trips_through_repr(x):
    assert parse_float(repr(x)) == x


@given(st.text(min_size=0, max_size=12), UNICODE_DIGITS, st.text(max_size=12))
def test_a_unicode_digit_anywhere_is_refused(before, digit, after):
    text = before + digit + after
    with pytest.raises(NumberError):
        to_float(text)
    with pytest.raises(NumberError):
        to_int(text)


@given(st.integers(min_value=0, max_value=10**6), st.integers(min_value=0, max_value=10**6))
def test_digit_group_underscores_are_refused(a, b):
    with pytest.raises(NumberError):
        to_float(f"{a}_{b}")
    with pytest.raises(NumberError):
        to_int(f"{a}_{b}")


@given(st.from_regex(_INT, fullmatch=True).filter(lambda t: len(t) < 90))
def test_every_integer_of_the_grammar_parses_as_int_does(text):
    assert to_int(text) == int(text)


@given(
    st.floats(allow_nan=False, allow_infinity=False, width=32),
    st.floats(allow_nan=False, allow_infinity=False, width=32),
    st.floats(allow_nan=False, allow_infinity=False, width=32),
)
def test_the_range_is_inclusive_and_exact(x, a, b):
    lo, hi = min(a, b), max(a, b)
    if lo <= x <= hi:
        assert parse_float(repr(x), lo, hi) == x
    else:
        with pytest.raises(NumberError, match="must be"):
            parse_float(repr(x), lo, hi)


@pytest.mark.parametrize("text", ["nan", "inf", "-inf", "Infinity", "NaN"])
def test_non_finite_numbers_are_refused_by_the_range_parser(text):
    with pytest.raises(NumberError, match="not a finite number"):
        parse_float(text)


@given(st.integers(min_value=-(10**30), max_value=10**30))
def test_int_range(n):
    if 1 <= n <= 1000:
        assert parse_int(str(n), 1, 1000) == n
    else:
        with pytest.raises(NumberError, match="must be"):
            parse_int(str(n), 1, 1000)


# ------------------------------------------------------------------ one parser, two doors
_WORDS = st.one_of(
    st.from_regex(_FLOAT, fullmatch=True),
    st.text(alphabet=st.sampled_from("0123456789.eE+-_ １٣"), min_size=1, max_size=8),
    st.builds(lambda a, d: a + d, st.from_regex(r"[0-9]{1,3}", fullmatch=True), UNICODE_DIGITS),
)


@settings(max_examples=150, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(_WORDS)
def test_the_command_line_and_the_csv_reader_accept_the_same_numbers(tmp_path, word):
    """For any word: `forward --step-deg WORD` gets past the parser exactly when a profile CSV
    with WORD as a coordinate gets past the reader's number check."""
    from app.cli import UsageError, build_parser
    from estimation.csvio import read_profile
    from estimation.errors import InputError

    try:
        build_parser().parse_args(["forward", "p.csv", "--out", "o.csv", "--step-deg", word])
        cli_ok = True
    except UsageError as exc:
        assert "--step-deg" in str(exc) and "\n" not in str(exc)
        cli_ok = False
    if word.strip(" ") != word or word.startswith("-") and not cli_ok:
        return  # argparse's own reading of a leading '-' (an option) is not the parser's
    p = tmp_path / "p.csv"
    p.write_text(f"x,z\n0,0\n1,{word}\n", encoding="utf-8")
    try:
        read_profile(p)
        csv_ok = True
    except InputError as exc:
        csv_ok = "is not a number" not in str(exc)  # other checks (finite) come after
        assert "\n" not in str(exc)
    assert cli_ok == csv_ok, word


# ------------------------------------------------------------------ the listed inputs
_env = cli_env


def cli(cwd: Path, *argv: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return run_cli(cwd, *argv, timeout=timeout)


BAD = {
    "experiment --sections 1e12": (["experiment", "--sections", "1000000000000"], "--sections"),
    "experiment --seed -1": (["experiment", "--seed", "-1"], "--seed"),
    "experiment --scheduler not a url": (["experiment", "--scheduler", "not a url"], "--scheduler"),
    "experiment --noise nan 0": (["experiment", "--noise", "nan", "0"], "--noise"),
    "experiment --noise -1 0": (["experiment", "--noise", "-1", "0"], "--noise"),
    "experiment --noise 0 inf": (["experiment", "--noise", "0", "inf"], "--noise"),
    "experiment --jobs 0": (["experiment", "--jobs", "0"], "--jobs"),
    "experiment --jobs -3": (["experiment", "--jobs", "-3"], "--jobs"),
    "experiment --time-budget 0": (["experiment", "--time-budget", "0"], "--time-budget"),
    "replay --rate 1e-300": (["replay", "{session}", "--rate", "1e-300"], "--rate"),
    "replay --rate 1e300": (["replay", "{session}", "--rate", "1e300"], "--rate"),
    "replay --rate nan": (["replay", "{session}", "--rate", "nan"], "--rate"),
    "forward --step-deg full-width": (["forward", "{profile}", "--out", "o.csv", "--step-deg",
                                       "１0"], "--step-deg"),
    "acquire --max-points full-width": (["acquire", "--simulated", "--plan", "adaptive",
                                         "--max-points", "１0", "--out", "s.h5"], "--max-points"),
    "experiment --noise full-width": (["experiment", "--noise", "０.1", "0"], "--noise"),
    "estimate --time-budget full-width": (["estimate", "{brdf}", "--out", "o.csv",
                                           "--time-budget", "２"], "--time-budget"),
    "estimate --max-facets full-width": (["estimate", "{brdf}", "--out", "o.csv",
                                          "--max-facets", "１0"], "--max-facets"),
    "estimate --noise inf": (["estimate", "{brdf}", "--out", "o.csv", "--noise", "inf", "0"],
                             "--noise"),
    "forward3d --theta-deg full-width": (["forward3d", "h.npy", "--out", "o.csv",
                                          "--theta-deg", "９0"], "--theta-deg"),
    "replay --rate full-width": (["replay", "{session}", "--rate", "２"], "--rate"),
    "convert --scale full-width": (["convert", "{brdf}", "--out", "o.csv", "--scale", "２"],
                                   "--scale"),
    "convert --scale underscore": (["convert", "{brdf}", "--out", "o.csv", "--scale", "1_0"],
                                   "--scale"),
    "batch --workers 0": (["batch", "estimate", "{brdf}", "--out", "res", "--workers", "0"],
                          "--workers"),
    "batch --scheduler bad": (["batch", "estimate", "{brdf}", "--out", "res", "--scheduler",
                               "tcp://nohostport"], "--scheduler"),
}  # fmt: skip


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, str]:
    d = tmp_path_factory.mktemp("files")
    r = cli(d, "forward", str(EXAMPLE), "--out", "b.csv", "--step-deg", "10")
    assert r.returncode == 0, r.stderr
    r = cli(d, "acquire", "--simulated", "--step-deg", "30", "--yes", "--sample",
            str(ROOT / "tests/app/data/two-facets.csv"), "--out", "s.h5")  # fmt: skip
    assert r.returncode == 0, r.stderr
    return {"profile": str(EXAMPLE), "brdf": str(d / "b.csv"), "session": str(d / "s.h5")}


@pytest.mark.parametrize("name", list(BAD))
def test_each_listed_input_is_one_line_and_exit_2(tmp_path, files, name):
    import numpy as np

    argv, option = BAD[name]
    np.save(tmp_path / "h.npy", np.zeros((3, 3)))
    r = cli(tmp_path, *[w.format(**files) for w in argv], timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and lines[0].startswith("microbrdf"), r.stderr
    assert option in lines[0] and "Traceback" not in r.stderr
    assert not (tmp_path / "o.csv").exists() and not (tmp_path / "s.h5").exists()
    assert r.stdout == ""  # refused before any work


# ------------------------------------------------------------------ Ctrl-C at every moment
def _started(proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    """Wait until ``proc`` runs the command line's own code: numpy's library is mapped (the
    command line's first imports load it; before them is the interpreter's own start-up, whose
    Ctrl-C is CPython's to report)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end and proc.poll() is None:
        try:
            if "numpy" in Path(f"/proc/{proc.pid}/maps").read_text():
                return
        except OSError:
            pass
        time.sleep(0.002)
    raise AssertionError("the command line did not start")


@pytest.mark.parametrize("delay", [0.0, 0.02, 0.05, 0.1, 0.2, 0.35, 0.5, 0.7, 1.0, 1.5, 2.5])
def test_ctrl_c_during_start_up_is_one_line_and_130(tmp_path, delay):
    """At every moment of the imports (about 1.5 s) and once the sections run."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "experiment", "--sections", "100000", "--step-deg", "5"],
        cwd=tmp_path, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        _started(proc)
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        _out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    lines = err.strip().splitlines()
    assert lines[-1] == "microbrdf: interrupted", err
    # CPython loses an interrupt raised inside an import lock's weakref callback and reports it
    # as "Exception ignored" (tests/test_issue27_sigint_early.py); the next one is the clean line
    lost = err.startswith("Exception ignored in: <function _get_module_lock")
    assert len(lines) == 1 or lost, err


def test_an_interrupt_after_the_last_point_is_not_reported_as_success(tmp_path, capsys):
    """The engine stored every point and closed the session with "success", but the signal
    came first: the command says so and exits 130 (app/commands/acquire.py _report)."""
    from types import SimpleNamespace

    from app.commands.acquire import _report
    from app.documents import StopDoc

    stop = StopDoc(uid="u", seq=9, time=0.0, exit_status="success", points=12)
    writer = SimpleNamespace(points_written=12)
    assert _report(stop, "interrupted", tmp_path / "s.h5", writer) == 130
    err = capsys.readouterr()
    assert "success" not in err.out + err.err and "done:" not in err.out
    assert "interrupted after the last point" in err.err and "12 points" in err.err
    assert _report(stop, "done", tmp_path / "s.h5", writer) == 0  # the uninterrupted run
