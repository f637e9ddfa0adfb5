"""The bridge's children forked from a pre-imported server (shiphil/launcher.py): each is
the program it stands for (its argv, working directory, standard streams, passed
descriptors and nothing else, command line, exit status, stop signals), the server
outlives a group's Ctrl-C and goes with its owner, and a lockstep run of forked children
is the run of exec'd ones to the bit. Real processes; the autopilot app as the child."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import scenario_path
from shiphil import launcher, stopping

pytestmark = pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="reads /proc")
#: the autopilot's one line for a stop signal, before its run (waiting for the vessel) or in it
STOPPED = ("autopilot: stopped by signal before the run started", "autopilot: stopped by signal; neutral command sent")


@pytest.fixture(autouse=True)
def _forking(monkeypatch):
    """These tests are about the forked path: on, whatever the environment says."""
    monkeypatch.delenv(launcher.ENABLE_ENV, raising=False)


def _app(*extra: str) -> list[str]:
    """The autopilot waiting for a vessel that never comes (its connect timeout: 10 s)."""
    return [sys.executable, "-m", "shiphil.autopilot_app", "--config", str(scenario_path("paper_line")),
            "--connect", "udpin:127.0.0.1:0", "--mode", "realtime", "--duration", "30", *extra]


def _wait_for(pred, what: str, timeout_s: float = 30.0) -> None:
    end = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < end, what
        time.sleep(0.005)


def _fd_targets(pid: int) -> dict[int, str]:
    d = Path(f"/proc/{pid}/fd")
    out = {}
    for f in d.iterdir():
        try:
            out[int(f.name)] = os.readlink(f)
        except OSError:
            pass
    return out


def test_a_forked_app_is_the_program_it_stands_for(tmp_path):
    err_path = tmp_path / "err.txt"
    secret = open(tmp_path / "not-for-the-child.txt", "w")  # open here, not passed: the child must not have it
    r, w = os.pipe()
    try:
        with open(err_path, "wb") as err:
            c = launcher.spawn(_app("--port-file", "port.txt"), stdout=subprocess.DEVNULL, stderr=err,
                               cwd=tmp_path, pass_fds=[w])
        assert isinstance(c, launcher.ForkedChild)
        _wait_for(lambda: (tmp_path / "port.txt").exists(), "the port file in the child's working directory")
        cmdline = Path(f"/proc/{c.pid}/cmdline").read_bytes().rstrip(b"\0").decode()
        assert cmdline.startswith(f"{sys.executable} -m shiphil.autopilot_app --config "), cmdline
        fds = _fd_targets(c.pid)
        assert fds[w] == os.readlink(f"/proc/self/fd/{w}")  # passed at its own number
        assert fds[2] == str(err_path) and fds[1] == os.devnull
        assert str(tmp_path / "not-for-the-child.txt") not in fds.values(), fds
        assert c.poll() is None
        c.send_signal(signal.SIGINT)
        assert c.wait(20) == 0
        assert err_path.read_text().strip().splitlines()[0] in STOPPED, err_path.read_text()  # still waiting: before its run
        assert c.describe_end("autopilot") is None
    finally:
        secret.close()
        os.close(r)
        os.close(w)


def test_exit_codes_a_kill_and_a_signal_in_the_first_instants(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("duration_s = -1\n")
    c = launcher.spawn([sys.executable, "-m", "shiphil.autopilot_app", "--config", str(bad), "--connect",
                        "udpin:127.0.0.1:0"], stdout=subprocess.DEVNULL, stderr=open(tmp_path / "e1", "wb"))
    assert c.wait(20) == 2
    line, = (tmp_path / "e1").read_text().strip().splitlines()
    assert line.startswith("autopilot: error: ") and "bad.toml" in line, line

    c = launcher.spawn(_app("--port-file", str(tmp_path / "p2")), stdout=subprocess.DEVNULL,
                       stderr=open(tmp_path / "e2", "wb"))
    _wait_for(lambda: (tmp_path / "p2").exists(), "the child's port file")
    c.kill()
    assert c.wait(20) == -signal.SIGKILL
    assert c.describe_end("autopilot").startswith("autopilot was killed by SIGKILL (exit -9) at t = ")

    # sent the moment it exists: blocked until its handler is in place, then taken, one line
    for sig in (signal.SIGINT, signal.SIGTERM):
        c = launcher.spawn(_app(), stdout=subprocess.DEVNULL, stderr=open(tmp_path / "e3", "wb"))
        c.send_signal(sig)
        assert c.wait(20) == 0
        err = (tmp_path / "e3").read_text()
        assert err.strip().splitlines()[0] in STOPPED, err
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err


def test_the_server_takes_no_stop_signal_and_goes_with_its_owner(tmp_path):
    """Ctrl-C and SIGTERM reach the server with its group: it drops them and still reports its
    children's ends; once its owner has gone it goes too (nobody left behind)."""
    code = textwrap.dedent(f"""
        import os, signal, subprocess, sys, time
        from shiphil import launcher
        app = {_app("--port-file", str(tmp_path / "port"))!r}
        c = launcher.spawn(app, stdout=subprocess.DEVNULL, stderr=open({str(tmp_path / "err")!r}, "wb"))
        while not os.path.exists({str(tmp_path / "port")!r}):
            time.sleep(0.005)
        server = launcher._server.proc.pid
        for s in (signal.SIGINT, signal.SIGTERM, signal.SIGINT):
            os.kill(server, s)
        time.sleep(0.2)
        alive = launcher._server.proc.poll() is None
        c.send_signal(signal.SIGINT)
        print(server, alive, c.wait(20), flush=True)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))
    assert out.returncode == 0, out.stderr
    server, alive, rc = out.stdout.split()
    assert alive == "True" and rc == "0", out
    _wait_for(lambda: not Path(f"/proc/{server}").exists(), "the server gone with its owner", 10.0)


def test_a_killed_server_loses_only_the_status(tmp_path):
    code = textwrap.dedent(f"""
        import os, signal, subprocess, time
        from shiphil import launcher
        c = launcher.spawn({_app("--port-file", str(tmp_path / "port"))!r}, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
        while not os.path.exists({str(tmp_path / "port")!r}):
            time.sleep(0.005)
        os.kill(launcher._server.proc.pid, signal.SIGKILL)
        launcher._server.proc.wait()
        time.sleep(0.2)
        running = c.poll()
        c.send_signal(signal.SIGINT)
        print(running, c.wait(20), flush=True)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["None", str(launcher.LOST_STATUS)], out


def test_what_is_not_forked_is_started_as_before(monkeypatch, tmp_path):
    """Another program, pipes, an environment differing in what is read at import
    (SHIPHIL_SPIN_S), or SHIPHIL_FORK_CHILDREN=0: Popen, with the same rules."""
    other = [sys.executable, "-c", "pass"]
    assert isinstance(launcher.spawn(other), stopping.Child)
    c = launcher.spawn([sys.executable, "-m", "shiphil.autopilot_app", "--help"], stdout=subprocess.PIPE)
    assert isinstance(c, stopping.Child) and c.communicate(timeout=30)[0].startswith(b"usage: autopilot")
    env = dict(os.environ, SHIPHIL_SPIN_S="0.002")
    c = launcher.spawn([sys.executable, "-m", "shiphil.autopilot_app", "--help"], stdout=subprocess.DEVNULL, env=env)
    assert isinstance(c, stopping.Child) and c.wait(30) == 0
    monkeypatch.setenv(launcher.ENABLE_ENV, "0")
    c = launcher.spawn([sys.executable, "-m", "shiphil.autopilot_app", "--help"], stdout=subprocess.DEVNULL)
    assert isinstance(c, stopping.Child) and c.wait(30) == 0


def test_forked_children_run_the_exec_run_to_the_bit(monkeypatch):
    """A lockstep run of forked children against one of children started by ``python -m``:
    every column of both histories equal (the vessel's truth, the estimates, the commands)."""
    from shipbase.config import load_scenario
    from shiphil.bridge import run_bridge

    p = scenario_path("paper_line")
    sc = load_scenario(p, duration_s=4.0)
    forked = run_bridge(str(p), sc, "lockstep", "nftsmc", duration_s=4.0)
    monkeypatch.setenv(launcher.ENABLE_ENV, "0")
    execd = run_bridge(str(p), sc, "lockstep", "nftsmc", duration_s=4.0)
    # the columns the impaired lockstep run repeats to the bit too: all but the wall's
    # (compute time; heartbeats and the frames counted with them come at 1 Hz of wall time)
    from shipbase.rows import AUTOPILOT_ROW, EMULATOR_ROW
    from tests.integration.test_lockstep_impair import AP_VARYING

    for who, cols in (("autopilot", [c for c in AUTOPILOT_ROW.names if c not in AP_VARYING]),
                      ("emulator", EMULATOR_ROW.names)):
        a, b = forked[who], execd[who]
        assert a.n_rows == b.n_rows == 200
        for name in cols:
            np.testing.assert_array_equal(a[name], b[name], err_msg=f"{who}.{name}")
