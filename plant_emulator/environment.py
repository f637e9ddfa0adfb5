"""Environmental loads: the paper's sinusoidal disturbance, an ocean current and
a seeded first-order Gauss-Markov force.

Pure functions of time and of an explicit Gauss-Markov state; the random
generator is passed in (``numpy.random.Generator``), never global.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np


class GaussMarkovState(NamedTuple):
    """The three Gauss-Markov forces (body frame): N, N, N m."""

    wu: float = 0.0
    wv: float = 0.0
    wr: float = 0.0


@dataclass(frozen=True, slots=True)
class EnvironmentModel:
    """Environment parameters (see :class:`shipbase.config.Environment`).

    Paper disturbance (section 4), with amplitudes ``surge_N, sway_N, yaw_Nm``::

        tau_wu = surge_N (sin 0.2t + cos 0.5t)
        tau_wv = sway_N  (sin 0.1t + cos 0.4t)
        tau_wr = yaw_Nm  (sin 0.5t + cos 0.3t)

    Current: flows toward ``direction_rad`` (earth frame) with speed
    ``speed + amplitude sin(2 pi t / period)``; uniform in space, so irrotational.

    Gauss-Markov: ``b' = -b / T + w`` per channel, discretised exactly over the
    physics step with stationary standard deviation ``sigma``.
    """

    surge_N: float = 0.0
    sway_N: float = 0.0
    yaw_Nm: float = 0.0
    current_speed_m_s: float = 0.0
    current_direction_rad: float = 0.0
    current_amplitude_m_s: float = 0.0
    current_period_s: float = 600.0
    gm_time_constant_s: float = 30.0
    gm_sigma: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def from_config(cls, env) -> "EnvironmentModel":
        pd, cur, gm = env.paper_disturbance, env.current, env.gauss_markov
        return cls(
            pd.surge_N,
            pd.sway_N,
            pd.yaw_Nm,
            cur.speed_m_s,
            cur.direction_rad,
            cur.variation_amplitude_m_s,
            cur.variation_period_s,
            gm.time_constant_s,
            (gm.sigma_surge_N, gm.sigma_sway_N, gm.sigma_yaw_Nm),
        )

    def paper_forces(self, t: float) -> tuple[float, float, float]:
        """The paper's sinusoidal disturbance at time ``t`` (s): N, N, N m."""
        return (
            self.surge_N * (math.sin(0.2 * t) + math.cos(0.5 * t)),
            self.sway_N * (math.sin(0.1 * t) + math.cos(0.4 * t)),
            self.yaw_Nm * (math.sin(0.5 * t) + math.cos(0.3 * t)),
        )

    def current(self, t: float) -> tuple[float, float]:
        """Current velocity over ground in the earth frame at ``t``: m/s."""
        if self.current_speed_m_s == 0.0 and self.current_amplitude_m_s == 0.0:
            return 0.0, 0.0
        speed = self.current_speed_m_s + self.current_amplitude_m_s * math.sin(
            2.0 * math.pi * t / self.current_period_s
        )
        return speed * math.cos(self.current_direction_rad), speed * math.sin(self.current_direction_rad)

    @property
    def has_gauss_markov(self) -> bool:
        return any(s > 0.0 for s in self.gm_sigma)

    def gm_initial(self, rng: np.random.Generator) -> GaussMarkovState:
        """A draw from the stationary distribution (zero if sigma is zero)."""
        if not self.has_gauss_markov:
            return GaussMarkovState()
        n = rng.standard_normal(3)
        return GaussMarkovState(*(float(s * x) for s, x in zip(self.gm_sigma, n)))

    def gm_step(self, st: GaussMarkovState, dt: float, rng: np.random.Generator) -> GaussMarkovState:
        """Exact discretisation of the Gauss-Markov process over ``dt`` (s)."""
        if not self.has_gauss_markov:
            return st
        phi = math.exp(-dt / self.gm_time_constant_s)
        q = math.sqrt(1.0 - phi * phi)
        n = rng.standard_normal(3)
        return GaussMarkovState(*(phi * b + q * s * float(x) for b, s, x in zip(st, self.gm_sigma, n)))
