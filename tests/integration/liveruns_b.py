"""Helpers shared by the live-run tests of group B (CAN, faults, failsafe).

A bad-input check costs a whole interpreter (~1 s of CPU) when run as a process; the
rule "one line naming file, field and value, exit 2, no traceback" is the same code
path for every bad value once the process is up. So each entry point (``shiphil
run``, the autopilot, the emulator) keeps at least one real process run (exit code,
stderr, no traceback: test_can_bridge.py), and the other bad inputs go through the
same ``main`` in this process: :func:`main_in_process`.
"""

from __future__ import annotations

import contextlib
import io
import signal
import subprocess

_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def main_in_process(module: str, argv: list[str]) -> subprocess.CompletedProcess:
    """``python -m module *argv`` run as ``module.main(argv)`` here: its exit code and
    what it wrote to stderr (and stdout), as a CompletedProcess. The mains install
    stop-signal handlers (shiphil/stopping.py); this process's are put back after."""
    import importlib

    main = importlib.import_module(module).main
    argv = [str(a) for a in argv]
    saved = {s: signal.getsignal(s) for s in _SIGNALS}
    out, err = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                rc = main(list(argv))
            except SystemExit as exc:  # argparse, or a main that exits
                rc = exc.code if isinstance(exc.code, int) else 1
    finally:
        for s, h in saved.items():
            signal.signal(s, h)
    return subprocess.CompletedProcess([module, *argv], rc, out.getvalue(), err.getvalue())


def one_line_exit_2(r: subprocess.CompletedProcess, *needles: str) -> None:
    """Exit 2, one line on stderr naming every needle, no traceback."""
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])


def secoc_scenario(tmp_path, key_mode=0o600) -> str:
    """can_line with [can.secoc] on (a fresh 32-byte key, file mode ``key_mode``)."""
    import os

    from tests.conftest import scenario_copy

    key = tmp_path / "secoc.key"
    key.write_text(os.urandom(32).hex() + "\n")
    key.chmod(key_mode)
    p = scenario_copy(tmp_path, "can_line", '[can.secoc]\nkey_file = "secoc.key"\nmac_bits = 48\nfreshness_bits = 16\n')
    out = p.with_name("can_line_secoc.toml")
    p.rename(out)
    return str(out)
