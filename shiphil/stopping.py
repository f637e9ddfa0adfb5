"""Stopping on SIGINT or SIGTERM, once.

The first signal stops a run (it raises KeyboardInterrupt where the process is); the
cleanup that follows (the neutral command, the recording's last rows and footer, the
children stopped and the recordings merged) is not cut short by a second one: a
terminal's Ctrl-C reaches every process of the group, and ``shiphil run`` then sends
its children SIGTERM. A signal at any other moment is harmless too:

* during the cleanup, later signals are taken by a handler that does nothing (SIG_IGN
  would not do there: CPython reports "Signal 15 ignored due to race condition" for a
  signal already pending when its handler becomes SIG_IGN);
* while the interpreter finishes, CPython puts every signal with a Python handler back
  to SIG_DFL (``_PySignal_Fini``, before the modules are torn down), and a SIGTERM then
  killed a process that had stopped cleanly (exit -15): once ``main`` has returned, and
  at exit, SIGINT and SIGTERM are ignored (:func:`quiet`), which CPython leaves alone;
* before a child's handler is installed (interpreter start-up, imports), a signal
  would kill it (SIGTERM) or raise KeyboardInterrupt out of an import (SIGINT):
  ``shiphil run`` starts its children with both signals blocked (:func:`spawn`; the
  mask is inherited across exec), and :func:`stop_once` unblocks them once its handler
  is in place, so a signal sent meanwhile is taken then and stops the process with
  one line.
"""

from __future__ import annotations

import atexit
import gc
import os
import signal
import subprocess
import sys
import threading
import time

SIGNALS = (signal.SIGINT, signal.SIGTERM)

_signalled = False  # a stop signal was taken: the handlers are not armed again
_atexit = False


def _drop(signum, frame) -> None:
    """A signal after the first: taken and dropped."""


def _stop(signum, frame):
    global _signalled
    _signalled = True
    for s in SIGNALS:
        signal.signal(s, _drop)
    raise KeyboardInterrupt


def stop_once() -> None:
    """The process's SIGINT and SIGTERM: the first raises KeyboardInterrupt, the rest are dropped.
    Signals blocked by the parent (:func:`spawn`) are unblocked here, once the handler is in
    place (one sent meanwhile is taken now). At exit both are ignored (:func:`quiet`)."""
    global _atexit
    if not _atexit:  # first: a signal taken while the handlers are set still finds it registered
        atexit.register(quiet)
        _atexit = True
    if not _signalled:  # never re-armed after a stop
        for s in SIGNALS:
            signal.signal(s, _stop)  # a signal from here on raises KeyboardInterrupt (the caller's try)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, SIGNALS)


def quiet() -> None:
    """Ignore SIGINT and SIGTERM from now on (the process is finishing). A stop signal
    still pending is taken first, by the handler it came for (``signal.signal`` runs the
    pending handlers before it changes one); a first one raises KeyboardInterrupt there,
    which is dropped: the process is stopping anyway."""
    if threading.current_thread() is not threading.main_thread():
        return
    for s in SIGNALS:
        for _ in range(3):  # at most two pending stop signals, then it is set
            try:
                signal.signal(s, signal.SIG_IGN)
                break
            except KeyboardInterrupt:
                continue
    _forget_handled_interrupt()


def _forget_handled_interrupt() -> None:
    """A KeyboardInterrupt that a string ``exec`` let out, and that our code then handled,
    must not end the process by SIGINT. CPython marks an exec'd string's evaluation that
    ends in KeyboardInterrupt as an unhandled Ctrl-C (``run_eval_code_obj``,
    Python/pythonrun.c), and at the very end of ``Py_RunMain`` a process so marked kills
    itself with SIGINT (bpo-1054041). dataclasses build their methods by ``exec``: a stop
    signal taken in one (a module imported during a run) gave "shiphil: interrupted", then
    exit -2 instead of 130. Every evaluation of an exec'd string clears the mark first, so
    an empty one clears it; unless the interrupt really went unhandled (the interpreter
    printed it: ``sys.last_type``), which keeps CPython's exit by the signal. Runs at exit,
    after the run's own exit code is settled."""
    if getattr(sys, "last_type", None) is not KeyboardInterrupt:
        exec("")


def hold() -> dict | None:
    """Drop SIGINT and SIGTERM until :func:`release`; the handlers they replaced (None off
    the main thread, where handlers cannot be set: a campaign's workers run the bridge there)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    return {s: signal.signal(s, _drop) for s in SIGNALS}


def release(held: dict | None) -> None:
    for s, h in (held or {}).items():
        signal.signal(s, h)


class Child(subprocess.Popen):
    """A child process that notes when it started and when its end was first seen
    (``poll``/``wait``, monotonic seconds): a child killed mid-run is reported with the time."""

    def __init__(self, *args, **kwargs) -> None:
        self.started_at = time.monotonic()
        self.ended_at: float | None = None
        self.killed_after_grace = False  # did not stop within the grace after SIGTERM
        super().__init__(*args, **kwargs)

    def _seen(self, rc):
        if rc is not None and self.ended_at is None:
            self.ended_at = time.monotonic()
        return rc

    def poll(self):
        return self._seen(super().poll())

    def wait(self, timeout=None):
        return self._seen(super().wait(timeout))

    def describe_end(self, name: str) -> str | None:
        """``"NAME was killed by SIGKILL (exit -9) at t = 8.1 s after its start"`` for a child
        ended by a signal; None for one that exited (or still runs)."""
        rc = self.returncode
        if rc is None or rc >= 0:
            return None
        try:
            sig = signal.Signals(-rc).name
        except ValueError:
            sig = f"signal {-rc}"
        t = (self.ended_at if self.ended_at is not None else time.monotonic()) - self.started_at
        why = " (it had not stopped within the grace after SIGTERM)" if self.killed_after_grace else ""
        return f"{name} was killed by {sig} (exit {rc}) at t = {t:.1f} s after its start{why}"


def spawn(cmd, **kwargs) -> Child:
    """``subprocess.Popen(cmd, **kwargs)`` (a :class:`Child`) with SIGINT and SIGTERM blocked
    in the child until its :func:`stop_once` (the mask is per thread: the caller's is
    restored at once, and another thread of the caller keeps taking them)."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, SIGNALS)
    try:
        return Child(cmd, **kwargs)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def run_main(prog: str, main, argv) -> int:
    """A process's ``main(argv)`` with :func:`stop_once` in place from its first line; a
    signal before its run started (links and recorders still opening) stops it with one
    line, exit 0, instead of a traceback. Once ``main`` has returned, SIGINT and SIGTERM
    are dropped, and ignored at exit (:func:`quiet`): the interpreter's own finish must not
    be killed."""
    rc = None
    try:
        try:
            stop_once()
            rc = main(argv)
        finally:
            _settle()
    except KeyboardInterrupt:
        if rc is None:
            print(f"{prog}: stopped by signal before the run started", file=sys.stderr)
            rc = 0
    return rc


def _settle() -> None:
    """``main`` has returned: later signals are dropped by a Python handler until
    :func:`quiet` ignores them at exit. Not SIG_IGN here: an ignored signal is inherited
    across exec, and a caller that runs ``main`` in its own process (a test, a script)
    would start every later child deaf to Ctrl-C (can.logger then never stopped)."""
    if threading.current_thread() is not threading.main_thread():
        return
    for s in SIGNALS:
        for _ in range(3):  # a pending first signal is taken (and dropped) first
            try:
                signal.signal(s, _drop)
                break
            except KeyboardInterrupt:
                continue


def single_threaded_blas() -> None:
    """Before numpy is imported in a process of ours: OpenBLAS's own thread pool off
    (``OPENBLAS_NUM_THREADS=1`` unless the user set it). The loops' matrices are 6x6 at
    most, never worth a second thread, and starting the pool cost each process about
    0.1 s of CPU (numpy's import: 0.27 s against 0.14 s here), a quarter of a
    lockstep child's start-up; children inherit it."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def imports_done(modules=()) -> None:
    """A process of ours has imported what it runs with (and now ``modules``, the ones
    its runs would import later: :func:`preload`): those objects (modules,
    pymavlink's dialect, the configuration schema, numpy) live as long as the process,
    so the cyclic collector stops walking them (``gc.freeze``). Its full collections in
    the loop then walk only the run's own objects, and the interpreter's finish no
    longer walks them either: about 0.2 s of CPU at each process's exit here
    (autopilot: 0.66 s start to exit against 0.45 s). Only for a process's own entry
    point (``python -m``, the console scripts): a test that calls ``main`` in its own
    process keeps its collector as it was."""
    preload(modules)
    gc.freeze()


def preload(modules) -> None:
    """Import ``modules`` now, while a stop signal still ends the process at once, before
    :func:`stop_once` makes it a KeyboardInterrupt. A module first imported in the middle
    of a run takes the interrupt inside its import, and some do not let it out:
    numpy.random's compiled modules (which numpy imports on the first ``np.random``)
    swallowed it, and the run went on to its end with exit 0, the signal lost. Each
    process's entry lists what its runs import (tests/integration/test_cli_early_signal.py
    checks that nothing is left for the run)."""
    import importlib

    for m in modules:
        importlib.import_module(m)


def entry_script(*names: str) -> bool:
    """Whether this process was started as one of the console scripts ``names``."""
    return os.path.basename(sys.argv[0] if sys.argv else "") in names


def stop_before_run(prog: str) -> None:
    """Until :func:`run_main`'s :func:`stop_once`: a stop signal ends the process from its
    handler, with one line and exit 0 (nothing is open yet). Raised as KeyboardInterrupt
    during the imports instead, it came out of one as a traceback, or was swallowed by
    numpy's (the run then went on to its end: a by-hand ``autopilot`` stopped at 0.3 s
    drove its whole mission); left blocked, a loaded machine's slow imports outlived the
    bridge's grace. For the process's own entry only (``python -m``, the console scripts)."""

    def before_run(signum, frame) -> None:
        os.write(2, f"{prog}: stopped by signal before the run started\n".encode())
        os._exit(0)

    if threading.current_thread() is threading.main_thread():
        for s in SIGNALS:
            signal.signal(s, before_run)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, SIGNALS)


def run_module(prog: str, module: str, argv=None) -> int:
    """``python -m MODULE`` (how ``shiphil run`` starts its children): :func:`run_main` around
    the module's imports too (numpy, pymavlink, the configuration: seconds on a loaded
    machine) and its ``_main``, so a stop signal then is taken at once, with one line, and
    not left waiting, blocked, until the imports are done (the bridge's grace is 5 s). The
    module's ``run_imports(argv)`` names what its run would import later (:func:`preload`)."""
    import importlib

    stop_before_run(prog)
    single_threaded_blas()
    mod = importlib.import_module(module)
    imports_done(mod.run_imports(sys.argv[1:] if argv is None else argv))
    return run_main(prog, mod._main, argv)
