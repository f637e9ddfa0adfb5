"""A complementary state filter for noisy positioning (pure).

For a vessel whose position is standalone GNSS (metres of white-ish noise)
while its velocities and heading come from an INS, the controller's yaw law
(gain m22 m33 / F ~ 1e8 on S2) turns that noise into a saturated, chattering
yaw moment. The filter:

* velocities u, v, r and the heading psi: first-order low-pass with time
  constant ``vel_tc_s`` (the heading through its wrapped difference);
* position: dead-reckoned with the filtered earth-frame velocity and pulled
  toward the measurement with time constant ``pos_tc_s``, so the GNSS noise is
  averaged over ``pos_tc_s`` while the velocity keeps it from lagging.

A constant GNSS bias passes through: no filter can see it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from autopilot.controller import Measured
from shipbase.angles import ssa

# the filter's state is its estimate of the measured state itself
FilterState = Measured


@dataclass(frozen=True, slots=True)
class ComplementaryFilter:
    pos_tc_s: float = 5.0
    vel_tc_s: float = 0.3

    def initial(self, m: Measured) -> FilterState:
        return m

    def step(self, st: FilterState, m: Measured, dt: float) -> FilterState:
        kv = min(1.0, dt / self.vel_tc_s)
        kp = min(1.0, dt / self.pos_tc_s)
        u = st.u + kv * (m.u - st.u)
        v = st.v + kv * (m.v - st.v)
        r = st.r + kv * (m.r - st.r)
        psi = ssa(st.psi + r * dt + kv * ssa(m.psi - st.psi - r * dt))
        c, s = math.cos(psi), math.sin(psi)
        x = st.x + dt * (u * c - v * s)
        y = st.y + dt * (u * s + v * c)
        return FilterState(x + kp * (m.x - x), y + kp * (m.y - y), psi, u, v, r)
