"""A model-based navigation filter: an extended Kalman filter on the 3-DOF model (pure).

The filter predicts with the paper's nominal model (eq. 2) driven by the
surge force and yaw moment the caller applied, with the damping acting on the
velocity relative to an estimated earth-frame current (as the plant does it),
fuses whatever measurements a sample carries (GNSS position, heading, INS body
velocity, yaw rate, body accelerations, GNSS earth-frame velocity), estimates
lumped surge and yaw loads and the current as random walks, gates every
measurement group on its normalised innovation squared and raises alarms on
jumps, frozen sensors, re-acquisitions and biased position innovations (a
slow drag-off). Derivation, noise model, observability, what is and is not
detectable, and measured numbers: ``docs/navfilter.md``.

State (10), in the filter's internal units::

    xs = (x, y, psi, u, v, r, a_u, a_r, c_n, c_e)
    x, y      GNSS-frame position, m (earth NED: x north, y east)
    psi       heading, rad, wrapped to [-pi, pi)
    u, v      body velocity over ground, m/s;   r  yaw rate, rad/s
    a_u = d_u / m11 (m/s^2),   a_r = d_r / m33 (rad/s^2)   lumped body loads
    c_n, c_e  current over ground, earth frame (north, east), m/s

The lumped loads d_u (N) and d_r (N m) are carried as the accelerations they
cause: the covariance then spans about 10 decades instead of 20. Everything
that leaves the filter is in SI with the forces in N, N m.

Model (continuous time, inputs tau_u in N and tau_r in N m)::

    u_c  =  c_n cos psi + c_e sin psi          (the current in the body frame)
    v_c  = -c_n sin psi + c_e cos psi
    x'   = u cos psi - v sin psi
    y'   = u sin psi + v cos psi
    psi' = r
    u'   = ( m22 v r - d11 (u - u_c) + tau_u) / m11 + a_u
    v'   = (-m11 u r - d22 (v - v_c)        ) / m22
    r'   = ((m11 - m22) u v - d33 r + tau_r) / m33 + a_r
    a_u' = w_du / m11,  a_r' = w_dr / m33,  c_n' = w_c,  c_e' = w_c      (random walks)

with white acceleration noise of densities ``q_u, q_v, q_r`` added to u', v',
r' and a small position wander ``q_pos`` on x', y'. The damping acts on the
velocity through the water, the Coriolis terms on the velocity over ground,
exactly as ``plant_emulator/model.py`` (``derivatives``).

The densities are those of calm water, so that r and v come out smooth (the
yaw law turns their step-to-step change into rudder demand at ~1e8 N m per
rad/s and ~1.4e7 N m per m/s). A load the model does not predict shows as a
biased innovation; per channel (surge, current, yaw) a weighted mean of the
whitened innovations detects it and raises that channel's densities until
the bias is gone, then lets them decay (Bar-Shalom's adjustable process
noise; ``NavTuning.q_*_max``, ``adapt_*``).

The API is pure (values in, values out; no I/O, no clocks, no globals)::

    ekf = NavEkf.from_vessel(vessel, NavNoise.from_profile(profile), dt_s=0.02)
    st = ekf.initial(NavMeasurement(x, y, psi, u, v, r))
    st, out = ekf.step(st, NavMeasurement(...), tau_u_N, tau_r_Nm)

``step`` returns a new :class:`NavState` and never mutates the one passed in
(its covariance array is read-only). The autopilot must not import
``plant_emulator``: the noise comes from any object with the sensor-profile
attribute names, or from plain numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from autopilot.controller import Measured
from shipbase.angles import ssa
from shipbase.errors import DivergedError
from shipbase.navtuning import (  # noqa: F401  (part of this module's interface)
    SIGMA_FLOORS,
    NavNoise,
    NavTuning,
    _finite_ge,
    chi2_gate,
    check_filter_step,
    make_tuning,
)

# ---------------------------------------------------------------------------- groups
#: Measurement groups, in the order they are processed and reported.
GROUPS = ("position", "heading", "velocity", "yaw_rate", "accel", "gnss_velocity")
_POS, _HDG, _VEL, _YAW, _ACC, _GVEL = range(6)
_FIELDS = (("x", "y"), ("psi",), ("u", "v"), ("r",), ("ax", "ay"), ("vn", "ve"))
_DIM = (2, 1, 2, 1, 2, 2)
_UNIT = ("m", "deg", "m/s", "deg/s", "m/s^2", "m/s")
_SHOW = (1.0, 180.0 / math.pi, 1.0, 180.0 / math.pi, 1.0, 1.0)  # to the unit shown in alarms
# Direct-state groups and the state indices they measure (accel and GNSS velocity are
# nonlinear in the state: their Jacobian rows are built each step).
_DIRECT = {_POS: (0, 1), _HDG: (2,), _VEL: (3, 4), _YAW: (5,)}
#: State size and the indices of the lumped loads and the current.
_N = 10
_AU, _AR, _CN, _CE = 6, 7, 8, 9
#: The adaptation's initial value: scales (surge, current, yaw) 1, innovation means
#: (INS u, v, yaw rate, ax, ay) 0.
_ADAPT0 = (1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0)

# ---------------------------------------------------------------------------- values
class NavMeasurement(NamedTuple):
    """One sample; any field may be None (not measured this step).

    A group (position x, y; heading psi; velocity u, v; yaw rate r; accel
    ax, ay; GNSS velocity vn, ve) is used when all its fields are given; one
    field of a pair without the other is a ValueError. Non-finite values are
    ignored with an alarm.

    Attributes
    ----------
    x, y : float or None
        GNSS position, local NED north and east, m.
    psi : float or None
        Heading, rad (any wrap).
    u, v : float or None
        INS body velocity over ground, m/s.
    r : float or None
        Yaw rate, rad/s.
    ax, ay : float or None
        Body accelerations ``u' - r v`` and ``v' + r u`` (specific force minus
        gravity, as an IMU gives it in the horizontal plane), m/s^2.
    vn, ve : float or None
        GNSS velocity over ground, north and east, m/s.
    """

    x: float | None = None
    y: float | None = None
    psi: float | None = None
    u: float | None = None
    v: float | None = None
    r: float | None = None
    ax: float | None = None
    ay: float | None = None
    vn: float | None = None
    ve: float | None = None


class GroupMonitor(NamedTuple):
    """Outlier bookkeeping of one measurement group (part of :class:`NavState`).

    Replaced only when something happens to the group (a repeated value, a
    rejection, a freeze), so a normal step allocates none.

    Attributes
    ----------
    repeats : int
        Consecutive samples equal to the previous one.
    motion : tuple of float
        The filter's own predicted change of the group over those samples, SI.
    frozen : bool
        Frozen: not fused until the value changes.
    streak_s : float
        Filter time of the first rejection of the current run (nan: none), s.
    streak_n : int
        Rejections in the current run (a run restarts after a gap of more than
        ``reacquire_s`` without samples, or when the group freezes).
    reject_s : float
        Filter time of the last rejection, s.
    alarm_s : float
        Filter time of the last rejection alarm, s.
    rejections, reacquisitions, freezes : int
        Counters since initial().
    """

    repeats: int = 0
    motion: tuple = (0.0, 0.0)
    frozen: bool = False
    streak_s: float = math.nan
    streak_n: int = 0
    reject_s: float = -math.inf
    alarm_s: float = -math.inf
    rejections: int = 0
    reacquisitions: int = 0
    freezes: int = 0


_FRESH = GroupMonitor()


class NavState(NamedTuple):
    """The filter's state value. Never mutated by :meth:`NavEkf.step`.

    Attributes
    ----------
    xs : tuple of 10 float
        Mean in internal units (module docstring).
    P : numpy.ndarray, shape (10, 10), read-only
        Covariance in internal units; :meth:`NavEkf.covariance_si` gives it in SI.
    k : int
        Steps since initial(); the filter time is ``k dt``.
    lasts : tuple
        Per group, its last finite value (tuple of float) or None.
    monitors : tuple of GroupMonitor
        One per group of :data:`GROUPS`.
    drift : tuple of 5 float
        The drift monitor: the weighted mean of the whitened position
        innovations (2, dimensionless), its variance under white innovations,
        the time of its last alarm and of the last position sample it took (s).
    adapt : tuple of 8 float
        The load-noise adaptation: the factors on the surge-load, current and
        yaw-load densities used by the next prediction, and the weighted means
        of the whitened INS u, v, yaw-rate, ax and ay innovations.
    """

    xs: tuple
    P: np.ndarray
    k: int
    lasts: tuple
    monitors: tuple
    drift: tuple
    adapt: tuple = _ADAPT0

    def counters(self) -> dict[str, dict[str, int]]:
        """Rejections, re-acquisitions and freezes per group since initial()."""
        return {g: {"rejections": m.rejections, "reacquisitions": m.reacquisitions, "freezes": m.freezes}
                for g, m in zip(GROUPS, self.monitors)}


class Disturbance(NamedTuple):
    """The whole body-frame load beyond the nominal model on ground velocities:
    surge and sway force (N), yaw moment (N m). With the current (u_c, v_c) in
    the body frame::

        d_u = m11 a_u + d11 u_c,   d_v = d22 v_c,   d_r = m33 a_r

    the quantity the controller's disturbance observer estimates
    (``autopilot/observer.py``)."""

    d_u_N: float
    d_v_N: float
    d_r_Nm: float


class LumpedLoad(NamedTuple):
    """The lumped load states alone (the current's part excluded): surge force
    d_u (N) and yaw moment d_r (N m)."""

    d_u_N: float
    d_r_Nm: float


class EarthCurrent(NamedTuple):
    """Current over ground in the earth frame (north, east), m/s: flowing toward
    atan2(east, north)."""

    north_m_s: float
    east_m_s: float


class NavStd(NamedTuple):
    """Standard deviations of the state (sqrt diag P) in SI: pose, velocities,
    the lumped loads d_u (N), d_r (N m) and the current (m/s); x_m, y_m include
    the GNSS bias."""

    x_m: float
    y_m: float
    psi_rad: float
    u_m_s: float
    v_m_s: float
    r_rad_s: float
    d_u_N: float
    d_r_Nm: float
    c_n_m_s: float
    c_e_m_s: float


class NoiseScale(NamedTuple):
    """The adaptation's factors (>= 1) per channel: surge (q_u, q_du), current
    (q_v, q_current) and yaw (q_r, q_dr); each density is its calm value times
    the factor, clipped at its ``NavTuning.q_*_max``."""

    d_u: float
    current: float
    d_r: float


class GroupValues(NamedTuple):
    """One value per measurement group (nan or None where the group was absent)."""

    position: Any
    heading: Any
    velocity: Any
    yaw_rate: Any
    accel: Any
    gnss_velocity: Any


class NavOutput(NamedTuple):
    """What one step reports.

    Attributes
    ----------
    estimate : Measured
        x, y (m), psi (rad), u, v (m/s), r (rad/s): the controller's input.
    disturbance : Disturbance
        The whole body-frame load: lumped loads plus the current through the
        damping, d_u (N), d_v (N), d_r (N m).
    lumped : LumpedLoad
        The lumped load states d_u (N), d_r (N m) alone.
    current : EarthCurrent
        The current state (m/s, earth frame). Its along-track component is
        separated from d_u only when the heading changes (docs/navfilter.md).
    std : NavStd
        One-sigma uncertainties (a property: computed when asked for, from
        ``std_source``, the covariance's diagonal; half the cost of a step's
        output otherwise).
    noise_scale : NoiseScale
        The factors on the load and current densities the next prediction uses.
    nis : GroupValues of float
        Normalised innovation squared per group (nan: absent or non-finite).
    innovation : GroupValues of tuple or None
        Innovation ``z - h(x^-)`` per group, SI, heading wrapped (None: absent).
    rejected : tuple of str
        Groups present but not fused: failed the gate (possibly re-acquired).
    frozen : tuple of str
        Groups present but not fused: frozen sensor.
    alarms : tuple of str
        Human-readable alarms raised this step.
    t_s : float
        Filter time after this step, s.
    """

    estimate: Measured
    disturbance: Disturbance
    lumped: LumpedLoad
    current: EarthCurrent
    std_source: tuple  # (diagonal of P, GNSS bias variance, m11, m33)
    noise_scale: NoiseScale
    nis: GroupValues
    innovation: GroupValues
    rejected: tuple
    frozen: tuple
    alarms: tuple
    t_s: float

    @property
    def std(self) -> "NavStd":
        dg, bv, m11, m33 = self.std_source
        sq = math.sqrt
        return NavStd(sq(dg[0] + bv), sq(dg[1] + bv), sq(dg[2]), sq(dg[3]), sq(dg[4]), sq(dg[5]),
                      sq(dg[6]) * m11, sq(dg[7]) * m33, sq(dg[8]), sq(dg[9]))


_NONFINITE = ("non-finite",)
_SYM_EVERY = 8  # P is symmetrised every this many steps (tests: asymmetry < 1e-12 relative)


def _scale(lam: float, ratio: float, up: float, down: float, top: float) -> float:
    """The adaptation's factor after one step: ``ratio`` is m^2 / (V z_on).

    ratio > 1: lam exp(up sqrt(ratio)) (a tenfold rise per adapt_rise_s at the
    threshold, faster for a gross bias), at most ``top``; otherwise lam down,
    at least 1.
    """
    if ratio > 1.0:
        return min(lam * math.exp(up * math.sqrt(ratio)), top)
    if lam > 1.0:
        return max(lam * down, 1.0)
    return lam


def _one(a: Any) -> Any:
    if a is None:
        return None
    a = float(a)
    return (a,) if a - a == 0.0 else _NONFINITE  # a - a is nan for inf and nan


def _pair(a: Any, b: Any, na: str, nb: str) -> Any:
    if a is None:
        if b is None:
            return None
        raise ValueError(f"meas.{na}: None while meas.{nb} is given")
    if b is None:
        raise ValueError(f"meas.{nb}: None while meas.{na} is given")
    a, b = float(a), float(b)
    return (a, b) if a - a == 0.0 and b - b == 0.0 else _NONFINITE


def _split(meas: NavMeasurement) -> list:
    """Per group: a tuple of floats, None (absent) or _NONFINITE.

    A 6-tuple (e.g. :class:`Measured`) is read as x, y, psi, u, v, r.
    """
    if len(meas) != 10:
        meas = NavMeasurement(*meas)
    x, y, q, u, v, r, ax, ay, vn, ve = meas
    if ax is None and ay is None and vn is None and ve is None and not (
            x is None or y is None or q is None or u is None or v is None or r is None):
        # the six basic measurements (the hot path): one finiteness test for all
        x, y, q, u, v, r = float(x), float(y), float(q), float(u), float(v), float(r)
        tot = x + y + q + u + v + r
        if tot - tot == 0.0:
            return [(x, y), (q,), (u, v), (r,), None, None]
    return [_pair(x, y, "x", "y"), _one(q), _pair(u, v, "u", "v"), _one(r), _pair(ax, ay, "ax", "ay"),
            _pair(vn, ve, "vn", "ve")]


try:  # the gufunc behind numpy.linalg.solve, without its ~5 us of Python checks
    from numpy.linalg import _umath_linalg

    def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return _umath_linalg.solve(a, b, signature="dd->d")

    _solve(np.eye(2), np.ones((2, 3)))
except Exception:  # pragma: no cover - another numpy layout: the public function
    _solve = np.linalg.solve


# ---------------------------------------------------------------------------- filter
@dataclass(frozen=True)
class NavEkf:
    """Extended Kalman filter on the nominal 3-DOF model (see module docstring).

    Parameters
    ----------
    m11_kg, m22_kg : float
        Surge and sway inertia including added mass, kg.
    m33_kg_m2 : float
        Yaw inertia including added inertia, kg m^2.
    d11_kg_s, d22_kg_s : float
        Linear surge and sway damping, kg/s.
    d33_kg_m2_s : float
        Linear yaw damping, kg m^2/s.
    noise : NavNoise
        Sensor noise (zero sigmas are floored at :data:`SIGMA_FLOORS`).
    dt_s : float
        Filter period, s. The explicit discretisation needs
        ``dt_s < min(m11/d11, m22/d22, m33/d33)`` (1.21 s for the Do monohull);
        tested from 10 to 100 Hz.
    tuning : NavTuning
        Process noise, initial uncertainty, gates.

    Notes
    -----
    The object holds constants only (and a cache of measurement layouts keyed
    by which groups are present, and the one prior :meth:`predict_ahead` made,
    used only by a step of that very state); every step allocates its own
    arrays, so one filter object can serve several independent states.
    """

    m11_kg: float
    m22_kg: float
    m33_kg_m2: float
    d11_kg_s: float
    d22_kg_s: float
    d33_kg_m2_s: float
    noise: NavNoise
    dt_s: float
    tuning: NavTuning = field(default_factory=NavTuning)

    def __post_init__(self) -> None:
        for name in ("m11_kg", "m22_kg", "m33_kg_m2", "d11_kg_s", "d22_kg_s", "d33_kg_m2_s", "dt_s"):
            object.__setattr__(self, name, _finite_ge(name, getattr(self, name), 0.0, strict=True))
        if not isinstance(self.noise, NavNoise):
            raise ValueError(f"filter.noise: {type(self.noise).__name__}: must be a NavNoise")
        if not isinstance(self.tuning, NavTuning):
            raise ValueError(f"filter.tuning: {type(self.tuning).__name__}: must be a NavTuning")
        check_filter_step(self.m11_kg, self.m22_kg, self.m33_kg_m2, self.d11_kg_s, self.d22_kg_s, self.d33_kg_m2_s,
                          self.dt_s)
        self._precompute()

    # -- construction ------------------------------------------------------
    @classmethod
    def from_vessel(cls, vessel: Any, noise: NavNoise, dt_s: float, **tuning: Any) -> "NavEkf":
        """Build from a vessel-like object and keyword tuning.

        Parameters
        ----------
        vessel : object
            With ``m11_kg, m22_kg, m33_kg_m2, d11_kg_s, d22_kg_s, d33_kg_m2_s``
            (the vessel config) or ``m11 ... d33`` (``ShipParams``).
        noise : NavNoise
            Sensor noise, e.g. ``NavNoise.from_profile(profile)``.
        dt_s : float
            Filter period, s.
        **tuning
            Fields of :class:`NavTuning`; an unknown name is a ValueError.
        """
        names = ("m11_kg", "m22_kg", "m33_kg_m2", "d11_kg_s", "d22_kg_s", "d33_kg_m2_s")
        vals = []
        for n in names:
            short = n.split("_")[0]
            if hasattr(vessel, n):
                vals.append(getattr(vessel, n))
            elif hasattr(vessel, short):
                vals.append(getattr(vessel, short))
            else:
                raise ValueError(f"filter.{n}: missing from {type(vessel).__name__}")
        return cls(*vals, noise=noise, dt_s=dt_s, tuning=make_tuning(**tuning))

    def _precompute(self) -> None:
        s = object.__setattr__
        m11, m22, m33 = self.m11_kg, self.m22_kg, self.m33_kg_m2
        d11, d22, d33 = self.d11_kg_s, self.d22_kg_s, self.d33_kg_m2_s
        tn, nz = self.tuning, self.noise
        dt = self.dt_s
        # model coefficients: u' = c0 v r - c1 (u - u_c) + c2 tau_u + a_u; v' = -c3 u r - c4 (v - v_c);
        # r' = c5 u v - c6 r + c7 tau_r + a_r
        s(self, "_c", (m22 / m11, d11 / m11, 1.0 / m11, m11 / m22, d22 / m22, (m11 - m22) / m33, d33 / m33,
                       1.0 / m33))
        # ax = u' - r v = k0 v r - c1 (u - u_c) + c2 tau_u + a_u;  ay = v' + r u = k1 u r - c4 (v - v_c)
        s(self, "_ax_c", ((m22 - m11) / m11, (m22 - m11) / m22))
        # measurement sigmas, floored
        fl = SIGMA_FLOORS
        sp = max(nz.pos_sigma_m, fl["pos_sigma_m"])
        sh = max(nz.heading_sigma_rad, fl["heading_sigma_rad"])
        sv = max(nz.vel_sigma_m_s, fl["vel_sigma_m_s"])
        sr = max(nz.yaw_rate_sigma_rad_s, fl["yaw_rate_sigma_rad_s"])
        sa = max(nz.accel_sigma_m_s2, fl["accel_sigma_m_s2"])
        sg = max(tn.gnss_vel_sigma_m_s if tn.gnss_vel_sigma_m_s is not None else nz.vel_sigma_m_s,
                 fl["vel_sigma_m_s"])
        sig = ((sp, sp), (sh,), (sv, sv), (sr,), (sa, sa), (sg, sg))
        s(self, "_sigma", sig)
        s(self, "_R", tuple(tuple(v * v for v in g) for g in sig))
        s(self, "_bias_var", nz.pos_bias_m ** 2)
        s(self, "_gate", tuple(chi2_gate(tn.gate_probability, d) for d in _DIM))
        s(self, "_alarm_gate", tuple(chi2_gate(tn.alarm_probability, d) for d in _DIM))
        s(self, "_n_frozen", max(2, math.ceil(tn.frozen_s / dt - 1e-9) + 1))
        s(self, "_drift_beta", -math.expm1(-dt / tn.drift_window_s))
        s(self, "_drift_clip", math.sqrt(self._gate[_POS]))
        # process noise: continuous diagonal Qc, trapezoidal discretisation
        # P- = F (P + Qc dt/2) F^T + Qc dt/2
        qc = np.array([tn.q_pos_m2_s, tn.q_pos_m2_s, 0.0, tn.q_u_m2_s3, tn.q_v_m2_s3, tn.q_r_rad2_s3,
                       tn.q_du_N2_s / m11 ** 2, tn.q_dr_N2m2_s / m33 ** 2, tn.q_current_m2_s3, tn.q_current_m2_s3])
        qh = np.diag(0.5 * dt * qc)
        qh.flags.writeable = False
        s(self, "_Qh", qh)
        # F = I + A dt: the constant part, and the flat indices of the state-dependent entries
        c = self._c
        f0 = np.eye(_N)
        f0[2, 5] = dt
        f0[3, 3] = 1.0 - c[1] * dt
        f0[3, _AU] = dt
        f0[4, 4] = 1.0 - c[4] * dt
        f0[5, 5] = 1.0 - c[6] * dt
        f0[5, _AR] = dt
        f0.flags.writeable = False
        s(self, "_F0", f0)
        idx = [(0, 2), (0, 3), (0, 4), (1, 2), (1, 3), (1, 4),
               (3, 2), (3, 4), (3, 5), (3, _CN), (3, _CE),
               (4, 2), (4, 3), (4, 5), (4, _CN), (4, _CE),
               (5, 3), (5, 4)]
        s(self, "_F_idx", np.array([_N * i + j for i, j in idx]))
        s(self, "_Fc", (c[0] * dt, c[3] * dt, c[5] * dt, c[1] * dt, c[4] * dt))
        # initial load and current variances (internal units)
        s(self, "_d0_var", ((tn.d_u0_sigma_N / m11) ** 2, (tn.d_r0_sigma_Nm / m33) ** 2,
                            tn.current0_sigma_m_s ** 2, tn.current0_sigma_m_s ** 2))
        # load-noise adaptation: per adapted density (u, v, r, a_u, a_r, c) its Qh entry and the
        # largest it may become; per channel the largest useful factor
        hi = 0.5 * dt * np.array([tn.q_u_max_m2_s3, tn.q_v_max_m2_s3, tn.q_r_max_rad2_s3,
                                  tn.q_du_max_N2_s / m11 ** 2, tn.q_dr_max_N2m2_s / m33 ** 2, tn.q_current_max_m2_s3])
        lo = np.array([qh[3, 3], qh[4, 4], qh[5, 5], qh[_AU, _AU], qh[_AR, _AR], qh[_CN, _CN]])
        s(self, "_qh_scaled", tuple(zip(lo.tolist(), hi.tolist())))
        top = [h / q if q > 0.0 else 1.0 for q, h in zip(lo, hi)]
        tops = (max(top[0], top[3]), max(top[1], top[5]), max(top[2], top[4]))  # surge, current, yaw
        # EWMA weight, its stationary variance under white unit innovations times the threshold,
        # the rise and decay per step
        ab = -math.expm1(-dt / tn.adapt_window_s)
        s(self, "_adapt_on", max(tops) > 1.0)
        s(self, "_adapt_c", (ab, ab / (2.0 - ab) * chi2_gate(tn.adapt_probability, 1),
                             math.log(10.0) * dt / tn.adapt_rise_s, 10.0 ** (-dt / tn.adapt_decay_s), tops,
                             math.sqrt(self._gate[_YAW])))
        s(self, "_layout", {})  # cache: present groups -> measurement layout
        # predict_ahead's prior: (state, tau_u, tau_r, mean, covariance, the update's measurement-free part)
        s(self, "_ahead", [None])
        s(self, "_last_key", [None])  # the groups present at the last step (what predict_ahead prepares for)

    # -- model --------------------------------------------------------------
    def _predict_mean(self, xs, tu, tr, c=None, sn=None):
        """Explicit midpoint (RK2) step of the mean over dt, inputs held.

        The midpoint derivative is written out (this is the hot path):
        k1 = f(x0), x_m = x0 + dt/2 k1, x1 = x0 + dt f(x_m). The current is
        rotated into the body frame at the start and at the midpoint heading.
        ``c, sn``: cos and sin of the heading in ``xs``, if the caller has them.
        """
        x, y, q, u, v, r, au, ar, cn, ce = xs
        c0, c1, c2, c3, c4, c5, c6, c7 = self._c
        h = self.dt_s
        hh = 0.5 * h
        bu = c2 * tu + au
        br = c7 * tr + ar
        if c is None:
            c, sn = math.cos(q), math.sin(q)
        # k1 (only what the midpoint needs: the velocities and heading)
        um = u + hh * (c0 * v * r - c1 * (u - cn * c - ce * sn) + bu)
        vm = v + hh * (-c3 * u * r - c4 * (v + cn * sn - ce * c))
        rm = r + hh * (c5 * u * v - c6 * r + br)
        qm = q + hh * r
        cm, sm = math.cos(qm), math.sin(qm)
        return (x + h * (um * cm - vm * sm), y + h * (um * sm + vm * cm), ssa(q + h * rm),
                u + h * (c0 * vm * rm - c1 * (um - cn * cm - ce * sm) + bu),
                v + h * (-c3 * um * rm - c4 * (vm + cn * sm - ce * cm)),
                r + h * (c5 * um * vm - c6 * rm + br), au, ar, cn, ce)

    def _transition(self, xs, c1=None, s1=None) -> np.ndarray:
        """F = I + A dt, A = df/dx at ``xs`` (the start of the step); with the
        body-frame current u_c = c_n cos psi + c_e sin psi, v_c = -c_n sin psi + c_e cos psi::

            A[x, psi] = -u sin psi - v cos psi   A[x, u] = cos psi   A[x, v] = -sin psi
            A[y, psi] =  u cos psi - v sin psi   A[y, u] = sin psi   A[y, v] =  cos psi
            A[psi, r] = 1
            A[u, psi] = d11 v_c/m11   A[u, u] = -d11/m11   A[u, v] = m22 r/m11   A[u, r] = m22 v/m11
            A[u, a_u] = 1             A[u, c_n] = d11 cos psi/m11   A[u, c_e] = d11 sin psi/m11
            A[v, psi] = -d22 u_c/m22  A[v, u] = -m11 r/m22   A[v, v] = -d22/m22   A[v, r] = -m11 u/m22
            A[v, c_n] = -d22 sin psi/m22   A[v, c_e] = d22 cos psi/m22
            A[r, u] = (m11-m22) v/m33   A[r, v] = (m11-m22) u/m33   A[r, r] = -d33/m33   A[r, a_r] = 1

        (d u_c / d psi = v_c and d v_c / d psi = -u_c.) Every other entry is 0.
        ``c1, s1``: cos and sin of the heading in ``xs``, if the caller has them.
        """
        _, _, q, u, v, r, _, _, cn, ce = xs
        dt = self.dt_s
        if c1 is None:
            c1, s1 = math.cos(q), math.sin(q)
        uc, vc = cn * c1 + ce * s1, ce * c1 - cn * s1
        c, sn = c1 * dt, s1 * dt
        cvr, cur, cuv, k1, k4 = self._Fc
        F = self._F0.copy()
        F.flat[self._F_idx] = (
            -u * sn - v * c, c, -sn,
            u * c - v * sn, sn, c,
            k1 * vc, cvr * r, cvr * v, k1 * c1, k1 * s1,
            -k4 * uc, -cur * r, -cur * u, -k4 * s1, k4 * c1,
            cuv * v, cuv * u,
        )
        return F

    def _h(self, g: int, xs, tu: float) -> tuple:
        """Predicted measurement of group ``g`` (SI) at the internal state ``xs``."""
        if g < _ACC:
            return tuple(xs[i] for i in _DIRECT[g])
        _, _, q, u, v, r, au, _, cn, ce = xs
        c, sn = math.cos(q), math.sin(q)
        if g == _ACC:
            k0, k1 = self._ax_c
            cc = self._c
            return (k0 * v * r - cc[1] * (u - cn * c - ce * sn) + cc[2] * tu + au,
                    k1 * u * r - cc[4] * (v + cn * sn - ce * c))
        return (u * c - v * sn, u * sn + v * c)

    def _dense_rows(self, g: int, xs) -> tuple:
        """Jacobian rows of a nonlinear group: per row, ((column, value), ...)."""
        _, _, q, u, v, r, _, _, cn, ce = xs
        c, sn = math.cos(q), math.sin(q)
        if g == _ACC:
            k0, k1 = self._ax_c
            c1, c4 = self._c[1], self._c[4]
            uc, vc = cn * c + ce * sn, ce * c - cn * sn
            return (((2, c1 * vc), (3, -c1), (4, k0 * r), (5, k0 * v), (_AU, 1.0), (_CN, c1 * c), (_CE, c1 * sn)),
                    ((2, -c4 * uc), (3, k1 * r), (4, -c4), (5, k1 * u), (_CN, -c4 * sn), (_CE, c4 * c)))
        return (((2, -u * sn - v * c), (3, c), (4, -sn)), ((2, u * c - v * sn), (3, sn), (4, c)))

    def _make_layout(self, key: tuple):
        """For a set of present groups: rows per group, R, and how to form H P."""
        rows = {}
        n = 0
        for g in key:
            rows[g] = tuple(range(n, n + _DIM[g]))
            n += _DIM[g]
        Rdiag = np.diag([v for g in key for v in self._R[g]])
        Rdiag.flags.writeable = False
        if key[-1] < _ACC:  # selection only: H P = P[cols], H P H^T = P[cols][:, cols]
            cols = [i for g in key for i in _DIRECT[g]]
            c0 = cols[0]
            sel = slice(c0, c0 + n) if cols == list(range(c0, c0 + n)) else np.array(cols)  # a view if it can
            lay = (rows, Rdiag, sel, None)
        else:
            H = np.zeros((n, _N))
            for g in key:
                if g < _ACC:
                    for j, col in enumerate(_DIRECT[g]):
                        H[rows[g][j], col] = 1.0
            H.flags.writeable = False
            lay = (rows, Rdiag, None, H)
        self._layout[key] = lay
        return lay

    # -- initial -------------------------------------------------------------
    def initial(self, meas: NavMeasurement) -> NavState:
        """The state from a first sample; it needs position and heading.

        Velocities and yaw rate start at the sample's values (variance R) or at
        0 with ``vel0_sigma_m_s`` / ``yaw_rate0_sigma_rad_s``; the lumped loads
        at 0 with ``d_u0_sigma_N``, ``d_r0_sigma_Nm``, the current at 0 with
        ``current0_sigma_m_s`` per component. The position state is the GNSS-frame position
        (truth plus the unobservable bias) with variance R.

        Raises
        ------
        ValueError
            Position or heading absent or non-finite.
        """
        vals = _split(meas)
        for g in (_POS, _HDG):
            if vals[g] is None or vals[g] is _NONFINITE:
                raise ValueError(f"initial: meas.{'/'.join(_FIELDS[g])}: {vals[g]!r}: the first "
                                 "measurement needs a finite position and heading")
        tn = self.tuning
        (x, y), (q,) = vals[_POS], vals[_HDG]
        var = [self._R[_POS][0], self._R[_POS][1], self._R[_HDG][0]]
        if isinstance(vals[_VEL], tuple) and vals[_VEL] is not _NONFINITE:
            u, v = vals[_VEL]
            var += list(self._R[_VEL])
        elif isinstance(vals[_GVEL], tuple) and vals[_GVEL] is not _NONFINITE:
            c, sn = math.cos(q), math.sin(q)
            vn, ve = vals[_GVEL]
            u, v = c * vn + sn * ve, -sn * vn + c * ve
            var += list(self._R[_GVEL])
        else:
            u = v = 0.0
            var += [tn.vel0_sigma_m_s ** 2] * 2
        if isinstance(vals[_YAW], tuple) and vals[_YAW] is not _NONFINITE:
            (r,) = vals[_YAW]
            var.append(self._R[_YAW][0])
        else:
            r = 0.0
            var.append(tn.yaw_rate0_sigma_rad_s ** 2)
        var += list(self._d0_var)
        P = np.diag(var)
        P.flags.writeable = False
        lasts = tuple(z if z is not _NONFINITE else None for z in vals)
        return NavState((x, y, ssa(q), u, v, r, 0.0, 0.0, 0.0, 0.0), P, 0, lasts, (_FRESH,) * 6,
                        (0.0, 0.0, 0.0, -math.inf, 0.0), _ADAPT0)

    # -- step ----------------------------------------------------------------
    def _predict(self, st: NavState, tu: float, tr: float) -> tuple[tuple, np.ndarray]:
        """The prior of a step: the mean by RK2, the covariance with F = I + A dt (A at the start)."""
        x0 = st.xs
        c0, s0 = math.cos(x0[2]), math.sin(x0[2])
        xp = self._predict_mean(x0, tu, tr, c0, s0)
        F = self._transition(x0, c0, s0)
        adapt = st.adapt
        lam_u, lam_c, lam_r = adapt[0], adapt[1], adapt[2]
        if lam_u == 1.0 and lam_c == 1.0 and lam_r == 1.0:
            Qh = self._Qh
        else:  # the channels' white and random-walk densities scaled by the innovation-driven factors
            Qh = self._Qh.copy()
            (q0, h0), (q1, h1), (q2, h2), (q3, h3), (q4, h4), (q5, h5) = self._qh_scaled
            Qh[3, 3] = min(q0 * lam_u, h0)
            Qh[4, 4] = min(q1 * lam_c, h1)
            Qh[5, 5] = min(q2 * lam_r, h2)
            Qh[_AU, _AU] = min(q3 * lam_u, h3)
            Qh[_AR, _AR] = min(q4 * lam_r, h4)
            Qh[_CN, _CN] = Qh[_CE, _CE] = min(q5 * lam_c, h5)
        return xp, F @ (st.P + Qh) @ F.T + Qh

    def predict_ahead(self, st: NavState, tau_u_N: float, tau_r_Nm: float) -> None:
        """Compute the prior of the next :meth:`step` from ``st`` now (it needs
        only the state and the inputs applied over the coming period), so that
        the step, called with this very ``st`` and these inputs, only fuses its
        measurement. The result is the same to the bit; the prior is kept for
        one step call, whatever its arguments (a lockstep autopilot calls this
        after sending its command, while the vessel computes)."""
        tu, tr = float(tau_u_N), float(tau_r_Nm)
        if tu - tu == 0.0 and tr - tr == 0.0:  # a non-finite input: step() raises on it
            xp, P = self._predict(st, tu, tr)
            key = self._last_key[0]
            self._ahead[0] = (st, tu, tr, xp, P, None if key is None else self._fuse_ahead(key, xp, P, st.k + 1))

    def _innovation_cov(self, lay, present, xp, P):
        """H P and S = H P H^T + R of the present groups (the layout ``lay``) at the prior ``xp, P``."""
        rows, Rdiag, sel, H0 = lay
        if H0 is None:
            HP = P[sel]
            return HP, HP[:, sel] + Rdiag
        H = H0.copy()
        for g in present:
            if g >= _ACC:
                rg = rows[g]
                for j, entries in enumerate(self._dense_rows(g, xp)):
                    for col, val in entries:
                        H[rg[j], col] = val
        HP = H @ P
        return HP, HP @ H.T + Rdiag

    def _posterior_cov(self, S, HP, P, k: int):
        """K^T = S^-1 H P and P+ = P - (H P)^T K^T (symmetrised on every _SYM_EVERY-th step)."""
        KT = _solve(S, HP)
        P = P - HP.T @ KT
        if not k % _SYM_EVERY:  # round-off asymmetry, removed every few steps (1.5 us)
            P = P + P.T
            P *= 0.5
        return KT, P

    def _fuse_ahead(self, key: tuple, xp, P, k: int) -> tuple:
        """What a step's update needs that does not depend on the measurement's
        values, for the groups ``key`` present and all accepted (the usual step):
        H P, S, S as lists, K^T, P+ and its diagonal. Made by :meth:`predict_ahead`
        with the prior; a step of other groups, or with some rejected or frozen,
        computes its own. The same operations on the same arrays: the same bits."""
        lay = self._layout.get(key)
        if lay is None:
            lay = self._make_layout(key)
        HP, S = self._innovation_cov(lay, key, xp, P)
        KT, Pn = self._posterior_cov(S, HP, P, k)
        return key, HP, S, S.tolist(), KT, Pn, Pn.diagonal().tolist()

    def step(self, st: NavState, meas: NavMeasurement, tau_u_N: float, tau_r_Nm: float,
             ages: tuple[float, float] = (0.0, 0.0)) -> tuple[NavState, NavOutput]:
        """Predict over dt with the inputs applied during the last period, then fuse ``meas``.

        ``ages``: how much older than the step (s) the position (with its velocity) and the
        heading (with its yaw rate) were sampled: their innovations are taken against the
        prediction moved back by that much (``x - v age``, ``psi - r age``: first order, the
        sample's stamp rather than the step's time). ``meas`` stays as sampled, so a frozen
        sensor still repeats one value.

        Parameters
        ----------
        st : NavState
            The previous state (not modified).
        meas : NavMeasurement
            This sample; None fields are not measured.
        tau_u_N : float
            Surge force applied over the last period, N.
        tau_r_Nm : float
            Yaw moment applied over the last period, N m.

        Returns
        -------
        NavState
            The new state.
        NavOutput
            Estimate, loads, current, sigmas, NIS, innovations, alarms.

        Raises
        ------
        ValueError
            A non-finite input, or one field of a pair given without the other.
        """
        tu = float(tau_u_N)
        tr = float(tau_r_Nm)
        if not (tu - tu == 0.0 and tr - tr == 0.0):
            raise ValueError(f"step: tau_u_N {tau_u_N!r}, tau_r_Nm {tau_r_Nm!r}: must be finite")
        dt = self.dt_s
        tn = self.tuning
        x0 = st.xs
        ahead = self._ahead[0]
        fused = None
        if ahead is not None and ahead[0] is st and ahead[1] == tu and ahead[2] == tr:
            xp, P, fused = ahead[3], ahead[4], ahead[5]  # predicted while the vessel computed (predict_ahead)
        else:
            xp, P = self._predict(st, tu, tr)
        self._ahead[0] = None
        adapt = st.adapt
        k = st.k + 1
        t = k * dt

        # ---- which groups are present; repeated values (frozen sensor)
        vals = _split(meas)
        alarms: list[str] = []
        mons = st.monitors
        mons_w = None  # copy on write
        lasts = list(st.lasts)
        present: list[int] = []
        for g in range(6):
            z = vals[g]
            if z is None:
                continue
            m = mons[g]
            if z is _NONFINITE:
                if t - m.alarm_s >= tn.alarm_interval_s - 1e-9:
                    alarms.append(f"{GROUPS[g]}: non-finite sample ignored")
                    if mons_w is None:
                        mons_w = list(mons)
                    mons_w[g] = m._replace(alarm_s=t)
                continue
            if z == lasts[g]:
                if mons_w is None:
                    mons_w = list(mons)
                mons_w[g] = self._repeat(g, m, x0, xp, tu, alarms)
            else:
                lasts[g] = z
                if m.repeats:
                    if m.frozen:
                        alarms.append(f"{GROUPS[g]} changed again after being frozen: fused again")
                    if mons_w is None:
                        mons_w = list(mons)
                    mons_w[g] = m._replace(repeats=0, motion=(0.0,) * len(z), frozen=False)
            present.append(g)
        if mons_w is not None:
            mons = mons_w

        nis = [math.nan] * 6
        innov: list[Any] = [None] * 6
        rejected: list[str] = []
        frozen_out: list[str] = []
        xs = xp
        drift = st.drift
        if present:
            # ---- innovations and their covariance S = H P H^T + R for everything present
            key = tuple(present)
            self._last_key[0] = key
            lay = self._layout.get(key)
            if lay is None:
                lay = self._make_layout(key)
            rows = lay[0]
            if fused is not None and fused[0] == key:  # made ahead, with the prior
                HP, S, Sl = fused[1], fused[2], fused[3]
            else:
                fused = None
                HP, S = self._innovation_cov(lay, present, xp, P)
                Sl = S.tolist()
            y: list[float] = []
            for g in present:
                z = vals[g]
                if g == _HDG:
                    e = (ssa(z[0] - xp[2] + xp[5] * ages[1]),)
                elif g < _ACC:
                    i0 = _DIRECT[g][0]
                    e = (z[0] - xp[i0],) if g == _YAW else (z[0] - xp[i0], z[1] - xp[i0 + 1])
                    if g == _POS and ages[0]:
                        cq, sq = math.cos(xp[2]), math.sin(xp[2])
                        a = ages[0]
                        e = (e[0] + (xp[3] * cq - xp[4] * sq) * a, e[1] + (xp[3] * sq + xp[4] * cq) * a)
                else:
                    hz = self._h(g, xp, tu)
                    e = (z[0] - hz[0], z[1] - hz[1])
                y += e
                innov[g] = e
                rr = rows[g]
                if len(rr) == 1:
                    nis[g] = e[0] * e[0] / Sl[rr[0]][rr[0]]
                else:
                    i0, i1 = rr
                    a, b, d_ = Sl[i0][i0], Sl[i0][i1], Sl[i1][i1]
                    nis[g] = (d_ * e[0] * e[0] - 2.0 * b * e[0] * e[1] + a * e[1] * e[1]) / (a * d_ - b * b)
            # ---- the load-noise scales, from the innovations before gating
            gate = self._gate
            if self._adapt_on:
                adapt, lagging = self._adapt_step(adapt, innov, Sl, rows, mons)
                if lagging:  # the model lags a load: gate at the alarm level (only gross jumps rejected)
                    gate = self._alarm_gate
            # ---- gate
            use: list[int] = []
            reacq: list[int] = []
            for g in present:
                m = mons[g]
                if m.frozen:
                    frozen_out.append(GROUPS[g])
                elif nis[g] > gate[g]:
                    rejected.append(GROUPS[g])
                    m = self._reject(g, m, nis[g], innov[g], t, alarms, gate[g])
                    if t - m.streak_s >= tn.reacquire_s - 1e-9:
                        reacq.append(g)
                    if mons is st.monitors:
                        mons = list(mons)
                    mons[g] = m
                else:
                    if m.streak_n:
                        if mons is st.monitors:
                            mons = list(mons)
                        mons[g] = m._replace(streak_s=math.nan, streak_n=0)
                    use.append(g)
            # ---- drift monitor: weighted mean of the whitened, accepted position innovations (not while
            # the model lags a load: its position innovations are then biased without a GNSS fault)
            if use and use[0] == _POS and gate is self._gate:
                drift = self._drift_step(drift, innov[_POS], Sl, rows[_POS], t, alarms)
            # ---- update: joint over the accepted groups, K^T = S^-1 H P
            if use:
                if len(use) == len(present):
                    if fused is not None:
                        KT, P = fused[4], fused[5]
                    else:
                        KT, P = self._posterior_cov(S, HP, P, k)
                    yu = y
                else:
                    ix = [i for g in use for i in rows[g]]
                    yu = [y[i] for i in ix]
                    KT, P = self._posterior_cov(S[np.ix_(ix, ix)], HP[ix], P, k)
                dx = (np.array(yu) @ KT).tolist()
                xs = (xs[0] + dx[0], xs[1] + dx[1], ssa(xs[2] + dx[2]), xs[3] + dx[3], xs[4] + dx[4],
                      xs[5] + dx[5], xs[6] + dx[6], xs[7] + dx[7], xs[8] + dx[8], xs[9] + dx[9])
            # ---- re-acquire the groups rejected for too long
            if reacq:
                xs, P = self._reacquire(xs, P, reacq, vals, tu)
                for g in reacq:
                    m = mons[g]
                    jump = math.sqrt(sum(a * a for a in innov[g])) * _SHOW[g]
                    alarms.append(
                        f"{GROUPS[g]} re-acquired: rejected for {t - m.streak_s + dt:.2f} s "
                        f"({m.streak_n} samples, jump of {jump:.3g} {_UNIT[g]}): state reset to the measurement"
                    )
                    mons[g] = m._replace(streak_s=math.nan, streak_n=0, reacquisitions=m.reacquisitions + 1)
                    if g == _POS:
                        drift = (0.0, 0.0, 0.0, drift[3], t)
        if not math.isfinite(xs[0] + xs[1] + xs[2] + xs[3] + xs[4] + xs[5] + xs[6] + xs[7] + xs[8] + xs[9]):
            raise DivergedError(f"navfilter: the state became non-finite at t = {t:.2f} s")
        P.flags.writeable = False
        new = NavState(xs, P, k, tuple(lasts), tuple(mons), drift, adapt)
        pdiag = fused[6] if fused is not None and P is fused[5] else None  # P+ made ahead: its diagonal too
        return new, self._output(new, nis, innov, rejected, frozen_out, alarms, t, pdiag)

    def _adapt_step(self, adapt, innov, Sl, rows, mons):
        """One step of the load-noise adaptation (Bar-Shalom's adjustable process
        noise, per channel).

        Each detector's innovation is whitened with its own predicted variance,
        eps = e / sqrt(S_ii), clipped to the 1-dof gate radius and averaged,
        m <- m + beta (eps - m), beta = 1 - exp(-dt / adapt_window_s). Under
        white unit innovations m has the variance V = beta / (2 - beta). The
        detectors: INS u and ax for the surge load, INS v and ay for the
        current, the yaw rate for the yaw load. While a channel has a detector
        with m^2 / V above the chi-square quantile z_on of ``adapt_probability``
        (the model lags a load it does not know) its factor grows by
        exp(ln 10 dt / adapt_rise_s sqrt(m^2 / (V z_on))) a step (tenfold per
        adapt_rise_s at the threshold, faster for a gross bias), up to
        ``q_*_max / q_*``; otherwise (also while its detectors are absent) it
        decays to 1 by 10 per ``adapt_decay_s``. Repeated (possibly frozen)
        samples are not used. Returns the new adaptation state and whether a
        channel is beyond its threshold this step (the model lags).
        """
        beta, zV, up, down, (tu, tc, tr), clip = self._adapt_c
        lu, lc, lr, mu, mv, mr, mx, my = adapt
        sq = math.sqrt
        hit_u = hit_c = -1.0  # the largest m^2 / (V z_on) per channel; < 0: no detector this step
        e = innov[_VEL]
        if e is not None and not mons[_VEL].repeats:
            i0, i1 = rows[_VEL]
            w = e[0] / sq(Sl[i0][i0])
            mu += beta * ((clip if w > clip else -clip if w < -clip else w) - mu)
            w = e[1] / sq(Sl[i1][i1])
            mv += beta * ((clip if w > clip else -clip if w < -clip else w) - mv)
            hit_u, hit_c = mu * mu / zV, mv * mv / zV
        e = innov[_ACC]
        if e is not None and not mons[_ACC].repeats:
            i0, i1 = rows[_ACC]
            w = e[0] / sq(Sl[i0][i0])
            mx += beta * ((clip if w > clip else -clip if w < -clip else w) - mx)
            w = e[1] / sq(Sl[i1][i1])
            my += beta * ((clip if w > clip else -clip if w < -clip else w) - my)
            hit_u, hit_c = max(hit_u, mx * mx / zV), max(hit_c, my * my / zV)
        if hit_u > 1.0 or lu > 1.0:
            lu = _scale(lu, hit_u, up, down, tu)
        if hit_c > 1.0 or lc > 1.0:
            lc = _scale(lc, hit_c, up, down, tc)
        hit = -1.0
        e = innov[_YAW]
        if e is not None and not mons[_YAW].repeats:
            w = e[0] / sq(Sl[rows[_YAW][0]][rows[_YAW][0]])
            mr += beta * ((clip if w > clip else -clip if w < -clip else w) - mr)
            hit = mr * mr / zV
        if hit > 1.0 or lr > 1.0:
            lr = _scale(lr, hit, up, down, tr)
        return (lu, lc, lr, mu, mv, mr, mx, my), hit_u > 1.0 or hit_c > 1.0 or hit > 1.0

    def _drift_step(self, drift, e, Sl, rr, t, alarms):
        """One step of the drift monitor on the position innovation ``e`` (S rows ``rr``).

        The innovation is whitened with the Cholesky factor L of its 2x2 S,
        clipped to the gate radius (a single outlier is the gate's business)
        and averaged with weight beta = 1 - exp(-dt / drift_window_s), dt the
        time since the previous accepted position sample::

            m <- (1 - beta) m + beta w,    V <- (1 - beta)^2 V + beta^2

        Under white unit innovations each component of m has variance V (exact
        for any sequence of beta), so D = |m|^2 / V is chi-square with 2 dof.
        """
        beta = self._drift_beta
        m0, m1, V, alarm_s, last_s = drift
        gap = t - last_s
        if abs(gap - self.dt_s) > 1e-9:  # GNSS slower than the filter, or a gap: weight by time
            tw = self.tuning.drift_window_s
            beta = -math.expm1(-min(gap, tw) / tw)
        i0, i1 = rr
        l11 = math.sqrt(Sl[i0][i0])
        l21 = Sl[i1][i0] / l11
        l22 = math.sqrt(Sl[i1][i1] - l21 * l21)
        w0 = e[0] / l11
        w1 = (e[1] - l21 * w0) / l22
        n = math.hypot(w0, w1)
        clip = self._drift_clip
        if n > clip:
            w0, w1 = w0 * clip / n, w1 * clip / n
        m0 += beta * (w0 - m0)
        m1 += beta * (w1 - m1)
        V = (1.0 - beta) ** 2 * V + beta * beta
        D = (m0 * m0 + m1 * m1) / V
        if D > self._alarm_gate[_POS] and t - alarm_s >= self.tuning.drift_window_s - 1e-9:
            bn, be = l11 * m0, l21 * m0 + l22 * m1  # the mean innovation in metres: L m
            alarms.append(
                f"position innovations biased: mean ({bn:.3g}, {be:.3g}) m over ~{self.tuning.drift_window_s:g} s "
                f"(drift statistic {D:.3g} > {self._alarm_gate[_POS]:.3g}): a GNSS drag-off (spoofing) or an "
                "INS velocity bias"
            )
            alarm_s = t
        return (m0, m1, V, alarm_s, t)

    def _repeat(self, g: int, m: GroupMonitor, x0, xp, tu, alarms) -> GroupMonitor:
        """Bookkeeping of a sample equal to the group's previous one (frozen check)."""
        d = [a - b for a, b in zip(self._h(g, xp, tu), self._h(g, x0, tu))]
        if g == _HDG:
            d[0] = ssa(d[0])
        mot = tuple(a + b for a, b in zip(m.motion, d))
        reps = m.repeats + 1
        frozen, freezes = m.frozen, m.freezes
        if not frozen and reps + 1 >= self._n_frozen:
            moved = math.sqrt(sum((a / s_) ** 2 for a, s_ in zip(mot, self._sigma[g])))
            if moved > self.tuning.frozen_sigmas:
                frozen = True
                freezes += 1
                alarms.append(
                    f"{GROUPS[g]} frozen for {reps * self.dt_s:.2f} s (same value for {reps + 1} samples while "
                    f"the prediction moved {moved:.1f} sigma): not fused until it changes"
                )
        if frozen and not m.frozen:  # rejections before the freeze do not count towards a re-acquire
            return m._replace(repeats=reps, motion=mot, frozen=True, freezes=freezes, streak_s=math.nan,
                              streak_n=0)
        return m._replace(repeats=reps, motion=mot, frozen=frozen, freezes=freezes)

    def _reject(self, g: int, m: GroupMonitor, nis_g: float, e, t: float, alarms, gate: float) -> GroupMonitor:
        """Bookkeeping of a sample that failed the gate ``gate`` (NIS); the alarm if due."""
        tn = self.tuning
        if m.streak_n == 0 or t - m.reject_s > tn.reacquire_s + 1e-9:  # a new run (or after a gap)
            streak, n = t, 1
        else:
            streak, n = m.streak_s, m.streak_n + 1
        alarm_s = m.alarm_s
        due = n >= tn.alarm_consecutive or nis_g > self._alarm_gate[g]
        if due and t - alarm_s >= tn.alarm_interval_s - 1e-9:
            jump = math.sqrt(sum(a * a for a in e)) * _SHOW[g]
            alarms.append(
                f"{GROUPS[g]} innovation outlier (jump of {jump:.3g} {_UNIT[g]}, NIS {nis_g:.3g} > gate "
                f"{gate:.3g}, {n} in a row): not fused"
            )
            alarm_s = t
        return m._replace(streak_s=streak, streak_n=n, reject_s=t, alarm_s=alarm_s, rejections=m.rejections + 1)

    def _reacquire(self, xs, P, groups, vals, tu):
        """Reset the states a group measures to its value, with inflated, decorrelated variance.

        Position, heading, velocity, yaw rate: those states. GNSS velocity: u, v.
        Accelerations: a_u so that h_ax = ax, and the current's body-sway
        component v_c so that h_ay = ay (variance f^2 R_ay (m22/d22)^2), its
        body-surge component keeping its value with the prior variance
        ``current0_sigma_m_s^2`` (ay does not see it).
        """
        xl = list(xs)
        P = P.copy()
        f2 = self.tuning.reacquire_sigma_factor ** 2
        for g in groups:
            z = vals[g]
            if g == _ACC:
                hz = self._h(_ACC, xl, tu)
                c, sn = math.cos(xl[2]), math.sin(xl[2])
                dvc = (z[1] - hz[1]) / self._c[4]
                xl[_AU] += z[0] - hz[0]
                xl[_CN] -= sn * dvc
                xl[_CE] += c * dvc
                for i in (_AU, _CN, _CE):
                    P[i, :] = 0.0
                    P[:, i] = 0.0
                P[_AU, _AU] = f2 * self._R[_ACC][0]
                var_u, var_v = self.tuning.current0_sigma_m_s ** 2, f2 * self._R[_ACC][1] / self._c[4] ** 2
                # R(psi) diag(var_u, var_v) R(psi)^T: body (surge, sway) axes (c, s), (-s, c) in the earth frame
                P[_CN, _CN] = var_u * c * c + var_v * sn * sn
                P[_CE, _CE] = var_u * sn * sn + var_v * c * c
                P[_CN, _CE] = P[_CE, _CN] = (var_u - var_v) * c * sn
                continue
            if g < _ACC:
                idx = _DIRECT[g]
                newv = list(z)
            else:
                c, sn = math.cos(xl[2]), math.sin(xl[2])
                idx = (3, 4)
                newv = [c * z[0] + sn * z[1], -sn * z[0] + c * z[1]]
            for j, i in enumerate(idx):
                xl[i] = newv[j]
                P[i, :] = 0.0
                P[:, i] = 0.0
                P[i, i] = f2 * self._R[g][j]
        xl[2] = ssa(xl[2])
        return tuple(xl), P

    def _output(self, st: NavState, nis, innov, rejected, frozen, alarms, t, pdiag=None) -> NavOutput:
        # the named tuples built with tuple.__new__: their generated __new__ is a Python call each
        x, y, q, u, v, r, au, ar, cn, ce = xs = st.xs
        m11, m33 = self.m11_kg, self.m33_kg_m2
        c, sn = math.cos(q), math.sin(q)
        du, dr = au * m11, ar * m33
        new = tuple.__new__
        return new(NavOutput, (
            new(Measured, xs[:6]),
            new(Disturbance, (du + self.d11_kg_s * (cn * c + ce * sn), self.d22_kg_s * (ce * c - cn * sn), dr)),
            new(LumpedLoad, (du, dr)),
            new(EarthCurrent, (cn, ce)),
            (st.P.diagonal().tolist() if pdiag is None else pdiag, self._bias_var, m11, m33),
            new(NoiseScale, st.adapt[:3]),
            new(GroupValues, nis),
            new(GroupValues, innov),
            tuple(rejected),
            tuple(frozen),
            tuple(alarms),
            t,
        ))

    # -- views ---------------------------------------------------------------
    def covariance_si(self, st: NavState) -> np.ndarray:
        """The 10x10 covariance in SI (d_u in N, d_r in N m, the current in
        m/s), the GNSS bias variance added to the position block (x, y), as a
        new array."""
        s = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, self.m11_kg, self.m33_kg_m2, 1.0, 1.0])
        P = st.P * np.outer(s, s)
        P[0, 0] += self._bias_var
        P[1, 1] += self._bias_var
        return P
