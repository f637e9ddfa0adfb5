"""drivers.can_local: a python-can bus over Unix datagram sockets, host-local only."""

import shutil
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import can
import pytest

from drivers.can_local import FRAME_SIZE, LocalCanBus, open_bus

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def sock_dir():
    # Short path on purpose: sun_path holds at most 107 bytes, pytest's tmp_path can be long.
    d = tempfile.mkdtemp(prefix="lcan-")
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def buses(sock_dir):
    opened = []

    def make(channel="ch0", **options):
        bus = open_bus("local", channel, socket_dir=sock_dir, **options)
        opened.append(bus)
        return bus

    yield make
    for bus in opened:
        bus.shutdown()


def _same(a: can.Message, b: can.Message) -> None:
    assert (b.arbitration_id, b.is_extended_id, b.dlc, bytes(b.data)) == (
        a.arbitration_id,
        a.is_extended_id,
        a.dlc,
        bytes(a.data),
    )


def test_two_buses_exchange_frames_both_ways(buses):
    a, b = buses(), buses()
    assert isinstance(a, LocalCanBus)
    m1 = can.Message(arbitration_id=0x100, data=bytes(range(8)), is_extended_id=False)
    m2 = can.Message(arbitration_id=0x1ABCDE0F, data=b"\x01\x02\x03", is_extended_id=True)
    a.send(m1)
    b.send(m2)
    r1, r2 = b.recv(1.0), a.recv(1.0)
    _same(m1, r1)
    _same(m2, r2)
    assert r1.is_rx and r1.channel == "ch0" and abs(r1.timestamp - time.time()) < 5
    assert a.recv(0.05) is None and b.recv(0.05) is None  # no echo to the sender


def test_flags_and_fd_and_malformed_dlc_are_carried_as_sent(buses):
    a, b = buses(), buses()
    fd = can.Message(arbitration_id=0x7FF, data=bytes(64), is_fd=True, bitrate_switch=True,
                     error_state_indicator=True)
    rtr = can.Message(arbitration_id=0x12, is_remote_frame=True, dlc=4)
    bad = can.Message(arbitration_id=0x200, data=bytes(8), check=False)
    bad.dlc = 3  # inconsistent with the data: delivered as is, the receiver validates
    for m in (fd, rtr, bad):
        a.send(m)
    got = [b.recv(1.0) for _ in range(3)]
    assert got[0].is_fd and got[0].bitrate_switch and got[0].error_state_indicator and len(got[0].data) == 64
    assert got[1].is_remote_frame and got[1].dlc == 4 and len(got[1].data) == 0
    assert got[2].dlc == 3 and len(got[2].data) == 8
    with pytest.raises(ValueError):
        a.send(can.Message(arbitration_id=1, data=bytes(65), check=False))


def test_three_buses_broadcast_to_others_not_self(buses):
    a, b, c = buses(), buses(), buses()
    other = buses("other-channel")
    a.send(can.Message(arbitration_id=0x321, data=b"hi"))
    for node in (b, c):
        _same(can.Message(arbitration_id=0x321, data=b"hi"), node.recv(1.0))
    assert a.recv(0.05) is None
    assert other.recv(0.05) is None  # other channel: separate bus


def test_receive_own_messages_and_filters(buses):
    a, b = buses(receive_own_messages=True), buses(can_filters=[{"can_id": 0x10, "can_mask": 0x7FF}])
    a.send(can.Message(arbitration_id=0x11, data=b"x"))
    a.send(can.Message(arbitration_id=0x10, data=b"y"))
    own = [a.recv(1.0), a.recv(1.0)]
    assert [m.arbitration_id for m in own] == [0x11, 0x10] and not own[0].is_rx
    assert b.recv(1.0).arbitration_id == 0x10
    assert b.recv(0.05) is None


def test_second_process_receives_1000_frames_in_order(sock_dir):
    # Bound: Linux never silently drops a Unix datagram; a full receive queue
    # (net.unix.max_dgram_qlen) back-pressures the sender, so send(timeout=None)
    # blocks instead of losing frames and the sender needs no pacing.
    n = 1000
    child = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(ROOT)!r})
        from drivers.can_local import open_bus
        bus = open_bus("local", "proc", socket_dir={sock_dir!r})
        print("ready", flush=True)
        got = []
        while len(got) < {n}:
            m = bus.recv(5.0)
            if m is None:
                break
            got.append((m.arbitration_id, bytes(m.data)))
        ok = got == [(i % 0x800, i.to_bytes(4, "little")) for i in range({n})]
        print(len(got), "ordered" if ok else "WRONG", flush=True)
        bus.shutdown()
    """)
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert proc.stdout.readline().strip() == "ready"
        tx = open_bus("local", "proc", socket_dir=sock_dir)
        try:
            for i in range(n):
                tx.send(can.Message(arbitration_id=i % 0x800, data=i.to_bytes(4, "little")))
        finally:
            tx.shutdown()
        out, _ = proc.communicate(timeout=15)
    finally:
        proc.kill()
    assert out.split() == [str(n), "ordered"]


def test_full_peer_loses_frames_alone_and_the_sender_succeeds(buses):
    """As on a CAN bus: a node that does not read overflows its own queue
    (counted for it); the sender and the other nodes never notice."""
    a, stalled, live = buses(), buses(), buses()
    n = 200
    for i in range(n):  # stalled never reads: its queue fills up; no send raises
        a.send(can.Message(arbitration_id=1, data=i.to_bytes(2, "little")), timeout=0.01)
        assert live.recv(1.0) is not None  # the live node keeps getting every frame
    got = 0
    while stalled.recv(0.0) is not None:
        got += 1
    assert 0 < got < n and a.peer_drops == n - got
    a.send(can.Message(arbitration_id=1, data=b"\xff\xff"))  # the first frame that reaches it again
    assert stalled.recv(1.0) is not None and stalled.overflow_count == n - got and live.overflow_count == 0


def test_a_full_peer_that_shuts_down_while_waited_for_is_forgotten(buses):
    """A sender waiting on a back-pressured peer that then shuts down (the end of a
    run): the send succeeds and the peer is forgotten. The wait's socket was closed
    under it, and resetting its timeout raised EBADF out of send (a live fuzz test's
    end, on a loaded machine)."""
    import threading

    a, stalled = buses(), buses()
    for i in range(200):  # fill the stalled node's queue
        a.send(can.Message(arbitration_id=1, data=i.to_bytes(2, "little")), timeout=0.001)
    assert a.peer_drops > 0
    a._stalled.clear()  # waited for again, as after it read once
    threading.Timer(0.1, stalled.shutdown).start()
    t0 = time.monotonic()
    a.send(can.Message(arbitration_id=1, data=b"\x01"), timeout=2.0)  # no exception
    assert time.monotonic() - t0 < 1.5  # the wait ended when the peer went, not at its timeout
    assert a._peers() == [] and a._txs == {}
    a.send(can.Message(arbitration_id=1, data=b"\x02"))  # nobody left: still fine


def test_malformed_datagram_is_dropped_and_counted(buses):
    b = buses()
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        for junk in (b"garbage", bytes(FRAME_SIZE), b"\xff" * (FRAME_SIZE + 50)):
            raw.sendto(junk, b.path)
    finally:
        raw.close()
    a = buses()
    a.send(can.Message(arbitration_id=0x42, data=b"ok"))
    m = b.recv(1.0)
    assert m.arbitration_id == 0x42 and b.malformed_count == 3
    assert b.recv(0.05) is None


def test_stale_socket_file_is_removed(buses, sock_dir):
    a = buses()
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = str(Path(sock_dir) / "ch0" / "dead.sock")
    stale.bind(path)
    stale.close()  # file stays, nobody behind it: ECONNREFUSED
    a.send(can.Message(arbitration_id=1))
    assert not Path(path).exists()


def test_shutdown_twice_and_use_after_shutdown(buses):
    a = buses()
    path = Path(a.path)
    assert path.exists() and a.fileno() >= 0
    a.shutdown()
    a.shutdown()
    assert not path.exists()
    with pytest.raises(can.CanOperationError):
        a.send(can.Message(arbitration_id=1))
    with pytest.raises(can.CanOperationError):
        a.recv(0.01)


def test_notifier_and_asc_logger(buses, tmp_path):
    a, b = buses(), buses()
    asc = tmp_path / "x.asc"
    logger = can.Logger(str(asc))
    notifier = can.Notifier(b, [logger], timeout=0.05)
    sent = [can.Message(arbitration_id=0x100 + i, data=bytes([i] * (i % 9)), is_extended_id=bool(i % 2))
            for i in range(20)]
    try:
        for m in sent:
            a.send(m)
        time.sleep(0.3)
    finally:
        notifier.stop()
        logger.stop()
    got = list(can.LogReader(str(asc)))
    assert len(got) == len(sent)
    for m, r in zip(sent, got):
        _same(m, r)


def test_open_bus_ignores_python_can_config(monkeypatch, sock_dir, tmp_path):
    (tmp_path / ".canrc").write_text("[default]\ninterface = socketcan\nchannel = vcan0\n")
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("CAN_INTERFACE", "socketcan")
    monkeypatch.setenv("CAN_CHANNEL", "vcan0")
    monkeypatch.setenv("CAN_CONFIG", '{"interface": "socketcan", "receive_own_messages": true}')
    assert can.util.load_config()["interface"] == "socketcan"  # the config is really there
    local = open_bus("local", "envtest", socket_dir=sock_dir)
    v1 = open_bus("virtual", "vchan")
    v2 = open_bus("virtual", "vchan")
    try:
        assert type(local) is LocalCanBus and local.channel == "envtest" and not local.receive_own_messages
        assert isinstance(v1, can.interfaces.virtual.VirtualBus) and v1.channel_id == "vchan"
        v1.send(can.Message(arbitration_id=5))
        assert v2.recv(1.0).arbitration_id == 5
        assert v1.recv(0.05) is None  # CAN_CONFIG's receive_own_messages did not leak in
    finally:
        for bus in (local, v1, v2):
            bus.shutdown()


def test_open_bus_unknown_interface():
    with pytest.raises(ValueError, match=r"can.interface: 'xyz' is not a python-can interface \(one of .*local.*\)"):
        open_bus("xyz", "ch")


def test_udp_multicast_is_refused():
    """python-can's udp_multicast puts frames on the network: never here."""
    with pytest.raises(ValueError, match="multicast group on the network"):
        open_bus("udp_multicast", "239.74.163.2")
