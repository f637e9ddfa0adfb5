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
