"""File → Export: the estimate as a profile CSV or (two planes or more) a 3-D structure PLY, the
views as PNG figures, and the data shown as the in-plane V CSV.

The writers are the command line's: :func:`estimation.csvio.write_profile` (as ``microbrdf
estimate --out P.csv``), :meth:`estimation.structure3d.Structure3D.to_ply` after
:func:`estimation.assembly.assemble` (as ``--out S.ply``); the V CSV follows the interchange
format (docs/conventions.md §4: only attempted samples are rows, a failed one has an empty
value), so ``estimate`` and :func:`estimation.csvio.read_brdf` read it back. Every file is
written atomically (:mod:`common.atomic`): complete, or not at all.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from PySide6.QtCore import QBuffer, QIODevice
from PySide6.QtWidgets import QWidget

from app.gui.rundata import RunData
from common.atomic import Outputs, write_atomic
from estimation.csvio import write_profile
from estimation.errors import InputError
from estimation.profile import Profile


def _usable(results: Mapping[float, Any]) -> dict[float, Any]:
    return {t: r for t, r in sorted(results.items()) if r.estimate is not None and len(r.x) > 1}


def export_profile_csv(path: str | Path, result: Any, source: str = "") -> Path:
    """One plane's live estimate (:class:`app.run.live_estimate.LiveResult`, unit width) as a
    profile CSV with the command line's comments."""
    if result is None or result.estimate is None:
        raise InputError("no estimate to export yet")
    prof = Profile(np.asarray(result.x, float), np.asarray(result.z, float))
    comments = [
        f"estimated by microbrdf gui from {source or 'the data shown'} after "
        f"{result.point_count} points, plane theta {result.theta_deg:g} deg",
        "quantity: visible",
        f"residual_rms: {result.residual_rms:.17g}",
    ]
    with Outputs() as out:
        write_profile(out.add(path, "export"), prof, comments=comments)
    return Path(path)


def export_structure_ply(path: str | Path, results: Mapping[float, Any], step_deg: float) -> Path:
    """The live estimates of two planes or more assembled into the 3-D structure (paper §3.6)
    and written as ``estimate --out S.ply`` writes it."""
    from estimation.assembly import PlaneEstimates, assemble

    usable = _usable(results)
    if len(usable) < 2:
        raise InputError(
            f"a 3-D structure needs estimates in at least two planes; there are {len(usable)} "
            "(export one plane as a profile CSV)"
        )
    thetas = list(usable)
    grids = np.array([usable[t].V for t in thetas], dtype=float)
    planes = PlaneEstimates.from_estimates(
        thetas, [usable[t].estimate for t in thetas], step_deg, grids
    )
    structure = assemble(planes)
    with Outputs() as out:
        structure.to_ply(out.add(path, "export"))
    return Path(path)


def v_rows(data: RunData) -> list[str]:
    """The data's samples as V CSV rows (``phi_i_deg,phi_r_deg,value,theta_deg``): each
    attempted grid cell once, in the order first measured, with the V the estimator sees (the
    mean of its repeats); a cell with no good reading has an empty value."""
    seen: set[tuple[float, int, int]] = set()
    rows = ["phi_i_deg,phi_r_deg,value,theta_deg"]
    for theta, phi_i, phi_r, _v, _s, _status in data.rows:
        g = data.plane(theta)
        cell = g.cell(phi_i, phi_r)
        if cell is None or (g.theta_deg, *cell) in seen:
            continue
        seen.add((g.theta_deg, *cell))
        v = g.V[cell]
        value = format(float(v), ".17g") if np.isfinite(v) else ""
        rows.append(f"{g.phi[cell[0]]:.12g},{g.phi[cell[1]]:.12g},{value},{g.theta_deg:.12g}")
    return rows


def export_v_csv(path: str | Path, data: RunData | None) -> Path:
    """The data shown (a run's or a session's points) as the in-plane V CSV."""
    if data is None or not len(data):
        raise InputError("no points to export")
    if not data.calibrated or not any(np.isfinite(g.V).any() for g in data.planes.values()):
        raise InputError("no V to export: the points have no calibration (no reference)")
    write_atomic(path, "\n".join(v_rows(data)) + "\n")
    return Path(path)


def png_bytes(widget: QWidget) -> bytes:
    """The widget as drawn, a PNG."""
    buf = QBuffer()
    buf.open(QIODevice.OpenModeFlag.WriteOnly)
    if not widget.grab().save(buf, "PNG"):
        raise InputError("the figure could not be rendered as PNG")
    return bytes(buf.data())


def export_figures(folder: str | Path, widgets: Mapping[str, QWidget]) -> list[Path]:
    """Each widget to ``<folder>/<name>.png``, all or none."""
    folder = Path(folder)
    paths = [folder / f"{name}.png" for name in widgets]
    with Outputs() as out:
        for p, w in zip(paths, widgets.values(), strict=True):
            out.write_bytes(p, png_bytes(w), "export")
    return paths
