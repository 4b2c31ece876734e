"""The simulator's sample changer (:class:`drivers.base.SampleChanger`): a calibration artefact
is a virtual sample put straight into the emulated beam — no operator."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from drivers.base import Artefact, Prompt
from drivers.sim.virtual_sample import LambertianStandard, MirrorSample, VirtualSample


def virtual_artefact(a: Artefact) -> VirtualSample:
    """The virtual sample standing for an artefact."""
    if a.kind == "standard":
        return LambertianStandard(a.rho, width=a.width)
    if a.kind == "mirror":
        return MirrorSample(width=a.width, beam_divergence_deg=a.beam_divergence_deg, ior=a.ior)
    raise ValueError(f"unknown artefact {a.kind!r}")


class SimSampleChanger:
    """``get()`` / ``put(sample)``: what is in the emulated beam. :meth:`restore` puts back what
    was there before the first :meth:`place`."""

    def __init__(self, get: Callable[[], Any], put: Callable[[Any], None]) -> None:
        self._get = get
        self._put = put
        self._previous: Any = None

    def place(self, artefact: Artefact, message: str, prompt: Prompt | None = None) -> None:
        if self._previous is None:
            self._previous = self._get()
        self._put(virtual_artefact(artefact))

    def restore(self) -> None:
        if self._previous is not None:
            prev, self._previous = self._previous, None
            self._put(prev)
