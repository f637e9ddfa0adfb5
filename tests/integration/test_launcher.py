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


def _script(code: str, tmp_path) -> list[str]:
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=90,
                         cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    return out.stdout.split()


def test_a_caller_stopped_while_it_waits_leaves_no_child_behind_and_no_reply_for_the_next(tmp_path):
    """Ctrl-C while a spawn waits for the server's answer: the child forked for it (nobody's)
    is killed when the answer comes, and the next spawn gets its own child, not that one."""
    out = _script(f"""
        import os, signal, subprocess, threading, time
        from shiphil import launcher
        def app(tag):
            return {_app()!r} + ["--port-file", tag]
        first = launcher.spawn(app("warm"), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        while not os.path.exists("warm"):
            time.sleep(0.005)
        first.kill(); first.wait(20)
        server = launcher._server.proc.pid
        os.kill(server, signal.SIGSTOP)  # a slow server: the request waits for its answer
        def later():
            time.sleep(0.3)
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.3)
            os.kill(server, signal.SIGCONT)
        threading.Thread(target=later).start()
        try:
            launcher.spawn(app("A"), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            print("not-interrupted")
        except KeyboardInterrupt:
            pass
        time.sleep(0.5)
        b = launcher.spawn(app("B"), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        while not os.path.exists("B"):
            time.sleep(0.005)
        cmd = open(f"/proc/{{b.pid}}/cmdline").read()
        print("B-is-B" if "--port-file B" in cmd else "B-is-" + cmd)
        time.sleep(0.5)
        alive = []  # A's child, if forked, killed when its answer came: no process of it left
        for d in os.listdir("/proc"):
            try:
                cmd = open(f"/proc/{{d}}/cmdline").read().replace(chr(0), " ") if d.isdigit() else ""
                if cmd.startswith(launcher.sys.executable + " -m shiphil.autopilot_app") and cmd.endswith("--port-file A"):
                    alive.append(d)
            except OSError:
                pass
        print("A-alive" if alive else "A-gone")
        b.kill(); print(b.wait(20))
    """, tmp_path)
    assert out == ["B-is-B", "A-gone", str(-signal.SIGKILL)], out


def test_poll_never_waits_for_a_server_busy_with_another_start(tmp_path):
    out = _script(f"""
        import os, signal, subprocess, threading, time
        from shiphil import launcher
        c = launcher.spawn({_app("--port-file", "p")!r}, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        while not os.path.exists("p"):
            time.sleep(0.005)
        server = launcher._server.proc.pid
        os.kill(server, signal.SIGSTOP)
        t = threading.Thread(target=lambda: launcher.spawn({_app()!r}, stdout=subprocess.DEVNULL,
                                                           stderr=subprocess.DEVNULL))
        t.start()
        time.sleep(0.2)
        t0 = time.monotonic()
        r = c.poll()
        took = time.monotonic() - t0
        os.kill(server, signal.SIGCONT)
        t.join(30)
        c.kill()
        print(r, took < 0.1, c.wait(20))
    """, tmp_path)
    assert out == ["None", "True", str(-signal.SIGKILL)], out


def test_the_child_has_the_callers_umask_streams_and_errors_as_popen_gives_them(tmp_path):
    """The umask (its files' modes), pass_fds naming a standard stream (left to stdout=, as
    Popen does), a working directory that does not exist (Popen's FileNotFoundError, here)."""
    old = os.umask(0o077)
    try:
        c = launcher.spawn(_app("--port-file", str(tmp_path / "p")), stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, pass_fds=[1])
        assert isinstance(c, launcher.ForkedChild)
        _wait_for(lambda: (tmp_path / "p").exists(), "the port file")
        assert (tmp_path / "p").stat().st_mode & 0o777 == 0o600
        assert os.readlink(f"/proc/{c.pid}/fd/1") == os.devnull
        c.kill()
        c.wait(20)
    finally:
        os.umask(old)
    with pytest.raises(FileNotFoundError):
        launcher.spawn(_app(), stdout=subprocess.DEVNULL, cwd=tmp_path / "no-such-dir")


def test_a_fork_of_the_owner_drops_its_server(tmp_path):
    out = _script(f"""
        import os, subprocess, time
        from shiphil import launcher
        c = launcher.spawn({_app("--port-file", "p")!r}, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        pid = os.fork()
        if pid == 0:
            os._exit(0 if launcher._server is None else 1)
        _, st = os.waitpid(pid, 0)
        c.kill()
        print(os.waitstatus_to_exitcode(st), c.wait(20))
    """, tmp_path)
    assert out == ["0", str(-signal.SIGKILL)], out
