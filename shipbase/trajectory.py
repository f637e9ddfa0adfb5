"""Reference trajectories for the NFTSMC trajectory-tracking controller.

Every trajectory is a small, immutable value object with one method,
``sample(t)``, which returns the desired earth-fixed position and its first
three time derivatives as a :class:`RefSample`.  The controller needs the
third derivative (jerk) ``x_d'''`` and ``y_d'''``, so every trajectory here is
at least C3 in time.

The analytic trajectories (:class:`Line`, :class:`Sinusoid`, :class:`Circle`)
evaluate closed-form expressions with :mod:`math` on Python floats so that a
sample costs a few microseconds inside a 50-100 Hz control loop.
:class:`WaypointTrack` builds a quintic interpolating spline once in
``__post_init__`` (with :mod:`scipy.interpolate`) and then evaluates its
piecewise polynomials with plain-float Horner schemes in ``sample``.

Units: positions in m, time in s, velocities in m/s, accelerations in m/s^2,
jerks in m/s^3, angles in rad, angular rates in rad/s.  ``x`` and ``y`` are
the two earth-fixed horizontal axes (x north, y east in the paper's frame).

This module is pure: no I/O, no logging and no module-level mutable state.
"""

from __future__ import annotations

import bisect
import math
import numbers
from collections.abc import Mapping
from types import MappingProxyType
from dataclasses import MISSING, dataclass, field, fields
from typing import Any, NamedTuple, Protocol, runtime_checkable

__all__ = [
    "Circle",
    "Line",
    "RefSample",
    "Sinusoid",
    "Trajectory",
    "WaypointTrack",
    "make_trajectory",
]


class RefSample(NamedTuple):
    """One sample of a reference trajectory.

    Attributes
    ----------
    t : float
        Sample time, s.
    x, y : float
        Desired earth-fixed position, m.
    dx, dy : float
        Desired velocity, m/s.
    ddx, ddy : float
        Desired acceleration, m/s^2.
    dddx, dddy : float
        Desired jerk, m/s^3.
    """

    t: float
    x: float
    y: float
    dx: float
    dy: float
    ddx: float
    ddy: float
    dddx: float
    dddy: float


@runtime_checkable
class Trajectory(Protocol):
    """Anything that yields a :class:`RefSample` for a time in s."""

    def sample(self, t: float) -> RefSample:
        """Return the reference at time ``t``.

        Parameters
        ----------
        t : float
            Time, s.

        Returns
        -------
        RefSample
            Position (m) and its first three time derivatives
            (m/s, m/s^2, m/s^3).
        """
        ...


# ---------------------------------------------------------------------------
# Validation helpers
# ---------------------------------------------------------------------------


def _fmt(value: Any) -> str:
    """Render a value for an error message (plain floats, not numpy reprs)."""
    if isinstance(value, numbers.Real) and not isinstance(value, bool):
        return repr(float(value))
    return repr(value)


def _finite(name: str, value: Any) -> float:
    """Return ``value`` as a float, or raise if it is not a finite real number.

    Parameters
    ----------
    name : str
        Field name used in the error message (``trajectory.<name>``).
    value : Any
        Candidate value.

    Returns
    -------
    float
        The value converted to a Python float.

    Raises
    ------
    ValueError
        If ``value`` is not a real number (``bool`` is rejected) or is NaN/inf.
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"trajectory.{name}: {_fmt(value)} is not a real number")
    out = float(value)
    if not math.isfinite(out):
        raise ValueError(f"trajectory.{name}: {_fmt(value)} must be finite")
    return out


def _positive(name: str, value: Any) -> float:
    out = _finite(name, value)
    if not out > 0.0:
        raise ValueError(f"trajectory.{name}: {_fmt(value)} must be > 0")
    return out


def _non_negative(name: str, value: Any) -> float:
    out = _finite(name, value)
    if not out >= 0.0:
        raise ValueError(f"trajectory.{name}: {_fmt(value)} must be >= 0")
    return out


def _set_floats(obj: object, checks: Mapping[str, Any]) -> None:
    """Validate fields of a frozen dataclass and store them back as floats."""
    for name, check in checks.items():
        object.__setattr__(obj, name, check(name, getattr(obj, name)))


# ---------------------------------------------------------------------------
# Analytic trajectories
# ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Line:
    """Straight line at constant velocity.

    ``x(t) = x0 + vx t``, ``y(t) = y0 + vy t``.  The defaults give the
    paper's straight line ``x_d = 10 t``, ``y_d = t``.

    Parameters
    ----------
    x0_m, y0_m : float
        Position at ``t = 0``, m.
    vx_m_s, vy_m_s : float
        Constant velocity, m/s.

    Raises
    ------
    ValueError
        If any parameter is not a finite real number.
    """

    x0_m: float = 0.0
    y0_m: float = 0.0
    vx_m_s: float = 10.0
    vy_m_s: float = 1.0

    def __post_init__(self) -> None:
        _set_floats(
            self,
            {"x0_m": _finite, "y0_m": _finite, "vx_m_s": _finite, "vy_m_s": _finite},
        )

    def sample(self, t: float) -> RefSample:
        """The reference at time ``t`` (s): :meth:`Trajectory.sample`; acceleration and jerk zero."""
        vx = self.vx_m_s
        vy = self.vy_m_s
        return RefSample(t, self.x0_m + vx * t, self.y0_m + vy * t, vx, vy, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class Sinusoid:
    """Constant advance along x with a sinusoidal excursion in y.

    ``x(t) = x0 + vx t``, ``y(t) = y0 + A sin(omega t + phase)``.  The
    defaults give the paper's curve ``x_d = t``, ``y_d = 100 sin(0.03 t)``.

    Parameters
    ----------
    x0_m : float
        x at ``t = 0``, m.
    vx_m_s : float
        Constant x velocity, m/s.
    y0_m : float
        Centre line of the y excursion, m.
    amplitude_m : float
        Amplitude ``A`` of the y excursion, m (``>= 0``).
    omega_rad_s : float
        Angular frequency, rad/s (any finite value; the sign flips the wave).
    phase_rad : float
        Phase at ``t = 0``, rad.

    Raises
    ------
    ValueError
        If a parameter is not finite or ``amplitude_m < 0``.
    """

    x0_m: float = 0.0
    vx_m_s: float = 1.0
    y0_m: float = 0.0
    amplitude_m: float = 100.0
    omega_rad_s: float = 0.03
    phase_rad: float = 0.0

    def __post_init__(self) -> None:
        _set_floats(self, {"x0_m": _finite, "vx_m_s": _finite, "y0_m": _finite,
                           "amplitude_m": _non_negative, "omega_rad_s": _finite, "phase_rad": _finite})

    def sample(self, t: float) -> RefSample:
        """The reference at time ``t`` (s): :meth:`Trajectory.sample`."""
        a = self.amplitude_m
        w = self.omega_rad_s
        th = w * t + self.phase_rad
        s = math.sin(th)
        c = math.cos(th)
        aw = a * w
        aw2 = aw * w
        vx = self.vx_m_s
        return RefSample(
            t,
            self.x0_m + vx * t,
            self.y0_m + a * s,
            vx,
            aw * c,
            0.0,
            -aw2 * s,
            0.0,
            -aw2 * w * c,
        )


@dataclass(frozen=True, slots=True)
class Circle:
    """Circle traversed at constant angular rate.

    ``x(t) = cx + R cos(omega t + phase)``,
    ``y(t) = cy + R sin(omega t + phase)``.  Positive ``omega`` runs from +x
    towards +y; negative ``omega`` runs the other way (clockwise when x is
    drawn to the right and y up).  Speed is ``R |omega|``.

    Parameters
    ----------
    cx_m, cy_m : float
        Centre, m.
    radius_m : float
        Radius ``R``, m (``> 0``).
    omega_rad_s : float
        Angular rate, rad/s (any finite value, may be negative).
    phase_rad : float
        Polar angle of the reference at ``t = 0``, rad.

    Raises
    ------
    ValueError
        If a parameter is not finite or ``radius_m <= 0``.
    """

    cx_m: float = 0.0
    cy_m: float = 0.0
    radius_m: float = 200.0
    omega_rad_s: float = 0.02
    phase_rad: float = 0.0

    def __post_init__(self) -> None:
        _set_floats(self, {"cx_m": _finite, "cy_m": _finite, "radius_m": _positive,
                           "omega_rad_s": _finite, "phase_rad": _finite})

    def sample(self, t: float) -> RefSample:
        """The reference at time ``t`` (s): :meth:`Trajectory.sample`."""
        r = self.radius_m
        w = self.omega_rad_s
        th = w * t + self.phase_rad
        c = math.cos(th)
        s = math.sin(th)
        rw = r * w
        rw2 = rw * w
        rw3 = rw2 * w
        return RefSample(
            t,
            self.cx_m + r * c,
            self.cy_m + r * s,
            -rw * s,
            rw * c,
            -rw2 * c,
            -rw2 * s,
            rw3 * s,
            -rw3 * c,
        )


# ---------------------------------------------------------------------------
# Waypoint track
# ---------------------------------------------------------------------------

_SPLINE_DEGREE = 5  # quintic: C4 inside, enough freedom for acc = jerk = 0 at both ends


def _poly_eval(c: tuple[float, ...], s: float) -> tuple[float, float, float, float]:
    """Evaluate a quintic and its first three derivatives by Horner's scheme.

    Parameters
    ----------
    c : tuple of float
        Taylor coefficients ``(c0, ..., c5)`` about the expansion point, so
        ``p(s) = sum c_j s^j``.
    s : float
        Offset from the expansion point, s.

    Returns
    -------
    tuple of float
        ``(p, p', p'', p''')`` at ``s``.
    """
    c0, c1, c2, c3, c4, c5 = c
    p = c0 + s * (c1 + s * (c2 + s * (c3 + s * (c4 + s * c5))))
    d1 = c1 + s * (2.0 * c2 + s * (3.0 * c3 + s * (4.0 * c4 + s * (5.0 * c5))))
    d2 = 2.0 * c2 + s * (6.0 * c3 + s * (12.0 * c4 + s * (20.0 * c5)))
    d3 = 6.0 * c3 + s * (24.0 * c4 + s * (60.0 * c5))
    return p, d1, d2, d3


def _validate_waypoints(value: Any) -> tuple[tuple[float, float], ...]:
    """Check a waypoint sequence and return it as a tuple of float pairs."""
    name = "waypoints_m"
    if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
        raise ValueError(f"trajectory.{name}: {value!r} is not a sequence of [x, y] pairs")
    raw = list(value)
    if len(raw) < 2:
        raise ValueError(f"trajectory.{name}: {len(raw)} waypoint(s) given, need at least 2")
    pts: list[tuple[float, float]] = []
    for i, wp in enumerate(raw):
        item = f"{name}[{i}]"
        if isinstance(wp, (str, bytes)) or not hasattr(wp, "__len__") or len(wp) != 2:
            raise ValueError(f"trajectory.{item}: {wp!r} must be an [x, y] pair")
        p = (_finite(f"{item}[0]", wp[0]), _finite(f"{item}[1]", wp[1]))
        if pts and p == pts[-1]:
            raise ValueError(
                f"trajectory.{item}: {list(p)!r} repeats the previous waypoint "
                "(consecutive waypoints must differ)"
            )
        pts.append(p)
    return tuple(pts)


@dataclass(frozen=True, slots=True)
class WaypointTrack:
    """C3-smooth, time-parameterised track through a list of waypoints.

    Construction
    ------------
    Knot times are ``t_i = t0_s + L_i / speed_m_s`` where ``L_i`` is the
    cumulative chord (straight-line) length up to waypoint ``i``.  ``x(t)`` and
    ``y(t)`` are the quintic (degree 5) B-spline interpolating the waypoints at
    those times (:func:`scipy.interpolate.make_interp_spline` with knots at the
    data sites).  A quintic interpolating spline on ``n`` points has ``n + 4``
    coefficients; the 4 extra conditions are chosen as

    * acceleration = 0 and jerk = 0 at the first knot, and
    * acceleration = 0 and jerk = 0 at the last knot,

    which gives a unique spline that is C4 between the ends.  The end
    velocity is free (determined by the fit).

    Outside ``[t_first, t_last]`` the track continues as a straight line with
    the end velocity (backwards from the first waypoint before ``t0_s``,
    forwards from the last waypoint after the final knot).  Because the spline
    already has zero acceleration and jerk at its ends, this continuation is
    C3 everywhere (the 4th derivative may jump at the two ends only).

    Small tracks need no special case: with 2 waypoints the conditions above
    force the single quintic piece to be the straight segment traversed at
    exactly ``speed_m_s``; with 3 or more waypoints the spline curves through
    the turns.  Consecutive identical waypoints are rejected (they would give
    zero-length knot intervals); non-consecutive repeats (closed loops) are
    fine.  The arc length of the curve is at least the chord length, so the
    actual speed is on average a little above ``speed_m_s`` on tracks with
    turns and exactly ``speed_m_s`` on straight evenly-spaced ones.

    ``sample`` evaluates the precomputed per-interval Taylor coefficients
    with plain floats (a bisection plus two Horner schemes), no numpy.

    Parameters
    ----------
    waypoints_m : tuple of (float, float)
        Waypoints ``(x, y)``, m.  At least 2; consecutive ones must differ.
        Any sequence of pairs is accepted and stored as a tuple of tuples.
    speed_m_s : float
        Nominal speed used to time the knots, m/s (``> 0``).
    t0_s : float, optional
        Time at which the track is at the first waypoint, s.  Default 0.

    Attributes
    ----------
    knot_times_s : tuple of float
        Time at which the track passes each waypoint, s.

    Raises
    ------
    ValueError
        On fewer than 2 waypoints, a non-finite coordinate, consecutive
        identical waypoints, ``speed_m_s <= 0`` or a non-finite ``t0_s``.
    """

    waypoints_m: tuple[tuple[float, float], ...]
    speed_m_s: float
    t0_s: float = 0.0
    knot_times_s: tuple[float, ...] = field(init=False, repr=False, compare=False)
    # Interval left edges (first .. second-to-last knot), s.
    _breaks: tuple[float, ...] = field(init=False, repr=False, compare=False)
    # Per interval: (expansion point in s, x Taylor coefficients, y Taylor coefficients).
    _pieces: tuple[tuple[float, tuple[float, ...], tuple[float, ...]], ...] = field(
        init=False, repr=False, compare=False
    )
    # (t, x, y, dx, dy) at the first and last knot, for the linear continuation.
    _start: tuple[float, float, float, float, float] = field(init=False, repr=False, compare=False)
    _end: tuple[float, float, float, float, float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # Imported here so the analytic trajectories do not pay for scipy.
        import numpy as np
        from scipy.interpolate import make_interp_spline

        pts = _validate_waypoints(self.waypoints_m)
        speed = _positive("speed_m_s", self.speed_m_s)
        t0 = _finite("t0_s", self.t0_s)
        object.__setattr__(self, "waypoints_m", pts)
        object.__setattr__(self, "speed_m_s", speed)
        object.__setattr__(self, "t0_s", t0)

        xy = np.asarray(pts, dtype=float)
        chords = np.hypot(np.diff(xy[:, 0]), np.diff(xy[:, 1]))
        knots = t0 + np.concatenate(([0.0], np.cumsum(chords))) / speed
        if not np.all(np.diff(knots) > 0.0):
            # Only reachable when chord/speed underflows relative to t0.
            raise ValueError(
                f"trajectory.waypoints_m: knot times are not strictly increasing "
                f"(t0_s={t0!r}, speed_m_s={speed!r}); waypoints too close together"
            )

        zero_acc_jerk = [(2, np.zeros(2)), (3, np.zeros(2))]
        spline = make_interp_spline(
            knots, xy, k=_SPLINE_DEGREE, bc_type=(zero_acc_jerk, zero_acc_jerk)
        )
        derivs = [spline] + [spline.derivative(m) for m in range(1, _SPLINE_DEGREE + 1)]

        # Taylor coefficients of each polynomial piece about the interval
        # midpoint (evaluating at the midpoint avoids any ambiguity about which
        # side of a knot the spline evaluator picks, and keeps |s| small).
        mids = 0.5 * (knots[:-1] + knots[1:])
        vals = np.stack([d(mids) for d in derivs])  # (order, interval, axis)
        fact = np.array([math.factorial(m) for m in range(_SPLINE_DEGREE + 1)], dtype=float)
        coeffs = vals / fact[:, None, None]
        pieces = tuple(
            (
                float(mids[i]),
                tuple(float(v) for v in coeffs[:, i, 0]),
                tuple(float(v) for v in coeffs[:, i, 1]),
            )
            for i in range(len(mids))
        )
        knot_tuple = tuple(float(k) for k in knots)
        object.__setattr__(self, "knot_times_s", knot_tuple)
        object.__setattr__(self, "_breaks", knot_tuple[:-1])
        object.__setattr__(self, "_pieces", pieces)

        # End states for the straight continuation: exact waypoint positions,
        # velocities from the end polynomials.
        first, last = pieces[0], pieces[-1]
        _, dx0, _, _ = _poly_eval(first[1], knot_tuple[0] - first[0])
        _, dy0, _, _ = _poly_eval(first[2], knot_tuple[0] - first[0])
        _, dx1, _, _ = _poly_eval(last[1], knot_tuple[-1] - last[0])
        _, dy1, _, _ = _poly_eval(last[2], knot_tuple[-1] - last[0])
        object.__setattr__(self, "_start", (knot_tuple[0], pts[0][0], pts[0][1], dx0, dy0))
        object.__setattr__(self, "_end", (knot_tuple[-1], pts[-1][0], pts[-1][1], dx1, dy1))

    @property
    def t_end_s(self) -> float:
        """Time at which the track reaches the last waypoint, s."""
        return self.knot_times_s[-1]

    def sample(self, t: float) -> RefSample:
        """Return the reference at time ``t``.

        Parameters
        ----------
        t : float
            Time, s.  Before ``t0_s`` and after :attr:`t_end_s` the track is
            the straight-line continuation with the end velocity.

        Returns
        -------
        RefSample
            Position (m) and its first three time derivatives
            (m/s, m/s^2, m/s^3).
        """
        start = self._start
        end = self._end
        if t < start[0]:
            tk, xk, yk, vx, vy = start
        elif t > end[0]:
            tk, xk, yk, vx, vy = end
        else:
            i = bisect.bisect_right(self._breaks, t) - 1
            if i < 0:  # unreachable for t >= start, kept for safety
                i = 0
            mid, cx, cy = self._pieces[i]
            s = t - mid
            x, dx, ddx, dddx = _poly_eval(cx, s)
            y, dy, ddy, dddy = _poly_eval(cy, s)
            return RefSample(t, x, y, dx, dy, ddx, ddy, dddx, dddy)
        dt = t - tk
        return RefSample(t, xk + vx * dt, yk + vy * dt, vx, vy, 0.0, 0.0, 0.0, 0.0)


# ---------------------------------------------------------------------------
# Factory
# ---------------------------------------------------------------------------

_KINDS: Mapping[str, type] = MappingProxyType(
    {
        "line": Line,
        "sinusoid": Sinusoid,
        "circle": Circle,
        "waypoints": WaypointTrack,
    }
)


def make_trajectory(kind: str, **params: Any) -> Trajectory:
    """Build a trajectory from a kind name and keyword parameters.

    Intended for configuration files (TOML): ``waypoints_m`` may arrive as a
    list of ``[x, y]`` lists and is converted to a tuple of tuples.

    Parameters
    ----------
    kind : str
        One of ``"line"``, ``"sinusoid"``, ``"circle"``, ``"waypoints"``.
    **params
        Constructor fields of the chosen class (see :class:`Line`,
        :class:`Sinusoid`, :class:`Circle`, :class:`WaypointTrack`), in the
        units given by their suffixes.

    Returns
    -------
    Trajectory
        The constructed, validated trajectory.

    Raises
    ------
    ValueError
        ``"trajectory.kind: ..."`` for an unknown kind,
        ``"trajectory.<name>: unknown field"`` for an unknown parameter,
        ``"trajectory.<name>: missing required field"`` for a missing one, and
        the constructor's own messages for invalid values.
    """
    cls = _KINDS.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise ValueError(f"trajectory.kind: {kind!r} is not one of {', '.join(_KINDS)}")
    init_fields = [f for f in fields(cls) if f.init]
    known = {f.name for f in init_fields}
    for name in params:
        if name not in known:
            raise ValueError(
                f"trajectory.{name}: unknown field for kind {kind!r} "
                f"(expected one of {', '.join(sorted(known))})"
            )
    for f in init_fields:
        if f.name not in params and f.default is MISSING and f.default_factory is MISSING:
            raise ValueError(f"trajectory.{f.name}: missing required field for kind {kind!r}")
    if cls is WaypointTrack and "waypoints_m" in params:
        wps = params["waypoints_m"]
        if isinstance(wps, (list, tuple)):
            params = dict(params)
            params["waypoints_m"] = tuple(
                tuple(wp) if isinstance(wp, (list, tuple)) else wp for wp in wps
            )
    return cls(**params)
