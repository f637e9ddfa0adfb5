import gc
import importlib.util
import os
import subprocess
import sys
import tempfile
import tracemalloc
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
if _XDG_NEW:  # through the launcher that keeps the CLI's exit code (python -m rerun_cli exits 0 always)
    from shiphil.recording import rerun_cli as _rerun_cli

    _r = _rerun_cli(["analytics", "disable"], timeout_s=60.0)
    assert _r.returncode == 0 and "Analytics disabled" in _r.stdout + _r.stderr, _r.stdout + _r.stderr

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


def terminal_popen(cmd, **kwargs) -> subprocess.Popen:
    """``subprocess.Popen`` with SIGINT at its default in the child, as a terminal starts a
    command, even when this process inherited it ignored (a background job of a script
    without job control: bash sets SIGINT and SIGQUIT to SIG_IGN there, the exec keeps it,
    and python-can's tools, which install no handler of their own, then never stopped on
    the tests' Ctrl-C). A handled signal goes back to its default across exec, so the
    parent takes Python's default handler for the moment of the fork."""
    import signal

    held = signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    if held:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return subprocess.Popen(cmd, **kwargs)
    finally:
        if held:
            signal.signal(signal.SIGINT, signal.SIG_IGN)


def verify_rrd(path) -> None:
    """``rerun rrd verify PATH`` passes: the file is one whole recording, its footer and
    manifest there (the CLI through shiphil.recording.rerun_cli, which keeps the binary's
    exit code; it also says so: "0 files verified" for a file that is no recording)."""
    from shiphil.recording import rerun_cli

    r = rerun_cli(["rrd", "verify", str(path)])
    assert r.returncode == 0 and "1 file verified without error" in r.stdout + r.stderr, r.stdout + r.stderr


class ProjectMemory:
    """Bytes allocated between ``start()`` and ``stop()`` and still held, counting only what
    the project's packages and the protocol libraries they call allocated (the innermost
    Python frame's file). A whole-process count (tracemalloc.get_traced_memory) also counts
    the other threads of an xdist worker (Ray's, a test's proxy): a DroneCAN fuzz test measured
    205 kB against its 200 kB bound in CI, where alone it holds 7-45 kB. One frame a trace, as
    before: a whole call path (all_frames) made the fuzz tests 15-30x slower."""

    PACKAGES = ("autopilot", "drivers", "plant_emulator", "shipbase", "shiphil")
    LIBRARIES = ("can", "cantools", "dronecan", "pymavlink")

    def __init__(self) -> None:
        root = Path(__file__).resolve().parent.parent
        dirs = [root / p for p in self.PACKAGES]
        for lib in self.LIBRARIES:
            spec = importlib.util.find_spec(lib)
            if spec is not None and spec.submodule_search_locations:
                dirs += [Path(d) for d in spec.submodule_search_locations]
        self._filters = [tracemalloc.Filter(True, str(d / "*")) for d in dirs]
        self._snap0 = None

    def start(self) -> None:
        gc.collect()
        tracemalloc.start()
        self._snap0 = tracemalloc.take_snapshot().filter_traces(self._filters)

    def stop(self) -> int:
        gc.collect()
        snap1 = tracemalloc.take_snapshot().filter_traces(self._filters)
        tracemalloc.stop()
        growth = sum(d.size_diff for d in snap1.compare_to(self._snap0, "filename"))
        self._snap0 = None
        return growth


def fuzz_frames(n: int) -> int:
    """How many frames a fuzz test sends: ``n`` times SHIPHIL_FUZZ_SCALE (0.2 in
    the suite, to keep it fast; 1 or 10 for a long run), at least 1000."""
    return max(1000, int(n * float(os.environ.get("SHIPHIL_FUZZ_SCALE", "0.2"))))



# --------------------------------------------------------------- scheduling ----
# `make test` runs the files on four xdist workers, a file on one worker
# (--dist loadfile, module fixtures shared). xdist hands the files out in collection
# order (with --no-loadscope-reorder; by default it orders them by their number of
# tests, which put the many quick unit files first and the few long live files last,
# on one worker, at the end). The files are ordered here longest first (the classic
# longest-processing-time rule, within 4/3 of the best makespan): the wall seconds
# of each file in a `make test` run (`--junitxml`, its tests summed); a file not listed
# counts 1 s. A hint only: a stale number costs time, never a result.
FILE_SECONDS: dict[str, float] = {  # measured 2026-12-20, `make test` on this 2-core machine
    "test_campaign.py": 62,
    "test_navfilter.py": 42,
    "test_faults.py": 42,
    "test_can_nodes_live.py": 31,
    "test_bridge.py": 23,
    "test_can_bridge.py": 19,
    "test_rover_link.py": 19,
    "test_recording.py": 17,
    "test_tracking.py": 15,
    "test_failsafe.py": 15,
    "test_dronecan_bridge.py": 12,
    "test_honest_metrics_live.py": 11,
    "test_mission_restart.py": 10,
    "test_paper.py": 10,
    "test_impair_live.py": 9,
    "test_packaging.py": 9,
    "test_offline.py": 8,
    "test_signing_mismatch.py": 7,
    "test_cli_early_signal.py": 9,
    "test_vessel_check_signing.py": 6,
    "test_inspect.py": 6,
    "test_tracking_hil.py": 5,
    "test_dronecan_codec.py": 5,
    "test_lockstep_impair.py": 5,
    "test_signing.py": 4,
    "test_ground_stations.py": 4,
    "test_mavlink_codec.py": 4,
    "test_vessel_check_live.py": 4,
    "test_fuzz_bridge.py": 3,
    "test_trust_live.py": 3,
    "test_controller.py": 3,
    "test_impair_stage.py": 2,
    "test_foreign_drop.py": 2,
    "test_can_tools.py": 2,
    "test_can_secoc_bus.py": 2,
}


def pytest_collection_modifyitems(session, config, items) -> None:
    rank = {}
    for it in items:
        rank.setdefault(it.path.name, -FILE_SECONDS.get(it.path.name, 1.0))
    items.sort(key=lambda it: rank[it.path.name])  # stable: a file's tests keep their order
