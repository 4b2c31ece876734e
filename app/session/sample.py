"""The sample a simulated resume puts in the beam: the one the session stores (issue 27 §6).

A session's paths are data, not instructions. ``metadata.sample_profile`` and
``/entry/sample/name`` say where a profile came from; they are never opened. A simulated resume
measures the cross-section embedded in the session at its creation
(``/entry/sample/profile``: x, z and whether it is periodic), scaled to unit width as the
simulated instrument does with a profile file. What it cannot rebuild from the file it refuses
in one line (exit 2), unless the operator names the sample with ``--sample PROFILE.csv``:

- a session without an embedded profile (format 1, or a file whose profile could not be read);
- a profile whose periodicity was not recorded and cannot be told from its ends (first z equal
  to last z: either could be meant).

An operator's ``--sample`` for a session that embeds a profile must be that same profile (the
points of one session are of one sample).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path, PurePath
from typing import Any

import numpy as np

from common.errors import InputError
from estimation.profile import Profile


@dataclass(frozen=True)
class StoredSample:
    """The stored sample, ready for the beam: ``profile`` at unit width, and its ``name``."""

    profile: Profile
    name: str


def _unit_width(prof: Profile, where: str) -> Profile:
    w = prof.width
    if not w > 0:
        raise InputError(f"{where}: the stored sample profile has zero width")
    return Profile(prof.x / w, prof.z / w, prof.periodic)


def stored_sample(
    session: Any, where: str | Path, periodic_if_unknown: bool | None = None
) -> StoredSample | None:
    """The sample ``session`` embeds (a :class:`app.session.Session`), or None when it embeds
    none. ``InputError`` when the embedded data do not make a profile or its periodicity is
    unknown (and ``periodic_if_unknown`` None: nobody said)."""
    rec = getattr(session, "sample_profile", None)
    if not rec:
        return None
    x = np.asarray(rec.get("x"), dtype=float)
    z = np.asarray(rec.get("z"), dtype=float)
    periodic = rec.get("periodic")
    if periodic is None:
        periodic = periodic_if_unknown
    if x.ndim != 1 or x.shape != z.shape or x.size < 2:
        raise InputError(f"{where}: the stored sample profile is not a list of (x, z) vertices")
    if periodic is None:
        if z[0] == z[-1]:
            raise InputError(
                f"{where}: the stored sample profile does not say whether it is periodic (a "
                "session made before that was stored); give the sample with --sample PROFILE.csv"
            )
        periodic = False  # a periodic profile ends at its first height: this one is finite
    try:
        prof = Profile(x, z, bool(periodic))
    except InputError as exc:
        raise InputError(f"{where}: the stored sample profile: {exc}") from None
    file_name = str(rec.get("file_name") or "")
    name = PurePath(file_name).stem or str(getattr(session, "sample", {}).get("name") or "")
    return StoredSample(_unit_width(prof, str(where)), name or "stored sample")


def resume_sample(
    session: Any, where: str | Path, operator_sample: str | Path | None
) -> StoredSample | None:
    """What a simulated resume of ``session`` (read from ``where``) measures.

    None: the operator's ``--sample`` file (``operator_sample``), when the session embeds no
    profile or embeds that same one. Otherwise the stored sample. Refused (``InputError``, one
    line): a session that embeds none and no ``--sample``; a ``--sample`` other than the
    stored one."""
    if operator_sample is None:
        stored = stored_sample(session, where)
        if stored is None:
            raise InputError(
                f"{where}: a simulated resume measures the sample the session stores, and this "
                "session stores no sample profile (only a file name or path, which is not "
                "opened); give the sample with --sample PROFILE.csv"
            )
        return stored
    from estimation.csvio import read_profile

    given = _unit_width(read_profile(operator_sample), str(operator_sample))
    # a periodicity the session did not record is the operator's file's (its x, z must match)
    stored = stored_sample(session, where, periodic_if_unknown=given.periodic)
    if stored is None:
        return None  # the operator's explicit choice
    same = (
        given.periodic == stored.profile.periodic
        and given.x.shape == stored.profile.x.shape
        and np.allclose(given.x, stored.profile.x, rtol=1e-12, atol=1e-12)
        and np.allclose(given.z, stored.profile.z, rtol=1e-12, atol=1e-12)
    )
    if not same:
        raise InputError(
            f"--sample: {operator_sample} is not the sample {where} stores "
            f"({stored.name}); a resumed session measures the same sample (drop --sample)"
        )
    return stored


__all__ = ["StoredSample", "resume_sample", "stored_sample"]
