"""The plant emulator process: the ship, its environment, actuators and a
GNSS-aided INS, speaking MAVLink 2 as a boat does.

    plant-emulator --config SCENARIO.toml --connect URL [--mode lockstep|realtime]

Publishes HEARTBEAT (MAV_TYPE_SURFACE_BOAT) and SYSTEM_TIME at 1 Hz,
GPS_RAW_INT at the GNSS rate, GLOBAL_POSITION_INT, ATTITUDE,
LOCAL_POSITION_NED and HIGHRES_IMU at the INS rate. Takes
HIL_ACTUATOR_CONTROLS (profile "hil": channel 0 thrust, channel 1 rudder or yaw
moment, each -1..1 of the vessel's limits) or MANUAL_CONTROL (profile
"ardupilot": z throttle, y steering). A vessel-side watchdog brings thrust to
zero and the rudder amidships when no valid command came for ``watchdog_s``.
With ``--link can`` (hil.command_link) the commands come over CAN instead, to
the rudder and propulsion nodes of plant_emulator/can_nodes.py (DBC or
DroneCAN profile), which supervise them and publish their feedback.

* lockstep: publish the state of step k stamped with simulation time, wait for
  the command that answers it, then advance one control period. Repeatable.
* realtime: on the wall clock (times ``speed_factor``), publishing from the
  start whether or not an autopilot listens, the latest valid command applied.
"""

from __future__ import annotations

import argparse
import gc
import math
import signal
import sys
import time

import numpy as np

from drivers.can_link import CanPort
from drivers.link import LinkError
from drivers.mav import mavlink2
from drivers.mavlink_codec import (
    decode_hil_actuator_controls,
    decode_manual_control,
    denormalise,
    normalise,
    encode_gps,
    encode_heartbeat,
    encode_state,
    encode_system_time,
)
from drivers.mavlink_link import MavLink
from plant_emulator.actuators import ActuatorCommand
from plant_emulator.plant import Plant
from plant_emulator.sensors import Origin, SensorModel, get_profile
from shiphil import can_setup, recording
from shipbase.config import ConfigError, load_scenario

from shipbase.errors import EXIT_FAILED, EXIT_USAGE, UsageError  # noqa: E402
SPIN_S = 0.001  # lockstep: busy-wait this long for the answer before sleeping

H_COLUMNS = (
    "stamp_us", "x", "y", "psi", "u", "v", "r", "tau_u", "tau_r",
    "w_u", "w_v", "w_r", "cmd_thrust", "cmd_steer", "watchdog",
    "sens_x", "sens_y", "sens_psi", "sens_u", "sens_v", "sens_r",
    "can_thrust_demand", "can_rudder_demand", "can_safe_propulsion", "can_safe_rudder",
    "can_node_rx", "can_node_faults",
)  # fmt: skip
_NO_CAN = (math.nan, math.nan, 0.0, 0.0, 0, 0)


class _Stop(Exception):
    pass


def _on_signal(signum, frame):
    raise _Stop()


class Emulator:
    """The vessel side; I/O at the edges of :class:`plant_emulator.plant.Plant`."""

    def __init__(self, scenario, link: MavLink, mode: str, can=None) -> None:
        """``can``: (CanPort, DbcNodes or DroneCanNodes) when commands come over CAN."""
        self.sc = scenario
        self.can_port, self.can_nodes = can if can is not None else (None, None)
        self.can_status_errors = 0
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
        lim = scenario.vessel.limits
        self.thrust_lim = (lim.tau_u_min_N, lim.tau_u_max_N)
        if self.plant.actuators.kind == "ideal":
            self.steer_lim = (-lim.tau_r_max_Nm, lim.tau_r_max_Nm)
        else:
            rm = scenario.vessel.propeller_rudder.rudder_max_rad
            self.steer_lim = (-rm, rm)
        self.rows: list[tuple] = []
        self._sent = (math.nan,) * 6
        self.recorder = None
        self.latency_ms: list[float] = []  # state sent -> its command received
        self.watchdog_events = 0
        self.commands_ok = 0
        self.commands_bad = 0

    # ---------------------------------------------------------------- commands
    def _decode(self, msg) -> tuple[int | None, float, float] | None:
        """(answered stamp or None, thrust, steer) in -1..1, or None if not a valid command."""
        t = msg.get_type()
        if self.hil.command_profile == "hil" and t == "HIL_ACTUATOR_CONTROLS":
            c = decode_hil_actuator_controls(msg)
            if c is None:
                self.commands_bad += 1
                return None
            return c.time_usec, c.thrust, c.steer
        if self.hil.command_profile == "ardupilot" and t == "MANUAL_CONTROL":
            c = decode_manual_control(msg)
            if c is None or c.target_system != self.hil.vessel_system_id:
                self.commands_bad += 1
                return None
            return None, c.thrust, c.steer
        return None

    def _actuator_command(self, thrust: float, steer: float) -> ActuatorCommand:
        return ActuatorCommand(denormalise(thrust, *self.thrust_lim), denormalise(steer, *self.steer_lim))

    # ---------------------------------------------------------------- publishing
    def _publish(self, pst, t_s: float, step: int, prev_ship) -> None:
        ship = pst.ship
        dt = self.sc.control_period_s if self.mode == "lockstep" else 1.0 / self.hil.ins_rate_hz
        if prev_ship is None:
            ax = ay = 0.0
        else:  # body accelerations u' - r v, v' + r u by a backward difference
            ax = (ship.u - prev_ship.u) / dt - ship.r * ship.v
            ay = (ship.v - prev_ship.v) / dt + ship.r * ship.u
        vs = self.sensors.measure(self.sensor_state, ship, (ax, ay), t_s, self.sensor_rng)
        self._sent = (vs.x_m, vs.y_m, vs.psi_rad, vs.u_m_s, vs.v_m_s, vs.r_rad_s)
        mav = self.link.mav
        gnss_every = max(1, round(self.hil.ins_rate_hz / self.hil.gnss_rate_hz))
        frames = encode_state(mav, vs)
        if step % gnss_every == 0:
            frames.insert(0, encode_gps(mav, vs))
        # one datagram per INS sample: several MAVLink frames in one UDP
        # packet is ordinary (MAVLink routers do it) and saves syscalls
        self._last_datagram = b"".join(frames)
        self.link.send(self._last_datagram)

    def _heartbeat(self, t_s: float) -> None:
        mav = self.link.mav
        self.link.send(
            encode_heartbeat(
                mav,
                mavlink2.MAV_TYPE_SURFACE_BOAT,
                mavlink2.MAV_AUTOPILOT_GENERIC,
                base_mode=mavlink2.MAV_MODE_FLAG_HIL_ENABLED,
            )
        )
        self.link.send(encode_system_time(mav, int(time.time() * 1e6), int(t_s * 1000)))

    def _record(self, stamp_us, pst, info, cmd_n, watchdog) -> None:
        s = pst.ship
        nodes = self.can_nodes
        if nodes is None:
            can = _NO_CAN
        else:
            sp, sr = nodes.safe()
            can = (*nodes.demands(), float(sp), float(sr), nodes.rx_frames, sum(nodes.faults_sent.values()))
        self.rows.append(
            (stamp_us, *s, info.tau_u_N, info.tau_r_Nm, info.w_u, info.w_v, info.w_r, *cmd_n, float(watchdog),
             *self._sent, *can)
        )  # fmt: skip

    # ---------------------------------------------------------------- CAN nodes
    def _can_take(self, t: float, timeout_s: float = 0.0, limit: int = 1000) -> list:
        """Feed the queued CAN frames (at most ``limit``) to the nodes; the
        commands accepted as new."""
        out = []
        for msg in self.can_port.receive(timeout_s, limit):
            c = self.can_nodes.handle(msg, t)
            if c is not None:
                out.append(c)
        self._can_flush(t)
        return out

    def _can_send(self, frame) -> None:
        """A frame as (id, data) of the DBC profile, or a can.Message (DroneCAN)."""
        if isinstance(frame, tuple):
            self.can_port.send(*frame)
        else:
            self.can_port.send_message(frame)

    def _can_flush(self, t: float) -> None:
        nodes = self.can_nodes
        for frame in nodes.outbox:
            self._can_send(frame)
        nodes.outbox.clear()
        for te, text, level in nodes.events:
            self._event(te, f"CAN {text}", level)
        nodes.events.clear()

    def _can_status(self, pst) -> None:
        a = pst.actuators
        try:
            frames = self.can_nodes.status(a.thrust_N, a.steer)
        except ValueError as exc:  # a value the frame cannot carry: counted, never fatal
            self.can_status_errors += 1
            if self.can_status_errors == 1:
                self._event(pst.steps * self.sc.physics_step_s, f"CAN status frame not sent: {exc}", "WARN")
            return
        for frame in frames:
            self._can_send(frame)

    def _can_command(self) -> tuple[tuple[float, float], ActuatorCommand]:
        """The nodes' demands: (normalised for the record, the actuator command)."""
        thrust, rudder = self.can_nodes.demands()
        return (normalise(thrust, *self.thrust_lim), normalise(rudder, *self.steer_lim)), \
            ActuatorCommand(thrust, rudder)

    def _event(self, t: float, text: str, level: str = "INFO") -> None:
        print(f"plant-emulator: {text} (t = {t:.2f} s)", file=sys.stderr, flush=True)
        if self.recorder is not None:
            self.recorder.event(t, f"vessel: {text}", level)

    def record_to(self, recorder) -> None:
        from shiphil import recording as rec

        self.recorder = recorder
        for ent, text in rec.scenario_texts(self.sc).items():
            recorder.static_text(ent, text)
        traj = self.sc.make_trajectory()
        recorder.static_map(rec.reference_path(traj, self.sc.duration_s), self.sc.vessel.length_m, self.sc.vessel.beam_m)
        emap = {**rec.EMULATOR_MAP, **(rec.EMULATOR_CAN_MAP if self.can_nodes is not None else {})}
        recorder.attach(self.rows, 0, rec.columns_for(H_COLUMNS, emap), pose=(1, 2, 3), time_scale=1e-6)

    # ---------------------------------------------------------------- loops
    def run(self, duration_s: float) -> None:
        self.sensor_state = self.sensors.initial(self.sensor_rng)
        # the loop allocates only short-lived tuples and the per-step rows:
        # freeze start-up objects and collect the young generation rarely
        gc.collect()
        gc.freeze()
        gc.set_threshold(50_000, 20, 1000)
        self.loop_start = time.perf_counter()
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
            self.loop_wall_s = time.perf_counter() - start

    def _run_lockstep(self, duration_s: float) -> None:
        Ts = self.sc.control_period_s
        n_steps = int(round(duration_s / Ts))
        pst = self.plant.initial(self.rng)
        prev = None
        last_hb = -1.0
        for k in range(n_steps):
            t = k * Ts
            stamp = int(round(t * 1e6))
            if t - last_hb >= 1.0:
                self._heartbeat(t)
                last_hb = t
            self._publish(pst, t, k, prev)
            t_pub = time.perf_counter()
            if self.can_nodes is None:
                answer = self._await_answer(t, k, lambda timeout: self._mav_answer(stamp, timeout), "command")
                cmd_n = (answer[1], answer[2])
                act, watchdog = self._actuator_command(*cmd_n), False
            else:
                self._can_status(pst)
                t_pub = time.perf_counter()  # the state and the feedback are out
                want = (stamp // 1000) & 0xFFFF
                self._await_answer(t, k, lambda timeout: self._can_answered(t, want, timeout), "CAN command")
                self.can_nodes.tick(t)
                self._can_flush(t)
                cmd_n, act = self._can_command()
                watchdog = any(self.can_nodes.safe())
            self.latency_ms.append((time.perf_counter() - t_pub) * 1e3)
            if self.first_answer_wall is None:
                self.first_answer_wall = time.perf_counter()
            prev = pst.ship
            pst2, info = self.plant.transition(pst, act, Ts, self.rng)
            self._record(stamp, pst, info, cmd_n, watchdog)
            pst = pst2

    def _await_answer(self, t: float, k: int, try_answer, what: str):
        """Lockstep: call ``try_answer(timeout)`` until it returns the answer to
        the state of step ``k``, re-sending that state (the same bytes: the
        sensor noise is drawn once) every 0.2 s in case the autopilot was not
        listening yet; RuntimeError after the connect (first step) or lockstep
        timeout."""
        limit = self.hil.connect_timeout_s if k == 0 else self.hil.lockstep_timeout_s
        now = time.monotonic()
        deadline, resend = now + limit, now + 0.2
        while True:
            answer = try_answer(min(0.05, max(0.0, deadline - now)))
            if answer is not None:
                return answer
            now = time.monotonic()
            if now > deadline:
                raise RuntimeError(f"lockstep: no {what} answering t = {t:.3f} s within {limit:g} s")
            if now > resend:
                self._heartbeat(t)
                self.link.send(self._last_datagram)
                resend = now + 0.2

    def _mav_answer(self, stamp_us: int, timeout_s: float):
        """The MAVLink command answering ``stamp_us`` (or, without a stamp in
        the profile, the first valid one), waiting up to ``timeout_s``."""
        for msg in self.link.poll(timeout_s, spin_s=SPIN_S):
            d = self._decode(msg)
            if d is not None and (d[0] is None or d[0] == stamp_us):
                self.commands_ok += 1
                return d
        return None

    def _can_answered(self, t: float, want_ms: int, timeout_s: float) -> bool | None:
        """True once the nodes accepted the CAN command whose StampMs is
        ``want_ms`` (without a stamp signal, the first new command); busy-waits
        SPIN_S, then sleeps up to ``timeout_s`` on the bus and the MAVLink socket."""
        stamped = self.can_nodes.has_stamp
        spin_end = time.perf_counter() + SPIN_S
        while True:
            # one frame at a time: what follows the answer is the next step's
            for c in self._can_take(t, limit=1):
                if not stamped or c.stamp_ms == want_ms:
                    return True
            if time.perf_counter() >= spin_end:
                break
        self.link.poll(0.0)  # the autopilot's heartbeats: drained, not needed
        fd = self.link.fileno()
        self.can_port.wait([fd] if fd is not None else [], timeout_s)
        return None

    def _run_realtime(self, duration_s: float) -> None:
        hil = self.hil
        dt = 1.0 / hil.ins_rate_hz
        n_steps = int(round(duration_s / dt))
        period_wall = dt / hil.speed_factor
        pst = self.plant.initial(self.rng)
        prev = None
        cmd_n = (0.0, 0.0)
        last_cmd_t = -math.inf
        watchdog = True  # no command yet: neutral
        published: dict[int, float] = {}  # stamp -> wall time it was sent
        pending: list = []  # commands received since the last tick
        last_hb = -1.0
        t_next = time.perf_counter()
        can = self.can_nodes is not None
        for k in range(n_steps):
            t = k * dt
            tick_wall = time.perf_counter()
            if can:  # the nodes supervise their command stream themselves
                self.can_nodes.tick(t)
                self._can_flush(t)
                applied, act = self._can_command()
                watchdog = any(self.can_nodes.safe())
            else:
                for d in pending:
                    cmd_n = (d[1], d[2])
                    last_cmd_t = t
                pending.clear()
                stale = t - last_cmd_t > hil.watchdog_s
                if stale and not watchdog and last_cmd_t > -math.inf:
                    self.watchdog_events += 1
                    self._event(t, f"watchdog: no valid command for {hil.watchdog_s:g} s; thrust zero, "
                                   "rudder amidships", "WARN")
                if not stale and watchdog and last_cmd_t > -math.inf and k > 0:
                    self._event(t, "commands resumed")
                watchdog = stale
                applied = (0.0, 0.0) if watchdog else cmd_n
                act = self._actuator_command(*applied)
            if t - last_hb >= 1.0:
                self._heartbeat(t)
                last_hb = t
            self._publish(pst, t, k, prev)
            stamp_key = int(round(t * 1e6))
            if can:  # CAN commands name the state by the low 16 bits of its ms stamp
                stamp_key = (stamp_key // 1000) & 0xFFFF
            published[stamp_key] = time.perf_counter()
            if len(published) > 64:
                del published[next(iter(published))]
            if can:
                self._can_status(pst)
            prev = pst.ship
            pst2, info = self.plant.transition(pst, act, dt, self.rng)
            self._record(int(round(t * 1e6)), pst, info, applied, watchdog)
            pst = pst2
            t_next += period_wall
            fd = self.link.fileno()
            while True:  # until the next tick, take commands as they arrive
                now = time.perf_counter()
                if now >= t_next:
                    break
                if can:
                    self.can_port.wait([fd] if fd is not None else [], t_next - now)
                    t_frame = t + (time.perf_counter() - tick_wall) * hil.speed_factor
                    for c in self._can_take(t_frame):
                        self.commands_ok += 1
                        stamp_ms = getattr(c, "stamp_ms", -1)
                        if stamp_ms < 0:  # DroneCAN commands carry no stamp: they answer the latest state
                            stamp_ms = stamp_key
                        sent = published.pop(stamp_ms, None)
                        if sent is not None:
                            self.latency_ms.append((time.perf_counter() - sent) * 1e3)
                    self.link.poll(0.0)  # heartbeats from the autopilot: drained
                    continue
                for msg in self.link.poll(t_next - now):
                    d = self._decode(msg)
                    if d is None:
                        continue
                    self.commands_ok += 1
                    pending.append(d)
                    sent = published.pop(d[0], None) if d[0] is not None else None
                    if sent is not None:
                        self.latency_ms.append((time.perf_counter() - sent) * 1e3)

    def history(self) -> dict[str, np.ndarray]:
        arr = np.array(self.rows, dtype=np.float64).reshape(-1, len(H_COLUMNS))
        return {name: arr[:, i].copy() for i, name in enumerate(H_COLUMNS)}


def open_can_nodes(sc, config_path: str, args):
    """(CanPort, nodes) of the scenario's [can] section; ConfigError or
    CanPortError (one line) on anything wrong."""
    from plant_emulator.can_nodes import DbcNodes, DroneCanNodes

    codec = can_setup.check_can(sc, config_path)  # the DBC codec, None for DroneCAN
    cfg = sc.can
    if cfg.profile == "dronecan":
        nodes = DroneCanNodes(cfg, sc.vessel)
    else:
        nodes = DbcNodes(cfg, codec, sc.vessel)
    port = CanPort.open(cfg, interface=args.can_interface, channel=args.can_channel)
    return port, nodes


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="plant-emulator", description=__doc__.split("\n\n")[0])
    p.add_argument("--config", required=True, help="scenario TOML")
    p.add_argument("--connect", required=True, help="MAVLink connection string, e.g. udpout:127.0.0.1:14550")
    p.add_argument("--mode", choices=["lockstep", "realtime"], default="realtime")
    p.add_argument("--duration", type=float, metavar="S")
    p.add_argument("--sensors", choices=["none", "rtk-ins", "standalone-gnss"])
    p.add_argument("--profile", choices=["hil", "ardupilot"], help="command profile")
    can_setup.add_arguments(p)
    p.add_argument("--history", metavar="PATH.npz", help="write the ground truth per step here")
    recording.add_arguments(p, peer="autopilot")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    signal.signal(signal.SIGTERM, _on_signal)
    try:
        sc = load_scenario(args.config, duration_s=args.duration)
        upd = {k: v for k, v in (("sensors", args.sensors), ("command_profile", args.profile),
                                  ("command_link", args.link)) if v}
        if upd:
            sc = sc.model_copy(update={"hil": sc.hil.model_copy(update=upd)})
        if args.mode == "lockstep" and abs(sc.hil.ins_rate_hz - sc.control_rate_hz) > 1e-9:
            raise ConfigError(
                f"{args.config}: hil.ins_rate_hz: {sc.hil.ins_rate_hz!r}: must equal control_rate_hz in lockstep"
            )
        can = open_can_nodes(sc, args.config, args) if sc.hil.command_link == "can" else None
        try:
            link = MavLink.open(args.connect, sc.hil.vessel_system_id, sc.hil.vessel_component_id)
        except LinkError:
            if can is not None:
                can[0].close()
            raise
    except UsageError as exc:  # config, link, bus: the user's mistake, one line
        print(f"plant-emulator: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    emu = Emulator(sc, link, args.mode, can=can)
    recorder = recording.from_arguments(args)
    if recorder is not None:
        emu.record_to(recorder)
    rc = 0
    try:
        emu.run(sc.duration_s)
    except (_Stop, KeyboardInterrupt):
        print("plant-emulator: stopped by signal", file=sys.stderr)
    except RuntimeError as exc:
        print(f"plant-emulator: {exc}", file=sys.stderr)
        rc = EXIT_FAILED
    finally:
        link.close()
        if can is not None:
            can[0].close()
        if recorder is not None:
            recorder.close()  # every row up to the stop, and the footer
        if args.history:
            np.savez(
                args.history,
                **emu.history(),
                latency_ms=np.array(emu.latency_ms, dtype=np.float64),
                watchdog_events=emu.watchdog_events,
                loop_wall_s=emu.loop_wall_s,
                commands_ok=emu.commands_ok,
                commands_bad=emu.commands_bad,
                **(can[1].counts() if can is not None else {}),
                **({"can_status_errors": emu.can_status_errors} if can is not None else {}),
                **({f"can_port_{k}": v for k, v in can[0].stats().items()} if can is not None else {}),
                **{f"link_{k}": v for k, v in link.stats().items()},
            )
    return rc


if __name__ == "__main__":
    sys.exit(main())
