"""Issue 27 §4: every reader checks the file type and caps its bytes and rows before parsing.

Each case runs the real command line in a subprocess whose data segment is limited to 300 MB
(RLIMIT_DATA: what a read of /dev/zero grows) with a wall-clock timeout (a FIFO must not make
it wait), and checks: exit status 2, one line naming the file and what is wrong (the limit), no
traceback, peak resident memory under 300 MB, nothing written.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
MEMORY_LIMIT = 300 * 2**20
EXAMPLE = ROOT / "config" / "examples" / "v-groove.csv"


def _limit_memory() -> None:
    resource.setrlimit(resource.RLIMIT_DATA, (MEMORY_LIMIT, MEMORY_LIMIT))


def run_cli(cwd: Path, *argv: str, timeout: float = 60.0) -> tuple[int, str, str, int]:
    """(exit status, stdout, stderr, peak RSS in bytes) of ``microbrdf ARGV``."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    env.pop("DASK_SCHEDULER_ADDRESS", None)
    out, err = cwd / ".stdout", cwd / ".stderr"
    with open(out, "wb") as fo, open(err, "wb") as fe:
        proc = subprocess.Popen(
            [sys.executable, "-m", "app", *argv],
            cwd=cwd,
            env=env,
            stdout=fo,
            stderr=fe,
            stdin=subprocess.DEVNULL,
            preexec_fn=_limit_memory,
        )
        t_end = time.monotonic() + timeout
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.monotonic() > t_end:
                proc.kill()
                os.wait4(proc.pid, 0)
                raise AssertionError(f"microbrdf {' '.join(argv)}: still running after {timeout} s")
            time.sleep(0.02)
    code = os.waitstatus_to_exitcode(status)
    proc.returncode = code
    text_out, text_err = out.read_text(), err.read_text()
    out.unlink()
    err.unlink()
    return code, text_out, text_err, usage.ru_maxrss * 1024


def assert_refused(result, *needles: str) -> None:
    code, _out, err, rss = result
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1, err
    assert lines[0].startswith("microbrdf"), err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    assert rss < MEMORY_LIMIT, f"peak RSS {rss / 2**20:.0f} MB"


@pytest.fixture
def zero(tmp_path) -> Path:
    """A symlink to /dev/zero."""
    p = tmp_path / "zero.csv"
    p.symlink_to("/dev/zero")
    return p


@pytest.fixture
def fifo(tmp_path) -> Path:
    p = tmp_path / "pipe.csv"
    os.mkfifo(p)
    return p


def _sparse(path: Path, size: int) -> Path:
    """A regular file of ``size`` bytes that takes no disk (a hole)."""
    with open(path, "wb") as fh:
        fh.truncate(size)
    return path


def _listing(d: Path) -> set[str]:
    return {p.name for p in d.iterdir()}


@pytest.mark.parametrize(
    "argv",
    [
        ["estimate", "{f}", "--out", "o.csv"],
        ["convert", "{f}", "--out", "o.csv"],
        ["convert", "{f}", "--out", "o.csv", "--columns", "a,b,c"],
        ["forward", "{f}", "--out", "o.csv"],
        ["forward3d", "{f}", "--theta-deg", "90", "--out", "o.csv"],
        ["config", "check", "{f}"],
        ["recover", "{f}"],
        ["info", "{f}"],
        ["replay", "{f}"],
        ["estimate", "{f}.h5", "--out", "o.csv"],
        ["session", "calibrate", "nosuch.h5", "--reference", "{f}"],
        ["session", "calibrate", "nosuch.h5", "--dark", "{f}"],
    ],
    ids=lambda a: " ".join(a).replace("{f}", "F"),
)
@pytest.mark.parametrize("kind", ["zero", "fifo"])
def test_a_device_or_a_fifo_is_refused_in_one_line(tmp_path, argv, kind):
    src = tmp_path / ("zero.csv" if kind == "zero" else "pipe.csv")
    if kind == "zero":
        src.symlink_to("/dev/zero")
    else:
        os.mkfifo(src)
    if "{f}.h5" in argv:  # a session path: the same special file, named .h5
        h5 = tmp_path / "sess.h5"
        os.rename(src, h5)
        src = h5
    words = [w.replace("{f}.h5", str(src)).replace("{f}", str(src)) for w in argv]
    before = _listing(tmp_path)
    r = run_cli(tmp_path, *words)
    what = "a character device" if kind == "zero" else "a FIFO"
    assert_refused(r, str(src), what, "not a regular file")
    assert _listing(tmp_path) == before  # nothing written (no o.csv, no .recovered.h5)


@pytest.mark.parametrize(
    "argv, size, limit",
    [
        (["estimate", "{f}", "--out", "o.csv"], 300 * 2**20, "256 MiB"),
        (["convert", "{f}", "--out", "o.csv"], 300 * 2**20, "256 MiB"),
        (["forward", "{f}", "--out", "o.csv"], 65 * 2**20, "64 MiB"),
        (["config", "check", "{f}"], 2 * 2**20, "1 MiB"),
        (["session", "calibrate", "nosuch.h5", "--reference", "{f}"], 17 * 2**20, "16 MiB"),
        (["forward3d", "{f}", "--theta-deg", "90", "--out", "o.csv"], 65 * 2**20, "64 MiB"),
    ],
    ids=lambda a: " ".join(a[:2]) if isinstance(a, list) else str(a),
)
def test_a_file_over_its_size_limit_is_refused_before_it_is_read(tmp_path, argv, size, limit):
    big = _sparse(tmp_path / "big.dat", size)
    words = [w.replace("{f}", str(big)) for w in argv]
    r = run_cli(tmp_path, *words)
    assert_refused(r, str(big), "too large", f"{size:,} bytes", limit)
    assert not (tmp_path / "o.csv").exists()


@pytest.mark.parametrize("sep", ["\n", "\x0c", "\r"])
def test_a_profile_over_its_line_limit_is_refused(tmp_path, sep):
    p = tmp_path / "lines.csv"
    p.write_text("x,z" + sep * 1_000_001, encoding="utf-8", newline="")
    r = run_cli(tmp_path, "forward", str(p), "--out", "o.csv")
    assert_refused(r, str(p), "too large", "lines", "1,000,000")
    assert not (tmp_path / "o.csv").exists()


def test_a_brdf_over_its_line_limit_is_refused(tmp_path):
    p = tmp_path / "rows.csv"
    p.write_text("phi_i_deg,phi_r_deg,value\n" + "\n" * 4_000_001, encoding="utf-8")
    r = run_cli(tmp_path, "estimate", str(p), "--out", "o.csv")
    assert_refused(r, str(p), "too large", "lines", "4,000,000")


def _npy_claiming(path: Path, shape, descr="<f8", data=b"\0" * 64) -> Path:
    with open(path, "wb") as fh:
        np.lib.format.write_array_header_1_0(
            fh, {"descr": descr, "fortran_order": False, "shape": shape}
        )
        fh.write(data)
    return path


def test_forward3d_npy_header_claiming_75_gib_is_refused_before_allocation(tmp_path):
    p = _npy_claiming(tmp_path / "huge.npy", (100000, 100000))
    r = run_cli(tmp_path, "forward3d", str(p), "--theta-deg", "90", "--out", "o.csv")
    assert_refused(r, str(p), "too large", "100000 × 100000", "262,144")


def test_forward3d_truncated_npy_is_refused(tmp_path):
    p = _npy_claiming(tmp_path / "short.npy", (100, 100))
    r = run_cli(tmp_path, "forward3d", str(p), "--theta-deg", "90", "--out", "o.csv")
    assert_refused(r, str(p), "truncated")


@pytest.mark.parametrize("key", ["z", "x", "extra"])
def test_forward3d_object_array_npz_is_refused_without_unpickling(tmp_path, key):
    p = tmp_path / "obj.npz"
    arrays = {"z": np.zeros((4, 4))}
    arrays[key] = np.array([object(), None, "a", 1], dtype=object)
    np.savez(p, **arrays)
    r = run_cli(tmp_path, "forward3d", str(p), "--theta-deg", "90", "--out", "o.csv")
    assert_refused(r, str(p), f"array {key!r}", "dtype object", "never pickled")
    assert not (tmp_path / "o.csv").exists()


def test_forward3d_npz_member_inflating_beyond_the_limit_is_refused(tmp_path):
    p = tmp_path / "bomb.npz"
    np.savez_compressed(p, z=np.zeros((3000, 3000)))  # ~70 kB on disk, 72 MB inflated
    assert p.stat().st_size < 2**20
    r = run_cli(tmp_path, "forward3d", str(p), "--theta-deg", "90", "--out", "o.csv")
    assert_refused(r, str(p), "array 'z'", "too large", "uncompressed")


def test_forward3d_structured_and_complex_arrays_are_refused(tmp_path):
    p = tmp_path / "rec.npy"
    np.save(p, np.zeros((3, 3), dtype=[("a", "<f8"), ("b", "<i4")]))
    assert_refused(run_cli(tmp_path, "forward3d", str(p), "--theta-deg", "90", "--out", "o.csv"),
                   str(p), "objects or records")  # fmt: skip
    q = tmp_path / "cplx.npy"
    np.save(q, np.zeros((3, 3), dtype=complex))
    assert_refused(run_cli(tmp_path, "forward3d", str(q), "--theta-deg", "90", "--out", "o.csv"),
                   str(q), "not a real number type")  # fmt: skip


def test_forward3d_still_reads_a_good_height_field(tmp_path):
    p = tmp_path / "ok.npz"
    z = np.random.default_rng(0).random((5, 6))
    np.savez(p, z=z, x=np.arange(6) * 0.5, y=np.arange(5) * 0.5)
    code, _o, err, _rss = run_cli(
        tmp_path, "forward3d", str(p), "--theta-deg", "90", "--out", "o.csv", "--step-deg", "10"
    )
    assert code == 0, err
    assert (tmp_path / "o.csv").read_text().startswith("phi_i_deg,phi_r_deg,value,theta_deg")


def test_batch_estimate_names_a_special_input_and_starts_no_cluster(tmp_path, zero):
    r = run_cli(tmp_path, "batch", "estimate", str(zero), "--out", "res", "--no-progress")
    code, out, err, rss = r
    assert code == 2, err
    assert f"{zero}: is not a regular file" in err and "Traceback" not in err
    assert rss < MEMORY_LIMIT
    summary = json.loads((tmp_path / "res" / "summary.json").read_text())
    assert "not a regular file" in json.dumps(summary)


def test_simulated_resume_whose_sample_profile_names_dev_zero(tmp_path):
    import h5py

    sess = tmp_path / "s.h5"
    code, _o, err, _ = run_cli(
        tmp_path, "acquire", "--simulated", "--step-deg", "10", "--yes",
        "--sample", str(ROOT / "tests/app/data/two-facets.csv"), "--out", str(sess),
        timeout=120,
    )  # fmt: skip
    assert code == 0, err
    with h5py.File(sess, "r+") as f:
        meta = json.loads(f["entry/metadata"].asstr()[()])
        assert "sample_profile" in meta
        meta["sample_profile"] = "/dev/zero"
        del f["entry/metadata"]
        f["entry"].create_dataset("metadata", data=json.dumps(meta))
    # a path in the session is data (issue 27 §6): the resume measures the embedded profile
    # and never opens the file the metadata names
    code, _o, err, rss = run_cli(tmp_path, "acquire", "--resume", str(sess), "--yes", timeout=120)
    assert code == 0, err
    assert "/dev/zero" not in err and "Traceback" not in err
    assert rss < MEMORY_LIMIT


# ------------------------------------------------------------------ properties (Hypothesis)
from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@given(
    st.text(alphabet=st.sampled_from("ab,\n\r\x0b\x0c\x1c\x1d\x1e\x85\u2028\u2029 "), max_size=60)
)
def test_the_line_count_is_what_splitlines_makes(text):
    from common.files import count_lines

    assert count_lines(text) == len(text.splitlines())


_DTYPES = ["<f8", "<f4", "<i4", "|u1", "|b1", "<c16", "|O", "<U3", "|S2", "<M8[s]", "<m8[s]"]


@given(
    st.lists(st.integers(min_value=0, max_value=10**7), min_size=0, max_size=4),
    st.sampled_from(_DTYPES),
    st.integers(min_value=0, max_value=4096),
)
def test_a_npy_header_is_taken_only_when_it_is_small_real_and_whole(shape, descr, data_bytes):
    import io

    from common.errors import InputError
    from common.npyfiles import check_npy_header

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": descr, "fortran_order": False, "shape": tuple(shape)}
    )
    buf.write(b"\0" * data_bytes)
    size = buf.tell()
    buf.seek(0)
    dtype = np.dtype(descr)
    count = int(np.prod(shape, dtype=object)) if shape else 1
    fits = (
        dtype.kind in "biuf"
        and len(shape) == 2
        and count <= 1000
        and count * dtype.itemsize <= data_bytes
    )
    try:
        got = check_npy_header(buf, "f.npy", ndims=(2,), max_elements=1000, available=size)
    except InputError as exc:
        assert not fits, (shape, descr, data_bytes, str(exc))
        assert "\n" not in str(exc) and str(exc).startswith("f.npy: ")
    else:
        assert fits and got == (tuple(shape), dtype)
