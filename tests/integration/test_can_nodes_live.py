"""The CAN nodes live: a real emulator process (and a real bridge) on the
host-local bus, driven frame by frame from this test: every safety rule, the
rudder hold, random frames at a saturated bus's rate, node faults reported.
(Split from test_can_bridge.py so the suite's workers share the realtime load.)"""

from __future__ import annotations

import os
import random
import signal
import socket
import subprocess
import sys
import time

import can
import numpy as np
import pytest

from drivers.can_codec import CommandCodec, FaultCode, Mode, NodeFault, PropulsionStatus, RudderStatus
from drivers.can_local import LocalCanBus
from plant_emulator.can_nodes import FLAG_REJECTED, FLAG_TIMEOUT
from shiphil.bridge import run_bridge
from shipbase.config import load_scenario
from tests.conftest import fuzz_frames, scenario_copy
from tests.integration.test_can_bridge import CAN_LINE, _channel, _random_frame

class _Vessel:
    """A plant-emulator process in realtime with its commands on a CAN channel;
    the test is the autopilot's CAN node."""

    def __init__(self, tmp_path, duration_s: float, config: str = CAN_LINE):
        self.channel = _channel("node")
        self.sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the vessel's MAVLink goes here
        self.sink.bind(("127.0.0.1", 0))
        self.sink.setblocking(False)
        self.hist = tmp_path / "emu.npz"
        self.bus = LocalCanBus(self.channel)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "shiphil.emulator_app", "--config", config, "--mode", "realtime",
             "--duration", str(duration_s), "--sensors", "none", "--link", "can", "--can-channel", self.channel,
             "--connect", f"udpout:127.0.0.1:{self.sink.getsockname()[1]}", "--history", str(self.hist)],
            stderr=subprocess.PIPE, text=True)
        self.codec = CommandCodec()
        self.counter = 0
        self.frames: list[tuple[float, object]] = []  # (time received, decoded)

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            m = self.bus.recv(0.005)
            if m is not None:
                self.frames.append((time.monotonic(), self.codec.decode_message(m)))
            try:
                while True:
                    self.sink.recv(4096)
            except BlockingIOError:
                pass

    def wait_started(self) -> None:
        end = time.monotonic() + 15
        while not self.frames and time.monotonic() < end:
            self.pump(0.05)
        assert self.frames, "the emulator's CAN nodes never spoke"

    def send_raw(self, fid: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))

    def command(self, thrust=1e5, rudder=0.2, counter=None, seconds=0.0) -> None:
        """Good commands at 50 Hz for ``seconds`` (or one)."""
        end = time.monotonic() + seconds
        while True:
            if counter is None:
                self.counter = (self.counter + 1) % 16
            c = self.counter if counter is None else counter
            self.send_raw(*self.codec.encode_command(thrust, rudder, Mode.ACTIVE, 0, c))
            self.pump(0.02)
            if time.monotonic() >= end:
                return

    def since(self, t0: float, kind):
        return [(t, f) for t, f in self.frames if t >= t0 and isinstance(f, kind)]

    def close(self):
        """Stops the emulator (SIGTERM: it stops as at its duration, history written, exit 0)
        once the test is done with it, instead of waiting out a duration set long enough
        for a loaded machine."""
        self.bus.shutdown()
        self.sink.close()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(20)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
        return self.proc.returncode, self.proc.stderr.read()


def _out_of_range_command(codec, counter: int) -> bytes:
    msg = codec.db.get_message_by_name("AP_COMMAND")
    raw = bytearray(msg.encode({"ThrustDemand": 0, "RudderDemand": 0, "StampMs": 0, "Mode": 1,
                                "AliveCounter": counter, "Checksum": 0}, strict=True))
    raw[2:4] = (9000).to_bytes(2, "little", signed=True)  # 0.9 rad: the DBC allows 0.7
    raw[7] = (sum(raw[:7]) & 0xFF) ^ 0xFF  # a good checksum: only the range is wrong
    return bytes(raw)


def _engage(v, name: str, timeout_s: float = 5.0) -> None:
    """Good commands until both nodes' status says engaged (fault flags 0), then 0.1 s more."""
    end = time.monotonic() + timeout_s
    while True:
        v.command(seconds=0.1)
        now = time.monotonic()
        st, rs = v.since(now - 0.05, PropulsionStatus), v.since(now - 0.05, RudderStatus)
        if st and rs and st[-1][1].fault == 0 and rs[-1][1].fault == 0:
            break
        assert now < end, f"{name}: not engaged before the fault: {st[-1:]} {rs[-1:]}"
    v.command(seconds=0.1)


def test_every_safety_rule_with_a_real_emulator(tmp_path):
    """Each rule: good commands, then the fault; both nodes must answer with a
    NODE_FAULT naming it, flag it in their status, go to the safe state (zero
    thrust, rudder amidships) and come back after good frames (latched, so
    after 1 s of them, from the third fault within 5 s on)."""
    v = _Vessel(tmp_path, duration_s=60.0)  # stopped by close() when done (~9 s)
    try:
        v.wait_started()
        faults = {
            "frozen": FaultCode.ALIVE_COUNTER_FROZEN,
            "checksum": FaultCode.CHECKSUM_BAD,
            "length": FaultCode.WRONG_LENGTH,
            "range": FaultCode.SIGNAL_OUT_OF_RANGE,
            "timeout": FaultCode.COMMAND_TIMEOUT,
        }
        seen = {}
        for name, code in faults.items():
            # engaged (recovered from the previous rule): good commands until both nodes' status
            # says so: 5 good frames (0.1 s) after the first two faults; from the third fault
            # within 5 s on, the node is latched and needs 50 good frames (1 s)
            _engage(v, name)
            t0 = time.monotonic()
            if name == "frozen":
                for _ in range(3):
                    v.command(counter=v.counter)
            elif name == "checksum":
                fid, data = v.codec.encode_command(1e5, 0.2, Mode.ACTIVE, 0, (v.counter + 1) % 16)
                v.send_raw(fid, data[:7] + bytes([data[7] ^ 0x5A]))
            elif name == "length":
                fid, data = v.codec.encode_command(1e5, 0.2, Mode.ACTIVE, 0, (v.counter + 1) % 16)
                v.send_raw(fid, data[:6])
            elif name == "range":
                v.send_raw(0x100, _out_of_range_command(v.codec, (v.counter + 1) % 16))
            v.pump(0.6)
            nf = [(t, f) for t, f in v.since(t0, NodeFault) if f.fault_code == code]
            assert {f.node_id.name for _, f in nf} == {"RUDDER", "PROPULSION"}, f"{name}: {nf}"
            assert len(nf) == 2, f"{name}: one fault frame per node, got {len(nf)}"
            delay = nf[0][0] - t0
            if name == "timeout":  # 0.25 s of silence, then within a tick or two (50 Hz) + scheduling
                assert 0.2 <= delay <= 0.25 + 0.15, delay
            else:
                assert delay < 0.15, f"{name}: fault frame after {delay:.3f} s"
            flag = FLAG_TIMEOUT if name == "timeout" else FLAG_REJECTED
            # the status flags until silence turns any fault into a timeout (0.25 s)
            t_f = nf[0][0]
            late = [(t, f) for t, f in v.since(t_f + 0.03, RudderStatus) if t < t_f + 0.2]
            assert late and all(f.fault & flag for _, f in late), f"{name}: status flags {late}"
            seen[name] = delay
        # unknown ids are counted and ignored
        for i in range(10):
            v.send_raw(0x555, bytes(8))
        _engage(v, "unknown ids")  # after the fifth fault: latched, 50 good frames (1 s)
    finally:
        rc, err = v.close()
    assert rc == 0, err
    h = np.load(v.hist)
    safe = h["can_safe_propulsion"] > 0.5
    assert safe.any() and (~safe).any()
    # safe state: the demands the actuators follow are zero thrust, rudder amidships
    assert np.all(h["can_thrust_demand"][safe] == 0.0) and np.all(h["can_rudder_demand"][safe] == 0.0)
    assert np.nanmax(h["can_thrust_demand"]) == pytest.approx(1e5, abs=10)
    assert int(h["can_unknown_ids"]) >= 10
    for code in ("alive_counter_frozen", "checksum_bad", "wrong_length", "signal_out_of_range", "command_timeout"):
        assert int(h[f"can_fault_{code}"]) >= 2, code  # rudder and propulsion node
    assert "checksum_bad" in err and "safe state" in err


def test_rudder_hold_by_config(tmp_path):
    """rudder_safe = "hold": after a fault the rudder keeps its last demand; thrust still goes
    to zero. The scenario's key through to the nodes the emulator builds from it (DbcNodes),
    on a simulated clock: the rule is the nodes' logic (tests/unit/test_can_nodes.py), and
    the emulator process's nodes on a real bus are test_every_safety_rule_with_a_real_emulator's
    (this test ran a 5 s emulator process of its own before)."""
    from plant_emulator.can_nodes import DbcNodes

    cfg = scenario_copy(tmp_path, "can_line")
    text = cfg.read_text()
    assert 'rudder_safe = "amidships"' in text
    cfg.write_text(text.replace('rudder_safe = "amidships"', 'rudder_safe = "hold"'))
    s = load_scenario(cfg)
    assert s.can.rudder_safe == "hold"
    codec = CommandCodec()
    nodes = DbcNodes(s.can, codec, s.vessel)
    t = 0.0
    for k in range(25):  # 0.5 s of good commands at 50 Hz
        t = 0.02 * k
        fid, data = codec.encode_command(1e5, 0.3, Mode.ACTIVE, 0, (k + 1) % 16)
        nodes.handle(can.Message(arbitration_id=fid, data=data, is_extended_id=False), t)
        nodes.tick(t)
    thrust, rudder = nodes.demands()
    assert thrust == pytest.approx(1e5, abs=10) and rudder == pytest.approx(0.3, abs=1e-4)
    fid, data = codec.encode_command(1e5, 0.3, Mode.ACTIVE, 0, 26 % 16)
    nodes.handle(can.Message(arbitration_id=fid, data=data[:7] + bytes([data[7] ^ 0xFF]), is_extended_id=False),
                 t + 0.02)
    for k in range(1, 26):  # and 0.5 s on, through the command timeout: still held
        nodes.tick(t + 0.02 * k)
        thrust, rudder = nodes.demands()
        assert thrust == 0.0 and rudder == pytest.approx(0.3, abs=1e-4), k
    assert nodes.counts()["can_fault_checksum_bad"] >= 1


# ------------------------------------------------------------------ fuzz


def test_fuzz_into_real_processes(tmp_path):
    """Random frames (40,000 x SHIPHIL_FUZZ_SCALE: 8,000 in the suite) onto the bus of a
    running realtime bridge, at 8,000 frames/s (a saturated 1 Mbit/s bus; both
    processes receive every one): neither crashes, both count them, and the
    commands sent stay finite and in range. 8,000 frames are a second of saturation:
    50 control steps, twice hil.stale_s, so a receive path that starved the loop would
    fail safe; what the frames' contents reach is the in-process fuzz's (20,000 frames of
    the same generator into both sides, test_can_bridge.py; 10^6 in the long runs)."""
    import threading

    n = fuzz_frames(40_000)
    # start-up, then the frames at up to 8,000/s: the window allows 1,000/s, what one sender
    # thread on a loaded 2-core machine keeps up with (at 2,000/s it fell 24 % short under
    # the load of several suites)
    duration = 4.0 + n / 1000
    s = load_scenario(CAN_LINE, duration_s=duration)
    ch = _channel("fuzz")
    result = {}

    def bridge():
        try:
            result["run"] = run_bridge(CAN_LINE, s, "realtime", "nftsmc", duration_s=duration, link="can",
                                       can_channel=ch, can_log=tmp_path / "fuzz.asc")
        except Exception as exc:  # reported below
            result["error"] = exc

    th = threading.Thread(target=bridge)
    th.start()
    bus = LocalCanBus(ch)
    try:
        end = time.monotonic() + 15
        while len(os.listdir(bus.directory)) < 3 and time.monotonic() < end:
            time.sleep(0.05)  # both processes on the bus
        time.sleep(1.0)
        rng = random.Random(7)
        codec = CommandCodec()
        known = [i for i in codec.ids.values()]
        frames = [_random_frame(rng, known, codec) for _ in range(n)]
        sent = 0
        t0 = time.monotonic()
        while sent < len(frames) and time.monotonic() - t0 < duration - 2.0:
            due = min(len(frames), int((time.monotonic() - t0) * 8000) + 1)
            while sent < due:
                bus.send(frames[sent], timeout=0.5)  # delivered to both, or the test fails
                sent += 1
            time.sleep(0.002)
    finally:
        th.join(60)
        bus.shutdown()
    assert "error" not in result, result.get("error")
    assert sent == n, f"only {sent} of {n} frames sent in {duration - 2.0:g} s"
    run = result["run"]
    a, e = run["autopilot"], run["emulator"]
    assert int(e["can_rx_frames"]) >= n
    assert int(a["can_port_rx_frames"]) >= n
    assert int(a["can_unknown_ids"]) + int(a["can_rejected"]) > n // 10
    assert int(a["failsafe_events"]) == 0, run["stderr"]["autopilot"][-2000:]  # the state still comes over MAVLink: control goes on
    assert int(e["can_faults_suppressed"]) > 0  # the nodes did not babble back at the babbler
    codec = CommandCodec()
    cmds = [codec.decode(m.arbitration_id, m.data) for m in can.LogReader(str(tmp_path / "fuzz.asc"))
            if m.arbitration_id == 0x100 and not m.is_rx]
    assert len(cmds) > 100 and all(cmds)
    assert all(abs(c.rudder_rad) <= 0.611 and -1.5e5 <= c.thrust_N <= 3e5 for c in cmds)


# ------------------------------------------------------------------ bad input


def _wait_commanding(bus, timeout_s: float = 20.0) -> None:
    """Until the autopilot's commands (AP_COMMAND, 0x100) are on the bus: the run is going."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m = bus.recv(0.05)
        if m is not None and m.arbitration_id == 0x100:
            return
    raise AssertionError(f"no command on the bus within {timeout_s} s")


def test_autopilot_reports_node_faults_in_a_real_run(tmp_path):
    """A realtime bridge over CAN; a third node injects a NODE_FAULT, a bad
    feedback frame and unknown ids: the autopilot alarms, counts, records the
    alarm, and keeps control."""
    import threading

    from shiphil.inspect import load_series  # noqa: F401  (the recording must read back)

    d = 5.0  # the frames 1 s into the control, then 3 s or more of control to show it goes on
    s = load_scenario(CAN_LINE, duration_s=d)
    ch = _channel("ap")
    result = {}
    rrd = tmp_path / "ap.rrd"

    def bridge():
        try:
            result["run"] = run_bridge(CAN_LINE, s, "realtime", "nftsmc", duration_s=d, link="can",
                                       can_channel=ch, rrd=rrd)
        except Exception as exc:
            result["error"] = exc

    th = threading.Thread(target=bridge)
    th.start()
    bus = LocalCanBus(ch)
    codec = CommandCodec()
    try:
        end = time.monotonic() + 15
        while len(os.listdir(bus.directory)) < 3 and time.monotonic() < end:
            time.sleep(0.05)
        _wait_commanding(bus)
        time.sleep(1.0)
        bus.send(can.Message(arbitration_id=0x210, is_extended_id=False,
                             data=codec.encode_node_fault(3, FaultCode.WRONG_LENGTH, 0x100, 1)[1]))
        fid, data = codec.encode_rudder_status(0.1, 0, 1)
        bus.send(can.Message(arbitration_id=fid, data=data[:7] + bytes([data[7] ^ 0xFF]), is_extended_id=False))
        for _ in range(5):
            bus.send(can.Message(arbitration_id=0x7F0, data=bytes(8), is_extended_id=False))
    finally:
        th.join(60)
        bus.shutdown()
    assert "error" not in result, result.get("error")
    run = result["run"]
    a = run["autopilot"]
    assert int(a["can_node_fault_wrong_length"]) == 1
    assert int(a["can_reject_bad_checksum"]) == 1 and int(a["can_unknown_ids"]) >= 5
    assert "ALARM: CAN: propulsion node fault: wrong_length" in run["stderr"]["autopilot"]
    assert int(a["failsafe_events"]) == 0, run["stderr"]["autopilot"][-2000:]
    from shiphil.inspect import inspect_text

    assert "propulsion node fault: wrong_length" in inspect_text(rrd)
