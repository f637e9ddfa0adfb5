"""SecOC and the local bus's edges on real sockets (drivers/can_local.py,
in one process, driven step by step): a forger that follows the alive counter
and the checksum against the nodes with and without SecOC, and a node that
never reads."""

from __future__ import annotations

import os
import shutil
import tempfile

import can
import pytest

from autopilot.can_output import DbcCommandOutput
from drivers.can_codec import Command, CommandCodec, Mode
from drivers.can_link import CanPort
from drivers.can_local import LocalCanBus, open_bus
from drivers.can_secoc import AuthCodec, Secoc
from plant_emulator.can_nodes import DbcNodes
from shipbase.config import SecocConfig, command_limits, load_scenario
from tests.integration.test_can_bridge import CAN_LINE

KEY = os.urandom(32)
FORGED = (3e5, 0.6)  # full thrust ahead, 0.6 rad of rudder


@pytest.fixture
def sock_dir():
    d = tempfile.mkdtemp(prefix="lcs-")  # short: sun_path holds 107 bytes
    yield d
    shutil.rmtree(d, ignore_errors=True)


def _setup(sock_dir, secoc: bool):
    s = load_scenario(CAN_LINE)
    cfg = s.can.model_copy(update={"secoc": SecocConfig(key_file="k") if secoc else SecocConfig()})
    ap_codec, node_codec = CommandCodec(), CommandCodec()
    if secoc:
        ap_codec.auth, node_codec.auth = AuthCodec(Secoc(KEY)), AuthCodec(Secoc(KEY))
    ap = CanPort(open_bus("local", "ch", socket_dir=sock_dir), "can local:ch")
    node = CanPort(open_bus("local", "ch", socket_dir=sock_dir), "can local:ch")
    thrust_lim, rudder_lim = command_limits(s)
    return s, DbcCommandOutput(cfg, ap, ap_codec, thrust_lim, rudder_lim), DbcNodes(cfg, node_codec, s.vessel), ap, node


def _take(port: CanPort, n: int) -> list:
    got = []
    while len(got) < n:
        more = port.receive(1.0)
        assert more, f"{len(got)} of {n} frames"
        got += more
    return got


@pytest.mark.parametrize("secoc", [False, True], ids=["plain", "secoc"])
def test_a_forger_following_counter_and_checksum(sock_dir, secoc):
    """Without SecOC the forger's commands are obeyed nearly every step (why
    SecOC exists); with it, never, and ours every step."""
    s, out, nodes, ap, node = _setup(sock_dir, secoc)
    forger = open_bus("local", "ch", socket_dir=sock_dir)
    fcodec = CommandCodec()
    try:
        n, forged = 100, 0
        per = 2 if secoc else 1  # frames a command takes
        for k in range(1, n + 1):
            t = 0.02 * k
            out.send(20_000 * k, 1e5, 0.05)
            sent = 0
            for _ in range(per):  # the forger hears our command and answers at once, one counter ahead
                m = forger.recv(1.0)
                c = fcodec.decode_message(m)
                if isinstance(c, Command):
                    data = fcodec.encode_command(*FORGED, Mode.ACTIVE, c.stamp_ms, (c.counter + 1) % 16)[1]
                    forger.send(can.Message(arbitration_id=m.arbitration_id, is_extended_id=False, data=data))
                else:  # our authenticator: the forger sends one too, its MAC a guess
                    forger.send(can.Message(arbitration_id=m.arbitration_id, is_extended_id=False,
                                            data=bytes(m.data[:2]) + os.urandom(6)))
                sent += 1
            for m in _take(node, per + sent):
                nodes.handle(m, t)
            nodes.tick(t)
            forged += nodes.demands() == pytest.approx(FORGED, abs=1e-3)
        c = nodes.counts()
        if secoc:
            assert forged == 0 and nodes.accepted == n and not any(nodes.safe())
            # every forged authenticator, and every forged command but the last (it still waits)
            assert c["can_rejected_mac"] == 2 * n - 1 and c["can_rejected_freshness"] == 0
            assert nodes.demands() == pytest.approx((1e5, 0.05), abs=1e-3)
        else:
            assert forged >= 0.95 * n, forged  # the measurement: 95% of steps
    finally:
        for b in (ap, node):
            b.close()
        forger.shutdown()


@pytest.mark.parametrize("secoc", [False, True], ids=["plain", "secoc"])
def test_a_node_that_never_reads_costs_only_itself(sock_dir, secoc):
    """Our commands all delivered, no bus-off alarm; the slow node's own
    drop counter rises by exactly what it lost."""
    s, out, nodes, ap, node = _setup(sock_dir, secoc)
    slow = LocalCanBus("ch", socket_dir=sock_dir)  # on the bus, never reads
    try:
        n, per = 100, 2 if secoc else 1
        alarms = []
        for k in range(1, n + 1):
            t = 0.02 * k
            out.send(20_000 * k, 1e5, 0.05)
            for m in _take(node, per):
                nodes.handle(m, t)
            alarms += out.poll(t)
        assert nodes.accepted == n and out.tx_commands == n
        assert not [a for a in alarms if a[0] == "tx"], alarms
        st = ap.stats()
        assert st["tx_dropped"] == 0 and st["tx_frames"] == per * n
        got = 0
        while slow.recv(0.0) is not None:
            got += 1
        assert 0 < got < per * n and st["peer_drops"] == per * n - got
        out.send_neutral(20_000 * (n + 1))  # the first frame that reaches it again tells it what it lost
        assert slow.recv(1.0) is not None and slow.overflow_count == per * n - got
        assert node.stats()["rx_overflow"] == 0
    finally:
        for b in (ap, node):
            b.close()
        slow.shutdown()
