"""Issue 27 §5: atomic outputs, and an output is never one of the command's inputs.

The commands run for real (subprocesses) onto a real full file system (a 32 KiB tmpfs) and a
real read-only one, each mounted in a private mount namespace (``unshare -m``; skipped where
that is not allowed): one line, exit status 2, no traceback, and the target folder holds
exactly what it held before — no partial file, no profile left behind by a report that failed,
no ``.tmp``.
"""

from __future__ import annotations

import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.cli_run import cli_env, run_cli

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "config" / "examples" / "v-groove.csv"


_env = cli_env


def cli(cwd: Path, *argv: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return run_cli(cwd, *argv, timeout=timeout)


def _can_mount() -> bool:
    if shutil.which("unshare") is None or shutil.which("mount") is None:
        return False
    r = subprocess.run(
        ["unshare", "-m", "--propagation", "private", "sh", "-c",
         "mount -t tmpfs -o size=8k none /mnt"],
        capture_output=True,
    )  # fmt: skip
    return r.returncode == 0


needs_mount = pytest.mark.skipif(not _can_mount(), reason="no private mount namespace here")


def run_on_fs(tmp: Path, kind: str, argv: list[str], keep: dict[str, Path] | None = None):
    """Run ``microbrdf ARGV`` (``{mnt}`` in it: the mounted folder) with a fresh tmpfs at
    ``tmp/mnt``: ``kind`` "full" (32 KiB) or "readonly" (``keep``'s files copied in first).
    Returns (exit status, stderr, the folder's entries before, after)."""
    mnt = tmp / "mnt"
    mnt.mkdir(exist_ok=True)
    words = " ".join(shlex.quote(w.replace("{mnt}", str(mnt))) for w in argv)
    copies = "".join(
        f"cp {shlex.quote(str(src))} {shlex.quote(str(mnt / name))}\n"
        for name, src in (keep or {}).items()
    )
    remount = f"mount -o remount,ro {mnt}\n" if kind == "readonly" else ""
    script = (
        "set -e\n"
        f"mount -t tmpfs -o size={'32k' if kind == 'full' else '1m'} none {mnt}\n"
        f"{copies}{remount}"
        f"ls -A {mnt} > {tmp}/before\n"
        "set +e\n"
        f"{shlex.quote(sys.executable)} -m app {words} > {tmp}/out 2> {tmp}/err\n"
        f"echo $? > {tmp}/rc\n"
        f"ls -A {mnt} > {tmp}/after\n"
    )
    subprocess.run(
        ["unshare", "-m", "--propagation", "private", "sh", "-c", script],
        cwd=tmp, env=_env(), check=True, timeout=300,
    )  # fmt: skip
    read = lambda n: (tmp / n).read_text()  # noqa: E731
    return int(read("rc")), read("err"), read("before").split(), read("after").split()


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict[str, Path]:
    """A BRDF CSV (2° grid), a height field and a session, made by the real commands."""
    d = tmp_path_factory.mktemp("inputs")
    r = cli(d, "forward", str(EXAMPLE), "--out", "b.csv", "--step-deg", "2")
    assert r.returncode == 0, r.stderr
    np.save(d / "h.npy", np.random.default_rng(1).random((4, 4)))
    r = cli(d, "acquire", "--simulated", "--step-deg", "10", "--yes", "--sample",
            str(ROOT / "tests/app/data/two-facets.csv"), "--out", "s.h5")  # fmt: skip
    assert r.returncode == 0, r.stderr
    return {"profile": EXAMPLE, "brdf": d / "b.csv", "npy": d / "h.npy", "session": d / "s.h5"}


COMMANDS = {
    "forward": ["forward", "{profile}", "--out", "{mnt}/b.csv"],
    "forward with plot": ["forward", "{profile}", "--out", "{mnt}/b.csv", "--plot", "{mnt}/f.png",
                          "--step-deg", "10"],
    "estimate profile report plot": ["estimate", "{brdf}", "--out", "{mnt}/e.csv", "--report",
                                     "{mnt}/r.json", "--plot", "{mnt}/e.png"],
    "estimate session": ["estimate", "{session}", "--out", "{mnt}/e.csv", "--report",
                         "{mnt}/r.json", "--plot", "{mnt}/e.png"],
    "convert": ["convert", "{brdf}", "--out", "{mnt}/c.csv"],
    "forward3d": ["forward3d", "{npy}", "--theta-deg", "90", "--out", "{mnt}/f.csv",
                  "--compare", "{mnt}/c.json", "--step-deg", "1", "--samples", "2"],
    "recover": ["recover", "{session}", "--out", "{mnt}/r.h5"],
}  # fmt: skip


def _argv(name: str, inputs: dict[str, Path]) -> list[str]:
    return [w.format(mnt="{mnt}", **{k: str(v) for k, v in inputs.items()})
            for w in COMMANDS[name]]  # fmt: skip


@needs_mount
@pytest.mark.parametrize("kind", ["full", "readonly"])
@pytest.mark.parametrize("name", list(COMMANDS))
def test_a_full_or_read_only_file_system_leaves_nothing(tmp_path, inputs, name, kind):
    keep = {"old.csv": inputs["brdf"]} if kind == "readonly" else None
    code, err, before, after = run_on_fs(tmp_path, kind, _argv(name, inputs), keep)
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("microbrdf"), err
    assert "Traceback" not in err
    why = "No space left on device" if kind == "full" else "Read-only file system"
    assert why in lines[0], lines[0]
    assert str(tmp_path / "mnt") in lines[0], lines[0]  # names the output
    assert ".tmp" not in lines[0], lines[0]  # the final name, not the temporary one
    assert after == before, f"left behind: {sorted(set(after) - set(before))}"


def test_the_same_commands_write_every_output_on_a_roomy_file_system(tmp_path, inputs):
    """The control: with room, each of the commands above writes exactly its outputs."""
    (tmp_path / "mnt").mkdir()
    for name in COMMANDS:
        argv = [w.replace("{mnt}", str(tmp_path / "mnt")) for w in _argv(name, inputs)]
        r = cli(tmp_path, *argv)
        assert r.returncode == 0, (name, r.stderr)
    names = sorted(os.listdir(tmp_path / "mnt"))
    assert names == sorted(
        ["b.csv", "f.png", "e.csv", "r.json", "e.png", "c.csv", "f.csv", "c.json", "r.h5"]
    )


def test_estimate_report_into_a_missing_folder_leaves_no_profile(tmp_path, inputs):
    r = cli(tmp_path, "estimate", str(inputs["brdf"]), "--out", "e.csv", "--report",
            "nodir/r.json")  # fmt: skip
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "nodir" in r.stderr and "does not exist" in r.stderr
    assert sorted(os.listdir(tmp_path)) == []


def test_estimate_report_onto_a_folder_leaves_no_profile(tmp_path, inputs):
    (tmp_path / "adir").mkdir()
    r = cli(tmp_path, "estimate", str(inputs["brdf"]), "--out", "e.csv", "--report", "adir")
    assert r.returncode == 2 and "adir: --report is a directory" in r.stderr, r.stderr
    assert sorted(os.listdir(tmp_path)) == ["adir"]


@pytest.mark.parametrize(
    "argv",
    [
        ["convert", "{x}", "--out", "{x}"],
        ["convert", "{x}", "--out", "./{x}"],
        ["convert", "{x}", "--out", "link.csv"],
        ["estimate", "{x}", "--out", "{x}"],
        ["estimate", "{x}", "--out", "e.csv", "--report", "{x}"],
        ["estimate", "{x}", "--out", "e.csv", "--plot", "link.csv"],
        ["forward", "{x}", "--out", "{x}"],
        ["forward3d", "h.npy", "--theta-deg", "90", "--out", "h.npy"],
        ["forward3d", "h.npy", "--theta-deg", "90", "--out", "f.csv", "--compare", "h.npy"],
    ],
    ids=lambda a: " ".join(a),
)
def test_an_output_that_names_an_input_is_refused_and_the_input_kept(tmp_path, inputs, argv):
    src = inputs["npy"] if "h.npy" in argv else inputs["brdf"]
    name = src.name
    shutil.copy(src, tmp_path / name)
    if argv[0] == "forward":  # a profile input
        shutil.copy(EXAMPLE, tmp_path / name)
    (tmp_path / "link.csv").symlink_to(name)
    data = (tmp_path / name).read_bytes()
    r = cli(tmp_path, *[w.replace("{x}", name) for w in argv])
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "names the input" in lines[0] and name in lines[0], r.stderr
    assert (tmp_path / name).read_bytes() == data
    assert sorted(os.listdir(tmp_path)) == sorted([name, "link.csv"])


def test_two_outputs_on_one_path_are_refused(tmp_path, inputs):
    r = cli(tmp_path, "estimate", str(inputs["brdf"]), "--out", "e.csv", "--report", "e.csv")
    assert r.returncode == 2 and "--report names the same file as --out" in r.stderr, r.stderr
    assert os.listdir(tmp_path) == []


def test_recover_in_place_onto_a_read_only_folder(tmp_path, inputs):
    code, err, before, after = run_on_fs(
        tmp_path, "readonly", ["recover", "{mnt}/s.h5", "--in-place"], {"s.h5": inputs["session"]}
    )
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert "Read-only file system" in err
    assert after == before == ["s.h5"]


def test_an_interrupted_estimate_writes_nothing(tmp_path, inputs):
    """Ctrl-C while the estimate runs: exit 130, one line, no profile, report or temporary."""
    rng = np.random.default_rng(1)
    z = np.cumsum(rng.uniform(-1, 1, 400))  # a rough profile: tens of seconds of estimate
    rough = tmp_path / "rough.csv"
    rough.write_text("x,z\n" + "".join(f"{i},{float(v)!r}\n" for i, v in enumerate(z)))
    big = tmp_path / "in.csv"
    r = cli(tmp_path, "forward", str(rough), "--out", str(big), "--step-deg", "0.5")
    assert r.returncode == 0, r.stderr
    out = tmp_path / "out"
    out.mkdir()
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "estimate", str(big), "--out", str(out / "e.csv"),
         "--report", str(out / "r.json"), "--time-budget", "60"],
        env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    time.sleep(6.0)  # well into the estimate
    proc.send_signal(signal.SIGINT)
    _o, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert err.strip().splitlines() == ["microbrdf: interrupted"], err
    assert os.listdir(out) == []
