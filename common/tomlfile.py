"""TOML files in and out: :func:`read_toml` (bounded, one-line errors) and :func:`dump_toml`
(nested tables of scalars and lists, enough for instrument configs).

Neutral ground (``common/``): the application's config and the simulator's devices both read
and write TOML without importing each other.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from common import files
from common.errors import InputError

#: the largest TOML file read (a config, a plan or the simulator's tables)
TOML_MAX_BYTES = 1 * files.MiB


def read_toml_text(path: str | Path, what: str = "TOML config file") -> str:
    """A TOML file's text: a regular file of at most :data:`TOML_MAX_BYTES` (InputError), UTF-8
    (UnicodeDecodeError); OSError for a missing file or a directory."""
    return files.read_text(path, TOML_MAX_BYTES, what)


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file as a dict (InputError naming the file on failure)."""
    p = Path(path)
    try:
        return tomllib.loads(read_toml_text(p))
    except FileNotFoundError:
        raise InputError(f"{p}: config file not found") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"{p}: cannot read config file ({exc})") from None


# ------------------------------------------------------------------------------- writing
def toml_value(v: Any) -> str:
    """One value as TOML text (TypeError for what TOML cannot hold)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        esc = v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")
        return f'"{esc}"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f"{_key(k)} = {toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else toml_value(str(k))


def dump_toml(d: Mapping[str, Any], header: str = "") -> str:
    """Write nested tables of scalars and lists as TOML (enough for instrument configs):
    a table whose values are all tables becomes ``[a.b]`` sections; other tables inline."""
    lines: list[str] = [f"# {h}" if h else "#" for h in header.splitlines()] if header else []

    def section(path: list[str], t: Mapping[str, Any]) -> None:
        top = not path
        scalars = {k: v for k, v in t.items() if not _is_section(v, top)}
        subs = {k: v for k, v in t.items() if _is_section(v, top)}
        if path and (scalars or not subs):
            lines.append("")
            lines.append("[" + ".".join(_key(p) for p in path) + "]")
        for k, v in scalars.items():
            if v is None:
                continue
            lines.append(f"{_key(k)} = {toml_value(v)}")
        for k, v in subs.items():
            section([*path, k], v)

    section([], d)
    return "\n".join(lines).lstrip("\n") + "\n"


def _is_section(v: Any, top: bool) -> bool:
    if not isinstance(v, Mapping):
        return False
    return top or any(isinstance(x, Mapping) for x in v.values()) or len(v) > 3
