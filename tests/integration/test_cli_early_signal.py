"""A stop signal while ``shiphil run`` is still importing (its first second:
numpy, pydantic, the command's modules) gives one line and exit 130, never a
KeyboardInterrupt traceback: real processes, the ``shiphil`` command as a
user runs it (``python -m shiphil.cli``, the console script's code path),
SIGINT (and SIGTERM) sent at several delays.

The delays count from the moment shiphil's own first lines run (its handler
shows in /proc/PID/status as SIGTERM caught): before that the interpreter is
still starting (site, .pth files), which no code of shiphil's can reach."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import scenario_path, terminal_popen

BEFORE = "shiphil: stopped by signal before the run started"
DURING = "shiphil: interrupted"
pytestmark = pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads /proc/PID/status")


def _caught(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return int(line.split()[1], 16)
    return 0


def _signal_at(delay_s: float, args: list[str], sig=signal.SIGINT, cwd=None) -> tuple[int, str, float]:
    """(exit code, stderr, seconds from start to shiphil's handler)."""
    p = subprocess.Popen([sys.executable, "-m", "shiphil.cli", *args], cwd=cwd,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    try:
        while not _caught(p.pid) & (1 << (signal.SIGTERM - 1)):
            assert p.poll() is None and time.monotonic() - t0 < 30, "shiphil never installed its handler"
            time.sleep(0.001)
        t_handler = time.monotonic() - t0
        time.sleep(delay_s)
        p.send_signal(sig)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return p.returncode, err, t_handler


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (/proc/PID/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _signal_after_cpu(cpu_s: float, args: list[str], cwd=None) -> tuple[int, str]:
    """SIGINT once the process has used ``cpu_s`` of CPU: a point in its work whatever the
    machine's load (a wall-clock delay lands in the imports on a machine loaded enough)."""
    p = subprocess.Popen([sys.executable, "-m", "shiphil.cli", *args], cwd=cwd,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    try:
        while _cpu_s(p.pid) < cpu_s:
            assert p.poll() is None and time.monotonic() - t0 < 120, "shiphil ended before the CPU mark"
            time.sleep(0.005)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return p.returncode, err


def _one_clean_line(rc: int, err: str, delay: float) -> str:
    lines = err.strip().splitlines()
    assert "Traceback" not in err and "Fatal Python error" not in err and "KeyboardInterrupt" not in err, (delay, err)
    assert rc == 130 and len(lines) == 1 and lines[0] in (BEFORE, DURING), (delay, rc, err)
    return lines[0]


# Imported first in a process (Python's sitecustomize, on PYTHONPATH): sends the process a stop
# signal at a named point of its start, whatever the machine's speed or load (a delay or a CPU
# mark landed in the imports on one machine and after them on a faster one). SIGNAL_AT is
# "import:MODULE:SIG" (as MODULE's import begins: a meta path finder, asked before the others)
# or "run:SECONDS:SIG" (that long after the process handed its stop signals to
# shiphil.stopping.stop_once: its run has begun).
_SIGNAL_AT = '''
import os, signal, sys, threading
_where, _arg, _sig = os.environ["SIGNAL_AT"].split(":")
_signum = getattr(signal, _sig)
if _where == "import":
    class _SignalAtImport:
        fired = False
        @classmethod
        def find_spec(cls, name, path=None, target=None):
            if name == _arg and not cls.fired:
                cls.fired = True
                os.kill(os.getpid(), _signum)
            return None
    sys.meta_path.insert(0, _SignalAtImport)
else:
    from shiphil import stopping
    _stop_once, _delay = stopping.stop_once, float(_arg)
    def _then_signal():
        _stop_once()
        if _delay == 0:
            os.kill(os.getpid(), _signum)
        else:
            threading.Timer(_delay, os.kill, (os.getpid(), _signum)).start()
    stopping.stop_once = _then_signal
'''


def _signal_at_point(site: Path, point: str, cmd: list[str], cwd) -> tuple[int, str]:
    """(exit code, stderr) of ``cmd`` sent a stop signal at ``point`` (see :data:`_SIGNAL_AT`)."""
    if not (site / "sitecustomize.py").exists():
        site.mkdir(exist_ok=True)
        (site / "sitecustomize.py").write_text(_SIGNAL_AT)
    env = dict(os.environ, SIGNAL_AT=point,
               PYTHONPATH=os.pathsep.join([str(site), *filter(None, [os.environ.get("PYTHONPATH")])]))
    p = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return p.returncode, err


#: modules ``shiphil run`` imports after its handler is in place: the interpreter's first
#: heavy one, the configuration's schema, the dialect, and numpy.random (its compiled
#: modules swallowed a KeyboardInterrupt: the run went on to its end with exit 0)
_RUN_IMPORTS = ("numpy", "pydantic", "pymavlink.dialects.v20.common", "shipbase.config", "numpy.random",
                "shiphil.offline")


def test_sigint_during_the_imports_of_an_offline_run(tmp_path):
    args = [sys.executable, "-m", "shiphil.cli", "run", str(scenario_path("paper_line")), "--mode", "offline",
            "--duration", "600", "--no-record", "--quiet"]
    # at named points: each import one line, "before the run"; once the run has begun, "interrupted"
    for module in _RUN_IMPORTS:
        rc, err = _signal_at_point(tmp_path / "site", f"import:{module}:SIGINT", args, tmp_path)
        assert _one_clean_line(rc, err, module) == BEFORE, (module, err)
    for delay in ("0", "0.2"):
        rc, err = _signal_at_point(tmp_path / "site", f"run:{delay}:SIGINT", args, tmp_path)
        assert _one_clean_line(rc, err, delay) == DURING, (delay, err)
    # and at moments a user might press Ctrl-C (after shiphil's handler): one clean line each,
    # whichever side of the run's start the machine's speed puts them
    for delay in (0.0, 0.03, 0.1, 0.25, 0.6):
        rc, err, _ = _signal_at(delay, args[3:], cwd=tmp_path)
        _one_clean_line(rc, err, delay)
    assert [f.name for f in tmp_path.iterdir()] == ["site"]  # nothing written


def test_sigint_and_sigterm_during_the_imports_of_a_lockstep_run(tmp_path):
    """The bridge modes import more (the bridge, the recorder's reader); SIGTERM is a stop too."""
    args = [sys.executable, "-m", "shiphil.cli", "run", str(scenario_path("paper_line")), "--mode", "lockstep",
            "--duration", "600", "--no-record", "--quiet"]
    for point in ("import:numpy:SIGINT", "import:shiphil.bridge:SIGTERM", "import:shiphil.impair_proxy:SIGINT"):
        rc, err = _signal_at_point(tmp_path / "site", point, args, tmp_path)
        assert _one_clean_line(rc, err, point) == BEFORE, (point, err)
    for delay, sig in ((0.05, signal.SIGTERM), (0.1, signal.SIGINT)):
        rc, err, _ = _signal_at(delay, args[3:], sig, cwd=tmp_path)
        _one_clean_line(rc, err, delay)


def test_imported_as_a_module_it_leaves_the_signals_alone():
    """Only the command takes the signals early: a program (or pytest) that imports shiphil.cli keeps its own."""
    code = ("import signal, shiphil.cli; "
            "print(signal.getsignal(signal.SIGINT) is signal.default_int_handler, "
            "signal.getsignal(signal.SIGTERM) == signal.SIG_DFL)")
    p = terminal_popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                       env=dict(os.environ))
    out, err = p.communicate(timeout=60)
    assert out.split() == ["True", "True"], out + err


# Imported first in every process of the runs below (Python's sitecustomize, on PYTHONPATH): notes
# the modules loaded when the process hands its stop signals to shiphil.stopping.stop_once, and
# writes those loaded after it, at exit (atexit's last handler).
_LATE_IMPORTS = '''
import atexit, json, os, sys
from shiphil import stopping
_stop_once, _seen = stopping.stop_once, {}
def _noted():
    _seen.setdefault("modules", set(sys.modules))
    _stop_once()
stopping.stop_once = _noted
def _report():
    if "modules" in _seen:
        with open(os.path.join(os.environ["LATE_IMPORTS_DIR"], f"{os.getpid()}.json"), "w") as f:
            json.dump({"argv": sys.argv[:2], "late": sorted(set(sys.modules) - _seen["modules"])}, f)
atexit.register(_report)
'''


def test_a_run_imports_nothing_after_its_stop_signals_are_taken(tmp_path):
    """Every process of a run imports what its run needs before a stop signal becomes a
    KeyboardInterrupt (shiphil.stopping.preload). Taken inside a module's import, it went wrong
    in three ways, each seen with signals sent 0-30 ms after the handover: numpy.random's
    compiled modules swallowed it (the run went on to its end, exit 0); a dataclass being built
    turned it into a RuntimeError traceback (exit 1); or the process killed itself by SIGINT at
    exit (-2) after "shiphil: interrupted". An offline run, a recorded lockstep run through the
    impairment proxy (shiphil, autopilot, plant emulator, proxy) and a lockstep run over CAN
    (the DBC profile: python-can and cantools only then), side by side."""
    site, out = tmp_path / "site", tmp_path / "late"
    site.mkdir()
    out.mkdir()
    (site / "sitecustomize.py").write_text(_LATE_IMPORTS)
    env = dict(os.environ, LATE_IMPORTS_DIR=str(out),
               PYTHONPATH=os.pathsep.join([str(site), *filter(None, [os.environ.get("PYTHONPATH")])]))
    runs = (("paper_line", "--mode", "offline", "--no-record"),
            ("paper_line", "--mode", "lockstep", "--impair", "loss=5%,seed=1", "--rrd", str(tmp_path / "run.rrd")),
            ("can_line", "--mode", "lockstep", "--no-record"))
    procs = [subprocess.Popen([sys.executable, "-m", "shiphil.cli", "run", str(scenario_path(name)),
                               "--duration", "1", "--quiet", *extra], cwd=tmp_path, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for name, *extra in runs]
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    import json

    reports = [json.loads(f.read_text()) for f in out.glob("*.json")]
    names = sorted(Path(r["argv"][0]).stem for r in reports)
    assert names == ["autopilot_app", "autopilot_app", "cli", "cli", "cli", "emulator_app", "emulator_app",
                     "impair_proxy"], names
    late = [(Path(r["argv"][0]).stem, r["late"]) for r in reports if r["late"]]
    assert late == [], late


@pytest.mark.parametrize(("script", "args", "modules"), [
    ("autopilot", ["--connect", "udpin:127.0.0.1:0"], ("numpy", "pymavlink.dialects.v20.common", "autopilot.process",
                                                         "shipbase.trajectory")),
    ("plant-emulator", ["--connect", "udpout:127.0.0.1:9"], ("numpy", "plant_emulator.emulator", "numpy.random")),
])
def test_a_by_hand_process_stopped_during_its_imports_says_so_and_ends(script, args, modules, tmp_path):
    """The two processes started by hand (their console scripts, as the README runs them
    against each other): SIGINT during their imports gave a KeyboardInterrupt traceback
    from inside one, or was swallowed by numpy's, and the autopilot then drove its whole
    mission (a 4 s run signalled at 0.3 s ended with exit 0 after 5.3 s). Now, from the
    script's first lines on, one line and exit 0 at once. Signalled as named imports begin
    (the last of each: imported before the run, shiphil.stopping.preload), so the signal lands
    in the imports on any machine (CPU marks landed after them on a faster one)."""
    exe = Path(sys.executable).with_name(script)
    if not exe.exists():
        pytest.skip(f"no {script} console script beside {sys.executable}")
    cmd = [str(exe), "--config", str(scenario_path("paper_line")), "--mode", "realtime", "--duration", "30", *args]
    for module in modules:
        t0 = time.monotonic()
        rc, err = _signal_at_point(tmp_path / "site", f"import:{module}:SIGINT", cmd, tmp_path)
        assert "Traceback" not in err and "KeyboardInterrupt" not in err, (module, err)
        assert rc == 0 and err.strip().splitlines() == [f"{script}: stopped by signal before the run started"], (
            module, rc, err)
        assert time.monotonic() - t0 < 20.0, module  # at once: not at the end of a 30 s run it went on with
