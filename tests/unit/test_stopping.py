"""shiphil.stopping and the bridge's report of how a child ended, without a run: signals
raised in this process (signal.raise_signal), the reports from stand-in children."""

from __future__ import annotations

import signal
import subprocess
import sys

import pytest

from shiphil import bridge, stopping


@pytest.fixture
def restore_signals():
    saved = {s: signal.getsignal(s) for s in stopping.SIGNALS}
    flag = stopping._signalled
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, [])
    yield
    for s, h in saved.items():
        signal.signal(s, h)
    signal.pthread_sigmask(signal.SIG_SETMASK, mask)
    stopping._signalled = flag


def test_the_first_signal_stops_the_rest_are_dropped_and_never_rearmed(restore_signals):
    stopping._signalled = False
    stopping.stop_once()
    with pytest.raises(KeyboardInterrupt):
        signal.raise_signal(signal.SIGTERM)
    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGINT):  # during the cleanup: nothing
        signal.raise_signal(s)
    stopping.stop_once()  # a later call does not arm the stop again
    signal.raise_signal(signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is stopping._drop


def test_quiet_ignores_both_from_then_on_after_a_stop_or_without_one(restore_signals):
    for stop_first in (False, True):
        stopping._signalled = False
        stopping.stop_once()
        if stop_first:
            with pytest.raises(KeyboardInterrupt):
                signal.raise_signal(signal.SIGINT)
        stopping.quiet()
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_IGN  # which CPython's finish leaves alone
        signal.raise_signal(signal.SIGTERM)  # ignored: this process lives on
        signal.raise_signal(signal.SIGINT)


def test_stop_once_unblocks_what_the_parent_blocked(restore_signals):
    signal.pthread_sigmask(signal.SIG_BLOCK, stopping.SIGNALS)
    stopping._signalled = True  # (not armed: only the mask is looked at)
    stopping.stop_once()
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, [])
    assert signal.SIGINT not in blocked and signal.SIGTERM not in blocked


def test_spawn_blocks_both_signals_in_the_child_only(restore_signals):
    code = "import signal; b = signal.pthread_sigmask(signal.SIG_BLOCK, []); print(int(signal.SIGINT in b), int(signal.SIGTERM in b))"
    p = stopping.spawn([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    out, _ = p.communicate(timeout=60)
    assert out.split() == ["1", "1"]
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, [])
    assert signal.SIGINT not in blocked and signal.SIGTERM not in blocked  # the caller's mask is back
    assert p.ended_at is not None and p.ended_at >= p.started_at


def _child(cmd) -> stopping.Child:
    p = stopping.Child([sys.executable, "-c", cmd])
    p.wait(timeout=60)
    return p


def test_a_child_killed_by_a_signal_is_reported_as_such():
    p = _child("import os, signal; os.kill(os.getpid(), signal.SIGKILL)")
    assert p.returncode == -9
    line = bridge._child_end("autopilot", p, "autopilot: vessel armed\nplant-emulator: commands resumed\n")
    assert line.startswith("autopilot was killed by SIGKILL (exit -9) at t = ") and line.endswith(" s after its start")
    assert "commands resumed" not in line  # not its unrelated last line
    p.killed_after_grace = True
    assert bridge._child_end("autopilot", p, "").endswith("(it had not stopped within the grace after SIGTERM)")


def test_a_clean_stop_says_nothing_and_an_unclean_one_its_last_line():
    ok = _child("pass")
    assert bridge._child_end("plant-emulator", ok, "plant-emulator: stopped by signal\n") is None
    bad = _child("raise SystemExit(3)")
    assert bridge._child_end("plant-emulator", bad, "x\nplant-emulator: lockstep: no answer\n") == (
        "plant-emulator did not stop cleanly (exit 3): plant-emulator: lockstep: no answer"
    )
    assert bridge._child_end("plant-emulator", ok, "Traceback (most recent call last):\n  boom\n").startswith(
        "plant-emulator did not stop cleanly (exit 0): "
    )


def test_run_main_in_process_leaves_no_signal_ignored_for_later_children(restore_signals):
    """An ignored signal is inherited across exec: main() run in a test's (or a script's)
    own process must not leave SIGINT ignored, or every child started afterwards (can.logger
    in the suite) never stops on Ctrl-C. Dropped by a Python handler instead (reset in a child)."""
    assert stopping.run_main("t", lambda argv: 5, []) == 5
    for s in stopping.SIGNALS:
        assert signal.getsignal(s) is stopping._drop
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", "import signal; print(signal.getsignal(signal.SIGINT))"],
                       capture_output=True, text=True, timeout=30)
    assert "default_int_handler" in r.stdout, r.stdout
