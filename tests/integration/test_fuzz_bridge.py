"""Fuzzing both receive paths in-process (no sockets), 100,000 frames per side.

Mix: 50 % random byte strings (length 0-300); 50 % valid frames (state
messages for the autopilot; HIL_ACTUATOR_CONTROLS / MANUAL_CONTROL for the
emulator) with random field values (plausible, NaN, inf, huge, extreme ints)
and 1-3 random byte mutations -- half of these with the CRC re-sealed after a
payload mutation, so that the mutation reaches the decoders instead of dying
at the CRC check. Half of the "valid" frames is left unmutated (fields
still random) so that the assembler completes samples and ``Autopilot.step``
runs the controller.

Asserted: no exception escapes; every command the autopilot sends decodes to
finite values in [-1, 1]; every command the emulator accepts maps to finite
physical values within the vessel's limits; memory flat (after a warm-up of a
tenth of the frames: the allocated blocks, and tracemalloc's bytes over the last
fifth of the frames against 1 MB over nine tenths, see MEM_BOUND_B).
"""

from __future__ import annotations

import gc
import math
import random
import struct
import sys
import time
import tracemalloc


from autopilot.process import Autopilot
from drivers.link import parse_connection
from drivers.mav import mavlink2, new_mav, pack
from drivers.mavlink_codec import decode_hil_actuator_controls, parse_stream
from plant_emulator.emulator import Emulator
from shipbase.config import load_scenario

from conftest import fuzz_frames, scenario_path

N_FRAMES = fuzz_frames(50_000)  # 10,000 in the suite; SHIPHIL_FUZZ_SCALE=20 for a million
WARMUP = N_FRAMES // 10
# Memory: the allocated blocks (sys.getallocatedblocks, free to read) from the warm-up to the
# end: an object kept a frame shows as N_FRAMES - WARMUP blocks; and the bytes (tracemalloc,
# which makes every allocation a few times slower: 7x here) over the last TRACED frames only,
# against the bound per frame of the whole span (1 MB over 90 % of the frames: 111 B a frame
# in the suite), so a leak of bytes in place (a growing buffer) shows as before.
TRACED = N_FRAMES // 5
MEM_BOUND_B = 1_000_000 * TRACED // (N_FRAMES - WARMUP)
BLOCKS_BOUND = (N_FRAMES - WARMUP) // 4  # a block kept every 4th frame (measured: 0.15 a frame, the autopilot)

SPECIAL_F = (math.nan, -math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e30, -1e30, 1e-45, 0.0, -0.0)


class StubLink:
    def __init__(self, system_id: int, component_id: int) -> None:
        self.mav = new_mav(system_id, component_id)
        self.connection = parse_connection("udpin:127.0.0.1:14550")
        self.sent: list[bytes] = []
        self.rx_frames = self.bad_frames = 0  # the counters MavLink keeps
        self.wanted = None

    def send(self, frame: bytes) -> None:
        self.sent.append(bytes(frame))

    def poll(self, timeout_s: float = 0.0):
        return []


def _f(rng: random.Random, lo: float, hi: float) -> float:
    if rng.random() < 0.25:
        return rng.choice(SPECIAL_F)
    return rng.uniform(lo, hi)


def _i(rng: random.Random, lo: int, hi: int, bits: int, signed: bool) -> int:
    if rng.random() < 0.2:
        return rng.choice((0, (1 << (bits - 1)) - 1, -(1 << (bits - 1)), 1)) if signed else rng.choice(
            (0, (1 << bits) - 1, 1)
        )
    return rng.randint(lo, hi)


def _mutate(rng: random.Random, frame: bytes) -> bytes:
    """1-3 random byte changes; half the time inside the payload with the CRC re-sealed."""
    b = bytearray(frame)
    n = rng.randint(1, 3)
    if rng.random() < 0.5 and len(b) > 12 and b[0] == 0xFD:
        plen = b[1]
        for _ in range(n):
            b[10 + rng.randrange(plen)] = rng.randrange(256)
        msgid = b[7] | b[8] << 8 | b[9] << 16
        crc = mavlink2.x25crc(bytes(b[1 : 10 + plen]))
        crc.accumulate(struct.pack("B", mavlink2.mavlink_map[msgid].crc_extra))
        b[10 + plen : 12 + plen] = struct.pack("<H", crc.crc)
        return bytes(b)
    for _ in range(n):
        op = rng.random()
        i = rng.randrange(len(b) + 1)
        if op < 0.6 and i < len(b):
            b[i] = rng.randrange(256)
        elif op < 0.8:
            b.insert(i, rng.randrange(256))
        elif i < len(b):
            del b[i]
    return bytes(b)


def _frames(rng: random.Random, valid):
    """N_FRAMES frames: 50 % random bytes, 50 % ``valid(rng)`` (half of those mutated)."""
    for _ in range(N_FRAMES):
        if rng.random() < 0.5:
            yield rng.randbytes(rng.randint(0, 300))
        else:
            f = valid(rng)
            yield f if rng.random() < 0.5 else _mutate(rng, f)


# ---------------------------------------------------------------- vessel -> autopilot
class VesselGen:
    """One state message per frame, cycling GLOBAL_POSITION_INT, ATTITUDE, LOCAL_POSITION_NED
    (+ GPS_RAW_INT every 5th sample, other messages now and then) of a smoothly moving ship,
    so that unmutated runs complete samples; 15 % of the messages get one field replaced by
    NaN/inf/huge/extreme, stamps mostly advance by 20 ms (sometimes 0, back, far)."""

    CYCLE = ("GPI", "ATT", "LPN")

    def __init__(self, scenario) -> None:
        self.mav = new_mav(scenario.hil.vessel_system_id, scenario.hil.vessel_component_id)
        self.other = new_mav(7, 1)  # another system: ignored
        self.lat0, self.lon0 = scenario.hil.origin_lat_deg, scenario.hil.origin_lon_deg
        self.t_ms = 1000
        self.k = 0
        self.sample = 0
        self.x, self.y, self.psi, self.vn, self.ve = 40.0, 20.0, 0.1, 2.0, 0.2

    def _advance(self, rng: random.Random) -> None:
        self.sample += 1
        r = rng.random()
        self.t_ms += 20 if r < 0.95 else rng.choice((0, -20, -3000, 5000, rng.randint(-(2**31), 2**31)))
        self.t_ms = min(max(self.t_ms, 0), 2**32 - 1)
        self.x += self.vn * 0.02
        self.y += self.ve * 0.02
        self.psi = ((self.psi + rng.uniform(-0.01, 0.01)) + math.pi) % (2 * math.pi) - math.pi

    def __call__(self, rng: random.Random) -> bytes:
        slot = self.k % 3
        self.k += 1
        if slot == 0:
            self._advance(rng)
        t = self.t_ms if rng.random() > 0.03 else _i(rng, 0, 2**32 - 1, 32, False)
        mav = self.other if rng.random() < 0.02 else self.mav
        bad = rng.random() < 0.15
        kind = self.CYCLE[slot]
        if rng.random() < 0.08:
            kind = "GPS" if self.sample % 5 == 0 or rng.random() < 0.5 else "OTHER"
        lat = round((self.lat0 + self.x / 111_195.0) * 1e7)
        lon = round((self.lon0 + self.y / 101_200.0) * 1e7)
        if kind == "LPN":
            f = [self.x, self.y, 0.0, self.vn, self.ve, 0.0]
            if bad:
                f[rng.randrange(6)] = rng.choice(SPECIAL_F)
            msg = mavlink2.MAVLink_local_position_ned_message(t, *f)
        elif kind == "ATT":
            f = [0.0, 0.0, self.psi, 0.0, 0.0, rng.uniform(-0.05, 0.05)]
            if bad:
                f[rng.choice((2, 5))] = rng.choice(SPECIAL_F)
            msg = mavlink2.MAVLink_attitude_message(t, *f)
        elif kind == "GPI":
            if bad:
                lat, lon = _i(rng, -(2**31), 2**31 - 1, 32, True), _i(rng, -(2**31), 2**31 - 1, 32, True)
            msg = mavlink2.MAVLink_global_position_int_message(t, lat, lon, 0, 0, 200, 20, 0, 573)
        elif kind == "GPS":
            fix = rng.choice((0, 1, 2, 4, 5, 6, 7, 8, 9, 255)) if bad else 3
            msg = mavlink2.MAVLink_gps_raw_int_message(t * 1000, fix, lat, lon, 0, 65535, 65535, 200, 573, 255)
        else:
            msg = rng.choice(
                (
                    # an armed boat (SAFETY_ARMED | CUSTOM_MODE_ENABLED): the autopilot commands it
                    mavlink2.MAVLink_heartbeat_message(11, 0, 129, 0, 4, 3),
                    mavlink2.MAVLink_system_time_message(_i(rng, 0, 2**63, 64, False), t),
                    mavlink2.MAVLink_highres_imu_message(t * 1000, *(_f(rng, -1, 1) for _ in range(13)), 7),
                )
            )
        return pack(mav, msg)


def test_fuzz_autopilot_receive_path():
    sc = load_scenario(scenario_path("paper_line"))
    link = StubLink(sc.hil.autopilot_system_id, sc.hil.autopilot_component_id)
    ap = Autopilot.over_mavlink(sc, link, "realtime")
    parser = link.mav  # MavLink parses with the same object that packs
    cmd_parser = new_mav(1, 1)  # the vessel's parser, for checking what was sent
    rng = random.Random(20250101)
    gen = VesselGen(sc)
    latest = None
    n_steps = n_cmds = n_est = 0
    k = 0
    snap0 = None
    t_start = time.perf_counter()

    def check_sent():
        nonlocal n_cmds
        for frame in link.sent:
            m = cmd_parser.decode(bytearray(frame))  # checks the CRC
            if m.get_type() in ("HEARTBEAT", "COMMAND_LONG", "REQUEST_DATA_STREAM", "PARAM_REQUEST_READ"):
                continue  # the vessel link's own traffic (rate requests)
            c = decode_hil_actuator_controls(m)
            assert c is not None, m
            assert math.isfinite(c.thrust) and math.isfinite(c.steer)
            assert -1.0 <= c.thrust <= 1.0 and -1.0 <= c.steer <= 1.0
            n_cmds += 1
        link.sent.clear()

    for i, data in enumerate(_frames(rng, gen)):
        msgs, _ = parse_stream(parser, data)
        fresh = True
        e = ap.source.take(msgs)  # the state source's path: assembler, HEARTBEATs, answers
        if e is not None:
            latest = e
            n_est += 1
        r = rng.random()
        if r < 0.05:
            fresh = False
        # a control step for every frame that carried a message (and 5 % of the others, stale):
        # stepping on garbage that parsed to nothing repeats the same neutral step, and costs time
        if msgs or r < 0.05:
            ap.step(k * ap.Ts, latest, fresh, 0.0)
            n_steps += 1
        k += 1
        if i % 1000 == 999:
            check_sent()
            del ap.rows[:-1]  # the per-step history grows by design (it is the run's record)
            ap.alarms.clear()  # likewise the alarm log
        if i == WARMUP - 1:
            check_sent()
            del ap.rows[:-1]
            ap.alarms.clear()
            gc.collect()
            blocks0 = sys.getallocatedblocks()
        if i == N_FRAMES - TRACED - 1:
            gc.collect()
            tracemalloc.start()
            snap0 = tracemalloc.take_snapshot()
    check_sent()
    del ap.rows[:-1]
    ap.alarms.clear()
    gc.collect()
    snap1 = tracemalloc.take_snapshot()
    tracemalloc.stop()
    growth = sum(d.size_diff for d in snap1.compare_to(snap0, "filename"))
    del snap0, snap1  # the snapshots' own blocks are not the loop's
    gc.collect()
    blocks = sys.getallocatedblocks() - blocks0
    elapsed = time.perf_counter() - t_start
    print(f"autopilot fuzz: {N_FRAMES} frames, {n_est} estimates, {n_steps} steps, {n_cmds} commands, "
          f"growth {growth} B, {blocks} blocks, {elapsed:.1f} s, counters {ap.counters()}")  # fmt: skip
    assert n_steps > N_FRAMES // 5 and n_cmds == n_steps
    assert n_est > N_FRAMES // 200  # the assembler completed samples: the controller path ran
    assert ap.failsafe_events > 0 and ap.source.asm.rejected > 0 and ap.source.asm.ignored > 0
    assert growth < MEM_BOUND_B and blocks < BLOCKS_BOUND, (growth, blocks)


# ---------------------------------------------------------------- autopilot -> vessel
def _command(rng: random.Random, target: int) -> bytes:
    mav = _command.mav
    if rng.random() < 0.5:
        controls = [_f(rng, -1.2, 1.2) if j < 2 or rng.random() < 0.1 else 0.0 for j in range(16)]
        msg = mavlink2.MAVLink_hil_actuator_controls_message(
            _i(rng, 0, 2**40, 64, False), controls, rng.choice((0, 32, 128, 160, 255, _i(rng, 0, 255, 8, False))), 0
        )
    else:
        msg = mavlink2.MAVLink_manual_control_message(
            target if rng.random() < 0.9 else rng.randrange(256),
            _i(rng, -1100, 1100, 16, True), _i(rng, -1100, 1100, 16, True), _i(rng, -1100, 1100, 16, True),
            _i(rng, -1100, 1100, 16, True), 0,
        )  # fmt: skip
    return pack(mav, msg)


_command.mav = new_mav(245, 191)


def test_fuzz_emulator_receive_path():
    sc = load_scenario(scenario_path("paper_line"))
    emus = []
    for profile in ("hil", "ardupilot"):
        s = sc.model_copy(update={"hil": sc.hil.model_copy(update={"command_profile": profile})})
        emus.append(Emulator(s, StubLink(s.hil.vessel_system_id, s.hil.vessel_component_id), "realtime"))
    lim = sc.vessel.limits
    parser = emus[0].link.mav
    rng = random.Random(20250102)
    accepted = 0
    snap0 = None
    t_start = time.perf_counter()
    for i, data in enumerate(_frames(rng, lambda r: _command(r, sc.hil.vessel_system_id))):
        msgs, _ = parse_stream(parser, data)
        for m in msgs:
            for emu in emus:
                d = emu.commands.decode(m)
                if d is None:
                    continue
                stamp, thrust, steer = d
                assert math.isfinite(thrust) and math.isfinite(steer)
                cmd = emu.commands.actuator_command((thrust, steer))
                assert math.isfinite(cmd.thrust_N) and math.isfinite(cmd.steer)
                assert lim.tau_u_min_N <= cmd.thrust_N <= lim.tau_u_max_N
                assert emu.commands.steer_lim[0] <= cmd.steer <= emu.commands.steer_lim[1]
                assert -lim.tau_r_max_Nm <= cmd.steer <= lim.tau_r_max_Nm  # ideal actuators: a yaw moment
                accepted += 1
        if i == WARMUP - 1:
            gc.collect()
            blocks0 = sys.getallocatedblocks()
        if i == N_FRAMES - TRACED - 1:
            gc.collect()
            tracemalloc.start()
            snap0 = tracemalloc.take_snapshot()
    gc.collect()
    snap1 = tracemalloc.take_snapshot()
    tracemalloc.stop()
    growth = sum(d.size_diff for d in snap1.compare_to(snap0, "filename"))
    del snap0, snap1  # the snapshots' own blocks are not the loop's
    gc.collect()
    blocks = sys.getallocatedblocks() - blocks0
    elapsed = time.perf_counter() - t_start
    bad = sum(e.commands_bad for e in emus)
    print(f"emulator fuzz: {N_FRAMES} frames, {accepted} accepted, {bad} rejected, growth {growth} B, {blocks} blocks, "
          f"{elapsed:.1f} s")
    assert accepted > N_FRAMES // 10 and bad > N_FRAMES // 100
    assert growth < MEM_BOUND_B and blocks < BLOCKS_BOUND, (growth, blocks)
