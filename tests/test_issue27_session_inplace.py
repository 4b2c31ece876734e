"""Issue 27 §4-5 for the readers and writers left: the plan TOML and the calibration record
store read bounded, and a session rewritten in place (``session calibrate``) is replaced
atomically — on a full file system the session is left as it was, with nothing beside it."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import pytest

from app.session import read_session
from app.session.inplace import edit_session
from app.session.lock import SessionBusy, SessionLock
from calibration.records import CalibrationRecord, CalibrationStore
from common.errors import InputError
from tests.cli_run import ROOT, cli_env, run_cli
from tests.test_issue27_atomic_outputs import needs_mount


def _digest(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def made(tmp_path_factory) -> dict[str, Path]:
    """A simulated session and its reference record as a file."""
    d = tmp_path_factory.mktemp("made")
    r = run_cli(d, "acquire", "--simulated", "--step-deg", "30", "--yes", "--no-progress",
                "--sample", str(ROOT / "tests/app/data/two-facets.csv"),
                "--out", "s.h5")  # fmt: skip
    assert r.returncode == 0, r.stderr
    s = read_session(d / "s.h5")
    ref = CalibrationRecord.from_session_group(s.calibration["reference"])
    (d / "ref.json").write_text(ref.to_json())
    return {"session": d / "s.h5", "ref": d / "ref.json"}


# ------------------------------------------------------------------ bounded reads
def test_a_plan_file_that_is_a_device_is_refused_in_one_line(tmp_path):
    plan = tmp_path / "plan.toml"
    plan.symlink_to("/dev/zero")
    r = run_cli(tmp_path, "acquire", "--simulated", "--plan", str(plan), "--out", "s.h5")
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert str(plan) in lines[0] and "not a regular file" in lines[0], lines[0]
    assert not (tmp_path / "s.h5").exists()


def test_a_plan_file_over_its_limit_is_refused_before_parsing(tmp_path):
    from app.plans.loader import load_plan

    plan = tmp_path / "plan.toml"
    with open(plan, "wb") as fh:
        fh.truncate(2 << 20)  # 2 MiB of holes
    with pytest.raises(InputError, match=r"plan\.toml: .*1 MiB"):
        load_plan(plan)
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    with pytest.raises(InputError, match="FIFO"):
        load_plan(fifo)  # refused at once, not waited on


def test_the_record_store_reads_bounded(tmp_path):
    store = CalibrationStore(tmp_path / "store")
    rec = CalibrationRecord(kind="dark", instrument="simulated", values={"dark_A": 1e-12})
    path = store.save(rec)
    assert CalibrationStore.load(path).values == rec.values
    assert not [p for p in path.parent.iterdir() if p.name != path.name]  # no .tmp left
    zero = path.with_name("dark_zero.json")
    zero.symlink_to("/dev/zero")
    with pytest.raises(InputError, match=r"dark_zero\.json: is a character device"):
        CalibrationStore.load(zero)
    big = path.with_name("dark_big.json")
    with open(big, "wb") as fh:
        fh.truncate(17 << 20)
    with pytest.raises(InputError, match=r"dark_big\.json: .*16 MiB"):
        CalibrationStore.load(big)


# ------------------------------------------------------------------ atomic rewrite in place
def test_a_failing_edit_leaves_the_session_as_it_was(tmp_path, made):
    work = tmp_path / "s.h5"
    shutil.copy(made["session"], work)
    before = _digest(work)

    def half_then_fail(f: h5py.File) -> None:
        del f["entry/data"]
        raise OSError(28, "No space left on device")

    with pytest.raises(InputError, match=r"s\.h5: cannot store it \(No space left on device\)"):
        edit_session(work, half_then_fail, "store it")
    assert _digest(work) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.h5"]  # no temporary, no lock

    def interrupted(f: h5py.File) -> None:
        del f["entry/data"]
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        edit_session(work, interrupted)
    assert _digest(work) == before and sorted(p.name for p in tmp_path.iterdir()) == ["s.h5"]

    edit_session(work, lambda f: f["entry"].attrs.__setitem__("note", "edited"))
    with h5py.File(work, "r") as f:
        assert f["entry"].attrs["note"] == "edited"
    assert len(read_session(work).points) == len(read_session(made["session"]).points)


def test_a_session_being_written_is_not_rewritten(tmp_path, made):
    work = tmp_path / "s.h5"
    shutil.copy(made["session"], work)
    before = _digest(work)
    code = (
        "import sys, time; from app.session.lock import SessionLock; "
        "l = SessionLock.acquire(sys.argv[1]); print('held', flush=True); time.sleep(60)"
    )
    holder = subprocess.Popen([sys.executable, "-c", code, str(work)], cwd=ROOT, env=cli_env(),
                              stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(SessionBusy, match=f"PID {holder.pid}"):
            edit_session(work, lambda f: None)
        r = run_cli(tmp_path, "session", "calibrate", str(work), "--reference", str(made["ref"]))
        assert r.returncode == 2 and f"PID {holder.pid}" in r.stderr, r.stderr
    finally:
        holder.kill()
        holder.wait(10)
    assert _digest(work) == before
    with SessionLock.acquire(work):  # free again
        pass


@needs_mount
def test_session_calibrate_on_a_full_file_system_leaves_the_session_as_it_was(tmp_path, made):
    """A tmpfs that holds the session, its reference and its lock file, but not a second copy:
    `session calibrate` fails in one line naming the session and the reason, exit 2, and the
    folder holds exactly what it held, the session byte for byte."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    size = made["session"].stat().st_size
    pages = -(-size // 4096) + 4  # the session, the record, the lock file, and a little
    script = (
        "set -e\n"
        f"mount -t tmpfs -o size={pages * 4096} none {mnt}\n"
        f"cp {made['session']} {mnt}/s.h5\ncp {made['ref']} {mnt}/ref.json\n"
        f"sha256sum {mnt}/s.h5 > {tmp_path}/before\nls -A {mnt} >> {tmp_path}/before\n"
        "set +e\n"
        f"{sys.executable} -m app session calibrate {mnt}/s.h5 --reference {mnt}/ref.json"
        f" > {tmp_path}/out 2> {tmp_path}/err\n"
        f"echo $? > {tmp_path}/rc\n"
        f"sha256sum {mnt}/s.h5 > {tmp_path}/after\nls -A {mnt} >> {tmp_path}/after\n"
    )
    subprocess.run(["unshare", "-m", "--propagation", "private", "sh", "-c", script],
                   cwd=tmp_path, env=cli_env(), check=True, timeout=300)  # fmt: skip
    err = (tmp_path / "err").read_text()
    lines = err.strip().splitlines()
    assert int((tmp_path / "rc").read_text()) == 2, err
    assert len(lines) == 1 and "Traceback" not in err, err
    assert f"{mnt}/s.h5" in lines[0] and "No space left on device" in lines[0], lines[0]
    assert (tmp_path / "after").read_text() == (tmp_path / "before").read_text()


def test_session_calibrate_still_rewrites_the_session(tmp_path, made):
    work = tmp_path / "s.h5"
    shutil.copy(made["session"], work)
    os.chmod(work, 0o640)
    n_applied = len(read_session(work).calibration_applied)
    r = run_cli(tmp_path, "session", "calibrate", str(work), "--reference", str(made["ref"]))
    assert r.returncode == 0, r.stderr
    s = read_session(work)
    assert len(s.calibration_applied) == n_applied + 1
    assert work.stat().st_mode & 0o777 == 0o640  # the session's permissions kept
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.h5"]
