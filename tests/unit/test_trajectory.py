"""Tests for shipbase.trajectory: analytic derivatives, paper values, waypoint spline."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.interpolate import make_interp_spline

from shipbase.trajectory import (
    Circle,
    Line,
    RefSample,
    Sinusoid,
    Trajectory,
    WaypointTrack,
    make_trajectory,
)

EPS = np.finfo(float).eps

# Five legs of unequal length with four turns of 45, 45, 63 and 72 deg: the
# course sweeps 225 deg in total.
TURNY_WAYPOINTS = (
    (0.0, 0.0),
    (200.0, 0.0),
    (300.0, 100.0),
    (300.0, 300.0),
    (100.0, 400.0),
    (0.0, 300.0),
)

CASES: dict[str, Trajectory] = {
    "line_paper": Line(),
    "line_general": Line(x0_m=5.0, y0_m=-3.0, vx_m_s=-2.0, vy_m_s=0.7),
    "sinusoid_paper": Sinusoid(),
    "sinusoid_general": Sinusoid(
        x0_m=10.0, vx_m_s=2.0, y0_m=-5.0, amplitude_m=30.0, omega_rad_s=0.2, phase_rad=0.4
    ),
    "circle_ccw": Circle(),
    "circle_cw": Circle(cx_m=50.0, cy_m=-20.0, radius_m=80.0, omega_rad_s=-0.1, phase_rad=1.0),
    "waypoints_2": WaypointTrack(((0.0, 0.0), (120.0, 50.0)), speed_m_s=4.0, t0_s=2.0),
    "waypoints_6": WaypointTrack(TURNY_WAYPOINTS, speed_m_s=5.0, t0_s=3.0),
}
WAYPOINT_CASES = ["waypoints_2", "waypoints_6"]

H_S = 1e-3  # finite-difference step, s


def _arr(traj: Trajectory, times: np.ndarray) -> np.ndarray:
    """Samples as an array of shape (len(times), 9) in RefSample field order."""
    return np.array([traj.sample(float(t)) for t in times], dtype=float)


def _times(name: str) -> np.ndarray:
    """Test times covering the interesting range of each trajectory, s."""
    traj = CASES[name]
    if isinstance(traj, WaypointTrack):
        k = np.asarray(traj.knot_times_s)
        t = np.concatenate([np.linspace(k[0] - 20.0, k[-1] + 20.0, 301), k, k + 0.37, k - 0.37])
        # The track is C4 inside and only C3 at its two ends (the 4th
        # derivative jumps there), so the jerk-from-acceleration difference
        # quotient is only O(h) accurate within h of an end; the ends are
        # covered by the continuity test instead.
        keep = (np.abs(t - k[0]) > 2 * H_S) & (np.abs(t - k[-1]) > 2 * H_S)
        return np.sort(t[keep])
    return np.linspace(-50.0, 500.0, 223)


# RefSample columns: position, velocity, acceleration, jerk for x and y.
ORDER_COLS = [(1, 2), (3, 4), (5, 6), (7, 8)]


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("order", [1, 2, 3], ids=["vel", "acc", "jerk"])
def test_derivative_matches_central_difference(name: str, order: int) -> None:
    traj = CASES[name]
    t = _times(name)
    plus, minus, mid = _arr(traj, t + H_S), _arr(traj, t - H_S), _arr(traj, t)
    lo = list(ORDER_COLS[order - 1])  # the function g being differenced
    hi = list(ORDER_COLS[order])  # its claimed derivative g'
    fd = (plus[:, lo] - minus[:, lo]) / (2.0 * H_S)
    # Central difference error = h^2 g'''(xi)/6 (truncation) + ~eps |g| / h
    # (rounding).  Every trajectory here has time scales of >= ~5 s (omega <=
    # 0.2 rad/s, waypoint legs 20-40 s), so |g'''| <= 6 |g'| max and the
    # truncation term is below h^2 = 1e-6 of the derivative's own scale;
    # rounding is bounded with a factor 50 margin on eps |g|max / h.
    scale_hi = np.max(np.abs(mid[:, hi]))
    scale_lo = np.max(np.abs(np.concatenate([plus[:, lo], minus[:, lo]])))
    atol = 1e-6 * scale_hi + 50.0 * EPS * scale_lo / H_S
    np.testing.assert_allclose(mid[:, hi], fd, rtol=0.0, atol=atol)


def test_fd_test_is_not_vacuous() -> None:
    """The curved cases have non-trivial jerk, so the jerk check means something."""
    for name in ("sinusoid_paper", "circle_ccw", "circle_cw", "waypoints_6"):
        s = _arr(CASES[name], _times(name))
        assert np.max(np.abs(s[:, 7:9])) > 1e-7, name


@pytest.mark.parametrize("t", [0.0, 1.0, 2.5, 37.0, 100.0, 733.25])
def test_paper_line_values(t: float) -> None:
    s = Line().sample(t)
    assert s == RefSample(t, 10.0 * t, t, 10.0, 1.0, 0.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("t", [0.0, 1.0, 2.5, 37.0, 100.0, 733.25])
def test_paper_sinusoid_values(t: float) -> None:
    s = Sinusoid().sample(t)
    assert (s.t, s.x, s.y) == (t, t, 100.0 * math.sin(0.03 * t))
    assert (s.dx, s.ddx, s.dddx) == (1.0, 0.0, 0.0)
    assert s.dy == pytest.approx(3.0 * math.cos(0.03 * t), rel=1e-14, abs=1e-14)
    assert s.ddy == pytest.approx(-0.09 * math.sin(0.03 * t), rel=1e-14, abs=1e-16)
    assert s.dddy == pytest.approx(-0.0027 * math.cos(0.03 * t), rel=1e-14, abs=1e-18)


def test_circle_geometry_and_direction() -> None:
    for c in (CASES["circle_ccw"], CASES["circle_cw"]):
        s = _arr(c, np.linspace(0.0, 400.0, 101))
        r = np.hypot(s[:, 1] - c.cx_m, s[:, 2] - c.cy_m)
        np.testing.assert_allclose(r, c.radius_m, rtol=1e-13)
        speed = np.hypot(s[:, 3], s[:, 4])
        np.testing.assert_allclose(speed, c.radius_m * abs(c.omega_rad_s), rtol=1e-13)
        # z-component of (p - c) x v has the sign of omega.
        cross = (s[:, 1] - c.cx_m) * s[:, 4] - (s[:, 2] - c.cy_m) * s[:, 3]
        assert np.all(np.sign(cross) == np.sign(c.omega_rad_s))


@pytest.mark.parametrize("name", WAYPOINT_CASES)
def test_waypoints_passed_at_knot_times(name: str) -> None:
    traj = CASES[name]
    assert isinstance(traj, WaypointTrack)
    assert len(traj.knot_times_s) == len(traj.waypoints_m)
    assert traj.knot_times_s[0] == traj.t0_s
    for tk, (wx, wy) in zip(traj.knot_times_s, traj.waypoints_m, strict=True):
        s = traj.sample(tk)
        assert abs(s.x - wx) <= 1e-9 and abs(s.y - wy) <= 1e-9, (tk, s, (wx, wy))


def test_knot_times_are_chord_length_over_speed() -> None:
    traj = CASES["waypoints_6"]
    p = np.asarray(TURNY_WAYPOINTS)
    chord = np.hypot(*np.diff(p, axis=0).T)
    expected = traj.t0_s + np.concatenate([[0.0], np.cumsum(chord)]) / traj.speed_m_s
    np.testing.assert_allclose(traj.knot_times_s, expected, rtol=1e-15, atol=1e-12)


@pytest.mark.parametrize("name", WAYPOINT_CASES)
def test_waypoint_track_is_c3_across_knots_and_ends(name: str) -> None:
    traj = CASES[name]
    delta = 1e-7  # s
    scale = np.max(np.abs(_arr(traj, _times(name))), axis=0)
    for tk in traj.knot_times_s:  # includes both ends
        left = np.asarray(traj.sample(tk - delta))[1:]
        right = np.asarray(traj.sample(tk + delta))[1:]
        # A genuinely continuous signal changes by ~2 delta |f'| = 2e-7 |f'|
        # over the gap; with time scales >= ~5 s that is < 1e-6 of the
        # signal's own scale, whereas a jump would be O(scale).  The 1e-9
        # floor covers orders that are identically ~0 (2-waypoint track).
        atol = 1e-6 * scale[1:] + 1e-9
        np.testing.assert_array_less(np.abs(left - right), atol, err_msg=f"t_knot={tk}")


@pytest.mark.parametrize("name", WAYPOINT_CASES)
def test_waypoint_end_conditions_and_linear_continuation(name: str) -> None:
    traj = CASES[name]
    t_a, t_b = traj.knot_times_s[0], traj.knot_times_s[-1]
    a, b = traj.sample(t_a), traj.sample(t_b)
    for s in (a, b):  # zero acceleration and jerk at both ends
        assert max(abs(s.ddx), abs(s.ddy), abs(s.dddx), abs(s.dddy)) < 1e-9
        assert math.hypot(s.dx, s.dy) > 0.5 * traj.speed_m_s
    for end, dt in ((a, -7.5), (a, -100.0), (b, 3.25), (b, 250.0)):
        s = traj.sample(end.t + dt)
        assert s.x == pytest.approx(end.x + end.dx * dt, abs=1e-9)
        assert s.y == pytest.approx(end.y + end.dy * dt, abs=1e-9)
        assert (s.dx, s.dy) == pytest.approx((end.dx, end.dy), abs=1e-12)
        assert (s.ddx, s.ddy, s.dddx, s.dddy) == (0.0, 0.0, 0.0, 0.0)


def test_two_waypoints_give_straight_constant_speed_segment() -> None:
    traj = CASES["waypoints_2"]
    (x0, y0), (x1, y1) = traj.waypoints_m
    t = np.linspace(traj.t0_s - 5.0, traj.knot_times_s[-1] + 5.0, 57)
    s = _arr(traj, t)
    u = (t - traj.t0_s) / (traj.knot_times_s[-1] - traj.t0_s)
    np.testing.assert_allclose(s[:, 1], x0 + u * (x1 - x0), atol=1e-9)
    np.testing.assert_allclose(s[:, 2], y0 + u * (y1 - y0), atol=1e-9)
    np.testing.assert_allclose(np.hypot(s[:, 3], s[:, 4]), traj.speed_m_s, rtol=1e-12)
    np.testing.assert_allclose(s[:, 5:9], 0.0, atol=1e-12)


def test_turny_track_speed_stays_near_nominal() -> None:
    traj = CASES["waypoints_6"]
    t = np.linspace(traj.knot_times_s[0], traj.knot_times_s[-1], 4001)
    s = _arr(traj, t)
    speed = np.hypot(s[:, 3], s[:, 4])
    v = traj.speed_m_s
    assert abs(speed.mean() - v) <= 0.2 * v
    assert 0.7 * v <= speed.min() and speed.max() <= 1.3 * v
    # Turns are real: the heading sweeps a large angle along the track.
    heading = np.unwrap(np.arctan2(s[:, 4], s[:, 3]))
    assert heading.max() - heading.min() > math.radians(200.0)
    # On the straight first leg (mid part, away from the first turn) the
    # speed is within 10 % of nominal.
    k = traj.knot_times_s
    leg = (t > k[0]) & (t < k[0] + 0.6 * (k[1] - k[0]))
    np.testing.assert_allclose(speed[leg], v, rtol=0.1)


def test_waypoint_track_matches_independent_scipy_spline() -> None:
    """Fast plain-float evaluation agrees with scipy's BSpline derivatives."""
    traj = CASES["waypoints_6"]
    bc = [(2, np.zeros(2)), (3, np.zeros(2))]
    spl = make_interp_spline(
        np.asarray(traj.knot_times_s), np.asarray(TURNY_WAYPOINTS), k=5, bc_type=(bc, bc)
    )
    t = np.linspace(traj.knot_times_s[0], traj.knot_times_s[-1], 397)
    s = _arr(traj, t)
    for order, cols in enumerate(ORDER_COLS):
        ref = spl(t, nu=order)
        tol = 1e-10 * max(1.0, float(np.max(np.abs(ref))))
        np.testing.assert_allclose(s[:, list(cols)], ref, rtol=0.0, atol=tol)


def test_factory_builds_each_kind() -> None:
    assert make_trajectory("line") == Line()
    assert make_trajectory("sinusoid", amplitude_m=50, omega_rad_s=0.1) == Sinusoid(
        amplitude_m=50.0, omega_rad_s=0.1
    )
    circle = make_trajectory("circle", radius_m=80.0, omega_rad_s=-0.1)
    assert circle == Circle(radius_m=80.0, omega_rad_s=-0.1)
    toml_like = [list(p) for p in TURNY_WAYPOINTS]  # list of [x, y] lists, as from TOML
    w = make_trajectory("waypoints", waypoints_m=toml_like, speed_m_s=5, t0_s=3)
    assert isinstance(w, WaypointTrack)
    assert w.waypoints_m == TURNY_WAYPOINTS and isinstance(w.waypoints_m[0], tuple)
    assert w == CASES["waypoints_6"] and hash(w) == hash(CASES["waypoints_6"])
    assert w.sample(50.0) == CASES["waypoints_6"].sample(50.0)


@pytest.mark.parametrize("name", list(CASES))
def test_protocol_frozen_and_float_output(name: str) -> None:
    traj = CASES[name]
    assert isinstance(traj, Trajectory)
    s = traj.sample(12.5)
    assert isinstance(s, RefSample) and all(type(v) is float for v in s)
    field_name = dataclasses.fields(traj)[0].name
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(traj, field_name, 1.0)


WP2 = [[0, 0], [10, 0]]

BAD = [
    ("line", {"x0_m": float("nan")}, "trajectory.x0_m: nan"),
    ("line", {"vx_m_s": float("inf")}, "trajectory.vx_m_s: inf"),
    ("line", {"y0_m": "1.0"}, "trajectory.y0_m: '1.0'"),
    ("line", {"vy_m_s": True}, "trajectory.vy_m_s: True"),
    ("sinusoid", {"amplitude_m": -1.0}, "trajectory.amplitude_m: -1.0 must be >= 0"),
    ("sinusoid", {"omega_rad_s": float("nan")}, "trajectory.omega_rad_s: nan"),
    ("sinusoid", {"phase_rad": None}, "trajectory.phase_rad: None"),
    ("circle", {"radius_m": 0.0}, "trajectory.radius_m: 0.0 must be > 0"),
    ("circle", {"radius_m": -5}, "trajectory.radius_m: -5.0 must be > 0"),
    ("circle", {"omega_rad_s": float("-inf")}, "trajectory.omega_rad_s: -inf"),
    ("circle", {"cy_m": float("nan")}, "trajectory.cy_m: nan"),
    ("waypoints", {"waypoints_m": WP2, "speed_m_s": -1.0}, "trajectory.speed_m_s: -1.0 must be > 0"),
    ("waypoints", {"waypoints_m": WP2, "speed_m_s": 0}, "trajectory.speed_m_s: 0.0 must be > 0"),
    ("waypoints", {"waypoints_m": WP2, "speed_m_s": 1.0, "t0_s": float("nan")}, "trajectory.t0_s"),
    ("waypoints", {"waypoints_m": [[0, 0]], "speed_m_s": 1.0}, "trajectory.waypoints_m: 1 waypoint"),
    ("waypoints", {"waypoints_m": [], "speed_m_s": 1.0}, "trajectory.waypoints_m: 0 waypoint"),
    (
        "waypoints",
        {"waypoints_m": [[0, 0], [5, 5], [5, 5]], "speed_m_s": 1.0},
        r"trajectory.waypoints_m\[2\]",
    ),
    (
        "waypoints",
        {"waypoints_m": [[0, 0], [float("nan"), 1]], "speed_m_s": 1.0},
        r"trajectory.waypoints_m\[1\]\[0\]",
    ),
    ("waypoints", {"waypoints_m": [[0, 0], [1, 1, 1]], "speed_m_s": 1.0}, r"trajectory.waypoints_m\[1\]"),
    ("waypoints", {"waypoints_m": 5, "speed_m_s": 1.0}, "trajectory.waypoints_m"),
    ("waypoints", {"waypoints_m": [[0, 0], [10, 0]]}, "trajectory.speed_m_s: missing required field"),
    ("line", {"bogus": 1.0}, "trajectory.bogus: unknown field"),
    ("circle", {"amplitude_m": 1.0}, "trajectory.amplitude_m: unknown field"),
]


@pytest.mark.parametrize(("kind", "params", "match"), BAD, ids=[b[2] for b in BAD])
def test_bad_inputs_raise_value_error_naming_field(kind: str, params: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_trajectory(kind, **params)


def test_unknown_kind_message() -> None:
    with pytest.raises(ValueError) as exc:
        make_trajectory("foo")
    assert str(exc.value) == "trajectory.kind: 'foo' is not one of line, sinusoid, circle, waypoints"


def test_direct_constructors_validate() -> None:
    with pytest.raises(ValueError, match="trajectory.radius_m: -1.0 must be > 0"):
        Circle(radius_m=-1.0)
    with pytest.raises(ValueError, match="trajectory.speed_m_s: -1.0 must be > 0"):
        WaypointTrack(((0.0, 0.0), (1.0, 0.0)), speed_m_s=-1.0)
    with pytest.raises(ValueError, match="trajectory.waypoints_m: 1 waypoint"):
        WaypointTrack(((0.0, 0.0),), speed_m_s=1.0)
    with pytest.raises(ValueError, match=r"trajectory.waypoints_m\[1\]"):
        WaypointTrack(((0.0, 0.0), (0.0, 0.0)), speed_m_s=1.0)
    # Non-consecutive repeats (a closed loop) are fine.
    loop = WaypointTrack(((0.0, 0.0), (100.0, 0.0), (100.0, 100.0), (0.0, 0.0)), speed_m_s=2.0)
    assert abs(loop.sample(loop.knot_times_s[-1]).x) <= 1e-9
