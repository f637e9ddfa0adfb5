"""``shiphil vessel-check`` against the fake ArduPilot boat (tests/fakeboat.py)
on a simulated clock, and its bad-input lines (the loopback run is
tests/integration/test_vessel_check_live.py)."""

from __future__ import annotations

import pytest

from autopilot.ports import MavlinkStateSource
from drivers.mav import mavlink2
from shipbase.clock import SimClock
from shipbase.config import load_scenario
from shiphil import cli
from shiphil.vessel_check import run_check

from conftest import scenario_path
from fakeboat import FakeBoat

SC = load_scenario(scenario_path("paper_line"))


def _check(profile="ardupilot", hil=None, seconds=4.0, **boat):
    h = SC.hil.model_copy(update={"command_profile": profile, **(hil or {})})
    clock = SimClock(500.0)
    b = FakeBoat(clock, h, **boat)
    src = MavlinkStateSource(b, h, clock, profile)
    return run_check(src, b, h, seconds, clock), b


def _row(report, what):
    (f,) = [f for f in report.findings if f.what == what]
    return f


def test_a_ready_boat_is_usable():
    r, b = _check(hil={"autopilot_system_id": 255})
    assert r.usable, r.text()
    assert _row(r, "vessel").found == "system 1: SURFACE_BOAT, autopilot ARDUPILOTMEGA"
    assert _row(r, "ATTITUDE").found.endswith("(needs 50 Hz)") and _row(r, "fix").found == "3D_FIX"
    assert _row(r, "SYSID_MYGCS").found == "SYSID_MYGCS = 255, ours 255"
    assert b.manual == []  # a preflight sends no command
    assert "usable: yes" in r.text()


def test_a_stock_rover_lists_what_is_wrong_and_the_parameters():
    r, _ = _check(armed=False, mode=4, answers=False, obey_streams=False)
    text = r.text()
    assert not r.usable
    assert _row(r, "armed and mode").found.startswith("disarmed, HOLD (ARDUPILOTMEGA SURFACE_BOAT): vessel disarmed")
    assert _row(r, "ATTITUDE").found == "1.0 Hz (needs 50 Hz)" and not _row(r, "ATTITUDE").ok
    assert "SYSID_MYGCS = 255, ours 245: MANUAL_CONTROL from us is ignored" in text
    for p in ("SYSID_MYGCS = 245 (MAV_GCS_SYSID in 4.7+)", "FS_GCS_ENABLE", "RC_OVERRIDE_TIME", "SRn_POSITION >= 50",
              "SRn_EXTRA1 >= 50", "SRn_EXT_STAT >= 10", "mode MANUAL"):
        assert p in text
    assert "did not answer SET_MESSAGE_INTERVAL" in text


def test_a_quadrotor_is_not_usable():
    r, _ = _check(mav_type=mavlink2.MAV_TYPE_QUADROTOR)
    assert not _row(r, "vessel").ok and "QUADROTOR" in _row(r, "vessel").found and not r.usable


def test_hil_profile_needs_no_sysid_or_mode():
    # (a vessel of its own kind: an ArduPilot one ignores the hil profile, below)
    r, b = _check(profile="hil", mode=4, autopilot=mavlink2.MAV_AUTOPILOT_GENERIC)
    assert r.usable, r.text()
    assert b.param_requests == [] and not any(f.what == "SYSID_MYGCS" for f in r.findings)


@pytest.mark.parametrize(("argv", "text"), [
    (["--profile", "px4"], "--profile: 'px4': unknown profile (ardupilot, hil)"),
    (["--seconds", "1"], "--seconds: '1': must be 3..600 s"),
    (["--seconds", "x"], "--seconds: 'x': not a number"),
])
def test_bad_input_is_one_line_and_exit_2(argv, text, capsys):
    assert cli.main(["vessel-check", "--connect", "udpin:127.0.0.1:9", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and text in err[0]


def test_bad_url_is_one_line_and_exit_2(capsys):
    assert cli.main(["vessel-check", "--connect", "udpin:nowhere"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "udpin:nowhere" in line


def test_the_profile_checked_is_the_scenarios_unless_replaced(tmp_path):
    """vessel-check --config SCENARIO checked the ardupilot profile whatever the scenario
    said, so an hil scenario's vessel came out "usable: NO" (SYSID_MYGCS). Now: the
    scenario's hil.command_profile; --profile replaces it; no --config, ardupilot."""
    from shiphil.vessel_check import checked_scenario
    from tests.conftest import scenario_copy

    hil = scenario_copy(tmp_path, "paper_line")  # hil.command_profile = "hil" (the default)
    (tmp_path / "ap").mkdir()
    ap = scenario_copy(tmp_path / "ap", "paper_line", '[hil]\ncommand_profile = "ardupilot"\n')
    assert checked_scenario(str(hil), None)[1].hil.command_profile == "hil"
    assert checked_scenario(str(ap), None)[1].hil.command_profile == "ardupilot"
    assert checked_scenario(str(hil), "ardupilot")[1].hil.command_profile == "ardupilot"
    assert checked_scenario(str(ap), "hil")[1].hil.command_profile == "hil"
    assert checked_scenario(None, None)[1].hil.command_profile == "ardupilot"
    assert checked_scenario(None, "hil")[1].hil.command_profile == "hil"


def test_the_hil_profile_against_an_ardupilot_boat_is_not_usable():
    """ArduPilot drives from MANUAL_CONTROL only (vessel-notes: handle_manual_control) and
    ignores HIL_ACTUATOR_CONTROLS: checked with --profile hil, a Rover was "usable: yes" and
    a run then moved nothing. The HEARTBEAT's autopilot says which it is."""
    r, _ = _check(profile="hil", mode=0)  # FakeBoat: an ArduPilot Rover, armed, MANUAL
    assert not r.usable and "ignores the hil command profile's HIL_ACTUATOR_CONTROLS" in _row(r, "command profile").found
    g, _ = _check(profile="hil", mode=4, autopilot=mavlink2.MAV_AUTOPILOT_GENERIC)
    assert g.usable and not any(f.what == "command profile" for f in g.findings), g.text()
