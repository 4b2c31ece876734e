"""``microbrdf forward``: a profile's visible measure V or flatland BRDF on the grid."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from estimation.csvio import read_profile, read_profile_comments, write_brdf
from estimation.errors import InputError
from estimation.forward import visible_measure
from estimation.fresnel import parse_index
from estimation.grid import check_step, grid_angles
from estimation.quantities import profile_quantity


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "forward",
        help="compute V or the flatland BRDF of a profile",
        description=(
            "Compute the visible measure V(phi_i, phi_r) of a cross-section (the paper's f_r, "
            "eq. 2/8) on the grid phi = s, 2s, ... < 180, or the flatland BRDF (1/rad) from it "
            "or the in-plane 3-D BRDF (1/sr), docs/brdf3d.md; angles: docs/conventions.md §3. "
            "Writes every grid pair as a CSV row."
        ),
    )
    p.add_argument("profile", type=Path, help="profile CSV (x,z) or two-column text")
    p.add_argument("--out", type=Path, required=True, help="output BRDF CSV")
    p.add_argument("--step-deg", type=float, default=1.0, help="grid step s in degrees (1)")
    p.add_argument(
        "--quantity",
        choices=("visible", "brdf", "brdf3d"),
        default="visible",
        help="V (length unit of the profile), the flatland BRDF f (1/rad), or the in-plane 3-D "
        "BRDF (1/sr) of an isotropic surface whose sections are the profile (docs/brdf3d.md)",
    )
    p.add_argument(
        "--ior",
        default=None,
        help="refractive index for Fresnel (e.g. 1.5 or 1.2+7.3j); default: the profile file's "
        "'# ior:' line (written by estimate), else an ideal mirror F=1",
    )
    p.add_argument(
        "--diffuse",
        default=None,
        help="Lambertian albedo added to a BRDF (default: the profile file's "
        "'# diffuse_albedo:' line, written by estimate; else 0); 'none' for the facets alone",
    )
    p.add_argument("--periodic", action="store_true", help="treat the profile as one period")
    p.add_argument("--plot", type=Path, default=None, help="also write a PNG heat map")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """The outputs (--out, --plot) are written atomically, all or none (common/atomic.py)."""
    from common.atomic import run_with_outputs

    return run_with_outputs(args, {"out": "--out", "plot": "--plot"}, [args.profile], _run)


def _run(args: argparse.Namespace) -> int:
    try:
        g = check_step(args.step_deg)
    except InputError as exc:
        raise InputError(f"--step-deg: {exc}") from None
    profile = read_profile(args.profile, periodic=True if args.periodic else None)
    meta = read_profile_comments(args.profile)
    ior_text = args.ior if args.ior is not None else meta.get("ior")
    try:
        n = parse_index(ior_text)
    except ValueError:
        where = "--ior" if args.ior is not None else f"{args.profile}: '# ior:'"
        raise InputError(f"{where}: {ior_text!r} is not a refractive index") from None
    diffuse = _diffuse(args, meta)
    if args.plot is not None:
        check_plot_path(args.plot)
    if profile.n_facets * g > MAX_FACET_DIRECTIONS:
        raise InputError(
            f"{args.profile}: {profile.n_facets} facets on a grid of {g} angles is more work "
            f"than supported ({MAX_FACET_DIRECTIONS:.0e} facet-directions)"
        )
    phi = grid_angles(args.step_deg)
    grid = visible_measure(profile, args.step_deg)
    if args.quantity != "visible":
        pi, pr = np.meshgrid(phi, phi, indexing="ij")
        try:
            grid = profile_quantity(profile, grid, pi, pr, args.step_deg, args.quantity, n, diffuse)
        except InputError as exc:
            raise InputError(f"{args.profile}: {exc}") from None
    elif diffuse:
        raise InputError("--diffuse: a Lambertian part has no visible measure (use a BRDF)")
    try:
        write_brdf(args.out, phi, grid)
    except OSError as exc:
        raise InputError(f"{args.out}: cannot write ({exc.strerror})") from None
    if args.plot:
        from app.plots import plot_forward

        plot_forward(args.plot, profile, phi, grid, args.quantity)
    return 0


#: Largest facets × grid angles `forward` takes (about 10 s and 2 GB of the forward model).
MAX_FACET_DIRECTIONS = 2e8


def _diffuse(args, meta) -> float:
    text = args.diffuse if args.diffuse is not None else meta.get("diffuse_albedo", "0")
    if args.quantity == "visible" and args.diffuse is None:
        return 0.0
    if str(text).strip().lower() == "none":
        return 0.0
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (np.isfinite(value) and value >= 0):
        where = "--diffuse" if args.diffuse is not None else f"{args.profile}: '# diffuse_albedo:'"
        raise InputError(f"{where}: {text!r} is not an albedo (a number >= 0)")
    return value


def check_plot_path(path: Path) -> None:
    """A plot path must end in a format matplotlib writes and lie in an existing folder."""
    if path.suffix.lower() not in (".png", ".pdf", ".svg", ".jpg", ".jpeg"):
        raise InputError(f"{path}: --plot writes .png, .pdf, .svg or .jpg, not {path.suffix!r}")
    if not path.parent.resolve().is_dir():
        raise InputError(f"{path}: --plot: the folder {path.parent} does not exist")
