"""`microbrdf sim serve` as a separate process: the vendors' own libraries talk to its devices,
`acquire --config` runs the real-hardware path against it, and faults are handled safely."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from app.session import read_session

ROOT = Path(__file__).resolve().parents[2]


def _env(tmp: Path) -> dict[str, str]:
    return {**os.environ, "MICROBRDF_DATA_DIR": str(tmp / "data"), "PYTHONUNBUFFERED": "1"}


class Server:
    def __init__(self, tmp: Path, speed: str = "fast", name: str = "ready.json") -> None:
        self.ready = tmp / name
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "app", "sim", "serve", "--speed", speed,
             "--ready-file", str(self.ready)],
            cwd=ROOT, env=_env(tmp), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        deadline = time.monotonic() + 20
        while not self.ready.exists():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"sim serve did not start: {self.proc.communicate()}")
            time.sleep(0.05)
        self.info = json.loads(self.ready.read_text())

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.communicate()
        return self.proc.returncode


@pytest.fixture
def server(tmp_path):
    s = Server(tmp_path)
    yield s
    s.stop()


def acquire(tmp: Path, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "app", "acquire", "--no-progress", *args],
        cwd=ROOT, env=_env(tmp), capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip


def info(path: Path) -> dict:
    r = subprocess.run(
        [sys.executable, "-m", "app", "info", str(path), "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=30, check=True,
    )  # fmt: skip
    return json.loads(r.stdout)


def test_vendor_libraries_talk_to_the_devices(server):
    i = server.info
    assert set(i) >= {
        "dynamixel_port", "baudrate", "servo_ids", "modbus_host", "modbus_port",
        "modbus_device_id", "detector_port", "config",
    }  # fmt: skip
    # the official Dynamixel SDK pings every ID: model 1020 (XM430-W350)
    from dynamixel_sdk import COMM_SUCCESS, PacketHandler, PortHandler

    port = PortHandler(i["dynamixel_port"])
    assert port.openPort() and port.setBaudRate(i["baudrate"])
    try:
        ph = PacketHandler(2.0)
        for axis, dxl_id in i["servo_ids"].items():
            model, result, error = ph.ping(port, dxl_id)
            assert result == COMM_SUCCESS and error == 0, axis
            assert model == 1020
    finally:
        port.closePort()
    # a plain pymodbus client reads the documented registers
    from pymodbus.client import ModbusTcpClient

    c = ModbusTcpClient(i["modbus_host"], port=i["modbus_port"])
    assert c.connect()
    try:
        rr = c.read_input_registers(0, count=2, device_id=i["modbus_device_id"])
        assert not rr.isError()
        output, status = rr.registers
        assert output == 0 and status & 0b1 == 0  # lamp off at start
        sp = c.read_holding_registers(0, count=1, device_id=i["modbus_device_id"])
        assert not sp.isError()
    finally:
        c.close()
    # pyserial *IDN? answers one line
    import serial

    with serial.Serial(i["detector_port"], 9600, timeout=1.0) as s:
        s.reset_input_buffer()
        s.write(b"*IDN?\n")
        line = s.readline().decode()
        assert line.endswith("\n") and "6485" in line
        s.timeout = 0.2
        assert s.read(100) == b""  # exactly one line


def test_acquire_config_against_sim_serve_and_refusals(tmp_path, server):
    # a second server on the same ready file is refused with a clear message
    r = subprocess.run(
        [sys.executable, "-m", "app", "sim", "serve", "--ready-file", str(server.ready)],
        cwd=ROOT, env=_env(tmp_path), capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert r.returncode == 2
    assert "another `microbrdf sim serve`" in r.stderr and str(server.proc.pid) in r.stderr
    # the real-hardware path, from the generated config
    out = tmp_path / "s.h5"
    r = acquire(tmp_path, "--config", server.info["config"], "--plan", "paper",
                "--step-deg", "10", "--out", str(out))  # fmt: skip
    assert r.returncode == 0, r.stderr
    i = info(out)
    assert i["completed"] == i["planned"] == 136 and i["duplicates"] == 0
    s = read_session(out)
    assert s.metadata["simulated"] is False
    assert float(s.points["signal"].max()) > 1e-6  # light reached the detector
    # SIGTERM stops the server cleanly and removes its files
    assert server.stop() == 0
    assert not server.ready.exists() and not Path(server.info["config"]).exists()


def test_simulator_killed_mid_acquisition(tmp_path):
    srv = Server(tmp_path, speed="real")
    out = tmp_path / "k.h5"
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "acquire", "--no-progress", "--config",
         srv.info["config"], "--step-deg", "10", "--out", str(out)],
        cwd=ROOT, env=_env(tmp_path), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 30
        n = 0
        while n < 3 and time.monotonic() < deadline:
            try:
                n = len(read_session(out).points)
            except Exception:  # noqa: BLE001 - not there yet
                n = 0
            time.sleep(0.1)
        srv.proc.send_signal(signal.SIGKILL)
        _, err = proc.communicate(timeout=40)
    finally:
        if proc.poll() is None:
            proc.kill()
        srv.stop()
    # the simulator (and with it the lamp controller) is gone: the lamp cannot be read back, so
    # the run says so and exits 3, never "lamp off" (issue 15)
    assert proc.returncode == 3, err
    last = err.strip().splitlines()[-1]
    assert any(dev in last for dev in ("goniometer", "light source", "detector")), last
    assert "lamp state unknown" in last and "lamp off" not in last
    s = read_session(out)
    assert s.exit_status == "failed" and s.closed
    assert len(s.points) >= 3 and s.duplicates == 0
    # a hardware resume never opens the endpoints its file names unasked (issue 15): without
    # --config or --yes it is refused in one line that names them, and nothing is touched
    before = out.read_bytes()
    r = subprocess.run(
        [sys.executable, "-m", "app", "acquire", "--no-progress", "--resume", str(out)],
        cwd=ROOT, env=_env(tmp_path), capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    line = r.stderr.strip()
    assert line.count("\n") == 0 and "--config FILE" in line and "--yes" in line
    assert read_session(out).config_toml and "goniometer" in line
    assert "connecting" not in r.stdout
    assert out.read_bytes() == before
    # with the operator's --config, the keys in which it differs from the stored one are shown
    from app.config import dump_toml

    stored = tomllib.loads(read_session(out).config_toml)
    old_port, new_port = stored["goniometer"]["port"], str(tmp_path / "ttyUSB-new")
    stored["goniometer"]["port"] = new_port
    cfg = tmp_path / "operator.toml"
    cfg.write_text(dump_toml(stored))
    r = subprocess.run(
        [sys.executable, "-m", "app", "acquire", "--no-progress", "--resume", str(out),
         "--config", str(cfg)],
        cwd=ROOT, env=_env(tmp_path), capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert "differs from the config stored" in r.stdout, r.stdout + r.stderr
    changes = [x.strip() for x in r.stdout.splitlines() if x.startswith("  ")]
    assert changes == [f'goniometer.port: "{old_port}" → "{new_port}"']
    assert r.returncode == 1 and "ttyUSB-new" in r.stderr  # the new port is the one opened


def test_missing_port_is_named(tmp_path):
    from app.config import dump_toml, read_toml

    d = read_toml(ROOT / "config" / "hardware-example.toml")
    d["goniometer"]["port"] = str(tmp_path / "ttyUSB-missing")
    d["light_source"].update(host="127.0.0.1", port=9, reconnect_attempts=1, backoff_max_s=0.1)
    cfg = tmp_path / "c.toml"
    cfg.write_text(dump_toml(d))
    r = acquire(tmp_path, "--config", str(cfg), "--step-deg", "10", "--out", str(tmp_path / "s.h5"))
    assert r.returncode == 1
    # the ports are claimed before any device is talked to: the missing one is named first
    last = r.stderr.strip().splitlines()[-1]
    assert "goniometer" in last and "ttyUSB-missing" in last
