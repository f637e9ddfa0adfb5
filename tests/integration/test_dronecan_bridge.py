"""The DroneCAN command profile between real processes (state over MAVLink),
on shiphil's host-local CAN bus."""

from __future__ import annotations

import math
import random
import time

import can
import numpy as np
import pytest

from drivers import dronecan_codec as dc
from plant_emulator.can_nodes import DroneCanNodes
from shiphil.bridge import merged, run_bridge, summarise
from shiphil.offline import run_offline
from shipbase.config import load_scenario
from tests.conftest import ProjectMemory, fuzz_frames, scenario_path
from tests.integration.test_can_nodes_live import _Vessel

DC_LINE = scenario_path("can_line_dronecan")


@pytest.fixture(scope="module")
def runs():
    s = load_scenario(DC_LINE, duration_s=40.0)
    d = run_bridge(DC_LINE, s, "lockstep", "nftsmc", sensors="none", duration_s=40.0)
    # the commands over MAVLink through the offline run: lockstep over MAVLink is the
    # offline run to 1e-3 m (test_bridge.py; test_can_bridge.py with this plant)
    return s, d, run_offline(s, "nftsmc")


@pytest.mark.xdist_group("dronecan_runs")
def test_dronecan_closes_the_loop_and_matches_mavlink(runs):
    """DroneCAN quantises harder than the DBC: the rudder as float16 (2.4e-4
    rad steps below 1 rad), thrust in 1/8191 of the limit (37 N ahead).
    Measured against MAVLink: 3.7e-3 m of position over 40 s; compared here
    with the offline run, which MAVLink lockstep is to 1e-3 m. The bound,
    0.05 m, is four times below a one-step slip (0.196 m, see test_can_bridge)."""
    s, d, off = runs
    summ = summarise(d, s, "nftsmc", "lockstep")
    assert summ["command_link"] == "can"
    met = summ["metrics"]
    assert met["convergence_time_s"] is not None and met["convergence_time_s"] < 30.0
    assert met["max_error_after_convergence_m"] < 1.0
    a = d["emulator"]
    assert len(a["x"]) == len(off["x"]) == 2000
    assert np.hypot(a["x"] - off["x"], a["y"] - off["y"]).max() < 0.05
    c = summ["can"]
    n = 2000
    assert c["tx_commands"] == n + 3 and c["node_accepted"] >= n  # and three neutral pairs at the end
    assert c["rejected"] == 0 and c["node_faults"] == 0
    # actuator.Status and esc.Status every step from the two nodes
    # (the bus and the MAVLink socket have no common order: on a loaded machine the last
    # few steps' feedback can still be in flight when the autopilot stops)
    assert 2 * (n - 5) <= c["rx_feedback"] <= 2 * n
    mm = merged(d)
    first = int(np.flatnonzero(np.isfinite(mm["ap_fb_rudder"]) & np.isfinite(mm["ap_fb_rpm"]))[0])
    assert first <= 5 and np.all(np.isfinite(mm["ap_fb_rudder"][first:])) and np.all(np.isfinite(mm["ap_fb_rpm"][first:]))
    assert np.nanmax(mm["ap_fb_rpm"]) > 500  # the ESC's shaft speed under way


def _node_statuses(v, t0):
    return [(t, f) for t, f in v.frames if t >= t0 and isinstance(f, dc.NodeStatus)]


def _errors_after(v, t0, timeout_s=2.0, settle_s=0.1):
    """The ERROR NodeStatus frames since ``t0``, pumping until the first one is in (at most
    ``timeout_s``: a loaded host can hold either process up for a tick or five; a full
    suite once saw none within a fixed 0.1 s) and then ``settle_s`` more, so that a fault
    report from another node would be seen too."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        bad = [(t, f) for t, f in _node_statuses(v, t0) if f.health == dc.HEALTH_ERROR]
        if bad:
            v.pump(settle_s)
            break
        v.pump(0.01)
    return [(t, f) for t, f in _node_statuses(v, t0) if f.health == dc.HEALTH_ERROR]


class _DcVessel(_Vessel):
    """The emulator with DroneCAN nodes; the test is the autopilot node (id 10)."""

    def __init__(self, tmp_path, duration_s):
        super().__init__(tmp_path, duration_s, config=DC_LINE)
        self.dcc = dc.DroneCanCodec(10)
        self.sent_at: list[float] = []  # when each valid command pair went out (the nodes' sign of life)

    def pump(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            m = self.bus.recv(0.005)
            if m is not None:
                r = self.dcc.feed(m, time.monotonic())
                if r:
                    self.frames.append((time.monotonic(), r))
            try:
                while True:
                    self.sink.recv(4096)
            except BlockingIOError:
                pass

    def command(self, thrust=0.3, rudder=0.2, seconds=0.0):
        end = time.monotonic() + seconds
        while True:
            for msg in (*self.dcc.encode_raw_command(thrust), *self.dcc.encode_rudder_command(rudder)):
                self.bus.send(msg)
            self.sent_at.append(time.monotonic())
            self.pump(0.02)
            if time.monotonic() >= end:
                return


def _node_info(v, node_ids) -> dict[int, str]:
    """Ask each node for its GetNodeInfo (the test is node 10), one after the other as
    a client does; the names answered."""
    names: dict[int, str] = {}
    for nid in node_ids:
        names.update(_one_node_info(v, nid))
    return names


def _one_node_info(v, nid) -> dict[int, str]:
    """GetNodeInfo of node ``nid``, asked again (a new transfer id) after each second without
    a whole answer, as a DroneCAN client does on its service timeout: the host-local bus holds
    10 frames a receiver (net.unix.max_dgram_qlen) and the answer is 10, so a test process
    descheduled under load loses some, as a CAN controller with a full receive queue would
    (a CI run lost one; the transfer then never ended and the one request waited out 10 s)."""
    from dronecan import transport

    names: dict[int, str] = {}
    got: list = []
    tid, ask_at = nid & 31, 0.0
    end = time.monotonic() + 10.0  # at once on a quiet machine; a loaded one took over 3 s (CI)
    while nid not in names and time.monotonic() < end:
        if time.monotonic() >= ask_at:
            while v.bus.recv(0.0) is not None:  # what queued while the test was not reading goes first
                pass
            q = transport.Transfer(transfer_id=tid, source_node_id=10, dest_node_id=nid, transfer_priority=30,
                                   payload=dc.DT_GET_NODE_INFO.Request(), request_not_response=True,
                                   service_not_message=True)
            for f in q.to_frames():
                v.bus.send(can.Message(arbitration_id=f.message_id, data=bytes(f.bytes), is_extended_id=True))
            tid, ask_at, got = (tid + 1) & 31, time.monotonic() + 1.0, []
        m = v.bus.recv(0.01)
        arb = m.arbitration_id if m is not None else 0
        if (arb & 0x80 and not arb & 0x8000 and (arb >> 16) & 0xFF == dc.STID_GET_NODE_INFO
                and (arb >> 8) & 0x7F == 10 and arb & 0x7F == nid):
            tail = m.data[-1]
            if tail & 0x80:  # start of a transfer: an answer (again) from its first frame
                got = []
            got.append(transport.Frame(arb, bytes(m.data)))
            if tail & 0x40:  # end of transfer
                t = transport.Transfer()
                try:
                    t.from_frames(got)
                except transport.TransferError:
                    got = []  # a frame of it lost: the next answer
                    continue
                names[t.source_node_id] = t.payload.name.decode()
        try:
            while True:
                v.sink.recv(4096)
        except BlockingIOError:
            pass
    return names


def test_dronecan_nodes_safety_rules_with_a_real_emulator(tmp_path):
    """Range, a frozen transfer id, a malformed transfer and the timeout, each
    answered by the right node's NodeStatus (health ERROR, the fault code)."""
    v = _DcVessel(tmp_path, duration_s=60.0)  # stopped by close() when done (~5 s)
    try:
        v.wait_started()
        # both nodes of the running emulator answer GetNodeInfo
        assert _node_info(v, (20, 21)) == {20: "shiphil.emulator.rudder", 21: "shiphil.emulator.esc"}
        # commanded in range: their NodeStatus (1 Hz) says OK (over 1.2 s: a 0.6 s window fell
        # between two statuses every time, and checked nothing)
        t_ok = time.monotonic()
        v.command(seconds=1.2)
        ok = [f for _, f in _node_statuses(v, t_ok)]
        assert ok and all(f.health == dc.HEALTH_OK for f in ok), ok
        # a rudder angle beyond the gear (35 deg + 0.1 rad): the rudder node faults at once
        t0 = time.monotonic()
        for msg in (*v.dcc.encode_raw_command(0.3), *v.dcc.encode_rudder_command(1.2)):
            v.bus.send(msg)
        bad = _errors_after(v, t0)
        # (the rudder's fault report first; its 1 Hz status, still ERROR, may follow)
        assert {(f.source_node_id, f.vendor_specific_status_code) for _, f in bad} == {(20, 4)}, bad
        assert bad[0][0] - t0 < 0.1
        # a frozen sender: the same transfer (same transfer id) again and again
        v.command(seconds=0.5)
        t2 = time.monotonic()
        frame = v.dcc.encode_raw_command(0.3)[0]
        for _ in range(4):
            v.bus.send(frame)
            v.pump(0.02)
        fr = [f for _, f in _errors_after(v, t2)]
        assert [(f.source_node_id, f.vendor_specific_status_code) for f in fr][:1] == [(21, 1)], fr
        # a malformed transfer (toggle set on a single frame): wrong length / transfer error
        v.command(seconds=0.5)
        t3 = time.monotonic()
        m = v.dcc.encode_rudder_command(0.1)[0]
        v.bus.send(can.Message(arbitration_id=m.arbitration_id, data=m.data[:-1] + bytes([m.data[-1] ^ 0x20]),
                               is_extended_id=True))
        fr = [f for _, f in _errors_after(v, t3)]
        # the fault report, then (1 Hz) the node's ongoing status saying the same
        assert {(f.source_node_id, f.vendor_specific_status_code) for f in fr} == {(20, 3)}, fr
        # recovery, then silence: both nodes time out after 0.25 s
        v.command(seconds=0.5)
        t1 = time.monotonic()
        v.pump(0.6)
        to = [(t, f) for t, f in _node_statuses(v, t1) if f.health == dc.HEALTH_ERROR]
        first = {}
        for t, f in to:  # each node's fault report (later ones: its 1 Hz status, still ERROR)
            first.setdefault(f.source_node_id, (t, f))
        assert sorted(first) == [20, 21]
        assert all(f.vendor_specific_status_code == 5 for _, f in to)
        assert all(0.2 <= t - t1 <= 0.25 + 0.15 for t, _ in first.values()), [t - t1 for t, _ in first.values()]
        # the rudder goes amidships at the gear's rate (6 deg/s): actuator.Status shows it
        pos = [f.position_rad for t, f in v.frames if t > t1 + 0.3 and isinstance(f, dc.ActuatorStatus)]
        assert pos and pos[-1] < pos[0]
    finally:
        rc, err = v.close()
    assert rc == 0, err
    h = np.load(v.hist)
    safe = h["can_safe_rudder"] > 0.5
    assert safe.any() and np.all(h["can_rudder_demand"][safe] == 0.0)
    # each node timed out once in the silence asked for; and once more for each gap of ours over
    # its 0.25 s between valid commands (a loaded host held this test up once in CI: 4), counted
    # from our side within 0.05 s of the timeout either way
    gaps = np.diff(v.sent_at)
    n_sure, n_maybe = int(np.sum(gaps > 0.30)), int(np.sum(gaps > 0.20))
    assert 2 + 2 * n_sure <= int(h["can_fault_command_timeout"]) <= 2 + 2 * n_maybe, (
        int(h["can_fault_command_timeout"]), gaps[gaps > 0.2])
    assert int(h["can_fault_signal_out_of_range"]) == 1
    assert int(h["can_fault_alive_counter_frozen"]) == 1 and int(h["can_fault_wrong_length"]) == 1


def test_dronecan_fuzz_both_sides():
    """100,000 random and mutated 29-bit frames into the vessel's nodes and the
    autopilot's receive path: nothing raises, outputs stay finite, memory flat."""
    from autopilot.can_output import DroneCanCommandOutput

    s = load_scenario(DC_LINE)
    nodes = DroneCanNodes(s.can, s.vessel)

    class Port:
        def __init__(self):
            self.q = []

        def receive(self, timeout_s=0.0, limit=1000):
            q, self.q = self.q, []
            return q

        def send_message(self, m, timeout_s=0.0):
            return True

        def stats(self):
            return {}

    port = Port()
    out = DroneCanCommandOutput(s.can, port, (-1.5e5, 3e5), (-0.61, 0.61))
    rng = random.Random(99)
    src = dc.DroneCanCodec(10)
    valid = [*src.encode_raw_command(0.5), *src.encode_rudder_command(0.1),
             *dc.DroneCanCodec(20).encode_actuator_status(0, 0.1), *dc.DroneCanCodec(21).encode_esc_status(0, 900.0),
             *dc.DroneCanCodec(21).encode_node_status(3, dc.HEALTH_ERROR, dc.MODE_OPERATIONAL, 4)]
    frames = []
    n = fuzz_frames(100_000)
    for _ in range(n):
        if rng.random() < 0.5:
            m = rng.choice(valid)
            data = bytearray(m.data)
            if data and rng.random() < 0.7:
                data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
            fid = m.arbitration_id ^ (1 << rng.randrange(29) if rng.random() < 0.3 else 0)
        else:
            fid = rng.randrange(1 << 29)
            data = bytearray(rng.getrandbits(8) for _ in range(rng.randrange(0, 9)))
        frames.append(can.Message(arbitration_id=fid, data=bytes(data), is_extended_id=rng.random() < 0.95))
    # the memory is compared between the half-way frame and the last; tracing (a few times
    # slower) starts at the half-way frame: the same growth measured, at half the cost
    mem = ProjectMemory()
    growth = None
    for k, msg in enumerate(frames):
        t = k * 0.001
        nodes.handle(msg, t)
        if k % 20 == 0:
            nodes.tick(t)
        th, ru = nodes.demands()
        assert math.isfinite(th) and math.isfinite(ru)
        nodes.outbox.clear()
        nodes.events.clear()
        port.q.append(msg)
        if k % 10 == 0:
            out.poll(t)
            assert math.isnan(out.fb_rudder) or math.isfinite(out.fb_rudder)
        if k == n // 2:
            mem.start()
        if k == n - 1:
            growth = mem.stop()
    assert growth is not None and growth < 200_000, growth
    assert nodes.rx_frames == n and nodes.unknown_ids > n // 100
    assert out.unknown_ids + sum(out.rejects.values()) > n // 100
