"""The command line in a subprocess, as a user runs it, from this checkout."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def cli_env(**extra: str) -> dict[str, str]:
    """This process's environment with the checkout first on the path and no Dask scheduler
    inherited (a test's command starts its own), plus ``extra``."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    env.pop("DASK_SCHEDULER_ADDRESS", None)
    env.update(extra)
    return env


def run_cli(cwd: Path, *argv: str, timeout: float = 180) -> subprocess.CompletedProcess:
    """``microbrdf ARGV`` in ``cwd``, its output captured as text."""
    return subprocess.run(
        [sys.executable, "-m", "app", *argv],
        cwd=cwd, env=cli_env(), capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip
