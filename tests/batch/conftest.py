"""A real Dask cluster for the batch tests: ``MICROBRDF_TEST_SCHEDULER`` if ``.ci/run`` started
one, else a scheduler and two workers on 127.0.0.1 started here for the session."""

from __future__ import annotations

import os

import pytest

from tests.batch import cluster


@pytest.fixture(scope="session")
def dask_scheduler(tmp_path_factory):
    """The address of a running scheduler with (at least) two workers."""
    address = os.environ.get(cluster.ENV_ADDRESS, "").strip()
    if address:
        cluster.wait_for_workers(address, 2, timeout_s=30.0)
        yield address
        return
    address, procs = cluster.up(tmp_path_factory.mktemp("dask"))
    try:
        yield address
    finally:
        cluster.stop(procs[::-1])


@pytest.fixture(autouse=True)
def _no_ambient_scheduler(monkeypatch):
    """Tests say which cluster they use; a developer's DASK_SCHEDULER_ADDRESS is not it."""
    monkeypatch.delenv("DASK_SCHEDULER_ADDRESS", raising=False)
