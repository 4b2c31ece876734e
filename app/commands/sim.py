"""``microbrdf sim serve``: the simulated instrument as standalone devices (docs/simulator.md).

    microbrdf sim serve [--sample PROFILE.csv] [--speed real|fast] [--ready-file FILE]

Starts the emulated Dynamixel bus (pty), the Modbus TCP lamp controller (127.0.0.1, a free port)
and the SCPI picoammeter (pty) in one process, prints (and writes to ``--ready-file``) a JSON
object with their addresses and the path of a generated instrument config, and runs until
SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from common.numbers import float_arg


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sim",
        help="the simulated instrument as standalone devices",
        description="Emulated devices that speak the real protocols, for other software.",
    )
    inner = p.add_subparsers(dest="sim_command", metavar="ACTION")
    s = inner.add_parser(
        "serve",
        help="run the emulated devices until SIGINT/SIGTERM",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    s.add_argument("--sample", type=Path, default=None, help="profile CSV (default: bundled)")
    s.add_argument("--speed", choices=("real", "fast"), default="real", help="device clock")
    s.add_argument("--ready-file", type=Path, default=None, help="write the JSON here")
    s.add_argument(
        "--acceptance-deg",
        type=float_arg(0.0, 90.0, lo_open=True),
        default=None,
        help="detector acceptance (1)",
    )
    s.add_argument(
        "--noise", type=float_arg(0.0, 1.0), default=None, help="relative photocurrent noise"
    )
    s.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.config import config_from_dict
    from drivers.sim.serve import serve

    return serve(args, validate=config_from_dict)
