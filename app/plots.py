"""PNG figures for the command line (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from estimation.profile import Profile  # noqa: E402


def _heatmap(ax, phi, grid, title, label):
    s = float(phi[1] - phi[0]) if phi.size > 1 else 1.0
    ext = (phi[0] - s / 2, phi[-1] + s / 2, phi[0] - s / 2, phi[-1] + s / 2)
    im = ax.imshow(
        np.ma.masked_invalid(grid).T, origin="lower", extent=ext, cmap="magma", aspect="equal"
    )
    ax.set_xlabel("phi_i (deg)")
    ax.set_ylabel("phi_r (deg)")
    ax.set_title(title)
    ax.figure.colorbar(im, ax=ax, label=label, shrink=0.85)


def _profile(ax, profile: Profile, title="cross-section", occluders=None, **kw):
    ax.plot(profile.x, profile.z, "-o", ms=2.5, lw=1.2, **kw)
    if occluders is not None and len(occluders):
        occ = np.asarray(occluders)
        ax.plot(occ[:, 0], occ[:, 1], "x", color="crimson", ms=8, mew=2, label="occluders")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x")
    ax.set_ylabel("z")
    ax.set_title(title)


def plot_forward(path: str | Path, profile: Profile, phi, grid, quantity: str) -> None:
    """The profile and its V or BRDF heat map over (phi_i, phi_r)."""
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 4.8), gridspec_kw={"width_ratios": [1, 1.1]})
    _profile(a0, profile, f"cross-section ({profile.n_facets} facets)")
    label = "V (length)" if quantity == "visible" else "f (1/rad)"
    shown = grid if quantity == "visible" else np.log10(np.where(grid > 0, grid, np.nan))
    if quantity != "visible":
        label = "log10 f (1/rad)"
    _heatmap(
        a1,
        np.asarray(phi),
        shown,
        f"{'visible measure V' if quantity == 'visible' else 'flatland BRDF'}",
        label,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _facets_title(in_profile: int, seen: int | None) -> str:
    """The estimate's facet count as the console says it: seen by the light, then joining."""
    if seen is None or seen == in_profile:
        return f"estimated cross-section ({in_profile} facets)"
    return f"estimated cross-section ({seen} facets + {in_profile - seen} joining)"


def plot_estimate(
    path, profile: Profile, occluders, phi, V_in, V_est, n_facets: int | None = None, note: str = ""
) -> None:
    """The estimated profile with its occluders, and the input vs the estimate's V.
    ``n_facets``: the facets seen by the light, as the console counts them (the rest of the
    profile's facets are joining ones; default: all the profile's); ``note``: a line over
    the figure (e.g. that the session is partial)."""
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.6))
    if note:
        fig.suptitle(note, color="firebrick", fontsize=10)
    _profile(
        ax[0],
        profile,
        _facets_title(profile.n_facets, n_facets),
        occluders=occluders - [0, 0] if len(occluders) else None,
    )
    # draw facet normals
    mid_x = 0.5 * (profile.x[1:] + profile.x[:-1])
    mid_z = 0.5 * (profile.z[1:] + profile.z[:-1])
    nrm = np.stack([-np.diff(profile.z), np.diff(profile.x)], 1)
    nrm /= np.hypot(nrm[:, 0], nrm[:, 1])[:, None]
    scale = min(0.15 * profile.width, 1.5 * float(np.median(profile.lengths)))
    ax[0].quiver(
        mid_x,
        mid_z,
        nrm[:, 0],
        nrm[:, 1],
        angles="xy",
        scale_units="xy",
        scale=1 / scale,
        width=0.004,
        color="gray",
    )
    vmax = np.nanmax(V_in)
    _heatmap(ax[1], np.asarray(phi), V_in, "input V", "V")
    _heatmap(
        ax[2],
        np.asarray(phi),
        np.where(np.isfinite(V_in), V_est, np.nan) - V_in,
        f"estimate − input (max |.| / max V = "
        f"{np.nanmax(np.abs(np.where(np.isfinite(V_in), V_est - V_in, np.nan))) / vmax:.2g})",
        "ΔV",
    )
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_estimate_slices(
    path, profile: Profile, phi, y, model, quantity: str, flags=(), report: dict | None = None
) -> None:
    """:func:`slices_figure` written to ``path``."""
    fig = slices_figure(profile, phi, y, model, quantity, flags, report)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def slices_figure(
    profile: Profile, phi, y, model, quantity: str, flags=(), report: dict | None = None
):
    """For a lab's sparse slice (a handful of incidence angles): a stretch of the estimated
    profile (heights exaggerated so they show), then one panel per incidence with the data
    (dots) against the estimate (line) on a log scale, the lobe (≥ 1 % of the row's maximum)
    shaded, and that incidence's figures from the report (``report["regions"]``): the lobe's
    relative L2 and the rms of ln(model/data) off the lobe, in red where the model does not
    follow the data beyond their noise."""
    phi = np.asarray(phi)
    rows = np.flatnonzero(np.isfinite(y).any(axis=1))
    regions = (report or {}).get("regions", {})
    lobe_per = (report or {}).get("lobe_relative_l2", {}).get("per_incidence", {})
    off_per = regions.get("off_lobe", {}).get("log_rms_per_incidence", {})
    missed = set(regions.get("incidences_not_followed", []))
    units = {"visible": "V", "brdf": "f (1/rad)", "brdf3d": "f (1/sr)"}[quantity]
    ncol = 4
    nrow = 1 + int(np.ceil(rows.size / ncol))
    fig = plt.figure(figsize=(4.0 * ncol, 3.0 * nrow))
    gs = fig.add_gridspec(nrow, ncol)
    a0 = fig.add_subplot(gs[0, :2])
    k = min(profile.n_facets, 200)
    a0.plot(profile.x[: k + 1], profile.z[: k + 1], "-", lw=1.0)
    a0.set_xlabel("x (unit width)")
    a0.set_ylabel("z (unit width)")
    a0.set_title(f"first {k} of {profile.n_facets} facets (z not to scale)")
    a_text = fig.add_subplot(gs[0, 2:])
    a_text.axis("off")
    lines = [f"{rows.size} incidences; data (dots), estimate (line), lobe shaded"]
    lobe = regions.get("lobe", {})
    if lobe.get("relative_l2_mean") is not None:
        lines.append(
            f"lobe relative L2: mean {lobe['relative_l2_mean']:.1%}, "
            f"worst {lobe['relative_l2_worst']:.1%}"
        )
    for name in ("wings", "floor", "off_lobe"):
        r = regions.get(name, {})
        if r.get("log_rms") is not None:
            lines.append(f"{name.replace('_', '-')}: rms ln(model/data) {r['log_rms']:.3f}")
    lines += [f"flag: {f[:90]}" for f in flags]
    a_text.text(0.0, 1.0, "\n".join(lines), va="top", fontsize=8, family="monospace", wrap=True)
    for n, i in enumerate(rows):
        ax = fig.add_subplot(gs[1 + n // ncol, n % ncol])
        sel = np.isfinite(y[i])
        yi, mi, x = y[i, sel], model[i, sel], phi[sel]
        top = float(np.max(yi)) if yi.size else 0.0
        if top > 0:
            inlobe = yi >= 0.01 * top
            if inlobe.any():
                ax.axvspan(x[inlobe].min(), x[inlobe].max(), color="0.9", lw=0)
        ax.semilogy(x, np.where(yi > 0, yi, np.nan), ".", ms=2.5, color="0.25", label="data")
        ax.semilogy(x, np.where(mi > 0, mi, np.nan), "-", lw=1.1, color="tab:red",
                    label="estimate")  # fmt: skip
        key = f"{phi[i]:.10g}"
        parts = [f"phi_i {phi[i]:.4g}°"]
        if key in lobe_per:
            parts.append(f"lobe {lobe_per[key]:.1%}")
        if off_per.get(key) is not None:
            parts.append(f"off ln-rms {off_per[key]:.2f}")
        ax.set_title(", ".join(parts), fontsize=8, color="firebrick" if key in missed else "k")
        ax.set_xlabel("phi_r (deg)", fontsize=8)
        ax.set_ylabel(units, fontsize=8)
        ax.tick_params(labelsize=7)
        if n == 0:
            ax.legend(fontsize=7, loc="lower center")
    fig.tight_layout()
    return fig
