"""The inputs of a batch: BRDF CSVs, session files, and folders of them.

A folder stands for the CSVs and sessions under it (recursively, in sorted order). Each input
gets a result name, its file name without the suffix, made unique with ``-2``, ``-3``... in the
order the inputs were given (so a rerun with the same inputs finds the same names). A path that
does not exist, or a folder with nothing to estimate, is an input with an error of its own: it
gets its line in the summary, and the rest of the batch goes on.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

INPUT_SUFFIXES = (".csv", ".h5", ".hdf5", ".nxs")


@dataclass(frozen=True)
class BatchInput:
    """One input: its path as given, its result name, and an error if it cannot be read."""

    path: Path
    name: str
    error: str = ""


def expand(paths: list[Path]) -> list[BatchInput]:
    """The batch's inputs from the command line's paths (files and folders), named."""
    found: list[tuple[Path, str]] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            files = sorted(
                f for f in p.rglob("*") if f.is_file() and f.suffix.lower() in INPUT_SUFFIXES
            )
            if not files:
                found.append((p, f"{p}: the folder holds no BRDF CSV or session (.csv, .h5)"))
            found.extend((f, "") for f in files)
        elif p.is_file():
            found.append((p, ""))
        elif p.exists():  # a device, a FIFO, a socket (or a symlink to one): never read
            found.append((p, f"{p}: is not a regular file (a device, FIFO or socket)"))
        else:
            found.append((p, f"{p}: no such file or folder"))
    used: set[str] = {"summary"}  # DIR/summary.csv is the batch's table
    out = []
    for path, error in found:
        stem = path.stem or "input"
        name, k = stem, 1
        while name.lower() in used:
            k += 1
            name = f"{stem}-{k}"
        used.add(name.lower())
        out.append(BatchInput(path, name, error))
    return out
