import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

# Rerun's CLI (rrd merge, verify) keeps its analytics config and data under the
# XDG directories: give the test session private ones, with analytics disabled,
# so tests and CI never write into the user's home or send anything.
# The xdist workers inherit the controller's.
_XDG_VAR = "SHIPHIL_TEST_XDG"
_XDG_NEW = not (os.environ.get(_XDG_VAR) and (Path(os.environ[_XDG_VAR]) / "config").is_dir())
if _XDG_NEW:
    os.environ[_XDG_VAR] = tempfile.mkdtemp(prefix="shiphil-xdg-")
    (Path(os.environ[_XDG_VAR]) / "config").mkdir()
_XDG = Path(os.environ[_XDG_VAR])
os.environ["XDG_CONFIG_HOME"] = str(_XDG / "config")
os.environ["XDG_DATA_HOME"] = str(_XDG / "data")
os.environ["XDG_CACHE_HOME"] = str(_XDG / "cache")
if _XDG_NEW:
    subprocess.run([sys.executable, "-m", "rerun_cli", "analytics", "disable"], capture_output=True, timeout=60)

# The suite runs more processes than the machine has cores (three workers on two,
# each starting lockstep pairs): a lockstep process that busy-waits for its peer
# only takes CPU from another test's process, so the children sleep in select
# instead (SHIPHIL_SPIN_S, autopilot/process.py; lockstep results do not depend on
# it). And with PYTHONDONTWRITEBYTECODE set, every child would compile the
# project's modules again (~0.1 s CPU a process): the session caches bytecode
# (__pycache__, ignored by git), as Python does by default.
os.environ.setdefault("SHIPHIL_SPIN_S", "0")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as shiphil's own processes (shiphil.stopping)
os.environ.pop("PYTHONDONTWRITEBYTECODE", None)
sys.dont_write_bytecode = False

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "configs" / "scenarios"


@pytest.fixture
def root() -> Path:
    return ROOT


def scenario_path(name: str) -> Path:
    return SCENARIOS / f"{name}.toml"


def scenario_copy(tmp_path: Path, name: str, extra_toml: str = "") -> Path:
    """A shipped scenario copied to ``tmp_path`` with ``extra_toml`` appended (a table it
    does not have, e.g. "[hil]\nconnect_timeout_s = 2.0\n"); its vessel file, relative to
    the shipped one, made absolute."""
    base = scenario_path(name)
    text = base.read_text().replace('"../vessels/', f'"{(SCENARIOS.parent / "vessels").as_posix()}/')
    out = tmp_path / f"{name}.toml"
    out.write_text(text + "\n" + extra_toml)
    return out


def fuzz_frames(n: int) -> int:
    """How many frames a fuzz test sends: ``n`` times SHIPHIL_FUZZ_SCALE (0.2 in
    the suite, to keep it fast; 1 or 10 for a long run), at least 1000."""
    return max(1000, int(n * float(os.environ.get("SHIPHIL_FUZZ_SCALE", "0.2"))))

