"""The UDP impairment proxy between the plant emulator and the autopilot.

    python -m shiphil.impair_proxy --listen PORT --autopilot-port PORT --spec SPEC
                                   [--speed-factor F] [--stats PATH.json]
                                   [--rrd PART.rrd | --viewer URL] [--recording-id ID]

    emulator --udpout--> 127.0.0.1:LISTEN [proxy] --> 127.0.0.1:AUTOPILOT (udpin)
    emulator <---------- (its source address) [proxy] <-- autopilot

``shiphil run --mode realtime|lockstep --impair SPEC`` (or a ``[hil.impair]``
table) starts it between the two processes (shiphil/bridge.py). Everything is on
127.0.0.1. Down (vessel -> autopilot) and up (autopilot -> vessel) datagrams
each go through a seeded :class:`drivers.impair.ImpairStage` of the spec (its
``dir=`` leaves the other direction clean), on mission time: the monotonic
time since the first vessel datagram (about the vessel's mission time 0, when
it starts publishing) times the scenario's speed factor, so ``delay=20ms`` and
``outage=35s+2s`` mean mission time at any speed factor.

Counters per direction go to the run's Rerun recording under
``/link/impair/{down,up}/*`` (10 rows per mission second) and, on exit
(SIGTERM or SIGINT), to ``--stats`` as JSON: the bridge puts them in the run
summary's ``impair`` entry.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import socket
import sys
import time
from pathlib import Path

from drivers.impair import DOWN, UP, ImpairStage
from drivers.link import LinkError, await_port_file, write_port_file
from shipbase.errors import EXIT_USAGE
from shipbase.impair_spec import ImpairSpecError, parse_spec
from shipbase.rows import Field, RowLog, RowSchema
from shiphil import stopping

HOST = "127.0.0.1"
ROW_EVERY_S = 0.1  # mission time between two recorded rows of counters
IDLE_WAIT_S = 0.05  # the longest select when nothing is due (wall time)
COUNTERS = ("pushed", "sent", "dropped", "outage_dropped", "duplicated", "reordered", "corrupted")
# a recorded row: t, then per direction the counters, the mean delay (ms) and "in an outage" (0/1)
ROW = ("t", *(f"{d}_{k}" for d in ("down", "up") for k in (*COUNTERS, "delay_mean_ms", "outage")))
ROW_SCHEMA = RowSchema("impair", [Field(n, "") for n in ROW])


def command(listen_port: int, autopilot_port: int | None, spec_text: str, speed_factor: float,
            stats: str | Path) -> list[str]:
    """The proxy's command line (the bridge's way to start it; the bridge adds the
    recording options, with the recorder it started for the proxy, and ``--autopilot-port``
    when ``autopilot_port`` is None: once the autopilot has bound its port)."""
    port = [] if autopilot_port is None else ["--autopilot-port", str(autopilot_port)]
    return [sys.executable, "-m", "shiphil.impair_proxy", "--listen", str(listen_port), *port,
            "--spec", spec_text, "--speed-factor", repr(speed_factor), "--stats", str(stats)]  # fmt: skip


def ready_path(stats: str | Path) -> Path:
    """The port file the proxy started with ``--stats stats`` writes once its sockets are bound:
    the port it listens on (with ``--listen 0``, the free port the system chose)."""
    return Path(f"{stats}.ready")


def wait_ready(proc, stats: str | Path, timeout_s: float = 15.0) -> int | None:
    """Wait until the proxy started with ``--stats stats`` has bound its sockets (its
    :func:`ready_path`), it exited, or the timeout. Returns the port it listens on, or None."""
    try:
        return await_port_file(ready_path(stats), timeout_s, "--stats", alive=lambda: proc.poll() is None)
    except LinkError:
        return None


def read_stats(path: str | Path) -> dict | None:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


class Proxy:
    """The two sockets, the two stages and the forwarding; ``step`` does one pass."""

    def __init__(self, listen_port: int, autopilot_port: int, spec, speed_factor: float = 1.0) -> None:
        self.spec = spec
        self.speed = speed_factor
        self.ap_addr = (HOST, autopilot_port)
        self.vessel_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.ap_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.vessel_sock.bind((HOST, listen_port))
            self.ap_sock.bind((HOST, 0))
        except OSError:
            self.close()
            raise
        for s in (self.vessel_sock, self.ap_sock):
            s.setblocking(False)
        self.vessel_addr = None  # the emulator's source address, learnt from its first datagram
        self.t0: float | None = None  # monotonic time of the first vessel datagram
        self.stages = {"down": ImpairStage(spec, stream=DOWN, origin_s=0.0),
                       "up": ImpairStage(spec, stream=UP, origin_s=0.0)}  # fmt: skip
        # the counter rows, handed to the recorder a chunk at a time (or dropped): a soak of hours
        # through the proxy kept every row before (+21 MB per hour, measured)
        self.rows = RowLog(ROW_SCHEMA, chunk_rows=round(1.0 / ROW_EVERY_S))
        self._next_row = 0.0
        self.send_errors = 0

    def now(self) -> float:
        """Mission time (s) since the first vessel datagram; 0 before it."""
        return 0.0 if self.t0 is None else (time.monotonic() - self.t0) * self.speed

    def wait_s(self) -> float:
        nd = [t for t in (st.next_due() for st in self.stages.values()) if t is not None]
        if not nd or self.t0 is None:
            return IDLE_WAIT_S
        return min(IDLE_WAIT_S, max(0.0, (min(nd) - self.now()) / self.speed))

    def _drain(self, sock) -> list[tuple[bytes, tuple]]:
        out = []
        while True:
            try:
                out.append(sock.recvfrom(65536))
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:  # e.g. ECONNREFUSED of an earlier send on Linux: nothing to read
                return out

    def _send(self, sock, data: bytes, addr) -> None:
        try:
            sock.sendto(data, addr)
        except OSError:
            self.send_errors += 1  # the peer not there (yet, or any more)

    def step(self) -> None:
        r, _, _ = select.select([self.vessel_sock, self.ap_sock], [], [], self.wait_s())
        if self.vessel_sock in r:
            for data, addr in self._drain(self.vessel_sock):
                self.vessel_addr = addr
                if self.t0 is None:
                    self.t0 = time.monotonic()
                self.stages["down"].push(self.now(), data)
        if self.ap_sock in r:
            for data, _ in self._drain(self.ap_sock):
                if self.vessel_addr is not None:  # the autopilot answers only a vessel it heard
                    self.stages["up"].push(self.now(), data)
        now = self.now()
        for d in self.stages["down"].due(now):
            self._send(self.ap_sock, d, self.ap_addr)
        for d in self.stages["up"].due(now):
            self._send(self.vessel_sock, d, self.vessel_addr)
        if self.t0 is not None and now >= self._next_row:
            self._next_row = now + ROW_EVERY_S
            self.rows.append(self.row(now))

    def row(self, now: float) -> tuple:
        out: list[float] = [now]
        for name in ("down", "up"):
            st = self.stages[name]
            c = st.counters
            in_outage = st.spec.applies(DOWN if name == "down" else UP) and any(
                a <= now < a + b for a, b in self.spec.outages
            )
            out += [getattr(c, k) for k in COUNTERS] + [1e3 * c.delay_mean_s, float(in_outage)]
        return tuple(float(x) for x in out)

    def stats(self) -> dict:
        return {"spec": self.spec.text(), "direction": self.spec.direction, "seed": self.spec.seed,
                "speed_factor": self.speed, "time_zero": "first vessel datagram",
                "mission_s": self.now(), "send_errors": self.send_errors,
                **{name: st.counters.as_dict() for name, st in self.stages.items()}}  # fmt: skip

    def close(self) -> None:
        for s in (self.vessel_sock, self.ap_sock):
            s.close()


def _write_stats(path: str, stats: dict) -> None:
    tmp = Path(f"{path}.tmp")
    tmp.write_text(json.dumps(stats, indent=2) + "\n")
    os.replace(tmp, path)


def _recorder(args):
    if not (args.rrd or args.viewer or args.recorder_fd is not None):
        return None
    from shiphil import recording

    # a part merged with the two processes' own: their blueprint, not a second one
    rec = recording.Recorder(args.recording_id or recording.new_recording_id(), path=args.rrd,
                             connect_url=args.viewer, with_blueprint=False, fd=args.recorder_fd)  # fmt: skip
    return rec


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="impair-proxy", description="a seeded UDP impairment proxy on 127.0.0.1 "
                                "between the plant emulator and the autopilot")  # fmt: skip
    p.add_argument("--listen", type=int, required=True, metavar="PORT",
                   help="the port the emulator sends to (0: a free one, written to --stats PATH.ready)")
    p.add_argument("--autopilot-port", type=int, required=True, metavar="PORT", help="the autopilot's udpin port")
    p.add_argument("--spec", required=True, help="the impairment, e.g. 'loss=5%%,delay=20ms,outage=35s+2s'")
    p.add_argument("--speed-factor", type=float, default=1.0, help="mission time per wall second (hil.speed_factor)")
    p.add_argument("--stats", metavar="PATH.json", help="write the counters here on exit")
    p.add_argument("--rrd", metavar="PATH.rrd", help="record the counters to this Rerun file")
    p.add_argument("--viewer", metavar="URL", help="stream them to a Rerun viewer")
    p.add_argument("--recording-id", help="Rerun recording id (the run's)")
    p.add_argument("--recorder-fd", type=int, help=argparse.SUPPRESS)  # shiphil run's (recording.serve)
    return p


#: what a run imports on first use, imported before stop signals are taken (shiphil.stopping.preload):
#: numpy.random (the stages' generators), the recorder, and shutil (argparse's help formatter)
RUN_IMPORTS = ("numpy.random", "shiphil.recording", "multiprocessing.connection", "shutil")


def main(argv: list[str] | None = None) -> int:
    stopping.preload(RUN_IMPORTS)  # started by shiphil run with stop signals blocked until stop_once
    return stopping.run_main("impair-proxy", _main, argv)


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    stopping.stop_once()
    try:
        spec = parse_spec(args.spec, where="--spec")
        if not (0 < args.speed_factor < float("inf")):
            raise ImpairSpecError(f"--speed-factor {args.speed_factor!r}: must be > 0")
        proxy = Proxy(args.listen, args.autopilot_port, spec, args.speed_factor)
    except ImpairSpecError as exc:
        print(f"impair-proxy: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        print(f"impair-proxy: error: 127.0.0.1:{args.listen}: cannot bind: {exc.strerror}", file=sys.stderr)
        return EXIT_USAGE
    recorder = _recorder(args)
    if args.stats:  # bound and recording: the bridge may start the vessel (wait_ready), on this port
        write_port_file(ready_path(args.stats), proxy.vessel_sock.getsockname()[1])
    if recorder is not None:
        from shiphil.recording import columns_for

        recorder.attach(proxy.rows, 0, columns_for(ROW, {n: f"/link/impair/{n.replace('_', '/', 1)}" for n in ROW[1:]}))
    else:
        proxy.rows.add_sink(lambda arr: None)  # nothing records them: nothing kept either
    try:
        while True:
            proxy.step()
    except KeyboardInterrupt:
        pass
    finally:
        stopping.hold()
        if proxy.t0 is not None:
            proxy.rows.append(proxy.row(proxy.now()))
        proxy.rows.flush()
        if args.stats:
            _write_stats(args.stats, proxy.stats())
        proxy.close()
        if recorder is not None:
            recorder.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())


# ---------------------------------------------------------------- the bridge's side
def resolve(scenario, impair: str | None, mode: str, config_path: str, profile: str | None = None,
            link: str | None = None):
    """The impairment a run asks for: ``impair`` (``--impair``; "" is none)
    replaces the scenario's ``[hil.impair]``. None when nothing is impaired.

    Realtime and lockstep. Lockstep is a request and its answer over the
    lossy link, made reliable by re-sending (plant_emulator/emulator.py,
    autopilot/process.py): that needs commands naming the state they answer,
    so in lockstep a command profile without (``ardupilot``'s MANUAL_CONTROL,
    DroneCAN) is refused (ImpairSpecError, exit 2); so is offline, which has
    no link. ``profile``/``link``: the run's command profile and link (None:
    the scenario's)."""
    if impair is not None:
        spec, where = parse_spec(impair, where="--impair"), "--impair"
    else:
        spec, where = scenario.hil.impair.resolved(), f"{config_path}: hil.impair"
    if not spec.active:
        return None
    if mode not in ("realtime", "lockstep"):
        raise ImpairSpecError(f"{where}: realtime or lockstep only (mode {mode!r} has no link to impair)")
    if mode == "lockstep":
        link = link or scenario.hil.command_link
        unstamped = None
        if link == "can":
            if scenario.can.profile == "dronecan":
                unstamped = "can.profile 'dronecan' (its commands do not name the state they answer)"
        elif (profile or scenario.hil.command_profile) != "hil":
            unstamped = (f"command profile {profile or scenario.hil.command_profile!r} (MANUAL_CONTROL does not "
                         "name the state it answers)")
        if unstamped is not None:
            raise ImpairSpecError(f"{where}: lockstep through an impaired link re-sends a state until its answer "
                                  f"comes, which needs commands stamped with it: not with {unstamped}; use "
                                  "--mode realtime, or the 'hil' profile")  # fmt: skip
    return spec


def summary(tmp: Path, autopilot_hist: dict) -> dict:
    """The run summary's ``impair`` entry: the proxy's counters per direction
    (``down``, ``up``) and, on the CAN link, the autopilot's CAN stage
    (``can_up``); the proxy's files are removed from ``tmp``."""
    out = read_stats(tmp / "impair.json") or {"error": "the impairment proxy wrote no counters"}
    can = {k[len("can_impair_"):]: float(v) if "ms" in k else int(v)
           for k, v in autopilot_hist.items() if k.startswith("can_impair_")}  # fmt: skip
    if can:
        out["can_up"] = can
    for name in ("impair.json", "impair.err", "impair.json.ready"):
        (tmp / name).unlink(missing_ok=True)
    return out
