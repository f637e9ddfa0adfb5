"""Test helper: a UDP impairment proxy between the plant emulator and the
autopilot, and a launcher that runs the two processes through it.

    emulator --udpout--> [P  ImpairProxy  ] --> A  autopilot (udpin)
    emulator <---------- [   (thread)     ] <-- A

Everything is on 127.0.0.1. Impairments apply to vessel -> autopilot traffic
only, inside time windows measured on the proxy's clock from the first vessel
datagram (which is, to a few ms, the emulator's mission time: it publishes
from its first step):

* ``drop``: black-hole every datagram in the window(s);
* ``mutate``: ``fn(msg) -> list[msg]`` applied to every parsed MAVLink
  message of a datagram in the window; the result is re-packed with a
  ``new_mav(1, 1)`` packer (the vessel's ids) and sent as one datagram;
* ``reorder``: swap consecutive datagrams in the window.

Autopilot -> vessel datagrams are forwarded unchanged to the emulator's source
address. The thread stops on a flag (socket timeouts of 20 ms); ``stop`` joins it.
"""

from __future__ import annotations

import copy
import math
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from drivers.mav import new_mav, pack
from drivers.mavlink_codec import parse_stream

HOST = "127.0.0.1"
ROOT = Path(__file__).resolve().parent.parent

Window = tuple[float, float]


def _in(windows, t: float) -> bool:
    if windows is True:
        return True
    return any(a <= t < b for a, b in windows or ())


class ImpairProxy:
    def __init__(self, autopilot_port: int) -> None:
        self.ap_addr = (HOST, autopilot_port)
        self.vessel_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vessel_sock.bind((HOST, 0))
        self.ap_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.ap_sock.bind((HOST, 0))
        for s in (self.vessel_sock, self.ap_sock):
            s.settimeout(0.02)
        self.vessel_addr = None  # the emulator's source address, learnt
        self.t0 = None  # proxy clock: first vessel datagram
        # impairments (switchable at any time)
        self.drop: list[Window] | bool = []
        self.mutate: Callable | None = None
        self.mutate_windows: list[Window] | bool = True
        self.reorder: list[Window] | bool = []
        # parser and packer with the vessel's ids
        self._parser = new_mav(1, 1)
        self._packer = new_mav(1, 1)
        self._held: bytes | None = None
        self._held_t = 0.0
        self.counts = {"to_ap": 0, "to_vessel": 0, "dropped": 0, "mutated": 0, "reordered": 0, "bad": 0}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="impair-proxy", daemon=True)
        self.error: BaseException | None = None

    @property
    def vessel_port(self) -> int:
        return self.vessel_sock.getsockname()[1]

    def t(self) -> float:
        return -math.inf if self.t0 is None else time.monotonic() - self.t0

    # ------------------------------------------------------------ lifecycle
    def start(self) -> "ImpairProxy":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)
        for s in (self.vessel_sock, self.ap_sock):
            s.close()

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def __enter__(self) -> "ImpairProxy":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------ forwarding
    def _loop(self) -> None:
        try:
            while not self._stop.is_set():
                r, _, _ = select.select([self.vessel_sock, self.ap_sock], [], [], 0.02)
                if self.vessel_sock in r:
                    try:
                        data, addr = self.vessel_sock.recvfrom(65535)
                    except OSError:
                        data = None
                    if data is not None:
                        self.vessel_addr = addr
                        if self.t0 is None:
                            self.t0 = time.monotonic()
                        self._from_vessel(data)
                elif self._held is not None and time.monotonic() - self._held_t > 0.1:
                    self._to_ap(self._held)  # nothing came for 100 ms: do not hold forever
                    self._held = None
                if self.ap_sock in r:
                    try:
                        data, _ = self.ap_sock.recvfrom(65535)
                    except OSError:
                        data = None
                    if data is not None and self.vessel_addr is not None:
                        self._send(self.vessel_sock, data, self.vessel_addr)
                        self.counts["to_vessel"] += 1
        except BaseException as exc:  # reported by the test
            self.error = exc

    def _send(self, sock, data: bytes, addr) -> None:
        try:
            sock.sendto(data, addr)
        except OSError:
            pass  # peer not there (yet / any more)

    def _to_ap(self, data: bytes) -> None:
        self._send(self.ap_sock, data, self.ap_addr)
        self.counts["to_ap"] += 1

    def _from_vessel(self, data: bytes) -> None:
        t = self.t()
        if _in(self.drop, t):
            self.counts["dropped"] += 1
            return
        if self.mutate is not None and _in(self.mutate_windows, t):
            msgs, n_bad = parse_stream(self._parser, data)
            self.counts["bad"] += n_bad
            out = []
            for m in msgs:
                out.extend(self.mutate(m))
            data = b"".join(pack(self._packer, m) for m in out)
            self.counts["mutated"] += 1
            if not data:
                return
        if _in(self.reorder, t):
            if self._held is None:
                self._held, self._held_t = data, time.monotonic()
                return
            held, self._held = self._held, None
            self._to_ap(data)
            self._to_ap(held)
            self.counts["reordered"] += 1
            return
        if self._held is not None:
            self._to_ap(self._held)
            self._held = None
        self._to_ap(data)


# ---------------------------------------------------------------- mutators
def clone(msg):
    """A copy of a parsed message whose fields can be changed and re-packed."""
    return copy.copy(msg)


def nan_local_x(msg):
    if msg.get_type() == "LOCAL_POSITION_NED":
        m = clone(msg)
        m.x = math.nan
        return [m]
    return [msg]


def nan_local_x_once_at(times_s):
    """NaN in the first LOCAL_POSITION_NED stamped at or after each of ``times_s`` (vessel clock):
    exactly one bad sample per time, the rest untouched."""
    todo = sorted(round(t * 1000) for t in times_s)

    def fn(msg):
        if msg.get_type() == "LOCAL_POSITION_NED" and todo and msg.time_boot_ms >= todo[0]:
            todo.pop(0)
            return nan_local_x(msg)
        return [msg]

    return fn


def lat_out_of_range(msg):
    if msg.get_type() in ("GLOBAL_POSITION_INT", "GPS_RAW_INT"):
        m = clone(msg)
        m.lat = 950_000_000  # 95 deg
        return [m]
    return [msg]


def position_jump(dx_m: float = 100.0):
    """+dx_m north on LOCAL_POSITION_NED.x and the same on GLOBAL_POSITION_INT.lat."""
    dlat = round(dx_m / 111_194.9 * 1e7)  # 1 deg of latitude ~ 111.2 km (spherical)

    def fn(msg):
        t = msg.get_type()
        if t == "LOCAL_POSITION_NED":
            m = clone(msg)
            m.x = msg.x + dx_m
            return [m]
        if t == "GLOBAL_POSITION_INT":
            m = clone(msg)
            m.lat = msg.lat + dlat
            return [m]
        return [msg]

    return fn


def time_backwards(dt_ms: int = 3000):
    """Every stamp (time_boot_ms, time_usec) dt_ms earlier: the vessel clock jumps back."""

    def fn(msg):
        m = clone(msg)
        if hasattr(m, "time_boot_ms") and m.get_type() != "SYSTEM_TIME":
            m.time_boot_ms = max(0, int(msg.time_boot_ms) - dt_ms)
        elif hasattr(m, "time_usec"):
            m.time_usec = max(0, int(msg.time_usec) - dt_ms * 1000)
        return [m]

    return fn


def duplicate(msg):
    return [msg, msg]


# ---------------------------------------------------------------- launcher
def await_port_file(path: str | Path, proc: subprocess.Popen, timeout_s: float = 30.0) -> int:
    """The port an autopilot started with ``--connect udpin:127.0.0.1:0 --port-file path`` has
    bound (how shiphil run starts it: no port chosen beforehand that another process could take
    first); AssertionError if it exits or has not bound within ``timeout_s``."""
    from drivers.link import LinkError, await_port_file as wait

    try:
        port = wait(path, timeout_s, "--port-file", alive=lambda: proc.poll() is None)
    except LinkError:
        raise AssertionError(f"the autopilot bound no port within {timeout_s} s") from None
    if port is None:
        raise AssertionError(f"the autopilot exited ({proc.returncode}) before binding its port")
    return port


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((HOST, 0))
    port = s.getsockname()[1]
    s.close()
    return port


class Run:
    """Autopilot and emulator (realtime) with an :class:`ImpairProxy` between them.

    ``actions``: [(t_s, fn(run))] called ``t_s`` after the emulator started
    (e.g. SIGSTOP of the autopilot). The emulator runs ``emulator_extra_s``
    longer than the autopilot so that the autopilot's last steps still get
    fresh samples (and the emulator's watchdog does not fire before it ends). ``finish`` waits, kills in every path and
    returns {"autopilot", "emulator": npz dicts, "rc": (ap, emu), "stderr"}.
    """

    def __init__(self, scenario: str | Path, duration_s: float, proxy: ImpairProxy | None = None,
                 actions=(), timeout_s: float | None = None, emulator_extra_s: float = 0.5) -> None:  # fmt: skip
        self.emulator_extra_s = emulator_extra_s
        self.scenario = str(scenario)
        self.duration = duration_s
        self.ap_port = proxy.ap_addr[1] if proxy is not None else free_udp_port()
        self.proxy = proxy if proxy is not None else ImpairProxy(self.ap_port)
        self.actions = list(actions)
        self.timeout = timeout_s if timeout_s is not None else duration_s + 30.0
        self.tmp = Path(tempfile.mkdtemp(prefix="shiphil-impair-"))
        self.procs: list[subprocess.Popen] = []
        self._timers: list[threading.Timer] = []
        self.ap = self.emu = None

    def start(self) -> "Run":
        common = ["--config", self.scenario, "--mode", "realtime"]
        ap_d = ["--duration", repr(self.duration)]
        emu_d = ["--duration", repr(self.duration + self.emulator_extra_s)]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        try:
            if not self.proxy.running:
                self.proxy.start()
            # the autopilot binds a free port and names it (--port-file), as shiphil run starts it: a
            # port chosen free here was once taken meanwhile by another process (a socket's ephemeral
            # port, in a suite of four concurrent runs); the proxy forwards to the port it bound
            pf = self.tmp / "autopilot.port"
            self.ap = subprocess.Popen(
                [sys.executable, "-m", "shiphil.autopilot_app", *common, *ap_d, "--connect", f"udpin:{HOST}:0",
                 "--port-file", str(pf), "--history", str(self.tmp / "autopilot.npz")],
                stdout=subprocess.DEVNULL, stderr=open(self.tmp / "autopilot.err", "w"), env=env, cwd=ROOT,
            )  # fmt: skip
            self.procs.append(self.ap)
            self.ap_port = await_port_file(pf, self.ap)
            self.proxy.ap_addr = (HOST, self.ap_port)
            self.emu = subprocess.Popen(
                [sys.executable, "-m", "shiphil.emulator_app", *common, *emu_d, "--connect",
                 f"udpout:{HOST}:{self.proxy.vessel_port}", "--history", str(self.tmp / "emulator.npz"),
                 "--sensors", "none"],
                stdout=subprocess.DEVNULL, stderr=open(self.tmp / "emulator.err", "w"), env=env, cwd=ROOT,
            )  # fmt: skip
            self.procs.append(self.emu)
            for t_s, fn in self.actions:
                tm = threading.Timer(t_s, fn, args=(self,))
                tm.daemon = True
                tm.start()
                self._timers.append(tm)
        except BaseException:
            self.kill()
            raise
        return self

    def kill(self) -> None:
        for tm in self._timers:
            tm.cancel()
        for p in self.procs:
            if p.poll() is None:
                try:
                    p.send_signal(signal.SIGCONT)  # a stopped child cannot die of SIGTERM
                except OSError:
                    pass
                p.kill()
            p.wait()
        self.proxy.stop()

    def finish(self) -> dict:
        try:
            end = time.monotonic() + self.timeout
            while any(p.poll() is None for p in self.procs):
                if time.monotonic() > end:
                    raise TimeoutError(f"impaired run did not finish within {self.timeout:.0f} s")
                time.sleep(0.05)
        finally:
            self.kill()
        err = {n: (self.tmp / f"{n}.err").read_text() for n in ("autopilot", "emulator")}
        out = {"rc": (self.ap.returncode, self.emu.returncode), "stderr": err, "proxy": dict(self.proxy.counts),
               "proxy_error": self.proxy.error}  # fmt: skip
        for n in ("autopilot", "emulator"):
            f = self.tmp / f"{n}.npz"
            out[n] = dict(np.load(f)) if f.exists() else None
        for f in self.tmp.iterdir():
            f.unlink()
        self.tmp.rmdir()
        return out


def run_impaired(scenario, duration_s: float, proxy: ImpairProxy | None = None, actions=()) -> dict:
    return Run(scenario, duration_s, proxy, actions).start().finish()
