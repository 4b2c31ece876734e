"""`microbrdf forward` through the real console entry point: round trip and bad input."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from estimation.brdf import brdf_from_visible
from estimation.csvio import read_brdf, read_profile
from estimation.forward import visible_measure
from estimation.grid import grid_angles
from estimation.profile import Profile

REAL = Path(__file__).resolve().parents[1] / "config" / "examples" / "xy-1.txt"


def write(path, text):
    path.write_text(text)
    return path


def test_round_trip_visible(tmp_path):
    prof = write(tmp_path / "p.csv", "# a comment\nx,z\n0,0\n0.5,0.4\n1.2,-0.1\n2,0.2\n")
    out = tmp_path / "v.csv"
    assert main(["forward", str(prof), "--out", str(out), "--step-deg", "2"]) == 0
    table = read_brdf(out)
    assert table.step_deg == 2.0
    expected = visible_measure(Profile([0, 0.5, 1.2, 2], [0, 0.4, -0.1, 0.2]), 2.0)
    assert np.array_equal(table.to_grid(), expected)  # written with full precision


def test_round_trip_brdf_and_plot(tmp_path):
    prof = write(tmp_path / "p.csv", "x,z\n0,0\n1,-1\n2,0\n")
    out = tmp_path / "f.csv"
    png = tmp_path / "f.png"
    assert (
        main(
            [
                "forward",
                str(prof),
                "--out",
                str(out),
                "--step-deg",
                "5",
                "--quantity",
                "brdf",
                "--ior",
                "1.5",
                "--plot",
                str(png),
            ]
        )
        == 0
    )
    t = read_brdf(out)
    V = visible_measure(Profile([0, 1, 2], [0, -1, 0]), 5.0)
    phi = grid_angles(5.0)
    pi, pr = np.meshgrid(phi, phi, indexing="ij")
    f = brdf_from_visible(V, pi, pr, 5.0, 2.0, 1.5)
    assert np.allclose(t.to_grid(), f, rtol=1e-14, atol=0)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plain_two_column_text_real_profile():
    p = read_profile(REAL)
    assert p.n_facets == 131 and p.x[0] == pytest.approx(13.381669)


def test_periodic_declaration(tmp_path):
    prof = write(tmp_path / "p.csv", "# periodic\nx,z\n0,0\n0.5,0.4\n1,0\n")
    assert read_profile(prof).periodic
    bad = write(tmp_path / "q.csv", "# periodic: true\nx,z\n0,0\n0.5,0.4\n1,0.3\n")
    with pytest.raises(ValueError, match="periodic"):
        read_profile(bad)


BAD_PROFILES = {
    "non_increasing": ("x,z\n0,0\n1,0\n1,1\n", "line 4: x must increase strictly"),
    "one_vertex": ("x,z\n0,0\n", "at least two vertices"),
    "nan": ("x,z\n0,0\nnan,1\n", "line 3: x is not finite"),
    "inf": ("x,z\n0,0\n1,inf\n", "line 3: z is not finite"),
    "empty": ("", "holds no vertices"),
    "missing_column": ("x,y\n0,0\n1,1\n", "no column 'z'"),
    "short_row": ("x,z\n0,0\n1\n", "line 3: expected 2 columns"),
    "non_numeric": ("x,z\n0,0\n1,abc\n", "line 3: z is not a number ('abc')"),
}


@pytest.mark.parametrize("case", sorted(BAD_PROFILES))
def test_bad_profiles_exit_2_with_one_line(tmp_path, case):
    text, message = BAD_PROFILES[case]
    prof = write(tmp_path / f"{case}.csv", text)
    r = subprocess.run(
        [sys.executable, "-m", "app", "forward", str(prof), "--out", str(tmp_path / "o.csv")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert str(prof) in lines[0] and message in lines[0]
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "o.csv").exists()


def test_step_that_does_not_divide_180(tmp_path, capsys):
    prof = write(tmp_path / "p.csv", "x,z\n0,0\n1,0\n")
    assert main(["forward", str(prof), "--out", str(tmp_path / "o.csv"), "--step-deg", "7"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "does not divide 180" in err


def test_missing_file_and_unknown_option(tmp_path, capsys):
    assert main(["forward", str(tmp_path / "nope.csv"), "--out", str(tmp_path / "o.csv")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["forward", "x.csv", "--out", "o.csv", "--bogus"]) == 2
