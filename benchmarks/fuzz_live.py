"""Live fuzz (issue 13): a million mutated and random MAVLink datagrams into each process
of a running realtime bridge, over real UDP on 127.0.0.1, in two phases; not part of ``make test``.

    nice python benchmarks/fuzz_live.py [--datagrams 1000000] [--rate 10000] [--trusted-rate 2000]
                                        [--phases foreign,trusted] [--distinct 100000]
                                        [--scenario paper_line] [--seed 13] [--json PATH]

Every run (the two fuzz runs and a clean one) has the two apps started as ``shiphil run``
starts them, with a forwarder of this process between them (:class:`Forwarder`: the
emulator sends to its listen port, it forwards to the autopilot's from a socket of its
own, and back), so the source lock of each side is bound to a forwarder socket.

- **foreign**: once the mission is going (2 s), ``--datagrams`` datagrams from a socket of
  this process's own, another endpoint, to the autopilot's port and as many to the
  emulator's (its udpout socket's port, found with psutil), at up to ``--rate`` a second
  each (10 k/s) in 10 ms bursts. While the bound endpoint is live the links drop them
  before parsing (drivers/mavlink_link.py): checked that every one is counted
  (``foreign_datagrams`` + the few read all the same, ``foreign_read``, = sent), at most
  50 a second + 100 read.
- **trusted**: the forwarder injects them into the real stream, from the very endpoints
  the two are bound to, at ``--trusted-rate`` a second each (2 k/s: about 190 kB/s of these
  datagrams, 97 bytes on average, a Wi-Fi or Ethernet link's rate, 1.6 Mbit/s; a 57600 baud
  SiK radio carries about 5 kB/s, 50 of them a second, and an RFD900 at 250 kbit/s air
  rate about 25 kB/s). Every one is parsed: checked that the counters are exact (bad
  frames, rejected commands), good frames = the clean traffic + the expected ones.

Both phases hold back while a receiver has more than 32 KB queued (/proc/net/udp: a full
receive buffer would drop datagrams before any counter sees them; the kernel's drop count
is checked to be 0); 8 s after the last one the autopilot is stopped with SIGTERM, then the
vessel (as `shiphil run` stops it); the clean run is as long as the longest fuzz run. The
datagrams are drawn from ``--distinct`` distinct ones per side (generated and classified
before the runs, so the sender costs the machine only its ``sendto`` calls):

- 40 % random bytes (1-300 long);
- 40 % frames of the types the receiver acts on (states for the autopilot, commands for
  the vessel), from the sender it trusts, mutated 1-3 bytes (changed, inserted,
  deleted) without re-sealing the CRC: bad frames, or a framing that falls back to the
  stream parser's rules (drivers.frames.parse_datagram);
- 10 % whole frames from another system (the autopilot ignores them; the vessel gets
  states, which it ignores): good frames, counted;
- 10 % commands to the vessel with NaN, inf or out-of-range controls (the vessel rejects
  them: ``commands_bad``), or for the autopilot, heartbeats of another system.

Each datagram is classified before the runs with the receivers' own decoders
(drivers.frames.decode_datagram, then parse_datagram, with the autopilot's ``wanted``
ids), so the expected counters are exact. Checked in each phase: both processes alive to
the end, exit 0; no NaN in any command (the autopilot's sent ones, the emulator's
applied ones); the tracking (RMS error to the reference after 20 s, the clean run over
the same mission times) within 0.1 m or 20 % of the clean run's (realtime runs on a
loaded machine differ by themselves); no more failsafe or watchdog events than the clean
run. Before the runs, :func:`link_costs` measures the CPU time per datagram through the
link (dropped unread, parsed from the bound endpoint) and of the fallback decoders
(pymavlink's stream parser, as it was, against parse_datagram). Prints a summary and
writes it as JSON (default benchmarks/results/fuzz_live.json).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from drivers.frames import decode_datagram, parse_datagram  # noqa: E402
from drivers.mav import mavlink2, new_mav, pack, reset_parser  # noqa: E402
from drivers.mavlink_codec import parse_stream  # noqa: E402
from shipbase.config import load_scenario  # noqa: E402
from shiphil import stopping  # noqa: E402
from shiphil.bridge import REALTIME_TAIL_S, free_udp_port, merged  # noqa: E402
from shiphil.recording import read_progress  # noqa: E402

SPECIAL = (math.nan, -math.nan, math.inf, -math.inf, 1.5, -1.5, 3.4e38, -3.4e38)
#: what the autopilot decodes once the origin is known ("local" position: no GLOBAL_POSITION_INT)
AP_WANTED = frozenset(getattr(mavlink2, f"MAVLINK_MSG_ID_{n}") for n in (
    "HEARTBEAT", "GPS_RAW_INT", "ATTITUDE", "LOCAL_POSITION_NED", "COMMAND_ACK", "PARAM_VALUE"))  # fmt: skip


def _mutate(rng: random.Random, frame: bytes) -> bytes:
    b = bytearray(frame)
    for _ in range(rng.randint(1, 3)):
        op, i = rng.random(), rng.randrange(len(b) + 1)
        if op < 0.6 and i < len(b):
            b[i] = (b[i] + rng.randrange(1, 256)) % 256  # a real change
        elif op < 0.8:
            b.insert(i, rng.randrange(256))
        elif i < len(b):
            del b[i]
    return bytes(b)


def _state(rng: random.Random, mav, t_ms: int) -> bytes:
    k = rng.randrange(4)
    if k == 0:
        m = mavlink2.MAVLink_local_position_ned_message(t_ms, *(rng.uniform(-100, 100) for _ in range(6)))
    elif k == 1:
        m = mavlink2.MAVLink_attitude_message(t_ms, *(rng.uniform(-3, 3) for _ in range(6)))
    elif k == 2:
        m = mavlink2.MAVLink_global_position_int_message(t_ms, 556_000_000, 125_000_000, 0, 0, 200, 20, 0, 573)
    else:
        m = mavlink2.MAVLink_gps_raw_int_message(t_ms * 1000, 3, 556_000_000, 125_000_000, 0, 65535, 65535, 200,
                                                 573, 255)  # fmt: skip
    return pack(mav, m)


def _command(rng: random.Random, mav, bad: bool) -> bytes:
    c = [rng.uniform(-1, 1), rng.uniform(-1, 1)] + [0.0] * 14
    if bad:
        c[rng.randrange(2)] = rng.choice(SPECIAL)
    return pack(mav, mavlink2.MAVLink_hil_actuator_controls_message(rng.randrange(2**40), c, 129, 0))


def make_pool(side: str, sc, n: int, seed: int) -> tuple[list[bytes], list[tuple[int, int]], list[int]]:
    """``n`` datagrams for ``side`` ("autopilot" or "emulator"), each with the (good, bad)
    frame counts its receiver's link will count, and 1 where the vessel rejects a command."""
    rng = random.Random(seed)
    h = sc.hil
    trusted = new_mav(h.vessel_system_id, h.vessel_component_id) if side == "autopilot" else \
        new_mav(h.autopilot_system_id, h.autopilot_component_id)  # fmt: skip
    other = new_mav(77, 1)  # another system
    rx = new_mav(h.autopilot_system_id, h.autopilot_component_id) if side == "autopilot" else \
        new_mav(h.vessel_system_id, h.vessel_component_id)  # fmt: skip
    wanted = AP_WANTED if side == "autopilot" else None
    pool, counts, rejected = [], [], []
    for _ in range(n):
        r = rng.random()
        t_ms = rng.randrange(2**32)
        rej = 0
        if r < 0.4:
            d = rng.randbytes(rng.randint(1, 300))
        elif r < 0.8:
            f = _state(rng, trusted, t_ms) if side == "autopilot" else _command(rng, trusted, False)
            d = _mutate(rng, f)
        elif r < 0.9:
            d = _state(rng, other, t_ms)
        elif side == "autopilot":
            d = pack(other, mavlink2.MAVLink_heartbeat_message(11, 0, 129, 0, 4, 3))
        else:
            d = _command(rng, trusted, True)
            rej = 1
        split = decode_datagram(rx, d, wanted)
        if split is not None:
            msgs, n_bad, _ = split
        else:  # the link's fallback (pymavlink's stream parser's outcome, tests/unit/test_frames_resync.py)
            msgs, n_bad = parse_datagram(rx, d)
        if side == "autopilot" and any(m.get_srcSystem() == h.vessel_system_id for m in msgs):
            continue  # a mutation that is a good state from the vessel (the CRC held): not sent
        if side == "emulator" and not rej and any(m.get_type() == "HIL_ACTUATOR_CONTROLS" for m in msgs):
            continue  # likewise a command that survived its mutation
        pool.append(d)
        counts.append((len(msgs), n_bad))
        rejected.append(rej)
    return pool, counts, rejected


def _udp_port(pid: int) -> int:
    import psutil

    conns = psutil.Process(pid).net_connections(kind="udp4")
    for c in conns:  # the link's socket: sending to 127.0.0.1 (udpout), bound to a free port
        if c.laddr and c.laddr.port and (not c.raddr or c.raddr.ip == "127.0.0.1"):
            return c.laddr.port
    raise RuntimeError(f"no UDP socket in process {pid}: {conns}")


def udp_queues(ports) -> dict[int, tuple[int, int]]:
    """{local port: (bytes waiting in its receive queue, datagrams the kernel dropped)} of
    the UDP sockets on these ports (/proc/net/udp)."""
    want = set(ports)
    out = {}
    with open("/proc/net/udp") as f:
        next(f)
        for line in f:
            c = line.split()
            port = int(c[1].split(":")[1], 16)
            if port in want:
                out[port] = (int(c[4].split(":")[1], 16), int(c[-1]))
    return out


#: the sender waits while a receiver has this much queued (its default buffer holds ~200 KB of
#: skbs): datagrams the kernel drops for a full buffer would never reach the counters
QUEUE_HIGH_B = 32_000
QUIET_S = 8.0
MIN_MISSION_S = 45.0  # a fuzz run goes on at least this long (mission time) before it is stopped
#: the tracking's tolerance against the clean run (RMS error after 20 s): realtime runs on a
#: loaded 2-core machine differ in their timing, hence in their tracking, by themselves
TRACK_TOL_M = 0.1
TRACK_TOL_REL = 0.2
HOST = "127.0.0.1"


class Forwarder:
    """The path between the two processes in every run (clean, foreign, trusted): the
    emulator sends to ``listen_port``, which forwards to the autopilot's port from a socket
    of its own, and back. The autopilot's source lock binds to that socket, the emulator's
    to the listen socket: the trusted endpoints, from which the trusted phase injects."""

    def __init__(self, listen_port: int, ap_port: int) -> None:
        self.vessel_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.ap_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vessel_sock.bind((HOST, listen_port))
        self.ap_sock.bind((HOST, 0))
        for sk in (self.vessel_sock, self.ap_sock):
            sk.setblocking(False)
        self.ap_addr = (HOST, ap_port)
        self.vessel_addr = None  # the emulator's socket, from its first datagram
        self.forwarded = {"down": 0, "up": 0}

    def pump(self, timeout_s: float) -> None:
        """Forward what arrives within ``timeout_s`` (returns after the first wake-up)."""
        r, _, _ = select.select([self.vessel_sock, self.ap_sock], [], [], max(0.0, timeout_s))
        for sk in r:
            while True:
                try:
                    data, addr = sk.recvfrom(65536)
                except OSError:  # BlockingIOError: drained (or ECONNREFUSED of an earlier send)
                    break
                try:
                    if sk is self.vessel_sock:
                        self.vessel_addr = addr
                        self.ap_sock.sendto(data, self.ap_addr)
                        self.forwarded["down"] += 1
                    elif self.vessel_addr is not None:
                        self.vessel_sock.sendto(data, self.vessel_addr)
                        self.forwarded["up"] += 1
                except OSError:
                    pass

    def pump_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            self.pump(min(left, 0.05))

    def close(self) -> None:
        self.vessel_sock.close()
        self.ap_sock.close()


def run(sc_path: Path, duration: float, tmp: Path, fuzz=None) -> dict:
    """One realtime run of the two apps through a :class:`Forwarder`; with ``fuzz``
    (phase, n, rate, pools), the datagrams sent once the mission is at 2 s: phase
    "foreign" from a socket of this process's own (another endpoint), "trusted" injected
    by the forwarder from the endpoints each side is bound to. The histories, the
    sender's counts and the exits."""
    port, listen = free_udp_port(), free_udp_port()
    common = ["--config", str(sc_path), "--mode", "realtime"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    fwd = Forwarder(listen, port)
    ap = stopping.spawn([sys.executable, "-m", "shiphil.autopilot_app", *common, "--duration", repr(duration),
                         "--connect", f"udpin:{HOST}:{port}", "--history", str(tmp / "ap.npz"),
                         "--progress-file", str(tmp / "progress")],
                        stderr=open(tmp / "ap.err", "w"), stdout=subprocess.DEVNULL, env=env)  # fmt: skip
    fwd.pump_for(0.05)
    emu = stopping.spawn([sys.executable, "-m", "shiphil.emulator_app", *common, "--duration",
                          repr(duration + REALTIME_TAIL_S), "--connect", f"udpout:{HOST}:{listen}",
                          "--history", str(tmp / "emu.npz")],
                         stderr=open(tmp / "emu.err", "w"), stdout=subprocess.DEVNULL, env=env)  # fmt: skip
    out: dict = {"sent": {"autopilot": 0, "emulator": 0}, "expected": {}}
    alive_after_fuzz = None
    try:
        while (read_progress(tmp / "progress") or 0.0) < 2.0:
            if ap.poll() is not None or emu.poll() is not None:
                raise RuntimeError("a process ended before the mission got going")
            fwd.pump_for(0.05)
        if fuzz is not None:
            phase, n, rate, pools = fuzz
            if phase == "trusted":  # from the endpoints the two are bound to: the forwarder's
                socks = {"autopilot": fwd.ap_sock, "emulator": fwd.vessel_sock}
                targets = {"autopilot": fwd.ap_addr, "emulator": fwd.vessel_addr}
            else:
                socks = {k: socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for k in ("autopilot", "emulator")}
                targets = {"autopilot": (HOST, port), "emulator": (HOST, _udp_port(emu.pid))}
            exp = {k: [0, 0, 0] for k in targets}  # good frames, bad frames, rejected commands
            burst = max(1, int(rate * 0.01))
            t_next = time.monotonic()
            t0 = time.process_time()
            w0 = time.monotonic()
            ports = {k: a[1] for k, a in targets.items()}
            drops0 = {k: udp_queues(ports.values())[p][1] for k, p in ports.items()}
            waits = 0
            i = 0
            next_note = time.monotonic() + 30.0
            while i < n:
                if ap.poll() is not None or emu.poll() is not None:
                    break  # a process ended (its mission's end, or a crash): said by the checks
                if time.monotonic() >= next_note:
                    next_note += 30.0
                    print(f"  {phase}: sent {i} to each, mission t = {read_progress(tmp / 'progress')} s", flush=True)
                q = udp_queues(ports.values())
                if any(q.get(p, (0, 0))[0] > QUEUE_HIGH_B for p in ports.values()):  # a receiver is behind
                    waits += 1
                    fwd.pump(0.002)
                    t_next = max(t_next, time.monotonic())
                    continue
                for side in targets:
                    sock, addr = socks[side], targets[side]
                    pool, counts, rej = pools[side]
                    e = exp[side]
                    for j in range(i, min(n, i + burst)):
                        d = pool[j % len(pool)]
                        try:
                            sock.sendto(d, addr)
                        except OSError:
                            continue
                        g, b = counts[j % len(pool)]
                        e[0] += g
                        e[1] += b
                        e[2] += rej[j % len(pool)]
                i = min(n, i + burst)
                t_next += 0.01
                while (delay := t_next - time.monotonic()) > 0:
                    fwd.pump(delay)
            fwd.pump_for(1.0)  # the last ones read
            q = udp_queues(ports.values())
            out["kernel_drops"] = {k: q[p][1] - drops0[k] if p in q else None for k, p in ports.items()}
            out["sender_waits"] = waits
            out["sender_cpu_s"] = time.process_time() - t0
            out["send_wall_s"] = time.monotonic() - w0
            out["sent"] = {k: i for k in targets}
            out["expected"] = {k: {"good": v[0], "bad": v[1], "rejected": v[2]} for k, v in exp.items()}
            out["mission_t_after_fuzz"] = read_progress(tmp / "progress")
            alive_after_fuzz = ap.poll() is None and emu.poll() is None
            fwd.pump_for(QUIET_S)  # then stopped, as a user would: SIGTERM, its history written
            while (read_progress(tmp / "progress") or 0.0) < MIN_MISSION_S and ap.poll() is None:
                fwd.pump(0.05)  # a short fuzz: the tracking is compared after the convergence (20 s)
            ap.send_signal(signal.SIGTERM)
        end = time.monotonic() + duration * 3 + 120
        while ap.poll() is None and time.monotonic() < end:
            fwd.pump(0.05)
        if emu.poll() is None:  # the autopilot is done: the vessel may stop (as the bridge does)
            emu.send_signal(signal.SIGTERM)
        end = time.monotonic() + 120
        while emu.poll() is None and time.monotonic() < end:
            fwd.pump(0.05)
    finally:
        fwd.close()
        for p in (ap, emu):
            if p.poll() is None:
                p.kill()
                p.wait()
    out["forwarded"] = fwd.forwarded
    out["loadavg_1min_end"] = os.getloadavg()[0]
    out["alive_after_fuzz"] = alive_after_fuzz
    out["exit"] = {"autopilot": ap.returncode, "emulator": emu.returncode}
    out["stderr"] = {k: (tmp / f"{k}.err").read_text() for k in ("ap", "emu")}
    out["autopilot"] = dict(np.load(tmp / "ap.npz"))
    out["emulator"] = dict(np.load(tmp / "emu.npz"))
    return out


def tracking(r: dict, t_from: float = 20.0, t_to: float = math.inf) -> dict:
    """RMS and max error to the reference over the steps at mission times in [t_from, t_to]."""
    m = merged(r)
    err = np.hypot(m["true_x"] - m["ap_x_d"], m["true_y"] - m["ap_y_d"])
    keep = (m["ap_t"] >= t_from) & (m["ap_t"] <= t_to)
    return {"rms_m": float(np.sqrt(np.mean(err[keep] ** 2))), "max_m": float(np.max(err[keep])),
            "steps": int(len(m["ap_t"]))}


def counters(r: dict) -> dict:
    a, e = r["autopilot"], r["emulator"]

    def lock(h) -> dict:
        return {k: int(h.get(f"link_{k}", -1)) for k in ("foreign_datagrams", "foreign_read", "rejected_source")}

    return {
        "autopilot": {"rx_frames": int(a["link_rx_frames"]), "bad_frames": int(a["link_bad_frames"]),
                      "peer_tx_frames": int(e["link_tx_frames"]), "failsafe_events": int(a["failsafe_events"]),
                      "asm_ignored": int(a.get("asm_ignored", -1)), "overruns": int(a["overruns"]), **lock(a)},
        "emulator": {"rx_frames": int(e["link_rx_frames"]), "bad_frames": int(e["link_bad_frames"]),
                     "peer_tx_frames": int(a["link_tx_frames"]), "commands_bad": int(e["commands_bad"]),
                     "commands_ok": int(e["commands_ok"]), "watchdog_events": int(e["watchdog_events"]), **lock(e)},
    }  # fmt: skip


def no_nan(r: dict) -> bool:
    a, e = r["autopilot"], r["emulator"]
    return bool(np.all(np.isfinite(a["thrust_n"])) and np.all(np.isfinite(a["steer_n"]))
                and np.all(np.isfinite(e["cmd_thrust"])) and np.all(np.isfinite(e["cmd_steer"])))  # fmt: skip


def link_costs(pools: dict, n: int = 20_000) -> dict:
    """CPU time (process_time) per datagram, in this process over real loopback sockets:
    through ``MavLink.poll`` from a foreign endpoint while the bound one is live (dropped
    unread) and from the bound endpoint (parsed); and the decoders alone on the datagrams
    that do not split (pymavlink's stream parser, as the link's fallback was, against
    ``drivers.frames.parse_datagram``). Best of 3, us."""
    from drivers.mavlink_codec import HilCommand, encode_heartbeat, encode_hil_actuator_controls
    from drivers.mavlink_link import MavLink

    out = {}
    for side in ("autopilot", "emulator"):
        pool = pools[side][0]
        port = free_udp_port()
        ap = MavLink.open(f"udpin:{HOST}:{port}", 245, 191)
        ve = MavLink.open(f"udpout:{HOST}:{port}", 1, 1)
        spoof = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        spoof.bind((HOST, 0))
        try:
            if side == "autopilot":
                ap.lock_source(1, heartbeat=True, peer="vessel")
                ap.wanted = AP_WANTED
                rx, trusted, dest = ap, ve._sock, (HOST, port)
                keep = lambda: ve.send(encode_heartbeat(ve.mav, 11, 0))  # noqa: E731
            else:
                ve.lock_source(245, heartbeat=False, peer="autopilot")
                ve.send(b"\x00")
                fwd_deadline = time.monotonic() + 1.0
                while not ap.poll(0.05) and ap._peers == [] and time.monotonic() < fwd_deadline:
                    pass
                rx, trusted, dest = ve, ap._sock, (HOST, ve._sock.getsockname()[1])
                keep = lambda: ap.send(encode_hil_actuator_controls(ap.mav, HilCommand(1, 0.0, 0.0)))  # noqa: E731
            keep()
            rx.poll(0.2)
            assert rx.bound is not None, f"{side}: not bound"

            def through(sender) -> float:
                cpu = 0.0
                for i in range(0, n, 150):  # the receive buffer holds about 250 small datagrams
                    keep()
                    rx.poll(0.05)
                    for d in pool[i % len(pool):i % len(pool) + 150]:
                        sender.sendto(d, dest)
                    t0 = time.process_time()
                    while select.select([rx.fileno()], [], [], 0)[0]:
                        rx.poll(0.0)
                    cpu += time.process_time() - t0
                return 1e6 * cpu / n

            res = {"foreign_dropped_us": min(through(spoof) for _ in range(3)),
                   "trusted_parsed_us": min(through(trusted) for _ in range(3))}
        finally:
            spoof.close()
            ap.close()
            ve.close()
        rxm = new_mav(245, 191)
        wanted = AP_WANTED if side == "autopilot" else None
        fb = [d for d in pool if decode_datagram(rxm, d, wanted) is None]

        def old() -> None:
            for d in fb:
                reset_parser(rxm)
                parse_stream(rxm, d)

        def new() -> None:
            for d in fb:
                parse_datagram(rxm, d)

        for name, fn in (("fallback_pymavlink_us", old), ("fallback_parse_datagram_us", new)):
            best = math.inf
            for _ in range(3):
                t0 = time.process_time()
                fn()
                best = min(best, time.process_time() - t0)
            res[name] = 1e6 * best / max(1, len(fb))
        res["fallback_share"] = len(fb) / len(pool)
        out[side] = {k: round(v, 3) for k, v in res.items()}
    return out


PHASES = ("foreign", "trusted")


def mission_s(n: int, rate: float) -> int:
    """A fuzz run's mission: long enough for a sender held back by a loaded receiver; it is
    stopped QUIET_S after the last datagram."""
    return math.ceil(max(2 * n / rate, n / 3000, MIN_MISSION_S) + 2.0 + QUIET_S + 10.0)


def phase_checks(phase: str, fz: dict, clean: dict, n: int, duration: float) -> tuple[dict, dict]:
    t_end = float(fz["autopilot"]["t"][-1])
    t_from = min(20.0, t_end / 2)  # after the convergence; the clean run over the same mission times
    tc, tf = tracking(clean, t_from, t_end), tracking(fz, t_from, t_end)
    cc, cf = counters(clean), counters(fz)
    checks = {
        "all sent": fz["sent"] == {"autopilot": n, "emulator": n},
        "both alive through the fuzz": bool(fz["alive_after_fuzz"]),
        "both exit 0": fz["exit"] == {"autopilot": 0, "emulator": 0},
        "no traceback": not any("Traceback" in s for s in fz["stderr"].values()),
        "no NaN command": no_nan(fz),
        "no kernel drops": all(v == 0 for v in fz["kernel_drops"].values()),
        # unaffected: no worse than the clean run's (better happens: the clean run has its own
        # share of a loaded machine's hiccups)
        f"tracking RMS at most clean's + max({TRACK_TOL_M} m, {TRACK_TOL_REL:.0%})":
            tf["rms_m"] - tc["rms_m"] <= max(TRACK_TOL_M, TRACK_TOL_REL * tc["rms_m"]),
        "no failsafe or watchdog beyond the clean run's":
            cf["autopilot"]["failsafe_events"] <= cc["autopilot"]["failsafe_events"]
            and cf["emulator"]["watchdog_events"] <= cc["emulator"]["watchdog_events"],
    }
    for side in ("autopilot", "emulator"):
        ex, got = fz["expected"][side], cf[side]
        if phase == "foreign":
            # every datagram from the fuzzer's endpoint counted before parsing: dropped unread, or
            # one of the 50 a second (bursts of 100) read all the same (drivers/mavlink_link.py)
            read, unread = got["foreign_read"], got["foreign_datagrams"]
            checks[f"{side}: foreign dropped unread + read = sent"] = read + unread == fz["sent"][side]
            checks[f"{side}: foreign read <= 50/s + 100"] = read <= 50 * fz["send_wall_s"] + 100 + 50 * 2
        else:
            checks[f"{side}: no foreign datagrams"] = got["foreign_datagrams"] == 0 == got["foreign_read"]
            checks[f"{side}: bad frames = expected"] = got["bad_frames"] - cc[side]["bad_frames"] == ex["bad"]
            # the good frames: the peer's traffic (not countable exactly: the runs differ in length
            # and timing; within 5 % of the clean run's, scaled to the run's length) plus the fuzz's
            legit = got["rx_frames"] - ex["good"]
            scale = tf["steps"] / max(1, tc["steps"])
            checks[f"{side}: good frames = clean traffic + expected"] = abs(legit - scale * cc[side]["rx_frames"]) <= \
                0.05 * scale * cc[side]["rx_frames"]  # fmt: skip
    if phase == "trusted":
        checks["emulator: rejected commands = expected"] = (
            cf["emulator"]["commands_bad"] - cc["emulator"]["commands_bad"] == fz["expected"]["emulator"]["rejected"])
    summary = {
        "sent": fz["sent"], "sender_cpu_s": fz["sender_cpu_s"], "send_wall_s": fz["send_wall_s"],
        "sender_waits": fz["sender_waits"], "kernel_drops": fz["kernel_drops"],
        "mission_t_after_fuzz": fz["mission_t_after_fuzz"], "duration_s": round(float(fz["autopilot"]["t"][-1]), 2),
        "expected": fz["expected"], "counters": cf, "tracking": tf, "tracking_clean_same_window": tc,
        "lateness_p99_ms": float(np.percentile(fz["autopilot"]["lateness_ms"], 99)),
        "loadavg_1min_end": fz["loadavg_1min_end"], "checks": checks, "ok": all(checks.values()),
    }  # fmt: skip
    return summary, checks


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--datagrams", type=int, default=1_000_000, help="to each process, per phase (default 10^6)")
    p.add_argument("--rate", type=float, default=10_000.0, help="foreign phase: datagrams a second to each process")
    p.add_argument("--trusted-rate", type=float, default=2_000.0,
                   help="trusted phase: datagrams a second to each process, injected into the link")
    p.add_argument("--distinct", type=int, default=100_000, help="distinct datagrams per side")
    p.add_argument("--phases", default="foreign,trusted", help="which of foreign,trusted to run")
    p.add_argument("--scenario", default="paper_line")
    p.add_argument("--seed", type=int, default=13)
    p.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "fuzz_live.json")
    args = p.parse_args(argv)
    phases = [x for x in args.phases.split(",") if x]
    if not phases or any(x not in PHASES for x in phases):
        p.error(f"--phases: one or more of {', '.join(PHASES)}, comma-separated")
    sc_path = ROOT / "configs" / "scenarios" / f"{args.scenario}.toml"
    sc = load_scenario(sc_path)
    t0 = time.process_time()
    pools = {side: make_pool(side, sc, args.distinct, args.seed + k) for k, side in enumerate(("autopilot", "emulator"))}
    sizes = [len(d) for side in pools for d in pools[side][0]]
    print(f"pools: {args.distinct} distinct datagrams a side, mean {np.mean(sizes):.0f} bytes, "
          f"{time.process_time() - t0:.1f} s CPU", flush=True)
    costs = link_costs(pools)
    print(f"link costs (CPU us a datagram): {json.dumps(costs)}", flush=True)
    rates = {"foreign": args.rate, "trusted": args.trusted_rate}
    runs = {}
    for phase in phases:
        with tempfile.TemporaryDirectory(prefix=f"fuzz-{phase}-") as d:
            runs[phase] = run(sc_path, mission_s(args.datagrams, rates[phase]), Path(d),
                              fuzz=(phase, args.datagrams, rates[phase], pools))
        r = runs[phase]
        print(f"{phase} run: {float(r['autopilot']['t'][-1]):.1f} s, exits {r['exit']}, sender {r['send_wall_s']:.1f} s "
              f"wall, {r['sender_cpu_s']:.1f} s CPU, kernel drops {r['kernel_drops']}", flush=True)
    duration = round(max(float(r["autopilot"]["t"][-1]) for r in runs.values()), 2)
    with tempfile.TemporaryDirectory(prefix="fuzz-clean-") as d:
        clean = run(sc_path, duration, Path(d))
    print(f"clean run: {duration} s, exits {clean['exit']}", flush=True)
    tc, cc = tracking(clean, min(20.0, duration / 2)), counters(clean)
    clean_checks = {
        "clean run: both exit 0": clean["exit"] == {"autopilot": 0, "emulator": 0},
        "clean run: no bad frames": cc["autopilot"]["bad_frames"] == 0 == cc["emulator"]["bad_frames"],
        "clean run: no foreign datagrams": cc["autopilot"]["foreign_datagrams"] == 0 == cc["emulator"]["foreign_datagrams"],
        "clean run: no NaN command": no_nan(clean),
    }
    summary = {
        "datagrams_per_process": args.datagrams, "rates_per_s": {k: rates[k] for k in phases},
        "distinct_per_side": args.distinct, "pool_mean_bytes": float(np.mean(sizes)), "scenario": args.scenario,
        "link_costs_cpu_us": costs,
        "clean": {"duration_s": duration, "counters": cc, "tracking": tc,
                  "lateness_p99_ms": float(np.percentile(clean["autopilot"]["lateness_ms"], 99)),
                  "loadavg_1min_end": clean["loadavg_1min_end"], "checks": clean_checks},
    }  # fmt: skip
    ok = all(clean_checks.values())
    for phase in phases:
        summary[phase], checks = phase_checks(phase, runs[phase], clean, args.datagrams, duration)
        ok = ok and all(checks.values())
    summary["ok"] = ok
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
