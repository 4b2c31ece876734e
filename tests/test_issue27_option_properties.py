"""Issue 27 §7-8, by property: every number option of every command (found by walking the
parser, so a new option is covered without an edit here) refuses a word with a non-ASCII digit,
and every float option refuses nan and ±inf, each in one line naming the option, exit 2, before
any work (nothing written, nothing on stdout).

The grammar (common/numbers.py) has its own properties in test_issue27_numbers_signals.py; here
it is the command line as a whole: the parser for the digits (Hypothesis, in process), the real
program for the values each command checks itself (one subprocess per option and value).
"""

from __future__ import annotations

import argparse
import subprocess
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from app.cli import UsageError, build_parser
from common.numbers import ascii_float, ascii_int
from tests.cli_run import ROOT, run_cli

EXAMPLE = ROOT / "config" / "examples" / "v-groove.csv"
SAMPLE = ROOT / "tests" / "app" / "data" / "two-facets.csv"


def _number_options() -> list[tuple[tuple[str, ...], str, str, object]]:
    """(command words, option, "float"|"int", nargs) of every number option."""
    found = []

    def walk(words: tuple[str, ...], parser: argparse.ArgumentParser) -> None:
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sub in a.choices.items():
                    walk((*words, name), sub)
            elif a.type in (ascii_float, ascii_int) and a.option_strings:
                kind = "float" if a.type is ascii_float else "int"
                found.append((words, a.option_strings[-1], kind, a.nargs))
            elif a.option_strings and getattr(a.type, "__module__", "") == "common.numbers":
                # common.numbers.float_arg / int_arg: the one parser, with a range
                kind = "float" if a.type.__name__ == "float" else "int"
                found.append((words, a.option_strings[-1], kind, a.nargs))

    walk((), build_parser())
    return found


OPTIONS = _number_options()
#: the rest of a valid command line for each command (files made by the ``inputs`` fixture)
BASE = {
    ("acquire",): ["--simulated", "--plan", "adaptive", "--out", "{w}/o.h5", "--yes",
                   "--no-progress"],
    ("batch", "estimate"): ["{brdf}", "--out", "{w}/res", "--no-progress"],
    ("calibrate",): ["dark", "--simulated", "--store", "{w}/store", "--yes"],
    ("convert",): ["{brdf}", "--out", "{w}/o.csv"],
    ("estimate",): ["{brdf}", "--out", "{w}/o.csv"],
    ("experiment",): [],
    ("forward",): ["{profile}", "--out", "{w}/o.csv"],
    ("forward3d",): ["{npy}", "--out", "{w}/o.csv"],
    ("replay",): ["{session}", "--no-estimate"],
    ("sim", "serve"): ["--ready-file", "{w}/ready.json"],
}  # fmt: skip
#: options that take more than one number: the others given valid values
FILL = {"--noise": ["0"], "--zero-error": ["0"], "--theta-deg": []}
#: what is not run here, and why
NOT_RUN = {("gui",): "opens a window (its --timeout is checked by the GUI tests)"}


def test_every_command_with_a_number_option_is_covered():
    commands = {words for words, *_ in OPTIONS}
    assert commands <= set(BASE) | set(NOT_RUN), commands - set(BASE) - set(NOT_RUN)
    assert len(OPTIONS) > 25


def _argv(words, option, value, nargs, base=()) -> list[str]:
    """The command line with ``option value`` (and the option's other numbers valid) after
    ``base`` (the command's other arguments)."""
    rest = FILL.get(option, []) if nargs not in (None, "?") else []
    argv = [*words, *base, option, value, *rest]
    if option == "--theta-deg":
        argv += ["--step-deg", "10"]
    if words == ("forward3d",) and option != "--theta-deg":
        argv += ["--theta-deg", "90"]
    return argv


# ------------------------------------------------------------------ the parser, by property
UNICODE_DIGITS = st.characters(categories=["Nd"]).filter(lambda c: not c.isascii())
_words = st.builds(
    lambda a, d, b: a + d + b,
    st.from_regex(r"[0-9]{0,3}", fullmatch=True),
    UNICODE_DIGITS,
    st.from_regex(r"[0-9]{0,2}", fullmatch=True),
)


@given(st.sampled_from([o for o in OPTIONS if o[0] not in NOT_RUN]), _words)
def test_a_non_ascii_digit_is_refused_by_every_number_option(option, word):
    words, name, _kind, nargs = option
    argv = _argv(words, name, word, nargs)
    with pytest.raises(UsageError) as exc:
        build_parser().parse_args(argv)
    text = str(exc.value)
    assert name in text and "\n" not in text, text
    assert text.startswith("microbrdf"), text


# ------------------------------------------------------------------ the program, per option
@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict[str, str]:
    import numpy as np

    d = tmp_path_factory.mktemp("inputs")
    r = run_cli(d, "forward", str(EXAMPLE), "--out", "b.csv", "--step-deg", "10")
    assert r.returncode == 0, r.stderr
    r = run_cli(d, "acquire", "--simulated", "--step-deg", "30", "--yes", "--no-progress",
                "--sample", str(SAMPLE), "--out", "s.h5")  # fmt: skip
    assert r.returncode == 0, r.stderr
    np.save(d / "h.npy", np.zeros((3, 3)))
    return {"profile": str(EXAMPLE), "brdf": str(d / "b.csv"), "session": str(d / "s.h5"),
            "npy": str(d / "h.npy")}  # fmt: skip


#: what these tests found and the commands (not this test's files) do not do yet: (command,
#: option) -> (how it fails, for which values); strict: once fixed, the entry must go
NI = ("nan", "inf")
KNOWN: dict = {}  # every gap these tests found is closed (session 12)


def _case(words, name, value, nargs):
    gap, values = KNOWN.get((" ".join(words), name), ("", ()))
    marks = [pytest.mark.xfail(reason=gap, strict=True)] if value in values else []
    return pytest.param(words, name, value, nargs, id=f"{' '.join(words)} {name} {value}",
                        marks=marks)  # fmt: skip


CASES = [
    _case(words, name, value, nargs)
    for words, name, kind, nargs in OPTIONS
    if words not in NOT_RUN and kind == "float"
    for value in ("nan", "inf", "-inf")
]


@pytest.mark.parametrize(("words", "name", "value", "nargs"), CASES)
def test_nan_and_infinity_are_refused_by_every_float_option(
    tmp_path, inputs, words, name, value, nargs
):
    work = tmp_path / "w"
    work.mkdir()
    argv = _argv(words, name, value, nargs, BASE[words])
    argv = [a.format(w=work, **inputs) for a in argv]
    try:
        r = run_cli(tmp_path, *argv, timeout=30)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{' '.join(argv)}: still running after 30 s (accepted {value})")
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, f"rc {r.returncode}: {r.stderr[-500:]}"
    assert len(lines) == 1 and lines[0].startswith("microbrdf"), r.stderr
    assert name in lines[0] and "Traceback" not in r.stderr, lines[0]
    assert r.stdout == "", r.stdout  # refused before any work
    assert list(Path(work).iterdir()) == []
