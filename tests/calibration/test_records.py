"""Calibration records: JSON, the store, session groups, damaged files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.plans import paper_plan
from app.session import SessionWriter, read_session
from calibration.records import CalibrationRecord, CalibrationStore, default_root
from estimation.errors import InputError


def _record(kind="reference", created="2025-03-01T10:00:00.000000+00:00", instrument="lab-1"):
    return CalibrationRecord(
        kind=kind,
        created=created,
        instrument=instrument,
        values={"K_A": 5.0e-4, "lamp_ref": 0.998, "acceptance_deg": 1.0},
        uncertainties={"K_A": 1.5e-7},
        arrays={"phi_i": np.array([40.0, 45.0]), "signal": [1e-6, 2e-6]},
        notes="method=lambertian",
    )


def _same(a: CalibrationRecord, b: CalibrationRecord) -> None:
    assert (a.kind, a.created, a.instrument, a.notes) == (b.kind, b.created, b.instrument, b.notes)
    assert a.values == b.values
    assert a.uncertainties == b.uncertainties
    assert sorted(a.arrays) == sorted(b.arrays)
    for k in a.arrays:
        np.testing.assert_array_equal(np.asarray(a.arrays[k]), np.asarray(b.arrays[k]))


def test_json_round_trip():
    rec = _record()
    back = CalibrationRecord.from_json(rec.to_json())
    _same(rec, back)
    assert json.loads(rec.to_json())["format_version"] == 1


def test_created_defaults_to_now_in_utc():
    rec = CalibrationRecord(kind="dark", instrument="x", values={"dark_A": 1e-13})
    assert rec.created.endswith("+00:00")


@pytest.mark.parametrize(
    "change, message",
    [
        ({"kind": "flat"}, "kind 'flat' is not one of"),
        ({"instrument": ""}, "instrument must be a non-empty string"),
        ({"created": "yesterday"}, "is not an ISO 8601 time"),
        ({"created": "2025-03-01T10:00:00"}, "must be UTC"),
        ({"uncertainties": {"x": 1.0}}, "uncertainty 'x' has no value"),
        ({"values": {"K_A": "big"}}, "values must hold numbers"),
    ],
)
def test_bad_record_is_input_error(change, message):
    kw = dict(kind="dark", instrument="x", values={"dark_A": 1e-13}, created=_record().created)
    kw.update(change)
    with pytest.raises(InputError, match=message):
        CalibrationRecord(**kw)


def test_store_save_latest_list(tmp_path):
    store = CalibrationStore(tmp_path)
    old = _record(created="2025-03-01T10:00:00.000000+00:00")
    new = _record(created="2025-03-02T09:00:00.000000+00:00")
    other = _record(instrument="lab-2")
    dark = _record(kind="dark")
    paths = [store.save(r) for r in (new, old, other, dark)]
    assert all(p.is_file() and p.suffix == ".json" for p in paths)
    assert paths[0].parent.name == "lab-1"
    _same(store.latest("reference", "lab-1"), new)
    _same(store.latest("reference", "lab-2"), other)
    assert store.latest("mirror_zero", "lab-1") is None
    assert store.latest("reference", "nobody") is None
    assert [r.created for r in store.list("reference", "lab-1")] == [old.created, new.created]
    assert len(store.list()) == 4
    # the same time twice does not overwrite
    again = store.save(new)
    assert again != paths[0] and again.is_file()


def test_store_root_from_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("MICROBRDF_DATA_DIR", str(tmp_path / "data"))
    assert default_root() == tmp_path / "data" / "calibrations"
    path = CalibrationStore().save(_record())
    assert path.is_relative_to(tmp_path / "data" / "calibrations")


def test_store_root_default_is_user_data_dir(monkeypatch):
    import platformdirs

    monkeypatch.delenv("MICROBRDF_DATA_DIR", raising=False)
    expected = platformdirs.user_data_dir("microbrdf")
    assert str(default_root()) == str(expected) + "/calibrations"


@pytest.mark.parametrize(
    "text, problem",
    [
        ("{not json", "not valid JSON"),
        ("[1, 2]", "not a JSON object"),
        ('{"kind": "dark"}', "missing created, instrument, values"),
        (
            '{"kind": "dark", "created": "2025-03-01T10:00:00+00:00", "instrument": "lab-1", '
            '"values": {"dark_A": "x"}}',
            "values.dark_A must be a number",
        ),
    ],
)
def test_damaged_record_names_the_file(tmp_path, text, problem):
    store = CalibrationStore(tmp_path)
    good = store.save(_record(kind="dark", created="2025-03-01T09:00:00.000000+00:00"))
    bad = good.parent / "dark_20250302T000000.000000Z.json"
    bad.write_text(text)
    with pytest.raises(InputError, match=problem) as exc:
        store.latest("dark", "lab-1")
    assert str(bad) in str(exc.value)
    with pytest.raises(InputError, match=str(bad.name)):
        store.list()


def test_record_goes_into_a_session_and_back(tmp_path):
    rec = _record()
    path = tmp_path / "s.h5"
    w = SessionWriter.create(
        path, paper_plan(20.0), calibration={"reference": rec.to_session_group()}
    )
    w.close()
    s = read_session(path)
    group = s.calibration["reference"]
    assert group["attrs"]["kind"] == "reference"
    assert group["attrs"]["value.K_A"] == pytest.approx(5.0e-4, rel=0, abs=0)
    assert group["attrs"]["uncertainty.K_A"] == 1.5e-7
    np.testing.assert_array_equal(group["arrays"]["phi_i"], [40.0, 45.0])
    _same(CalibrationRecord.from_session_group(group), rec)
