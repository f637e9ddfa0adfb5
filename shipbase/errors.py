"""One error hierarchy for every layer, each class with the exit code the
command-line tools give it.

- :class:`UsageError` (exit 2): the user's mistake, a bad file, field, value,
  option, connection string, bus or recording; one line that names it, no
  traceback, nothing started.
- :class:`RunError` (exit 1): a run that started and failed (a child process
  died, a link went dead, the vessel never answered).

Subclasses live beside the code that raises them (ConfigError here,
LinkError in drivers/link.py, BridgeError in shiphil/bridge.py, ...); the
CLI catches :class:`ShiphilError` once and exits with ``exit_code``.
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
#: how the autopilot's alarm lines start on its stderr (autopilot/process.py); a bridge run
#: reads them back from there into its summary and its console lines (shiphil/bridge.py)
ALARM_PREFIX = "autopilot: ALARM: "


class ShiphilError(Exception):
    """Every error shiphil reports to a user as one line."""

    exit_code = EXIT_FAILED


class UsageError(ShiphilError, ValueError):
    """A user mistake (file, field, value, option): exit 2."""

    exit_code = EXIT_USAGE


class RunError(ShiphilError, RuntimeError):
    """A run that started and failed: exit 1."""

    exit_code = EXIT_FAILED


class DivergedError(RunError, FloatingPointError):
    """A run whose plant or filter state became non-finite, or left what the
    vessel's messages can carry (values the schema lets through but the model
    cannot hold: an absurd initial state, load or current): exit 1."""


class ConfigError(UsageError):
    """A mistake in a configuration file or option: one line, no traceback."""
