"""shiphil as a user gets it: a wheel (not the editable install) in a fresh
virtual environment, run from an empty directory.

No network: the wheel is built from a copy of the sources with this
environment's setuptools (its PEP 517 hook, no build isolation, so nothing is
fetched), and pip installs it, alone, into the fresh environment; its
dependencies come from this environment's site-packages through a .pth line
(read as a path, so the editable install's finder there is never loaded).
About 15 s.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
# nothing of these goes into the wheel
_NOT_SOURCES = {".git", ".venv", ".ci", "build", "dist", "runs", "docs", "tests", "benchmarks", ".pytest_cache"}

# one xdist worker runs this module: its tests share the module-scoped wheel and venv
pytestmark = [pytest.mark.timeout(300), pytest.mark.xdist_group("packaging")]


def _run(cmd, cwd, env, timeout=120):
    r = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{cmd}: exit {r.returncode}\nstdout:\n{r.stdout}\nstderr:\n{r.stderr}"
    return r


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(wheel, venv python, venv site-packages, a clean environment, an empty directory)."""
    import setuptools

    if int(setuptools.__version__.split(".")[0]) < 77:
        pytest.fail(f"setuptools {setuptools.__version__} here, the build needs >= 77: pip install -e '.[test]'")
    tmp = tmp_path_factory.mktemp("packaging")
    src = tmp / "src"  # a copy, so the build leaves nothing in the repository and sees no stale build/
    shutil.copytree(ROOT, src, ignore=lambda d, names: [
        n for n in names
        if (Path(d) == ROOT and n in _NOT_SOURCES) or n == "__pycache__" or n.endswith(".egg-info")
    ])
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env["MPLBACKEND"] = "Agg"
    # the PEP 517 build hook pip's `pip wheel --no-build-isolation` calls, called as pip
    # would (in a process of its own, in the source tree), without pip's own start-up
    # (1.5 s of CPU of the 2.1 s); the same wheel, file for file
    _run([sys.executable, "-c", "import sys, setuptools.build_meta as b; b.build_wheel(sys.argv[1])",
          tmp / "dist"], cwd=src, env=env)
    (wheel,) = (tmp / "dist").glob("shiphil-*.whl")

    target = tmp / "venv"
    venv.create(target, with_pip=False)  # no pip of its own: this pip installs into it
    py = target / "bin" / "python"
    _run([sys.executable, "-m", "pip", "--python", py, "install", "--no-deps", "--no-index", "-q", wheel],
         cwd=tmp, env=env)
    site = Path(_run([py, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], tmp, env).stdout.strip())
    deps = {sysconfig.get_path("purelib"), sysconfig.get_path("platlib")}
    (site / "_shiphil_test_deps.pth").write_text("".join(f"{d}\n" for d in sorted(deps)))
    empty = tmp / "elsewhere"
    empty.mkdir()
    return wheel, py, site, env, empty


def test_the_wheel_holds_every_module_and_every_config(installed):
    wheel = installed[0]
    names = set(zipfile.ZipFile(wheel).namelist())
    packages = [p.parent for p in ROOT.glob("*/__init__.py") if p.parent.name not in ("tests", "configs")]
    assert {p.name for p in packages} >= {"shipbase", "autopilot", "plant_emulator", "drivers", "shiphil"}
    missing = [rel for pkg in packages for f in pkg.rglob("*.py")
               if "__pycache__" not in f.parts and (rel := f.relative_to(ROOT).as_posix()) not in names]
    assert not missing, f"not in the wheel (pyproject.toml [tool.setuptools] packages?): {missing}"
    configs = [f for f in (ROOT / "configs").rglob("*") if f.is_file() and "__pycache__" not in f.parts]
    assert any(f.suffix == ".dbc" for f in configs) and len(configs) >= 10
    missing = [f"shipbase/configs/{f.relative_to(ROOT / 'configs').as_posix()}" for f in configs]
    missing = [m for m in missing if m not in names]
    assert not missing, f"not in the wheel (pyproject.toml package-data?): {missing}"


def test_installed_shiphil_runs_a_scenario_by_name_from_an_empty_directory(installed):
    _, py, site, env, empty = installed
    bindir = py.parent
    # the code and the configs are the installed ones, not the repository's
    code = ("import json, shiphil, shipbase.resources as r; print(json.dumps([shiphil.__file__, str(r.config_root()), "
            "str(r.scenario_path('paper_line')), str(r.campaign_path('demo')), str(r.DEFAULT_DBC)]))")
    where = [Path(p).resolve() for p in json.loads(_run([py, "-c", code], empty, env).stdout)]
    for p in where:
        assert p.is_relative_to(site.resolve()) and p.exists(), p
        assert not p.is_relative_to(ROOT / "configs") and not p.is_relative_to(ROOT / "shiphil"), p
    assert where[2] == site.resolve() / "shipbase" / "configs" / "scenarios" / "paper_line.toml"

    assert "demo" in _run([bindir / "shiphil", "--help"], empty, env).stdout
    # the installed distribution's version, the one pyproject.toml declares
    declared = re.search(r'^version = "([^"]+)"', (ROOT / "pyproject.toml").read_text(), re.M).group(1)
    assert _run([bindir / "shiphil", "--version"], empty, env).stdout.strip() == f"shiphil {declared}"
    # a shipped scenario by name, its summary and its recording in the current directory (offline:
    # the two processes handed the shipped file, in lockstep, are the demo's, below)
    r = _run([bindir / "shiphil", "run", "paper_line", "--mode", "offline", "--duration", "5",
              "--controller", "nftsmc", "--summary", "s.json"], empty, env)
    assert r.stdout.startswith("recording: runs/paper_line-nftsmc-offline-")
    summary = json.loads((empty / "s.json").read_text())
    assert summary["scenario"] == "paper_line" and summary["duration_s"] == pytest.approx(5.0)
    assert summary["mode"] == "offline" and summary["metrics"]["final_error_m"] > 0.0
    assert list((empty / "runs").glob("paper_line-nftsmc-offline-*.rrd"))  # outputs in the current directory
    # a name that is no shipped scenario: one line, exit 2, the shipped ones listed
    r = subprocess.run([bindir / "shiphil", "run", "paper_lin", "--no-record"], cwd=empty, env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "paper_line" in r.stderr, r.stderr


def test_installed_demo_from_an_empty_directory(installed):
    _, py, _, env, empty = installed
    cwd = empty / "demo"
    cwd.mkdir()
    r = _run([py.parent / "shiphil", "demo", "--duration", "4"], cwd, env)  # the whole demo: make demo
    assert "paper_line" in r.stdout and "NFTSMC" in r.stdout and "SMC" in r.stdout
    # the autopilot and emulator processes, handed the shipped file, ran in lockstep: a command
    # every step of the 4 s at 50 Hz, none lost to a failsafe
    notes = {ln.split(":")[0]: ln for ln in r.stdout.splitlines() if "over MAVLink/UDP" in ln}
    assert set(notes) == {"nftsmc", "smc"}, r.stdout
    for ln in notes.values():
        tx = int(re.search(r"(\d+) commands out", ln).group(1))
        assert tx >= 200 and " 0 failsafe events" in ln, ln
    assert sorted(p.name for p in (cwd / "runs").iterdir()) == [  # each run's recording and telemetry logs
        f"demo-paper_line-{c}.{kind}" for c in ("nftsmc", "smc")
        for kind in ("autopilot.tlog", "mission.json", "rrd", "vessel.tlog")]


def test_the_installed_local_bus_is_a_python_can_interface(installed):
    """pyproject.toml's can.interface entry point: python-can (and so its
    can.logger and can.player) opens shiphil's local bus by name."""
    _, py, site, env, empty = installed
    code = ("import json, can, drivers.can_local as m; b = can.Bus(interface='shiphil-local', channel='pkg-test'); "
            "print(json.dumps([list(can.interfaces.BACKENDS['shiphil-local']), type(b).__name__, m.__file__])); "
            "b.shutdown()")
    backend, cls, module = json.loads(_run([py, "-c", code], empty, env).stdout)
    assert backend == ["drivers.can_local", "LocalCanBus"] and cls == "LocalCanBus"
    assert Path(module).resolve().is_relative_to(site.resolve())
