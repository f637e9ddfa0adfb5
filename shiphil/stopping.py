"""Stopping on SIGINT or SIGTERM, once.

The first signal stops a run (it raises KeyboardInterrupt where the process is); the
cleanup that follows (the neutral command, the recording's last rows and footer, the
children stopped and the recordings merged) is not cut short by a second one: a
terminal's Ctrl-C reaches every process of the group, and ``shiphil run`` then sends
its children SIGTERM. Later signals are taken by a handler that does nothing; SIG_IGN
would not do, since CPython raises "Signal 15 ignored due to race condition" for a
signal already pending when its handler becomes SIG_IGN.
"""

from __future__ import annotations

import signal
import sys
import threading

SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _drop(signum, frame) -> None:
    """A signal after the first: taken and dropped."""


def _stop(signum, frame):
    for s in SIGNALS:
        signal.signal(s, _drop)
    raise KeyboardInterrupt


def stop_once() -> None:
    """The process's SIGINT and SIGTERM: the first raises KeyboardInterrupt, the rest are dropped."""
    for s in SIGNALS:
        signal.signal(s, _stop)


def hold() -> dict | None:
    """Drop SIGINT and SIGTERM until :func:`release`; the handlers they replaced (None off
    the main thread, where handlers cannot be set: a campaign's workers run the bridge there)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    return {s: signal.signal(s, _drop) for s in SIGNALS}


def release(held: dict | None) -> None:
    for s, h in (held or {}).items():
        signal.signal(s, h)


def run_main(prog: str, main, argv) -> int:
    """A process's ``main(argv)``; a signal before its run started (links and recorders
    still opening) stops it with one line, exit 0, instead of a traceback."""
    try:
        return main(argv)
    except KeyboardInterrupt:
        print(f"{prog}: stopped by signal before the run started", file=sys.stderr)
        return 0
