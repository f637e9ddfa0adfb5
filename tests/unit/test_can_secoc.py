"""SecOC-style authentication of the command frames (drivers/can_secoc.py,
the nodes' side in plant_emulator/can_nodes.py), the key file's checks and
the can.options check, all without sockets on a simulated millisecond clock."""

from __future__ import annotations

import base64
import inspect
import os

import can
import pytest

from drivers.can_codec import CommandCodec, Mode
from drivers.can_secoc import AuthCodec, Secoc, load_key, mac
from plant_emulator.can_nodes import DbcNodes
from shipbase.config import CAN_INTERFACE_OPTIONS, ConfigError, SecocConfig, check_can_options, load_scenario
from tests.conftest import scenario_path

KEY = bytes(range(32))
T0_MS = 1_800_000_000_000  # a UNIX time in ms (2027)


class Clock:
    def __init__(self, ms: int = T0_MS) -> None:
        self.ms = ms

    def __call__(self) -> int:
        return self.ms


def pair(mac_bits=48, freshness_bits=16, key=KEY):
    """(sender, receiver, the clock both read)."""
    clk = Clock()
    return Secoc(key, mac_bits, freshness_bits, clk), Secoc(key, mac_bits, freshness_bits, clk), clk


def frame(codec=None, counter=1, thrust=1e5, rudder=0.1):
    return (codec or CommandCodec()).encode_command(thrust, rudder, Mode.ACTIVE, 20 * counter, counter)


# ------------------------------------------------------------------ the MAC and the freshness


@pytest.mark.parametrize("mac_bits,freshness_bits", [(24, 8), (32, 12), (48, 16)])
def test_round_trip_and_every_flipped_bit_is_rejected(mac_bits, freshness_bits):
    tx, rx, clk = pair(mac_bits, freshness_bits)
    fid, data = frame()
    fv, tag = tx.protect(fid, data)
    assert len(tag) == mac_bits // 8 and 0 <= fv < 1 << freshness_bits
    # each flipped bit of the payload, the MAC, the id or the freshness fails the MAC (none accepted)
    for i in range(64):
        bad = bytearray(data)
        bad[i // 8] ^= 1 << (i % 8)
        assert rx.check(fid, bytes(bad), fv, tag).status == "mac"
    for i in range(mac_bits):
        bad = bytearray(tag)
        bad[i // 8] ^= 1 << (i % 8)
        assert rx.check(fid, data, fv, bytes(bad)).status == "mac"
    for i in range(11):
        assert rx.check(fid ^ (1 << i), data, fv, tag).status == "mac"
    for i in range(freshness_bits):
        assert rx.check(fid, data, fv ^ (1 << i), tag).status == "mac"
    assert rx.last_accepted(fid) is None  # nothing was accepted by the failures
    v = rx.verify(fid, data, fv, tag)
    assert v and v.resynced and v.freshness == T0_MS  # the first frame: taken on the clock
    assert rx.last_accepted(fid) == T0_MS


def test_mac_is_hmac_sha256_over_id_payload_and_the_full_freshness():
    import hashlib
    import hmac

    data = bytes(range(8))
    want = hmac.new(KEY, (0x100).to_bytes(4, "big") + data + (T0_MS).to_bytes(8, "big"), hashlib.sha256).digest()
    assert mac(KEY, 0x100, data, T0_MS, 32) == want[:4]
    assert mac(KEY, 0x100, data, T0_MS + 1, 32) != want[:4]


def test_a_replay_is_stale_and_never_accepted_again():
    tx, rx, clk = pair()
    fid, data = frame()
    rec = []
    for k in range(5):
        clk.ms += 20
        rec.append(tx.protect(fid, data))
        assert rx.verify(fid, data, *rec[-1])
    for k in range(5):  # every recorded frame replayed, at once and a second later
        assert rx.verify(fid, data, *rec[k]).status == "stale"
    clk.ms += 1000
    assert all(rx.verify(fid, data, *r).status == "stale" for r in rec)
    assert rx.last_accepted(fid) == T0_MS + 100
    clk.ms += 20
    assert rx.verify(fid, data, *tx.protect(fid, data))  # and the stream goes on


def test_freshness_rebuilt_across_the_truncated_values_wrap():
    """8 bits of freshness (a lap of 256 ms): 50 Hz frames wrap the truncated
    value every 13 frames; the receiver follows from its last value."""
    tx, rx, clk = pair(32, 8)
    fid, data = frame()
    wraps, prev = 0, None
    for k in range(200):
        clk.ms += 20
        fv, tag = tx.protect(fid, data)
        wraps += prev is not None and fv < prev
        prev = fv
        v = rx.verify(fid, data, fv, tag)
        assert v and v.freshness == T0_MS + 20 * (k + 1) and v.resynced == (k == 0)
    assert wraps >= 15


def test_the_freshness_runs_ahead_of_the_clock_when_frames_come_faster():
    tx, rx, clk = pair()
    fid, data = frame()
    values = [tx.next_freshness(fid) for _ in range(100)]  # 100 frames within one ms
    assert values == list(range(T0_MS, T0_MS + 100))


def test_a_gap_longer_than_a_lap_resynchronises_on_the_clock():
    tx, rx, clk = pair(48, 16)
    fid, data = frame()
    assert rx.verify(fid, data, *tx.protect(fid, data))
    clk.ms += 3 * 65536 + 123  # the sender silent for over three laps (3.3 min)
    v = rx.verify(fid, data, *tx.protect(fid, data))
    assert v and v.resynced and v.freshness == clk.ms


def test_a_restarted_sender_starts_above_what_it_sent():
    tx, rx, clk = pair()
    fid, data = frame()
    for _ in range(10):
        clk.ms += 20
        assert rx.verify(fid, data, *tx.protect(fid, data))
    clk.ms += 5000
    tx2 = Secoc(KEY, clock_ms=clk)  # a new process: nothing stored
    v = rx.verify(fid, data, *tx2.protect(fid, data))
    assert v and v.freshness == clk.ms


def test_clocks_too_far_apart_are_refused_at_the_first_frame():
    clk_tx, clk_rx = Clock(), Clock(T0_MS + 40_000)  # 40 s apart: beyond the 32 s of 16 bits
    tx, rx = Secoc(KEY, 48, 16, clk_tx), Secoc(KEY, 48, 16, clk_rx)
    fid, data = frame()
    assert rx.verify(fid, data, *tx.protect(fid, data)).status == "mac"
    clk_rx.ms = T0_MS + 30_000  # 30 s: within
    clk_tx.ms += 1
    assert rx.verify(fid, data, *tx.protect(fid, data))


def test_another_key_fails():
    tx, _, clk = pair()
    rx = Secoc(bytes(32), clock_ms=clk)
    fid, data = frame()
    assert rx.verify(fid, data, *tx.protect(fid, data)).status == "mac"


def test_authenticator_frame_layout():
    tx, rx, clk = pair(32, 12)
    a, b = AuthCodec(tx), AuthCodec(rx)
    fid, data = frame()
    afid, adata = a.encode(fid, data)
    assert afid == 0x101 and len(adata) == 8
    fv, tag = b.decode(adata)
    assert fv == T0_MS & 0xFFF and adata[0] | adata[1] << 8 == fv  # Freshness: bytes 0..1
    assert adata[2:6] == tag == mac(KEY, fid, data, T0_MS, 32) and adata[6:] == bytes(2)  # Mac from byte 2
    assert b.decode(adata[:6] + b"\x01\x00") is None  # bits beyond mac_bits set: malformed
    assert b.decode(adata[:7]) is None


# ------------------------------------------------------------------ the nodes


@pytest.fixture
def secured():
    """(nodes, the autopilot's codec and authenticator, the clock) with SecOC on."""
    s = load_scenario(scenario_path("can_line"))
    cfg = s.can.model_copy(update={"secoc": SecocConfig(key_file="unused")})
    clk = Clock()
    rx_codec, tx_codec = CommandCodec(), CommandCodec()
    rx_codec.auth = AuthCodec(Secoc(KEY, clock_ms=clk))
    tx_codec.auth = AuthCodec(Secoc(KEY, clock_ms=clk))
    return DbcNodes(cfg, rx_codec, s.vessel), tx_codec, clk


def msg(fid_data):
    return can.Message(arbitration_id=fid_data[0], data=fid_data[1], is_extended_id=False)


def genuine(codec, k, thrust=1e5, rudder=0.1):
    """Our command k and its authenticator."""
    cmd = codec.encode_command(thrust, rudder, Mode.ACTIVE, 20 * k, k % 16)
    return msg(cmd), msg(codec.auth.encode(*cmd))


def test_nodes_apply_authenticated_commands_only(secured):
    nodes, codec, clk = secured
    applied = 0
    for k in range(1, 51):
        clk.ms += 20
        t = 0.02 * k
        cmd, auth = genuine(codec, k)
        assert nodes.handle(cmd, t) is None  # held until its authenticator comes
        c = nodes.handle(auth, t)
        assert c is not None and c.stamp_ms == 20 * k
        applied += 1
        nodes.tick(t)
    assert applied == 50 and nodes.accepted == 50 and nodes.rejected_mac == nodes.rejected_freshness == 0
    assert nodes.demands() == pytest.approx((1e5, 0.1), abs=1e-4)
    assert nodes.counts()["can_rejected_mac"] == 0 and nodes.resyncs == 1  # the first frame, on the clock


def test_a_forger_that_follows_counter_and_checksum_is_never_obeyed(secured):
    nodes, codec, clk = secured
    forger = CommandCodec()  # no key: the alive counter and the checksum are no secret
    forged = 0
    for k in range(1, 101):
        clk.ms += 20
        t = 0.02 * k
        cmd, auth = genuine(codec, k)
        fcmd = msg(forger.encode_command(3e5, 0.6, Mode.ACTIVE, 20 * k, (k + 1) % 16))
        fauth = can.Message(arbitration_id=0x101, data=os.urandom(2) + os.urandom(6)[:4] + bytes(2),
                            is_extended_id=False)
        order = [cmd, fcmd, auth, fauth] if k % 2 else [fcmd, fauth, cmd, auth]
        for m in order:
            nodes.handle(m, t)
        nodes.tick(t)
        forged += nodes.demands() == pytest.approx((3e5, 0.6), abs=1e-3)
        assert not any(nodes.safe())
    assert forged == 0 and nodes.accepted == 100
    # every forged command and authenticator counted; the alarm at most once a second
    assert nodes.rejected_mac == 200
    warns = [e for e in nodes.events if "SecOC MAC" in e[1]]
    assert 2 <= len(warns) <= 3 and all(b[0] - a[0] >= 1.0 for a, b in zip(warns, warns[1:]))


def test_replayed_pairs_are_stale_and_a_silent_sender_times_out(secured):
    nodes, codec, clk = secured
    rec = []
    for k in range(1, 11):
        clk.ms += 20
        rec.append(genuine(codec, k))
        for m in rec[-1]:
            nodes.handle(m, 0.02 * k)
    assert nodes.accepted == 10
    for k, (cmd, auth) in enumerate(rec * 3):  # the attacker replays what it recorded
        t = 0.2 + 0.01 * k
        clk.ms += 10
        assert nodes.handle(cmd, t) is None and nodes.handle(auth, t) is None
        nodes.tick(t)
    assert nodes.accepted == 10 and nodes.rejected_freshness == 30
    assert any("SecOC freshness" in e[1] for e in nodes.events)
    # none applied: the nodes fell back to their safe state by their own timeout
    assert all(nodes.safe()) and nodes.demands() == (0.0, 0.0) and nodes.faults_sent["command_timeout"] == 2


def test_a_command_without_its_authenticator_is_never_applied(secured):
    nodes, codec, clk = secured
    for k in range(1, 20):
        cmd, _ = genuine(codec, k, 3e5, 0.6)
        assert nodes.handle(cmd, 0.02 * k) is None
    assert nodes.accepted == 0 and nodes.rejected_mac == 19 - 4  # 4 wait, the older ones dropped
    assert nodes.demands() == (0.0, 0.0)


def test_bad_frames_only_count_once_authenticated(secured):
    """SecOC before the frame's own checks: a forged bad checksum has no say
    (no safe state); our own frame with a bad checksum and a good MAC does."""
    nodes, codec, clk = secured
    for k in range(1, 4):
        clk.ms += 20
        for m in genuine(codec, k):
            nodes.handle(m, 0.02 * k)
    fid, data = CommandCodec().encode_command(0.0, 0.0, Mode.ACTIVE, 80, 4)
    bad = data[:7] + bytes([data[7] ^ 0xFF])
    nodes.handle(msg((fid, bad)), 0.08)  # the forger's: no authenticator
    clk.ms += 20
    cmd, auth = genuine(codec, 4)
    nodes.handle(cmd, 0.08)
    nodes.handle(auth, 0.08)
    assert not any(nodes.safe()) and nodes.rejects["checksum_bad"] == 0
    clk.ms += 20
    auth2 = msg(codec.auth.encode(fid, bad))  # ours, corrupted before its MAC was made
    nodes.handle(msg((fid, bad)), 0.1)
    nodes.handle(auth2, 0.1)
    assert all(nodes.safe()) and nodes.rejects["checksum_bad"] == 1


# ------------------------------------------------------------------ the key file


def _key(tmp_path, content: bytes, mode=0o600):
    p = tmp_path / "key"
    p.write_bytes(content)
    p.chmod(mode)
    return p


@pytest.mark.parametrize("form", ["raw", "hex", "base64", "hex-newline"])
def test_key_forms(tmp_path, form):
    content = {"raw": KEY, "hex": KEY.hex().encode(), "base64": base64.b64encode(KEY),
               "hex-newline": KEY.hex().encode() + b"\n"}[form]
    assert load_key(_key(tmp_path, content)) == KEY


@pytest.mark.parametrize("content,mode,needle", [
    (KEY, 0o640, "mode 0640"), (KEY, 0o604, "mode 0604"), (KEY[:8], 0o600, "the key is 8 bytes"),
    (bytes(65), 0o600, "the key is 65 bytes"), (b"", 0o600, "the key is 0 bytes"),
])  # fmt: skip
def test_bad_keys_are_refused(tmp_path, content, mode, needle):
    with pytest.raises(ValueError, match=needle) as e:
        load_key(_key(tmp_path, content, mode))
    assert str(tmp_path / "key") in str(e.value) and "\n" not in str(e.value)


def test_missing_key_and_a_directory(tmp_path):
    with pytest.raises(ValueError, match="cannot read the key"):
        load_key(tmp_path / "nope")
    with pytest.raises(ValueError, match="not a regular file"):
        load_key(tmp_path)


def _scenario(tmp_path, extra: str) -> str:
    text = scenario_path("can_line").read_text()
    vessels = scenario_path("can_line").parent.parent / "vessels"
    text = text.replace('vessel = "../vessels/', f'vessel = "{vessels}/') + "\n" + extra
    p = tmp_path / "secoc.toml"
    p.write_text(text)
    return str(p)


def test_config_section_and_relative_key_file(tmp_path):
    _key(tmp_path, KEY)
    s = load_scenario(_scenario(tmp_path, '[can.secoc]\nkey_file = "key"\nmac_bits = 32\n'))
    assert s.can.secoc.key_file == str(tmp_path / "key") and s.can.secoc.mac_bits == 32
    assert s.can.secoc.freshness_bits == 16
    assert not load_scenario(scenario_path("can_line")).can.secoc.enabled  # off by default


@pytest.mark.parametrize("extra,needle", [
    ('[can.secoc]\nkey_file = "key"\nmac_bits = 20\n', "can.secoc.mac_bits: 20"),
    ('[can.secoc]\nkey_file = "key"\nfreshness_bits = 20\n', "can.secoc.freshness_bits: 20"),
    ('[can.secoc]\nmac_bits = 32\n', "can.secoc.key_file: '': required"),
    ('[can.secoc]\nkey_file = "key"\nkey = "x"\n', "can.secoc.key: unknown field"),
])  # fmt: skip
def test_bad_secoc_sections(tmp_path, extra, needle):
    with pytest.raises(ConfigError, match=needle):
        load_scenario(_scenario(tmp_path, extra))


def test_secoc_with_dronecan_is_refused(tmp_path):
    p = _scenario(tmp_path, '[can.secoc]\nkey_file = "key"\n')
    text = open(p).read().replace('profile = "dbc"', 'profile = "dronecan"')
    open(p, "w").write(text)
    with pytest.raises(ConfigError, match="can.secoc.*DBC profile"):
        load_scenario(p)


def test_can_setup_names_the_config_the_field_and_the_key(tmp_path):
    from shiphil.can_setup import check_can

    p = _scenario(tmp_path, '[can.secoc]\nkey_file = "key"\n')
    _key(tmp_path, KEY, 0o644)
    with pytest.raises(ConfigError) as e:
        check_can(load_scenario(p), p)
    assert str(e.value).startswith(f"{p}: can.secoc.key_file: {tmp_path / 'key'}: mode 0644")
    (tmp_path / "key").chmod(0o600)
    codec = check_can(load_scenario(p), p)
    assert codec.auth is not None and codec.auth.frame_id == 0x101 and codec.auth.secoc.key == KEY


# ------------------------------------------------------------------ can.options


def test_unknown_option_is_one_line_naming_the_key(tmp_path):
    with pytest.raises(ConfigError) as e:
        load_scenario(_scenario_with_options(tmp_path, '{socket_dri = "/tmp/x"}'))
    msg = str(e.value)
    assert "can.options.socket_dri: '/tmp/x': not an option of the 'local' interface" in msg and "\n" not in msg
    s = load_scenario(_scenario_with_options(tmp_path, '{socket_dir = "/tmp/x", rcvbuf = 65536}'))
    assert s.can.options == {"socket_dir": "/tmp/x", "rcvbuf": 65536}


def _scenario_with_options(tmp_path, options: str) -> str:
    p = _scenario(tmp_path, "")
    text = open(p).read().replace("bitrate = 500000", f"bitrate = 500000\noptions = {options}")
    open(p, "w").write(text)
    return p


def test_options_checked_for_the_interface_that_opens():
    from drivers.can_local import open_bus

    assert check_can_options("socketcan", {"fd": True}) is None
    assert check_can_options("virtual", {"socket_dir": "/tmp"})[0] == "socket_dir"
    assert check_can_options("pcan", {"anything": 1}) is None  # not listed by python-can: not checked
    with pytest.raises(ValueError, match="can.options.rx_queue_sise: 5: not an option of the 'virtual'"):
        open_bus("virtual", "x", rx_queue_sise=5)


@pytest.mark.parametrize("name", ["socketcan", "virtual", "slcan"])
def test_the_options_table_is_python_cans_constructors(name):
    """The table's keys are exactly the bus class's keyword parameters (plus
    can_filters and bitrate, and slcan's btr read from **kwargs): a python-can
    upgrade that adds or renames one fails here."""
    import importlib

    mod, cls = can.interfaces.BACKENDS[name]
    params = set(inspect.signature(getattr(importlib.import_module(mod), cls).__init__).parameters)
    params -= {"self", "channel", "kwargs"}
    assert CAN_INTERFACE_OPTIONS[name] == params | {"can_filters", "bitrate"} | ({"btr"} if name == "slcan" else set())


def test_the_local_buses_options_are_its_constructors():
    from drivers.can_local import LocalCanBus

    params = set(inspect.signature(LocalCanBus.__init__).parameters) - {"self", "channel", "kwargs"}
    assert CAN_INTERFACE_OPTIONS["local"] == params | {"bitrate"}


def test_random_frames_never_authenticate(secured):
    """Random frames on the command and authenticator ids (checksums made
    right half the time; 4,000 in the suite, SHIPHIL_FUZZ_SCALE): nothing
    raises, nothing is applied."""
    import random

    from tests.conftest import fuzz_frames

    nodes, codec, clk = secured
    rng = random.Random(20261220)
    n = fuzz_frames(20_000)
    for k in range(n):
        fid = rng.choice((0x100, 0x101, 0x100, 0x101, 0x200))
        data = bytearray(rng.getrandbits(8) for _ in range(8 if rng.random() < 0.9 else rng.randrange(9)))
        if fid == 0x100 and len(data) == 8 and rng.random() < 0.5:
            data[7] = ((sum(data[:7]) + 0x00) & 0xFF) ^ 0xFF
        clk.ms += 1
        assert nodes.handle(can.Message(arbitration_id=fid, data=bytes(data), is_extended_id=False), k * 1e-3) is None
    assert nodes.accepted == 0 and nodes.demands() == (0.0, 0.0) and nodes.rejected_mac > n // 2
    assert len(nodes._unauth) <= 4


def test_a_campaigns_case_files_carry_the_secoc_section(tmp_path):
    """Off (the default) and on, a case file written out loads back the same."""
    from shiphil.campaign import write_case_files

    _key(tmp_path, KEY)
    for extra in ("", '[can.secoc]\nkey_file = "key"\nmac_bits = 32\n'):
        s = load_scenario(_scenario(tmp_path, extra))
        back = load_scenario(write_case_files(s, tmp_path / f"case{len(extra)}"))
        assert back.can == s.can and back.can.secoc.enabled == bool(extra)
