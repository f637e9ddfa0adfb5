"""drivers/mavlink_link.py: while the source lock is bound and the bound
endpoint is live, datagrams from other endpoints are dropped before they are
parsed (counted in ``foreign_datagrams``, alarmed at most once a second with
the endpoints named), but for a small read budget (``foreign_read``); when the
bound endpoint goes silent, every endpoint is read again and a re-bind
happens by the existing rules. Real UDP sockets on 127.0.0.1, the lock's clock
simulated (``link._mono``) where time matters; each test well under a second."""

from __future__ import annotations

import socket
import threading
import time

import pytest

import drivers.mavlink_link as ml
from drivers.mav import mavlink2, new_mav, pack
from drivers.mavlink_codec import HilCommand, encode_heartbeat, encode_hil_actuator_controls
from drivers.mavlink_link import MavLink
from shiphil.bridge import free_udp_port

LOOP = "127.0.0.1"


class Clock:
    def __init__(self, t=1000.0):
        self.t = t

    def __call__(self):
        return self.t


def attitude(mav, roll=0.1):
    return bytes(pack(mav, mavlink2.MAVLink_attitude_message(1, roll, 0.2, 0.3, 0.0, 0.0, 0.0)))


def heartbeat(mav):
    return encode_heartbeat(mav, mavlink2.MAV_TYPE_SURFACE_BOAT, mavlink2.MAV_AUTOPILOT_GENERIC)


def _sock():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((LOOP, 0))
    return s


def _drain(link, t=0.05):
    out = []
    end = time.monotonic() + t
    while time.monotonic() < end:
        out += link.poll(0.02)
    return out


@pytest.fixture
def pair():
    """(port, autopilot link bound to the vessel, vessel link, simulated clock)."""
    port = free_udp_port()
    ap = MavLink.open(f"udpin:{LOOP}:{port}", 245, 191)
    vessel = MavLink.open(f"udpout:{LOOP}:{port}", 1, 1)
    clock = Clock()
    ap._mono = vessel._mono = clock
    yield port, ap, vessel, clock
    ap.close()
    vessel.close()


def _flood(sock, datas, addr, link) -> list:
    """Send these, 100 at a time with the link drained between (a socket's
    receive buffer holds about 250 small datagrams; past that the kernel drops)."""
    out = []
    for i in range(0, len(datas), 100):
        for d in datas[i:i + 100]:
            sock.sendto(d, addr)
        out += _drain(link, 0.02)
    return out


def _bind(ap, vessel):
    vessel.send(heartbeat(vessel.mav))
    assert [m.get_type() for m in _drain(ap)] == ["HEARTBEAT"]
    assert ap.bound == vessel._sock.getsockname()


def _counting(monkeypatch):
    """Count the link's calls into its decoders: a datagram dropped unread reaches none."""
    calls = {"n": 0}
    for name in ("decode_datagram", "parse_datagram"):
        real = getattr(ml, name)

        def wrapped(*a, _real=real, **k):
            calls["n"] += 1
            return _real(*a, **k)

        monkeypatch.setattr(ml, name, wrapped)
    return calls


def test_a_flood_from_another_endpoint_is_counted_and_never_parsed(pair, monkeypatch):
    port, ap, vessel, clock = pair
    ap.lock_source(1, heartbeat=True, peer="vessel", read_per_s=0.0)  # nothing read while the vessel is live
    _bind(ap, vessel)
    calls = _counting(monkeypatch)
    spoof = _sock()
    fake = new_mav(1, 1)
    try:
        # garbage, damaged frames, and good frames claiming the vessel's id
        datas = [(b"\x00junk" * (k % 7), attitude(fake, roll=9.0)[:-1] + b"\x00", heartbeat(fake) + attitude(fake, 9.0),
                  bytes(range(k % 200)))[k % 4] or b"x" for k in range(400)]  # fmt: skip
        msgs = _flood(spoof, datas, (LOOP, port), ap)
        vessel.send(attitude(vessel.mav, roll=0.5))
        msgs += _drain(ap)
        assert [(m.get_type(), round(m.roll, 3)) for m in msgs] == [("ATTITUDE", 0.5)]
        assert ap.foreign_datagrams == 400 and ap.foreign_read == 0
        assert calls["n"] == 1  # the vessel's datagram only
        assert ap.bad_frames == 0 and ap.rejected_source == 0 and ap.rx_frames == 2
        st = ap.stats()
        assert st["foreign_datagrams"] == 400 and st["foreign_read"] == 0
        (kind, text, alarm), = [e for e in ap.take_events() if e[0] == "foreign"]
        assert alarm and f"{LOOP}:{spoof.getsockname()[1]}" in text and "dropped unread" in text
        assert f"bound to the vessel at {LOOP}:{vessel._sock.getsockname()[1]}" in text
    finally:
        spoof.close()


def test_the_alarm_names_the_endpoints_at_most_once_a_second(pair):
    port, ap, vessel, clock = pair
    ap.lock_source(1, heartbeat=True, peer="vessel", read_per_s=0.0)
    _bind(ap, vessel)
    socks = [_sock() for _ in range(5)]
    try:
        for k, s in enumerate(socks):
            for _ in range(k + 1):
                s.sendto(b"\x00", (LOOP, port))
        _drain(ap, 0.1)
        ev = [t for k, t, a in ap.take_events() if k == "foreign"]
        assert len(ev) == 1 and ev[0].startswith("1 datagram from")  # the first one, said at once
        for _ in range(3):  # more within the same second: counted, not said
            clock.t += 0.3
            vessel.send(attitude(vessel.mav))
            for s in socks:
                s.sendto(b"\x00", (LOOP, port))
            _drain(ap, 0.1)
        assert [k for k, _, _ in ap.take_events()] == []
        clock.t += 0.2  # a second after the first alarm: the next one tells the window's count
        vessel.send(attitude(vessel.mav))
        socks[4].sendto(b"\x00", (LOOP, port))
        _drain(ap, 0.1)
        (text,) = [t for k, t, a in ap.take_events() if k == "foreign"]
        # 14 more from the first drain + 15 + 1: the three busiest named, the other two summed
        assert text.startswith(f"30 datagrams from {LOOP}:{socks[4].getsockname()[1]} (9)"), text
        assert "and 2 more endpoints dropped unread in the last 1.1 s (31 so far)" in text
        assert ap.foreign_datagrams == 31
    finally:
        for s in socks:
            s.close()


def test_a_few_a_second_are_read_all_the_same(pair):
    """The read budget: a spoofer's frames are still told apart (here claimed ids)
    at 50 a second, bursts of 100; the rest is dropped unread."""
    port, ap, vessel, clock = pair
    ap.lock_source(1, heartbeat=True, peer="vessel")  # the defaults: 50 a second, bursts of 100
    _bind(ap, vessel)
    spoof = _sock()
    fake = new_mav(1, 1)
    try:
        msgs = _flood(spoof, [attitude(fake, roll=9.0)] * 300, (LOOP, port), ap)
        assert msgs == [] and (ap.foreign_read, ap.foreign_datagrams, ap.rejected_source) == (100, 200, 100)
        clock.t += 0.5  # 25 tokens back
        vessel.send(attitude(vessel.mav, roll=0.5))
        msgs = _flood(spoof, [attitude(fake, roll=9.0)] * 300, (LOOP, port), ap)
        assert [round(m.roll, 3) for m in msgs] == [0.5]
        assert (ap.foreign_read, ap.foreign_datagrams, ap.rejected_source) == (125, 475, 125)
    finally:
        spoof.close()


def test_a_silent_bound_endpoint_lets_everyone_be_read_and_a_rebind_happen(pair):
    """Nothing read from elsewhere while the vessel is live (read budget 0); 1 s
    after its last datagram every endpoint is read again: the moved vessel's
    heartbeats start a candidate stream, which re-binds after rebind_s of it
    while the old endpoint is silent (the existing rule)."""
    port, ap, vessel, clock = pair
    ap.lock_source(1, heartbeat=True, peer="vessel", read_per_s=0.0)
    _bind(ap, vessel)
    old = ap.bound
    moved = _sock()
    nm = new_mav(1, 1)
    try:
        def beat(dt, from_old=False):
            clock.t += dt
            if from_old:
                vessel.send(heartbeat(vessel.mav))
                time.sleep(0.002)  # the old endpoint's datagram first, as it was sent first
            moved.sendto(heartbeat(nm), (LOOP, port))
            return _drain(ap, 0.04)

        for _ in range(4):  # the old endpoint still talks: the new one is dropped unread
            assert [m.get_type() for m in beat(1.0, from_old=True)] == ["HEARTBEAT"]
        assert ap.foreign_datagrams == 4 and ap.rejected_source == 0 and ap.bound == old
        assert beat(0.5) == [] and ap.foreign_datagrams == 5  # 0.5 s of silence: still live
        assert beat(0.5) == [] and ap.foreign_datagrams == 5 and ap.rejected_source == 1  # 1 s: read again
        assert ap.bound == old and ap._lock.candidate == moved.getsockname()
        for _ in range(2):  # 3 s of silence, 2 s of the candidate's stream: not yet
            assert beat(1.0) == []
        assert ap.bound == old
        beat(1.0)  # 3 s of its stream, 4 s of silence: re-bound
        assert ap.bound == moved.getsockname()
        assert any(k == "rebind" for k, _, _ in ap.take_events())
        assert [m.get_type() for m in beat(0.5)] == ["HEARTBEAT"]
        # and now the old endpoint is the foreign one
        vessel.send(attitude(vessel.mav))
        assert _drain(ap) == [] and ap.foreign_datagrams == 6
    finally:
        moved.close()


def test_a_poll_waits_on_through_foreign_datagrams(pair):
    """A poll woken only by datagrams dropped unread keeps waiting for the
    vessel's within its timeout (the loop sees no early empty return)."""
    port, ap, vessel, clock = pair
    ap.lock_source(1, heartbeat=True, peer="vessel", read_per_s=0.0)
    _bind(ap, vessel)
    spoof = _sock()
    stop = threading.Event()

    def flood():
        while not stop.is_set():
            spoof.sendto(b"\x00" * 40, (LOOP, port))
            time.sleep(0.0005)

    th = threading.Thread(target=flood, daemon=True)
    th.start()
    timer = threading.Timer(0.08, lambda: vessel.send(attitude(vessel.mav, roll=0.5)))
    try:
        time.sleep(0.01)
        t0 = time.monotonic()
        timer.start()
        msgs = ap.poll(1.0)
        waited = time.monotonic() - t0
        assert [round(m.roll, 3) for m in msgs] == [0.5]
        assert 0.07 <= waited < 0.9 and ap.foreign_datagrams > 10
        # no vessel datagram: the poll returns empty at its timeout, not at the first foreign one
        t0 = time.monotonic()
        assert ap.poll(0.1) == [] and time.monotonic() - t0 >= 0.095
    finally:
        stop.set()
        timer.cancel()
        th.join(1)
        spoof.close()


def test_the_emulators_command_side_drops_them_too(pair, monkeypatch):
    port, ap, vessel, clock = pair
    ap.lock_source(1, heartbeat=True, peer="vessel")
    vessel.lock_source(245, heartbeat=False, peer="autopilot", read_per_s=0.0)
    _bind(ap, vessel)
    ap.send(encode_hil_actuator_controls(ap.mav, HilCommand(1000, 0.5, -0.25)))
    assert [m.get_type() for m in _drain(vessel)] == ["HIL_ACTUATOR_CONTROLS"]
    assert vessel.bound == (LOOP, port)
    calls = _counting(monkeypatch)
    spoof = _sock()
    gcs = new_mav(245, 191)
    try:
        # the autopilot's id, full commands, from another port
        msgs = _flood(spoof, [encode_hil_actuator_controls(gcs, HilCommand(1000, 1.0, 1.0))] * 200,
                      (LOOP, vessel._sock.getsockname()[1]), vessel)
        ap.send(encode_hil_actuator_controls(ap.mav, HilCommand(2000, 0.25, 0.0)))
        msgs += _drain(vessel)
        assert [tuple(round(c, 3) for c in m.controls[:2]) for m in msgs] == [(0.25, 0.0)]
        assert vessel.foreign_datagrams == 200 and vessel.rejected_source == 0 and calls["n"] == 1
        assert any(k == "foreign" and "bound to the autopilot" in t for k, t, _ in vessel.take_events())
    finally:
        spoof.close()


def test_live_s_zero_reads_everything_as_before(pair):
    port, ap, vessel, clock = pair
    ap.lock_source(1, heartbeat=True, peer="vessel", live_s=0.0)
    _bind(ap, vessel)
    spoof = _sock()
    try:
        assert _flood(spoof, [attitude(new_mav(1, 1), roll=9.0)] * 150, (LOOP, port), ap) == []
        assert ap.rejected_source == 150 and ap.foreign_datagrams == 0
    finally:
        spoof.close()


def test_a_flood_wakes_the_poll_at_most_once_a_millisecond(pair, monkeypatch):
    """Woken by foreign datagrams only, the poll naps 1 ms before it looks again:
    a flood of 8 a millisecond costs at most a wake-up a millisecond, not one a datagram."""
    port, ap, vessel, clock = pair
    ap.lock_source(1, heartbeat=True, peer="vessel", read_per_s=0.0)
    _bind(ap, vessel)
    spoof = _sock()
    stop = threading.Event()

    def flood():
        while not stop.is_set():
            for _ in range(4):
                spoof.sendto(b"\x00" * 40, (LOOP, port))
            time.sleep(0.0005)

    calls = {"n": 0}
    real = ml.select.select

    def counting(*a):
        calls["n"] += 1
        return real(*a)

    th = threading.Thread(target=flood, daemon=True)
    th.start()
    try:
        time.sleep(0.01)
        monkeypatch.setattr(ml.select, "select", counting)
        t0 = time.monotonic()
        assert ap.poll(0.2) == []
        waited = time.monotonic() - t0
        monkeypatch.setattr(ml.select, "select", real)
        assert 0.195 <= waited < 0.5
        assert ap.foreign_datagrams >= 400  # the flood was on: more datagrams than wake-ups allowed
        assert calls["n"] <= waited / 0.001 + 5, calls
    finally:
        stop.set()
        th.join(1)
        spoof.close()
