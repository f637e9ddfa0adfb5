"""Live fuzz (issue 13): a million mutated and random MAVLink datagrams into each process
of a running realtime bridge, over real UDP on 127.0.0.1; not part of ``make test``.

    nice python benchmarks/fuzz_live.py [--datagrams 1000000] [--rate 10000] [--distinct 100000]
                                        [--scenario paper_line] [--seed 13] [--json PATH]

Two realtime runs of the same scenario and seed, the two apps started as ``shiphil run``
starts them. First the fuzz run: once the mission is going (2 s), this process sends
``--datagrams`` datagrams to the autopilot's port and as many to the emulator's (its
udpout socket's port, found with psutil), at up to ``--rate`` a second each in 10 ms
bursts, holding back while a receiver has more than 32 KB queued (/proc/net/udp: a full
receive buffer would drop datagrams before any counter sees them; the kernel's drop count
is checked to be 0); 8 s after the last one the autopilot is stopped with SIGTERM, then the
vessel (as `shiphil run` stops it). Then a clean
run as long. The datagrams are drawn from ``--distinct`` distinct ones per side
(generated and classified before the run, so the sender costs the machine only its
``sendto`` calls):

- 40 % random bytes (1-300 long);
- 40 % frames of the types the receiver acts on (states for the autopilot, commands for
  the vessel), from the sender it trusts, mutated 1-3 bytes (changed, inserted,
  deleted) without re-sealing the CRC: bad frames, or a framing that falls back to the
  stream parser;
- 10 % whole frames from another system (the autopilot ignores them; the vessel gets
  states, which it ignores): good frames, counted;
- 10 % commands to the vessel with NaN, inf or out-of-range controls (the vessel rejects
  them: ``commands_bad``), or for the autopilot, heartbeats of another system.

Each datagram is classified before the run with the receivers' own decoders
(drivers.frames.decode_datagram, then the stream parser, with the autopilot's ``wanted``
ids), so the expected counters are exact. Checked: both processes alive to the end,
exit 0; no NaN in any command (the autopilot's sent ones, the emulator's applied ones);
the tracking (RMS error to the reference after 20 s) within 0.1 m or 20 % of the clean run's
(realtime runs on a loaded machine differ by themselves); no failsafe in either run; the
link counters: bad frames = the expected bad ones exactly (the clean run has none), the
vessel's rejected commands = the expected ones exactly, good frames = the expected good
ones plus the peer's own traffic (within 5 % of the clean run's: the runs differ in
timing). Prints a summary and writes it as JSON (default benchmarks/results/fuzz_live.json).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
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

from drivers.frames import decode_datagram  # noqa: E402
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
        else:
            reset_parser(rx)
            msgs, n_bad = parse_stream(rx, d)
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
#: the tracking's tolerance against the clean run (RMS error after 20 s): realtime runs on a
#: loaded 2-core machine differ in their timing, hence in their tracking, by themselves
TRACK_TOL_M = 0.1
TRACK_TOL_REL = 0.2  # the fuzz run goes on this long after the last datagram, then stops


def run(sc_path: Path, duration: float, tmp: Path, fuzz=None) -> dict:
    """One realtime run of the two apps; with ``fuzz`` (n, rate, pools), the datagrams sent
    once the mission is at 2 s. The histories, the sender's counts and the exits."""
    port = free_udp_port()
    common = ["--config", str(sc_path), "--mode", "realtime"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    ap = stopping.spawn([sys.executable, "-m", "shiphil.autopilot_app", *common, "--duration", repr(duration),
                         "--connect", f"udpin:127.0.0.1:{port}", "--history", str(tmp / "ap.npz"),
                         "--progress-file", str(tmp / "progress")],
                        stderr=open(tmp / "ap.err", "w"), stdout=subprocess.DEVNULL, env=env)  # fmt: skip
    time.sleep(0.05)
    emu = stopping.spawn([sys.executable, "-m", "shiphil.emulator_app", *common, "--duration",
                          repr(duration + REALTIME_TAIL_S), "--connect", f"udpout:127.0.0.1:{port}",
                          "--history", str(tmp / "emu.npz")],
                         stderr=open(tmp / "emu.err", "w"), stdout=subprocess.DEVNULL, env=env)  # fmt: skip
    out: dict = {"sent": {"autopilot": 0, "emulator": 0}, "expected": {}}
    alive_after_fuzz = None
    try:
        while (read_progress(tmp / "progress") or 0.0) < 2.0:
            if ap.poll() is not None or emu.poll() is not None:
                raise RuntimeError("a process ended before the mission got going")
            time.sleep(0.05)
        if fuzz is not None:
            n, rate, pools = fuzz
            targets = {"autopilot": ("127.0.0.1", port), "emulator": ("127.0.0.1", _udp_port(emu.pid))}
            socks = {k: socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for k in targets}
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
                    print(f"  sent {i} to each, mission t = {read_progress(tmp / 'progress')} s", flush=True)
                q = udp_queues(ports.values())
                if any(q.get(p, (0, 0))[0] > QUEUE_HIGH_B for p in ports.values()):  # a receiver is behind
                    waits += 1
                    time.sleep(0.002)
                    t_next = max(t_next, time.monotonic())
                    continue
                for side, (sock, addr) in ((k, (socks[k], targets[k])) for k in targets):
                    pool, counts, rej = pools[side]
                    e = exp[side]
                    for j in range(i, min(n, i + burst)):
                        d = pool[j % len(pool)]
                        sock.sendto(d, addr)
                        g, b = counts[j % len(pool)]
                        e[0] += g
                        e[1] += b
                        e[2] += rej[j % len(pool)]
                i = min(n, i + burst)
                t_next += 0.01
                delay = t_next - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            time.sleep(1.0)  # the last ones read
            q = udp_queues(ports.values())
            out["kernel_drops"] = {k: q[p][1] - drops0[k] if p in q else None for k, p in ports.items()}
            out["sender_waits"] = waits
            out["sender_cpu_s"] = time.process_time() - t0
            out["send_wall_s"] = time.monotonic() - w0
            out["sent"] = {k: i for k in targets}
            out["expected"] = {k: {"good": v[0], "bad": v[1], "rejected": v[2]} for k, v in exp.items()}
            out["mission_t_after_fuzz"] = read_progress(tmp / "progress")
            alive_after_fuzz = ap.poll() is None and emu.poll() is None
            time.sleep(QUIET_S)  # then stopped, as a user would: SIGTERM, its history written
            ap.send_signal(signal.SIGTERM)
        ap.wait(timeout=duration * 3 + 120)
        if emu.poll() is None:  # the autopilot is done: the vessel may stop (as the bridge does)
            emu.send_signal(signal.SIGTERM)
        emu.wait(timeout=120)
    finally:
        for p in (ap, emu):
            if p.poll() is None:
                p.kill()
                p.wait()
    out["alive_after_fuzz"] = alive_after_fuzz
    out["exit"] = {"autopilot": ap.returncode, "emulator": emu.returncode}
    out["stderr"] = {k: (tmp / f"{k}.err").read_text() for k in ("ap", "emu")}
    out["autopilot"] = dict(np.load(tmp / "ap.npz"))
    out["emulator"] = dict(np.load(tmp / "emu.npz"))
    return out


def tracking(r: dict, t_from: float = 20.0) -> dict:
    m = merged(r)
    err = np.hypot(m["true_x"] - m["ap_x_d"], m["true_y"] - m["ap_y_d"])
    keep = m["ap_t"] >= t_from
    return {"rms_m": float(np.sqrt(np.mean(err[keep] ** 2))), "max_m": float(np.max(err[keep])),
            "steps": int(len(m["ap_t"]))}


def counters(r: dict) -> dict:
    a, e = r["autopilot"], r["emulator"]
    return {
        "autopilot": {"rx_frames": int(a["link_rx_frames"]), "bad_frames": int(a["link_bad_frames"]),
                      "peer_tx_frames": int(e["link_tx_frames"]), "failsafe_events": int(a["failsafe_events"]),
                      "asm_ignored": int(a.get("asm_ignored", -1)), "overruns": int(a["overruns"])},
        "emulator": {"rx_frames": int(e["link_rx_frames"]), "bad_frames": int(e["link_bad_frames"]),
                     "peer_tx_frames": int(a["link_tx_frames"]), "commands_bad": int(e["commands_bad"]),
                     "commands_ok": int(e["commands_ok"]), "watchdog_events": int(e["watchdog_events"])},
    }  # fmt: skip


def no_nan(r: dict) -> bool:
    a, e = r["autopilot"], r["emulator"]
    return bool(np.all(np.isfinite(a["thrust_n"])) and np.all(np.isfinite(a["steer_n"]))
                and np.all(np.isfinite(e["cmd_thrust"])) and np.all(np.isfinite(e["cmd_steer"])))  # fmt: skip


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--datagrams", type=int, default=1_000_000, help="to each process (default 10^6)")
    p.add_argument("--rate", type=float, default=10_000.0, help="datagrams a second to each process")
    p.add_argument("--distinct", type=int, default=100_000, help="distinct datagrams per side")
    p.add_argument("--scenario", default="paper_line")
    p.add_argument("--seed", type=int, default=13)
    p.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "fuzz_live.json")
    args = p.parse_args(argv)
    sc_path = ROOT / "configs" / "scenarios" / f"{args.scenario}.toml"
    sc = load_scenario(sc_path)
    # the fuzz run's mission: long enough for a sender held back by a loaded receiver; it is
    # stopped QUIET_S after the last datagram, and the clean run is as long as it got
    # (a receiver on this loaded 2-core machine takes 2-4 thousand a second, not 10: measured)
    long = math.ceil(max(3 * args.datagrams / args.rate, args.datagrams / 1500) + 2.0 + QUIET_S + 10.0)
    t0 = time.process_time()
    pools = {side: make_pool(side, sc, args.distinct, args.seed + k) for k, side in enumerate(("autopilot", "emulator"))}
    print(f"pools: {args.distinct} distinct datagrams a side, {time.process_time() - t0:.1f} s CPU", flush=True)
    with tempfile.TemporaryDirectory(prefix="fuzz-live-") as d:
        fz = run(sc_path, long, Path(d), fuzz=(args.datagrams, args.rate, pools))
    duration = round(float(fz["autopilot"]["t"][-1]), 2)
    print(f"fuzz run: {duration} s, exits {fz['exit']}, sender {fz['send_wall_s']:.1f} s wall, "
          f"{fz['sender_cpu_s']:.1f} s CPU, kernel drops {fz['kernel_drops']}", flush=True)
    with tempfile.TemporaryDirectory(prefix="fuzz-clean-") as d:
        clean = run(sc_path, duration, Path(d))
    print(f"clean run: {duration} s, exits {clean['exit']}", flush=True)
    t_from = min(20.0, duration / 2)  # after the convergence
    tc, tf = tracking(clean, t_from), tracking(fz, t_from)
    cc, cf = counters(clean), counters(fz)
    checks = {
        "all sent": fz["sent"] == {"autopilot": args.datagrams, "emulator": args.datagrams},
        "both alive through the fuzz": bool(fz["alive_after_fuzz"]),
        "both exit 0": fz["exit"] == {"autopilot": 0, "emulator": 0} and clean["exit"] == fz["exit"],
        "no traceback": not any("Traceback" in s for s in (*fz["stderr"].values(), *clean["stderr"].values())),
        "no NaN command": no_nan(fz) and no_nan(clean),
        "no kernel drops": all(v == 0 for v in fz["kernel_drops"].values()),
        f"tracking RMS within max({TRACK_TOL_M} m, {TRACK_TOL_REL:.0%}) of clean":
            abs(tf["rms_m"] - tc["rms_m"]) <= max(TRACK_TOL_M, TRACK_TOL_REL * tc["rms_m"]),
        "no failsafe": cf["autopilot"]["failsafe_events"] == 0 == cc["autopilot"]["failsafe_events"]
        and cf["emulator"]["watchdog_events"] == 0,
        "clean run: no bad frames": cc["autopilot"]["bad_frames"] == 0 == cc["emulator"]["bad_frames"],
    }
    for side in ("autopilot", "emulator"):
        ex, got = fz["expected"][side], cf[side]
        checks[f"{side}: bad frames = expected"] = got["bad_frames"] - cc[side]["bad_frames"] == ex["bad"]
        # the good frames: the peer's traffic (not countable exactly: the runs differ in length
        # and timing; within 5 % of the clean run's) plus the fuzz's good ones
        legit = got["rx_frames"] - ex["good"]
        checks[f"{side}: good frames = clean traffic + expected"] = abs(legit - cc[side]["rx_frames"]) <= \
            0.05 * cc[side]["rx_frames"]  # fmt: skip
    checks["emulator: rejected commands = expected"] = (
        cf["emulator"]["commands_bad"] - cc["emulator"]["commands_bad"] == fz["expected"]["emulator"]["rejected"]
    )
    summary = {
        "datagrams_per_process": args.datagrams, "sent": fz["sent"], "rate_per_s": args.rate, "distinct_per_side": args.distinct,
        "duration_s": duration, "scenario": args.scenario, "sender_cpu_s": fz["sender_cpu_s"],
        "send_wall_s": fz["send_wall_s"], "sender_waits": fz["sender_waits"], "kernel_drops": fz["kernel_drops"],
        "mission_t_after_fuzz": fz["mission_t_after_fuzz"], "expected": fz["expected"],
        "counters": {"clean": cc, "fuzz": cf}, "tracking": {"clean": tc, "fuzz": tf},
        "lateness_p99_ms": {"clean": float(np.percentile(clean["autopilot"]["lateness_ms"], 99)),
                            "fuzz": float(np.percentile(fz["autopilot"]["lateness_ms"], 99))},
        "checks": checks, "ok": all(checks.values()),
    }  # fmt: skip
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    return 0 if summary["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
