"""`microbrdf estimate` with several planes: the 3-D structure through the command line."""

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from app.cli import main
from estimation.forward import visible_measure
from estimation.grid import grid_angles
from estimation.profile import Profile
from estimation.structure3d import Structure3D, read_ply

PROFILE = Profile([0, 0.6, 1.1, 1.9, 2.4], [0, -0.5, 0.2, -0.3, 0.1])


def write_planes(path, thetas, step=2.0, drop=None):
    V = visible_measure(PROFILE, step)
    phi = grid_angles(step)
    pi, pr = np.meshgrid(phi, phi, indexing="ij")
    rows = ["phi_i_deg,phi_r_deg,value,theta_deg"]
    for t in thetas:
        for k, (a, b, v) in enumerate(zip(pi.ravel(), pr.ravel(), V.ravel(), strict=True)):
            if drop is not None and t == thetas[-1] and k % 7 == drop:
                continue
            rows.append(f"{a:g},{b:g},{float(v)!r},{t:g}")
    path.write_text("\n".join(rows) + "\n")
    return path


def test_planes_give_a_ply_structure_that_reproduces_every_plane(tmp_path):
    src = write_planes(tmp_path / "b.csv", [60.0, 90.0, 120.0])
    out, rep = tmp_path / "s.ply", tmp_path / "r.json"
    assert main(["estimate", str(src), "--out", str(out), "--report", str(rep)]) == 0
    mesh = read_ply(out)
    assert len(mesh.vertices) == 3 * PROFILE.x.size
    report = json.loads(rep.read_text())
    assert report["planes"]["theta_test"]["unchanged"] is True
    for check in report["reproduction"]:
        assert check["relative"] <= 1e-9 and check["loft_relative"] <= 1e-9


def test_one_plane_cannot_give_3d(tmp_path, capsys):
    src = write_planes(tmp_path / "b.csv", [90.0])
    assert main(["estimate", str(src), "--out", str(tmp_path / "s.ply")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "cannot give a 3-D structure" in err


def test_planes_with_inconsistent_grids_are_refused(tmp_path, capsys):
    src = write_planes(tmp_path / "b.csv", [60.0, 90.0], drop=3)
    assert main(["estimate", str(src), "--out", str(tmp_path / "s.stl")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and str(src) in err


def test_several_planes_into_a_profile_csv_is_refused(tmp_path, capsys):
    src = write_planes(tmp_path / "b.csv", [60.0, 90.0])
    assert main(["estimate", str(src), "--out", str(tmp_path / "p.csv")]) == 2
    assert "write a 3-D structure instead" in capsys.readouterr().err


@pytest.mark.parametrize("suffix", [".stl"])
def test_stl_output(tmp_path, suffix):
    src = write_planes(tmp_path / "b.csv", [45.0, 135.0])
    out = tmp_path / f"s{suffix}"
    assert main(["estimate", str(src), "--out", str(out)]) == 0
    assert out.stat().st_size > 84


def test_multi_plane_session_gives_a_structure(tmp_path, monkeypatch):
    """acquire three planes on the simulated instrument, then estimate the session into PLY."""
    monkeypatch.setenv("MICROBRDF_DATA_DIR", str(tmp_path / "data"))
    root = Path(__file__).resolve().parents[1]
    session = tmp_path / "s.h5"
    # a two-facet sample: each plane's estimate (live and offline) a quick join search
    sample = root / "tests" / "app" / "data" / "two-facets.csv"
    args = ["acquire", "--simulated", "--plan", str(root / "config/plans/three-planes.toml"),
            "--sample", str(sample), "--out", str(session), "--no-progress"]  # fmt: skip
    assert main(args) == 0
    out, rep = tmp_path / "s.ply", tmp_path / "r.json"
    args = ["estimate", str(session), "--out", str(out), "--report", str(rep)]
    assert main([*args, "--save-to-session"]) == 0
    report = json.loads(rep.read_text())
    assert [r["theta_deg"] for r in report["reproduction"]] == [60.0, 90.0, 120.0]
    mesh = read_ply(out)
    with h5py.File(session, "r") as f:
        stored = Structure3D.from_arrays(f["entry/structure3d"])
        assert f["entry/data"] is not None  # the points are still there
    assert np.allclose(stored.mesh.vertices, mesh.vertices)
    assert main(["info", str(session)]) == 0
