"""One way to build an instrument: :func:`build_instrument` (issue 24).

``backend="hardware"``: :class:`app.instrument.Instrument` from a config file (or a config's
text); ``backend="simulated"``: the simulated instrument (emulated devices behind real ports,
reached through the same drivers), with a config's tables when one is given. This is the only
production module that imports ``drivers.sim`` (import-linter checks it: ``.importlinter``), and
it does so only when the simulated backend is chosen, so a hardware instrument never loads the
simulator. The command line (``acquire``, ``calibrate``) and the GUI build their instruments
here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from common.errors import InputError

Backend = Literal["hardware", "simulated"]


def build_instrument(
    config: str | Path | None = None,
    backend: Backend = "hardware",
    *,
    config_text: str = "",
    sample: str | Path | None = None,
    connect: bool = False,
    **simulator: Any,
) -> Any:
    """An instrument (connected when ``connect``; the caller closes it).

    Hardware: ``config`` (a TOML path) or ``config_text`` (a config stored in a session).
    Simulated: ``sample`` (a profile CSV in the beam; None: the bundled one), ``config`` (its
    tables, optional) and the simulator's options (``speed``, ``noise_rel``,
    ``zero_error_deg``, ``acceptance_deg``, ``seed``)."""
    if backend == "simulated":
        from app.run.sim_backend import SimulatedInstrument
        from drivers.sim.serve import DEFAULT_SAMPLE, load_sample

        base = None
        if config:
            from app.config import read_toml

            base = read_toml(config)
        path = sample if sample is not None else DEFAULT_SAMPLE
        profile, name = load_sample(path)
        inst: Any = SimulatedInstrument(
            profile, base=base, sample_name=name, sample_path=path, **simulator
        )
    elif backend == "hardware":
        from app.config import load_config, parse_config
        from app.instrument import Instrument

        if config:
            cfg = load_config(config)
        elif config_text:
            cfg = parse_config(config_text, "config stored in the session")
        else:
            raise InputError("instrument: choose a config file (or the simulated instrument)")
        inst = Instrument(cfg)
    else:
        raise InputError(f"instrument backend {backend!r}: 'hardware' or 'simulated'")
    if connect:
        try:
            inst.connect()
        except Exception:
            inst.close()
            raise
    return inst


def default_sample() -> Path:
    """The profile in the simulated instrument's beam when none is given."""
    from drivers.sim.serve import DEFAULT_SAMPLE

    return Path(DEFAULT_SAMPLE)
