"""The 3-D forward model: a height field of mirror triangles, shadowing and masking by ray casting.

It checks the cross-section (flatland) model against 3-D physics. Definitions and derivation:
docs/forward3d.md. In short, for the plane theta (CONVENTIONS.md §1; e_x = (1, 0, 0),
e_θ = (0, cos θ, sin θ), plane normal m_θ = (0, −sin θ, cos θ)) a triangle of unit normal n has

* in-plane angle alpha = atan2(n·e_θ, n·e_x) (degrees; the angle of n projected on the plane);
* tilt beta = asin(n·m_θ) out of the plane.

A sample (phi_i, phi_r) of the grid phi = s, 2s, … collects the triangles with alpha in
[h − s/4, h + s/4), h = (phi_i + phi_r)/2 (the flatland bin), whose mirror image of the light
leaves the plane by an angle psi = asin(sin 2β · cos θd) in [−T/2, T/2) (T the detector's
out-of-plane acceptance, default T = s; θd = (phi_i − phi_r)/2). The **3-D visible measure**
V3(θ; phi_i, phi_r) is the true area of those triangles that is lit from ω_i and seen from ω_r
(area unit of the height field), and the **3-D BRDF** (1/sr) is

    f3 = F(θd) · V3 · cos θd / (A · cos θ_i · cos θ_r · s · T)

with A the footprint area of the grid, cos θ_i = sin phi_i · sin θ (likewise r), s and T in
radians. For a surface extruded along y, z(x, y) = p(x), in the plane θ = 90°: V3 / W_y = V of p
(CONVENTIONS.md §3) and f3 = f / T.
"""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from estimation.errors import InputError
from estimation.fresnel import fresnel_reflectance
from estimation.grid import check_step, grid_angles, half_vector_bin
from estimation.heightmap import MAGIC as GSF_MAGIC

#: Relative tolerance for a uniform coordinate grid (x, y arrays of an .npz height field).
UNIFORM_TOL = 1e-6
#: Default sampling of each triangle: lines per triangle and points per line.
DEFAULT_SAMPLES = 6
#: Bisection steps for a lit/unlit boundary between two sample points (2^-30 of their spacing).
N_BISECT = 30
#: Triangles per block when the (triangle × phi_i) pair table is built (bounds memory).
_BLOCK = 8192


#: the largest height field accepted (nodes): the cost grows with the triangles, and 128×128
#: already takes ~20 s, so a larger field is refused at once instead of running for hours
MAX_NODES = 512 * 512
#: the most a height-field file may hold (MAX_NODES float64 heights take 2 MiB)
MAX_FILE_BYTES = 64 << 20


@dataclass(frozen=True, eq=False)
class HeightField:
    """A height field on a regular grid: ``z[j, i]`` is the height at (x_i, y_j) = (i·dx, j·dy).

    Rows run along y, columns along x (``numpy.meshgrid(x, y)`` order). Lengths in one unit.
    """

    z: np.ndarray
    dx: float = 1.0
    dy: float = 1.0

    def __post_init__(self) -> None:
        z = np.asarray(self.z)
        if z.dtype.kind not in "biuf":
            raise InputError(f"the heights must be real numbers, got dtype {z.dtype}")
        if z.ndim == 2 and z.size > MAX_NODES:  # before the copy
            raise InputError(
                f"the height field is too large ({z.shape[0]}×{z.shape[1]} nodes; at most "
                f"{MAX_NODES:,}, e.g. 512×512: 128×128 already takes ~20 s)"
            )
        z = np.array(z, dtype=float, copy=True)
        if z.ndim != 2:
            raise InputError(f"the height field must be a 2-D array, got {z.ndim}-D {z.shape}")
        if z.shape[0] < 2 or z.shape[1] < 2:
            raise InputError(
                f"the height field is too small ({z.shape[0]}×{z.shape[1]} nodes); "
                "it needs at least 2×2"
            )
        bad = ~np.isfinite(z)
        if bad.any():
            r, c = np.unravel_index(int(np.argmax(bad)), z.shape)
            raise InputError(f"the height at row {r}, column {c} is not finite ({z[r, c]})")
        for name in ("dx", "dy"):
            v = getattr(self, name)
            if not (isinstance(v, int | float | np.floating | np.integer) and np.isfinite(v)):
                raise InputError(f"the grid spacing {name} must be a finite number, got {v!r}")
            if v <= 0:
                raise InputError(f"the grid spacing {name} must be positive, got {v:g}")
            object.__setattr__(self, name, float(v))
        z.setflags(write=False)
        object.__setattr__(self, "z", z)

    @property
    def shape(self) -> tuple[int, int]:
        return self.z.shape

    @property
    def width_x(self) -> float:
        return (self.z.shape[1] - 1) * self.dx

    @property
    def width_y(self) -> float:
        return (self.z.shape[0] - 1) * self.dy

    @property
    def area(self) -> float:
        """Footprint area A = W_x · W_y."""
        return self.width_x * self.width_y

    @classmethod
    def extruded(cls, z_profile, n_y: int, dx: float = 1.0, dy: float = 1.0) -> HeightField:
        """The profile z(x) (heights at x = i·dx) repeated on ``n_y`` rows: z(x, y) = p(x)."""
        p = np.asarray(z_profile, dtype=float).ravel()
        return cls(np.tile(p, (int(n_y), 1)), dx, dy)


def _uniform_step(name: str, coords, n: int, path: Path) -> float:
    c = np.asarray(coords)
    if c.dtype.kind not in "biuf" or c.ndim != 1:
        raise InputError(f"{path}: {name} must be a 1-D array of numbers")
    c = c.astype(float)
    if c.size != n:
        raise InputError(f"{path}: {name} has {c.size} values but z has {n} along it")
    if not np.isfinite(c).all():
        raise InputError(f"{path}: {name} has a value that is not finite")
    steps = np.diff(c)
    if (steps <= 0).any():
        k = int(np.argmax(steps <= 0))
        raise InputError(f"{path}: {name} must increase strictly ({name}[{k + 1}] <= {name}[{k}])")
    h = float(np.mean(steps))
    off = np.abs(steps - h) > UNIFORM_TOL * h
    if off.any():
        k = int(np.argmax(off))
        raise InputError(
            f"{path}: the grid is not uniform: {name} step {k} is {steps[k]:g}, "
            f"the mean step is {h:g}"
        )
    return h


def load_heightfield(path: str | Path, spacing: float | None = None) -> HeightField:
    """Read a height field: ``.npy`` (a 2-D array z[j, i], rows along y, spacing ``spacing``,
    default 1), ``.npz`` with array ``z`` (or a single array) and optional 1-D uniform ``x``
    (along columns) and ``y`` (along rows), or a Gwyddion Simple Field ``.gsf`` (spacing
    XReal/XRes, YReal/YRes; :func:`_load_gsf`). Recognised by content, not name. Raises
    :class:`InputError` naming the file."""
    from common import files
    from common.npyfiles import NPY_MAGIC, ZIP_MAGIC, check_npy_header, check_npz

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if path.is_dir():
        raise InputError(f"{path}: is a directory, not a file")
    x = y = None
    gsf = False
    # bounded (issue 27): a regular file of at most MAX_FILE_BYTES whose headers claim at most
    # MAX_NODES numbers an array, checked before numpy allocates anything
    try:
        fd = files.open_regular(path, "height field (.npy/.npz)", MAX_FILE_BYTES)
    except OSError as exc:
        raise InputError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    with open(fd, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        magic = fh.read(len(NPY_MAGIC))
        fh.seek(0)
        if GSF_MAGIC.startswith(magic[: len(GSF_MAGIC)]) and magic:
            gsf = True
        elif magic.startswith(NPY_MAGIC):
            check_npy_header(fh, str(path), ndims=(2,), max_elements=MAX_NODES, available=size)
        elif magic.startswith(ZIP_MAGIC):
            check_npz(path, max_elements=MAX_NODES, max_member_bytes=MAX_FILE_BYTES)
        else:
            raise InputError(
                f"{path}: not a readable height field (no NumPy, zip or Gwyddion Simple Field "
                "signature)"
            )
    if gsf:
        return _load_gsf(path, spacing)
    try:
        data = np.load(path, allow_pickle=False)
        if isinstance(data, np.lib.npyio.NpzFile):
            with data:
                keys = list(data.keys())
                if "z" in keys:
                    z = data["z"]
                elif len(keys) == 1:
                    z = data[keys[0]]
                else:
                    raise InputError(f"{path}: the .npz holds no array 'z' (it holds {keys})")
                x = data["x"] if "x" in keys else None
                y = data["y"] if "y" in keys else None
        else:
            z = data
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise InputError(f"{path}: not a readable .npy/.npz array file ({exc})") from None
    z = np.asarray(z)
    try:
        hf = HeightField(z, 1.0, 1.0)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    dx = dy = 1.0 if spacing is None else spacing
    if x is not None:
        dx = _uniform_step("x", x, z.shape[1], path)
    if y is not None:
        dy = _uniform_step("y", y, z.shape[0], path)
    if spacing is not None and (x is not None or y is not None):
        for name, h in (("x", dx), ("y", dy)):
            if abs(h - spacing) > UNIFORM_TOL * h:
                raise InputError(
                    f"{path}: --spacing {spacing:g} disagrees with the file's {name} step {h:g}"
                )
    try:
        return HeightField(hf.z, dx, dy)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None


def _load_gsf(path: Path, spacing: float | None) -> HeightField:
    """A Gwyddion Simple Field height map (estimation.heightmap; bounded: its header's sizes are
    checked against MAX_NODES before the data are read). Node spacing XReal/XRes, YReal/YRes;
    lateral and height units must be one unit (slopes are their ratio)."""
    from estimation.heightmap import read_gsf

    g = read_gsf(path, max_pixels=MAX_NODES, max_bytes=MAX_FILE_BYTES)
    if g.xy_unit and g.z_unit and g.xy_unit != g.z_unit:
        raise InputError(
            f"{path}: lateral unit {g.xy_unit!r} and height unit {g.z_unit!r} differ: give both "
            "in one unit (slopes are their ratio; e.g. Gwyddion: Data Process → Basic "
            "Operations → Dimensions and Units)"
        )
    if spacing is not None:
        for name, h in (("x", g.dx), ("y", g.dy)):
            if abs(h - spacing) > UNIFORM_TOL * h:
                raise InputError(
                    f"{path}: --spacing {spacing:g} disagrees with the file's {name} step {h:g}"
                )
    try:
        return HeightField(g.z.astype(float), g.dx, g.dy)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None


def check_theta(theta_deg: float) -> float:
    t = float(theta_deg)
    if not (np.isfinite(t) and 0.0 < t < 180.0):
        raise InputError(f"theta = {theta_deg!r}° is outside 0..180 (open)")
    return t


def _snap(a: np.ndarray) -> np.ndarray:
    """Zero the rounding residue of cos(90°) and the like."""
    a = np.asarray(a, dtype=float)
    return np.where(np.abs(a) < 1e-15, 0.0, a)


def plane_basis(theta_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """e_x, e_θ (in-plane zenith) and the plane normal m_θ = e_x × e_θ."""
    t = np.radians(theta_deg)
    c, s = float(_snap(np.cos(t))), float(_snap(np.sin(t)))
    return np.array([1.0, 0.0, 0.0]), np.array([0.0, c, s]), np.array([0.0, -s, c])


def directions(theta_deg: float, phi_deg) -> np.ndarray:
    """Unit vectors (cos phi, sin phi cos θ, sin phi sin θ), shape (G, 3) (CONVENTIONS.md §1)."""
    phi = np.radians(np.asarray(phi_deg, dtype=float))
    _, e_t, _ = plane_basis(theta_deg)
    cp, sp = _snap(np.cos(phi)), _snap(np.sin(phi))
    return np.stack([cp, sp * e_t[1], sp * e_t[2]], axis=1)


@dataclass(frozen=True)
class Triangles:
    """The triangulation: two triangles per cell, flattened in (row j, column i, kind) order."""

    ci: np.ndarray  # cell column (x index)
    cj: np.ndarray  # cell row (y index)
    kind: np.ndarray  # 0: lower triangle (u >= v), 1: upper (u < v)
    area: np.ndarray  # true area
    normal: np.ndarray  # (K, 3) unit upward normals


def triangles(hf: HeightField) -> Triangles:
    """Normals and areas of the mirror triangles of ``hf``. The lower triangle of cell (i, j) has
    vertices (i, j), (i+1, j), (i+1, j+1); the upper one (i, j), (i+1, j+1), (i, j+1)."""
    Z = hf.z
    z00, z10, z01, z11 = Z[:-1, :-1], Z[:-1, 1:], Z[1:, :-1], Z[1:, 1:]
    gx = np.stack([(z10 - z00) / hf.dx, (z11 - z01) / hf.dx], axis=-1)
    gy = np.stack([(z11 - z10) / hf.dy, (z01 - z00) / hf.dy], axis=-1)
    norm = np.sqrt(1.0 + gx * gx + gy * gy)
    normal = np.stack([-gx / norm, -gy / norm, 1.0 / norm], axis=-1).reshape(-1, 3)
    nyc, nxc = Z.shape[0] - 1, Z.shape[1] - 1
    cj, ci, kind = np.meshgrid(np.arange(nyc), np.arange(nxc), np.arange(2), indexing="ij")
    area = 0.5 * hf.dx * hf.dy * norm
    return Triangles(ci.ravel(), cj.ravel(), kind.ravel(), area.ravel(), normal)


def plane_angles(normal: np.ndarray, theta_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """In-plane angle alpha (degrees; NaN where n·e_θ ≤ 0: no bin) and tilt beta (radians)."""
    e_x, e_t, m_t = plane_basis(theta_deg)
    # each a 3-term sum in a fixed order (a matrix product would run the CPU's BLAS kernel)
    a, b, c = (
        normal[:, 0] * e[0] + normal[:, 1] * e[1] + normal[:, 2] * e[2] for e in (e_x, e_t, m_t)
    )
    alpha = np.where(b > 0, np.degrees(np.arctan2(b, a)), np.nan)
    return alpha, np.arcsin(np.clip(c, -1.0, 1.0))


def _pairs(alpha, beta, step_deg: float, tilt_deg: float):
    """The (triangle, i, j) samples with i <= j that each triangle lands in (CSR layout)."""
    g = check_step(step_deg)
    half_t = 0.5 * np.radians(tilt_deg)
    idx_i = np.arange(g)
    ks, iis, jjs = [], [], []
    for k0 in range(0, alpha.size, _BLOCK):
        al = alpha[k0 : k0 + _BLOCK]
        ok = np.isfinite(al)
        m = np.where(ok, half_vector_bin(np.where(ok, al, 0.0), step_deg), -(10**6))
        j = m[:, None] - idx_i[None, :] - 2
        valid = (j >= idx_i[None, :]) & (j < g)
        kk, ii = np.nonzero(valid)
        jj = j[kk, ii]
        theta_d = 0.5 * np.radians(step_deg) * (ii - jj)
        psi = np.arcsin(np.sin(2.0 * beta[k0 + kk]) * np.cos(theta_d))
        keep = (psi >= -half_t) & (psi < half_t)
        ks.append(kk[keep] + k0)
        iis.append(ii[keep])
        jjs.append(jj[keep])
    k = np.concatenate(ks)
    ptr = np.zeros(alpha.size + 1, np.int64)
    np.cumsum(np.bincount(k, minlength=alpha.size), out=ptr[1:])
    return ptr, np.concatenate(iis).astype(np.int64), np.concatenate(jjs).astype(np.int64)


def _check_samples(samples: int) -> int:
    if int(samples) != samples or samples < 2:
        raise InputError(f"samples must be an integer >= 2, got {samples!r}")
    return int(samples)


def visible_measure3d(
    hf: HeightField,
    theta_deg: float,
    step_deg: float = 1.0,
    tilt_deg: float | None = None,
    samples: int = DEFAULT_SAMPLES,
) -> np.ndarray:
    """V3(θ; phi_i, phi_r) on the grid phi = s, 2s, … (degrees), shape (G, G), indexed
    [phi_i, phi_r]; units: the height field's length unit squared (true triangle area).

    ``tilt_deg`` is the detector's out-of-plane acceptance T (default: the step s); ``samples``
    the lines per triangle and points per line of the area sampling (see module docstring).
    """
    from estimation._kernels3d import visible3d

    theta = check_theta(theta_deg)
    phi = grid_angles(step_deg)
    tilt = float(step_deg if tilt_deg is None else tilt_deg)
    if not (np.isfinite(tilt) and 0.0 < tilt <= 360.0):
        raise InputError(f"the out-of-plane acceptance must be in (0, 360]°, got {tilt_deg!r}")
    n = _check_samples(samples)
    tri = triangles(hf)
    alpha, beta = plane_angles(tri.normal, theta)
    ptr, pi, pj = _pairs(alpha, beta, step_deg, tilt)
    d = directions(theta, phi)
    d_index = np.ascontiguousarray(d / np.array([hf.dx, hf.dy, 1.0]))
    Z = np.ascontiguousarray(hf.z)
    scale = max(float(np.max(np.abs(Z))), hf.dx, hf.dy)
    cand = np.flatnonzero(np.diff(ptr) > 0)  # only triangles in some bin need rays
    sub_ptr = np.concatenate([[0], np.cumsum(np.diff(ptr)[cand])]).astype(np.int64)
    return visible3d(
        Z,
        float(Z.max()),
        1e-9 * scale,
        tri.ci[cand].astype(np.int64),
        tri.cj[cand].astype(np.int64),
        tri.kind[cand].astype(np.int64),
        tri.area[cand],
        np.ascontiguousarray(tri.normal[cand]),
        sub_ptr,
        pi,
        pj,
        d,
        d_index,
        n,
        n,
        N_BISECT,
        work_chunks(int(cand.size), d.shape[0]),
    )


#: at most this many chunks of triangles (each with its own (G, G) partial sum), and at most this
#: many bytes for all of them
MAX_CHUNKS = 32
CHUNK_BYTES = 256 * 2**20


def work_chunks(n_triangles: int, g: int) -> int:
    """The number of chunks :func:`visible_measure3d` splits its triangles into: a function of
    the problem's size alone, never of the thread count, so that the partial sums (one per
    chunk, each summed in triangle order, then added in chunk order) are the same on any
    machine. Threads take the chunks as they come; 32 keep up to 32 cores busy."""
    by_memory = max(1, CHUNK_BYTES // (8 * g * g))
    return int(max(1, min(MAX_CHUNKS, by_memory, n_triangles // 64)))


def brdf3d_factor(
    theta_deg: float, phi_i_deg, phi_r_deg, step_deg: float, tilt_deg: float, area: float, n=None
):
    """K with f3 = K · V3 (1/sr per area unit): F(θd) cos θd / (A cos θ_i cos θ_r s T)."""
    st = float(_snap(np.sin(np.radians(theta_deg))))
    pi = np.radians(np.asarray(phi_i_deg, dtype=float))
    pr = np.radians(np.asarray(phi_r_deg, dtype=float))
    theta_d = 0.5 * (pi - pr)
    omega = np.radians(step_deg) * np.radians(tilt_deg)
    F = fresnel_reflectance(theta_d, n)
    return F * np.cos(theta_d) / (area * st * st * np.sin(pi) * np.sin(pr) * omega)


def brdf3d(
    hf: HeightField,
    theta_deg: float,
    step_deg: float = 1.0,
    tilt_deg: float | None = None,
    samples: int = DEFAULT_SAMPLES,
    n=None,
) -> np.ndarray:
    """The 3-D BRDF f3 (1/sr) in the plane θ on the grid, from :func:`visible_measure3d`."""
    tilt = float(step_deg if tilt_deg is None else tilt_deg)
    V3 = visible_measure3d(hf, theta_deg, step_deg, tilt, samples)
    phi = grid_angles(step_deg)
    pi, pr = np.meshgrid(phi, phi, indexing="ij")
    return V3 * brdf3d_factor(theta_deg, pi, pr, step_deg, tilt, hf.area, n)


def cross_section_visible(hf: HeightField, step_deg: float = 1.0) -> np.ndarray:
    """The cross-section (cylinder) model's prediction of V3 in the plane θ = 90°: every row
    y_j of the height field taken as a profile extruded over its share of W_y (trapezoid
    weights dy/2 at the two edge rows, dy inside): Σ_j w_j · V(row j). Area unit."""
    from estimation.forward import visible_measure
    from estimation.profile import Profile

    x = np.arange(hf.z.shape[1]) * hf.dx
    w = np.full(hf.z.shape[0], hf.dy)
    w[[0, -1]] = 0.5 * hf.dy
    out = 0.0
    for j in range(hf.z.shape[0]):
        out = out + w[j] * visible_measure(Profile(x, hf.z[j]), step_deg)
    return out


@dataclass(frozen=True)
class Comparison:
    """3-D truth against the cross-section model in θ = 90° (grid pairs with either nonzero)."""

    total_ratio: float  # Σ V3 / Σ V_cs  (1 for an extruded surface)
    shape_distance: float  # ½ Σ |V3/ΣV3 − V_cs/ΣV_cs|  (total variation, 0..1)
    rel_l1: float  # Σ |V3 − V_cs| / Σ V_cs
    max_rel: float  # max |V3 − V_cs| / max V_cs
    cs_total: float
    v3_total: float

    def as_dict(self) -> dict:
        return {k: float(getattr(self, k)) for k in self.__dataclass_fields__}


def compare_cross_section(
    hf: HeightField,
    step_deg: float = 1.0,
    tilt_deg: float | None = None,
    samples: int = DEFAULT_SAMPLES,
    V3: np.ndarray | None = None,
) -> Comparison:
    """How far the cross-section model (:func:`cross_section_visible`, f = f_flat / T) is from
    the 3-D truth (:func:`visible_measure3d`) in the plane θ = 90°. Both in the area unit."""
    if V3 is None:
        V3 = visible_measure3d(hf, 90.0, step_deg, tilt_deg, samples)
    Vc = cross_section_visible(hf, step_deg)
    s3, sc = float(V3.sum()), float(Vc.sum())
    if s3 > 0 and sc > 0:
        shape = 0.5 * float(np.abs(V3 / s3 - Vc / sc).sum())
    else:
        shape = 1.0 if (s3 > 0) != (sc > 0) else 0.0
    return Comparison(
        total_ratio=s3 / sc if sc > 0 else float("inf"),
        shape_distance=shape,
        rel_l1=float(np.abs(V3 - Vc).sum()) / sc if sc > 0 else float("inf"),
        max_rel=float(np.abs(V3 - Vc).max()) / float(Vc.max()) if sc > 0 else float("inf"),
        cs_total=sc,
        v3_total=s3,
    )


def write_brdf_planes(path: str | Path, phi_deg: np.ndarray, blocks) -> None:
    """Write (theta, (G, G) grid) blocks as one in-plane BRDF CSV (CONVENTIONS.md §4, header
    ``phi_i_deg,phi_r_deg,value,theta_deg``), every grid pair a row, full precision; NaN values
    as empty cells. Same row format as :func:`estimation.csvio.write_brdf`."""
    pi, pr = np.meshgrid(phi_deg, phi_deg, indexing="ij")
    lines = ["phi_i_deg,phi_r_deg,value,theta_deg"]
    for theta, grid in blocks:
        for a, b, v in zip(pi.ravel(), pr.ravel(), np.asarray(grid).ravel(), strict=True):
            cell = "" if np.isnan(v) else format(v, ".17g")
            lines.append(f"{a:.12g},{b:.12g},{cell},{theta:.12g}")
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")
