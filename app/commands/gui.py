"""``microbrdf gui``: the desktop application (app/gui, docs/gui.md).

microbrdf gui [SESSION.h5] [--simulated] [--config FILE] [--plan SPEC]
microbrdf gui --simulated [--plan P] [--sample P.csv] [--out S.h5] --screenshot PNG
              --after-points N|end
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "gui",
        help="the desktop application (acquire, watch, estimate, replay)",
        description=(
            "Open the microbrdf window. With SESSION.h5 it replays that session (following it "
            "while it is written). --simulated connects the simulated instrument, --config a "
            "real one (or, with --simulated, the simulated instrument with that config's "
            "tables). --screenshot PNG --after-points N starts the plan on the simulated "
            "instrument, saves the window to PNG once N points are in, and exits 0."
        ),
    )
    p.add_argument("session", nargs="?", default=None, help="a session file to open")
    p.add_argument("--simulated", action="store_true", help="connect the simulated instrument")
    p.add_argument("--config", default=None, help="instrument config TOML")
    p.add_argument(
        "--plan",
        default="paper@5",
        help="plan to preselect: paper, paper@S or a plan TOML (default paper@5)",
    )
    p.add_argument(
        "--screenshot",
        default=None,
        metavar="PNG",
        help="grab the window to PNG after --after-points points, then exit",
    )
    p.add_argument(
        "--after-points",
        default="100",
        metavar="N|end",
        help="points to wait for before --screenshot (default 100); 'end': run the plan to "
        "its end, grab once the session is closed, exit 0 when the run succeeded",
    )
    p.add_argument("--sample", default=None, help="profile CSV of the simulated sample")
    p.add_argument("--out", default=None, help="session file of the run (.h5)")
    p.add_argument(
        "--timeout",
        type=float,
        default=120.0,
        help="give up a --screenshot after this many seconds (default 120)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.gui.app import run_gui
    from estimation.errors import InputError

    after: int | str = args.after_points
    if after != "end":
        try:
            after = int(after)
        except ValueError:
            raise InputError(f"--after-points: a number or 'end', not {after!r}") from None
        if after < 1:
            raise InputError("--after-points: must be at least 1")
    return run_gui(
        args.session,
        simulated=args.simulated,
        config=args.config,
        plan=args.plan,
        screenshot=args.screenshot,
        after_points=after,
        timeout_s=args.timeout,
        sample=args.sample,
        out=args.out,
    )
