"""The plant emulator: the paper's 3-DOF ship model, its environment
(disturbances, current) and actuators. Pure math; I/O lives at the edges."""
