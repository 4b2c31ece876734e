"""The 3-D structure (paper §3.6): cross-sections placed in their planes, a lofted surface, files.

Geometry (CONVENTIONS.md §1). The plane theta contains the x axis; its in-plane basis is
e_x = (1, 0, 0) and e_θ = (0, cos θ, sin θ). A cross-section estimated in plane theta has vertices
(x, t) with t the in-plane height along e_θ, so its 3-D points are

    (x, t·cos θ, t·sin θ)                                   (:func:`section_points`)

Public names:

* :class:`PlaneSection` — one registered cross-section: ``theta_deg``, ``profile`` (x, t in the
  registered plane frame), ``offset`` (the rigid 2-D shift applied to the estimate, length unit),
  ``occluders`` (registered occluding vertices), ``residual`` (RMS distance of its matched
  occluders to the common ones, length unit; NaN if not registered), ``matched``, ``method``.
* :class:`Structure3D` — ``sections`` (sorted by theta), the loft ``mesh``, ``x_grid``,
  ``notes``; ``to_ply(path)``, ``to_stl(path, binary=True)``, ``to_arrays()`` /
  ``from_arrays(d)`` (a dict of numpy arrays for the session's HDF5), ``loft_profile(k)``,
  ``report()``, and ``Structure3D.revolved(profile, thetas)`` (the paper's test structure:
  one cross-section in every plane).
* :class:`TriMesh` — vertices (P, 3) and triangles (F, 3) with ``to_ply``/``to_stl``;
  :func:`loft` builds one from sections, :func:`height_field_mesh` from a height field.
* :func:`write_ply`, :func:`read_ply` (ASCII PLY 1.0), :func:`write_stl` (ASCII or binary
  STL).

The loft: the sections are resampled on one x grid (by default the union of all their vertex x in
the x range they share, so every resampled section is exactly its polyline), and the sections of
neighbouring planes (in theta order) are joined by two triangles per grid interval. Triangles are
wound so that their normal points along the section's upward normal (for t > 0 away from the x
axis). Triangles of zero area (t = 0 in both planes, points on the x axis) are left out.
See docs/assembly.md.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from estimation.errors import InputError
from estimation.profile import Profile

#: Relative tolerance for a uniform coordinate grid of a height field (as estimation.forward3d).
UNIFORM_TOL = 1e-6
#: Format version of :meth:`Structure3D.to_arrays`.
ARRAYS_VERSION = 1


def section_points(x, t, theta_deg: float) -> np.ndarray:
    """3-D points (N, 3) of in-plane coordinates (x, t) in the plane theta (degrees)."""
    th = np.radians(theta_deg)
    x = np.asarray(x, dtype=float)
    t = np.asarray(t, dtype=float)
    return np.stack([x, t * np.cos(th), t * np.sin(th)], axis=-1)


@dataclass(frozen=True, eq=False)
class TriMesh:
    """A triangle mesh: ``vertices`` (P, 3) float, ``faces`` (F, 3) int (vertex indices)."""

    vertices: np.ndarray
    faces: np.ndarray

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=float).reshape(-1, 3)
        f = np.asarray(self.faces, dtype=np.int64).reshape(-1, 3)
        if not np.isfinite(v).all():
            raise InputError("a mesh vertex is not finite")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise InputError("a mesh face refers to a vertex that does not exist")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)

    @property
    def triangles(self) -> np.ndarray:
        """(F, 3, 3) corner coordinates."""
        return self.vertices[self.faces]

    @property
    def normals(self) -> np.ndarray:
        """(F, 3) unit normals, right-handed in the corner order."""
        tri = self.triangles
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        return n / np.where(norm > 0, norm, 1.0)

    @property
    def area(self) -> float:
        tri = self.triangles
        return float(
            0.5
            * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
        )

    def to_ply(self, path: str | Path, comments: list[str] | None = None) -> None:
        write_ply(path, self.vertices, self.faces, comments)

    def to_stl(self, path: str | Path, binary: bool = True, name: str = "microbrdf") -> None:
        write_stl(path, self.vertices, self.faces, binary=binary, name=name)


# ---------------------------------------------------------------------------------------------
# Loft


def common_x_grid(profiles: list[Profile], x_grid=None) -> np.ndarray:
    """The x grid of the loft: ``x_grid`` clipped to the shared range, or (default) the union of
    the vertex x of every profile inside the x range they all share."""
    lo = max(float(p.x[0]) for p in profiles)
    hi = min(float(p.x[-1]) for p in profiles)
    scale = max(max(p.width for p in profiles), 1e-300)
    if not hi - lo > 1e-9 * scale:
        raise InputError(
            f"the sections share no x range (they overlap on [{lo:g}, {hi:g}]): "
            "nothing to loft between them"
        )
    if x_grid is None:
        xs = np.concatenate([p.x for p in profiles] + [np.array([lo, hi])])
    else:
        xs = np.asarray(x_grid, dtype=float).ravel()
        if not np.isfinite(xs).all():
            raise InputError("the loft's x grid holds a value that is not finite")
        xs = np.concatenate([xs, [lo, hi]])
    xs = np.sort(xs[(xs >= lo) & (xs <= hi)])
    keep = np.concatenate([[True], np.diff(xs) > 1e-9 * scale])
    xs = xs[keep]
    xs[-1] = hi
    return xs


def loft(
    thetas_deg, profiles: list[Profile], x_grid=None
) -> tuple[TriMesh, np.ndarray, np.ndarray]:
    """Loft sections (in theta order) into a triangle mesh.

    Returns ``(mesh, x_grid, t)`` with ``t`` (K, n) the sections resampled on ``x_grid``;
    vertex ``k·n + i`` is section k at ``x_grid[i]``.
    """
    th = np.asarray(thetas_deg, dtype=float)
    if th.size != len(profiles):
        raise InputError(f"{th.size} plane angles for {len(profiles)} sections")
    if th.size < 2:
        raise InputError(f"a 3-D surface needs at least two planes, got {th.size}")
    if np.any(np.diff(th) <= 0):
        raise InputError("the planes must be given in strictly increasing theta")
    xs = common_x_grid(profiles, x_grid)
    t = np.stack([np.interp(xs, p.x, p.z) for p in profiles])
    K, n = t.shape
    verts = np.concatenate([section_points(xs, t[k], th[k]) for k in range(K)])
    k, i = np.meshgrid(np.arange(K - 1), np.arange(n - 1), indexing="ij")
    a = (k * n + i).ravel()  # (k, i)
    b = a + n  # (k+1, i)
    c = a + 1  # (k, i+1)
    d = b + 1  # (k+1, i+1)
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)])
    tri = verts[faces]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    scale = max(float(np.ptp(verts[:, 0])), float(np.abs(t).max()), 1e-300)
    faces = faces[area2 > 1e-12 * scale**2]
    return TriMesh(verts, faces), xs, t


def height_field_mesh(z, x=None, y=None, spacing: float = 1.0) -> TriMesh:
    """A triangle mesh of a height field ``z[j, i]`` at (x_i, y_j) (rows along y), split like
    estimation.forward3d: lower triangle (i,j),(i+1,j),(i+1,j+1), upper (i,j),(i+1,j+1),(i,j+1).

    ``x``, ``y``: optional 1-D coordinates (strictly increasing, uniform to 1e-6 relative);
    otherwise ``spacing``. Raises InputError on NaN/inf heights or a non-uniform grid.
    """
    z = np.asarray(z)
    if z.dtype.kind not in "biuf":
        raise InputError(f"the heights must be real numbers, got dtype {z.dtype}")
    z = z.astype(float)
    if z.ndim != 2 or z.shape[0] < 2 or z.shape[1] < 2:
        raise InputError(f"the height field must be a 2-D array of at least 2×2, got {z.shape}")
    bad = ~np.isfinite(z)
    if bad.any():
        r, c = np.unravel_index(int(np.argmax(bad)), z.shape)
        raise InputError(f"the height at row {r}, column {c} is not finite ({z[r, c]})")
    coords = []
    for name, arr, n in (("x", x, z.shape[1]), ("y", y, z.shape[0])):
        if arr is None:
            if not (np.isfinite(spacing) and spacing > 0):
                raise InputError(f"the grid spacing must be positive and finite, got {spacing!r}")
            coords.append(np.arange(n) * float(spacing))
            continue
        a = np.asarray(arr, dtype=float).ravel()
        if a.size != n:
            raise InputError(f"{name} has {a.size} values for {n} nodes of the height field")
        if not np.isfinite(a).all():
            raise InputError(f"the {name} coordinates hold a value that is not finite")
        steps = np.diff(a)
        if (steps <= 0).any():
            raise InputError(f"the {name} coordinates must increase strictly")
        h = (a[-1] - a[0]) / (n - 1)
        off = np.abs(steps - h) > UNIFORM_TOL * h
        if off.any():
            k = int(np.argmax(off))
            raise InputError(
                f"the {name} grid is not uniform: step {k} is {steps[k]:g}, the mean step {h:g}"
            )
        coords.append(a)
    xx, yy = np.meshgrid(coords[0], coords[1])
    ny, nx = z.shape
    verts = np.stack([xx.ravel(), yy.ravel(), z.ravel()], 1)
    j, i = np.meshgrid(np.arange(ny - 1), np.arange(nx - 1), indexing="ij")
    n00 = (j * nx + i).ravel()
    n10, n01 = n00 + 1, n00 + nx
    n11 = n01 + 1
    faces = np.concatenate([np.stack([n00, n10, n11], 1), np.stack([n00, n11, n01], 1)])
    return TriMesh(verts, faces)


# ---------------------------------------------------------------------------------------------
# The structure


@dataclass
class PlaneSection:
    """One cross-section in its plane, in the registered frame (x, t), length unit."""

    theta_deg: float
    profile: Profile
    offset: np.ndarray = field(default_factory=lambda: np.zeros(2))
    occluders: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    residual: float = float("nan")
    matched: int = 0
    method: str = "given"  # reference | occluders | vertices | shared | none | given

    def points(self) -> np.ndarray:
        """The section's vertices as 3-D points (N + 1, 3)."""
        return section_points(self.profile.x, self.profile.z, self.theta_deg)


@dataclass
class Structure3D:
    """A set of cross-sections in their planes plus the surface lofted between them."""

    sections: list[PlaneSection]
    mesh: TriMesh
    x_grid: np.ndarray
    loft_t: np.ndarray  # (K, n) the sections resampled on x_grid
    notes: list[str] = field(default_factory=list)

    @classmethod
    def from_sections(
        cls, sections: list[PlaneSection], x_grid=None, notes: list[str] | None = None
    ) -> Structure3D:
        secs = sorted(sections, key=lambda s: s.theta_deg)
        th = [s.theta_deg for s in secs]
        for a, b in zip(th, th[1:], strict=False):
            if abs(a - b) < 1e-9:
                raise InputError(f"two sections in the same plane theta={a:g}")
        mesh, xs, t = loft(th, [s.profile for s in secs], x_grid)
        return cls(secs, mesh, xs, t, list(notes or []))

    @classmethod
    def revolved(cls, profile: Profile, thetas_deg, x_grid=None) -> Structure3D:
        """The paper's test structure (figs. 9–10): the same section (x, t) in every plane, i.e.
        the surface of revolution about the x axis of radius t(x) over the theta range."""
        secs = [PlaneSection(float(t), profile, method="given") for t in np.sort(thetas_deg)]
        return cls.from_sections(secs, x_grid)

    @property
    def thetas_deg(self) -> np.ndarray:
        return np.array([s.theta_deg for s in self.sections])

    def loft_profile(self, k: int) -> Profile:
        """Section k as it is in the mesh: resampled on the common x grid."""
        return Profile(self.x_grid, self.loft_t[k])

    def to_ply(self, path: str | Path) -> None:
        """ASCII PLY (vertex x, y, z as double; faces as vertex_indices lists)."""
        comments = [
            "microbrdf 3-D structure: cross-sections lofted between planes theta (deg) "
            + " ".join(f"{t:g}" for t in self.thetas_deg),
            f"{len(self.sections)} planes x {self.x_grid.size} points; vertex k*n+i is plane k",
        ]
        self.mesh.to_ply(path, comments)

    def to_stl(self, path: str | Path, binary: bool = True) -> None:
        """STL of the lofted surface, binary (default) or ASCII."""
        self.mesh.to_stl(path, binary=binary, name="microbrdf_structure3d")

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Everything as numpy arrays (ragged per-plane data as concatenation + pointers),
        for an HDF5 group: one dataset per key. :meth:`from_arrays` reads it back."""
        K = len(self.sections)
        sx = [s.profile.x for s in self.sections]
        st = [s.profile.z for s in self.sections]
        occ = [np.asarray(s.occluders, float).reshape(-1, 2) for s in self.sections]
        ptr = np.concatenate([[0], np.cumsum([a.size for a in sx])]).astype(np.int64)
        optr = np.concatenate([[0], np.cumsum([len(a) for a in occ])]).astype(np.int64)
        return {
            "format_version": np.array(ARRAYS_VERSION, dtype=np.int64),
            "theta_deg": self.thetas_deg,
            "offset": np.array([s.offset for s in self.sections], float).reshape(K, 2),
            "residual": np.array([s.residual for s in self.sections], float),
            "matched": np.array([s.matched for s in self.sections], np.int64),
            "method": np.array([s.method.encode() for s in self.sections], dtype="S16"),
            "section_x": np.concatenate(sx),
            "section_t": np.concatenate(st),
            "section_ptr": ptr,
            "occluders": np.concatenate(occ) if occ else np.zeros((0, 2)),
            "occluder_ptr": optr,
            "x_grid": self.x_grid.copy(),
            "loft_t": self.loft_t.copy(),
            "vertices": self.mesh.vertices.copy(),
            "faces": self.mesh.faces.copy(),
            "notes": np.array([n.encode("utf-8") for n in self.notes], dtype=object).astype("S")
            if self.notes
            else np.zeros(0, dtype="S1"),
        }

    @classmethod
    def from_arrays(cls, d) -> Structure3D:
        """Inverse of :meth:`to_arrays` (accepts a dict or an h5py group)."""
        get = {k: np.asarray(d[k][()]) for k in d.keys()}
        version = int(get.get("format_version", np.array(1)))
        if version != ARRAYS_VERSION:
            raise InputError(f"3-D structure arrays of format version {version} are not known")
        ptr, optr = get["section_ptr"], get["occluder_ptr"]
        secs = []
        for k, th in enumerate(get["theta_deg"]):
            a, b = int(ptr[k]), int(ptr[k + 1])
            oa, ob = int(optr[k]), int(optr[k + 1])
            m = get["method"][k]
            secs.append(
                PlaneSection(
                    float(th),
                    Profile(get["section_x"][a:b], get["section_t"][a:b]),
                    get["offset"][k].astype(float),
                    get["occluders"].reshape(-1, 2)[oa:ob].astype(float),
                    float(get["residual"][k]),
                    int(get["matched"][k]),
                    m.decode() if isinstance(m, bytes | np.bytes_) else str(m),
                )
            )
        notes = [
            n.decode("utf-8") if isinstance(n, bytes | np.bytes_) else str(n) for n in get["notes"]
        ]
        mesh = TriMesh(get["vertices"], get["faces"])
        return cls(secs, mesh, get["x_grid"].astype(float), get["loft_t"].astype(float), notes)

    def report(self) -> dict:
        """A JSON-ready summary."""
        return {
            "planes": [
                {
                    "theta_deg": s.theta_deg,
                    "method": s.method,
                    "offset": [float(v) for v in s.offset],
                    "residual": None if not np.isfinite(s.residual) else float(s.residual),
                    "matched_occluders": s.matched,
                    "vertices": int(s.profile.x.size),
                }
                for s in self.sections
            ],
            "mesh": {
                "vertices": int(len(self.mesh.vertices)),
                "triangles": int(len(self.mesh.faces)),
                "x_range": [float(self.x_grid[0]), float(self.x_grid[-1])],
                "grid_points": int(self.x_grid.size),
            },
            "notes": list(self.notes),
        }


# ---------------------------------------------------------------------------------------------
# Files


def write_ply(path: str | Path, vertices, faces, comments: list[str] | None = None) -> None:
    """ASCII PLY 1.0: ``element vertex`` (double x, y, z), ``element face``
    (``list uchar int vertex_indices``). Read by MeshLab and ParaView."""
    v = np.asarray(vertices, float).reshape(-1, 3)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    head = ["ply", "format ascii 1.0"]
    head += [f"comment {c}" for c in (comments or [])]
    head += [
        f"element vertex {len(v)}",
        "property double x",
        "property double y",
        "property double z",
        f"element face {len(f)}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    lines = head + [f"{a:.17g} {b:.17g} {c:.17g}" for a, b, c in v]
    lines += [f"3 {a} {b} {c}" for a, b, c in f]
    Path(path).write_text("\n".join(lines) + "\n", encoding="ascii")


def read_ply(path: str | Path) -> TriMesh:
    """Read an ASCII PLY of triangles with x, y, z vertex properties (what :func:`write_ply`
    writes; extra vertex properties are ignored)."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="ascii").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot be read as ASCII PLY ({exc})") from None
    if not lines or lines[0].strip() != "ply":
        raise InputError(f"{path}: not a PLY file (no 'ply' magic line)")
    if len(lines) < 2 or lines[1].split()[:2] != ["format", "ascii"]:
        raise InputError(f"{path}: only ASCII PLY is read")
    n_v = n_f = None
    props: list[str] = []
    current = None
    end = None
    for k, line in enumerate(lines[2:], start=2):
        w = line.split()
        if not w or w[0] == "comment":
            continue
        if w[0] == "element":
            current = w[1]
            if current == "vertex":
                n_v = int(w[2])
            elif current == "face":
                n_f = int(w[2])
        elif w[0] == "property" and current == "vertex":
            props.append(w[-1])
        elif w[0] == "end_header":
            end = k
            break
    if end is None or n_v is None or n_f is None:
        raise InputError(f"{path}: incomplete PLY header")
    ix = [props.index(c) for c in ("x", "y", "z")]
    body = lines[end + 1 :]
    if len(body) < n_v + n_f:
        raise InputError(f"{path}: {len(body)} data lines for {n_v} vertices and {n_f} faces")
    v = np.array([[float(line.split()[i]) for i in ix] for line in body[:n_v]]).reshape(-1, 3)
    faces = []
    for line in body[n_v : n_v + n_f]:
        w = [int(c) for c in line.split()]
        if w[0] != 3:
            raise InputError(f"{path}: a face with {w[0]} corners (only triangles are read)")
        faces.append(w[1:4])
    return TriMesh(v, np.array(faces, np.int64).reshape(-1, 3))


def write_stl(
    path: str | Path, vertices, faces, binary: bool = True, name: str = "microbrdf"
) -> None:
    """STL of the triangles: binary (80-byte header, uint32 count, 50 bytes per triangle, little
    endian float32) or ASCII (``solid`` … ``endsolid``). Normals from the corner order."""
    mesh = TriMesh(vertices, faces)
    tri = mesh.triangles
    nrm = mesh.normals
    if binary:
        header = f"microbrdf binary STL: {name}".encode("ascii")[:80].ljust(80, b" ")
        rec = np.zeros(len(tri), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
        rec["n"] = nrm
        rec["v"] = tri
        with open(path, "wb") as fh:
            fh.write(header)
            fh.write(struct.pack("<I", len(tri)))
            fh.write(rec.tobytes())
        return
    out = [f"solid {name}"]
    for n, t in zip(nrm, tri, strict=True):
        out.append(f"  facet normal {n[0]:.9e} {n[1]:.9e} {n[2]:.9e}")
        out.append("    outer loop")
        out += [f"      vertex {p[0]:.9e} {p[1]:.9e} {p[2]:.9e}" for p in t]
        out.append("    endloop")
        out.append("  endfacet")
    out.append(f"endsolid {name}")
    Path(path).write_text("\n".join(out) + "\n", encoding="ascii")


# ---------------------------------------------------------------------------------------------
# A height-field structure (rough planes: estimation.rough3d)


@dataclass
class HeightFieldStructure:
    """A 3-D structure that is a height field ``z[j, i]`` at (i·dx, j·dy) (rows along y; the
    split and orientation of :func:`height_field_mesh`), with how it was made
    (``realisation``: estimation.rough3d.Realisation.report) and notes. Length unit: the
    sections' (unit width for a BRDF input). Files: PLY/STL of its triangles, a Gwyddion Simple
    Field height map (:meth:`to_gsf`), arrays for a session."""

    z: np.ndarray
    dx: float
    dy: float
    thetas_deg: np.ndarray
    realisation: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    kind = "height_field"

    @property
    def mesh(self) -> TriMesh:
        ny, nx = self.z.shape
        return height_field_mesh(self.z, np.arange(nx) * self.dx, np.arange(ny) * self.dy)

    def _comments(self) -> list[str]:
        return [
            "microbrdf 3-D structure: a height field realising the slope statistics of planes "
            "theta (deg) " + " ".join(f"{t:g}" for t in self.thetas_deg),
            f"{self.z.shape[1]} x {self.z.shape[0]} nodes, dx {self.dx:.17g}, dy {self.dy:.17g}; "
            "vertex j*nx+i is node (i, j)",
        ]

    def to_ply(self, path: str | Path) -> None:
        self.mesh.to_ply(path, self._comments())

    def to_stl(self, path: str | Path, binary: bool = True) -> None:
        self.mesh.to_stl(path, binary=binary, name="microbrdf_heightfield")

    def gsf_bytes(self, width: float | None = None, unit: str = "") -> bytes:
        """The height map as a Gwyddion Simple Field (estimation.heightmap). ``width``: the
        physical width of the field in ``unit`` (x, y and z are scaled together, so slopes
        stay); default the structure's own unit width, with no unit name."""
        from estimation.heightmap import gsf_bytes

        f = 1.0 if width is None else float(width) / (self.dx * (self.z.shape[1] - 1))
        if not (np.isfinite(f) and f > 0):
            raise InputError(f"the height map's width must be positive, got {width!r}")
        note = (
            "unit width: the BRDF fixes slopes, not lengths (scale x, y, z together)"
            if width is None
            else f"scaled to a width of {width:g} {unit}".strip()
        )
        return gsf_bytes(
            self.z * f,
            self.dx * f,
            self.dy * f,
            xy_unit=unit,
            z_unit=unit,
            title="microbrdf estimate: slope statistics of planes theta "
            + " ".join(f"{t:g}" for t in self.thetas_deg),
            extra={"microbrdf_scale": note},
        )

    def to_gsf(self, path: str | Path, width: float | None = None, unit: str = "") -> None:
        Path(path).write_bytes(self.gsf_bytes(width, unit))

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {
            "format_version": np.array(ARRAYS_VERSION, dtype=np.int64),
            "kind": np.array(self.kind.encode(), dtype="S16"),
            "theta_deg": np.asarray(self.thetas_deg, float),
            "z": np.asarray(self.z, float),
            "dx": np.array(self.dx),
            "dy": np.array(self.dy),
            "notes": np.array([n.encode("utf-8") for n in self.notes], dtype=object).astype("S")
            if self.notes
            else np.zeros(0, dtype="S1"),
        }

    def report(self) -> dict:
        ny, nx = self.z.shape
        return {
            "kind": self.kind,
            "mesh": {"vertices": nx * ny, "triangles": 2 * (nx - 1) * (ny - 1)},
            "realisation": self.realisation,
            "notes": list(self.notes),
        }
