"""A resumed mission keeps its frame (shiphil/mission_file.py, autopilot/supervisor.py).

The vessel's flat local frame and our tangent plane part with the distance from the
origin (d^3 / 2R^2 for a point on the surface: 1.4 m at 48 km, 13 m at 100 km). The
offset between them is taken once, at the mission's first fix; a restarted autopilot
that took it again from the fix where the ship is then was off by the difference (the
3-hour lockstep soak: 13.4 m after its restart at t = 10200 s, 102 km out). So the
frame goes in the mission file and a resumed mission takes it from there."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import pytest

from autopilot.supervisor import VesselSupervisor
from drivers.geodesy import LocalTangentPlane
from shipbase.config import load_scenario
from shipbase.errors import UsageError
from shiphil import mission_file
from tests.conftest import scenario_path

SC = load_scenario(scenario_path("paper_line"))


def _est(plane, n, e, x, y, stamp=1_000_000):
    """A sample whose fix is at (n, e) of ``plane`` and whose local position is (x, y)."""
    lat, lon, _ = plane.ned_to_geodetic(n, e, 0.0)
    return SimpleNamespace(fix_ok=True, lat_deg=lat, lon_deg=lon, x_m=x, y_m=y, psi_rad=0.0, u_m_s=0.0,
                           v_m_s=0.0, global_time_usec=stamp, pos_stamp_usec=stamp, fix_rx_s=0.0, pos_rx_s=0.0)


def test_the_frame_is_taken_once_and_handed_over():
    h = SC.hil
    plane = LocalTangentPlane(h.origin_lat_deg, h.origin_lon_deg, h.origin_alt_m)
    sup = VesselSupervisor(h)
    seen = []
    sup.on_frame = lambda off, origin: seen.append((off, origin))
    # the vessel's local frame 3 m north and 4 m west of ours
    assert sup.frame(_est(plane, 103.0, 46.0, 100.0, 50.0)) == pytest.approx((103.0, 46.0), abs=0.02)
    assert len(seen) == 1 and seen[0][0] == pytest.approx((3.0, -4.0), abs=0.02)
    assert seen[0][1] == (h.origin_lat_deg, h.origin_lon_deg, h.origin_alt_m)
    # later samples use it as it is: a fix elsewhere moves nothing, and no second call
    assert sup.frame(_est(plane, 5000.0, 5000.0, 1000.0, 2000.0)) == pytest.approx((1003.0, 1996.0), abs=0.02)
    assert len(seen) == 1


def test_a_resumed_frame_is_the_missions_not_one_taken_again_far_out():
    h = SC.hil
    plane = LocalTangentPlane(h.origin_lat_deg, h.origin_lon_deg, h.origin_alt_m)
    off, origin = (3.0, -4.0), (h.origin_lat_deg, h.origin_lon_deg, h.origin_alt_m)
    # the fix of a ship 100 km out, on the sea (its tangent-plane point brought down to the
    # surface), while the vessel's local frame says (1e5, 1e4) - offset
    lat, lon, _ = plane.ned_to_geodetic(1e5, 1e4, 0.0)
    n, e, _ = plane.geodetic_to_ned(lat, lon, 0.0)
    part = math.hypot(n - 1e5, e - 1e4)
    assert part > 10.0  # what taking the offset again out there would be off by
    est = SimpleNamespace(**{**vars(_est(plane, 0.0, 0.0, 0.0, 0.0)), "lat_deg": lat, "lon_deg": lon,
                             "x_m": 1e5 - off[0], "y_m": 1e4 - off[1]})
    again = VesselSupervisor(h)
    xy_again = again.frame(est)
    resumed = VesselSupervisor(h)
    resumed.resume_frame(off, origin)
    assert resumed.frame(est) == pytest.approx((1e5, 1e4), abs=1e-9)
    assert math.hypot(xy_again[0] - 1e5, xy_again[1] - 1e4) > 10.0


def test_mission_file_keeps_the_frame(tmp_path):
    p = tmp_path / "m.json"
    mission_file.write(p, SC, 123)
    assert mission_file.frame_of(str(p), 123) is None  # not known yet
    mission_file.write(p, SC, 123, frame=((3.0, -4.0), (24.588, 118.097, 0.0)))
    assert mission_file.frame_of(str(p), 123) == ((3.0, -4.0), (24.588, 118.097, 0.0))
    assert mission_file.frame_of(str(p), 124) is None  # another mission's
    assert mission_file.frame_of(None, 123) is None
    d = json.loads(p.read_text())
    d["frame"] = {"offset_m": [1.0], "origin": [24.0, 118.0, 0.0]}
    p.write_text(json.dumps(d))
    with pytest.raises(UsageError, match=r"m\.json: not a mission file \(frame .* is not an offset"):
        mission_file.read(p)
