"""The autopilot process: NFTSMC (or SMC) at a fixed rate against a vessel's
MAVLink link, emulated or real.

    autopilot --config FILE --connect URL [--mode lockstep|realtime]

Waits for the vessel's HEARTBEAT and a valid fix (with a timeout), takes the
local origin from config or from the first fix, turns the INS output into the
controller's state (floats preferred), checks every sample for freshness and
validity, runs the controller and sends commands in the configured profile,
over MAVLink or (``--link can``) over CAN (autopilot/can_output.py).

Failsafe: no fresh sample for ``stale_s`` or an invalid one (fix lost, a
position jump beyond the gate) sends the neutral command (zero thrust, rudder
amidships) and raises an alarm; fresh valid samples resume control with the
controller state re-initialised. Every transition is printed and counted.

Clock modes, one loop body:
* lockstep: the clock is the vessel's stamps; every state sample is answered
  with a command naming it (HIL_ACTUATOR_CONTROLS.time_usec).
* realtime: a fixed-rate loop on absolute deadlines; lateness, compute time and
  overruns are measured.

This module never imports plant_emulator.
"""

from __future__ import annotations

import argparse
import gc
import math
import select
import signal
import sys
import time

import numpy as np

from autopilot.controller import Measured
from autopilot.core import AutopilotCore
from drivers.can_link import CanPort
from drivers.geodesy import LocalTangentPlane
from drivers.link import LinkError
from drivers.mav import mavlink2
from drivers.mavlink_codec import (
    HilCommand,
    StateAssembler,
    encode_heartbeat,
    encode_hil_actuator_controls,
    encode_manual_control,
    normalise,
)
from drivers.mavlink_link import MavLink
from shiphil import can_setup, recording
from shipbase.config import load_scenario

from shipbase.errors import EXIT_FAILED, EXIT_USAGE, UsageError  # noqa: E402
SPIN_S = 0.001  # lockstep: busy-wait this long for the next sample before sleeping

A_COLUMNS = (
    "t", "stamp_us", "x", "y", "psi", "u", "v", "r",
    "x_d", "y_d", "dx_d", "dy_d",
    "x_e", "y_e", "u_e", "v_e", "alpha_u", "alpha_v", "s1", "s2",
    "branch_u", "branch_v", "guard",
    "tau_u_cmd", "tau_r_cmd", "thrust_n", "steer_n", "saturated", "failsafe",
    "lateness_ms", "compute_us", "n_rx_frames", "n_bad_frames", "n_tx_commands",
    "fb_rudder", "fb_thrust", "fb_rpm", "fb_fault", "n_can_rx", "n_can_bad",
    "mode", "d_u", "d_v", "d_r",
)  # fmt: skip


_NO_CAN = (math.nan, math.nan, math.nan, 0, 0, 0)
_NO_CORE = (math.nan, math.nan, math.nan, math.nan)


class _Stop(Exception):
    pass


def _on_signal(signum, frame):
    raise _Stop()


class Autopilot:
    def __init__(self, scenario, link: MavLink, mode: str, controller: str | None = None,
                 can_out=None) -> None:
        self.sc = scenario
        self.can_out = can_out  # commands over CAN (autopilot/can_output.py), else MAVLink
        self.hil = scenario.hil
        self.link = link
        self.mode = mode
        self.core = AutopilotCore.from_scenario(scenario, controller)
        self.ctrl = self.core.ctrl
        self.traj = self.core.traj
        lim = scenario.vessel.limits
        self.thrust_lim = (lim.tau_u_min_N, lim.tau_u_max_N)
        if self.core.alloc is None:
            self.steer_lim = (-lim.tau_r_max_Nm, lim.tau_r_max_Nm)
        else:
            rm = scenario.vessel.propeller_rudder.rudder_max_rad
            self.steer_lim = (-rm, rm)
        self.asm = StateAssembler(source_system=self.hil.vessel_system_id)
        # decode only what the autopilot acts on (HIGHRES_IMU, SYSTEM_TIME are skipped)
        link.wanted = frozenset(
            getattr(mavlink2, f"MAVLINK_MSG_ID_{n}")
            for n in ("HEARTBEAT", "GPS_RAW_INT", "GLOBAL_POSITION_INT", "ATTITUDE", "LOCAL_POSITION_NED")
        )
        self.Ts = scenario.control_period_s
        self.rows: list[tuple] = []
        self.offset = None  # vessel local frame -> our frame (n, e)
        self.plane = None
        self.failsafe = True
        self.failsafe_events = 0
        self.recoveries = 0
        self.alarms: list[str] = []
        self.cstate = self.core.initial()
        self.last_est = None
        self.last_est_wall = -math.inf
        self.jump_rejects = 0
        self._jump_track = None  # (last est, its xy, stamp the agreeing run began) after a jump
        self._last_bad = None
        self._prev_stamp = None  # stamp of the previous new sample, valid or not
        self.overruns = 0
        self.tx_commands = 0
        self.first_stamp = None
        self.recorder = None
        self._alarm_last: dict[str, float] = {}
        self.alarms_suppressed = 0

    # ---------------------------------------------------------------- events
    def _alarm(self, text: str, t: float | None = None, key: str | None = None) -> None:
        """Report an alarm; with ``key``, the same alarm at most once per second
        (a babbling bus must not flood the log)."""
        if key is not None:
            now = time.monotonic()
            if now - self._alarm_last.get(key, -math.inf) < 1.0:
                self.alarms_suppressed += 1
                return
            self._alarm_last[key] = now
        self.alarms.append(text)
        print(f"autopilot: ALARM: {text}", file=sys.stderr, flush=True)
        if self.recorder is not None:
            self.recorder.event(self._sim_time(t), f"ALARM: {text}", "WARN")

    def _sim_time(self, t: float | None) -> float:
        """The sim_time (vessel stamp, s) of the latest state, for events."""
        if self.last_est is not None:
            return self.last_est[0].time_usec / 1e6
        return 0.0 if t is None else t

    def record_to(self, recorder) -> None:
        from shiphil import recording as rec

        self.recorder = recorder
        for ent, text in rec.scenario_texts(self.sc).items():
            recorder.static_text(ent.replace("/static/", "/static/autopilot_"), text)
        if self.can_out is not None:
            co = self.can_out
            recorder.static_text("/static/can", (
                f"commands over CAN, profile {co.profile}\nbus: {co.port.description}\n"
                f"frame log: {co.port.log_path or 'none'}\n"
                f"node command timeout {self.sc.can.command_timeout_s:g} s, frozen counter after "
                f"{self.sc.can.frozen_frames} frames, rudder safe state: {self.sc.can.rudder_safe}"
            ))
        amap = {**rec.AUTOPILOT_MAP, **(rec.AUTOPILOT_CAN_MAP if self.can_out is not None else {})}
        recorder.attach(self.rows, 1, rec.columns_for(A_COLUMNS, amap), time_scale=1e-6)

    def _enter_failsafe(self, why: str, t: float) -> None:
        if not self.failsafe:
            self.failsafe = True
            self.failsafe_events += 1
            self._alarm(f"failsafe at t = {t:.2f} s: {why}; neutral command", t)

    def _leave_failsafe(self, t: float) -> None:
        if self.failsafe:
            self.failsafe = False
            self.cstate = self.core.initial()
            if self.rows:  # not the initial engagement
                self.recoveries += 1
                print(f"autopilot: control resumed at t = {t:.2f} s (controller re-initialised)",
                      file=sys.stderr, flush=True)
            if self.recorder is not None:
                self.recorder.event(self._sim_time(t), f"mode: CONTROL ({self.ctrl.name}) at t = {t:.2f} s")

    # ---------------------------------------------------------------- state
    def _frame(self, est):
        """Our local frame's (x, y) of an estimate; None until the origin is known."""
        if self.offset is None:
            if not est.fix_ok or est.lat_deg is None:
                return None
            if self.hil.origin == "config":
                self.plane = LocalTangentPlane(self.hil.origin_lat_deg, self.hil.origin_lon_deg, self.hil.origin_alt_m)
                n, e, _ = self.plane.geodetic_to_ned(est.lat_deg, est.lon_deg)
            else:
                self.plane = LocalTangentPlane(est.lat_deg, est.lon_deg, self.hil.origin_alt_m)
                n, e = 0.0, 0.0
            # the vessel's LOCAL_POSITION_NED origin may not be ours: offset once,
            # from the first fix (GLOBAL_POSITION_INT, 1e-7 deg ~ 1 cm)
            off = (n - est.x_m, e - est.y_m)
            if math.hypot(*off) < 0.05:
                off = (0.0, 0.0)  # same origin to within the fix's quantisation
            self.offset = off
            # from here on the position is LOCAL_POSITION_NED's and the fix state
            # GPS_RAW_INT's: GLOBAL_POSITION_INT need not be decoded any more
            if self.link.wanted is not None:
                self.link.wanted = self.link.wanted - {mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT}
        return est.x_m + self.offset[0], est.y_m + self.offset[1]

    @staticmethod
    def _miss(prev, pxy, est, xy) -> float:
        """Distance between a sample's position and the one predicted from the
        previous sample's velocity (m)."""
        dt = (est.time_usec - prev.time_usec) / 1e6
        vx = prev.u_m_s * math.cos(prev.psi_rad) - prev.v_m_s * math.sin(prev.psi_rad)
        vy = prev.u_m_s * math.sin(prev.psi_rad) + prev.v_m_s * math.cos(prev.psi_rad)
        return math.hypot(xy[0] - pxy[0] - vx * dt, xy[1] - pxy[1] - vy * dt)

    def _valid(self, est, xy, t: float) -> str | None:
        """Why this (new) sample cannot be used, or None."""
        if not est.fix_ok:
            return "fix lost"
        if self.last_est is not None:
            prev, pxy = self.last_est
            if est.time_usec < prev.time_usec:
                return "time went backwards"
            if self._prev_stamp is not None and (est.time_usec - self._prev_stamp) / 1e6 > self.hil.stale_s:
                # the vessel's clock jumped (or its stream paused) by more than
                # stale_s since the previous sample received: dead reckoning from
                # the last good one says nothing about this one, so no jump test
                return None
            miss = self._miss(prev, pxy, est, xy)
            if miss > self.hil.position_gate_m:
                return f"position jump of {miss:.1f} m (gate {self.hil.position_gate_m:g} m)"
        return None

    def _reacquired(self, est, xy) -> bool:
        """After a jump: believe the new position once the samples have agreed
        with each other for ``hil.jump_confirm_s`` (a GNSS reset that stays,
        not a burst of bad frames)."""
        c = self._jump_track
        if c is not None and self._miss(c[0], c[1], est, xy) <= self.hil.position_gate_m:
            start = c[2]
        else:
            start = est.time_usec
        self._jump_track = (est, xy, start)
        return (est.time_usec - start) / 1e6 >= self.hil.jump_confirm_s

    # ---------------------------------------------------------------- commands
    def _send(self, stamp_us: int, thrust: float, steer: float) -> tuple[float, float]:
        """Thrust (N) and steer (rad, or N m with ideal actuators) to the vessel."""
        tn = normalise(thrust, *self.thrust_lim)  # raises on NaN: never sent
        sn = normalise(steer, *self.steer_lim)
        if self.can_out is not None:  # thrust N and rudder rad, clipped into the DBC's ranges
            self.can_out.send(stamp_us, thrust, steer)
            self.tx_commands += 1
            return tn, sn
        mav = self.link.mav
        if self.hil.command_profile == "hil":
            frame = encode_hil_actuator_controls(mav, HilCommand(stamp_us, tn, sn))
        else:
            frame = encode_manual_control(mav, self.hil.vessel_system_id, tn, sn)
        self.link.send(frame)
        self.tx_commands += 1
        return tn, sn

    def _send_neutral(self, stamp_us: int) -> None:
        if self.can_out is not None:
            self.can_out.send_neutral(stamp_us)
            self.tx_commands += 1
            return
        self.link.send(
            encode_hil_actuator_controls(self.link.mav, HilCommand(stamp_us, 0.0, 0.0))
            if self.hil.command_profile == "hil"
            else encode_manual_control(self.link.mav, self.hil.vessel_system_id, 0.0, 0.0)
        )
        self.tx_commands += 1

    def _can_poll(self, t: float) -> None:
        for kind, text in self.can_out.poll(t):
            self._alarm(f"CAN: {text} at t = {t:.2f} s", t, key=kind)

    def _wait(self, timeout_s: float, t: float) -> list:
        """MAVLink messages within ``timeout_s``; with commands over CAN, the
        bus is watched meanwhile too and its frames are taken as they come."""
        if self.can_out is None:
            return self.link.poll(timeout_s)
        fds = [f for f in (self.link.fileno(), self.can_out.port.fileno()) if f is not None]
        if timeout_s > 0:
            select.select(fds, [], [], timeout_s)
        self._can_poll(t)
        return self.link.poll(0.0)

    # ---------------------------------------------------------------- one step
    def step(self, t: float, est, fresh: bool, lateness_ms: float) -> None:
        """One control step at mission time ``t`` with the latest estimate."""
        c0 = time.perf_counter_ns()
        stamp = est.time_usec if est is not None else 0
        if self.can_out is not None:  # the actuator nodes' feedback, faults, silence
            self._can_poll(t)
        ref = self.traj.sample(t)
        if not fresh or est is None:
            self._enter_failsafe(f"no fresh state for {self.hil.stale_s:g} s", t)
            self._send_neutral(stamp)
            self._row(t, stamp, None, ref, None, (0.0, 0.0), (0.0, 0.0), False, lateness_ms, c0)
            return
        if est is self._last_bad:
            self._send_neutral(stamp)  # the same invalid sample again: stay neutral
            self._row(t, stamp, None, ref, None, (0.0, 0.0), (0.0, 0.0), False, lateness_ms, c0)
            return
        if self.last_est is not None and est is self.last_est[0]:
            xy = self.last_est[1]  # no new sample this cycle: hold the last good one
        else:
            xy = self._frame(est)
            why = "no valid fix yet" if xy is None else self._valid(est, xy, t)
            self._prev_stamp = est.time_usec
            if why is not None and "jump" in why:
                self.jump_rejects += 1
                if self._reacquired(est, xy):
                    self._alarm(f"position re-acquired after a jump at t = {t:.2f} s")
                    why = None
            if why is not None:
                self._last_bad = est
                self._enter_failsafe(why, t)
                self._send_neutral(stamp)
                self._row(t, stamp, None, ref, None, (0.0, 0.0), (0.0, 0.0), False, lateness_ms, c0)
                if xy is not None and "jump" not in why:
                    self.last_est = (est, xy)
                return
            self._jump_track = None
            self.last_est = (est, xy)
        self._leave_failsafe(t)
        meas = Measured(xy[0], xy[1], est.psi_rad, est.u_m_s, est.v_m_s, est.r_rad_s)
        cs, out = self.core.step(self.cstate, meas, t)
        if not (math.isfinite(out.thrust_N) and math.isfinite(out.steer)):
            self._enter_failsafe("controller produced a non-finite command", t)
            self._send_neutral(stamp)
            return
        self.cstate = cs
        for text in out.alarms:
            self._alarm(f"{text} at t = {t:.2f} s", t)
        n = self._send(stamp, out.thrust_N, out.steer)
        self._row(t, stamp, out.est, out.ref, out.internals, (out.tau_u_N, out.tau_r_Nm), n, out.saturated,
                  lateness_ms, c0, (float(out.mode), *out.loads))

    def _row(self, t, stamp, meas, ref, it, cmd, n, sat, lateness_ms, c0, core=_NO_CORE) -> None:
        nan = math.nan
        m = meas if meas is not None else (nan,) * 6
        i = (
            (it.x_e, it.y_e, it.u_e, it.v_e, it.alpha_u, it.alpha_v, it.s1, it.s2,
             it.branch_u, it.branch_v, float(it.guard))
            if it is not None else (nan,) * 11
        )  # fmt: skip
        compute_us = (time.perf_counter_ns() - c0) / 1e3
        lk = self.link
        co = self.can_out
        fb = (
            (co.fb_rudder, co.fb_thrust, co.fb_rpm, co.fb_fault, co.port.rx_frames,
             sum(co.rejects.values()) + co.unknown_ids)
            if co is not None else _NO_CAN
        )  # fmt: skip
        self.rows.append(
            (t, stamp, *m, ref.x, ref.y, ref.dx, ref.dy, *i, *cmd, *n, float(sat),
             float(self.failsafe), lateness_ms, compute_us, lk.rx_frames, lk.bad_frames, self.tx_commands, *fb,
             *core)
        )  # fmt: skip

    # ---------------------------------------------------------------- loops
    def wait_for_vessel(self) -> None:
        """HEARTBEAT from the vessel and a first complete, fixed sample."""
        deadline = time.monotonic() + self.hil.connect_timeout_s
        seen_hb = False
        last_hb = 0.0
        while time.monotonic() < deadline:
            now = time.monotonic()
            if now - last_hb >= 1.0:
                self._heartbeat()
                last_hb = now
            for msg in self.link.poll(0.05):
                if msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == self.hil.vessel_system_id:
                    seen_hb = True
                est = self.asm.feed(msg)
                if est is not None and seen_hb and est.fix_ok and est.lat_deg is not None:
                    self.pending = est
                    return
        what = "HEARTBEAT" if not seen_hb else "valid fix"
        raise TimeoutError(
            f"no {what} from vessel system {self.hil.vessel_system_id} on "
            f"'{self.link.connection.url()}' within {self.hil.connect_timeout_s:g} s"
        )

    def _heartbeat(self) -> None:
        self.link.send(
            encode_heartbeat(self.link.mav, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID)
        )

    def run(self, duration_s: float) -> None:
        self.wait_for_vessel()
        gc.collect()
        gc.freeze()  # start-up objects out of the collector's way (link-notes)
        gc.set_threshold(50_000, 20, 1000)
        if self.mode == "lockstep":
            self._run_lockstep(duration_s)
        else:
            self._run_realtime(duration_s)

    def _run_lockstep(self, duration_s: float) -> None:
        n_steps = int(round(duration_s / self.Ts))
        est = self.pending
        self.first_stamp = est.time_usec
        last_hb = time.monotonic()
        k = 0
        idle_since = time.monotonic()
        while k < n_steps:
            if est is not None:
                t = (est.time_usec - self.first_stamp) / 1e6
                self.step(t, est, True, 0.0)
                k += 1
                est = None
                idle_since = time.monotonic()
                if k >= n_steps:
                    break
            now = time.monotonic()
            if now - last_hb >= 1.0:
                self._heartbeat()
                last_hb = now
            for msg in self.link.poll(0.05, spin_s=SPIN_S):
                e = self.asm.feed(msg)
                if e is not None:
                    est = e
            if est is None and time.monotonic() - idle_since > self.hil.lockstep_timeout_s:
                raise RuntimeError(
                    f"lockstep: vessel silent for {self.hil.lockstep_timeout_s:g} s after {k} steps"
                )

    def _run_realtime(self, duration_s: float) -> None:
        """Fixed rate on absolute deadlines, phase-locked to the INS stream.

        The deadlines are t0 + k * period. t0 starts 1 ms after the first
        sample's arrival and is pulled (half the error, at most 2 ms a cycle)
        towards a lead of 0.5 ms whenever the sample came more than 1 ms before
        its deadline or after it, so each step uses a sample about 1 ms old even
        if the vessel's clock drifts against ours. A sample not there at the
        deadline is waited for 1 ms (counted in the lateness).
        """
        period = self.Ts / self.hil.speed_factor
        n_steps = int(round(duration_s / self.Ts))
        latest = self.pending
        arrival = self.last_est_wall = time.perf_counter()
        t0 = arrival + 0.001
        used = None
        last_hb = t0
        for k in range(n_steps):
            deadline = t0 + k * period
            while True:  # wait for the deadline, taking messages meanwhile
                now = time.perf_counter()
                if now >= deadline:
                    break
                for msg in self._wait(min(deadline - now, 0.005), k * self.Ts):
                    e = self.asm.feed(msg)
                    if e is not None:
                        latest = e
                        arrival = self.last_est_wall = time.perf_counter()
            if latest is used:  # the sample is a little late: grace of 1 ms
                grace = deadline + 0.001
                while latest is used and time.perf_counter() < grace:
                    for msg in self._wait(max(0.0, grace - time.perf_counter()), k * self.Ts):
                        e = self.asm.feed(msg)
                        if e is not None:
                            latest = e
                            arrival = self.last_est_wall = time.perf_counter()
            wake = time.perf_counter()
            lateness = (wake - deadline) * 1e3
            if lateness > period * 1e3:
                self.overruns += 1
            fresh = (wake - self.last_est_wall) * self.hil.speed_factor <= self.hil.stale_s
            self.step(k * self.Ts, latest, fresh, lateness)
            if latest is not used:  # phase lock: aim at a lead of 0.5 ms
                lead = deadline - arrival
                if lead > 0.001 or lead < 0.0:
                    t0 -= max(-0.002, min(0.002, 0.5 * (lead - 0.0005)))
            else:
                t0 += 0.0005
            used = latest
            if wake - last_hb >= 1.0:
                self._heartbeat()
                last_hb = wake

    def history(self) -> dict[str, np.ndarray]:
        arr = np.array(self.rows, dtype=np.float64).reshape(-1, len(A_COLUMNS))
        return {name: arr[:, i].copy() for i, name in enumerate(A_COLUMNS)}

    def counters(self) -> dict[str, int]:
        can = self.can_out.counts() if self.can_out is not None else {}
        return {
            **can,
            "failsafe_events": self.failsafe_events,
            "recoveries": self.recoveries,
            "tx_commands": self.tx_commands,
            "overruns": self.overruns,
            "jump_rejects": self.jump_rejects,
            "alarms_suppressed": self.alarms_suppressed,
            "asm_rejected": self.asm.rejected,
            "asm_stale": self.asm.stale,
            "asm_ignored": self.asm.ignored,
            "asm_time_resets": self.asm.time_resets,
        }


def open_can_output(sc, config_path: str, args):
    """The CAN command output of the scenario's [can] section (ConfigError or
    CanPortError, one line, on anything wrong)."""
    from autopilot.can_output import DbcCommandOutput, DroneCanCommandOutput

    codec = can_setup.check_can(sc, config_path)  # the DBC codec, None for DroneCAN
    cfg = sc.can
    port = CanPort.open(cfg, interface=args.can_interface, channel=args.can_channel, log_path=args.can_log)
    lim = sc.vessel.limits
    rm = sc.vessel.propeller_rudder.rudder_max_rad
    thrust_lim = (lim.tau_u_min_N, lim.tau_u_max_N)
    if cfg.profile == "dronecan":
        return DroneCanCommandOutput(cfg, port, thrust_lim, (-rm, rm))
    return DbcCommandOutput(cfg, port, codec, thrust_lim, (-rm, rm))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autopilot", description="NFTSMC trajectory-tracking autopilot over MAVLink")
    p.add_argument("--config", required=True, help="scenario or autopilot TOML")
    p.add_argument("--connect", required=True, help="MAVLink connection string, e.g. udpin:127.0.0.1:14550")
    p.add_argument("--mode", choices=["lockstep", "realtime"], default="realtime")
    p.add_argument("--controller", choices=["nftsmc", "smc"])
    p.add_argument("--profile", choices=["hil", "ardupilot"], help="command profile")
    p.add_argument("--filter", choices=["auto", "none", "complementary", "ekf"], help="state filter (hil.state_filter)")
    p.add_argument("--sensors", choices=["none", "rtk-ins", "standalone-gnss"],
                   help="the vessel's sensor profile (hil.sensors): the navigation filter's noise")
    can_setup.add_arguments(p, log=True)
    p.add_argument("--duration", type=float, metavar="S")
    p.add_argument("--history", metavar="PATH.npz", help="write the per-step history here")
    recording.add_arguments(p, peer="emulator")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    signal.signal(signal.SIGTERM, _on_signal)
    try:
        sc = load_scenario(args.config, duration_s=args.duration)
        upd = {k: v for k, v in (("command_profile", args.profile), ("state_filter", args.filter),
                                  ("command_link", args.link), ("sensors", args.sensors)) if v}
        if upd:
            sc = sc.model_copy(update={"hil": sc.hil.model_copy(update=upd)})
        can_out = open_can_output(sc, args.config, args) if sc.hil.command_link == "can" else None
        try:
            link = MavLink.open(args.connect, sc.hil.autopilot_system_id, sc.hil.autopilot_component_id)
        except LinkError:
            if can_out is not None:
                can_out.port.close()
            raise
    except UsageError as exc:  # config, link, bus: the user's mistake, one line
        print(f"autopilot: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    ap = Autopilot(sc, link, args.mode, args.controller, can_out=can_out)
    recorder = recording.from_arguments(args)
    if recorder is not None:
        ap.record_to(recorder)
    rc = 0
    try:
        ap.run(sc.duration_s)
    except TimeoutError as exc:
        print(f"autopilot: error: {exc}", file=sys.stderr)
        rc = EXIT_USAGE
    except (_Stop, KeyboardInterrupt):
        print("autopilot: stopped by signal; neutral command sent", file=sys.stderr)
    except RuntimeError as exc:
        print(f"autopilot: {exc}", file=sys.stderr)
        rc = EXIT_FAILED
    finally:
        try:
            if can_out is not None:
                can_out.send_neutral(0, final=True)  # waited for: the nodes should hear it
            else:
                ap._send_neutral(0)
        except Exception:
            pass
        link.close()
        if can_out is not None:
            can_out.port.close()
        if recorder is not None:
            recorder.close()  # every row up to the stop, and the footer
        if args.history:
            np.savez(args.history, **ap.history(), **ap.counters(), **{f"link_{k}": v for k, v in link.stats().items()})
    return rc


if __name__ == "__main__":
    sys.exit(main())
