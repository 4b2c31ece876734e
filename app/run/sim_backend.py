"""The simulated backend of :func:`app.run.factory.build_instrument`: the emulators started in
this process, reached through the SAME real drivers as hardware
(:class:`app.instrument.Instrument`).

:class:`SimulatedInstrument` starts the emulators (:class:`drivers.sim.serve.SimDevices`: Dynamixel
bus on a pty, Modbus lamp on 127.0.0.1, SCPI meter on a pty), writes their ports into a config
and builds the real drivers from it. Only what is in the beam (the simulator's sample changer,
:class:`drivers.sim.sample_changer.SimSampleChanger`), the settle clock and the detector's
acceptance differ; the drivers cannot tell. ``zero_error_deg`` puts a deliberate true zero error
on the arms (the true angle is the configured one plus the error) for a mirror-zero calibration
to find.

It is an application object (an :class:`~app.instrument.Instrument` built from the application's
config) on top of the emulated devices, so it lives in ``app/`` and ``drivers/sim/`` imports
nothing from ``app/``. Only the factory imports it (import-linter: ``.importlinter``), and only
when the simulated backend is chosen.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from app.config import config_from_dict
from app.instrument import Instrument
from common.tomlfile import dump_toml
from drivers.base import SampleChanger
from drivers.sim.sample_changer import SimSampleChanger
from drivers.sim.virtual_sample import ProfileSample, VirtualSample
from estimation.profile import Profile


class SimulatedInstrument(Instrument):
    """The emulated devices started in this process, reached through the real drivers.

    ``sample``: a profile (or any virtual sample; None: the bundled default); ``speed``:
    ``fast`` (virtual time) or ``real``; ``noise_rel``: relative photocurrent noise;
    ``zero_error_deg``: axis → true minus configured zero (deg); ``acceptance_deg``: detector
    acceptance s (deg; set it to the plan's step); ``base``: a config dict
    (default config/simulated.toml); ``use_pty``: None → a pty where the OS has them, else the
    in-process port handler.
    """

    simulated = True

    def __init__(
        self,
        sample: Profile | VirtualSample | None = None,
        *,
        speed: str | None = None,
        noise_rel: float | None = None,
        zero_error_deg: Mapping[str, float] | None = None,
        acceptance_deg: float | None = None,
        seed: int | None = None,
        base: Mapping[str, Any] | None = None,
        use_pty: bool | None = None,
        sample_name: str = "",
        sample_path: str | Path | None = None,
    ) -> None:
        from drivers.sim.serve import SimDevices, SimOptions, load_sample, simulator_base

        over: dict[str, Any] = {}
        for k, v in (
            ("noise_rel", noise_rel),
            ("zero_error_deg", dict(zero_error_deg) if zero_error_deg else None),
            ("acceptance_deg", acceptance_deg),
            ("seed", seed),
        ):
            if v is not None:
                over[k] = v
        if base is None:
            d = simulator_base(speed=speed, overrides=over)
        else:
            d = dict(base)
            d["simulator"] = {**dict(d.get("simulator", {})), **over}
            if speed is not None:
                d["simulator"]["speed"] = speed
        if sample is None:
            from drivers.sim.serve import DEFAULT_SAMPLE

            sample_path = sample_path or DEFAULT_SAMPLE
            prof, name = load_sample(sample_path)
            sample = prof
            sample_name = sample_name or name
        self.sample_path = Path(sample_path).resolve() if sample_path else None
        self.sample_name = sample_name
        self.sample_under_test: VirtualSample = (
            ProfileSample(sample) if isinstance(sample, Profile) else sample
        )
        d.setdefault("sample", {})
        if sample_name:
            d["sample"]["name"] = sample_name
        options = SimOptions.from_dict(d.get("simulator", {}))
        self.devices = SimDevices(d, self.sample_under_test, options, use_pty=use_pty)
        self.devices.start()
        try:
            cfg_dict = self.devices.config_dict()
            config = config_from_dict(cfg_dict, "<simulated instrument>", dump_toml(cfg_dict))
            handler = None
            if not self.devices.use_pty:
                from drivers.sim.dynamixel_inprocess import InProcessPortHandler

                handler = InProcessPortHandler(self.devices.bus)
            super().__init__(config, port_handler=handler)
        except Exception:
            self.devices.stop()
            raise

    @property
    def options(self):
        return self.devices.options

    @property
    def clock(self):
        return self.devices.clock

    @property
    def world(self):
        """The virtual world (sample, acceptance) the emulated detector measures."""
        return self.devices.world

    @property
    def sample(self) -> VirtualSample:
        """What is in the beam now."""
        return self.devices.sample

    @property
    def acceptance_deg(self) -> float:  # type: ignore[override]
        """The emulated detector's acceptance s (deg)."""
        return float(self.devices.world.acceptance_deg)

    def _sample_changer(self) -> SampleChanger:
        """The simulator's: a virtual artefact straight into the emulated beam."""
        return SimSampleChanger(lambda: self.devices.sample, self.set_sample)

    @property
    def sleep(self) -> Callable[[float], None] | None:
        # fast: the settle passes in virtual time (what the devices' clock measures)
        return self.devices.clock.advance if self.devices.options.speed == "fast" else None

    def prepare_for(self, plan: Any) -> None:
        """The emulated detector's acceptance is set to the plan's step (the grid convention)."""
        step = plan.step_deg
        if step is not None and math.isfinite(step):
            self.set_acceptance(float(step))

    def session_metadata(self) -> dict[str, Any]:
        o = self.devices.options
        meta: dict[str, Any] = {
            "simulated": True,
            "speed": o.speed,
            "noise_rel": o.noise_rel,
            "seed": o.seed,
            "zero_error_deg": dict(o.zero_error_deg),
            "acceptance_deg": float(self.devices.world.acceptance_deg),
        }
        if self.sample_path is not None:
            meta["sample_profile"] = str(self.sample_path)
        return meta

    def sample_info(self) -> dict[str, Any]:
        info: dict[str, Any] = {"name": self.sample_name or "unnamed"}
        if self.sample_path is not None:
            info["profile"] = str(self.sample_path)
        return info

    def set_sample(self, sample: Profile | VirtualSample) -> None:
        """Put a simulated mirror / standard / profile in the beam."""
        self.devices.set_sample(ProfileSample(sample) if isinstance(sample, Profile) else sample)

    def set_acceptance(self, acceptance_deg: float) -> None:
        self.devices.set_acceptance(acceptance_deg)

    def close(self) -> None:
        if self._closed:
            return
        try:
            super().close()
        finally:
            self.devices.stop()
