"""Child process for the GUI's follow test: writes an adaptive session's decisions batch by
batch, on command, as another process's run would (SWMR).

    python -m tests.gui.decision_writer PATH

Reads lines from stdin: ``batch N K`` appends batch N with K point decisions, ``stop`` appends
a stop row, ``quit`` closes the session; each is answered ``ok`` once written and flushed.
"""

from __future__ import annotations

import sys
import time

from app.documents import DecisionDoc
from app.plans import resolve_plan
from app.plans.adaptive import Decision
from app.session import SessionWriter

STOP = "stop: every plane done"


def main() -> int:
    plan = resolve_plan("adaptive@2")
    writer = SessionWriter.create(sys.argv[1], plan, limits=None)
    index = 0
    for line in sys.stdin:
        words = line.split()
        if not words:
            continue
        if words[0] == "batch":
            batch, k = int(words[1]), int(words[2])
            reason = "survey: near-retro" if batch == 1 else "sweep: h = 10 deg, shadow edge"
            rows = []
            for _ in range(k):
                rows.append(Decision(batch, index, 90.0, 20.0 + index, 40.0 + index, reason, 0.02))
                index += 1
            writer(DecisionDoc("u", batch, time.time(), batch, tuple(rows), 0.02, 60.0))
        elif words[0] == "stop":
            row = Decision(99, -1, 90.0, float("nan"), float("nan"), STOP, 0.004)
            writer(DecisionDoc("u", 99, time.time(), 99, (row,), 0.004, 0.0, STOP))
        elif words[0] == "quit":
            writer.finish("success", STOP)
            print("ok", flush=True)
            return 0
        print("ok", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
