"""One number parser for the command line and the readers (issue 27).

Python's ``float`` and ``int`` take far more than a number as people write it in a file or on a
command line: full-width and other Unicode digits (``float("１0") == 10.0``), digit-group
underscores (``"1_0"``), surrounding whitespace of any kind. The CSV readers refused the first
while every command-line number option took it. Here both use the same grammar, ASCII only:

- a real number: ``[+-]? (digits [. digits?] | . digits) ([eE] [+-]? digits)?``, or, where the
  caller allows them, ``nan`` / ``inf`` / ``infinity`` (any case, signed);
- an integer: ``[+-]? digits``.

:func:`parse_float` and :func:`parse_int` add what the command line needs: finite, within a
range (``lo``/``hi``, each inclusive or open), one line naming the option and the bound.
:func:`float_arg` and :func:`int_arg` make argparse ``type=`` callables of them; the command
line (app/cli.py) puts the plain ASCII versions in place of every ``type=float``/``type=int``.
"""

from __future__ import annotations

import argparse
import math
import re

_FLOAT = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_SPECIAL = re.compile(r"[+-]?(?:nan|inf|infinity)", re.IGNORECASE)
_INT = re.compile(r"[+-]?[0-9]+")
#: an integer's digits at most (int() of a huge string is slow: CPython caps it at 4300)
MAX_INT_DIGITS = 100


class NumberError(ValueError):
    """Not a number in the shared grammar, or outside its range; the message is one line."""


def to_float(text: str, *, special: bool = True) -> float:
    """The float that ``text`` (stripped of ASCII spaces and tabs) writes, or NumberError.
    ``special``: also ``nan`` and ``inf`` (the caller decides whether they are allowed)."""
    t = text.strip(" \t\r\n")
    if _FLOAT.fullmatch(t) or (special and _SPECIAL.fullmatch(t)):
        return float(t)
    raise NumberError(f"{text!r} is not a number")


def to_int(text: str) -> int:
    """The integer that ``text`` writes (ASCII digits, an optional sign), or NumberError."""
    t = text.strip(" \t\r\n")
    if _INT.fullmatch(t) and len(t.lstrip("+-")) <= MAX_INT_DIGITS:
        return int(t)
    raise NumberError(f"{text!r} is not an integer")


def _fmt(v: float) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def check_range(
    value: float,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
) -> None:
    """NumberError unless ``value`` is finite and in the range."""
    if isinstance(value, float) and not math.isfinite(value):
        raise NumberError(f"{_fmt(value)} is not a finite number")
    if lo is not None and (value <= lo if lo_open else value < lo):
        raise NumberError(f"must be {'>' if lo_open else '>='} {_fmt(lo)}, not {_fmt(value)}")
    if hi is not None and (value >= hi if hi_open else value > hi):
        raise NumberError(f"must be {'<' if hi_open else '<='} {_fmt(hi)}, not {_fmt(value)}")


def parse_float(
    text: str,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
) -> float:
    """A finite float within the range (see the module docstring), or NumberError."""
    value = to_float(text)
    check_range(value, lo, hi, lo_open=lo_open, hi_open=hi_open)
    return value


def parse_int(text: str, lo: int | None = None, hi: int | None = None) -> int:
    """An integer within ``[lo, hi]``, or NumberError."""
    value = to_int(text)
    check_range(value, lo, hi)
    return value


def float_arg(
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
):
    """An argparse ``type=`` for a finite float in the range (its error: one usage line)."""

    def number(text: str) -> float:
        try:
            return parse_float(text, lo, hi, lo_open=lo_open, hi_open=hi_open)
        except NumberError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    number.__name__ = "float"
    return number


def int_arg(lo: int | None = None, hi: int | None = None):
    """An argparse ``type=`` for an integer in ``[lo, hi]``."""

    def integer(text: str) -> int:
        try:
            return parse_int(text, lo, hi)
        except NumberError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    integer.__name__ = "int"
    return integer


def ascii_float(text: str) -> float:
    """``float`` for the command line: the shared grammar (nan and inf included: each option
    checks its own range, as it did with ``float``)."""
    try:
        return to_float(text)
    except NumberError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def ascii_int(text: str) -> int:
    """``int`` for the command line: ASCII digits only."""
    try:
        return to_int(text)
    except NumberError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


ascii_float.__name__ = "float"
ascii_int.__name__ = "int"
