"""MAVLink 2 signing (drivers/signing.py) and the link's source lock
(drivers/mavlink_link.py): the signature against pymavlink's own signing, the
guards against pymavlink's two flaws (a forged far-future timestamp, an
unbounded stream table), timestamps persisted across a restart, the key
file's checks; then real UDP sockets on 127.0.0.1: forged, unsigned, wrongly
signed, replayed and far-future frames all dropped, counted and alarmed, a
spoofer on another port never heard, commands to the bound endpoint only."""

from __future__ import annotations

import base64
import os
import socket
import time

import pytest
from pydantic import ValidationError

from drivers.mav import mavlink2, new_mav, pack
from drivers.mavlink_codec import encode_heartbeat, encode_hil_actuator_controls, HilCommand
from drivers.mavlink_link import MAX_PEERS, MavLink
from drivers.signing import MAX_STREAMS, Signing, load_key, mavlink_time, open_signing, passphrase_key
from shipbase.errors import UsageError
from shiphil.bridge import free_udp_port

KEY = bytes(range(1, 33))
OTHER = bytes(32)
T0 = 1_766_000_000.0  # a fixed Unix time for the simulated clocks (Dec 2025)
LOOP = "127.0.0.1"


def attitude(mav, k=1, roll=0.1):
    return bytes(pack(mav, mavlink2.MAVLink_attitude_message(k, roll, 0.2, 0.3, 0.0, 0.0, 0.0)))


def heartbeat(mav):
    return encode_heartbeat(mav, mavlink2.MAV_TYPE_SURFACE_BOAT, mavlink2.MAV_AUTOPILOT_GENERIC)


class Clock:
    def __init__(self, t=T0):
        self.t = t

    def __call__(self):
        return self.t


# ---------------------------------------------------------------- the signature
def test_our_signature_is_pymavlinks_both_ways():
    """A frame pymavlink signs passes our check, and one we sign passes pymavlink's."""
    a = new_mav(1, 1)
    a.signing.secret_key, a.signing.link_id, a.signing.sign_outgoing = KEY, 7, True
    a.signing.timestamp = mavlink_time()
    theirs = attitude(a)
    assert theirs[2] & 1 and len(theirs) == 12 + theirs[1] + 13
    assert Signing(KEY).check(theirs) is None
    assert Signing(OTHER).check(theirs) == "bad_signature"

    ours = Signing(KEY, link_id=9).sign(attitude(new_mav(1, 1)))
    rx = new_mav(245, 191)
    rx.signing.secret_key = KEY
    m = rx.decode(bytearray(ours))
    assert m.get_type() == "ATTITUDE" and m._signed and ours[-13] == 9
    rx2 = new_mav(245, 191)
    rx2.signing.secret_key = OTHER
    with pytest.raises(mavlink2.MAVError, match="Invalid signature"):
        rx2.decode(bytearray(ours))


def test_unsigned_damaged_and_replayed_frames_are_told_apart():
    clock = Clock()
    tx, rx = Signing(KEY, clock=clock), Signing(KEY, clock=clock)
    mav = new_mav(1, 1)
    plain = attitude(mav)
    assert rx.check(plain) == "unsigned"
    f1 = tx.sign(attitude(mav))
    damaged = bytearray(f1)
    damaged[12] ^= 0x40  # a payload bit flipped: the CRC fails too (noise, not forgery)
    assert rx.check(bytes(damaged)) == "bad_crc"
    assert rx.check(f1) is None
    assert rx.check(f1) == "replay"  # the same frame again
    f2, f3 = tx.sign(attitude(mav)), tx.sign(attitude(mav))
    assert rx.check(f3) is None and rx.check(f2) == "replay"  # older than its stream
    # timestamps strictly increase even when the clock stands still
    ts = [int.from_bytes(f[-12:-6], "little") for f in (f1, f2, f3)]
    assert ts == sorted(set(ts)) and ts[0] == mavlink_time(T0)


def test_far_future_timestamp_is_refused_and_does_not_lock_the_sender_out():
    """pymavlink: a frame with a far-future timestamp (even a bad signature)
    sets its stream's timestamp, and the real sender's frames fail after it.
    Here it is refused and nothing moves."""
    clock = Clock()
    real = Signing(KEY, clock=clock)
    rx = Signing(KEY, clock=clock)
    mav = new_mav(1, 1)
    future_clock = Clock(T0 + 3600.0)
    forged_key = Signing(OTHER, clock=future_clock).sign(attitude(mav))  # the attacker has no key
    stolen_key = Signing(KEY, clock=future_clock).sign(attitude(mav))  # or a far-ahead clock with it
    assert rx.check(forged_key) == "bad_signature" and rx.check(stolen_key) == "future"
    assert rx.streams == {} and rx.rx_timestamp == 0
    assert rx.check(real.sign(attitude(mav))) is None  # the real sender still gets through
    # 59 s ahead is within the guard
    assert rx.check(Signing(KEY, clock=Clock(T0 + 59.0)).sign(attitude(mav))) is None
    # what pymavlink does with the forged frame (the flaw guarded against)
    pm = new_mav(245, 191)
    pm.signing.secret_key = KEY
    pm.signing.timestamp = mavlink_time(T0)
    with pytest.raises(mavlink2.MAVError, match="Invalid signature"):
        pm.decode(bytearray(forged_key))
    with pytest.raises(mavlink2.MAVError, match="Invalid signature"):  # locked out
        pm.decode(bytearray(Signing(KEY, clock=Clock(T0 + 1.0)).sign(attitude(mav))))


def test_stream_table_is_bounded_and_forged_link_ids_never_enter_it():
    clock = Clock()
    rx = Signing(KEY, clock=clock)
    mav = new_mav(1, 1)
    for link_id in range(256):  # forged: random link ids, no key
        assert rx.check(Signing(OTHER, link_id=link_id, clock=clock).sign(attitude(mav))) == "bad_signature"
    assert len(rx.streams) == 0
    for i in range(1000):  # good signatures over 1000 (system, link id) streams
        s = Signing(KEY, link_id=i % 256, clock=clock)
        assert rx.check(s.sign(attitude(new_mav(1 + i // 256, 1)))) is None
    assert len(rx.streams) == MAX_STREAMS and rx.evicted == 1000 - MAX_STREAMS


def test_new_stream_more_than_a_minute_old_is_a_replay():
    clock = Clock()
    rx = Signing(KEY, clock=clock)
    old = Signing(KEY, clock=Clock(T0 - 86400.0)).sign(attitude(new_mav(1, 1)))  # yesterday's
    assert rx.check(old) == "replay"
    recent = Signing(KEY, clock=Clock(T0 - 30.0)).sign(attitude(new_mav(2, 1)))
    assert rx.check(recent) is None


def test_timestamps_persist_across_a_restart(tmp_path):
    """The sender's timestamps go on from the last one even when the clock went
    back; the receiver's streams survive, so a captured frame of the previous
    run is a replay, however recent."""
    clock = Clock()
    tx_state, rx_state = tmp_path / "tx.state", tmp_path / "rx.state"
    tx, rx = Signing(KEY, state_file=tx_state, clock=clock), Signing(KEY, state_file=rx_state, clock=clock)
    mav = new_mav(1, 1)
    frames = [tx.sign(attitude(mav, k)) for k in range(5)]
    assert all(rx.check(f) is None for f in frames)
    last_ts = int.from_bytes(frames[-1][-12:-6], "little")
    tx.close()
    rx.close()
    assert oct(rx_state.stat().st_mode & 0o777) == "0o600"
    clock.t -= 10.0  # the clock stepped back
    tx2 = Signing(KEY, state_file=tx_state, clock=clock)
    nxt = tx2.sign(attitude(mav))
    assert int.from_bytes(nxt[-12:-6], "little") == last_ts + 1
    clock.t += 12.0
    rx2 = Signing(KEY, state_file=rx_state, clock=clock)
    assert [rx2.check(f) for f in frames] == ["replay"] * 5
    assert rx2.check(tx2.sign(attitude(mav))) is None
    # and without the state file the same capture would have passed: the file is the guard
    assert Signing(KEY, clock=clock).check(frames[0]) is None


def test_state_is_written_at_most_once_a_second(tmp_path):
    mono = Clock(100.0)
    st = tmp_path / "s.state"
    s = Signing(KEY, state_file=st, monotonic=mono)
    mav = new_mav(1, 1)
    s.sign(attitude(mav))
    s.maybe_save()
    first = st.read_text()
    mono.t += 0.5
    s.sign(attitude(mav))
    s.maybe_save()
    assert st.read_text() == first  # not yet
    mono.t += 0.6
    s.maybe_save()
    assert st.read_text() != first


# ---------------------------------------------------------------- the key file
def _key(tmp_path, data: bytes, mode=0o600, name="key"):
    p = tmp_path / name
    p.write_bytes(data)
    os.chmod(p, mode)
    return p


def test_key_file_forms(tmp_path):
    assert load_key(_key(tmp_path, KEY, name="raw")) == KEY
    assert load_key(_key(tmp_path, KEY.hex().encode() + b"\n", name="hex")) == KEY
    assert load_key(_key(tmp_path, base64.b64encode(KEY) + b"\n", name="b64")) == KEY
    assert passphrase_key("secret") == bytes.fromhex(
        "2bb80d537b1da3e38bd30361aa855686bde0eacd7162fef6a25fe97bf527a25b")


@pytest.mark.parametrize(("data", "mode", "words"), [
    (KEY, 0o644, ["mode 0644", "chmod 600"]),
    (KEY, 0o640, ["mode 0640"]),
    (KEY[:16], 0o600, ["not a 32-byte signing key", "16 bytes"]),
    (b"zz" * 32, 0o600, ["not hex"]),
    (b"", 0o600, ["not a 32-byte"]),
])
def test_bad_key_files_are_refused_in_one_line(tmp_path, data, mode, words):
    p = _key(tmp_path, data, mode)
    with pytest.raises(UsageError) as e:
        load_key(p)
    msg = str(e.value)
    assert "\n" not in msg and str(p) in msg and all(w in msg for w in words), msg


def test_missing_key_file(tmp_path):
    with pytest.raises(UsageError, match="signing key file not found"):
        load_key(tmp_path / "nope")


def test_open_signing_paths(tmp_path):
    from shipbase.config import SigningConfig

    cfg_file = tmp_path / "sc.toml"
    _key(tmp_path, KEY, name="boat.key")
    s = open_signing(SigningConfig(key_file="boat.key", link_id=4), cfg_file, None, "autopilot")
    assert s.link_id == 4 and s.state_file == tmp_path / "boat.key.autopilot.state" and s.state_file.exists()
    assert open_signing(SigningConfig(), cfg_file, None, "vessel") is None


def test_config_signing_keys_are_checked():
    from shipbase.config import HilConfig

    assert HilConfig().signing.key_file == ""
    with pytest.raises(ValidationError, match="link_id"):
        HilConfig.model_validate({"signing": {"link_id": 300}})
    with pytest.raises(ValidationError, match="keyfile"):  # a misspelt key is refused, not ignored
        HilConfig.model_validate({"signing": {"keyfile": "x"}})


# ---------------------------------------------------------------- the link, real UDP on loopback
def _pair(sign_ap=True, sign_vessel=True, lock=True):
    port = free_udp_port()
    ap = MavLink.open(f"udpin:{LOOP}:{port}", 245, 191)
    vessel = MavLink.open(f"udpout:{LOOP}:{port}", 1, 1)
    if sign_ap:
        ap.use_signing(Signing(KEY), peer="vessel")
    if sign_vessel:
        vessel.use_signing(Signing(KEY), peer="autopilot")
    if lock:
        ap.lock_source(1, heartbeat=True, peer="vessel")
        vessel.lock_source(245, heartbeat=False, peer="autopilot")
    return port, ap, vessel


def _spoofer():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((LOOP, 0))
    s.settimeout(0.2)
    return s


def _drain(link, t=0.3):
    out = []
    end = time.monotonic() + t
    while time.monotonic() < end:
        out += link.poll(0.05)
    return out


def test_signed_link_drops_everything_not_signed_with_our_key():
    port, ap, vessel = _pair()
    spoof = _spoofer()
    try:
        vmav = vessel.mav
        vessel.send(heartbeat(vmav) + attitude(vmav))
        msgs = _drain(ap)
        assert [m.get_type() for m in msgs] == ["HEARTBEAT", "ATTITUDE"]
        assert ap.bound == vessel._sock.getsockname() and ap.bound[0] == LOOP
        # the spoofer: the vessel's system id, every kind of bad frame, 20 of each
        fake = new_mav(1, 1)
        future = Signing(KEY, clock=lambda: time.time() + 600.0)
        captured = Signing(KEY).sign(attitude(new_mav(1, 1), roll=9.0))
        for k in range(20):
            spoof.sendto(attitude(fake, roll=9.0), (LOOP, port))  # unsigned
            spoof.sendto(Signing(OTHER).sign(attitude(fake, roll=9.0)), (LOOP, port))  # another key
            spoof.sendto(future.sign(attitude(fake, roll=9.0)), (LOOP, port))  # far future
        spoof.sendto(captured, (LOOP, port))  # a first good one of its stream, from another port
        # then replays from the vessel's own port: the captured real frame, again
        real = vessel._signing.sign(attitude(vmav, roll=0.5))
        vessel._sock.sendto(real, (LOOP, port))
        for _ in range(5):
            vessel._sock.sendto(real, (LOOP, port))
        msgs = _drain(ap)
        assert [(m.get_type(), round(m.roll, 3)) for m in msgs] == [("ATTITUDE", 0.5)]
        assert (ap.rejected_unsigned, ap.rejected_bad_signature, ap.rejected_future) == (20, 20, 20)
        assert ap.rejected_replay == 5 and ap.rejected_source == 1
        kinds = {k: text for k, text, alarm in ap.take_events() if alarm}
        assert set(kinds) >= {"unsigned", "bad_signature", "future", "replay", "source_reject"}
        assert "is signing on at the vessel?" in kinds["unsigned"]
        assert ap.events_suppressed > 0  # at most one alarm a second per kind
        st = ap.stats()
        assert st["rejected_unsigned"] == 20 and st["rejected_source"] == 1
    finally:
        spoof.close()
        ap.close()
        vessel.close()


def test_unsigned_side_accepts_signed_frames_as_a_mavlink_peer_does():
    """Signing on one side only: the unsigned vessel reads the signed commands
    (pymavlink without a key does too); the signed autopilot drops the vessel's
    unsigned frames and says why."""
    port, ap, vessel = _pair(sign_vessel=False)
    try:
        vessel.send(heartbeat(vessel.mav))
        assert _drain(ap) == [] and ap.rejected_unsigned == 1
        (kind, text, alarm), = ap.take_events()
        assert text.startswith("unsigned frames from system 1") and alarm
        assert ap.bound is None  # not bound (the HEARTBEAT was dropped): it answers the addresses heard
        ap.send(encode_hil_actuator_controls(ap.mav, HilCommand(1000, 0.5, -0.25)))
        msgs = _drain(vessel)
        assert [m.get_type() for m in msgs] == ["HIL_ACTUATOR_CONTROLS"] and msgs[0].controls[0] == 0.5
        # and the unsigned side is told: the peer signs, so what it sends is dropped
        ev = {kind: (text, alarm) for kind, text, alarm in vessel.take_events()}
        text, alarm = ev["peer_signs"]
        assert alarm and "system 245" in text and "--signing-key" in text
    finally:
        ap.close()
        vessel.close()


def test_source_lock_binds_to_the_first_heartbeat_and_sends_there_only():
    port, ap, vessel = _pair(sign_ap=False, sign_vessel=False)
    spoof = _spoofer()
    try:
        fake = new_mav(1, 1)
        # before the vessel's first HEARTBEAT: its state is not used, from anywhere
        spoof.sendto(attitude(fake, roll=9.0), (LOOP, port))
        assert _drain(ap, 0.15) == [] and ap.unbound_dropped == 1 and ap.bound is None
        vessel.send(heartbeat(vessel.mav))
        assert [m.get_type() for m in _drain(ap, 0.15)] == ["HEARTBEAT"]
        for _ in range(30):  # the spoofer now: state and heartbeats as system 1
            spoof.sendto(heartbeat(fake) + attitude(fake, roll=9.0), (LOOP, port))
        vessel.send(attitude(vessel.mav, roll=0.5))
        msgs = _drain(ap)
        assert [round(m.roll, 3) for m in msgs if m.get_type() == "ATTITUDE"] == [0.5]
        assert ap.rejected_source == 60
        ap.send(encode_hil_actuator_controls(ap.mav, HilCommand(1000, 0.5, -0.25)))
        assert [m.get_type() for m in _drain(vessel)] == ["HIL_ACTUATOR_CONTROLS"]
        with pytest.raises(socket.timeout):  # the spoofer's datagram bought it nothing
            spoof.recvfrom(65536)
        # the emulator's side: commands claiming the autopilot's id from elsewhere are dropped
        gcs = new_mav(245, 191)
        vessel_port = vessel._sock.getsockname()[1]
        for _ in range(10):
            spoof.sendto(encode_hil_actuator_controls(gcs, HilCommand(1000, 1.0, 1.0)), (LOOP, vessel_port))
        assert _drain(vessel) == [] and vessel.rejected_source == 10
        assert any("from 127.0.0.1:" in text for _, text, _ in vessel.take_events())
    finally:
        spoof.close()
        ap.close()
        vessel.close()


def test_peer_list_is_bounded_before_binding():
    """Many source ports, one datagram each: the udpin link answers the last few only."""
    port = free_udp_port()
    with MavLink.open(f"udpin:{LOOP}:{port}", 245, 191) as ap:
        socks = [_spoofer() for _ in range(40)]
        try:
            for s in socks:
                s.sendto(heartbeat(new_mav(77, 1)), (LOOP, port))
            _drain(ap, 0.3)
            assert len(ap._peers) == MAX_PEERS
            assert ap._peers == [s.getsockname() for s in socks[-MAX_PEERS:]]
        finally:
            for s in socks:
                s.close()


def test_rebind_needs_a_fresh_heartbeat_stream_while_the_old_endpoint_is_silent():
    port, ap, vessel = _pair(sign_ap=False, sign_vessel=False)
    mono = Clock(1000.0)
    ap._mono = mono
    moved = _spoofer()  # the vessel's new address
    try:
        vessel.send(heartbeat(vessel.mav))
        _drain(ap, 0.15)
        old = ap.bound
        new = moved.getsockname()
        nm = new_mav(1, 1)

        def beat(dt, from_old=False):
            mono.t += dt
            if from_old:
                vessel.send(heartbeat(vessel.mav))
            moved.sendto(heartbeat(nm), (LOOP, port))
            return _drain(ap, 0.1)

        for _ in range(5):  # the old endpoint still talks: never re-bound
            beat(1.0, from_old=True)
        assert ap.bound == old
        assert beat(1.0) == [] and beat(1.0) == [] and ap.bound == old  # 2 s of silence: not yet
        beat(1.0)  # 3 s of the new stream while the old one is silent
        assert ap.bound == new
        assert any(k == "rebind" and "re-bound" in t for k, t, _ in ap.take_events())
        assert [m.get_type() for m in beat(0.5)] == ["HEARTBEAT"]  # from the new endpoint now
    finally:
        moved.close()
        ap.close()
        vessel.close()


def test_emulator_drops_commands_of_another_system_id():
    """plant_emulator/command_sources.py: the hil profile's commands are the
    autopilot's system id's only."""
    from plant_emulator.command_sources import MavlinkCommandSource
    from shipbase.config import load_scenario

    from conftest import scenario_path

    sc = load_scenario(scenario_path("paper_line"))
    events = []

    class Link:
        def __init__(self, msgs):
            self.msgs, self.events = msgs, []

        def poll(self, timeout_s, spin_s=0.0):
            out, self.msgs = self.msgs, []
            return out

        def take_events(self):
            return []

    from drivers.frames import decode_frames

    def cmds(sysid, n):
        mav = new_mav(sysid, 1)
        return decode_frames(mav, [encode_hil_actuator_controls(mav, HilCommand(1000, 0.9, 0.9))
                                   for _ in range(n)])[0]

    link = Link(cmds(77, 30) + cmds(sc.hil.vessel_system_id, 5))
    src = MavlinkCommandSource(link, sc.hil, (-1.0, 1.0), (-1.0, 1.0), lambda t, text, lvl: events.append(text))
    assert not src.answer(0.0, 1000, 0.0)
    assert src.foreign == 35 and src.commands_ok == 0 and src.counts()["commands_foreign"] == 35
    assert len(events) == 1 and "from system 77 dropped" in events[0]
    link.msgs = cmds(sc.hil.autopilot_system_id, 1)
    assert src.answer(0.0, 1000, 0.0) and src.commands_ok == 1


def test_a_datagram_that_does_not_split_is_checked_too():
    """Garbage before the frames sends a datagram through the stream parser: the
    signatures are checked on that path as well."""
    port, ap, vessel = _pair(lock=False)
    spoof = _spoofer()
    try:
        good = vessel._signing.sign(attitude(vessel.mav, roll=0.5))
        vessel._sock.sendto(b"\x00junk" + good, (LOOP, port))
        spoof.sendto(b"\x00junk" + attitude(new_mav(1, 1), roll=9.0), (LOOP, port))
        spoof.sendto(b"\x00junk" + Signing(OTHER).sign(attitude(new_mav(1, 1), roll=9.0)), (LOOP, port))
        msgs = _drain(ap)
        assert [round(m.roll, 3) for m in msgs] == [0.5]
        assert ap.rejected_unsigned == 1 and ap.rejected_bad_signature == 1
    finally:
        spoof.close()
        ap.close()
        vessel.close()
