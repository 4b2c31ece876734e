"""Issue 27 §6: paths in a session are data, not instructions.

A simulated resume measures the sample the session embeds (its profile, with its periodicity),
never a file that ``metadata.sample_profile`` names: edited to another sample or to
/etc/passwd, the resumed points are those of the original sample and nothing is opened. A
session that embeds no profile is refused in one line (exit 2) unless the operator names the
sample; an operator's ``--sample`` other than the stored one is refused.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from app.session import read_session
from app.session.sample import resume_sample, stored_sample
from common.errors import InputError
from tests.cli_run import ROOT, run_cli

SAMPLE = ROOT / "tests" / "app" / "data" / "two-facets.csv"
OTHER = ROOT / "config" / "examples" / "v-groove.csv"
KEEP = 6


@pytest.fixture(scope="module")
def full(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("full")
    r = run_cli(d, "acquire", "--simulated", "--step-deg", "20", "--yes", "--no-progress",
                "--sample", str(SAMPLE), "--out", "s.h5")  # fmt: skip
    assert r.returncode == 0, r.stderr
    return d / "s.h5"


def _cut(src: Path, dst: Path, meta_profile: str | None = None, embed: bool = True) -> Path:
    """A copy of ``src`` holding its first KEEP points, ended as an abort leaves it; with
    ``metadata.sample_profile`` set to ``meta_profile`` and without the embedded profile when
    not ``embed`` (as a format-1 session)."""
    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        e = f["entry"]
        for k in list(e["data"]):
            e["data"][k].resize((KEEP,))
        for name, text in (("exit_status", "aborted"), ("exit_reason", "aborted by the user")):
            del e[name]
            e[name] = np.bytes_(text)
        if meta_profile is not None:
            meta = json.loads(e["metadata"].asstr()[()])
            assert meta["sample_profile"] == str(SAMPLE.resolve())
            meta["sample_profile"] = meta_profile
            del e["metadata"]
            e.create_dataset("metadata", data=json.dumps(meta))
        if not embed:
            del e["sample/profile"]
            e["sample"].create_dataset("profile_file_name", data=SAMPLE.name)
    return dst


def _resume(path: Path, *extra: str):
    return run_cli(path.parent, "acquire", "--resume", str(path), "--no-progress", *extra)


def _values(path: Path) -> dict[int, float]:
    p = read_session(path).points
    return {int(i): float(v) for i, v in zip(p["plan_index"], p["signal"], strict=True)}


def test_the_session_embeds_the_profile_with_its_periodicity(full):
    s = read_session(full)
    assert s.sample_profile["periodic"] is False
    with h5py.File(full, "r") as f:
        assert int(f["entry/sample/profile"].attrs["periodic"]) == 0
    got = stored_sample(s, full)
    assert got is not None and got.name == "two-facets"
    np.testing.assert_allclose(got.profile.x, [0, 0.5, 1])
    np.testing.assert_allclose(got.profile.z, [0, -0.2, 0])


def test_a_resume_measures_the_stored_sample_whatever_the_metadata_names(tmp_path, full):
    plain = _cut(full, tmp_path / "plain.h5")
    other = _cut(full, tmp_path / "other.h5", meta_profile=str(OTHER))
    passwd = _cut(full, tmp_path / "passwd.h5", meta_profile="/etc/passwd")
    missing = _cut(full, tmp_path / "missing.h5", meta_profile=str(tmp_path / "gone.csv"))
    results = {p.name: _resume(p) for p in (plain, other, passwd, missing)}
    for name, r in results.items():
        assert r.returncode == 0, (name, r.stderr)
        assert "Traceback" not in r.stderr
    want = _values(plain)
    assert len(want) == len(_values(full)) > KEEP
    # the resumed points of the original sample: the same as the full run's at every index
    full_v = _values(full)
    # (lit where it was lit, within the noise; the dark current elsewhere)
    lit = {i for i, v in full_v.items() if v > 1e-9}
    assert lit and lit == {i for i, v in want.items() if v > 1e-9}
    assert all(np.isclose(want[i], full_v[i], rtol=0.05) for i in lit)
    for p in (other, passwd, missing):
        assert _values(p) == want, p.name
        s = read_session(p)
        assert s.sample["name"] == "two-facets" and s.exit_status == "success"


def test_a_session_without_an_embedded_profile_is_refused_unless_the_operator_names_it(
    tmp_path, full
):
    old = _cut(full, tmp_path / "old.h5", meta_profile="/etc/passwd", embed=False)
    before = old.read_bytes()
    r = _resume(old)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert str(old) in lines[0] and "stores no sample profile" in lines[0]
    assert "--sample PROFILE.csv" in lines[0]
    assert old.read_bytes() == before  # untouched
    r = _resume(old, "--sample", str(SAMPLE))
    assert r.returncode == 0, r.stderr
    assert read_session(old).exit_status == "success"


def test_an_operator_sample_other_than_the_stored_one_is_refused(tmp_path, full):
    cut = _cut(full, tmp_path / "cut.h5")
    before = cut.read_bytes()
    r = _resume(cut, "--sample", str(OTHER))
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "--sample" in lines[0] and "not the sample" in lines[0]
    assert cut.read_bytes() == before
    r = _resume(cut, "--sample", str(SAMPLE))  # the same one: fine
    assert r.returncode == 0, r.stderr


class _S:
    def __init__(self, rec):
        self.sample_profile = rec
        self.sample = {"name": "n"}


def test_an_unrecorded_periodicity_is_told_from_the_ends_or_refused():
    finite = {"x": [0.0, 1.0, 2.0], "z": [0.0, 1.0, 0.5], "file_name": "a.csv", "periodic": None}
    got = stored_sample(_S(finite), "s.h5")
    assert got is not None and not got.profile.periodic and got.name == "a"
    np.testing.assert_allclose(got.profile.x, [0, 0.5, 1])  # unit width, as load_sample
    closed = {**finite, "z": [0.0, 1.0, 0.0]}
    with pytest.raises(InputError, match=r"s.h5: .*whether it is periodic.*--sample"):
        stored_sample(_S(closed), "s.h5")
    periodic = {**closed, "periodic": True}
    assert stored_sample(_S(periodic), "s.h5").profile.periodic
    with pytest.raises(InputError, match="stores no sample profile"):
        resume_sample(_S(None), "s.h5", None)
    assert resume_sample(_S(None), "s.h5", SAMPLE) is None  # the operator's file


def test_a_session_that_did_not_record_periodicity_takes_the_operators_same_sample(tmp_path, full):
    """A format-2 session written before @periodic was stored, of a profile whose ends are at
    one height (either could be meant): refused alone, resumed with the operator's --sample
    when its x and z are the stored ones."""
    cut = _cut(full, tmp_path / "cut.h5")
    with h5py.File(cut, "r+") as f:
        del f["entry/sample/profile"].attrs["periodic"]
    r = _resume(cut)
    assert r.returncode == 2 and "whether it is periodic" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    r = _resume(cut, "--sample", str(OTHER))
    assert r.returncode == 2 and "not the sample" in r.stderr, r.stderr
    r = _resume(cut, "--sample", str(SAMPLE))
    assert r.returncode == 0, r.stderr
    assert read_session(cut).exit_status == "success"
