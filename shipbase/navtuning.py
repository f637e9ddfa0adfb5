"""The navigation filter's noise and tuning: plain data with their rules.

Part of the shared base because the configuration (``hil.navfilter``) is
validated against them at load, before any process starts; the filter itself
is ``autopilot/navfilter.py``. Every bad value is a ValueError naming
``filter.<field>`` (the configuration names it ``hil.navfilter.<field>``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from statistics import NormalDist
from typing import Any


#: Floors applied to zero (or tiny) sensor sigmas, e.g. the "none" profile, so that
#: R stays positive definite: 1 mm, 0.1 mrad (0.006 deg), 1 mm/s, 1e-5 rad/s, 1 mm/s^2.
SIGMA_FLOORS = {
    "pos_sigma_m": 1e-3,
    "heading_sigma_rad": 1e-4,
    "vel_sigma_m_s": 1e-3,
    "yaw_rate_sigma_rad_s": 1e-5,
    "accel_sigma_m_s2": 1e-3,
}


def _finite_ge(name: str, val: Any, lo: float = 0.0, strict: bool = False) -> float:
    """``val`` as a float, or ValueError naming ``filter.<name>``."""
    try:
        f = float(val)
    except (TypeError, ValueError):
        raise ValueError(f"filter.{name}: {val!r}: must be a number") from None
    ok = math.isfinite(f) and (f > lo if strict else f >= lo)
    if not ok:
        raise ValueError(f"filter.{name}: {val!r}: must be {'>' if strict else '>='} {lo:g}")
    return f


# ---------------------------------------------------------------------------- noise
@dataclass(frozen=True, slots=True)
class NavNoise:
    """One-sigma noise of the navigation sensors, SI units (all >= 0).

    The field names are those of ``plant_emulator.sensors.SensorProfile``, so
    :meth:`from_profile` takes a profile (or any object with these attributes)
    without importing the emulator.

    Attributes
    ----------
    pos_sigma_m : float
        White position noise per axis (north, east), m.
    pos_bias_m : float
        Standard deviation of the constant per-axis position bias, m. It is
        unobservable without another position reference: it is not removed,
        only reported in the position standard deviation.
    vel_sigma_m_s : float
        White noise on the body velocities u and v (and on GNSS vn, ve unless
        ``NavTuning.gnss_vel_sigma_m_s`` says otherwise), m/s.
    heading_sigma_rad : float
        White heading noise, rad.
    yaw_rate_sigma_rad_s : float
        White yaw-rate noise, rad/s.
    accel_sigma_m_s2 : float
        White noise on the body accelerations ax, ay, m/s^2.
    """

    pos_sigma_m: float
    pos_bias_m: float
    vel_sigma_m_s: float
    heading_sigma_rad: float
    yaw_rate_sigma_rad_s: float
    accel_sigma_m_s2: float

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(self, f.name, _finite_ge(f.name, getattr(self, f.name)))

    @classmethod
    def from_profile(cls, profile: Any) -> "NavNoise":
        """Read the six sigma attributes of ``profile`` (duck-typed).

        Parameters
        ----------
        profile : object
            Anything with ``pos_sigma_m, pos_bias_m, vel_sigma_m_s,
            heading_sigma_rad, yaw_rate_sigma_rad_s, accel_sigma_m_s2``
            attributes, e.g. a ``SensorProfile``.
        """
        vals = {}
        for f in fields(cls):
            if not hasattr(profile, f.name):
                raise ValueError(f"filter.{f.name}: missing from {type(profile).__name__}")
            vals[f.name] = getattr(profile, f.name)
        return cls(**vals)


# ---------------------------------------------------------------------------- tuning
@dataclass(frozen=True, slots=True)
class NavTuning:
    """Process noise, initial uncertainty and outlier logic (defaults for the Do monohull).

    Densities are two-sided spectral densities of continuous white noise:
    over a step ``dt`` a density ``q`` adds the variance ``q dt``.

    Attributes
    ----------
    q_pos_m2_s : float
        Position wander (slowly varying GNSS error, unmodelled kinematics), m^2/s. >= 0.
    q_u_m2_s3, q_v_m2_s3 : float
        White acceleration noise on u' and v' (model mismatch, waves), m^2/s^3. > 0.
    q_r_rad2_s3 : float
        White angular acceleration noise on r', rad^2/s^3. > 0.
    q_du_N2_s : float
        Random-walk density of the lumped surge load d_u, N^2/s. >= 0.
    q_dr_N2m2_s : float
        Random-walk density of the lumped yaw load d_r, N^2 m^2/s. >= 0.
    q_current_m2_s3 : float
        Random-walk density of each earth-frame current component c_n, c_e,
        m^2/s^3 (a current that changes by sqrt(q t) m/s over t seconds). >= 0.
    d_u0_sigma_N, d_r0_sigma_Nm : float
        Initial standard deviations of d_u (N) and d_r (N m); their initial
        value is 0. >= 0.
    current0_sigma_m_s : float
        Initial standard deviation of each current component (m/s); its
        initial value is 0. >= 0.
    vel0_sigma_m_s, yaw_rate0_sigma_rad_s : float
        Initial standard deviation of u, v (m/s) and r (rad/s) when the first
        sample does not carry them (they then start at 0). > 0.
    gnss_vel_sigma_m_s : float or None
        Noise of GNSS vn, ve (m/s); None: the noise's ``vel_sigma_m_s``.
    gate_probability : float
        Probability mass of the chi-square gate on each group's NIS, in (0, 1).
        0.9999 gives 15.1 (1 dof) and 18.4 (2 dof).
    reacquire_s : float
        A group rejected for this long without an accepted sample in between
        resets its part of the state to the measurement (a GNSS reset). > 0.
    reacquire_sigma_factor : float
        The reset state's standard deviation in units of the sensor sigma. >= 1.
    frozen_s : float
        A group is frozen when its value stayed bit-identical for this long. > 0.
    frozen_sigmas : float
        ... while the filter's own prediction of it moved by more than this many
        sensor sigmas. > 0.
    alarm_interval_s : float
        At most one rejection alarm per group per this much filter time. > 0.
    alarm_consecutive : int
        A rejection raises an alarm when the group was rejected this many
        samples in a row (>= 1), ...
    alarm_probability : float
        ... or at once when its NIS exceeds the chi-square quantile of this
        probability (default 1 - 1e-9: 37 for 1 dof, 41 for 2 dof), in
        [gate_probability, 1). A single sample beyond the gate is then not
        an alarm: at 50 Hz and five groups a 99.99 % gate rejects a genuine
        sample about every 40 s.
    drift_window_s : float
        Time constant of the exponentially weighted mean of the whitened
        position innovations (the drift monitor: a slow GNSS drag-off, or an
        INS velocity bias, biases them), s. > 0. The alarm fires when the mean
        is beyond the ``alarm_probability`` chi-square quantile (2 dof) of its
        own distribution under white innovations.
    q_u_max_m2_s3, q_v_max_m2_s3, q_r_max_rad2_s3, q_du_max_N2_s, q_current_max_m2_s3, q_dr_max_N2m2_s : float
        The largest values the adaptation may raise each density to (each >=
        its base value; all equal to the base: no adaptation). The base
        densities are those of calm water; a load the model does not predict
        (a yaw moment of 1e6 N m, a current step) shows as a biased
        innovation, and its channel's densities are multiplied by a common
        factor, each clipped at its maximum: surge (q_u_m2_s3, q_du_N2_s) from
        the INS u and ax innovations, current (q_v_m2_s3, q_current_m2_s3)
        from v and ay, yaw (q_r_rad2_s3, q_dr_N2m2_s) from the yaw rate. While
        any channel detects a lag, the gate of every group is the alarm gate
        (``alarm_probability``): a model that lags is not an outlier, but a
        gross jump still is (docs/navfilter.md).
    adapt_window_s : float
        Time constant of the exponentially weighted mean of each channel's
        whitened innovation, s. > 0.
    adapt_probability : float
        The factor rises while that mean is beyond the two-sided quantile of
        this probability of its distribution under white innovations
        (0.9999: 3.9 sigma), in (0, 1).
    adapt_rise_s : float
        ... by a factor 10 per this much time at the threshold, faster in
        proportion to the mean's excess over it (in sigmas), s. > 0.
    adapt_decay_s : float
        Otherwise it falls back towards 1 by a factor 10 per this much time, s. > 0.
    """

    q_pos_m2_s: float = 1e-4
    q_u_m2_s3: float = 1e-6
    q_v_m2_s3: float = 1e-8
    q_r_rad2_s3: float = 1e-12
    q_du_N2_s: float = 1e7
    q_dr_N2m2_s: float = 3e4
    q_current_m2_s3: float = 1e-7
    d_u0_sigma_N: float = 1e5
    d_r0_sigma_Nm: float = 1e6
    current0_sigma_m_s: float = 0.7
    vel0_sigma_m_s: float = 5.0
    yaw_rate0_sigma_rad_s: float = 0.1
    gnss_vel_sigma_m_s: float | None = None
    gate_probability: float = 0.9999
    reacquire_s: float = 2.0
    reacquire_sigma_factor: float = 2.0
    frozen_s: float = 0.5
    frozen_sigmas: float = 3.0
    alarm_interval_s: float = 1.0
    alarm_consecutive: int = 2
    alarm_probability: float = 1.0 - 1e-9
    drift_window_s: float = 10.0
    q_u_max_m2_s3: float = 1e-4
    q_v_max_m2_s3: float = 1e-4
    q_r_max_rad2_s3: float = 1e-5
    q_du_max_N2_s: float = 1e10
    q_current_max_m2_s3: float = 1e-2
    q_dr_max_N2m2_s: float = 1e11
    adapt_window_s: float = 0.5
    adapt_probability: float = 0.9999
    adapt_rise_s: float = 0.2
    adapt_decay_s: float = 2.0

    def __post_init__(self) -> None:
        strict = {"q_u_m2_s3", "q_v_m2_s3", "q_r_rad2_s3", "vel0_sigma_m_s", "yaw_rate0_sigma_rad_s",
                  "gnss_vel_sigma_m_s", "reacquire_s", "frozen_s", "frozen_sigmas", "alarm_interval_s",
                  "drift_window_s", "adapt_window_s", "adapt_rise_s", "adapt_decay_s"}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "gnss_vel_sigma_m_s" and v is None:
                continue
            if f.name in ("gate_probability", "alarm_probability", "adapt_probability"):
                lo = self.gate_probability if f.name == "alarm_probability" else 0.0
                p = _finite_ge(f.name, v, lo, strict=f.name != "alarm_probability")
                if not p < 1.0:
                    raise ValueError(f"filter.{f.name}: {v!r}: must be < 1")
                object.__setattr__(self, f.name, p)
                continue
            if f.name == "alarm_consecutive":
                if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                    raise ValueError(f"filter.alarm_consecutive: {v!r}: must be an integer >= 1")
                continue
            if f.name.startswith("q_") and "_max_" in f.name:
                base = getattr(self, f.name.replace("_max", ""))
                object.__setattr__(self, f.name, _finite_ge(f.name, v, base))
                continue
            if f.name == "reacquire_sigma_factor":
                object.__setattr__(self, f.name, _finite_ge(f.name, v, 1.0))
                continue
            object.__setattr__(self, f.name, _finite_ge(f.name, v, 0.0, strict=f.name in strict))


def chi2_gate(probability: float, dof: int) -> float:
    """The chi-square quantile for 1 or 2 degrees of freedom (closed forms).

    ``dof = 1``: ``Phi^-1((1 + p) / 2)^2``; ``dof = 2``: ``-2 ln(1 - p)``.
    """
    if dof == 1:
        return NormalDist().inv_cdf(0.5 * (1.0 + probability)) ** 2
    if dof == 2:
        return -2.0 * math.log1p(-probability)
    raise ValueError(f"chi2_gate: dof {dof} not supported (1 or 2)")


def check_filter_step(m11, m22, m33, d11, d22, d33, dt_s: float) -> None:
    """The explicit model step is stable only below the fastest time constant
    of the model (sway: m22/d22 = 1.21 s for the Do monohull)."""
    tcs = {"m11_kg/d11_kg_s": m11 / d11, "m22_kg/d22_kg_s": m22 / d22, "m33_kg_m2/d33_kg_m2_s": m33 / d33}
    name, tc = min(tcs.items(), key=lambda kv: kv[1])
    if not dt_s < tc:
        raise ValueError(f"filter.dt_s: {dt_s!r}: must be < {tc:.3g} s ({name}) for a stable discretisation")


def make_tuning(**kwargs: Any) -> NavTuning:
    """:class:`NavTuning` from keywords; an unknown name is a ValueError naming it."""
    known = {f.name for f in fields(NavTuning)}
    for k in kwargs:
        if k not in known:
            raise ValueError(f"filter.{k}: unknown field (known: {', '.join(sorted(known))})")
    return NavTuning(**kwargs)
