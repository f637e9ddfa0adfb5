"""shiphil: a hardware-in-the-loop autopilot bridge for underactuated ships.

This package holds what the autopilot and the plant emulator share (vessel
parameters, configuration loading, angle helpers, metrics) and the user's
entry point (``shiphil.cli``). It imports nothing heavy at import time.
"""

__version__ = "0.1.0"
