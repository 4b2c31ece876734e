"""Exclusive devices (issue 15 part 4): one process per serial port and per Modbus endpoint.

A second process on the same devices is refused in one line naming the port (and the holder's
PID), exit 2, before it sends anything: the first run keeps all its points and its lamp."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from app.config import load_config
from app.session import read_session
from drivers.device_lock import EndpointLock
from drivers.errors import DeviceBusy

from .test_simserve import ROOT, Server, _env, info

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="flock and ptys (Linux)")


def _acquire_proc(tmp: Path, config: str, out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "app", "acquire", "--no-progress", "--config", config,
         "--plan", "paper", "--step-deg", "30", "--out", str(out), *extra],
        cwd=ROOT, env=_env(tmp), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def test_second_acquire_on_the_same_devices_is_refused_and_disturbs_nothing(tmp_path):
    srv = Server(tmp_path, speed="real")
    first_out, second_out = tmp_path / "first.h5", tmp_path / "second.h5"
    first = _acquire_proc(tmp_path, srv.info["config"], first_out)
    try:
        deadline = time.monotonic() + 60
        n = 0
        while n < 2 and time.monotonic() < deadline and first.poll() is None:
            try:
                n = len(read_session(first_out).points)
            except Exception:  # noqa: BLE001 - not there yet
                n = 0
            time.sleep(0.1)
        assert n >= 2 and first.poll() is None, "the first run did not get going"
        second = _acquire_proc(tmp_path, srv.info["config"], second_out)
        _, err2 = second.communicate(timeout=60)
        assert first.poll() is None, "the second run ended the first"
        _, err1 = first.communicate(timeout=300)
    finally:
        for p in (first,):
            if p.poll() is None:
                p.kill()
        srv.stop()
    assert second.returncode == 2, err2
    lines = err2.strip().splitlines()
    assert len(lines) == 1, err2
    assert srv.info["dynamixel_port"] in lines[0] and "in use by another process" in lines[0]
    assert f"PID {first.pid}" in lines[0]
    assert not second_out.exists()
    assert first.returncode == 0, err1
    i = info(first_out)
    assert i["completed"] == i["planned"] and i["duplicates"] == 0
    s = read_session(first_out)
    assert s.exit_status == "success"
    assert not (s.points["status"] != 0).any()


def test_detector_port_is_exclusive(tmp_path):
    from drivers.detector import DetectorConfig, ScpiDetector

    master, slave = os.openpty()
    try:
        port = os.ttyname(slave)
        a, b = ScpiDetector(DetectorConfig(port=port)), ScpiDetector(DetectorConfig(port=port))
        a.claim()
        with pytest.raises(DeviceBusy, match=f"detector: {port} is in use by another process"):
            b.claim()
        a.close()
        b.claim()  # free once the holder closed it
        b.close()
    finally:
        os.close(master)
        os.close(slave)


def test_goniometer_port_is_exclusive_and_a_baud_change_keeps_it(tmp_path):
    from drivers.goniometer import DynamixelGoniometer

    master, slave = os.openpty()
    try:
        port = os.ttyname(slave)
        cfg = load_config(ROOT / "config" / "hardware-example.toml").goniometer
        from dataclasses import replace

        cfg = replace(cfg, port=port)
        a, b = DynamixelGoniometer(cfg), DynamixelGoniometer(cfg)
        a.claim()  # opens at the SDK's default rate, then sets the config's: lock kept
        a.bus.port.setBaudRate(115200)
        with pytest.raises(DeviceBusy, match=f"goniometer: {port} is in use by another process"):
            b.claim()
        assert not _readable(master)  # claiming sends nothing
        a.close()
        b.claim()
        b.close()
    finally:
        os.close(master)
        os.close(slave)


def _readable(fd: int) -> bool:
    import select

    return bool(select.select([fd], [], [], 0.05)[0])


def test_lamp_endpoint_lock_names_the_holder_and_dies_with_it(tmp_path, monkeypatch):
    monkeypatch.setenv("MICROBRDF_LOCK_DIR", str(tmp_path / "locks"))
    code = (
        "import sys, time; from drivers.device_lock import EndpointLock; "
        "l = EndpointLock('light source', 'tcp 127.0.0.1:1502'); l.acquire(); "
        "print('held', flush=True); time.sleep(60)"
    )
    holder = subprocess.Popen(
        [sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        lock = EndpointLock("light source", "tcp 127.0.0.1:1502")
        with pytest.raises(DeviceBusy, match=rf"tcp 127.0.0.1:1502 is in use .*PID {holder.pid}"):
            lock.acquire()
        holder.kill()
        holder.wait(10)
        lock.acquire()  # a killed holder's flock died with it
        assert lock.held
        lock.release()
        assert not lock.path.exists()
    finally:
        if holder.poll() is None:
            holder.kill()
