"""Rooms keep to themselves (issue 14): the drivers do not import the science, importing the
science changes nothing process-wide (the entry points pin BLAS), and the production code reaches
the simulator only where the instrument is built."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _python(code: str) -> str:
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    env["PYTHONPATH"] = str(ROOT)
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=120, check=True)  # fmt: skip
    return r.stdout.strip()


def test_drivers_do_not_import_the_science():
    out = _python(
        "import sys, json\n"
        "import drivers.base, drivers.errors, drivers.goniometer, drivers.light_source\n"
        "import drivers.detector\n"
        "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] == 'estimation')))"
    )
    assert json.loads(out) == []


def test_importing_the_science_pins_nothing():
    out = _python(
        "import os, json\n"
        "import estimation, estimation.errors\n"
        "print(json.dumps([v for v in ('OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS') "
        "if v in os.environ]))"
    )
    assert json.loads(out) == []


def test_the_entry_point_pins_blas():
    out = _python(
        "import os\nfrom app.cli import main\n"
        "main(['config', 'check', 'config/simulated.toml'])\n"
        "print(os.environ.get('OPENBLAS_NUM_THREADS'))"
    )
    assert out.splitlines()[-1] == "1"


def test_input_error_is_one_class():
    import common.errors
    import estimation.errors

    assert estimation.errors.InputError is common.errors.InputError


def test_production_code_imports_the_simulator_only_where_the_instrument_is_built():
    out = _python(
        "import sys, json, pkgutil, importlib\n"
        "import app.instrument, app.engine, app.run.service, app.run.commands\n"
        "import app.calibration_use, calibration.procedures\n"
        "import app.cli, app.gui, app.commands\n"
        "for pkg in (app.commands, app.gui):\n"
        "    for m in pkgutil.iter_modules(pkg.__path__):\n"
        "        importlib.import_module(pkg.__name__ + '.' + m.name)\n"
        "print(json.dumps(sorted(m for m in sys.modules if m.startswith('drivers.sim'))))"
    )
    assert json.loads(out) == []


def test_the_simulator_lives_in_drivers_sim():
    """Issue 14: the emulated devices are drivers/sim (``sim serve``'s in drivers/sim/serve.py);
    issue 24: the simulated instrument built on them is the factory's backend,
    app/run/sim_backend.py, so drivers/sim imports nothing from app/ (no package cycle)."""
    assert not (ROOT / "app" / "sim_instrument.py").exists()
    assert not (ROOT / "app" / "simserve.py").exists()
    assert not (ROOT / "drivers" / "sim" / "instrument.py").exists()
    assert (ROOT / "drivers" / "sim" / "serve.py").exists()
    assert (ROOT / "app" / "run" / "sim_backend.py").exists()
    out = _python(
        "import sys, json, pkgutil, importlib\n"
        "import drivers.sim\n"
        "for m in pkgutil.iter_modules(drivers.sim.__path__):\n"
        "    importlib.import_module('drivers.sim.' + m.name)\n"
        "print(json.dumps(sorted(m for m in sys.modules if m == 'app' or m.startswith('app.'))))"
    )
    assert json.loads(out.splitlines()[-1]) == []


def test_a_hardware_instrument_from_the_gui_does_not_import_the_simulator():
    """The GUI's instrument factory on the hardware example config (its ports absent here: the
    connection fails) never imports drivers/sim."""
    path = ROOT / "config" / "hardware-example.toml"
    out = _python(
        "import sys, json\n"
        "from app.gui.main_window import default_instrument_factory\n"
        "try:\n"
        f"    default_instrument_factory(False, {str(path)!r})\n"
        "except Exception as exc:\n"
        "    print(type(exc).__name__, exc)\n"
        "print(json.dumps(sorted(m for m in sys.modules if m.startswith('drivers.sim'))))"
    )
    assert json.loads(out.splitlines()[-1]) == []
