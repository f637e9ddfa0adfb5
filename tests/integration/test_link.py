"""Connection strings: what MAVLink users type is accepted, the rest is a one-line error."""

import pytest

from drivers.link import Connection, LinkError, parse_connection


@pytest.mark.parametrize(
    "spec,expected",
    [
        ("udpin:0.0.0.0:14550", Connection("udpin", "0.0.0.0", 14550)),
        ("udp:127.0.0.1:14550", Connection("udpin", "127.0.0.1", 14550)),
        ("udpout:127.0.0.1:14551", Connection("udpout", "127.0.0.1", 14551)),
        ("tcp:127.0.0.1:5760", Connection("tcp", "127.0.0.1", 5760)),
        ("tcpin:localhost:5760", Connection("tcpin", "localhost", 5760)),
        ("/dev/ttyUSB0", Connection("serial", device="/dev/ttyUSB0", baud=57600)),
        ("/dev/ttyACM0,115200", Connection("serial", device="/dev/ttyACM0", baud=115200)),
        ("serial:/dev/ttyS1:921600", Connection("serial", device="/dev/ttyS1", baud=921600)),
    ],
)
def test_accepted(spec, expected):
    c = parse_connection(spec)
    assert c == expected
    if c.kind != "serial":
        assert parse_connection(c.url()) == c


@pytest.mark.parametrize(
    "spec,word",
    [
        ("", "empty"),
        ("udpin:", "HOST:PORT"),
        ("udpin:0.0.0.0", "HOST:PORT"),
        ("udpin:0.0.0.0:0", "port"),
        ("udpin:0.0.0.0:70000", "port"),
        ("udpin:0.0.0.0:14a", "port"),
        ("tcp:boat.example:5760", "not an IP"),
        ("ftp:127.0.0.1:21", "unknown scheme"),
        ("14550", "no scheme"),
        ("/dev/ttyUSB0,1234", "baud"),
        (" udpin:0.0.0.0:14550", "padded"),
    ],
)
def test_rejected_one_line(spec, word):
    with pytest.raises(LinkError) as ei:
        parse_connection(spec)
    msg = str(ei.value)
    assert "\n" not in msg and word in msg and repr(spec) in msg


def test_loopback():
    assert parse_connection("udpout:127.0.0.1:14550").is_loopback
    assert not parse_connection("udpin:0.0.0.0:14550").is_loopback


def test_split_v2_keeps_wanted_frames_and_refuses_bad_framing():
    from drivers.mav import mavlink2, new_mav, pack
    from drivers.mavlink_codec import parse_stream
    from drivers.mavlink_link import split_v2

    tx = new_mav(1, 1)
    hb = pack(tx, mavlink2.MAVLink_heartbeat_message(11, 0, 0, 0, 4, 3))
    att = pack(tx, mavlink2.MAVLink_attitude_message(5, 0.0, 0.0, 0.5, 0.0, 0.0, 0.01))
    data = hb + att + hb
    kept, skipped = split_v2(data, frozenset({mavlink2.MAVLINK_MSG_ID_ATTITUDE}))
    assert skipped == 2 and kept == att
    msgs, bad = parse_stream(new_mav(2, 2), kept)
    assert [m.get_type() for m in msgs] == ["ATTITUDE"] and bad == 0
    assert split_v2(data[:-3], frozenset({0})) is None  # truncated: parse whole instead
    assert split_v2(b"\x00" + data, frozenset({0})) is None  # not v2 framing


def test_udp_poll_drains_every_queued_datagram_and_answers_back():
    """Over real loopback sockets: one poll returns the frames of every datagram
    queued (in order, bad ones counted), an empty socket returns at once or at
    the timeout, and the listening side answers the address it learnt."""
    import time

    from drivers.mav import mavlink2, new_mav
    from drivers.mavlink_codec import encode_heartbeat, encode_system_time
    from drivers.mavlink_link import MavLink
    from shiphil.bridge import free_udp_port

    port = free_udp_port()
    with MavLink.open(f"udpin:127.0.0.1:{port}", 255, 190) as rx, MavLink.open(
        f"udpout:127.0.0.1:{port}", 1, 1
    ) as tx:
        tx_mav = new_mav(1, 1)
        sent = []
        for k in range(20):
            frames = [encode_heartbeat(tx_mav, 11, 0), encode_system_time(tx_mav, k, k)]
            sent += [f[4] for f in frames]  # sequence numbers
            tx.send(b"".join(frames) if k != 7 else b"\x00garbage" + b"".join(frames))
        time.sleep(0.05)
        msgs = rx.poll(0.5)
        assert [m.get_seq() for m in msgs] == sent and rx.bad_frames == 1
        assert rx.poll(0.0) == []
        t0 = time.perf_counter()
        assert rx.poll(0.02, spin_s=0.005) == [] and time.perf_counter() - t0 >= 0.015
        rx.send(encode_heartbeat(rx.mav, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, 8))
        (hb,) = tx.poll(0.5)
        assert hb.get_type() == "HEARTBEAT" and hb.get_srcSystem() == 255
