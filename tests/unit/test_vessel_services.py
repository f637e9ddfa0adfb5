"""The vessel as a ground station sees it, both vessel profiles, on a
simulated clock with a scripted link: a ground station's requests go in at
set times, and everything the vessel sends is parsed back by type, sequence
number and datagram.

"hil": SYS_STATUS, VFR_HUD, HOME_POSITION, STATUSTEXT, COMMAND_ACK for every
command, the parameter list, GPS_RAW_INT's quality fields from the sensor
profile; lockstep keeps its extras in the heartbeat's datagram.
"ardupilot-rover": Rover's streams and rates, arming and modes, MANUAL_CONTROL
from SYSID_MYGCS only, the override lapsing, the GCS failsafe.
"""

from __future__ import annotations

import math

import pytest

from drivers.mav import mavlink2 as M
from drivers.mav import new_mav, pack
from drivers.mavlink_codec import HilCommand, encode_hil_actuator_controls, encode_manual_control, parse_stream
from plant_emulator.emulator import Emulator
from shipbase.clock import SimClock
from shipbase.config import ConfigError, apply_cli_overrides, load_scenario, load_scenario_dotted

from conftest import scenario_path

SC = load_scenario(scenario_path("paper_line"))
VESSEL = (SC.hil.vessel_system_id, SC.hil.vessel_component_id)


class GcsLink:
    """The vessel's end of a link to a scripted ground station: ``script`` is
    a list of (time s, frame bytes) delivered when the simulated clock passes
    them; ``auto`` a callable(now, parsed msgs so far) -> frames (e.g. an
    autopilot answering each state)."""

    def __init__(self, clock: SimClock, script=(), auto=None):
        self.clock = clock
        self.mav = new_mav(*VESSEL)
        self.script = sorted(script, key=lambda x: x[0])
        self.auto = auto
        self.sent: list[tuple[float, bytes]] = []
        self.rx_frames = self.bad_frames = 0
        self._rx = new_mav(255, 0)
        self._tx = new_mav(255, 0)

    def send(self, frame: bytes) -> None:
        self.sent.append((self.clock.now(), bytes(frame)))

    def fileno(self):
        return None

    def poll(self, timeout_s: float = 0.0, spin_s: float = 0.0):
        self.clock.sleep(max(timeout_s, 1e-4))
        now = self.clock.now()
        data = []
        while self.script and self.script[0][0] <= now:
            data.append(self.script.pop(0)[1])
        if self.auto is not None:
            data += self.auto(now, self)
        msgs = []
        for d in data:
            m, _ = parse_stream(self._rx, d)
            msgs += m
        return msgs

    def stats(self):
        return {}

    def datagrams(self):
        """[(time, [msgs])] of everything the vessel sent, parsed."""
        p = new_mav(255, 0)
        out = []
        for t, d in self.sent:
            msgs, bad = parse_stream(p, d)
            assert bad == 0
            out.append((t, msgs))
        return out

    def msgs(self, mtype=None):
        return [m for _, ms in self.datagrams() for m in ms if mtype is None or m.get_type() == mtype]


def gcs(sysid=255, comp=190):
    return new_mav(sysid, comp)


def cmd(mav, command, *p, target=VESSEL):
    p = list(p) + [0.0] * (7 - len(p))
    return pack(mav, M.MAVLink_command_long_message(target[0], target[1], command, 0, *p))


def acks(link):
    return [(a.command, a.result) for a in link.msgs("COMMAND_ACK")]


def scenario(**hil):
    return apply_cli_overrides(SC, **hil) if hil else SC


def rover(**cfg):
    dotted = {f"hil.rover.{k}": v for k, v in cfg.items()}
    dotted["hil.vessel_profile"] = "ardupilot-rover"
    return load_scenario_dotted(scenario_path("paper_line"), dotted)


def run(sc, mode="realtime", duration=3.0, script=(), auto=None):
    clock = SimClock()
    link = GcsLink(clock, script, auto)
    emu = Emulator(sc, link, mode, clock=clock)
    emu.run(duration)
    return emu, link


# ---------------------------------------------------------------- "hil": what a ground station looks for
def test_hil_vessel_answers_a_ground_station():
    g = gcs()
    script = [
        (0.5, cmd(g, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)),
        (0.6, cmd(g, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 20000)),  # 50 Hz: published
        (0.7, cmd(g, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 5000)),  # 200 Hz: above it
        (0.8, cmd(g, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_BATTERY_STATUS, 1e6)),
        (0.9, cmd(g, M.MAV_CMD_NAV_TAKEOFF)),
        (1.0, cmd(g, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)),
        (1.1, cmd(g, M.MAV_CMD_COMPONENT_ARM_DISARM, 0)),
        (1.2, cmd(g, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)),
        (1.3, cmd(g, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)),
        (1.4, cmd(g, M.MAV_CMD_NAV_TAKEOFF, target=(7, 1))),  # another system's: no answer
        (1.5, pack(g, M.MAVLink_param_request_list_message(*VESSEL))),
        (2.0, pack(g, M.MAVLink_param_request_read_message(*VESSEL, b"SYSID_THISMAV", -1))),
        (2.1, pack(g, M.MAVLink_param_request_read_message(*VESSEL, b"", 2))),
        (2.2, pack(g, M.MAVLink_param_set_message(*VESSEL, b"HIL_WATCHDOG", 9.0, M.MAV_PARAM_TYPE_REAL32))),
        (2.3, pack(g, M.MAVLink_param_request_read_message(*VESSEL, b"NO_SUCH", -1))),
    ]
    emu, link = run(SC, script=script)
    A = M
    assert acks(link) == [
        (A.MAV_CMD_REQUEST_MESSAGE, A.MAV_RESULT_ACCEPTED),
        (A.MAV_CMD_SET_MESSAGE_INTERVAL, A.MAV_RESULT_ACCEPTED),
        (A.MAV_CMD_SET_MESSAGE_INTERVAL, A.MAV_RESULT_DENIED),
        (A.MAV_CMD_SET_MESSAGE_INTERVAL, A.MAV_RESULT_UNSUPPORTED),
        (A.MAV_CMD_NAV_TAKEOFF, A.MAV_RESULT_UNSUPPORTED),
        (A.MAV_CMD_COMPONENT_ARM_DISARM, A.MAV_RESULT_ACCEPTED),
        (A.MAV_CMD_COMPONENT_ARM_DISARM, A.MAV_RESULT_UNSUPPORTED),
        (A.MAV_CMD_DO_SET_MODE, A.MAV_RESULT_UNSUPPORTED),
        (A.MAV_CMD_REQUEST_MESSAGE, A.MAV_RESULT_ACCEPTED),
    ]
    ack0 = link.msgs("COMMAND_ACK")[0]
    assert (ack0.target_system, ack0.target_component) == (255, 190)
    (av,) = link.msgs("AUTOPILOT_VERSION")
    caps = av.capabilities
    assert caps & A.MAV_PROTOCOL_CAPABILITY_MAVLINK2 and caps & A.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    assert not caps & (A.MAV_PROTOCOL_CAPABILITY_MISSION_INT | A.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                       | A.MAV_PROTOCOL_CAPABILITY_FTP | A.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
    # the parameter list: every index once, the count right; then by name, by index, the unchanged set
    pv = link.msgs("PARAM_VALUE")
    n = pv[0].param_count
    listing = pv[:n]
    assert sorted(p.param_index for p in listing) == list(range(n)) and all(p.param_count == n for p in listing)
    by_name = {p.param_id: p for p in listing}
    assert by_name["SYSID_THISMAV"].param_value == SC.hil.vessel_system_id
    assert by_name["SYSID_THISMAV"].param_type == M.MAV_PARAM_TYPE_INT16
    assert by_name["HIL_WATCHDOG"].param_value == pytest.approx(SC.hil.watchdog_s)
    rest = pv[n:]
    assert [p.param_id for p in rest] == ["SYSID_THISMAV", listing[2].param_id, "HIL_WATCHDOG"]
    assert rest[2].param_value == pytest.approx(SC.hil.watchdog_s)  # read-only: unchanged
    assert any("read-only" in s.text for s in link.msgs("STATUSTEXT"))
    # home at the configured origin
    home = link.msgs("HOME_POSITION")
    assert home and home[0].latitude == round(SC.hil.origin_lat_deg * 1e7)
    assert home[0].longitude == round(SC.hil.origin_lon_deg * 1e7)


def test_hil_heartbeat_status_and_hud():
    emu, link = run(SC, duration=5.0)
    hb = link.msgs("HEARTBEAT")
    assert len(hb) == 5
    h = hb[0]
    assert (h.type, h.autopilot, h.custom_mode, h.system_status) == (
        M.MAV_TYPE_SURFACE_BOAT, M.MAV_AUTOPILOT_GENERIC, 0, M.MAV_STATE_ACTIVE)
    assert h.base_mode == M.MAV_MODE_FLAG_HIL_ENABLED | M.MAV_MODE_FLAG_SAFETY_ARMED | M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    ss = link.msgs("SYS_STATUS")
    assert len(ss) == 5
    for bit in (M.MAV_SYS_STATUS_SENSOR_GPS, M.MAV_SYS_STATUS_SENSOR_3D_GYRO, M.MAV_SYS_STATUS_PREARM_CHECK):
        assert ss[-1].onboard_control_sensors_present & bit and ss[-1].onboard_control_sensors_health & bit
    assert not ss[-1].onboard_control_sensors_present & M.MAV_SYS_STATUS_SENSOR_3D_MAG  # no magnetometer
    # no fence, and none breached: the health bit set as ArduPilot sets it (MAVProxy reads 0 as a breach)
    assert ss[-1].onboard_control_sensors_health & M.MAV_SYS_STATUS_GEOFENCE
    assert not ss[-1].onboard_control_sensors_present & M.MAV_SYS_STATUS_GEOFENCE
    assert (ss[-1].voltage_battery, ss[-1].current_battery, ss[-1].battery_remaining) == (65535, -1, -1)
    assert 0 <= ss[-1].load <= 1000
    assert 18 <= len(link.msgs("VFR_HUD")) <= 21  # 4 Hz
    assert len(link.msgs("HOME_POSITION")) == 1  # 0.2 Hz
    # every frame one more than the one before, extras included
    seqs = [m.get_seq() for m in link.msgs()]
    assert all((b - a) % 256 == 1 for a, b in zip(seqs, seqs[1:]))


@pytest.mark.parametrize("profile,fix,sats,eph", [("rtk-ins", M.GPS_FIX_TYPE_RTK_FIXED, 24, 60),
                                                   ("standalone-gnss", M.GPS_FIX_TYPE_3D_FIX, 14, 90),
                                                   ("none", M.GPS_FIX_TYPE_3D_FIX, 24, 60)])
def test_gps_raw_int_reports_the_sensor_profile(profile, fix, sats, eph):
    from shipbase.sensor_profiles import get_profile

    p = get_profile(profile)
    emu, link = run(scenario(sensors=profile), duration=0.5)
    g = link.msgs("GPS_RAW_INT")[-1]
    assert (g.fix_type, g.satellites_visible, g.eph) == (fix, sats, eph)
    assert g.epv > g.eph and g.epv != 65535
    assert g.h_acc == max(1, round(p.h_acc_m * 1000)) and g.v_acc >= g.h_acc
    assert g.vel_acc == max(1, round(p.vel_sigma_m_s * 1000))
    assert g.hdg_acc == max(1, round(math.degrees(p.heading_sigma_rad) * 1e5))


def test_watchdog_event_goes_out_as_statustext():
    mav = new_mav(SC.hil.autopilot_system_id, SC.hil.autopilot_component_id)
    script = [(0.02 * i, encode_hil_actuator_controls(mav, HilCommand(int(0.02 * i * 1e6), 0.5, 0.0)))
              for i in range(1, 50)]
    emu, link = run(SC, duration=3.0, script=script)
    assert emu.watchdog_events == 1
    texts = [(s.severity, s.text) for s in link.msgs("STATUSTEXT")]
    assert any(sev == M.MAV_SEVERITY_WARNING and "watchdog" in t for sev, t in texts)
    long = [s for s in link.msgs("STATUSTEXT") if s.id != 0]  # the watchdog's text is over 50 characters
    assert long and [s.chunk_seq for s in long] == list(range(len(long)))
    assert "".join(s.text for s in long).startswith("watchdog: no valid command")


def test_lockstep_keeps_the_extras_with_the_heartbeat():
    """No extra frame between a state and its answer: every datagram that
    holds a state holds nothing else, and the extras and answers ride in the
    heartbeat's; the lockstep flag goes on the command."""
    mav = new_mav(SC.hil.autopilot_system_id, SC.hil.autopilot_component_id)
    g = gcs()
    asked = [False]

    def auto(now, link):
        out = []
        for _, d in link.sent[auto.n:]:
            msgs, _ = parse_stream(auto.p, d)
            for m in msgs:
                if m.get_type() == "LOCAL_POSITION_NED":
                    out.append(encode_hil_actuator_controls(
                        mav, HilCommand(m.time_boot_ms * 1000, 0.2, 0.0), flags=M.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP))
                    if m.time_boot_ms >= 500 and not asked[0]:
                        asked[0] = True
                        out.append(pack(g, M.MAVLink_param_request_list_message(*VESSEL)))
        auto.n = len(link.sent)
        return out

    auto.n, auto.p = 0, new_mav(255, 0)
    emu, link = run(SC, mode="lockstep", duration=3.0, auto=auto)
    assert emu.commands_ok == 150
    state = {"GLOBAL_POSITION_INT", "ATTITUDE", "LOCAL_POSITION_NED", "HIGHRES_IMU", "GPS_RAW_INT"}
    extras = set()
    for _, msgs in link.datagrams():
        types = {m.get_type() for m in msgs}
        if types & state:  # the step's heartbeat leads its state: re-sent with it (README "Impairment")
            assert types <= state | {"HEARTBEAT", "SYSTEM_TIME"}
        else:
            extras |= types
    assert {"SYS_STATUS", "VFR_HUD", "HOME_POSITION", "PARAM_VALUE"} <= extras
    assert len(link.msgs("PARAM_VALUE")) == link.msgs("PARAM_VALUE")[0].param_count


def test_hil_actuator_controls_carries_the_lockstep_flag():
    from drivers.mavlink_codec import parse_stream as ps

    f = encode_hil_actuator_controls(new_mav(245, 191), HilCommand(1000, 0.1, 0.2),
                                     flags=M.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP)
    (m,), _ = ps(new_mav(1, 1), f)
    assert m.flags == M.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP
    (m0,), _ = ps(new_mav(1, 1), encode_hil_actuator_controls(new_mav(245, 191), HilCommand(1000, 0.1, 0.2)))
    assert m0.flags == 0


# ---------------------------------------------------------------- "ardupilot-rover"
def _per_type_times(link):
    out: dict[str, list[float]] = {}
    for t, msgs in link.datagrams():
        assert len(msgs) == 1  # every message its own datagram
        out.setdefault(msgs[0].get_type(), []).append(t)
    return out


def test_rover_streams_at_rovers_default_rates_each_stamped_when_sent():
    emu, link = run(rover(), duration=5.0)
    times = _per_type_times(link)
    for name in ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE", "VFR_HUD", "GPS_RAW_INT",
                 "SYS_STATUS", "SYSTEM_TIME", "HEARTBEAT"):
        assert len(times[name]) == 5, name  # 1 Hz each (SRn_ defaults)
    assert "HIGHRES_IMU" not in times and "HOME_POSITION" not in times  # only when asked
    stamps = [(m.get_type(), m.time_boot_ms) for m in link.msgs() if m.get_type() in
              ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE")]
    assert len({s for _, s in stamps}) == len(stamps)  # no two share a stamp at the defaults
    for m, (t, _) in zip(link.msgs(), link.datagrams()):
        if hasattr(m, "time_boot_ms") and m.get_type() != "SYSTEM_TIME":
            assert abs(m.time_boot_ms - t * 1000) <= 1  # the vessel's millis when it was sent
    hb = link.msgs("HEARTBEAT")[0]
    assert (hb.autopilot, hb.custom_mode, hb.system_status) == (M.MAV_AUTOPILOT_ARDUPILOTMEGA, 4, M.MAV_STATE_STANDBY)
    assert hb.base_mode == M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED  # disarmed, HOLD


def test_rover_honours_rate_requests():
    g = gcs()
    script = [
        (1.0, cmd(g, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 1e5)),  # 10 Hz
        (1.0, cmd(g, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HIGHRES_IMU, 2e5)),  # 5 Hz
        (1.0, cmd(g, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_VFR_HUD, -1)),  # stop
        (1.0, cmd(g, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_BATTERY_STATUS, 1e6)),
        (1.0, pack(g, M.MAVLink_request_data_stream_message(*VESSEL, M.MAV_DATA_STREAM_POSITION, 5, 1))),
        (1.0, pack(g, M.MAVLink_request_data_stream_message(*VESSEL, M.MAV_DATA_STREAM_EXTRA3, 0, 0))),
        (3.0, pack(g, M.MAVLink_param_request_read_message(*VESSEL, b"SR0_POSITION", -1))),
    ]
    emu, link = run(rover(), duration=5.02, script=script)
    assert acks(link) == [(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_RESULT_ACCEPTED)] * 3 + [
        (M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_RESULT_FAILED)]
    times = _per_type_times(link)

    def after(name):
        return [t for t in times.get(name, []) if 1.05 <= t < 5.0]

    assert len(after("ATTITUDE")) == pytest.approx(40, abs=1)
    assert len(after("HIGHRES_IMU")) == pytest.approx(20, abs=1)
    assert len(after("GLOBAL_POSITION_INT")) == pytest.approx(20, abs=1)
    assert len(after("LOCAL_POSITION_NED")) == pytest.approx(20, abs=1)
    assert after("VFR_HUD") == [] and after("SYSTEM_TIME") == []
    assert [p.param_value for p in link.msgs("PARAM_VALUE")] == [5.0]  # the rate in effect


def test_rover_arming_modes_and_manual_control():
    g, ap = gcs(255), gcs(245)
    mc = lambda m, th, st, target=VESSEL[0]: encode_manual_control(m, target, th, st)  # noqa: E731
    script = [(0.1 + 0.05 * i, mc(g, 0.5, -0.25)) for i in range(100)]  # 0.1 .. 5.05 s from the GCS
    script += [(0.1 + 0.05 * i, mc(ap, 0.9, 0.9)) for i in range(100)]  # another system: ignored
    script += [(0.12 + 0.05 * i, mc(g, 0.9, 0.9, target=9)) for i in range(100)]  # another target: ignored
    script += [
        (1.0, cmd(g, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)),
        (2.0, cmd(g, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0)),  # MANUAL
        (3.0, cmd(g, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 10)),  # AUTO: not emulated
        (4.0, cmd(g, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)),  # HOLD
        (4.5, cmd(g, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 1)),  # ACRO
    ]
    emu, link = run(rover(), duration=9.0, script=script)
    assert acks(link) == [(M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_RESULT_ACCEPTED),
                          (M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_ACCEPTED),
                          (M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_UNSUPPORTED),
                          (M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_ACCEPTED),
                          (M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_ACCEPTED)]
    h = emu.history()
    t = h["stamp_us"] / 1e6

    def applied(lo, hi):
        sel = (t > lo) & (t < hi)
        return set(zip(h["cmd_thrust"][sel], h["cmd_steer"][sel]))

    assert applied(0.0, 2.0) == {(0.0, 0.0)}  # disarmed, then armed in HOLD
    assert applied(2.05, 3.95) == {(0.5, -0.25)}  # armed in MANUAL: z throttle, y steering; the others ignored
    assert applied(4.05, 4.5) == {(0.0, 0.0)}  # HOLD holds
    assert applied(4.55, 5.05) == {(0.5, -0.25)}  # ACRO takes pilot input
    lapse = t[(t > 5.1) & (h["watchdog"] > 0.5)][0]  # no MANUAL_CONTROL after 5.05 s: RC_OVERRIDE_TIME 3 s
    assert lapse == pytest.approx(5.05 + 3.0, abs=0.05)
    assert applied(8.1, 9.0) == {(0.0, 0.0)} and emu.watchdog_events == 1
    assert set(h["vessel_armed"][t > 1.05]) == {1.0}
    assert emu.commands.ignored == 200
    modes = [(m.custom_mode, m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, m.system_status)
             for m in link.msgs("HEARTBEAT")]
    assert modes[0] == (4, 0, M.MAV_STATE_STANDBY) and modes[2] == (0, M.MAV_MODE_FLAG_SAFETY_ARMED, M.MAV_STATE_ACTIVE)
    assert modes[4][0] == 4 and modes[5][0] == 1


def test_rover_gcs_failsafe_holds():
    g = gcs(255)
    hb = lambda: pack(g, M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))  # noqa: E731
    script = [(0.5 * i, hb()) for i in range(1, 5)]  # heartbeats until 2 s, then silence
    emu, link = run(rover(fs_gcs_enable=1, start_armed=True, start_mode="MANUAL", fs_gcs_timeout_s=1.0),
                    duration=4.5, script=script)
    h = emu.history()
    t = h["stamp_us"] / 1e6
    first_hold = t[h["vessel_mode"] == 4][0]
    assert first_hold == pytest.approx(3.0, abs=0.05)
    assert any("Failsafe" in s.text for s in link.msgs("STATUSTEXT"))
    assert link.msgs("HEARTBEAT")[-1].system_status == M.MAV_STATE_CRITICAL


def test_rover_parameters_name_what_the_user_sets():
    g = gcs()
    emu, link = run(rover(sysid_mygcs=245), duration=1.0,
                    script=[(0.2, pack(g, M.MAVLink_param_request_list_message(*VESSEL)))])
    params = {p.param_id: p.param_value for p in link.msgs("PARAM_VALUE")}
    assert params["SYSID_MYGCS"] == 245 and params["RC_OVERRIDE_TIME"] == 3.0 and params["FS_GCS_ENABLE"] == 0
    assert params["SR0_POSITION"] == params["SR0_EXTRA1"] == params["SR0_EXT_STAT"] == 1


# ---------------------------------------------------------------- bad input
def test_unknown_vessel_profile_and_bad_rover_values_are_one_line():
    for dotted, word in [({"hil.vessel_profile": "px4"}, "hil.vessel_profile: 'px4'"),
                         ({"hil.rover.rc_override_time_s": -0.5}, "hil.rover.rc_override_time_s"),
                         ({"hil.rover.start_mode": "AUTO"}, "hil.rover.start_mode")]:
        with pytest.raises(ConfigError) as ei:
            load_scenario_dotted(scenario_path("paper_line"), dotted)
        assert word in str(ei.value) and "\n" not in str(ei.value)


@pytest.mark.parametrize("argv,word", [(["--vessel-profile", "px4"], "'px4' is not a vessel profile"),
                                       (["--vessel-profile", "ardupilot-rover", "--mode", "lockstep"],
                                        "real time only")])
def test_emulator_refuses_a_bad_profile_with_exit_2(argv, word, capsys):
    from shiphil import emulator_app

    rc = emulator_app.main(["--config", str(scenario_path("paper_line")), "--connect", "udpout:127.0.0.1:9", *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and word in err[0] and "--vessel-profile" in err[0]
