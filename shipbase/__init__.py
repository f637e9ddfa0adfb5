"""shipbase: the vocabulary every part of shiphil shares, importing nothing of
ours: the state and command types with their units in the names, angles and
numeric guards, the configuration schema with every override and cross-field
rule, the reference trajectories, the sensor profiles, the clock, the row
schemas and one error hierarchy.

The layers above it: ``drivers`` (links to a vessel), ``autopilot`` and
``plant_emulator`` (the two sides, pure math and thin loops), ``shiphil``
(the application: CLI, bridge, offline runner, campaigns, recordings,
reports). Nothing here imports any of them.
"""
