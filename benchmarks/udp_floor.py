"""The floor of this machine for a lockstep step: a bare UDP ping-pong between
two Python processes on 127.0.0.1, one datagram each way per step, nothing
else (no MAVLink, no model, no bookkeeping).

    python benchmarks/udp_floor.py [--steps N] [--out BYTES] [--back BYTES]

The parent sends a datagram the size of our lockstep state (the INS frames of
one sample) and waits for one the size of our command; the child (a second
interpreter running this file with ``--echo``) answers each datagram at once.
Two variants, each ``repeats`` times ``steps`` round trips after ``warmup``:

* ``blocking``: both sides block in ``recv`` (the kernel wakes them): the
  floor the lockstep ratio is quoted against;
* ``spin``: both sides busy-poll a non-blocking socket (what the bridge does
  for its first millisecond of waiting): no wake-up, but each side takes a
  whole core while it waits.

and three placements: ``cross`` (parent and child pinned to two different
cores), ``same`` (both pinned to one core) and unpinned (where the scheduler
puts them). A blocking hand-over between two cores pays the wake-up of an idle
core (tens of microseconds in a VM); on one core it is a plain context switch
(a few microseconds), so unpinned blocking runs land on either, run to run.

Only the socket module, only 127.0.0.1 (never broadcast or multicast). The
payloads are fixed bytes, so runs differ only by the machine's timing.
"""

from __future__ import annotations

import os
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

HOST = "127.0.0.1"
STOP = b"\x00"  # one byte: the child's cue to exit
# our lockstep datagrams (benchmarks/run.py passes the codec's own sizes):
# GLOBAL_POSITION_INT + ATTITUDE + LOCAL_POSITION_NED + HIGHRES_IMU, 189 bytes,
# and HIL_ACTUATOR_CONTROLS, 93 bytes
STATE_BYTES = 189
COMMAND_BYTES = 93


def lockstep_sizes() -> tuple[int, int]:
    """(state datagram, command datagram) in bytes as the bridge sends them in
    lockstep on a step without GPS_RAW_INT (four steps in five at 50 Hz)."""
    root = Path(__file__).resolve().parent.parent
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    from drivers.mav import new_mav
    from drivers.mavlink_codec import HilCommand, VesselState, encode_hil_actuator_controls, encode_state

    mav = new_mav(1, 1)
    st = VesselState(20_000, 52.0, 4.0, 0.0, 100.0, 20.0, 0.1, 9.8, 0.05, 0.001, 0.1, 0.01, 3, 0.02)
    state = sum(len(f) for f in encode_state(mav, st))
    command = len(encode_hil_actuator_controls(mav, HilCommand(20_000, 0.3, -0.1)))
    return state, command


def _pin(cpu: int | None) -> None:
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})


def placement_cpus(pin: str | None) -> tuple[int | None, int | None]:
    """(parent's cpu, child's cpu) for a placement; (None, None) unpinned or
    where it cannot be done (no sched_setaffinity, one usable core)."""
    if pin is None or not hasattr(os, "sched_setaffinity"):
        return None, None
    cpus = sorted(os.sched_getaffinity(0))
    if pin == "same":
        return cpus[0], cpus[0]
    if pin == "cross" and len(cpus) >= 2:
        return cpus[0], cpus[1]
    return None, None


def _echo(back: int, spin: bool, cpu: int | None = None) -> None:
    """The child: answer every datagram with ``back`` bytes until STOP."""
    _pin(cpu)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((HOST, 0))
    print(s.getsockname()[1], flush=True)
    reply = bytes(range(256))[:back] if back <= 256 else bytes(back)
    recvfrom, sendto = s.recvfrom, s.sendto
    if spin:
        s.setblocking(False)
        while True:
            try:
                data, addr = recvfrom(2048)
            except BlockingIOError:
                continue
            if data == STOP:
                break
            sendto(reply, addr)
    else:
        while True:
            data, addr = recvfrom(2048)
            if data == STOP:
                break
            sendto(reply, addr)
    s.close()


def _ping(port: int, out: int, n: int, spin: bool) -> list[int]:
    """Round-trip times (ns) of ``n`` steps against the child on ``port``."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((HOST, 0))
    s.connect((HOST, port))
    payload = (bytes(range(1, 256)) * 8)[:out]
    send, recv, clock = s.send, s.recv, time.perf_counter_ns
    times = [0] * n
    s.settimeout(5.0)  # the first datagram may find the child not yet in recv
    send(payload)
    recv(2048)
    if spin:
        s.setblocking(False)
        for i in range(n):
            t0 = clock()
            send(payload)
            while True:
                try:
                    recv(2048)
                    break
                except BlockingIOError:
                    pass
            times[i] = clock() - t0
        s.setblocking(True)
    else:
        s.settimeout(None)
        for i in range(n):
            t0 = clock()
            send(payload)
            recv(2048)
            times[i] = clock() - t0
    s.send(STOP)
    s.close()
    return times


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * (len(xs) - 1) + 0.5))]


def measure(variant: str = "blocking", pin: str | None = None, steps: int = 20_000, warmup: int = 2_000,
            repeats: int = 3, out: int = STATE_BYTES, back: int = COMMAND_BYTES) -> dict:
    """Median (and p10, p90, mean) us per round trip: each repeat a fresh child
    process, ``warmup`` round trips dropped; the median of the repeats' medians.
    ``variant``: "blocking" or "spin"; ``pin``: "cross", "same" or None."""
    spin = variant == "spin"
    pcpu, ccpu = placement_cpus(pin)
    mine = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    medians, means, p10, p90 = [], [], [], []
    for _ in range(repeats):
        cmd = [sys.executable, __file__, "--echo", "--back", str(back)] + (["--spin"] if spin else [])
        if ccpu is not None:
            cmd += ["--cpu", str(ccpu)]
        child = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
        try:
            port = int(child.stdout.readline())
            _pin(pcpu)
            times = [t / 1e3 for t in _ping(port, out, warmup + steps, spin)[warmup:]]
            child.wait(5.0)
        finally:
            if mine is not None and pcpu is not None:
                os.sched_setaffinity(0, mine)
            if child.poll() is None:
                child.kill()
                child.wait()
        medians.append(statistics.median(times))
        means.append(statistics.fmean(times))
        p10.append(_pct(times, 0.1))
        p90.append(_pct(times, 0.9))
    return {
        "variant": variant,
        "placement": pin if pcpu is not None else "unpinned",
        "median_us": statistics.median(medians),
        "mean_us": statistics.median(means),
        "p10_us": statistics.median(p10),
        "p90_us": statistics.median(p90),
        "repeat_medians_us": medians,
        "steps": steps,
        "warmup": warmup,
        "repeats": repeats,
        "state_bytes": out,
        "command_bytes": back,
    }


def main(argv: list[str]) -> None:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--echo", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--spin", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--cpu", type=int, help=argparse.SUPPRESS)
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--warmup", type=int, default=2_000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=int, default=STATE_BYTES, help="bytes out (state), default %(default)s")
    p.add_argument("--back", type=int, default=COMMAND_BYTES, help="bytes back (command), default %(default)s")
    a = p.parse_args(argv)
    if a.echo:
        _echo(a.back, a.spin, a.cpu)
        return
    for variant, pin in VARIANTS:
        r = measure(variant, pin, a.steps, a.warmup, a.repeats, a.out, a.back)
        print(describe(r))


#: what benchmarks/run.py measures: (variant, placement); the first is the floor the ratio is quoted against
VARIANTS = (("blocking", "cross"), ("blocking", None), ("blocking", "same"), ("spin", "cross"))


def describe(r: dict) -> str:
    return (f"UDP ping-pong floor, {r['variant']}, {r['placement']} ({r['state_bytes']} B out, "
            f"{r['command_bytes']} B back): median {r['median_us']:.1f} us per round trip (p10 {r['p10_us']:.1f}, "
            f"p90 {r['p90_us']:.1f}, mean {r['mean_us']:.1f}; repeats "
            f"{', '.join(f'{m:.1f}' for m in r['repeat_medians_us'])})")


if __name__ == "__main__":
    main(sys.argv[1:])
