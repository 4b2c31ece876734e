"""The session writer is an ``app.documents.DocumentRouter``: calling it with a document calls
the method of the document's kind, and the session it writes is the one the writer's own
methods write, value for value (the same bytes in every dataset and attribute)."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from app.documents import DecisionDoc, DocumentRouter, EstimateDoc, LogDoc, StartDoc, StopDoc
from app.session import SessionWriter, read_session
from tests.app.test_session import PLAN, _point

N = 40
#: what differs between two files written a second apart (the clock, not the documents)
CLOCK = {"/entry/start_time"}


def _docs() -> list:
    docs: list = [StartDoc("uid", 0, 1.7e9, PLAN.name, PLAN.to_toml(), "", {"op": "kh"},
                           len(PLAN), N)]  # fmt: skip
    docs += [_point(i, i + 1) for i in range(N)]
    docs += [
        LogDoc("uid", N + 1, 1.7e9 + N, "halfway there", "warning"),
        EstimateDoc("uid", N + 2, 1.7e9 + N, N, 90.0, (0.0, 1.0, 2.0), (0.0, 0.5, 0.0), 0.01),
        StopDoc("uid", N + 3, 1.7e9 + N + 1, "aborted", "by the operator"),
    ]
    return docs


def _by_method(w: SessionWriter, doc) -> None:
    """What the writer did for each document before it was a router (its own methods)."""
    if doc.kind == "point":
        w.write_point(doc)
    elif doc.kind == "log":
        w.write_log(doc.time, doc.message, doc.level)
    elif doc.kind == "estimate":
        w.write_estimate(doc)
    elif doc.kind == "decision":
        w.write_decisions(doc)
    elif doc.kind == "start":
        w.start(doc)
    elif doc.kind == "stop":
        w.finish(doc.exit_status, doc.reason, doc.time)


def _value(v) -> object:
    """A comparable form: the raw bytes of numbers, the items of strings and object arrays."""
    a = np.asarray(v)
    if a.dtype.kind in "OSU":
        return (a.dtype.kind, a.shape, repr(a.tolist()))
    return (a.dtype.str, a.shape, a.tobytes())


def _contents(path: Path) -> dict[str, object]:
    out: dict[str, object] = {}
    with h5py.File(path, "r") as f:

        def visit(name: str, obj) -> None:
            key = "/" + name
            for a, v in obj.attrs.items():
                out[f"{key}@{a}"] = _value(v)
            if isinstance(obj, h5py.Dataset) and key not in CLOCK:
                out[key] = (obj.dtype.str, _value(obj[()]))

        f.visititems(visit)
    return out


def test_the_writer_routes_by_kind_and_writes_the_same_session(tmp_path):
    assert issubclass(SessionWriter, DocumentRouter)
    a, b = tmp_path / "router.h5", tmp_path / "methods.h5"
    wa, wb = SessionWriter.create(a, PLAN), SessionWriter.create(b, PLAN)
    for doc in _docs():
        wa(doc)
        _by_method(wb, doc)
    ca, cb = _contents(a), _contents(b)
    assert ca.keys() == cb.keys()
    assert [k for k in ca if ca[k] != cb[k]] == []
    s = read_session(a)
    assert len(s.points) == N and s.exit_status == "aborted"
    assert any("halfway there" in m for _t, _lv, m in s.log)


def test_a_decision_document_reaches_the_adaptive_table(tmp_path):
    from app.plans.adaptive import Decision
    from app.plans.model import adaptive_plan

    plan = adaptive_plan(10.0)
    w = SessionWriter.create(tmp_path / "s.h5", plan)
    w(StartDoc("uid", 0, 1.7e9, plan.name, plan.to_toml(), "", {}, len(plan), 0))
    rows = tuple(Decision(1, p.index, p.theta_deg, p.phi_i_deg, p.phi_r_deg, "a batch")
                 for p in plan.points[:3])  # fmt: skip
    w(DecisionDoc("uid", 1, 1.7e9, 1, rows))
    w(StopDoc("uid", 2, 1.7e9 + 1, "success"))
    s = read_session(tmp_path / "s.h5")
    assert s.decisions is not None and list(s.decisions["index"]) == [r.index for r in rows]
