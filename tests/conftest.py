"""Test-wide settings: Qt runs offscreen (no display on CI), hypothesis profiles, and the
user's folders (Qt settings, data) point into a temporary folder, so no test — nor a command it
starts — writes into the real ``~/.config/microbrdf`` or ``~/.local/share/microbrdf``."""

import atexit
import gc
import os
import shutil
import tempfile

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
_HOME = tempfile.mkdtemp(prefix="microbrdf-tests-")
atexit.register(shutil.rmtree, _HOME, ignore_errors=True)
os.environ["XDG_CONFIG_HOME"] = os.path.join(_HOME, "config")
os.environ["XDG_DATA_HOME"] = os.path.join(_HOME, "data")
os.environ.setdefault("MICROBRDF_DATA_DIR", os.path.join(_HOME, "microbrdf-data"))
# device lock files too: a test's simulated endpoints never meet a real run's (or another
# test process's, under pytest-xdist) in ~/.cache/microbrdf/locks
os.environ.setdefault("MICROBRDF_LOCK_DIR", os.path.join(_HOME, "locks"))

import pytest  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402

from common.blas import pin_blas  # noqa: E402

pin_blas()  # as every entry point does

settings.register_profile(
    "ci", max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile("ci")


@pytest.fixture(autouse=True)
def _qt_garbage_collected_in_the_main_thread(request):
    """After a test with Qt widgets (torn down after qtbot closed them), their garbage cycles are
    collected here, in the GUI thread: left to the automatic collector, a later test's engine
    thread could collect them, and PySide destroying a QObject outside the GUI thread can
    deadlock with it (app/gui/gui_gc.py)."""
    yield
    if "qtbot" in request.fixturenames:
        gc.collect()
