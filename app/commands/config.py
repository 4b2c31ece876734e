"""``microbrdf config check FILE``: validate an instrument config without touching any device.

Exit status 0 when the file is valid (a summary is printed), 2 with one line naming the file,
the table and key, and the problem otherwise.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from app.config import load_config


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "config",
        help="check an instrument config (TOML)",
        description="Instrument configs: `config check FILE` validates one (exit 2 on an error).",
    )
    inner = p.add_subparsers(dest="config_command", metavar="ACTION")
    c = inner.add_parser("check", help="validate a config file", description=__doc__)
    c.add_argument("file", type=Path, help="instrument config (TOML)")
    c.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.file)
    g, ls, d, r = cfg.goniometer, cfg.light_source, cfg.detector, cfg.run
    axes = ", ".join(
        f"{a.name}=ID {a.servo_id} ({a.min_deg:g}..{a.max_deg:g} deg, gear {a.gear_ratio:g})"
        for a in g.axes
    )
    print(f"{args.file}: OK — instrument '{cfg.name}'")
    print(
        f"  goniometer  {g.port} @ {g.baudrate} baud; {axes}; arms >= {g.min_separation_deg:g} deg"
    )
    print(f"  lamp        {ls.endpoint}")
    print(f"  detector    {d.port} @ {d.baudrate} baud, NPLC {d.nplc:g}")
    print(
        f"  run         settle {r.settle_s:g} s, {r.n_average} reading(s)/point, "
        f"lamp {r.lamp_intensity:g}, live estimate every {r.estimate_every or 'never'}"
    )
    if cfg.simulator:
        print("  note        [simulator] is only read by the simulated instrument")
    return 0
