"""Bad inputs of issue 15: each gives exit status 2 and exactly one line on stderr, starting with
"microbrdf:" and naming the thing that is wrong — no traceback, no warning, no unbounded work."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.cli import main

ROOT = Path(__file__).resolve().parents[1]
HARDWARE = (ROOT / "config" / "hardware-example.toml").read_text()
PROFILE = "x,z\n0,0\n0.5,-0.2\n1,0\n"


def _config(old: str, new: str) -> str:
    assert old in HARDWARE
    return HARDWARE.replace(old, new, 1)


def _plan(sweep: str) -> str:
    return f'name = "x"\n[[sweep]]\n{sweep}\n'


PLANES = ",".join(f"{1 + 0.1 * i:.1f}" for i in range(1700))

#: name → (files to write {name: text or bytes}, argv with {tmp} for the folder, needle)
CASES: dict[str, tuple[dict[str, str | bytes], list[str], str]] = {
    "forward tiny step": (
        {"p.csv": PROFILE},
        ["forward", "{tmp}/p.csv", "--out", "{tmp}/o.csv", "--step-deg", "0.00001"],
        "--step-deg",
    ),  # fmt: skip
    "forward plot missing folder": (
        {"p.csv": PROFILE},
        ["forward", "{tmp}/p.csv", "--out", "{tmp}/o.csv", "--plot", "{tmp}/nodir/x.png"],
        "nodir",
    ),  # fmt: skip
    "forward plot bad suffix": (
        {"p.csv": PROFILE},
        ["forward", "{tmp}/p.csv", "--out", "{tmp}/o.csv", "--plot", "{tmp}/x.qqq"],
        "x.qqq",
    ),  # fmt: skip
    "forward ior nan": (
        {"p.csv": PROFILE},
        ["forward", "{tmp}/p.csv", "--out", "{tmp}/o.csv", "--ior", "nan"],
        "--ior",
    ),  # fmt: skip
    "estimate report is a directory": (
        {"b.csv": "phi_i_deg,phi_r_deg,value\n10,20,1\n20,30,2\n", "adir/.keep": ""},
        ["estimate", "{tmp}/b.csv", "--out", "{tmp}/e.csv", "--report", "{tmp}/adir"],
        "adir",
    ),
    "estimate denormal values": (
        {"b.csv": "phi_i_deg,phi_r_deg,value\n10,20,1e-300\n20,30,1e-300\n"},
        ["estimate", "{tmp}/b.csv", "--out", "{tmp}/e.csv"],
        "b.csv",
    ),
    "estimate huge values": (
        {"b.csv": "phi_i_deg,phi_r_deg,value\n10,20,1e308\n20,30,1e308\n"},
        ["estimate", "{tmp}/b.csv", "--out", "{tmp}/e.csv"],
        "b.csv",
    ),
    "csv full-width digit": (
        {"b.csv": "phi_i_deg,phi_r_deg,value\n１0,20,1\n20,30,2\n"},
        ["estimate", "{tmp}/b.csv", "--out", "{tmp}/e.csv"],
        "phi_i_deg",
    ),
    "config max_deg 1e308": (
        {"c.toml": _config("max_deg = 175.0", "max_deg = 1e308")},
        ["config", "check", "{tmp}/c.toml"],
        "max_deg",
    ),
    "config ior nan": (
        {"c.toml": _config('ior = "1.2+7.3j"', 'ior = "nan"')},
        ["config", "check", "{tmp}/c.toml"],
        "ior",
    ),
    "config goniometer baudrate huge": (
        {"c.toml": _config("baudrate = 1000000", "baudrate = 99999999999999999999")},
        ["config", "check", "{tmp}/c.toml"],
        "baudrate",
    ),
    "config detector baudrate huge": (
        {"c.toml": _config("baudrate = 9600", "baudrate = 99999999999999999999")},
        ["config", "check", "{tmp}/c.toml"],
        "baudrate",
    ),
    "config min_deg -500": (
        {"c.toml": _config("min_deg = 5.0", "min_deg = -500")},
        ["config", "check", "{tmp}/c.toml"],
        "min_deg",
    ),
    "config scpi attribute access": (
        {
            "c.toml": _config(
                'set_range = "SENS:CURR:RANG {range_a:.6E}"',
                'set_range = "SENS:CURR:RANG {range_a.__class__}"',
            )
        },
        ["config", "check", "{tmp}/c.toml"],
        "set_range",
    ),  # fmt: skip
    "config scpi index access": (
        {
            "c.toml": _config(
                'set_nplc = "SENS:CURR:NPLC {nplc:g}"', 'set_nplc = "SENS:CURR:NPLC {nplc[0]}"'
            )
        },
        ["config", "check", "{tmp}/c.toml"],
        "set_nplc",
    ),  # fmt: skip
    "config full-width digit": (
        {"c.toml": _config("min_deg = 5.0", "min_deg = １")},
        ["config", "check", "{tmp}/c.toml"],
        "c.toml",
    ),
    "plan binary": (
        {"p.toml": b"\x00\x01\xff\xfe\x80"},
        ["acquire", "--simulated", "--plan", "{tmp}/p.toml", "--out", "{tmp}/s.h5", "--dry-run"],
        "p.toml",
    ),
    "plan latin-1": (
        {"p.toml": 'name = "café"\n'.encode("latin-1")},
        ["acquire", "--simulated", "--plan", "{tmp}/p.toml", "--out", "{tmp}/s.h5", "--dry-run"],
        "p.toml",
    ),
    "plan stop inf": (
        {
            "p.toml": _plan(
                'kind = "grid"\ntheta_deg = [90.0]\n'
                "phi_i_deg = {start = 10.0, stop = inf, step = 10.0}\n"
                "phi_r_deg = [100.0]"
            )
        },
        ["acquire", "--simulated", "--plan", "{tmp}/p.toml", "--out", "{tmp}/s.h5", "--dry-run"],
        "phi_i_deg",
    ),  # fmt: skip
    "plan full-width range": (
        {
            "p.toml": _plan(
                'kind = "grid"\ntheta_deg = [90.0]\n'
                'phi_i_deg = {start = "１0", stop = 60.0, step = 10.0}\n'
                "phi_r_deg = [100.0]"
            )
        },
        ["acquire", "--simulated", "--plan", "{tmp}/p.toml", "--out", "{tmp}/s.h5", "--dry-run"],
        "phi_i_deg",
    ),  # fmt: skip
    "plan 1e-300 step": (
        {"p.toml": _plan('kind = "half-vector"\ntheta_deg = [90.0]\nstep_deg = 1e-300')},
        ["acquire", "--simulated", "--plan", "{tmp}/p.toml", "--out", "{tmp}/s.h5", "--dry-run"],
        "points",
    ),
    "plan 1700 planes": (
        {"p.toml": _plan(f'kind = "half-vector"\ntheta_deg = [{PLANES}]\nstep_deg = 1.0')},
        ["acquire", "--simulated", "--plan", "{tmp}/p.toml", "--out", "{tmp}/s.h5", "--dry-run"],
        "points",
    ),
    "info on a directory": ({"adir/.keep": ""}, ["info", "{tmp}/adir"], "directory"),
    "recover a directory": ({"adir/.keep": ""}, ["recover", "{tmp}/adir"], "directory"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_one_line_exit_2(case, tmp_path, capsys, recwarn):
    files, argv, needle = CASES[case]
    for name, content in files.items():
        p = tmp_path / name
        p.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes):
            p.write_bytes(content)
        else:
            p.write_text(content, encoding="utf-8")
    code = main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("microbrdf:") and needle in lines[0], err
    assert "Traceback" not in err
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]


def test_forward3d_refuses_a_huge_field_at_once(tmp_path, capsys):
    path = tmp_path / "big.npy"
    np.save(path, np.zeros((3000, 3000)))
    code = main(["forward3d", str(path), "--theta-deg", "90", "--out", str(tmp_path / "f.csv")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert err.startswith("microbrdf: ") and "big.npy" in err and "too large" in err
