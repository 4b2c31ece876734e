"""The same estimate on every machine: the command line in subprocesses that emulate others.

Each case runs ``microbrdf`` as a user would, in a fresh process, under other thread counts
(``NUMBA_NUM_THREADS`` 1, 2, 3), other BLAS kernels (``OPENBLAS_CORETYPE`` Prescott, Sandybridge
and Haswell, those this CPU can run: what another x86-64 would pick), and beside two CPU hogs.
Profiles, PLYs and the experiment's table must be byte-identical to the plain run's; reports the
same once their ``timings`` section (the one machine-dependent part) is left out, numbers within
1e-9 relative. Golden sha256 digests of a few outputs (``data/golden-digests.json``) catch a
drift that every process of one machine shares (another CI machine, another library build);
``MICROBRDF_UPDATE_GOLDEN=1`` rewrites them after an intended change of the estimator.

The inputs are not our flatland model's alone: an analytic GGX slice and a two-scale mixture in
1/sr (rough regime, ``brdf3d``), a ray-cast 3-D surface, noisy V, three planes, and an acquired
session."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
DATA = Path(__file__).with_name("data")
GOLDEN = DATA / "golden-digests.json"
METAL = "1.2+7.3j"


def _cpu_flags() -> set[str]:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


_FLAGS = _cpu_flags()
#: the BLAS kernels to emulate, each only where this CPU has its instructions
CORETYPES = [
    name
    for name, need in (("Prescott", "sse3"), ("Sandybridge", "avx"), ("Haswell", "avx2"))
    if need in _FLAGS or (need == "sse3" and "pni" in _FLAGS)
]
#: thread counts 1, 2 and 3 but the machine's own (the reference run has it)
THREADS = sorted({1, 2, 3} - {os.cpu_count()})
ENVIRONMENTS = {
    **{f"numba-{k}": {"NUMBA_NUM_THREADS": str(k)} for k in THREADS},
    **{f"blas-{c.lower()}": {"OPENBLAS_CORETYPE": c} for c in CORETYPES},
}


def _write_grid(path: Path, V: np.ndarray, step: float, thetas=None) -> Path:
    from estimation.grid import grid_angles

    phi = grid_angles(step)
    pi, pr = np.meshgrid(phi, phi, indexing="ij")
    head = "phi_i_deg,phi_r_deg,value" + (",theta_deg" if thetas else "")
    rows = [head]
    for t, Vt in zip(thetas or [None], V if thetas else [V], strict=True):
        tail = "" if t is None else f",{t:g}"
        rows += [
            f"{a:.10g},{b:.10g},{float(v)!r}{tail}"
            for a, b, v in zip(pi.ravel(), pr.ravel(), Vt.ravel(), strict=True)
        ]
    path.write_text("\n".join(rows) + "\n")
    return path


def _write_lab(path: Path, ti, to, f) -> Path:
    with open(path, "w") as fh:
        fh.write("theta_i_deg,theta_o_deg,value\n")
        fh.writelines(f"{a:.10g},{b:.10g},{v:.12g}\n" for a, b, v in zip(ti, to, f, strict=True))
    return path


def make_inputs(folder: Path) -> dict[str, Path]:
    """The cases' input files (each made once, in this process: every child reads the same)."""
    from estimation.csvio import read_profile
    from estimation.experiment import GeneratorSettings, random_section, ray_cast_section
    from estimation.forward import visible_measure
    from estimation.fresnel import parse_index
    from estimation.microfacet import inplane_brdf, lab_slice
    from estimation.profile import Profile

    out = {}
    V = visible_measure(read_profile(ROOT / "config/examples/facets-half-degree.csv"), 1.0)
    rng = np.random.default_rng(5)
    out["paper"] = _write_grid(
        folder / "paper.csv", V * (1 + 0.01 * rng.standard_normal(V.shape)), 1.0
    )
    rng = np.random.default_rng(1007)
    V3 = ray_cast_section(random_section(rng, 1.0, GeneratorSettings(n_min=3, n_max=6)), rng)
    out["raycast"] = _write_grid(
        folder / "raycast.csv", V3 * (1 + 0.01 * rng.standard_normal(V3.shape)), 1.0
    )
    n = parse_index(METAL)
    step = 0.703125
    inc = np.round(np.linspace(11.25, 78.75, 7) / step) * step
    ti, to, f = lab_slice(
        "ggx", 0.2, step, inc, n=n, diffuse_rel=1e-3, noise_rel=0.01, noise_abs_rel=1e-4, seed=1
    )
    out["ggx"] = _write_lab(folder / "ggx.csv", ti, to, f)
    k = int(85 / 0.5)
    TI, TO = np.meshgrid(np.arange(10.0, 80.0, 10.0), 0.5 * np.arange(-k, k + 1), indexing="ij")
    f2 = (
        0.7 * inplane_brdf("ggx", 0.03, 90 + TI, 90 - TO, n)
        + 0.3 * inplane_brdf("ggx", 0.25, 90 + TI, 90 - TO, n)
        + 0.02 / np.pi
    )
    f2 = f2 * (1 + 0.01 * np.random.default_rng(2).standard_normal(f2.shape))
    out["twoscale"] = _write_lab(folder / "twoscale.csv", TI.ravel(), TO.ravel(), f2.ravel())
    P = Profile([0, 0.6, 1.1, 1.9, 2.4], [0, -0.5, 0.2, -0.3, 0.1])
    Vp = visible_measure(P, 2.0)
    rng = np.random.default_rng(9)
    planes = [Vp * (1 + 0.01 * rng.standard_normal(Vp.shape)) for _ in range(3)]
    out["planes"] = _write_grid(folder / "planes.csv", planes, 2.0, thetas=[60.0, 90.0, 120.0])
    out["session"] = DATA / "session-five-facets-2deg.h5"
    return out


#: name: (arguments after the input, output file name); budgets small so the suite stays quick
#: (every stop counts work, so a small budget is as deterministic as a large one)
CASES = {
    "paper": (["--time-budget", "5"], "paper.csv"),
    "raycast": (["--time-budget", "5"], "raycast.csv"),
    "ggx": (["--quantity", "brdf3d", "--ior", METAL, "--time-budget", "3"], "ggx.csv"),
    "twoscale": (["--quantity", "brdf3d", "--ior", METAL, "--time-budget", "3"], "twoscale.csv"),
    "planes": (["--time-budget", "3"], "planes.ply"),
    "session": (["--time-budget", "3"], "session.csv"),
}
EXPERIMENT = ["experiment", "--sections", "50", "--seed", "0", "--jobs", "1"]


def _child_env(extra: dict[str, str]) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_NUM_THREADS",)}
    env.pop("OPENBLAS_CORETYPE", None)
    env["PYTHONPATH"] = str(ROOT)
    env.update(extra)
    return env


def _cli(args: list[str], env: dict[str, str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "app.cli", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )


def run_all(inputs: dict[str, Path], folder: Path, extra: dict[str, str]) -> dict:
    """Every case under the environment ``extra``: {case: (output bytes, report or None)} and
    the experiment's table (its timing line left out)."""
    folder.mkdir(parents=True, exist_ok=True)
    env = _child_env(extra)
    out = {}
    for name, (opts, target) in CASES.items():
        dest, rep = folder / target, folder / f"{name}.json"
        r = _cli(["estimate", str(inputs[name]), "--out", str(dest), "--report", str(rep), *opts],
                 env, folder)  # fmt: skip
        assert r.returncode == 0, (name, extra, r.stderr[-2000:])
        out[name] = (dest.read_bytes(), json.loads(rep.read_text()))
    r = _cli(EXPERIMENT, env, folder)
    assert r.returncode == 0, (extra, r.stderr[-2000:])
    out["experiment"] = (
        "\n".join(x for x in r.stdout.splitlines() if not x.startswith("time ")).encode(),
        None,
    )
    return out


def without_timings(obj):
    if isinstance(obj, dict):
        return {k: without_timings(v) for k, v in obj.items() if k != "timings"}
    if isinstance(obj, list):
        return [without_timings(v) for v in obj]
    return obj


def report_differences(a, b, path: str = "") -> list[str]:
    """Where two reports (timings left out) differ: any decision, flag, count or text; numbers
    more than 1e-9 relative apart."""
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            return [f"{path}: keys {sorted(set(a) ^ set(b))}"]
        return [d for k in a for d in report_differences(a[k], b[k], f"{path}.{k}")]
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: {len(a)} against {len(b)} items"]
        pairs = enumerate(zip(a, b, strict=True))
        return [d for i, (x, y) in pairs for d in report_differences(x, y, f"{path}[{i}]")]
    if isinstance(a, float) and isinstance(b, float) and not isinstance(a, bool):
        if a == b or (np.isnan(a) and np.isnan(b)):
            return []
        if abs(a - b) <= 1e-9 * max(abs(a), abs(b)):
            return []
        return [f"{path}: {a!r} against {b!r}"]
    return [] if a == b else [f"{path}: {a!r} against {b!r}"]


def _guard_fired(obj) -> bool:
    if isinstance(obj, dict):
        return obj.get("wall_clock_guard_fired") is True or any(map(_guard_fired, obj.values()))
    if isinstance(obj, list):
        return any(map(_guard_fired, obj))
    return False


def assert_same(reference: dict, other: dict, label: str) -> None:
    for name, (data, rep) in reference.items():
        got, grep = other[name]
        assert got == data, f"{label}: the output of {name} differs"
        if rep is not None:
            diffs = report_differences(without_timings(rep), without_timings(grep))
            assert not diffs, f"{label}: the report of {name} differs: {diffs[:5]}"
            assert not _guard_fired(rep), f"{label}: the wall-clock guard fired in {name}"


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict[str, Path]:
    return make_inputs(tmp_path_factory.mktemp("machine-inputs"))


@pytest.fixture(scope="module")
def reference(inputs, tmp_path_factory) -> dict:
    return run_all(inputs, tmp_path_factory.mktemp("reference"), {})


def digests(results: dict) -> dict[str, str]:
    return {name: hashlib.sha256(data).hexdigest() for name, (data, _) in sorted(results.items())}


def test_golden_digests(reference):
    """The outputs' digests are the committed ones: another machine's CI run catches a drift
    that all the processes of one machine would share."""
    got = digests(reference)
    if os.environ.get("MICROBRDF_UPDATE_GOLDEN") == "1":
        GOLDEN.write_text(json.dumps(got, indent=2, sort_keys=True) + "\n")
    want = json.loads(GOLDEN.read_text())
    assert got == want, {k: (got.get(k), want.get(k)) for k in want if got.get(k) != want.get(k)}


@pytest.mark.parametrize("label", sorted(ENVIRONMENTS))
def test_other_machines_give_the_same_bytes(label, inputs, reference, tmp_path):
    assert_same(reference, run_all(inputs, tmp_path, ENVIRONMENTS[label]), label)


def test_a_loaded_machine_gives_the_same_bytes(inputs, reference, tmp_path):
    """Two busy loops on this 2-core machine while every case runs again."""
    code = "import time\nt = time.time() + 900\nwhile time.time() < t:\n    pass\n"
    hogs = [subprocess.Popen([sys.executable, "-c", code]) for _ in range(2)]
    try:
        time.sleep(0.2)
        loaded = run_all(inputs, tmp_path, {})
        assert all(h.poll() is None for h in hogs)  # they ran the whole time
    finally:
        for h in hogs:
            h.kill()
            h.wait(timeout=10)
    assert_same(reference, loaded, "under two CPU hogs")
