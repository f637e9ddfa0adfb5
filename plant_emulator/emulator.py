"""The plant emulator process: the ship, its environment, actuators and a
GNSS-aided INS, speaking MAVLink 2 as a boat does.

    plant-emulator --config SCENARIO.toml --connect URL [--mode lockstep|realtime]

Vessel profile "hil" (``hil.vessel_profile``, the default): publishes
HEARTBEAT (MAV_TYPE_SURFACE_BOAT) and SYSTEM_TIME at 1 Hz, GPS_RAW_INT at the
GNSS rate, GLOBAL_POSITION_INT, ATTITUDE, LOCAL_POSITION_NED and HIGHRES_IMU
at the INS rate (one datagram per INS sample, every message stamped with the
sample's time), and what a ground station looks for: SYS_STATUS (1 Hz),
VFR_HUD (4 Hz; 1 Hz in lockstep), HOME_POSITION (0.2 Hz and on request),
STATUSTEXT for the emulator's alarms and watchdog events, COMMAND_ACK for
every COMMAND_LONG, the parameter list (plant_emulator/services.py). Takes
HIL_ACTUATOR_CONTROLS (command profile "hil": channel 0 thrust, channel 1
rudder or yaw moment, each -1..1 of the vessel's limits) or MANUAL_CONTROL
(command profile "ardupilot": z throttle, y steering). A vessel-side watchdog
brings thrust to zero and the rudder amidships when no valid command came for
``watchdog_s``.

Vessel profile "ardupilot-rover" (real time only): the wire as ArduPilot
Rover has it, telemetry in independent streams, arming, modes, MANUAL_CONTROL
from SYSID_MYGCS only (plant_emulator/vessel_profiles.py).
With ``--link can`` (hil.command_link) the commands come over CAN instead, to
the rudder and propulsion nodes of plant_emulator/can_nodes.py (DBC or
DroneCAN profile), which supervise them and publish their feedback.

The process's ``main`` (arguments, opening links and buses, recording) is
the application layer's: shiphil/emulator_app.py.

* lockstep: publish the state of step k stamped with simulation time, wait for
  the command that answers it, then advance one control period. Repeatable.
  Reliable over a lossy link (README "Impairment"): the state of step k is
  re-sent, the same bytes, after a retransmit timeout that follows the
  measured answer latency (4 x the median of the last answers not re-sent,
  5 ms to 0.2 s, doubling at each re-send of one step, as TCP backs off);
  answers naming another stamp are ignored; the autopilot answers a repeated
  state again with the same command. The heartbeat of a step goes in its
  state's datagram, so it is re-sent with it.
* realtime: on the wall clock (times ``speed_factor``), publishing from the
  start whether or not an autopilot listens, the latest valid command applied.
"""

from __future__ import annotations

import gc
import math
import sys
import time

import numpy as np

from drivers.mav import mavlink2
from drivers.mavlink_codec import encode_gps, encode_heartbeat, encode_state, encode_system_time
from drivers.mavlink_link import MavLink, trust_hint
from plant_emulator.command_sources import CanCommandSource, MavlinkCommandSource, RoverCommandSource
from plant_emulator.gnss_report import gnss_report
from plant_emulator.plant import Plant
from plant_emulator.sensors import NoiseBlocks, Origin, SensorModel, get_profile
from plant_emulator.services import VehicleServices
from plant_emulator.vessel_profiles import check_vessel_profile, make_vessel
from shipbase.clock import WALL, Clock
from shipbase.config import command_limits
from shipbase.errors import DivergedError, RunError
from shipbase.rows import EMULATOR_ROW, RowLog
from shipbase.stats import LogHistogram

H_COLUMNS = EMULATOR_ROW.names  # one row per vessel step (shipbase/rows.py)


class LockstepStall(RunError):
    """The autopilot did not answer a state in lockstep."""


# lockstep's retransmit timeout (s): clamp(RTO_FACTOR x median answer latency, RTO_MIN_S, RTO_MAX_S),
# the median over the last RTO_WINDOW answers that needed no re-send (Karn's rule); doubled at each
# re-send of the same state, up to RTO_MAX_S (the old fixed re-send period)
RTO_MIN_S = 0.005
RTO_MAX_S = 0.2
RTO_FACTOR = 4.0
RTO_WINDOW = 32


def retransmit_timeout(latencies_s) -> float:
    """The retransmit timeout for answer latencies (s) measured lately."""
    lat = sorted(latencies_s)
    n = len(lat)
    if n == 0:
        return RTO_MAX_S
    med = lat[n // 2] if n % 2 else 0.5 * (lat[n // 2 - 1] + lat[n // 2])
    return min(RTO_MAX_S, max(RTO_MIN_S, RTO_FACTOR * med))


class Emulator:
    """The vessel side; I/O at the edges of :class:`plant_emulator.plant.Plant`,
    commands through a CommandSource (plant_emulator/command_sources.py)."""

    COLUMNS = H_COLUMNS

    def __init__(self, scenario, link: MavLink, mode: str, can=None, clock: Clock = WALL) -> None:
        """``can``: (CanPort, DbcNodes or DroneCanNodes) when commands come over CAN;
        ``clock``: the ticks' and timeouts' clock (wall, or simulated in tests)."""
        self.sc = scenario
        self.clock = clock
        self.hil = scenario.hil
        self.link = link
        self.mode = mode
        self.plant = Plant.from_scenario(scenario)
        self.rng = np.random.default_rng(scenario.seed)
        self.sensor_rng = np.random.default_rng([scenario.seed, 1])
        self.sensors = SensorModel(
            get_profile(self.hil.sensors),
            Origin(self.hil.origin_lat_deg, self.hil.origin_lon_deg, self.hil.origin_alt_m),
        )
        check_vessel_profile(self.hil.vessel_profile, mode, "hil.vessel_profile")
        # what the receiver reports of its fix; "none" reports 1 mm, not 0 (read as "not reported")
        self.gnss = gnss_report(self.hil.sensors, self.sensors.profile)
        self._fix_h_acc = None if self.sensors.profile.h_acc_m > 0 else self.gnss.h_acc_m
        self.services = None
        self.vessel = make_vessel(self.hil, mode, lambda t, text, level: self._event(t, text, level),
                                  fix_ok=lambda: self.services is not None and self.services.fix_ok())
        self.rover = self.vessel.name == "ardupilot-rover"
        self._mission_now = lambda: 0.0  # the vessel's clock now (s): set by the loops
        self.services = VehicleServices(self.vessel, link, self.hil, self.gnss, separate_datagrams=self.rover,
                                        now_s=lambda: self._mission_now())
        thrust_lim, steer_lim = command_limits(scenario)  # the autopilot's, from the same rule
        on_message = self.services.handle
        if can is not None:
            self.commands = CanCommandSource(link, can[0], can[1], scenario.physics_step_s, thrust_lim, steer_lim,
                                             self._event, on_message)
        elif self.rover:
            self.commands = RoverCommandSource(link, self.hil, thrust_lim, steer_lim, self._event, self.vessel,
                                               on_message)
        else:
            self.commands = MavlinkCommandSource(link, self.hil, thrust_lim, steer_lim, self._event, on_message)
        self.can_nodes = self.commands.nodes
        # one row per vessel step, handed over about once a second (RowLog) to the sinks
        # the app attaches (history file, recorder): nothing per step kept for the whole run
        rate = scenario.control_rate_hz if mode == "lockstep" else self.hil.ins_rate_hz
        self.rows = RowLog(EMULATOR_ROW, chunk_rows=round(rate))
        self._sent = (math.nan,) * 6
        self._hb_frames = None  # lockstep: the step's heartbeat frames, to lead its state datagram
        self.recorder = None
        self.latency_ms: list[float] = []  # state sent -> its command received: the latest few,
        self.latency_hist = LogHistogram()  # then counted here (bounded)
        # lockstep's retransmits: the timeout (s), the latencies (s) it follows (a ring), the counts
        self.rto_s = RTO_MAX_S
        self._rtt = [0.0] * RTO_WINDOW
        self._rtt_i = 0
        self._rtt_full = False
        self.retransmits = 0  # state datagrams re-sent (also on the command source: its counts)
        self._last_hb_wall = -math.inf

    commands_ok = property(lambda self: self.commands.commands_ok)
    commands_bad = property(lambda self: self.commands.commands_bad)
    watchdog_events = property(lambda self: self.commands.watchdog_events)

    # ---------------------------------------------------------------- publishing
    def _publish(self, pst, t_s: float, step: int, prev_ship) -> None:
        """The INS sample of this step, measured and sent (profile "hil")."""
        self._send_state(self._measure(pst, t_s, step, prev_ship), step)

    def _measure(self, pst, t_s: float, step: int, prev_ship):
        """The INS sample of this step (the sensor noise is drawn here, once
        per step, whatever the profile); the services' latest sample and fix."""
        ship = pst.ship
        dt = self.sc.control_period_s if self.mode == "lockstep" else 1.0 / self.hil.ins_rate_hz
        if prev_ship is None:
            ax = ay = 0.0
        else:  # body accelerations u' - r v, v' + r u by a backward difference
            ax = (ship.u - prev_ship.u) / dt - ship.r * ship.v
            ay = (ship.v - prev_ship.v) / dt + ship.r * ship.u
        vs = self.sensors.measure(self.sensor_state, ship, (ax, ay), t_s, None, self._noise.take())
        self._sent = (vs.x_m, vs.y_m, vs.psi_rad, vs.u_m_s, vs.v_m_s, vs.r_rad_s)
        services = self.services
        services.latest = vs
        if step % self._gnss_every == 0:
            services.latest_fix = vs if self._fix_h_acc is None else vs._replace(h_acc_m=self._fix_h_acc)
        return vs

    def _send_state(self, vs, step: int) -> None:
        mav = self.link.mav
        # GPS_RAW_INT leads the datagram (the fix state before the sample it qualifies), so it
        # is packed first too: the sequence numbers then run in the order the frames go out
        try:
            gps = encode_gps(mav, self.services.latest_fix, **self._gps_quality) if step % self._gnss_every == 0 else None
            frames = encode_state(mav, vs)
        except ValueError as exc:  # nothing non-finite or out of the messages' range is ever sent
            raise DivergedError(
                f"the vessel's sample {step} cannot be sent: {exc}: the plant diverged (an initial state, "
                "load or current beyond what the model holds?)") from None
        if gps is not None:
            frames.insert(0, gps)
        hb = self._hb_frames
        if hb is not None:  # lockstep: this step's heartbeat leads its state (re-sent with it)
            frames[0:0] = hb
            self._hb_frames = None
        # one datagram per INS sample: several MAVLink frames in one UDP
        # packet is ordinary (MAVLink routers do it) and saves syscalls
        self._last_datagram = b"".join(frames)
        self.link.send(self._last_datagram)

    def _heartbeat(self, t_s: float, bundle: bool = False) -> None:
        """HEARTBEAT (with the profile's autopilot, mode and state) and, under
        "hil", SYSTEM_TIME (the rover streams it in EXTRA3). In lockstep the
        ground station's extras and answers go out here too, and only here
        (before the heartbeat); ``bundle``: the two frames wait in
        ``_hb_frames`` to lead the step's state datagram (re-sent with it)."""
        mav = self.link.mav
        if self.mode == "lockstep":
            self._mission_now = lambda: t_s
            self.services.tick(t_s)
            self._last_hb_wall = self.clock.now()
        ap, base, custom, status = self.vessel.heartbeat()
        frames = [encode_heartbeat(mav, mavlink2.MAV_TYPE_SURFACE_BOAT, ap, base, custom, status)]
        if not self.rover:
            frames.append(encode_system_time(mav, int(time.time() * 1e6), int(t_s * 1000)))
        if bundle:
            self._hb_frames = frames
            return
        for f in frames:
            self.link.send(f)

    def _record(self, stamp_us, pst, info, cmd_n, watchdog) -> None:
        self.rows.append(self._row(stamp_us, pst, info, cmd_n, watchdog))

    def _row(self, stamp_us, pst, info, cmd_n, watchdog) -> tuple:
        """The step's row, of the values as they are now (lockstep appends it later)."""
        s = pst.ship
        self.services.throttle_n = cmd_n[0]
        v = self.vessel
        return (stamp_us, *s, info.tau_u_N, info.tau_r_Nm, info.w_u, info.w_v, info.w_r, *cmd_n, float(watchdog),
                *self._sent, *self.commands.record_fields(), float(v.armed), float(v.custom_mode))  # fmt: skip

    def _event(self, t: float, text: str, level: str = "INFO", wire: bool = True) -> None:
        """An event: on the console, in the recording and (``wire``) as a
        STATUSTEXT to whoever listens on the link."""
        print(f"plant-emulator: {text} (t = {t:.2f} s)", file=sys.stderr, flush=True)
        if self.recorder is not None:
            self.recorder.event(t, f"vessel: {text}", level)
        if wire and self.services is not None:
            self.services.statustext(text, level)

    # ---------------------------------------------------------------- loops
    def run(self, duration_s: float) -> None:
        self.sensor_state = self.sensors.initial(self.sensor_rng)
        self._noise = NoiseBlocks(self.sensor_rng)  # after the bias: the per-sample noise, drawn in blocks
        self._gnss_every = max(1, round(self.hil.ins_rate_hz / self.hil.gnss_rate_hz))
        self._gps_quality = self.gnss.fields()
        # the loop allocates only short-lived tuples and the per-step rows:
        # freeze start-up objects and collect the young generation rarely
        gc.collect()
        gc.freeze()
        gc.set_threshold(50_000, 20, 1000)
        self._hb_frames = None
        self.loop_start = self.clock.now()
        self.loop_wall_s = 0.0
        self.first_answer_wall = None
        try:
            if self.mode == "lockstep":
                self._run_lockstep(duration_s)
            else:
                self._run_realtime(duration_s)
        finally:
            # lockstep: from the first command on (the autopilot's start-up is not
            # the bridge's throughput); realtime: the whole loop
            start = (self.first_answer_wall or self.loop_start) if self.mode == "lockstep" else self.loop_start
            self.loop_wall_s = self.clock.now() - start

    def _run_lockstep(self, duration_s: float) -> None:
        Ts = self.sc.control_period_s
        n_steps = int(round(duration_s / Ts))
        src = self.commands
        pst = self.plant.initial(self.rng)
        prev = None
        last_hb = -1.0
        row = None  # the last step's row: appended once the next state is out, off the critical path
        lat = timed = None  # the last answer's latency (s), and whether it times the round trip
        try:
            for k in range(n_steps):
                t = k * Ts
                stamp = int(round(t * 1e6))
                if t - last_hb >= 1.0:
                    self._heartbeat(t, bundle=True)
                    last_hb = t
                self._publish(pst, t, k, prev)
                src.after_publish(pst)
                t_pub = self.clock.now()  # the state (and the CAN nodes' feedback) are out
                # while the autopilot computes: the last step's row (and a chunk's hand-over), its
                # answer's latency, what the next step needs of time alone, the next sample's noise
                if row is not None:
                    self.rows.append(row)
                    row = None
                if lat is not None:
                    self._latency(lat * 1e3)
                    if timed:  # Karn: a re-sent state's answer times nothing
                        self._rtt_sample(lat)
                    lat = None
                self.plant.prepare(pst, Ts)
                self._noise.refill()
                resent = self.retransmits
                self._await_answer(t, k, lambda timeout: src.answer(t, stamp, timeout), src.what)
                d = src.lockstep_demand(t)
                now = self.clock.now()
                lat, timed = now - t_pub, resent == self.retransmits
                if self.first_answer_wall is None:
                    self.first_answer_wall = now
                prev = pst.ship
                pst2, info = self.plant.transition(pst, d.act, Ts, self.rng)
                row = self._row(stamp, pst, info, d.applied_n, d.watchdog)  # the values as they are now
                pst = pst2
            if n_steps > 0:  # the state after the last step: tells the autopilot its last answer came
                self._publish(pst, n_steps * Ts, n_steps, prev)
        finally:
            if row is not None:  # whatever ended the loop, the last step's row is kept
                self.rows.append(row)
            if lat is not None:
                self._latency(lat * 1e3)

    def _rtt_sample(self, lat_s: float) -> None:
        """One answer latency (s); every RTO_WINDOW of them the timeout follows their median."""
        i = self._rtt_i
        self._rtt[i] = lat_s
        i += 1
        if i == RTO_WINDOW:
            i = 0
            self._rtt_full = True
        self._rtt_i = i
        if i == 0 or not self._rtt_full and i in (1, 8):  # soon after the start, then every window
            self.rto_s = retransmit_timeout(self._rtt if self._rtt_full else self._rtt[:i])

    def _await_answer(self, t: float, k: int, try_answer, what: str) -> None:
        """Lockstep: call ``try_answer(timeout)`` until it answers the state of
        step ``k``, re-sending that state (the same bytes: the sensor noise is
        drawn once) when no answer came within the retransmit timeout
        (``rto_s``, doubled at each re-send of the step, at most RTO_MAX_S; a
        command source whose commands do not name the state they answer
        (``stamped`` False) is re-sent every RTO_MAX_S, as its answer could not
        be told from a late one). After a second without a heartbeat (an
        outage, or an autopilot restarting) the heartbeat and the last fix go
        out before the state, so a restarted autopilot finds the vessel.
        LockstepStall after the connect (first step) or lockstep timeout."""
        limit = self.hil.connect_timeout_s if k == 0 else self.hil.lockstep_timeout_s
        now = self.clock.now()
        rto = self.rto_s if self.commands.stamped else RTO_MAX_S
        deadline, resend = now + limit, now + rto
        while True:
            if try_answer(min(0.05, max(0.0, (resend if resend < deadline else deadline) - now))):
                return
            now = self.clock.now()
            if now > deadline:
                hint = trust_hint(self.link) if k == 0 else ""  # never answered: signing or the source lock?
                raise LockstepStall(f"lockstep: no {what} answering t = {t:.3f} s within {limit:g} s{hint}")
            if now >= resend:
                if now - self._last_hb_wall >= 1.0:
                    self._heartbeat(t)
                    fix = self.services.latest_fix
                    if fix is not None:
                        self.link.send(encode_gps(self.link.mav, fix, **self._gps_quality))
                self.link.send(self._last_datagram)
                self.retransmits += 1
                self.commands.retransmits += 1
                rto = min(RTO_MAX_S, 2.0 * rto)
                resend = now + rto

    def _run_realtime(self, duration_s: float) -> None:
        """One tick per INS sample on the wall clock (times ``speed_factor``):
        the command in effect, the heartbeat (1 Hz), the services (answers,
        texts, the ground station's extras or the rover's streams: all before
        the state), the state (profile "hil"), one plant step; then commands
        and requests taken as they arrive until the next tick."""
        hil = self.hil
        src = self.commands
        services = self.services
        dt = 1.0 / hil.ins_rate_hz
        n_steps = int(round(duration_s / dt))
        period_wall = dt / hil.speed_factor
        pst = self.plant.initial(self.rng)
        prev = None
        published: dict[int, float] = {}  # stamp key -> wall time it was sent
        last_hb = -1.0
        busy_s = 0.0  # the loop's work (not its waiting) over the last second: SYS_STATUS.load
        load_since = self.clock.now()
        t_next = self.clock.now()
        for k in range(n_steps):
            t = k * dt
            tick_wall = self.clock.now()
            self._mission_now = mission_time = lambda: t + (self.clock.now() - tick_wall) * hil.speed_factor  # noqa: E731
            d = src.tick(t)
            vs = self._measure(pst, t, k, prev)
            if t - last_hb >= 1.0:
                self._heartbeat(t)
                last_hb = t
            services.tick(t)
            if not self.rover:  # the rover's state goes out in its streams (services.tick)
                self._send_state(vs, k)
            stamp_key = src.stamp_key(int(round(t * 1e6)))
            published[stamp_key] = self.clock.now()
            if len(published) > 64:
                del published[next(iter(published))]
            src.after_publish(pst)
            prev = pst.ship
            pst2, info = self.plant.transition(pst, d.act, dt, self.rng)
            self._record(int(round(t * 1e6)), pst, info, d.applied_n, d.watchdog)
            pst = pst2
            t_next += period_wall
            now = self.clock.now()
            busy_s += now - tick_wall
            if now - load_since >= 1.0:
                services.load_permille = round(1000.0 * busy_s / (now - load_since))
                busy_s, load_since = 0.0, now
            while True:  # until the next tick, take commands as they arrive
                now = self.clock.now()
                if now >= t_next:
                    break
                for key in src.take(mission_time, t_next - now, stamp_key):
                    sent = published.pop(key, None)
                    if sent is not None:
                        self._latency((self.clock.now() - sent) * 1e3)

    def _latency(self, ms: float) -> None:
        lat = self.latency_ms
        lat.append(ms)
        if len(lat) >= 4096:
            self.latency_hist.add(lat)
            del lat[:]

    def latency_histogram(self) -> LogHistogram:
        """Every sensor-to-command latency of the run (ms), counted."""
        self.latency_hist.add(self.latency_ms)
        del self.latency_ms[:]
        return self.latency_hist

    def history(self) -> dict[str, np.ndarray]:
        """The rows still held (all of them when no sink was attached: tests)."""
        return EMULATOR_ROW.arrays(self.rows)
