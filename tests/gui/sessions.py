"""Session files for the GUI tests, recorded on the real simulated instrument."""

from __future__ import annotations

from pathlib import Path

from app.plans import resolve_plan
from app.run.service import RunRequest, prepare_run
from app.run.sim_backend import SimulatedInstrument


def record_session(path: Path, plan_spec: str = "paper@10", every: int = 0) -> Path:
    """Run ``plan_spec`` headless on a fresh simulated instrument into ``path`` with the run
    service (calibrated: every point has its V; no live estimator); with ``every`` a stand-in
    estimate is published every that many points."""
    plan = resolve_plan(plan_spec)
    inst = SimulatedInstrument()
    try:
        inst.connect()
        run = prepare_run(inst, RunRequest(plan, path, calibration="measure", estimate_every=0))
        engine = run.engine
        if every:
            from app.documents import PointDoc

            def publisher(doc):
                if isinstance(doc, PointDoc) and publisher.n % every == every - 1:
                    # a stand-in estimate: enough to check that stored estimates come back with
                    # their point counts
                    engine.publish_estimate(publisher.n + 1, 90.0, [0.0, 1.0], [0.0, 0.5], 0.1)
                if isinstance(doc, PointDoc):
                    publisher.n += 1

            publisher.n = 0
            engine.subscribe(publisher)
        engine.run(60.0)
        run.close()
        assert engine.stop_doc is not None and engine.stop_doc.exit_status == "success"
    finally:
        inst.close()
    return path
