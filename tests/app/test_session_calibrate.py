"""`microbrdf session calibrate`: a session measured without a reference, calibrated afterwards,
holds the V (to 1e-12) and gives the estimate of one calibrated before the run; the raw readings
stay untouched; `info` names what a session has and lacks; old (format 1) sessions upgrade."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from app.calibration_use import PointConverter, calibrate_simulated, dark_current
from app.cli import main
from app.commands.info import summary
from app.documents import PointDoc
from app.engine import RunEngine
from app.plans import paper_plan
from app.run.sim_backend import SimulatedInstrument
from app.session import SessionWriter, read_session
from app.session.calibrate import _doc
from calibration.records import CalibrationStore
from estimation.csvio import read_profile

STEP = 10.0
RAW = [
    "plan_index", "theta", "phi_i", "phi_r", "theta_measured", "phi_i_measured",
    "phi_r_measured", "signal", "signal_std", "n_average", "lamp_output", "time", "status",
]  # fmt: skip
FORMAT1 = Path(__file__).parent / "data" / "session-format1.h5"


class _Converted:
    """Forwards the run's documents to ``writer`` with each point converted (what an
    acquisition with the reference present stores)."""

    def __init__(self, writer: SessionWriter, converter: PointConverter) -> None:
        self.writer, self.converter = writer, converter

    def __call__(self, doc) -> None:
        self.writer(self.converter(doc) if isinstance(doc, PointDoc) else doc)


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    """One run of the simulated instrument (1 % noise) written twice: ``before.h5`` with the
    reference in force during the run, ``without.h5`` with only the dark (no reference); and a
    store holding the records, the reference also as a file."""
    tmp = tmp_path_factory.mktemp("cal")
    store = CalibrationStore(tmp / "store")
    plan = paper_plan(STEP)
    with SimulatedInstrument(None, noise_rel=0.01, seed=3, acceptance_deg=STEP) as inst:
        recs = calibrate_simulated(inst, say=lambda _m: None)
        for r in recs.values():
            store.save(r)
        ref_file = store.paths("reference")[-1]
        groups = {k: r.to_session_group() for k, r in recs.items()}
        common = {
            "config_toml": inst.config.text,
            "instrument_attrs": {"name": inst.name, "simulated": True},
            "sample": {"name": "facets"},
            "metadata": {"simulated": True, "ior": ""},
        }
        before = SessionWriter.create(tmp / "before.h5", plan, calibration=groups, **common)
        without = SessionWriter.create(
            tmp / "without.h5", plan, calibration={"dark": groups["dark"]}, **common
        )
        settings = inst.run_settings(dark_a=dark_current(recs["dark"]))
        eng = RunEngine(inst.gonio, inst.lamp, inst.detector, plan, settings)
        eng.subscribe(without, critical=True)
        eng.subscribe(_Converted(before, PointConverter(recs["reference"], STEP)), critical=True)
        eng.start()
        assert eng.wait(120) == "done"
    return {"tmp": tmp, "store": store.root, "ref_file": ref_file, "recs": recs}


def test_calibrated_afterwards_equals_calibrated_before(sessions, tmp_path, capsys):
    tmp = sessions["tmp"]
    work = tmp_path / "without.h5"
    shutil.copy(tmp / "without.h5", work)
    raw_before = read_session(work).points.copy()
    assert np.isnan(raw_before["V"]).all() and np.isnan(raw_before["brdf"]).all()
    i = summary(work)
    assert i["calibration_missing"] == ["reference"] and i["calibration_applied"] == []
    main(["info", str(work)])
    out = capsys.readouterr().out
    assert "missing     reference: BRDF and V are NaN" in out and "session calibrate" in out
    # estimate refuses the uncalibrated session, with one line
    assert main(["estimate", str(work), "--out", str(tmp_path / "x.csv")]) == 2
    assert "no calibrated V" in capsys.readouterr().err

    assert main(["session", "calibrate", str(work), "--reference", str(sessions["ref_file"])]) == 0
    assert "136 of 136 points have BRDF and V" in capsys.readouterr().out

    a, b = read_session(tmp / "before.h5"), read_session(work)
    for k in RAW + ["dark"]:  # the raw readings untouched, and the same run in both files
        np.testing.assert_array_equal(b.points[k], raw_before[k], err_msg=k)
        np.testing.assert_array_equal(b.points[k], a.points[k], err_msg=k)
    assert np.isfinite(a.points["V"]).all()
    np.testing.assert_allclose(b.points["V"], a.points["V"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.points["brdf"], a.points["brdf"], rtol=1e-12, atol=0)
    # which calibration, and when
    applied = b.calibration_applied[-1]
    ref = sessions["recs"]["reference"]
    assert applied["reference"] == ref.created and applied["source"].startswith("--reference")
    assert applied["dark"] == sessions["recs"]["dark"].created and applied["date"]
    assert b.calibration["reference"]["attrs"]["created"] == ref.created
    assert summary(work)["calibration_missing"] == []
    # the map (the default plot) holds V too
    import h5py

    with h5py.File(work, "r") as f, h5py.File(tmp / "before.h5", "r") as g:
        np.testing.assert_allclose(f["entry/V_map/V"][()], g["entry/V_map/V"][()], atol=1e-12)
        assert np.isfinite(f["entry/V_map/V"][()]).sum() == 136
        assert "reference" in f["entry/data/V"].attrs["description"]
        assert "NaN" not in f["entry/data/V"].attrs["description"]
    # and the same estimate: the paper's estimate, with a time budget no wall-clock guard
    # reaches (the first estimate in a process also compiles the kernels)
    ea, eb = tmp_path / "a.csv", tmp_path / "b.csv"
    opts = ["--no-refine", "--time-budget", "600"]
    assert main(["estimate", str(tmp / "before.h5"), "--out", str(ea), *opts]) == 0
    assert main(["estimate", str(work), "--out", str(eb), *opts]) == 0
    pa, pb = read_profile(ea), read_profile(eb)
    assert pa.x.size == pb.x.size >= 3
    np.testing.assert_allclose(pb.x, pa.x, atol=1e-12)
    np.testing.assert_allclose(pb.z, pa.z, atol=1e-12)


def test_calibrate_from_store_and_again(sessions, tmp_path, capsys):
    work = tmp_path / "s.h5"
    shutil.copy(sessions["tmp"] / "without.h5", work)
    assert main(["session", "calibrate", str(work), "--from", str(sessions["store"])]) == 0
    assert "calibrated with the reference of" in capsys.readouterr().out
    V1 = read_session(work).points["V"].copy()
    # re-calibrating (a better reference later) keeps the history
    assert main(["session", "calibrate", str(work), "--from", str(sessions["store"])]) == 0
    assert "re-calibrated" in capsys.readouterr().out
    s = read_session(work)
    np.testing.assert_array_equal(s.points["V"], V1)
    assert [e["source"].split()[0] for e in s.calibration_applied] == ["--from", "--from"]
    assert main(["info", str(work), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert len(info["calibration_applied"]) == 2 and info["calibrated_points"] == 136


def test_calibrate_bad_input_is_one_line(sessions, tmp_path, capsys):
    work = tmp_path / "s.h5"
    shutil.copy(sessions["tmp"] / "without.h5", work)
    empty = tmp_path / "empty-store"
    assert main(["session", "calibrate", str(work), "--from", str(empty)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no reference calibration of instrument" in err
    dark_file = CalibrationStore(sessions["store"]).paths("dark")[-1]
    assert main(["session", "calibrate", str(work), "--reference", str(dark_file)]) == 2
    assert "not a reference" in capsys.readouterr().err
    assert main(["session", "calibrate", str(tmp_path / "nope.h5")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["session"]) == 2
    assert "give an operation" in capsys.readouterr().err


def test_format1_session_still_reads_and_upgrades(tmp_path, capsys):
    """A session written by the previous version (format 1, libver latest) reads in info,
    estimate and replay, and `session calibrate` rewrites it in format 2 with the same V."""
    work = tmp_path / "old.h5"
    shutil.copy(FORMAT1, work)
    old = read_session(work)
    assert old.format_version == 1 and np.isfinite(old.points["V"]).all()
    assert summary(work)["calibration_applied"][0]["source"] == "acquisition"
    # reading is the point: a short (counted-work) budget, not the default 30 s
    assert (
        main(["estimate", str(work), "--out", str(tmp_path / "e.csv"), "--time-budget", "3"]) == 0
    )
    assert main(["replay", str(work), "--rate", "0", "--no-estimate"]) == 0  # reads every point
    from calibration.records import CalibrationRecord

    ref = CalibrationRecord.from_session_group(old.calibration["reference"])
    (tmp_path / "ref.json").write_text(ref.to_json())
    assert main(["session", "calibrate", str(work), "--reference", str(tmp_path / "ref.json")]) == 0
    new = read_session(work)
    assert new.format_version == 2
    for k in RAW + ["dark"]:
        np.testing.assert_array_equal(new.points[k], old.points[k], err_msg=k)
    np.testing.assert_allclose(new.points["V"], old.points["V"], rtol=1e-12, atol=1e-15)
    # the old absolute profile path is now only a file name
    assert new.sample["profile"] == "facets-half-degree.csv"
    capsys.readouterr()


def test_format1_session_resumes_in_format2(tmp_path):
    """An interrupted format-1 session resumes: the writer copies it into format 2 (maps filled
    from the stored points) and appends the points still missing."""
    import h5py

    from app.plans.loader import parse_plan

    work = tmp_path / "old.h5"
    shutil.copy(FORMAT1, work)
    with h5py.File(work, "r+") as f:  # cut it to 10 points, as a run stopped there
        for k in f["entry/data"]:
            f["entry/data"][k].resize((10,))
        f["entry/exit_status"][()] = np.bytes_(b"aborted")
    old = read_session(work)
    full = read_session(FORMAT1)
    plan = parse_plan(old.plan_toml, "test")
    w = SessionWriter.resume(work, plan)
    assert len(w.completed) == 10
    for row in full.points[10:]:
        doc = _doc(row)
        w.write_point(PointDoc(**{**doc.__dict__, "brdf": row["brdf"], "visible": row["V"]}))
    w.finish("success")
    s = read_session(work)
    assert s.format_version == 2 and len(s.completed) == 28 and s.duplicates == 0
    for k in RAW + ["brdf", "V"]:
        np.testing.assert_array_equal(s.points[k], full.points[k], err_msg=k)
    with h5py.File(work, "r") as f:
        assert np.isfinite(f["entry/V_map/V"][()]).sum() == 28


def test_another_dark_replaces_the_dark_column_and_says_so(sessions, tmp_path):
    from calibration.records import CalibrationRecord

    work = tmp_path / "s.h5"
    shutil.copy(sessions["tmp"] / "without.h5", work)
    before = read_session(work).points["dark"].copy()
    dark = CalibrationRecord(kind="dark", instrument="simulated", values={"dark_A": 5e-13})
    path = CalibrationStore(tmp_path / "st").save(dark)
    rc = main(["session", "calibrate", str(work), "--reference", str(sessions["ref_file"]),
               "--dark", str(path)])  # fmt: skip
    assert rc == 0
    s = read_session(work)
    assert np.all(s.points["dark"] == 5e-13)
    entry = s.calibration_applied[-1]
    assert entry["dark"] == dark.created
    assert entry["dark_replaced_A"] == sorted({float(v) for v in before})
    assert s.calibration["dark"]["attrs"]["created"] == dark.created
    assert "dark of" in s.log[-1][2]
