"""Connection strings: what MAVLink users type is accepted, the rest is a one-line error."""

import pytest

from drivers.link import Connection, LinkError, parse_connection


@pytest.mark.parametrize(
    "spec,expected",
    [
        ("udpin:0.0.0.0:14550", Connection("udpin", "0.0.0.0", 14550)),
        ("udpin:127.0.0.1:0", Connection("udpin", "127.0.0.1", 0)),  # any free port (the link says which)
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
        ("udpout:127.0.0.1:0", "1..65535"),  # a peer's port: 0 names no one
        ("tcp:127.0.0.1:0", "1..65535"),
        ("tcpin:127.0.0.1:0", "1..65535"),  # its port could not be learnt: only udpin reports one
        ("udpin:0.0.0.0:70000", "0..65535 (0: any free port)"),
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


def test_tlog_of_an_exchange_as_mavlogdump_lists_it(tmp_path):
    """Both ends log (one given at open, one started after): pymavlink's
    mavlogdump.py lists every frame each end sent and received, in order, with
    the sender's ids and sequence numbers, stamped within the exchange; frames
    not decoded (not ``wanted``) are logged too, and of a datagram that does
    not split into frames, what the parser accepted."""
    import re
    import socket
    import subprocess
    import sys
    import time
    from pathlib import Path

    from drivers.mav import mavlink2
    from drivers.mavlink_codec import (HilCommand, VesselState, encode_gps, encode_heartbeat,
                                       encode_hil_actuator_controls, encode_state)
    from drivers.mavlink_link import MavLink
    from shiphil.bridge import free_udp_port

    def ids(frames):  # (type, srcSystem, seq) of each frame
        out = []
        for f in frames:
            msgid = f[7] | f[8] << 8 | f[9] << 16
            out.append((mavlink2.mavlink_map[msgid].msgname, f[5], f[4]))
        return out

    port = free_udp_port()
    t0 = time.time()
    vessel_log, ap_log = tmp_path / "vessel.tlog", tmp_path / "ap.tlog"
    vessel_seen, ap_seen = [], []
    with MavLink.open(f"udpin:127.0.0.1:{port}", 1, 1, tlog=vessel_log) as vessel, MavLink.open(
        f"udpout:127.0.0.1:{port}", 245, 191
    ) as ap:
        ap.start_tlog(ap_log)
        ap.wanted = frozenset({0, 24, 30, 32, 33})  # HIGHRES_IMU (105) skipped, yet logged
        vessel.send(encode_heartbeat(vessel.mav, 11, 0))  # no peer yet: not sent, not logged
        hb = encode_heartbeat(ap.mav, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, 8)
        ap.send(hb)
        assert len(vessel.poll(0.5)) == 1
        vessel_seen += [hb]
        ap_seen += [hb]
        for k in range(3):
            st = VesselState(20_000 * k, 52.0, 4.0, 0.0, 100.0 + k, 20.0, 0.1, 9.8, 0.05, 0.001, 0.1, 0.01, 3, 0.02)
            state = ([encode_gps(vessel.mav, st)] if k != 1 else []) + encode_state(vessel.mav, st)
            vessel.send(b"".join(state))
            assert len(ap.poll(0.5)) == len(state) - 1
            cmd = encode_hil_actuator_controls(ap.mav, HilCommand(st.time_usec, 0.1, -0.2))
            ap.send(cmd)
            assert len(vessel.poll(0.5)) == 1
            vessel_seen += [*state, cmd]
            ap_seen += [*state, cmd]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:  # a datagram with garbage first
            other = encode_heartbeat(ap.mav, 6, 8)
            raw.sendto(b"\x00garbage" + other, ("127.0.0.1", port))
            assert len(vessel.poll(0.5)) == 1 and vessel.bad_frames == 1
            vessel_seen += [other]
        assert vessel.tlog.records == len(vessel_seen) and ap.tlog.records == len(ap_seen)
    t1 = time.time()
    assert vessel.tlog.closed and ap.tlog.closed
    dump = Path(sys.executable).with_name("mavlogdump.py")
    line = re.compile(r"^\S+ \S+: (\w+) \{.*\} srcSystem=(\d+) srcComponent=\d+ seq=(\d+)$")
    for path, seen in ((vessel_log, vessel_seen), (ap_log, ap_seen)):
        r = subprocess.run([sys.executable, str(dump), "--show-source", "--show-seq", str(path)],
                           capture_output=True, text=True, timeout=60)  # fmt: skip
        assert r.returncode == 0, r.stderr
        got = [m.groups() for m in map(line.match, r.stdout.splitlines()) if m]
        assert [(t, int(s), int(q)) for t, s, q in got] == ids(seen)
        # the file itself: each record is 8 bytes of stamp (us, big-endian), then the frame
        data, frames, stamps, i = path.read_bytes(), [], [], 0
        while i < len(data):
            n = 8 + 12 + data[i + 9]
            stamps.append(int.from_bytes(data[i : i + 8], "big") / 1e6)
            frames.append(data[i + 8 : i + n])
            i += n
        assert frames == seen
        assert stamps == sorted(stamps) and t0 - 1e-3 <= stamps[0] and stamps[-1] <= t1 + 1e-3



def test_udpin_port_0_binds_a_free_port_and_says_which(tmp_path):
    """``udpin:HOST:0``: the system picks a free port; ``local_port`` names it, a sender to
    it is heard, and the autopilot's ``--port-file`` writes it whole (shiphil run's way to
    start the autopilot without a port picked beforehand, which another process could take)."""
    import subprocess
    import sys
    import time

    from drivers.mav import new_mav
    from drivers.mavlink_codec import encode_heartbeat
    from drivers.mavlink_link import MavLink
    from tests.conftest import scenario_path

    with MavLink.open("udpin:127.0.0.1:0", 255, 190) as rx:
        port = rx.local_port
        assert 1024 <= port <= 65535
        with MavLink.open(f"udpout:127.0.0.1:{port}", 1, 1) as tx:
            assert tx.local_port is None  # a sender's port is nobody's to know
            tx.send(encode_heartbeat(new_mav(1, 1), 11, 0))
            assert [m.get_type() for m in rx.poll(1.0)] == ["HEARTBEAT"]
    # the autopilot process: the port file appears with the bound port while it waits for a vessel
    pf = tmp_path / "ap.port"
    p = subprocess.Popen([sys.executable, "-m", "shiphil.autopilot_app", "--config", str(scenario_path("paper_line")),
                          "--connect", "udpin:127.0.0.1:0", "--port-file", str(pf)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        end = time.monotonic() + 30
        while not pf.exists() and p.poll() is None and time.monotonic() < end:
            time.sleep(0.01)
        text = pf.read_text()
        assert text.endswith("\n") and int(text) > 0
        import socket

        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:  # the port is the autopilot's: bound, so not free
            with pytest.raises(OSError):
                s.bind(("127.0.0.1", int(text)))
        finally:
            s.close()
    finally:
        p.terminate()
        p.communicate(timeout=30)
    # a port file needs a udpin link: one line, exit 2
    r = subprocess.run([sys.executable, "-m", "shiphil.autopilot_app", "--config", str(scenario_path("paper_line")),
                        "--connect", "udpout:127.0.0.1:9", "--port-file", str(tmp_path / "x.port")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "--port-file" in r.stderr and "udpin" in r.stderr
    assert not (tmp_path / "x.port").exists()


def test_port_files_are_whole_and_a_missing_one_is_one_line(tmp_path):
    """drivers.link's port files: written whole (os.replace), read back as the port, None
    while there is none; waited for with a one-line LinkError naming the file. The emulator's
    ``--connect-port-file`` needs a ``--connect`` ending in :0 (one line, exit 2)."""
    import subprocess
    import sys

    from drivers.link import await_port_file, read_port_file, write_port_file
    from tests.conftest import scenario_path

    pf = tmp_path / "p.port"
    assert read_port_file(pf) is None
    write_port_file(pf, 40123)
    assert pf.read_text() == "40123\n" and read_port_file(pf) == 40123 and await_port_file(pf, 0.0, "x") == 40123
    assert not (tmp_path / "p.port.tmp").exists()
    with pytest.raises(LinkError) as ei:
        await_port_file(tmp_path / "none.port", 0.05, "--connect-port-file")
    assert str(ei.value) == f"--connect-port-file {tmp_path / 'none.port'}: no port written within 0.05 s"
    r = subprocess.run([sys.executable, "-m", "shiphil.emulator_app", "--config", str(scenario_path("paper_line")),
                        "--connect", "udpout:127.0.0.1:9", "--connect-port-file", str(pf)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "must end in :0" in r.stderr, r.stderr
