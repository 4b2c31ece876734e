"""Issue 27 §3: no socket the project opens listens beyond loopback, in any command's default.

The real commands run in subprocesses; their whole process tree (a local Dask cluster's
scheduler, nannies and workers included) is watched with psutil while they run, and every
listening TCP socket and bound UDP socket is recorded.
"""

from __future__ import annotations

import ipaddress
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    env.pop("DASK_SCHEDULER_ADDRESS", None)
    return env


def _listening(root: psutil.Process, skip=frozenset()) -> set[tuple[str, int, int]]:
    """(address, port, pid) of every socket ``root``'s process tree listens on (but the
    processes ``skip``: what the test harness started before)."""
    found: set[tuple[str, int, int]] = set()
    try:
        procs = [root, *root.children(recursive=True)]
    except psutil.NoSuchProcess:
        return found
    procs = [p for p in procs if p.pid not in skip]
    for p in procs:
        try:
            conns = p.net_connections(kind="inet")
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            continue
        for c in conns:
            listening = c.status == psutil.CONN_LISTEN or (
                c.type == 2 and not c.raddr  # a bound UDP socket (SOCK_DGRAM)
            )
            if listening and c.laddr:
                found.add((c.laddr.ip, c.laddr.port, p.pid))
    return found


def _beyond_loopback(found) -> list:
    return sorted(a for a in found if not ipaddress.ip_address(a[0].split("%")[0]).is_loopback)


def _watch(proc: subprocess.Popen, until, timeout_s: float) -> set:
    root = psutil.Process(proc.pid)
    found: set = set()
    t_end = time.monotonic() + timeout_s
    while proc.poll() is None and time.monotonic() < t_end:
        found |= _listening(root)
        if until(found):
            break
        time.sleep(0.05)
    return found


def test_batch_estimate_local_cluster_listens_on_loopback_only(tmp_path):
    brdf = tmp_path / "in.csv"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "app",
            "forward",
            str(ROOT / "config/examples/v-groove.csv"),
            "--out",
            str(brdf),
            "--step-deg",
            "2",
        ],
        check=True,
        env=_env(),
        capture_output=True,
        timeout=120,
    )
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "app",
            "batch",
            "estimate",
            str(brdf),
            "--out",
            str(tmp_path / "out"),
            "--workers",
            "1",
            "--no-progress",
            "--time-budget",
            "2",
        ],
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        found = _watch(proc, lambda f: False, timeout_s=240)
        out, err = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err.decode()
    # the cluster was seen: the scheduler's port and each worker's and nanny's
    assert len({port for _, port, _ in found}) >= 3, found
    assert _beyond_loopback(found) == []


def test_sim_serve_listens_on_loopback_only(tmp_path):
    ready = tmp_path / "ready.json"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "app",
            "sim",
            "serve",
            "--speed",
            "fast",
            "--ready-file",
            str(ready),
        ],
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        t_end = time.monotonic() + 60
        while not ready.exists():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < t_end, "sim serve did not start"
            time.sleep(0.05)
        info = json.loads(ready.read_text())
        found = _watch(proc, lambda f: any(p == info["modbus_port"] for _, p, _ in f), 10)
        assert any(p == info["modbus_port"] for _, p, _ in found), found
        assert _beyond_loopback(found) == []
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()


@pytest.mark.parametrize("dashboard", [False, True])
def test_local_cluster_dashboard_off_by_default_and_loopback_when_asked(dashboard):
    import urllib.error
    import urllib.request

    from app.batch.cluster import open_client

    me = psutil.Process()
    before = frozenset(p.pid for p in me.children(recursive=True))  # e.g. tests/batch's cluster
    mine = frozenset(c.laddr for c in me.net_connections(kind="inet") if c.laddr)
    with open_client(None, 1, commands=False, dashboard=dashboard) as client:
        http = client.scheduler_info()["services"]["dashboard"]  # the scheduler's HTTP port
        found = {
            (a, p, pid)
            for a, p, pid in _listening(me, before)
            if pid != me.pid or (a, p) not in {(x.ip, x.port) for x in mine}
        }
        base = f"http://127.0.0.1:{http}"
        with urllib.request.urlopen(f"{base}/health", timeout=10) as r:
            assert r.status == 200
        try:
            with urllib.request.urlopen(f"{base}/status", timeout=10) as r:
                status = r.status
        except urllib.error.HTTPError as exc:
            status = exc.code
    assert ("127.0.0.1", http) in {(a, p) for a, p, _ in found}
    assert _beyond_loopback(found) == []
    assert status == (200 if dashboard else 404)  # the dashboard's pages only when asked for
