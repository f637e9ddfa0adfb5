"""The bridge's children forked from a pre-imported server, not started afresh.

Each child of ``shiphil run`` (``python -m shiphil.autopilot_app`` and ``python -m
shiphil.emulator_app``) spent most of a short run importing: numpy, pydantic and the
configuration schema, pymavlink's dialect, about 0.3-0.45 s of CPU each, and its
interpreter's finish after it; the run itself, 2 s of lockstep, is 0.03 s. A
campaign's lockstep case starts two of them, and so does every bridge run of the
test suite. Here one server process per bridge process imports both apps once, and
forks a child per request (the way multiprocessing's forkserver does): the child
runs the same entry (:func:`shiphil.stopping.run_module`) with its own argv,
environment, working directory and file descriptors, and is the same program as
the one started by ``python -m``, only without its imports.

What a ``Popen`` child had, a forked one has too:

* its stop signals blocked from its start until its handler is in place
  (:func:`shiphil.stopping.spawn`'s rule): the server blocks them around the fork;
* standard streams and ``pass_fds`` (the recorders' pipes) at the numbers the caller
  gave, every other descriptor closed; the caller's environment (``os.environ``
  replaced, ``tempfile``'s cached directory dropped) and working directory;
* its process group: the server is started by the bridge, in its group, so a
  terminal's Ctrl-C reaches the children as before (the server ignores it);
* its exit status as ``waitpid`` gives it (killed by a signal: negative), reported by
  the server, which reaps it; signals sent through a pidfd (no pid reuse race);
* its command line, as ``ps`` and ``/proc/PID/cmdline`` show it: the command it
  stands for (setproctitle).

Not forked, started as before (:func:`spawn` falls back to ``Popen``): a command
other than those two modules, an environment that differs from the server's in what
the interpreter or a module reads once at import (``PYTHON*``, ``SHIPHIL_SPIN_S``,
the BLAS thread counts, pymavlink's switches), pipes asked for, a caller thread
that is not the main one of a process without fork, or ``SHIPHIL_FORK_CHILDREN=0``.
"""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time

from shiphil import stopping

#: the modules a child may be (what ``python -m MODULE`` would run): their program names
APPS = {"shiphil.autopilot_app": "autopilot", "shiphil.emulator_app": "plant-emulator"}
#: read once, at import, by the interpreter or a module the server has imported: a request
#: whose environment differs from the server's in one of these is started afresh
IMPORT_TIME_ENV = ("PYTHON", "SHIPHIL_SPIN_S", "OPENBLAS_", "OMP_", "MKL_", "NUMPY_", "MAVLINK", "MAV_",
                   "LD_", "MALLOC")
ENABLE_ENV = "SHIPHIL_FORK_CHILDREN"
_MAX_MSG = 1 << 20
_MAX_FDS = 64  # descriptors a request carries: the streams and pass_fds
_setproctitle = None  # the server's, once set up
#: a child's exit code when its server was killed (SIGKILL, the OOM killer) before reporting it
LOST_STATUS = 255


def _import_time_env(env) -> dict:
    return {k: v for k, v in env.items() if k.startswith(IMPORT_TIME_ENV)}


# ---------------------------------------------------------------- the server ----


def _serve(fd: int) -> int:
    """The server's loop: one request, one fork; exits when the bridge's end closes.
    Returns in the server (its exit code); in a forked child it raises SystemExit with
    the child's exit code, so that the child ends as any Python program does."""
    import importlib

    # a terminal's Ctrl-C, and a SIGTERM to the group, are the children's: the server goes
    # when the bridge's end of its socket closes, and reports every child's end until then.
    # Dropped by a handler, not ignored: a signal generated while ignored is discarded even
    # when blocked, and a forked child, blocked until its handler is in place, would lose
    # one sent in its first instants
    for s in stopping.SIGNALS:
        signal.signal(s, lambda *_: None)
    sock = socket.socket(fileno=fd)
    global _setproctitle
    try:  # set up now, while argv and environ are the process's own
        import setproctitle

        setproctitle.getproctitle()
        _setproctitle = setproctitle.setproctitle
    except ImportError:
        _setproctitle = None
    stopping.single_threaded_blas()
    mods = {m: importlib.import_module(m) for m in APPS}
    for m in mods.values():
        stopping.preload(m.run_imports(()))
    import gc

    gc.freeze()
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)  # wakes the select below
    while True:
        try:
            ready, _, _ = select.select([sock, wake_r], [], [])
        except InterruptedError:
            continue
        if wake_r in ready:
            try:
                os.read(wake_r, 4096)
            except BlockingIOError:
                pass
        _reap(sock)
        if sock in ready:
            try:
                msg, fds, _, _ = socket.recv_fds(sock, _MAX_MSG, _MAX_FDS)
            except OSError:
                return 0
            if not msg:  # the bridge's process has gone
                return 0
            req = json.loads(msg)
            try:
                stopping.preload(mods[req["module"]].run_imports(req["argv"][1:]))  # a CAN run's, once
            except Exception as exc:  # noqa: BLE001 (the child would fail the same way: let it say so)
                print(f"shiphil launcher: preload: {exc}", file=sys.stderr)
            sys.stdout.flush()
            sys.stderr.flush()  # nothing of the server's buffered into a child's streams
            old = signal.pthread_sigmask(signal.SIG_BLOCK, stopping.SIGNALS)
            try:
                pid = os.fork()
            except OSError as exc:
                signal.pthread_sigmask(signal.SIG_SETMASK, old)
                for f in fds:
                    os.close(f)
                _send(sock, {"id": req["id"], "error": str(exc)})
                continue
            if pid == 0:
                sock.detach()  # its descriptor is closed with the others
                raise SystemExit(_child(req, fds))
            signal.pthread_sigmask(signal.SIG_SETMASK, old)
            for f in fds:
                os.close(f)
            try:  # the child's pidfd, opened before it can be reaped: signals to it never reach another
                pidfd = [os.pidfd_open(pid)]
            except (AttributeError, OSError):
                pidfd = []
            try:
                if not _send(sock, {"id": req["id"], "pid": pid}, pidfd):
                    return 0  # the owner has gone
            finally:
                for f in pidfd:
                    os.close(f)


def _send(sock, msg: dict, fds=()) -> bool:
    """One message to the owner; False when it has gone."""
    try:
        socket.send_fds(sock, [json.dumps(msg).encode()], list(fds)) if fds else sock.send(json.dumps(msg).encode())
        return True
    except OSError:
        return False


def _reap(sock) -> None:
    while True:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        _send(sock, {"exit": pid, "rc": os.waitstatus_to_exitcode(status)})


def _child(req: dict, fds: list[int]) -> int:
    """In the forked child: become the requested program and run it (its exit code)."""
    signal.set_wakeup_fd(-1)
    for s in (signal.SIGCHLD, signal.SIGTERM):
        signal.signal(s, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.default_int_handler)  # still blocked: run_module unblocks
    targets = req["fds"]
    hi = max([2, *targets]) + 1
    import fcntl

    moved = [fcntl.fcntl(f, fcntl.F_DUPFD_CLOEXEC, hi) for f in fds]
    for f in fds:
        os.close(f)
    wanted = set(targets)
    for tgt, f in zip(targets, moved):
        os.dup2(f, tgt)  # inheritable, as Popen leaves its pass_fds
    for f in moved:
        os.close(f)
    for name in os.listdir("/proc/self/fd") if os.path.isdir("/proc/self/fd") else ():
        f = int(name)
        if f not in wanted:
            try:
                os.close(f)
            except OSError:
                pass
    if _setproctitle is not None:  # before the environment changes: it finds argv's memory beside environ's
        _setproctitle(" ".join(req["cmdline"]))
    os.umask(req["umask"])
    try:
        nice = os.getpriority(os.PRIO_PROCESS, 0)
        if req["nice"] > nice:
            os.nice(req["nice"] - nice)
        if req.get("cpus"):
            os.sched_setaffinity(0, req["cpus"])
    except (AttributeError, OSError):
        pass
    if req.get("cwd"):
        os.chdir(req["cwd"])
    os.environ.clear()
    os.environ.update(req["env"])
    import tempfile

    tempfile.tempdir = None
    sys.argv = list(req["argv"])
    return stopping.run_module(APPS[req["module"]], req["module"])


def main(argv=None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 2 or args[0] != "--fd":
        print("usage: python -m shiphil.launcher --fd N (started by shiphil.launcher.spawn)", file=sys.stderr)
        return 2
    return _serve(int(args[1]))


# ---------------------------------------------------------------- the client ----


class _Server:
    """This process's server (started at its first fork request; one per process)."""

    def __init__(self, env: dict) -> None:
        here, there = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self.env = dict(env)
        self.proc = subprocess.Popen([sys.executable, "-m", "shiphil.launcher", "--fd", str(there.fileno())],
                                     pass_fds=[there.fileno()], env=self.env, stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL)
        there.close()
        self.sock = here
        self.lock = threading.Lock()
        self.exits: dict[int, int] = {}
        self.broken = False
        self._ids = 0
        self._abandoned: set[int] = set()  # requests whose caller stopped waiting (Ctrl-C)

    def usable_for(self, env: dict) -> bool:
        return (not self.broken and self.proc.poll() is None  # a fork of the owner has none (_after_fork_in_child)
                and _import_time_env(env) == _import_time_env(self.env))

    def _take(self, msg: bytes, fds=()):
        m = json.loads(msg)
        if "exit" in m:
            self.exits[m["exit"]] = m["rc"]
            return None
        if m.get("id") in self._abandoned:  # forked for a caller that stopped waiting: nobody's child
            self._abandoned.discard(m["id"])
            if "pid" in m:
                try:
                    os.kill(m["pid"], signal.SIGKILL)
                except ProcessLookupError:
                    pass
            for f in fds:
                os.close(f)
            return None
        return m

    def drain(self) -> None:
        """Every exit reported so far. Never waits: while another thread holds the socket
        (a start waiting for its reply) that thread takes the exits that come."""
        if not self.lock.acquire(blocking=False):
            return
        try:
            while True:
                try:
                    msg = self.sock.recv(_MAX_MSG, socket.MSG_DONTWAIT)
                except (BlockingIOError, InterruptedError):
                    return
                except OSError:
                    self.broken = True
                    return
                if not msg:
                    self.broken = True
                    return
                self._take(msg)
        finally:
            self.lock.release()

    def start(self, req: dict, fds: list[int]) -> tuple[int, int | None]:
        """(pid, its pidfd or None) of the child forked for ``req``."""
        with self.lock:
            self._ids += 1
            req = dict(req, id=self._ids)
            answered = False
            try:
                socket.send_fds(self.sock, [json.dumps(req).encode()], fds)
                while True:
                    ready = select.select([self.sock], [], [], START_TIMEOUT_S)[0]
                    if not ready:
                        self.broken = True  # a server that does not answer: no more requests to it
                        raise OSError(f"the launcher did not answer within {START_TIMEOUT_S:g} s")
                    msg, got, _, _ = socket.recv_fds(self.sock, _MAX_MSG, 1)
                    if not msg:
                        self.broken = True
                        raise OSError("the launcher stopped")
                    m = self._take(msg, got)
                    if m is None:
                        continue
                    if m.get("id") != req["id"]:  # not ours (cannot be: one request at a time)
                        for f in got:
                            os.close(f)
                        continue
                    answered = True
                    if "error" in m:
                        raise OSError(m["error"])
                    self.exits.pop(int(m["pid"]), None)  # an older process's of that pid, never polled
                    return int(m["pid"]), (got[0] if got else None)
            except BaseException:  # Ctrl-C while waiting: the child, if forked, is killed when its reply comes
                if not self.broken and not answered:
                    self._abandoned.add(req["id"])
                raise


_server: _Server | None = None
_server_lock = threading.Lock()
START_TIMEOUT_S = 120.0  # the server's first answer waits for its imports (seconds on a loaded machine)


def _after_fork_in_child() -> None:
    """A fork of the owner (multiprocessing, a worker pool) is not the owner: it drops the
    server (its socket closed, so that the server goes with its owner and the two never
    read each other's replies) and starts its own when it needs one."""
    global _server, _server_lock
    if _server is not None:
        try:
            _server.sock.close()
        except OSError:
            pass
    _server, _server_lock = None, threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


class ForkedChild:
    """A child forked by the server, as much of ``subprocess.Popen`` as the bridge uses
    (``pid``, ``returncode``, ``poll``, ``wait``, ``send_signal``, ``terminate``, ``kill``),
    with :class:`shiphil.stopping.Child`'s start and end times."""

    def __init__(self, server: _Server, pid: int, args, pidfd: int | None = None) -> None:
        self._server = server
        self.pid = pid
        self.args = args
        self.returncode: int | None = None
        self.stdin = self.stdout = self.stderr = None
        self.started_at = time.monotonic()
        self.ended_at: float | None = None
        self.killed_after_grace = False
        self._pidfd = pidfd

    def poll(self):
        if self.returncode is None:
            self._server.drain()
            rc = self._server.exits.pop(self.pid, None)
            if rc is None and self._server.broken and not self._alive():
                rc = LOST_STATUS  # the server was killed: the child has ended, its status with it
            if rc is not None:
                self.returncode = rc
                self.ended_at = time.monotonic()
                if self._pidfd is not None:
                    os.close(self._pidfd)
                    self._pidfd = None
        return self.returncode

    def _alive(self) -> bool:
        """Whether the process still runs (its pidfd turns readable when it ends)."""
        if self._pidfd is None:
            return False
        return not select.select([self._pidfd], [], [], 0)[0]

    def wait(self, timeout=None):
        end = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if end is not None and time.monotonic() >= end:
                raise subprocess.TimeoutExpired(self.args, timeout)
            time.sleep(0.002)
        return self.returncode

    def send_signal(self, sig) -> None:
        if self.poll() is not None:
            return
        if self._pidfd is not None:
            try:
                signal.pidfd_send_signal(self._pidfd, sig)
            except ProcessLookupError:
                pass
        else:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    def __del__(self):
        if getattr(self, "_pidfd", None) is not None:
            try:
                os.close(self._pidfd)
            except OSError:
                pass

    describe_end = stopping.Child.describe_end


def forkable(cmd, kwargs) -> str | None:
    """The app module ``cmd`` runs when it may be forked (else None)."""
    env = kwargs.get("env")
    if (os.environ.get(ENABLE_ENV, "1") == "0" or (env is not None and env.get(ENABLE_ENV, "1") == "0")
            or not hasattr(os, "fork") or not hasattr(socket, "send_fds")):
        return None
    if len(kwargs.get("pass_fds", ()) or ()) > _MAX_FDS - 3:
        return None  # more than one request carries
    if kwargs.get("cwd") is not None and not os.path.isdir(kwargs["cwd"]):
        return None  # Popen says so (FileNotFoundError), in the caller
    if len(cmd) < 3 or cmd[0] != sys.executable or cmd[1] != "-m" or cmd[2] not in APPS:
        return None
    allowed = {"stdout", "stderr", "env", "pass_fds", "cwd"}
    if set(kwargs) - allowed:
        return None
    for k in ("stdout", "stderr"):
        v = kwargs.get(k)
        if v is subprocess.PIPE or v is subprocess.STDOUT:
            return None
    return cmd[2]


def _umask() -> int:
    """This process's umask, read without changing it (another thread may be creating files)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    m = os.umask(0o022)
    os.umask(m)
    return m


def _fd_of(v, default: int) -> tuple[int, bool]:
    """(descriptor, opened here) for a Popen stream argument."""
    if v is None:
        return default, False
    if v is subprocess.DEVNULL:
        return os.open(os.devnull, os.O_RDWR), True
    if isinstance(v, int):
        return v, False
    return v.fileno(), False


def spawn(cmd, **kwargs):
    """``cmd`` started as :func:`shiphil.stopping.spawn` starts it, forked by this
    process's server when it is one of :data:`APPS` (a :class:`ForkedChild`), else
    by ``Popen`` (a :class:`shiphil.stopping.Child`)."""
    forked = _forked(cmd, kwargs)
    return forked if forked is not None else stopping.spawn(cmd, **kwargs)


def _forked(cmd, kwargs):
    """``cmd`` (``[sys.executable, "-m", APP, ...]``) forked by this process's server:
    a :class:`ForkedChild`; None when it cannot be."""
    global _server
    module = forkable(cmd, kwargs)
    if module is None:
        return None
    env = dict(os.environ if kwargs.get("env") is None else kwargs["env"])
    with _server_lock:
        if _server is None or _server.proc.poll() is not None:  # none yet, or it was killed
            try:
                _server = _Server(env)
            except OSError:
                return None
        if not _server.usable_for(env):  # another environment, or a server given up: Popen
            return None
        server = _server
    opened = []
    fds, targets = [], []
    try:
        for num, key in ((0, "stdin"), (1, "stdout"), (2, "stderr")):
            fd, mine = _fd_of(kwargs.get(key), num)
            if mine:
                opened.append(fd)
            fds.append(fd)
            targets.append(num)
        for fd in kwargs.get("pass_fds", ()) or ():
            if fd > 2 and fd not in targets:  # as Popen: the standard streams are stdin/stdout/stderr's
                fds.append(fd)
                targets.append(fd)
        try:
            cwd = os.fspath(kwargs["cwd"]) if kwargs.get("cwd") else os.getcwd()
        except OSError:
            return None  # the caller's directory is gone: Popen says so
        umask = _umask()
        req = {"module": module, "argv": [module.replace(".", "/") + ".py", *cmd[3:]], "env": env,
               "cwd": cwd, "fds": targets, "cmdline": [sys.executable, "-m", *cmd[2:]], "umask": umask,
               "nice": os.getpriority(os.PRIO_PROCESS, 0) if hasattr(os, "getpriority") else 0,
               "cpus": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None}
        import importlib.util

        spec = importlib.util.find_spec(module)
        if spec is not None and spec.origin:
            req["argv"][0] = spec.origin
        try:
            pid, pidfd = server.start(req, fds)
        except OSError:
            return None
        return ForkedChild(server, pid, cmd, pidfd)
    finally:
        for fd in opened:
            os.close(fd)


if __name__ == "__main__":
    sys.exit(main())
