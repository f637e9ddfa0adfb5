"""``shiphil.cli.main`` in the test's own process, for the bad-input cases beyond the one
each file still runs as a real process (where a traceback would show on stderr): here an
escaping exception fails the test instead, and a Python start-up (~0.6 s CPU) is saved.
The process's stop-signal handlers (stopping.stop_once) are left as pytest has them."""

from __future__ import annotations


def run_cli(argv: list[str], capsys, monkeypatch) -> tuple[int, str, str]:
    """``(exit code, stdout, stderr)`` of ``shiphil.cli.main(argv)``; argparse's exit is
    its code."""
    from shiphil import cli, stopping

    monkeypatch.setattr(stopping, "stop_once", lambda: None)
    capsys.readouterr()
    try:
        rc = cli.main([str(a) for a in argv])
    except SystemExit as exc:  # argparse: usage and exit 2
        rc = 0 if exc.code is None else exc.code if isinstance(exc.code, int) else 1
    out, err = capsys.readouterr()
    return rc, out, err
