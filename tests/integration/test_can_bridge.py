"""Commands over CAN between real processes (state still over MAVLink on
127.0.0.1). The CAN bus is shiphil's host-local one (drivers/can_local.py):
Unix datagram sockets, nothing on a network interface."""

from __future__ import annotations

import os
import random
import subprocess
import sys

import can
import numpy as np
import pytest

from drivers.can_codec import CommandCodec, FaultCode, Mode
from plant_emulator.can_nodes import FLAG_REJECTED
from shiphil.bridge import merged, run_bridge, summarise
from shipbase.config import load_scenario
from shiphil.offline import run_offline
from tests.conftest import ProjectMemory, fuzz_frames, scenario_path
from tests.integration.liveruns_b import main_in_process, one_line_exit_2, secoc_scenario

CAN_LINE = scenario_path("can_line")


def _channel(tag: str) -> str:
    return f"t-{tag}-{os.getpid()}-{random.randrange(1 << 30)}"


# the clean run: offline, the ship converges at 24.0 s (into the 1 m band), and the metrics
# compared (convergence time, the largest error after it) are the same over 40 s as over 60 s
CLEAN_S = 40.0
REPEAT_S = 4.0  # the repeat run: 200 steps, each a function of every step before it (see below)
IMPAIR_S = 10.0  # the impaired run: enough datagrams and frames lost to count the re-sends


@pytest.fixture(scope="module")
def equivalence_runs(tmp_path_factory):
    """can_line, CLEAN_S, noise off, lockstep, over CAN; again over CAN for the first
    REPEAT_S, recorded (the frame log and the recording are read by
    test_can_run_logs_every_frame_and_records_feedback, and the bits compared by
    test_lockstep_over_can_repeats_bit_for_bit); and the offline run. The commands over
    MAVLink are compared through the offline run
    (test_lockstep_over_mavlink_with_a_rudder_reproduces_offline, and test_bridge.py with
    ideal actuators), instead of a third long run. The first run is also the
    clean run the SecOC run and the impaired run are compared with: its first 10 s are a
    10 s run's, bit for bit (the repeat test shows it for its first REPEAT_S)."""
    s = load_scenario(CAN_LINE, duration_s=CLEAN_S)
    can1 = run_bridge(CAN_LINE, s, "lockstep", "nftsmc", sensors="none", duration_s=CLEAN_S, link="can")
    rrd = tmp_path_factory.mktemp("can_rec") / "can.rrd"
    s4 = load_scenario(CAN_LINE, duration_s=REPEAT_S)
    rec = run_bridge(CAN_LINE, s4, "lockstep", "nftsmc", sensors="none", duration_s=REPEAT_S, link="can", rrd=rrd)
    return s, can1, (s4, rec, rrd), run_offline(s, "nftsmc")


@pytest.mark.xdist_group("can_equivalence")
def test_lockstep_over_mavlink_with_a_rudder_reproduces_offline():
    """The same plant (propeller and rudder) with the commands over MAVLink, for
    10 s: the offline run step for step (test_bridge.py holds the ideal
    actuators to 1e-3 m over 60 s; here the bound of this file, 2e-2 m)."""
    d = 10.0
    s = load_scenario(CAN_LINE, duration_s=d)
    e = run_bridge(CAN_LINE, s, "lockstep", "nftsmc", sensors="none", duration_s=d, link="mavlink")["emulator"]
    off = run_offline(s, "nftsmc")
    assert len(e["stamp_us"]) == len(off["t"]) == round(d * 50)
    assert np.hypot(e["x"] - off["x"], e["y"] - off["y"]).max() < 2e-2
    np.testing.assert_allclose(e["psi"], off["psi"], atol=2e-3, rtol=0)


@pytest.mark.xdist_group("can_equivalence")
def test_lockstep_over_can_reproduces_offline(equivalence_runs):
    """Commands over CAN = the offline run (= commands over MAVLink), step for step.

    They differ only in the command's quantisation: AP_COMMAND carries thrust
    in 10 N and rudder in 1e-4 rad steps (HIL_ACTUATOR_CONTROLS: float32 of the
    normalised values, 1e-3 m from offline). Measured against MAVLink: 2.2e-3 m
    of position over 60 s. The bound, 2e-2 m, is ten times that and ten times
    below a one-step timing slip (measured offline on this scenario: 0.196 m
    with every command applied one step late); a sign, unit or frame mistake is
    metres.
    """
    s, can1, _, off = equivalence_runs
    a = can1["emulator"]
    assert len(a["stamp_us"]) == len(off["t"]) == round(CLEAN_S * 50)
    np.testing.assert_array_equal(a["stamp_us"], np.round(off["t"] * 1e6).astype(np.int64))
    d = np.hypot(a["x"] - off["x"], a["y"] - off["y"])
    assert d.max() < 2e-2
    np.testing.assert_allclose(a["psi"], off["psi"], atol=2e-3, rtol=0)
    sa, mo = summarise(can1, s, "nftsmc", "lockstep"), off.metrics(s.metrics.convergence_band_m)
    assert sa["command_link"] == "can"
    assert sa["metrics"]["convergence_time_s"] == pytest.approx(mo["convergence_time_s"], abs=0.05)
    assert sa["metrics"]["iae_m_s"] == pytest.approx(mo["iae_m_s"], rel=1e-3)


@pytest.mark.xdist_group("can_equivalence")
def test_dbc_profile_closes_the_loop(equivalence_runs):
    s, can1, _, _ = equivalence_runs
    summ = summarise(can1, s, "nftsmc", "lockstep")
    m, c = summ["metrics"], summ["can"]
    assert m["convergence_time_s"] is not None and m["convergence_time_s"] < 30.0
    assert m["max_error_after_convergence_m"] < 1.0
    n = int(CLEAN_S * s.control_rate_hz)
    # one command per step (and three neutral ones at the end), every one accepted by both nodes;
    # plus the answers sent again to states the vessel re-sent (an answer later than its
    # retransmit timeout on a loaded machine: README "Impairment")
    again = summ["link"]["lockstep_reanswers"]
    assert c["tx_commands"] == n + 3 + again and c["node_accepted"] >= n
    assert c["rejected"] == 0 and c["node_faults"] == 0 and c["unknown_ids"] == 0
    # two feedback frames per step (rudder and propulsion status), all decoded; the bus and the
    # MAVLink socket are two paths with no common order, so on a loaded machine the last few
    # steps' feedback can still be in flight when the autopilot stops
    assert 2 * (n - 5) <= c["rx_feedback"] <= 2 * n
    # the feedback is the vessel's actual actuators
    mm = merged(can1)
    # (the first status is read at the first step or, on a loaded machine, a step or two later)
    rud = mm["ap_fb_rudder"]
    first = int(np.flatnonzero(np.isfinite(rud))[0])
    assert first <= 5 and np.all(np.isfinite(rud[first:]))
    assert np.max(np.abs(rud[first:])) <= s.vessel.propeller_rudder.rudder_max_rad + 1e-4


@pytest.mark.xdist_group("can_equivalence")
def test_lockstep_over_can_repeats_bit_for_bit(equivalence_runs):
    """The second run (REPEAT_S long, and recorded) is the first one's first REPEAT_S,
    bit for bit. 200 steps show it: each step's state is a function of every command
    before it, and a difference in one (a lost or reordered frame, a timing-dependent
    value) changes every later bit of x, y, psi; the recording changes none."""
    _, can1, (_, rec, _), _ = equivalence_runs
    n = len(rec["emulator"]["stamp_us"])
    assert n == round(REPEAT_S * 50)
    for k in ("stamp_us", "x", "y", "psi", "u", "v", "r", "tau_u", "tau_r"):
        np.testing.assert_array_equal(can1["emulator"][k][:n], rec["emulator"][k])


@pytest.mark.xdist_group("can_equivalence")
def test_can_run_logs_every_frame_and_records_feedback(equivalence_runs):
    from shiphil.inspect import load_series

    _, _, (s, run, rrd), _ = equivalence_runs
    log = rrd.with_suffix(".asc")
    assert run["can_log"] == str(log) and log.exists()
    frames = list(can.LogReader(str(log)))
    tx = [m for m in frames if m.arbitration_id == 0x100]
    rx = [m for m in frames if m.arbitration_id in (0x200, 0x201)]
    n = int(REPEAT_S * s.control_rate_hz)
    again = summarise(run, s, "nftsmc", "lockstep")["link"]["lockstep_reanswers"]  # re-sent states answered again
    assert len(tx) == n + 3 + again and len(rx) >= 2 * (n - 1)
    codec = CommandCodec()
    cmds = [codec.decode(m.arbitration_id, m.data) for m in tx]
    assert all(c and c.mode in (Mode.ACTIVE, Mode.NEUTRAL) for c in cmds)
    stamps = [c.stamp_ms for c in cmds[:-3]]
    steps = [st for i, st in enumerate(stamps) if i == 0 or st != stamps[i - 1]]  # a re-answer repeats its step's
    assert steps == [20 * k for k in range(n)] and len(stamps) - len(steps) == again
    assert all(c.mode == Mode.NEUTRAL and c.thrust_N == 0.0 for c in cmds[-3:])  # the last words
    assert len({m.timestamp for m in tx}) == len(tx) and all(m.timestamp > 0 for m in tx)
    series = load_series(rrd)
    for ent in ("/can/feedback/rudder_angle", "/can/feedback/thrust", "/can/feedback/shaft_rpm",
                "/can/node/thrust_demand", "/can/node/rudder_demand"):
        assert ent in series, ent
        assert len(series[ent][1]) >= n - 2
    t, thrust = series["/can/feedback/thrust"]
    assert np.all(np.isfinite(thrust)) and thrust.max() > 1e4


@pytest.mark.xdist_group("can_equivalence")
def test_lockstep_with_secoc_is_the_plain_can_run(tmp_path, equivalence_runs):
    """SecOC adds a frame per command and changes no value: the trajectory is
    the plain CAN run's (bound: the CAN equivalence tolerance, 2e-2 m; measured:
    identical, so bit for bit), every command authenticated. The plain run is the
    clean run's first 10 s (moved here from test_can_secoc_live.py, which ran a plain
    10 s run of its own)."""
    path = secoc_scenario(tmp_path)
    d = 10.0
    s = load_scenario(path, duration_s=d)
    sec = run_bridge(path, s, "lockstep", "nftsmc", sensors="none", duration_s=d, link="can")
    _, plain, _, _ = equivalence_runs
    a, b = sec["emulator"], plain["emulator"]
    n = int(d * s.control_rate_hz)
    assert len(a["stamp_us"]) == n and len(b["stamp_us"]) > n
    d = np.hypot(a["x"] - b["x"][:n], a["y"] - b["y"][:n])
    assert d.max() < 2e-2
    np.testing.assert_allclose(a["psi"], b["psi"][:n], atol=2e-3, rtol=0)
    for k in ("stamp_us", "x", "y", "psi", "tau_u", "tau_r"):  # and in fact bit for bit: the same commands
        np.testing.assert_array_equal(a[k], b[k][:n])
    summ = summarise(sec, s, "nftsmc", "lockstep")
    c, again = summ["can"], summ["link"]["lockstep_reanswers"]  # re-sent states answered again (a loaded machine)
    assert c["tx_commands"] == n + 3 + again and c["node_accepted"] >= n
    assert c["node_rejected_mac"] == 0 and c["node_rejected_freshness"] == 0 and c["node_faults"] == 0
    assert c["port_tx_frames"] == 2 * (n + 3 + again)  # each command and its authenticator


@pytest.mark.xdist_group("can_equivalence")
def test_impaired_can_lockstep_is_the_clean_run_but_for_corruption(equivalence_runs):
    """The commands over CAN (the DBC's StampMs names the state), lost, duplicated or reordered by
    the autopilot's CAN stage and the state by the proxy: the same re-answers recover them, the
    vessel's history is the clean run's but for its nodes' frame count. (A corrupted CAN frame is
    another matter: the nodes' checksum check takes it as a fault and holds their safe state, as a
    real node does, so corruption changes the run.) The clean run is the long one's first
    IMPAIR_S (moved here from test_lockstep_impair.py, which ran a clean one of its own)."""
    from shipbase.rows import EMULATOR_ROW

    sc = load_scenario(CAN_LINE, duration_s=IMPAIR_S)
    imp = run_bridge(CAN_LINE, sc, "lockstep", "nftsmc", sensors="none", duration_s=IMPAIR_S,
                     impair="loss=5%,dup=2%,reorder=2%,seed=4")
    _, clean, _, _ = equivalence_runs
    n = int(round(IMPAIR_S * 50))
    ce, ie = clean["emulator"], imp["emulator"]
    assert len(ie["stamp_us"]) == n
    for col in EMULATOR_ROW.names:
        if col != "can_node_rx":  # more frames came (the re-answers)
            np.testing.assert_array_equal(ce[col][:n], ie[col], err_msg=f"emulator {col}")
    assert int(ie["lockstep_retransmits"]) > 10 and int(imp["autopilot"]["lockstep_reanswers"]) > 5
    assert int(imp["autopilot"]["can_impair_dropped"]) > 5  # the CAN commands were impaired


# ------------------------------------------------------------------ faults


def _random_frame(rng: random.Random, known: list[int], codec: CommandCodec) -> can.Message:
    r = rng.random()
    ext = rng.random() < 0.1
    fid = rng.choice(known) if r < 0.6 else (rng.randrange(0x2000_0000) if ext else rng.randrange(0x800))
    n = 8 if rng.random() < 0.6 else rng.randrange(0, 9)
    data = bytearray(rng.getrandbits(8) for _ in range(n))
    if n == 8 and rng.random() < 0.5:  # past the checksum, on to the range checks
        data[7] = ((sum(data[:7]) + (fid & 0xFF)) & 0xFF) ^ 0xFF
    return can.Message(arbitration_id=fid, data=bytes(data), is_extended_id=ext,
                       is_remote_frame=rng.random() < 0.01)


def test_fuzz_both_sides_in_process():
    """100,000 random frames into each side's receive path: nothing raises,
    nothing non-finite comes out, memory stays flat."""
    import math

    from autopilot.can_output import DbcCommandOutput
    from plant_emulator.can_nodes import DbcNodes

    s = load_scenario(CAN_LINE)
    codec = CommandCodec()
    known = list(codec.ids.values())
    nodes = DbcNodes(s.can, codec, s.vessel)

    class Port:  # the autopilot's port, fed by the test
        def __init__(self):
            self.q = []
            self.rx_frames = 0

        def receive(self, timeout_s=0.0, limit=1000):
            q, self.q = self.q, []
            self.rx_frames += len(q)
            return q

        def send(self, fid, data, timeout_s=0.0):
            return True

        def stats(self):
            return {}

    port = Port()
    out = DbcCommandOutput(s.can, port, codec, (-1.5e5, 3e5), (-0.61, 0.61))
    rng = random.Random(20261213)
    # the memory is compared between the half-way frame and the last; tracing (a few times
    # slower) starts at the half-way frame: the same growth measured, at half the cost
    mem = ProjectMemory()
    growth = None
    n = fuzz_frames(100_000)
    for k in range(n):
        t = k * 0.001
        msg = _random_frame(rng, known, codec)
        nodes.handle(msg, t)
        if k % 20 == 0:
            nodes.tick(t)
            nodes.status(rng.uniform(-4e5, 4e5), rng.uniform(-1.0, 1.0))  # clipped, never raises
        thrust, rudder = nodes.demands()
        assert math.isfinite(thrust) and math.isfinite(rudder)
        nodes.outbox.clear()
        nodes.events.clear()
        port.q.append(msg)
        if k % 10 == 0:
            out.poll(t)
            for v in (out.fb_rudder, out.fb_thrust, out.fb_rpm):
                assert math.isnan(v) or math.isfinite(v)
        if k == n // 2:
            mem.start()
        if k == n - 1:
            growth = mem.stop()
    assert growth is not None and growth < 200_000, growth  # flat: counters only
    c = nodes.counts()
    assert c["can_rx_frames"] == n
    assert c["can_unknown_ids"] > n // 10 and sum(v for k, v in c.items() if k.startswith("can_reject_")) > n // 10
    assert out.rx_feedback > 100 and out.unknown_ids > n // 10 and sum(out.rejects.values()) > n // 100


def _scenario_with(tmp_path, old: str, new: str) -> str:
    text = open(CAN_LINE).read()
    assert old in text
    text = text.replace(old, new).replace('vessel = "../vessels/', f'vessel = "{os.path.abspath("configs/vessels")}/')
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return str(p)


RUN_ARGS = ("--mode", "lockstep", "--duration", "1", "--no-record")


def _shiphil(*args) -> subprocess.CompletedProcess:
    """``shiphil run`` as a process (exit code, stderr, no traceback: the real thing)."""
    return subprocess.run([sys.executable, "-m", "shiphil.cli", "run", *args, *RUN_ARGS],
                          capture_output=True, text=True, timeout=60)


def _shiphil_in_process(*args) -> subprocess.CompletedProcess:
    """``shiphil run`` through the same main, in this process (liveruns_b.py: the process's
    own exit 2 and one line are test_unknown_interface_is_exit_2's)."""
    return main_in_process("shiphil.cli", ["run", *map(str, args), *RUN_ARGS])


_one_line_exit_2 = one_line_exit_2


def test_unknown_interface_is_exit_2(tmp_path):
    """As a process: exit 2, one line, no traceback (and the same in process)."""
    p = _scenario_with(tmp_path, 'interface = "local"', 'interface = "nosuchbus"')
    _one_line_exit_2(_shiphil(p), "bad.toml", "can.interface", "nosuchbus")
    _one_line_exit_2(_shiphil_in_process(p), "bad.toml", "can.interface", "nosuchbus")


def test_dbc_without_a_required_signal_is_exit_2(tmp_path):
    dbc = tmp_path / "vessel.dbc"
    text = CommandCodec().path.read_text()
    dbc.write_text("\n".join(ln for ln in text.splitlines() if "SG_ RudderDemand" not in ln) + "\n")
    p = _scenario_with(tmp_path, 'profile = "dbc"', f'profile = "dbc"\ndbc = "{dbc}"')
    _one_line_exit_2(_shiphil_in_process(p), "bad.toml", "vessel.dbc", "AP_COMMAND", "RudderDemand")


def test_mapping_to_a_missing_message_is_exit_2(tmp_path):
    p = _scenario_with(tmp_path, 'rudder_safe = "amidships"',
                       'rudder_safe = "amidships"\n\n[can.messages]\ncommand = "AUTOPILOT_CMD"')
    _one_line_exit_2(_shiphil_in_process(p), "bad.toml", "can.messages.command", "AUTOPILOT_CMD")


def test_mapping_to_a_missing_signal_is_exit_2(tmp_path):
    p = _scenario_with(tmp_path, 'rudder_safe = "amidships"',
                       'rudder_safe = "amidships"\n\n[can.signals]\nrudder_demand = "RudderCmd"')
    _one_line_exit_2(_shiphil_in_process(p), "bad.toml", "RudderCmd", "can.signals.rudder_demand")


def test_can_with_ideal_actuators_is_exit_2():
    _one_line_exit_2(_shiphil_in_process(scenario_path("paper_line"), "--link", "can"), "paper_line.toml", "actuators")


@pytest.mark.parametrize("prog", ["shiphil.autopilot_app", "shiphil.emulator_app"])
def test_each_process_refuses_an_unknown_interface(tmp_path, prog):
    url = "udpin:127.0.0.1:0" if prog == "shiphil.autopilot_app" else "udpout:127.0.0.1:9"
    r = subprocess.run([sys.executable, "-m", prog, "--config", CAN_LINE, "--connect", url, "--link", "can",
                        "--can-interface", "nosuchbus"], capture_output=True, text=True, timeout=60)
    _one_line_exit_2(r, "nosuchbus")


def test_a_vessels_own_dbc_with_a_mapping(tmp_path):
    """Another naming (a vessel's own DBC) works through [can.messages] and [can.signals]."""
    text = CommandCodec().path.read_text()
    for a, b in (("AP_COMMAND", "HELM_CMD"), ("ThrustDemand", "PropThrustReq"), ("RudderDemand", "RudderReq")):
        text = text.replace(a, b)
    dbc = tmp_path / "vessel.dbc"
    dbc.write_text(text)
    codec = CommandCodec(dbc, {"command": "HELM_CMD"}, {"thrust_demand": "PropThrustReq", "rudder_demand": "RudderReq"})
    fid, data = codec.encode_command(1.5e5, -0.25, Mode.ACTIVE, 1234, 9)
    c = codec.decode(fid, data)
    assert fid == 0x100 and c.thrust_N == pytest.approx(1.5e5, abs=5) and c.rudder_rad == pytest.approx(-0.25, abs=5e-5)
    assert c.stamp_ms == 1234 and c.counter == 9
    # and it is byte for byte shiphil.dbc's frame: only the names changed
    assert CommandCodec().encode_command(1.5e5, -0.25, Mode.ACTIVE, 1234, 9) == (fid, data)


# ------------------------------------------------------------------ autopilot side


class _FakePort:
    def __init__(self):
        self.q, self.sent, self.rx_frames = [], [], 0

    def receive(self, timeout_s=0.0, limit=1000):
        q, self.q = self.q[:limit], self.q[limit:]
        self.rx_frames += len(q)
        return q

    def send(self, fid, data, timeout_s=0.0):
        self.sent.append((fid, data))
        return True

    def stats(self):
        return {}


def _output():
    from autopilot.can_output import DbcCommandOutput

    s = load_scenario(CAN_LINE)
    port = _FakePort()
    return DbcCommandOutput(s.can, port, CommandCodec(), (-1.5e5, 3e5), (-0.61, 0.61)), port


def test_autopilot_commands_are_clipped_and_never_nan():
    out, port = _output()
    assert out.send(20_000, 9e9, -2.0) == (3e5, -0.61)
    with pytest.raises(ValueError):
        out.send(40_000, float("nan"), 0.0)
    assert len(port.sent) == 1  # the NaN command was never sent
    c = CommandCodec().decode(*port.sent[0])
    assert c.thrust_N == 3e5 and c.rudder_rad == pytest.approx(-0.61, abs=5e-5) and c.stamp_ms == 20
    out.send_neutral(60_000)
    n = CommandCodec().decode(*port.sent[-1])
    assert n.mode == Mode.NEUTRAL and n.thrust_N == 0.0 and n.counter == (c.counter + 1) % 16


def test_autopilot_watches_the_feedback():
    out, port = _output()
    codec = CommandCodec()

    def put(fid, data):
        port.q.append(can.Message(arbitration_id=fid, data=data, is_extended_id=False))

    for k in range(5):
        put(*codec.encode_rudder_status(0.1, 0, k))
        put(*codec.encode_propulsion_status(1e5, 1000.0, 0, k))
        assert out.poll(0.02 * k) == []
    assert out.fb_rudder == pytest.approx(0.1, abs=5e-5) and out.fb_rpm == pytest.approx(1000.0, abs=0.05)
    # a fault frame, a flagged status, a bad checksum and an unknown id
    put(*codec.encode_node_fault(2, FaultCode.CHECKSUM_BAD, 0x100, 1))
    put(*codec.encode_rudder_status(0.1, FLAG_REJECTED, 5))
    fid, data = codec.encode_propulsion_status(1e5, 1000.0, 0, 5)
    put(fid, data[:7] + bytes([data[7] ^ 1]))
    put(0x321, bytes(8))
    alarms = [text for _, text in out.poll(0.12)]
    assert any("rudder node fault: checksum_bad" in a for a in alarms)
    assert any("rudder node reports fault flags 0x08" in a for a in alarms)
    assert out.rejects["bad_checksum"] == 1 and out.unknown_ids == 1
    # the propulsion node's counter freezes; then it falls silent
    for _ in range(3):
        put(*codec.encode_propulsion_status(1e5, 1000.0, 0, 9))
    alarms = [text for _, text in out.poll(0.14)]
    assert any("propulsion node feedback alive counter frozen" in a for a in alarms)
    alarms = [text for _, text in out.poll(0.14 + 0.6)]
    assert any("propulsion node feedback silent" in a for a in alarms)
    assert any("rudder node feedback silent" in a for a in alarms)
    put(*codec.encode_rudder_status(0.0, 0, 6))
    assert any("rudder node feedback back" in a for _, a in out.poll(0.8))
    # a babbler's fault frames, each naming another frame: one kind of alarm
    for sid in range(50):
        put(*codec.encode_node_fault(2, FaultCode.CHECKSUM_BAD, sid, sid))
    kinds = {kind for kind, _ in out.poll(0.82)}
    assert kinds == {"fault rudder checksum_bad"}

