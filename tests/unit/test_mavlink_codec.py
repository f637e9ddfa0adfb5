"""Tests for drivers.mavlink_codec (bytes only, no sockets).

Tolerances used for the state round trip (encode_state -> parse_stream -> StateAssembler):
  * x, y, r: carried as float32 -> relative rounding error <= 2**-24 ~ 6e-8; asserted rel 1e-7
    (tighter than the 1e-5 asked for).  Note the absolute resolution of float32 positions
    degrades with distance from the local origin (~1 mm at 10 km, ~8 mm at 100 km).
  * psi: float32 yaw in [-pi, pi] -> half-ulp <= 1.2e-7 rad; asserted 2e-7 rad, wrap-aware.
  * u, v: float32 NED velocity (rel 6e-8 per component) rotated back with the float32
    yaw (<= 1.2e-7 rad) -> |error| <= ~2e-7 * speed; asserted 1e-6 * speed + 1e-9 m/s.
  * lat, lon: degE7 integers -> <= 0.5e-7 deg; asserted 1e-7 deg.
  * heading as GLOBAL_POSITION_INT.hdg (cdeg): <= 0.005 deg; asserted 0.01 deg.
"""

from __future__ import annotations

import math
import os
import random
import re
import struct
from pathlib import Path

import pytest

from drivers.mav import FramePacker, mavlink2, new_mav, pack, reset_parser
from drivers.mavlink_codec import (
    HilCommand,
    StateAssembler,
    StateEstimate,
    VesselState,
    decode_hil_actuator_controls,
    decode_manual_control,
    denormalise,
    encode_gps,
    encode_heartbeat,
    encode_hil_actuator_controls,
    encode_manual_control,
    encode_state,
    encode_system_time,
    hdg_cdeg,
    normalise,
    parse_stream,
    wrap_pi,
)

ROOT = Path(__file__).resolve().parents[2]
THRUST_LO, THRUST_HI = -1.5e5, 3e5


def make_state(**kw) -> VesselState:
    base = dict(
        time_usec=12_345_678,
        lat_deg=63.4305,
        lon_deg=10.3951,
        alt_m=0.0,
        x_m=1234.5,
        y_m=-567.8,
        psi_rad=0.7,
        u_m_s=5.0,
        v_m_s=0.3,
        r_rad_s=0.02,
        ax_m_s2=0.1,
        ay_m_s2=-0.05,
        fix_type=3,
        h_acc_m=1.5,
    )
    base.update(kw)
    return VesselState(**base)


def random_state(rng: random.Random, time_usec: int | None = None) -> VesselState:
    return VesselState(
        time_usec=rng.randrange(0, 4_000_000_000_000) if time_usec is None else time_usec,
        lat_deg=rng.uniform(-89.9, 89.9),
        lon_deg=rng.uniform(-179.99, 179.99),
        alt_m=rng.uniform(-5.0, 5.0),
        x_m=rng.uniform(-5e4, 5e4),
        y_m=rng.uniform(-5e4, 5e4),
        psi_rad=rng.uniform(-4 * math.pi, 4 * math.pi),
        u_m_s=rng.uniform(-3.0, 15.0),
        v_m_s=rng.uniform(-2.0, 2.0),
        r_rad_s=rng.uniform(-0.5, 0.5),
        ax_m_s2=rng.uniform(-1.0, 1.0),
        ay_m_s2=rng.uniform(-1.0, 1.0),
        fix_type=rng.choice([0, 1, 2, 3, 4, 6]),
        h_acc_m=rng.uniform(0.0, 10.0),
    )


@pytest.fixture
def tx():
    return new_mav(1, 1)


@pytest.fixture
def rx():
    return new_mav(255, 190)


def roundtrip_estimates(tx, rx, st: VesselState, with_gps: bool = True) -> list[StateEstimate]:
    # GPS_RAW_INT first: lat/lon/fix must precede the pair that completes the sample
    frames = ([encode_gps(tx, st)] if with_gps else []) + encode_state(tx, st)
    msgs, n_bad = parse_stream(rx, b"".join(frames))
    assert n_bad == 0
    return StateAssembler().feed_all(msgs)


def crafted(tx, rx, *msgs) -> list:
    """Pack hand-made messages (bypassing the encoders' checks) and parse them back."""
    out, n_bad = parse_stream(rx, b"".join(pack(tx, m) for m in msgs))
    assert n_bad == 0 and len(out) == len(msgs)
    return out


# ---------------------------------------------------------------- mav.py
def test_mav_module_sets_global_state():
    assert os.environ["MAVLINK20"] == "1"
    assert os.environ["MAVLINK_DIALECT"] == "common"
    assert mavlink2.__name__ == "pymavlink.dialects.v20.common"
    assert not mavlink2.MAVLINK_IGNORE_CRC
    m = new_mav(7, 8)
    assert m.robust_parsing and m.file is None and (m.srcSystem, m.srcComponent) == (7, 8)
    with pytest.raises(ValueError):
        new_mav(256, 1)


def test_pymavlink_is_imported_only_by_drivers_mav():
    pat = re.compile(r"^\s*(import\s+pymavlink|from\s+pymavlink)", re.M)
    offenders = []
    for pkg in ("autopilot", "plant_emulator", "drivers", "shiphil"):
        for f in (ROOT / pkg).rglob("*.py"):
            if f != ROOT / "drivers" / "mav.py" and pat.search(f.read_text(errors="replace")):
                offenders.append(str(f.relative_to(ROOT)))
    assert offenders == []


def test_pack_advances_sequence(tx, rx):
    a = encode_heartbeat(tx, mavlink2.MAV_TYPE_SURFACE_BOAT, mavlink2.MAV_AUTOPILOT_GENERIC)
    b = encode_system_time(tx, 1_700_000_000_000_000, 42)
    (hb, stime), n_bad = parse_stream(rx, a + b)
    assert n_bad == 0
    assert hb.get_type() == "HEARTBEAT" and hb.type == mavlink2.MAV_TYPE_SURFACE_BOAT
    assert stime.time_unix_usec == 1_700_000_000_000_000 and stime.time_boot_ms == 42
    assert stime.get_seq() == (hb.get_seq() + 1) % 256
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert a[0] == mavlink2.PROTOCOL_MARKER_V2


# ---------------------------------------------------------------- FramePacker: byte identity with pymavlink
_INT_RANGE = {"int8_t": 8, "uint8_t": 8, "int16_t": 16, "uint16_t": 16, "int32_t": 32, "uint32_t": 32,
              "int64_t": 64, "uint64_t": 64}  # fmt: skip


def _random_fields(rng: random.Random, cls, zero: bool = False) -> list:
    """Values for every field of ``cls`` (in the order its constructor takes them):
    extremes, NaN/inf, random; all zero with ``zero`` (the payload then trims to one byte)."""
    types = dict(zip(cls.fieldnames, cls.fieldtypes))
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))

    def one(t):
        if zero:
            return 0.0 if t in ("float", "double") else 0
        if t in ("float", "double"):
            return rng.choice((0.0, -0.0, math.nan, math.inf, -math.inf, 3.4e38, rng.uniform(-1e6, 1e6)))
        bits = _INT_RANGE[t]
        lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if t[0] == "i" else (0, (1 << bits) - 1)
        return rng.choice((0, lo, hi, rng.randint(lo, hi)))

    out = []
    for name in cls.fieldnames:
        t, n = types[name], lengths[name]
        if t == "char":
            out.append(b"" if zero else bytes(rng.randrange(1, 128) for _ in range(rng.randint(0, max(n, 1)))))
        elif n:
            out.append([one(t) for _ in range(n)])
        else:
            out.append(one(t))
    return out


def test_frame_packer_is_byte_identical_to_pymavlink_for_every_message_type():
    rng = random.Random(11)
    ours, theirs = new_mav(7, 9), new_mav(7, 9)
    for cls in mavlink2.mavlink_map.values():
        packer = FramePacker(cls)
        for k in range(40):
            fields = _random_fields(rng, cls, zero=k == 0)
            assert packer(ours, *fields) == pack(theirs, cls(*fields)), cls.__name__
    assert (ours.seq, ours.total_packets_sent, ours.total_bytes_sent) == (
        theirs.seq, theirs.total_packets_sent, theirs.total_bytes_sent)  # fmt: skip


def test_pack_wire_is_byte_identical_to_pymavlink_for_every_message_type():
    """The encoders' path (values in the payload's order, one struct with the
    header) gives pymavlink's bytes, trailing-zero truncation included; a
    signing link's frames too (they go through pymavlink)."""
    rng = random.Random(12)
    ours, theirs = new_mav(7, 9), new_mav(7, 9)
    signing = [new_mav(7, 9), new_mav(7, 9)]
    for m in signing:
        m.signing.secret_key, m.signing.sign_outgoing, m.signing.timestamp = bytes(range(32)), True, 1234
    for cls in mavlink2.mavlink_map.values():
        packer = FramePacker(cls)
        for k in range(40):
            fields = _random_fields(rng, cls, zero=k == 0)
            wire = packer._values(tuple(fields))
            assert packer.pack_wire(ours, *wire) == pack(theirs, cls(*fields)), cls.__name__
            if k < 2:
                assert packer.pack_wire(signing[0], *wire) == pack(signing[1], cls(*fields)), cls.__name__
    assert (ours.seq, ours.total_packets_sent, ours.total_bytes_sent) == (
        theirs.seq, theirs.total_packets_sent, theirs.total_bytes_sent)  # fmt: skip


def test_frame_packer_signing_link_goes_through_pymavlink():
    ours, theirs = new_mav(7, 9), new_mav(7, 9)
    for m in (ours, theirs):
        m.signing.secret_key = bytes(range(32))
        m.signing.sign_outgoing = True
        m.signing.timestamp = 1234
    cls = mavlink2.MAVLink_attitude_message
    fields = [5, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
    assert FramePacker(cls)(ours, *fields) == pack(theirs, cls(*fields))


def _reference_frames(mav, st: VesselState) -> list[bytes]:
    """encode_gps + encode_state the way they were written with pymavlink's *_encode + pack."""
    tb = st.time_usec // 1000
    c, s = math.cos(st.psi_rad), math.sin(st.psi_rad)
    vn, ve = c * st.u_m_s - s * st.v_m_s, s * st.u_m_s + c * st.v_m_s
    alt_mm = round(st.alt_m * 1000.0)
    vel_cm = round(math.hypot(vn, ve) * 100.0)
    gps = mav.gps_raw_int_encode(
        st.time_usec, st.fix_type, round(st.lat_deg * 1e7), round(st.lon_deg * 1e7), alt_mm, 0xFFFF, 0xFFFF, vel_cm,
        hdg_cdeg(math.atan2(ve, vn)) if vel_cm > 0 else 0xFFFF, 0xFF, alt_ellipsoid=0,
        h_acc=round(st.h_acc_m * 1000.0), v_acc=0, vel_acc=0, hdg_acc=0, yaw=hdg_cdeg(st.psi_rad) or 36000,
    )  # fmt: skip
    msgs = [
        gps,
        mav.global_position_int_encode(tb, round(st.lat_deg * 1e7), round(st.lon_deg * 1e7), alt_mm, alt_mm,
                                       round(vn * 100.0), round(ve * 100.0), 0, hdg_cdeg(st.psi_rad)),
        mav.attitude_encode(tb, 0.0, 0.0, wrap_pi(st.psi_rad), 0.0, 0.0, st.r_rad_s),
        mav.local_position_ned_encode(tb, st.x_m, st.y_m, 0.0, vn, ve, 0.0),
        mav.highres_imu_encode(st.time_usec, st.ax_m_s2, st.ay_m_s2, 0.0, 0.0, 0.0, st.r_rad_s, 0.0, 0.0, 0.0, 0.0,
                               0.0, 0.0, 0.0, mavlink2.HIGHRES_IMU_UPDATED_XACC | mavlink2.HIGHRES_IMU_UPDATED_YACC
                               | mavlink2.HIGHRES_IMU_UPDATED_ZGYRO),
    ]  # fmt: skip
    return [pack(mav, m) for m in msgs]


def test_encoders_are_byte_identical_to_pymavlink_encoding():
    """The wire bytes did not change when packing stopped building pymavlink objects."""
    rng = random.Random(12)
    ours, ref = new_mav(1, 1), new_mav(1, 1)
    for _ in range(2000):
        st = random_state(rng)
        assert [encode_gps(ours, st), *encode_state(ours, st)] == _reference_frames(ref, st)
    for _ in range(500):
        t, th, sr = rng.randrange(1 << 64), rng.uniform(-1, 1), rng.uniform(-1, 1)
        armed = rng.random() < 0.8
        mode = mavlink2.MAV_MODE_FLAG_HIL_ENABLED | (mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        assert encode_hil_actuator_controls(ours, HilCommand(t, th, sr, armed)) == pack(
            ref, ref.hil_actuator_controls_encode(t, [th, sr] + [0.0] * 14, mode, 0))
        assert encode_manual_control(ours, 7, th, sr) == pack(
            ref, ref.manual_control_encode(7, 0, round(sr * 1000), round(th * 1000), 0, 0))
        kind, ap, base, custom = rng.randrange(256), rng.randrange(256), rng.randrange(256), rng.randrange(1 << 32)
        assert encode_heartbeat(ours, kind, ap, base, custom) == pack(
            ref, ref.heartbeat_encode(kind, ap, base, custom, mavlink2.MAV_STATE_ACTIVE))
        unix, boot = rng.randrange(1 << 64), rng.randrange(1 << 32)
        assert encode_system_time(ours, unix, boot) == pack(ref, ref.system_time_encode(unix, boot))


# ---------------------------------------------------------------- state round trip
def check_estimate(est: StateEstimate, st: VesselState) -> None:
    assert est.time_usec == st.time_usec // 1000 * 1000
    assert est.x_m == pytest.approx(st.x_m, rel=1e-7, abs=1e-9)
    assert est.y_m == pytest.approx(st.y_m, rel=1e-7, abs=1e-9)
    assert abs(wrap_pi(est.psi_rad - st.psi_rad)) <= 2e-7
    assert -math.pi <= est.psi_rad < math.pi
    speed = math.hypot(st.u_m_s, st.v_m_s)
    assert est.u_m_s == pytest.approx(st.u_m_s, abs=1e-6 * speed + 1e-9)
    assert est.v_m_s == pytest.approx(st.v_m_s, abs=1e-6 * speed + 1e-9)
    assert est.r_rad_s == pytest.approx(st.r_rad_s, rel=1e-7, abs=1e-12)
    assert abs(est.lat_deg - st.lat_deg) <= 1e-7
    assert abs(est.lon_deg - st.lon_deg) <= 1e-7
    assert est.fix_ok == (st.fix_type >= 3)


def test_state_round_trip_nominal(tx, rx):
    st = make_state()
    (est,) = roundtrip_estimates(tx, rx, st)
    check_estimate(est, st)


@pytest.mark.parametrize(
    "psi", [0.0, -0.1, math.pi, -math.pi, math.pi - 1e-9, -math.pi + 1e-9, 2 * math.pi, 7.5, -20.0]
)
def test_state_round_trip_heading_edges(tx, rx, psi):
    st = make_state(psi_rad=psi)
    (est,) = roundtrip_estimates(tx, rx, st)
    check_estimate(est, st)


def test_state_round_trip_random(tx, rx):
    rng = random.Random(1)
    for _ in range(300):
        st = random_state(rng)
        (est,) = roundtrip_estimates(tx, rx, st)
        check_estimate(est, st)


def test_state_wire_fields(tx, rx):
    st = make_state(psi_rad=-0.1, u_m_s=2.0, v_m_s=0.0, alt_m=1.234, time_usec=5_000_123)
    msgs, _ = parse_stream(rx, b"".join(encode_state(tx, st)) + encode_gps(tx, st))
    by = {m.get_type(): m for m in msgs}
    assert list(by) == ["GLOBAL_POSITION_INT", "ATTITUDE", "LOCAL_POSITION_NED", "HIGHRES_IMU", "GPS_RAW_INT"]
    gpi, att, lpn, imu, gps = by.values()
    for m in (gpi, att, lpn):
        assert m.time_boot_ms == 5_000
    assert imu.time_usec == gps.time_usec == 5_000_123
    assert (gpi.lat, gpi.lon) == (round(st.lat_deg * 1e7), round(st.lon_deg * 1e7))
    assert gpi.alt == gpi.relative_alt == 1234
    assert (gpi.vx, gpi.vy, gpi.vz) == (round(200 * math.cos(-0.1)), round(200 * math.sin(-0.1)), 0)
    assert gpi.hdg == 35427
    assert (att.roll, att.pitch) == (0.0, 0.0) and lpn.z == 0.0 and lpn.vz == 0.0
    assert imu.fields_updated == (
        mavlink2.HIGHRES_IMU_UPDATED_XACC | mavlink2.HIGHRES_IMU_UPDATED_YACC | mavlink2.HIGHRES_IMU_UPDATED_ZGYRO
    )
    assert imu.xacc == pytest.approx(0.1, rel=1e-7) and imu.zgyro == pytest.approx(0.02, rel=1e-7)
    assert gps.fix_type == 3 and gps.h_acc == 1500 and gps.vel == 200 and gps.yaw == 35427
    assert gps.cog == 35427 and gps.eph == 0xFFFF and gps.satellites_visible == 0xFF


def test_prefers_float_fields(tx, rx):
    t_ms, psi = 777_000, 0.5
    vn, ve = 3.21, -1.23
    msgs = crafted(
        tx,
        rx,
        # deliberately inconsistent integer fields: velocities 10x off, heading 180 deg off
        mavlink2.MAVLink_global_position_int_message(t_ms, 634_000_000, 103_000_000, 0, 0, -3210, 1230, 0, 20_865),
        mavlink2.MAVLink_attitude_message(t_ms, 0.0, 0.0, psi, 0.0, 0.0, 0.05),
        mavlink2.MAVLink_local_position_ned_message(t_ms, 10.0, 20.0, 0.0, vn, ve, 0.0),
    )
    (est,) = StateAssembler().feed_all(msgs)
    u_exp = vn * math.cos(psi) + ve * math.sin(psi)
    v_exp = -vn * math.sin(psi) + ve * math.cos(psi)
    assert est.u_m_s == pytest.approx(u_exp, abs=1e-6) and est.v_m_s == pytest.approx(v_exp, abs=1e-6)
    assert est.psi_rad == pytest.approx(psi, abs=1e-7) and est.r_rad_s == pytest.approx(0.05, rel=1e-7)
    assert (est.x_m, est.y_m) == (10.0, 20.0)
    assert (est.lat_deg, est.lon_deg) == (63.4, 10.3) and not est.fix_ok  # no GPS_RAW_INT


@pytest.mark.parametrize("start_ms", [2**32 - 1_000, 2**32 - 59_000])
def test_time_boot_ms_wrapping_after_49_7_days_is_no_restart(tx, rx, start_ms):
    """time_boot_ms is a uint32: after 49.7 days of the vessel's uptime it wraps to 0.
    Taken as it is, that was the vessel's clock going back 4294967 s: everything forgotten,
    a failsafe ("fix lost"). The stamps go on, 20 ms apart, across the wrap; a message from
    just before it, come late, is a late one (not taken), not a restart either."""
    asm = StateAssembler()
    stamps = []
    for k in range(100):
        t_ms = (start_ms + 20 * k) % 2**32
        for m in crafted(tx, rx, mavlink2.MAVLink_attitude_message(t_ms, 0.0, 0.0, 0.5, 0.0, 0.0, 0.05),
                         mavlink2.MAVLink_local_position_ned_message(t_ms, 10.0 + k, 20.0, 0.0, 1.0, 0.0, 0.0)):
            est = asm.feed(m)
        stamps.append(est.time_usec)
        if k == 60:  # a late ATTITUDE from before the wrap
            late = (start_ms + 20 * k - 40) % 2**32
            assert asm.feed(crafted(tx, rx, mavlink2.MAVLink_attitude_message(late, 0.0, 0.0, 0.9, 0.0, 0.0, 0.0))[0]) is None
    assert asm.time_resets == 0 and asm.stale == 1
    assert stamps == [(start_ms + 20 * k) * 1000 for k in range(100)]


def test_a_restart_after_30_days_of_uptime_is_still_a_restart(tx, rx):
    asm = StateAssembler()
    for t_ms in (2_600_000_000, 2_600_000_020, 150):  # 30 days up, then booted again
        for m in crafted(tx, rx, mavlink2.MAVLink_attitude_message(t_ms, 0.0, 0.0, 0.5, 0.0, 0.0, 0.05),
                         mavlink2.MAVLink_local_position_ned_message(t_ms, 10.0, 20.0, 0.0, 1.0, 0.0, 0.0)):
            est = asm.feed(m)
    assert asm.time_resets == 1 and est.time_usec == 150_000


# ---------------------------------------------------------------- heading quantisation
def test_hdg_cdeg_values():
    assert hdg_cdeg(-0.1) == 35427
    assert hdg_cdeg(0.0) == 0
    assert hdg_cdeg(2 * math.pi - 1e-9) == 0  # never 36000
    assert hdg_cdeg(math.pi) == 18000
    assert all(0 <= hdg_cdeg(a) <= 35999 for a in (x * 0.001 for x in range(-20000, 20000, 7)))


def test_hdg_round_trip_within_0_01_deg(tx, rx):
    rng = random.Random(2)
    for _ in range(300):
        psi = rng.uniform(-10.0, 10.0)
        (gpi, *_), _ = parse_stream(rx, b"".join(encode_state(tx, make_state(psi_rad=psi))))
        assert 0 <= gpi.hdg <= 35999
        err = (gpi.hdg / 100.0 - math.degrees(psi) + 180.0) % 360.0 - 180.0
        assert abs(err) <= 0.01


def test_gps_yaw_north_is_36000(tx, rx):
    (gps,), _ = parse_stream(rx, encode_gps(tx, make_state(psi_rad=0.0, u_m_s=0.0, v_m_s=0.0)))
    assert gps.yaw == 36000  # 0 would mean "unknown"
    assert gps.vel == 0 and gps.cog == 0xFFFF


# ---------------------------------------------------------------- assembler behaviour
def test_assembler_rejects_out_of_range_fields(tx, rx):
    t = 1000
    a = StateAssembler()
    bad = crafted(
        tx,
        rx,
        mavlink2.MAVLink_global_position_int_message(t, 910_000_000, 0, 0, 0, 0, 0, 0, 0),  # lat 91
        mavlink2.MAVLink_global_position_int_message(t, 0, 1_810_000_000, 0, 0, 0, 0, 0, 0),  # lon 181
        mavlink2.MAVLink_gps_raw_int_message(t * 1000, 9, 0, 0, 0, 0, 0, 0, 0, 0),  # fix 9
        mavlink2.MAVLink_local_position_ned_message(t, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0),
        mavlink2.MAVLink_local_position_ned_message(t, 0.0, 0.0, 0.0, 40.0, 40.0, 0.0),  # 56.6 m/s
        mavlink2.MAVLink_local_position_ned_message(t, 2e7, 0.0, 0.0, 0.0, 0.0, 0.0),
        mavlink2.MAVLink_attitude_message(t, 0.0, 0.0, 0.0, 0.0, 0.0, math.inf),
        mavlink2.MAVLink_attitude_message(t, 0.0, 0.0, 0.0, 0.0, 0.0, 5.0),
        mavlink2.MAVLink_attitude_message(t, 0.0, 0.0, 4.0, 0.0, 0.0, 0.0),  # yaw > pi
    )
    assert a.feed_all(bad) == []
    assert a.rejected == len(bad)
    # the valid halves still complete a sample; the rejected lat/lon was not kept
    good = crafted(
        tx,
        rx,
        mavlink2.MAVLink_attitude_message(t, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0),
        mavlink2.MAVLink_local_position_ned_message(t, 1.0, 2.0, 0.0, 1.0, 0.0, 0.0),
    )
    (est,) = a.feed_all(good)
    assert est.lat_deg is None and est.lon_deg is None and not est.fix_ok
    assert a.rejected == len(bad)


def test_assembler_never_raises_on_odd_objects():
    class Fake:
        def __init__(self, t):
            self.t = t

        def get_type(self):
            return self.t

    a = StateAssembler()
    for obj in (None, 42, Fake("LOCAL_POSITION_NED"), Fake("ATTITUDE"), Fake("GLOBAL_POSITION_INT"), Fake("UNKNOWN_9")):
        assert a.feed(obj) is None
    assert a.rejected >= 4 and a.ignored == 1


def test_duplicates_and_stale_samples_are_dropped(tx, rx):
    st = make_state(time_usec=10_000_000)
    blob = b"".join(encode_state(tx, st))
    a = StateAssembler()
    assert len(a.feed_all(parse_stream(rx, blob)[0])) == 1
    assert a.feed_all(parse_stream(rx, blob)[0]) == []  # exact duplicate (mavutil does not dedupe)
    older = b"".join(encode_state(tx, make_state(time_usec=9_500_000)))
    assert a.feed_all(parse_stream(rx, older)[0]) == []  # reordered, older sample
    assert a.stale == 4
    newer = b"".join(encode_state(tx, make_state(time_usec=10_020_000)))
    (est,) = a.feed_all(parse_stream(rx, newer)[0])
    assert est.time_usec == 10_020_000


def test_emulator_restart_is_accepted(tx, rx):
    a = StateAssembler()
    a.feed_all(parse_stream(rx, b"".join(encode_state(tx, make_state(time_usec=60_000_000))))[0])
    (est,) = a.feed_all(parse_stream(rx, b"".join(encode_state(tx, make_state(time_usec=20_000))))[0])
    assert est.time_usec == 20_000 and a.time_resets == 1
    assert est.lat_deg is not None  # the new GLOBAL_POSITION_INT preceded the pair


def test_pairing_survives_reordering(tx, rx):
    f1 = encode_state(tx, make_state(time_usec=1_000_000, x_m=1.0))
    f2 = encode_state(tx, make_state(time_usec=1_020_000, x_m=2.0))
    # ATT(t2) overtakes LPN(t1): each quantity's latest is taken, an older frame after a newer one dropped
    order = [f1[0], f1[1], f2[1], f1[2], f2[0], f1[1], f2[2]]
    a = StateAssembler()
    ests = [e for e in (a.feed(m) for m in parse_stream(rx, b"".join(order))[0]) if e is not None]
    assert [(e.x_m, e.pos_time_usec, e.att_time_usec) for e in ests] == [(1.0, 1_000_000, 1_020_000),
                                                                         (2.0, 1_020_000, 1_020_000)]
    assert [e.time_usec for e in ests] == [1_020_000, 1_020_000] and a.stale == 1


def test_global_position_timeout_and_gps_fallback(tx, rx):
    a = StateAssembler()
    st0 = make_state(time_usec=1_000_000)
    a.feed_all(parse_stream(rx, encode_gps(tx, make_state(time_usec=1_000_000, fix_type=2)))[0])
    # sample without GLOBAL_POSITION_INT: lat/lon from the 2D-fix GPS, fix_ok needs 3D
    (est,) = a.feed_all(parse_stream(rx, b"".join(encode_state(tx, st0)[1:3]))[0])
    assert est.lat_deg == pytest.approx(st0.lat_deg, abs=1e-7) and not est.fix_ok
    # 3 s later, nothing global is recent any more
    (est,) = a.feed_all(parse_stream(rx, b"".join(encode_state(tx, make_state(time_usec=4_000_000))[1:3]))[0])
    assert est.lat_deg is None and est.lon_deg is None and not est.fix_ok


def test_source_system_filter(tx, rx):
    a = StateAssembler(source_system=2)
    assert a.feed_all(parse_stream(rx, b"".join(encode_state(tx, make_state())))[0]) == []
    assert a.ignored == 4


def test_encoders_refuse_bad_states(tx):
    for kw in (
        dict(x_m=math.nan),
        dict(psi_rad=math.inf),
        dict(lat_deg=91.0),
        dict(u_m_s=500.0),  # 383 m/s north: not representable in int16 cm/s
        dict(time_usec=-1),
        dict(time_usec=2**32 * 1000),
    ):
        with pytest.raises(ValueError):
            encode_state(tx, make_state(**kw))
    for kw in (dict(fix_type=9), dict(h_acc_m=-1.0), dict(lon_deg=math.nan)):
        with pytest.raises(ValueError):
            encode_gps(tx, make_state(**kw))


def test_encode_state_names_the_bad_field_and_sends_nothing(tx):
    import numpy as np

    for name in ("lat_deg", "lon_deg", "alt_m", "x_m", "y_m", "psi_rad", "u_m_s", "v_m_s", "r_rad_s", "ax_m_s2",
                 "ay_m_s2"):  # fmt: skip
        for bad in (math.nan, -math.inf, None):
            seq = tx.seq
            with pytest.raises(ValueError, match=name):
                encode_state(tx, make_state(**{name: bad}))
            assert tx.seq == seq  # nothing packed
    with pytest.raises(ValueError, match="boot_time_usec"):
        encode_state(tx, make_state(), boot_time_usec=make_state().time_usec + 1)
    # other number types take the one-by-one path and give the same bytes
    st = make_state()
    odd = make_state(time_usec=np.uint64(st.time_usec), x_m=np.float32(st.x_m), lat_deg=np.float64(st.lat_deg))
    a, b = new_mav(1, 1), new_mav(1, 1)
    assert encode_state(a, odd) == encode_state(b, make_state(x_m=float(np.float32(st.x_m))))


# ---------------------------------------------------------------- commands
@pytest.mark.parametrize("thrust,steer", [(0.0, 0.0), (1.0, -1.0), (-1.0, 1.0), (0.3, -0.7), (1e-9, -0.999)])
def test_hil_actuator_controls_round_trip(tx, rx, thrust, steer):
    cmd = HilCommand(time_usec=123_456_789_012, thrust=thrust, steer=steer)
    (msg,), _ = parse_stream(rx, encode_hil_actuator_controls(tx, cmd))
    assert msg.mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED and msg.flags == 0
    assert list(msg.controls[2:]) == [0.0] * 14
    out = decode_hil_actuator_controls(msg)
    assert out.time_usec == cmd.time_usec and out.armed
    assert out.thrust == pytest.approx(thrust, abs=1e-7) and out.steer == pytest.approx(steer, abs=1e-7)


def test_hil_disarmed_decodes_to_zero(tx, rx):
    (msg,), _ = parse_stream(rx, encode_hil_actuator_controls(tx, HilCommand(1, 0.8, 0.5, armed=False)))
    assert decode_hil_actuator_controls(msg) == HilCommand(1, 0.0, 0.0, armed=False)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1.0001, -1.5, 1e30])
def test_hil_invalid_controls_decode_to_none(tx, rx, bad):
    for controls in ([bad, 0.0], [0.0, bad]):
        msg = mavlink2.MAVLink_hil_actuator_controls_message(1, controls + [0.0] * 14, 128, 0)
        (parsed,) = crafted(tx, rx, msg)
        assert decode_hil_actuator_controls(parsed) is None
        assert decode_hil_actuator_controls(msg) is None
    with pytest.raises(ValueError):
        encode_hil_actuator_controls(tx, HilCommand(1, bad, 0.0))
    with pytest.raises(ValueError):
        encode_hil_actuator_controls(tx, HilCommand(1, 0.0, bad))


def test_decoders_ignore_other_types(tx, rx):
    (hb,), _ = parse_stream(rx, encode_heartbeat(tx, 11, 0))
    for m in (hb, None, object()):
        assert decode_hil_actuator_controls(m) is None and decode_manual_control(m) is None


@pytest.mark.parametrize("thrust,steer", [(0.0, 0.0), (1.0, -1.0), (-1.0, 1.0), (0.3337, -0.7)])
def test_manual_control_round_trip(tx, rx, thrust, steer):
    (msg,), _ = parse_stream(rx, encode_manual_control(tx, 1, thrust, steer))
    assert (msg.x, msg.r, msg.target) == (0, 0, 1)
    assert (msg.z, msg.y) == (round(thrust * 1000), round(steer * 1000))
    out = decode_manual_control(msg)
    assert out.target_system == 1
    assert out.thrust == pytest.approx(thrust, abs=5e-4) and out.steer == pytest.approx(steer, abs=5e-4)


@pytest.mark.parametrize("y,z", [(1001, 0), (0, -1001), (32767, 0), (0, 32767), (-32768, 0)])
def test_manual_control_out_of_range_is_none(tx, rx, y, z):
    (msg,) = crafted(tx, rx, mavlink2.MAVLink_manual_control_message(1, 0, y, z, 0, 0))
    assert decode_manual_control(msg) is None
    with pytest.raises(ValueError):
        encode_manual_control(tx, 1, math.nan, 0.0)


def test_normalise_asymmetric():
    lo, hi = THRUST_LO, THRUST_HI
    assert normalise(0.0, lo, hi) == 0.0
    assert normalise(hi, lo, hi) == 1.0 and normalise(lo, lo, hi) == -1.0
    assert normalise(1.5e5, lo, hi) == 0.5 and normalise(-7.5e4, lo, hi) == -0.5
    assert normalise(1e9, lo, hi) == 1.0 and normalise(-1e9, lo, hi) == -1.0  # clipped
    assert denormalise(0.0, lo, hi) == 0.0
    assert denormalise(1.0, lo, hi) == hi and denormalise(-1.0, lo, hi) == lo
    assert denormalise(0.5, lo, hi) == 1.5e5 and denormalise(-0.5, lo, hi) == -7.5e4
    assert denormalise(3.0, lo, hi) == hi  # clipped
    for x in (-1.5e5, -1234.5, 0.0, 17.0, 2.9e5):
        assert denormalise(normalise(x, lo, hi), lo, hi) == pytest.approx(x)
    assert normalise(-5.0, 0.0, 10.0) == 0.0  # one-sided limits: that side maps to 0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_normalise_rejects_non_finite(bad):
    with pytest.raises(ValueError):
        normalise(bad, THRUST_LO, THRUST_HI)
    with pytest.raises(ValueError):
        denormalise(bad, THRUST_LO, THRUST_HI)


@pytest.mark.parametrize("lo,hi", [(1.0, 2.0), (-2.0, -1.0), (0.0, 0.0), (math.nan, 1.0), (-1.0, math.inf)])
def test_normalise_rejects_bad_limits(lo, hi):
    with pytest.raises(ValueError):
        normalise(0.0, lo, hi)


# ---------------------------------------------------------------- parse_stream
def sample_frames(tx, st: VesselState) -> list[bytes]:
    return [
        encode_gps(tx, st),
        *encode_state(tx, st),
        encode_hil_actuator_controls(tx, HilCommand(st.time_usec, 0.25, -0.5)),
        encode_manual_control(tx, 1, 0.5, -0.25),
    ]


def test_parse_stream_drains_and_streams(tx, rx):
    frames = sample_frames(tx, make_state()) * 3
    msgs, n_bad = parse_stream(rx, b"".join(frames))
    assert n_bad == 0 and len(msgs) == len(frames)
    # byte by byte: partial frames are kept between calls
    got = []
    for b in b"".join(frames):
        got += parse_stream(rx, bytes([b]))[0]
    assert [m.get_msgbuf() for m in got] == [m.get_msgbuf() for m in msgs]


def test_parse_stream_recovers_after_garbage(tx, rx):
    rng = random.Random(3)
    frames = sample_frames(tx, make_state())
    noise = bytes(rng.choice([b for b in range(256) if b not in (0xFD, 0xFE)]) for _ in range(100))
    data = noise + frames[0] + noise + b"".join(frames[1:])
    msgs, n_bad = parse_stream(rx, data)
    assert len(msgs) == len(frames) and n_bad == 2


def test_parse_stream_discards_unknown_and_bad_crc(tx, rx):
    frame = bytearray(encode_heartbeat(tx, 11, 0))
    frame[7:10] = (0xFF, 0xFF, 0x00)  # msgid 65535: not in common.xml -> UNKNOWN, never CRC checked
    bad_crc = bytearray(encode_heartbeat(tx, 11, 0))
    bad_crc[-1] ^= 0xFF
    msgs, n_bad = parse_stream(rx, bytes(frame) + bytes(bad_crc) + encode_heartbeat(tx, 11, 0))
    assert [m.get_type() for m in msgs] == ["HEARTBEAT"] and n_bad == 2


def test_reset_parser_drops_partial_frame(tx, rx):
    f = encode_heartbeat(tx, 11, 0)
    assert parse_stream(rx, f[:5]) == ([], 0)
    reset_parser(rx)
    msgs, n_bad = parse_stream(rx, f)
    assert len(msgs) == 1 and n_bad == 0


# decode_frames against pymavlink's stream parser, field for field: tests/unit/test_frames.py


# ---------------------------------------------------------------- robustness (fuzz)
def check_outputs(msgs, asm: StateAssembler) -> int:
    produced = 0
    for m in msgs:
        est = asm.feed(m)
        if est is not None:
            produced += 1
            vals = (est.x_m, est.y_m, est.psi_rad, est.u_m_s, est.v_m_s, est.r_rad_s)
            assert all(math.isfinite(v) for v in vals), est
            assert math.hypot(est.u_m_s, est.v_m_s) < 50.0 and abs(est.r_rad_s) < 5.0
            assert -math.pi <= est.psi_rad < math.pi
            if est.lat_deg is not None:
                assert abs(est.lat_deg) <= 90.0 and abs(est.lon_deg) <= 180.0
        cmd = decode_hil_actuator_controls(m)
        if cmd is not None:
            assert math.isfinite(cmd.thrust) and math.isfinite(cmd.steer)
            assert abs(cmd.thrust) <= 1.0 and abs(cmd.steer) <= 1.0
        man = decode_manual_control(m)
        if man is not None:
            assert abs(man.thrust) <= 1.0 and abs(man.steer) <= 1.0
    return produced


def test_fuzz_random_bytes():
    rng = random.Random(4)
    rx, asm = new_mav(255, 190), StateAssembler()
    headers = [bytes([0xFD, n, f, 0, 0, 1, 1, i & 0xFF, i >> 8, 0]) for n, f, i in ((28, 0, 30), (28, 1, 32), (60, 0, 93))]
    total = 0
    for i in range(20_000):
        data = rng.randbytes(rng.randrange(0, 120))
        if i % 4 == 0:  # make the parser go beyond the prefix check: plausible v2/v1 headers
            data = rng.choice(headers + [b"\xfd", b"\xfe"]) + data
        msgs, n_bad = parse_stream(rx, data)  # one continuous stream: partial frames carry over
        total += len(msgs)
        check_outputs(msgs, asm)
    # random data essentially never makes a CRC-valid frame
    assert total <= 5


# How many cases the two mutation fuzzes below run. Every line-to-line transition (arc) of
# the parser (pymavlink's common.py), drivers/mavlink_codec.py and drivers/mav.py that
# 20 000 single-byte cases (10 000 CRC-valid ones) reach is already reached by the first
# 1 000 of them (measured with a sys.settrace arc tracer: 609 and 580 arcs, none missing):
# 5 000 each keep a margin of 5x over that (and the counts asserted below keep theirs: at
# 5 000, 3509 samples produced, none altered; 264 CRC-valid corruptions rejected, 4817 produced).
SINGLE_BYTE_CASES = 5_000
CRC_CASES = 5_000


def test_fuzz_single_byte_mutations():
    rng = random.Random(5)
    tx, rx, asm = new_mav(1, 1), new_mav(255, 190), StateAssembler()
    pool = []
    for k in range(64):
        st = random_state(rng, time_usec=1_000_000 + 20_000 * k)
        pool.append(sample_frames(tx, st))
    originals = {bytes(f) for frames in pool for f in frames}
    produced = altered_accepted = 0
    for _ in range(SINGLE_BYTE_CASES):
        frames = list(rng.choice(pool))
        j = rng.randrange(len(frames))
        f = bytearray(frames[j])
        pos = rng.randrange(len(f))
        f[pos] = (f[pos] + rng.randrange(1, 256)) % 256
        frames[j] = bytes(f)
        reset_parser(rx)
        asm.reset()
        msgs, _ = parse_stream(rx, b"".join(frames))
        altered_accepted += sum(bytes(m.get_msgbuf()) not in originals for m in msgs)
        produced += check_outputs(msgs, asm)
    assert produced > SINGLE_BYTE_CASES // 2, produced  # most cases still carry a complete, valid sample
    # CRC-16 + crc_extra: an altered frame is accepted ~1 in 30,000 (length/msgid hits):
    # at most 1 in 2000 cases (and 1 more)
    assert altered_accepted <= SINGLE_BYTE_CASES // 2000 + 1, altered_accepted


def recrc(frame: bytearray) -> bytes:
    """Recompute the CRC of an unsigned MAVLink 2 frame (what a lucky corruption looks like)."""
    msgid = frame[7] | frame[8] << 8 | frame[9] << 16
    crc = mavlink2.x25crc(bytes(frame[1:-2]))
    crc.accumulate(bytes([mavlink2.mavlink_map[msgid].crc_extra]))
    frame[-2:] = struct.pack("<H", crc.crc)
    return bytes(frame)


def test_fuzz_crc_valid_corrupted_payloads():
    """The ~1/30,000 case made systematic: payload bytes altered, CRC recomputed so it passes."""
    rng = random.Random(6)
    tx, rx, asm = new_mav(1, 1), new_mav(255, 190), StateAssembler()
    pool = [sample_frames(tx, random_state(rng, time_usec=1_000_000 + 20_000 * k)) for k in range(64)]
    produced = 0
    for _ in range(CRC_CASES):
        frames = list(rng.choice(pool))
        j = rng.randrange(len(frames))
        f = bytearray(frames[j])
        for _ in range(rng.randrange(1, 4)):
            f[rng.randrange(10, len(f) - 2)] = rng.choice((0x7F, 0xFF, 0x80, 0x00, rng.randrange(256)))
        frames[j] = recrc(f)
        reset_parser(rx)
        asm.reset()
        msgs, n_bad = parse_stream(rx, b"".join(frames))
        assert n_bad == 0 and len(msgs) == len(frames)
        produced += check_outputs(msgs, asm)
    assert asm.rejected > CRC_CASES // 20 and produced > CRC_CASES // 2, (asm.rejected, produced)
