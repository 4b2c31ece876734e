"""Child process for the session tests: runs the engine with the in-test devices and a
SessionWriter, printing ``stored <plan_index>`` after each point is stored (the writer is a
critical subscriber, so a printed point has been written and flushed).

    python -m tests.app.session_child PATH new|resume STEP_DEG SETTLE_S [FSIZE_LIMIT_BYTES]

:func:`forked` runs the same from a multiprocessing forkserver that has imported this module
once (the kill -9 campaign starts 31 children: without the interpreter's start-up each).
"""

from __future__ import annotations

import os
import resource
import signal
import sys
from pathlib import Path
from typing import TextIO

from app.documents import PointDoc
from app.engine import RunEngine, RunSettings
from app.plans import paper_plan
from app.session import SessionWriter
from tests.app.devices_for_tests import Det, Gonio, Lamp


def main() -> int:
    path, mode, step, settle = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
    fsize = int(sys.argv[5]) if len(sys.argv) > 5 else None
    return run(path, mode, step, settle, sys.stdout, fsize)


def forked(path: str, mode: str, step: float, settle: float, conn) -> int:
    """:func:`run` in a forkserver child, its lines written to the pipe end ``conn``."""
    out = os.fdopen(os.dup(conn.fileno()), "w", buffering=1)
    conn.close()
    return run(path, mode, step, settle, out)


def run(path: str, mode: str, step: float, settle: float, out: TextIO, fsize=None) -> int:
    plan = paper_plan(step)
    if mode == "new":
        writer = SessionWriter.create(
            path, plan, config_toml="[goniometer]\nport = 'sim'\n", sample={"name": "test mirror"}
        )
        skip = frozenset()
    else:
        # as `acquire --resume` does: a session a kill left open is recovered in place first
        from app.commands.recover import recover_in_place
        from app.session import read_session
        from app.session.reader import SessionLeftOpen

        try:
            read_session(path)
        except SessionLeftOpen:
            recover_in_place(Path(path))
        writer = SessionWriter.resume(path, plan)
        skip = writer.completed
    if fsize is not None:  # a small file-size limit: writes fail with EFBIG like a full disk
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))
    gonio = Gonio()
    eng = RunEngine(
        gonio, Lamp(), Det(gonio), plan, RunSettings(settle_s=settle, skip=skip, dark_a=1e-10)
    )

    def report(doc):
        if isinstance(doc, PointDoc):
            print(f"stored {doc.plan_index}", file=out, flush=True)

    eng.subscribe(writer, critical=True)
    eng.subscribe(report)
    stop = eng.run()
    print(f"stop {stop.exit_status} {stop.reason}", file=out, flush=True)
    return 0 if stop.exit_status == "success" else 1


if __name__ == "__main__":
    sys.exit(main())
