"""Issue 26 through the command line: rough planes → PLY + a Gwyddion height map that forward3d
reads back; each plane's figures in the report; sizes out of range refused in one line."""

import json

import numpy as np

from app.cli import main
from estimation.heightmap import read_gsf
from estimation.microfacet import inplane_brdf

METAL = "1.2+7.3j"


def ggx_planes(path, thetas, step=1.0, alpha=0.15):
    phi = np.arange(1, int(round(180 / step))) * step
    rows = ["phi_i_deg,phi_r_deg,value,theta_deg"]
    for t in thetas:
        for a in (100.0, 120.0, 140.0, 150.0):
            f = inplane_brdf("ggx", alpha, np.full(phi.size, a), phi, complex(1.2, 7.3))
            rows += [f"{a:g},{b:g},{float(v)!r},{t:g}" for b, v in zip(phi, f, strict=True)]
    path.write_text("\n".join(rows) + "\n")
    return path


def test_rough_planes_give_a_height_field_ply_and_gsf(tmp_path, capsys):
    src = ggx_planes(tmp_path / "p.csv", [80.0, 90.0, 100.0])
    out, rep = tmp_path / "S.ply", tmp_path / "r.json"
    args = ["estimate", str(src), "--out", str(out), "--report", str(rep),
            "--quantity", "brdf3d", "--ior", METAL, "--time-budget", "1"]  # fmt: skip
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "height field" in printed and "S.gsf" in printed
    report = json.loads(rep.read_text())
    planes = report["planes"]["planes"]
    assert [p["theta_deg"] for p in planes] == [80.0, 90.0, 100.0]
    for p in planes:  # each plane's figures, as `estimate` on that plane alone reports them
        assert p["regime"] == "rough" and p["facets_found"] <= 2000
        assert "lobe_relative_l2" in p and "flags" in p and "scale" in p and "budget" in p
    real = report["structure"]["realisation"]["planes"]
    for row, p in zip(real, planes, strict=True):
        assert row["asked_rms_slope"] == p["rough"]["rms_slope"]
        assert abs(row["rms_slope_error"]) < 0.1
    g = read_gsf(tmp_path / "S.gsf")
    assert g.z.shape == (512, 512) and report["height_map"].endswith("S.gsf")
    head = out.read_text(encoding="ascii").splitlines()[:12]
    assert "element vertex 262144" in head
    # the height map goes into forward3d as it is
    f3 = tmp_path / "f3.csv"
    assert main(["forward3d", str(tmp_path / "S.gsf"), "--theta-deg", "90",
                 "--step-deg", "4", "--out", str(f3)]) == 0  # fmt: skip
    assert f3.stat().st_size > 0


def test_the_same_estimates_in_worker_processes(tmp_path):
    from estimation.assembly import PlaneOptions, estimate_planes
    from estimation.csvio import read_brdf
    from estimation.measured import MeasuredOptions

    table = read_brdf(ggx_planes(tmp_path / "p.csv", [70.0, 110.0], step=2.0))
    # a guard far beyond the counted work: on a loaded machine a fresh process may be slow to
    # start, and a guard that fires makes the output depend on the clock (docs/estimator.md §7)
    mo = MeasuredOptions(quantity="brdf3d", ior=complex(1.2, 7.3), time_budget_s=0.5, guard_s=600.0)
    one = estimate_planes(table, PlaneOptions(measured=mo, estimate_every_plane=True))
    two = estimate_planes(table, PlaneOptions(measured=mo, estimate_every_plane=True, jobs=2))
    for a, b in zip(one.measured, two.measured, strict=True):
        assert not a.report()["budget"]["wall_clock_guard_fired"]
        assert a.profile.x.tobytes() == b.profile.x.tobytes()
        assert a.profile.z.tobytes() == b.profile.z.tobytes()


def test_out_of_range_sizes_are_refused_in_one_line(tmp_path, capsys):
    # 4 planes on the 0.1° grid: 4 × 1799² grids would pass the memory cap → refused at once
    rows = ["phi_i_deg,phi_r_deg,value,theta_deg"]
    for t in (60, 80, 100, 120):
        rows += [f"120.1,60.1,1.0,{t}", f"120.2,60.0,2.0,{t}"]
    src = tmp_path / "fine.csv"
    src.write_text("\n".join(rows) + "\n")
    assert main(["estimate", str(src), "--out", str(tmp_path / "s.ply")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "GiB" in err and "fewer planes" in err and str(src) in err
    # --max-facets out of range on the multi-plane path: one line, exit 2
    src2 = ggx_planes(tmp_path / "p.csv", [80.0, 100.0], step=2.0)
    assert main(["estimate", str(src2), "--out", str(tmp_path / "s.ply"), "--max-facets", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "--max-facets" in err
    assert not (tmp_path / "s.ply").exists() and not (tmp_path / "s.gsf").exists()
