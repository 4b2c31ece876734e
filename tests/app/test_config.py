"""Instrument configs: the bundled ones are valid; errors name the file, the key, the problem."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.cli import main
from app.config import config_from_dict, dump_toml, load_config, parse_config, read_toml
from estimation.errors import InputError

ROOT = Path(__file__).resolve().parents[2]
HW = ROOT / "config" / "hardware-example.toml"


def test_hardware_example_is_valid_and_complete():
    c = load_config(HW)
    assert c.name == "lab-goniometer-1"
    assert {a.name: a.servo_id for a in c.goniometer.axes} == {"light": 1, "detector": 2, "tilt": 3}
    assert c.goniometer.axis("light").gear_ratio == 3.0
    assert c.light_source.host == "192.168.1.50" and c.light_source.device_id == 1
    assert c.detector.commands["read"] == "READ?"
    assert c.run.park == {"light": 20.0, "detector": 160.0}
    assert c.limits().axes["tilt"] == (30.0, 150.0)
    m = c.motion()
    assert m.integration_s == pytest.approx(0.02)
    assert m.axes["light"].velocity_deg_s == pytest.approx(30.0, rel=0.05)


def test_config_check_command(capsys):
    assert main(["config", "check", str(HW)]) == 0
    assert "OK" in capsys.readouterr().out


def _with(**changes) -> dict:
    d = read_toml(HW)
    for path, v in changes.items():
        *tables, key = path.split("__")
        t = d
        for name in tables:
            t = t[name]
        t[key] = v
    return d


@pytest.mark.parametrize(
    "changes, needle",
    [
        ({"goniometer__axes__light__servo_id": 300}, "[goniometer.axes.light] servo_id"),
        ({"goniometer__baudrate": 12345}, "[goniometer] baudrate"),
        ({"light_source__port": "x"}, "port"),
        ({"light_source__bogus": 1}, "bogus"),
        ({"detector__nplc": -1.0}, "nplc"),
        ({"run__n_average": 0}, "[run] n_average"),
        ({"run__lamp_intensity": 1.5}, "[run] lamp_intensity"),
        ({"run__colour": "red"}, "[run] colour: unknown key"),
        ({"sample__ior": [1]}, "[sample] ior"),
    ],
)
def test_errors_name_file_key_and_problem(tmp_path, capsys, changes, needle):
    f = tmp_path / "bad.toml"
    f.write_text(dump_toml(_with(**changes)))
    assert main(["config", "check", str(f)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert str(f) in err and needle in err


def test_missing_table_unknown_table_syntax_and_missing_file(tmp_path):
    d = read_toml(HW)
    del d["detector"]
    with pytest.raises(InputError, match=r"x\.toml: \[detector\]: missing table"):
        config_from_dict(d, "x.toml")
    with pytest.raises(InputError, match=r"\[lamp\]: unknown table"):
        config_from_dict({**read_toml(HW), "lamp": {}}, "x.toml")
    with pytest.raises(InputError, match="not valid TOML"):
        parse_config("[goniometer\nport=1", "y.toml")
    with pytest.raises(InputError, match="config file not found"):
        load_config(tmp_path / "nope.toml")


def test_dump_toml_round_trips():
    d = read_toml(HW)
    again = parse_config(dump_toml(d), "round-trip")
    assert again == config_from_dict(d, "round-trip", again.text)
    assert read_toml_text(dump_toml(d)) == d


def read_toml_text(text: str) -> dict:
    import tomllib

    return tomllib.loads(text)


def test_config_differences_name_each_changed_key():
    from app.config import config_differences

    stored = '[goniometer]\nport = "/dev/pts/3"\nbaudrate = 1000000\n[detector]\nnplc = 1.0\n'
    local = '[goniometer]\nport = "/dev/ttyUSB0"\nbaudrate = 1000000\n[light_source]\nport = 502\n'
    assert config_differences(stored, local) == [
        "detector.nplc: 1.0 → unset",
        'goniometer.port: "/dev/pts/3" → "/dev/ttyUSB0"',
        "light_source.port: unset → 502",
    ]
    assert config_differences(stored, stored) == []
    many = "\n".join(f"k{i} = {i}" for i in range(12))
    out = config_differences(many, "")
    assert len(out) == 9 and out[-1] == "and 4 more"
