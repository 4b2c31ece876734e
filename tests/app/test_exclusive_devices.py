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
         "--plan", "paper", "--step-deg", "15", "--out", str(out), *extra],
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
        # no check that the first still runs: on a loaded machine it may end meanwhile; the
        # refusal naming its PID proves they overlapped, its complete session that it was not
        # disturbed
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


def test_lamp_endpoint_lock_names_the_holder_and_dies_with_it(tmp_path):
    import getpass

    endpoint = f"tcp 127.0.0.1:{os.getpid() % 50000 + 10000}"  # system-wide: one per test run
    code = (
        "import sys, time; from drivers.device_lock import EndpointLock; "
        f"l = EndpointLock('light source', {endpoint!r}); l.acquire(); "
        "print('held', flush=True); time.sleep(60)"
    )
    holder = subprocess.Popen(
        [sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        lock = EndpointLock("light source", endpoint)
        who = rf"\(PID {holder.pid}, user {getpass.getuser()}\)"
        with pytest.raises(DeviceBusy, match=rf"{endpoint} is in use by another process {who}"):
            lock.acquire()
        holder.kill()
        holder.wait(10)
        lock.acquire()  # a killed holder's flock died with it
        assert lock.held
        lock.release()
    finally:
        if holder.poll() is None:
            holder.kill()


def _read_points(path: Path) -> int:
    try:
        return len(read_session(path).points)
    except Exception:  # noqa: BLE001 - not there yet
        return 0


def test_a_second_lock_folder_cannot_take_the_same_lamp(tmp_path):
    """Issue 27 §2: two runs under different ``MICROBRDF_LOCK_DIR`` (as two users or two
    environments would be), on their own serial ports but the same Modbus lamp: the second is
    refused by the lamp's endpoint, the first's PID and user, exit 2; the first keeps its lamp."""
    import getpass
    import tomllib

    from app.config import dump_toml

    srv_a = Server(tmp_path, speed="real", name="a.json")
    srv_b = Server(tmp_path, speed="fast", name="b.json")
    cfg_a = tomllib.loads(Path(srv_a.info["config"]).read_text())
    cfg_b = tomllib.loads(Path(srv_b.info["config"]).read_text())
    cfg_b["light_source"] = cfg_a["light_source"]  # B's own ports, A's lamp
    second_cfg = tmp_path / "second.toml"
    second_cfg.write_text(dump_toml(cfg_b))
    first_out, second_out = tmp_path / "first.h5", tmp_path / "second.h5"
    env_a = {**_env(tmp_path), "MICROBRDF_LOCK_DIR": str(tmp_path / "locks-a")}
    env_b = {**_env(tmp_path), "MICROBRDF_LOCK_DIR": str(tmp_path / "locks-b")}
    argv = [sys.executable, "-m", "app", "acquire", "--no-progress", "--plan", "paper",
            "--step-deg", "15"]  # fmt: skip
    first = subprocess.Popen(
        [*argv, "--config", srv_a.info["config"], "--out", str(first_out)],
        cwd=ROOT, env=env_a, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while _read_points(first_out) < 2 and time.monotonic() < deadline:
            assert first.poll() is None, first.communicate()
            time.sleep(0.1)
        assert _read_points(first_out) >= 2, "the first run did not get going"
        second = subprocess.run(
            [*argv, "--config", str(second_cfg), "--out", str(second_out)],
            cwd=ROOT, env=env_b, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        # no check that the first still runs: on a loaded machine it may end meanwhile; the
        # refusal naming its PID proves they overlapped, its complete session that it was not
        # disturbed
        _, err1 = first.communicate(timeout=300)
    finally:
        if first.poll() is None:
            first.kill()
        srv_a.stop()
        srv_b.stop()
    assert second.returncode == 2, second.stderr
    lines = second.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in second.stderr, second.stderr
    port = cfg_a["light_source"]["port"]
    assert f":{port} is in use by another process" in lines[0], lines[0]
    assert f"(PID {first.pid}, user {getpass.getuser()})" in lines[0], lines[0]
    assert not second_out.exists()
    assert not (tmp_path / "locks-a").exists() and not (tmp_path / "locks-b").exists()
    assert first.returncode == 0, err1
    i = info(first_out)
    assert i["completed"] == i["planned"] and i["duplicates"] == 0
    s = read_session(first_out)
    assert s.exit_status == "success" and not (s.points["status"] != 0).any()


def test_the_system_wide_lock_file_is_open_to_every_user(tmp_path):
    from drivers import device_lock

    lock = EndpointLock("light source", f"tcp 127.0.0.1:{os.getpid() % 50000 + 10000}")
    assert lock.shared and str(lock.path.parent) in device_lock.SYSTEM_LOCK_DIRS
    lock.acquire()
    try:
        assert lock.path.stat().st_mode & 0o777 == 0o666
        assert lock.path.parent.stat().st_mode & 0o7777 == 0o1777
        assert lock.path.read_text().strip() == str(os.getpid())
    finally:
        lock.release()
    assert not lock.path.exists()  # its maker removes it
    # one made by another user (here: left by a killed run, not ours to remove) is taken over
    # and only emptied on release
    lock.path.write_text("999999999\n")
    os.chmod(lock.path, 0o666)
    if os.geteuid() == 0:
        os.chown(lock.path, 65534, 65534)
    lock.acquire()
    assert lock.path.read_text().strip() == str(os.getpid())
    lock.release()
    if os.geteuid() == 0:
        assert lock.path.read_text() == ""
        os.unlink(lock.path)


def test_without_a_system_wide_folder_the_fallback_is_used(tmp_path, monkeypatch):
    from drivers import device_lock

    ro = tmp_path / "ro"
    ro.mkdir()
    monkeypatch.setattr(device_lock, "SYSTEM_LOCK_DIRS", (str(tmp_path / "absent" / "x"),))
    monkeypatch.setenv("MICROBRDF_LOCK_DIR", str(tmp_path / "fallback"))
    lock = EndpointLock("light source", "tcp 127.0.0.1:1502")
    assert not lock.shared and lock.path.parent == tmp_path / "fallback"
    lock.acquire()
    lock.release()
    assert not lock.path.exists()
