"""Test-wide settings: Qt runs offscreen (no display on CI), hypothesis profiles, and the
user's folders (Qt settings, data) point into a temporary folder, so no test — nor a command it
starts — writes into the real ``~/.config/microbrdf`` or ``~/.local/share/microbrdf``."""

import atexit
import os
import shutil
import tempfile

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
_HOME = tempfile.mkdtemp(prefix="microbrdf-tests-")
atexit.register(shutil.rmtree, _HOME, ignore_errors=True)
os.environ["XDG_CONFIG_HOME"] = os.path.join(_HOME, "config")
os.environ["XDG_DATA_HOME"] = os.path.join(_HOME, "data")
os.environ.setdefault("MICROBRDF_DATA_DIR", os.path.join(_HOME, "microbrdf-data"))

from hypothesis import HealthCheck, settings  # noqa: E402

from common.blas import pin_blas  # noqa: E402

pin_blas()  # as every entry point does

settings.register_profile(
    "ci", max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile("ci")
