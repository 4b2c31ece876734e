"""How to run a plan (:class:`RunSettings`): what the engine and the plans it runs share, in a
module of its own so that a plan needs no import of the engine (app.engine imports the plans).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from app.plans.check import Limits, MotionParams


@dataclass(frozen=True)
class RunSettings:
    """How to run a plan.

    ``settle_s``: wait after each move (s); ``n_average``: detector samples per point;
    ``dark_a``: dark current subtracted (A); ``lamp_intensity``: lamp set point (fraction);
    ``lamp_timeout_s``: warm-up limit (s); ``move_timeout_s``: per-move limit (s, None: driver's);
    ``park``: axis → degrees to park the arms at on abort/finish (None: 20/160 deg, mirrored on
    the upper side); ``skip``: plan indices already measured (resume); ``order``: plan indices
    in visiting order (None: :func:`app.plans.ordering.order_points`); ``sleep``: how to wait
    ``settle_s`` (None: an interruptible wall-clock wait; a simulated clock's ``advance`` for
    emulators); ``clock``: time stamps (epoch s).
    """

    settle_s: float = 0.2
    n_average: int = 1
    dark_a: float = 0.0
    lamp_intensity: float = 1.0
    lamp_timeout_s: float = 120.0
    move_timeout_s: float | None = None
    park: Mapping[str, float] | None = None
    park_on_success: bool = True
    skip: frozenset[int] = frozenset()
    order: Sequence[int] | None = None
    limits: Limits = field(default_factory=Limits)
    motion: MotionParams = field(default_factory=MotionParams)
    config_toml: str = ""
    metadata: Mapping[str, Any] = field(default_factory=dict)
    sleep: Callable[[float], None] | None = None
    clock: Callable[[], float] = time.time
