"""One calibration service (issue 24): lone ``microbrdf calibrate`` steps, ``calibrate all``,
the GUI's Calibration tab and a run's preparation make the same records on the same simulated
instrument (noise-free photocurrent, the detector arm's zero 1° off): the reference is always
corrected by the mirror zero of the store, uses its dark, and is made at the plan's acceptance;
a GUI run started after the tab's steps reuses them (measures nothing new)."""

from __future__ import annotations

import pytest

from app.calibration_use import records_from_session
from app.cli import main
from app.gui.main_window import MainWindow
from app.plans import resolve_plan
from app.run.service import RunRequest, prepare_run
from app.run.sim_backend import SimulatedInstrument
from app.session import read_session
from calibration.records import CalibrationStore

ZERO = {"light": 0.0, "detector": 1.0}
COMMON = ["--simulated", "--noise", "0", "--zero-error", "0", "1.0", "--acceptance-deg", "2"]
KINDS = ("dark", "mirror_zero", "reference")


def _sim() -> SimulatedInstrument:
    return SimulatedInstrument(noise_rel=0.0, zero_error_deg=ZERO)


def _records(store: CalibrationStore) -> dict:
    return {k: store.latest(k, "simulated") for k in KINDS}


def _consistent(r: dict) -> None:
    """The reference of a store was made by the one rule."""
    for k in KINDS:
        assert r[k] is not None, k
    ref = r["reference"]
    # the mirror zero of the store applied (not 0: the bug of a lone `calibrate reference`)
    assert (
        ref.values["detector_zero_error_deg"] == r["mirror_zero"].values["detector_zero_error_deg"]
    )
    assert ref.values["detector_zero_error_deg"] == pytest.approx(1.0, abs=0.01)
    assert ref.values["dark_A"] == r["dark"].values["dark_A"]  # the dark of the store
    assert ref.values["acceptance_deg"] == 2.0  # at the plan's acceptance, recorded


def _same(a: dict, b: dict) -> None:
    _consistent(a)
    _consistent(b)
    za, zb = (r["mirror_zero"].values["detector_zero_error_deg"] for r in (a, b))
    assert zb == pytest.approx(za, abs=1e-4)
    # K: the same to the readout noise (0.05 %); an uncorrected 1° zero error is ~1 % off
    assert b["reference"].value("K_A") == pytest.approx(a["reference"].value("K_A"), rel=2e-3)
    assert b["dark"].value("dark_A") == pytest.approx(a["dark"].value("dark_A"), rel=1e-3)


@pytest.fixture(scope="module")
def lone(tmp_path_factory) -> dict:
    """Lone command-line steps, one process (instrument) each, in the tab's order."""
    root = tmp_path_factory.mktemp("lone")
    for step in ("dark", "mirror-zero", "reference"):
        assert main(["calibrate", step, *COMMON, "--store", str(root)]) == 0
    return _records(CalibrationStore(root))


def test_lone_steps_and_calibrate_all_agree(lone, tmp_path, capsys):
    assert main(["calibrate", "all", *COMMON, "--store", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    # one line of what was reused and measured
    assert "measured dark, mirror zero (acceptance 2 deg), reference (acceptance 2 deg;" in out
    _same(lone, _records(CalibrationStore(tmp_path)))


def test_a_lone_reference_says_what_it_reused(lone, tmp_path, capsys):
    store = CalibrationStore(tmp_path)
    for k in ("dark", "mirror_zero"):
        store.save(lone[k])
    assert main(["calibrate", "reference", *COMMON, "--store", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert f"reused dark of {lone['dark'].created}, mirror zero of" in out
    assert f"mirror zero of {lone['mirror_zero'].created} applied" in out


def test_run_preparation_agrees(lone, tmp_path):
    """A run's automatic calibration (no dark or reference stored, a mirror zero stored)."""
    store = CalibrationStore(tmp_path)
    store.save(lone["mirror_zero"])
    lines: list[str] = []
    with _sim() as inst:
        run = prepare_run(
            inst,
            RunRequest(resolve_plan("paper@2"), tmp_path / "s.h5", estimate_every=0),
            store=store,
            say=lines.append,
        )
        run.close()
    made = _records(store)
    _same(lone, made)
    assert made["mirror_zero"].created == lone["mirror_zero"].created
    line = [x for x in lines if x.startswith("calibration at acceptance 2 deg:")]
    assert len(line) == 1 and "measured dark, reference" in line[0], lines


def test_the_gui_tab_agrees_and_its_run_reuses_it(lone, qtbot, tmp_path, monkeypatch):
    monkeypatch.setenv("MICROBRDF_DATA_DIR", str(tmp_path / "data"))
    msgs: list = []
    w = MainWindow(
        message_fn=lambda *m: msgs.append(m),
        session_dir=tmp_path / "sessions",
        instrument_factory=lambda simulated, path: _sim().connect(),
    )
    qtbot.addWidget(w)
    try:
        w.show()
        w.connect_instrument(True, "")
        qtbot.waitUntil(lambda: w.link is not None, timeout=15_000)
        w.plan_panel.select_builtin("paper@2")  # the tab calibrates at the plan's acceptance
        panel = w.calibration_panel
        for kind in KINDS:
            panel.buttons[kind].click()
            qtbot.waitUntil(lambda k=kind: "done" in panel.results[k].text(), timeout=30_000)
        store = CalibrationStore(tmp_path / "data" / "calibrations")
        tab = _records(store)
        _same(lone, tab)
        n_files = len(store.paths())
        # a run right after: the tab's records reused, nothing measured again
        w.start_run()
        qtbot.waitUntil(lambda: w.run is not None and w.points_seen >= 5, timeout=20_000)
        w.abort_run()
        qtbot.waitUntil(lambda: w.run_closed, timeout=20_000)
        assert len(store.paths()) == n_files
        used = records_from_session(read_session(w.last_session_path).calibration)
        assert used["reference"].created == tab["reference"].created
        assert used["dark"].created == tab["dark"].created
        assert not [m for m in msgs if m[0] == "error"], msgs
    finally:
        w.shutdown()
