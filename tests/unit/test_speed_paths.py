"""The hot paths written out for speed give the same bits as the plain code
they stand for (the lockstep = offline and repeat tests rest on it)."""

from __future__ import annotations

import random

from plant_emulator.model import Loads, ShipParams, derivatives, rk4_step, rk4_step_loads


def _loads(rng: random.Random) -> Loads:
    return Loads(rng.uniform(-3e5, 3e5), rng.uniform(-5e6, 5e6), rng.choice([0.0, rng.uniform(-1e5, 1e5)]),
                 rng.uniform(-1e4, 1e4), rng.uniform(-1e3, 1e3), rng.uniform(-1e4, 1e4),
                 rng.choice([0.0, rng.uniform(-1.0, 1.0)]), rng.choice([0.0, rng.uniform(-1.0, 1.0)]))


def test_rk4_step_loads_is_rk4_step_bit_for_bit():
    """5000 random states, loads (rudder gain, current, disturbances on and off)
    and steps: every component equal, not close."""
    rng = random.Random(20261220)
    p = ShipParams(3.98e5, 3.83e5, 3.76e8, 2.0e4, 2.0e5, 5.0e7)
    for _ in range(5000):
        s = (rng.uniform(-1e3, 1e3), rng.uniform(-1e3, 1e3), rng.uniform(-3.2, 3.2), rng.uniform(-2.0, 14.0),
             rng.uniform(-2.0, 2.0), rng.uniform(-0.2, 0.2))
        h = rng.choice([0.01, 0.02, 0.005, rng.uniform(1e-3, 0.1)])
        l0, lm, l1 = _loads(rng), _loads(rng), _loads(rng)
        at = {0.0: l0, 0.5 * h: lm, h: l1}
        want = rk4_step(p, s, h, at.__getitem__)
        got = rk4_step_loads(p, s, h, tuple(l0), tuple(lm), tuple(l1))
        assert tuple(got) == tuple(want), (s, h, l0, lm, l1)
        assert type(got) is type(want)


def test_rk4_step_loads_moves_the_state():
    """Not a copy of its input: one step of a ship at 10 m/s on heading 0 moves
    it 0.2 m north in 0.02 s (less 1e-4 m of deceleration), and the derivatives' surge damping slows it."""
    p = ShipParams(3.98e5, 3.83e5, 3.76e8, 2.0e4, 2.0e5, 5.0e7)
    s = (0.0, 0.0, 0.0, 10.0, 0.0, 0.0)
    z = (0.0,) * 8
    got = rk4_step_loads(p, s, 0.02, z, z, z)
    assert abs(got[0] - 0.2) < 2e-4 and abs(got[1]) < 1e-12
    assert got[3] < 10.0 and abs((got[3] - 10.0) / 0.02 - derivatives(p, s, Loads())[3]) < 1e-3  # -0.50 m/s^2
