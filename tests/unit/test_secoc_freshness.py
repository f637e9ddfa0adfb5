"""SecOC's freshness values survive a restart (drivers/can_secoc.py
FreshnessState, ``[can.secoc] state_file``): frames recorded in one run and
replayed to the nodes of the next are rejected and counted; a restarted
sender never repeats a value; the file is written at most once a second,
mode 600, merged when the sender and the receiver share it. No bus, a
simulated millisecond clock and a simulated monotonic clock."""

from __future__ import annotations

import gc
import json
import os
import stat

import can
import pytest

from drivers.can_codec import CommandCodec, Mode
from drivers.can_secoc import PERSIST_EVERY_S, AuthCodec, FreshnessState, Secoc, state_path
from plant_emulator.can_nodes import DbcNodes
from shipbase.config import ConfigError, SecocConfig, load_scenario
from shipbase.errors import UsageError
from tests.conftest import scenario_path

KEY = bytes(range(40, 72))
T0_MS = 1_800_000_000_000


class Clock:
    """Both clocks a Secoc reads: ``ms`` (its wall clock) and ``mono`` (s, the state file's pacing)."""

    def __init__(self) -> None:
        self.ms = T0_MS
        self.mono = 0.0

    def __call__(self) -> int:
        return self.ms

    def monotonic(self) -> float:
        return self.mono


def secoc(clk: Clock, state=None) -> Secoc:
    return Secoc(KEY, clock_ms=clk, state_file=state, monotonic=clk.monotonic)


def nodes_with(rx: Secoc) -> DbcNodes:
    s = load_scenario(scenario_path("can_line"))
    cfg = s.can.model_copy(update={"secoc": SecocConfig(key_file="unused")})
    codec = CommandCodec()
    codec.auth = AuthCodec(rx)
    return DbcNodes(cfg, codec, s.vessel)


def sender_with(tx: Secoc) -> CommandCodec:
    codec = CommandCodec()
    codec.auth = AuthCodec(tx)
    return codec


def msg(fid_data):
    return can.Message(arbitration_id=fid_data[0], data=fid_data[1], is_extended_id=False)


def genuine(codec, k):
    cmd = codec.encode_command(1e5, 0.1, Mode.ACTIVE, 20 * k, k % 16)
    return msg(cmd), msg(codec.auth.encode(*cmd))


def run1(clk, state, n=50):
    """A run: n commands sent, each accepted by the nodes; the pairs as recorded on the bus."""
    tx, rx = secoc(clk, state), secoc(clk, state)
    codec, nodes = sender_with(tx), nodes_with(rx)
    recorded = []
    for k in range(1, n + 1):
        clk.ms += 20
        clk.mono += 0.02
        pair = genuine(codec, k)
        recorded.append(pair)
        for m in pair:
            nodes.handle(m, 0.02 * k)
    assert nodes.accepted == n and nodes.rejected_freshness == nodes.rejected_mac == 0
    tx.close()
    rx.close()
    return recorded, tx, rx


def replay(nodes, recorded, t0=100.0):
    for i, (cmd, auth) in enumerate(recorded):
        nodes.handle(cmd, t0 + 0.02 * i)
        nodes.handle(auth, t0 + 0.02 * i)


def test_run1_frames_replayed_to_the_nodes_of_run2_are_rejected_and_counted(tmp_path):
    clk = Clock()
    state = tmp_path / "can.key.secoc.state"
    recorded, _, _ = run1(clk, state)
    assert stat.S_IMODE(os.stat(state).st_mode) == 0o600
    clk.ms += 5_000  # restarted 5 s later: well inside the receiver's clock window (32.8 s)
    clk.mono += 5.0
    nodes = nodes_with(secoc(clk, state))
    replay(nodes, recorded)
    assert nodes.accepted == 0 and nodes.rejected_freshness == len(recorded) == 50
    assert any("SecOC freshness check failed" in e[1] for e in nodes.events)
    # and the restarted sender is taken at once
    codec = sender_with(secoc(clk, state))
    for m in genuine(codec, 60):
        got = nodes.handle(m, 200.0)
    assert got is not None and nodes.accepted == 1


def test_without_the_state_file_the_same_replay_passes(tmp_path):
    """The control: a receiver that forgot its last values takes the recorded frames."""
    clk = Clock()
    recorded, _, _ = run1(clk, None)
    clk.ms += 5_000
    nodes = nodes_with(secoc(clk, None))
    replay(nodes, recorded)
    assert nodes.accepted == len(recorded) and nodes.rejected_freshness == 0


def test_a_restarted_sender_never_repeats_a_value(tmp_path):
    """Lockstep sends faster than 1,000 frames/s: the freshness runs ahead of the
    clock, and a restarted sender that forgot it would repeat values."""
    clk = Clock()
    state = tmp_path / "st"
    tx = secoc(clk, state)
    sent = [tx.next_freshness(0x100) for _ in range(2000)]  # within one millisecond of the clock
    assert sent[-1] == T0_MS + 1999
    tx.close()
    clk.ms += 500  # half a second later, still behind what was sent
    assert secoc(clk, state).next_freshness(0x100) == sent[-1] + 1
    assert secoc(clk, None).next_freshness(0x100) <= sent[-1]  # the control: it would repeat one


def test_written_at_most_once_a_second_and_at_close(tmp_path, monkeypatch):
    clk = Clock()
    state = tmp_path / "st"
    writes = []
    real = os.replace
    monkeypatch.setattr(os, "replace", lambda a, b: (writes.append(clk.mono), real(a, b)))
    tx = secoc(clk, state)
    for _ in range(500):  # 10 s of frames at 50 Hz
        tx.next_freshness(0x100)
        clk.ms += 20
        clk.mono += 0.02
    assert 9 <= len(writes) <= 11
    assert all(b - a >= PERSIST_EVERY_S - 1e-9 for a, b in zip(writes, writes[1:]))
    last = tx.next_freshness(0x100)
    tx.close()
    assert json.loads(state.read_text())["tx"] == {str(0x100): last}
    n = len(writes)
    tx.close()  # nothing changed: not written again
    assert len(writes) == n


def test_the_sender_and_the_receiver_share_one_file(tmp_path):
    """Each side's values kept: a write takes the larger of each value here and in the file."""
    clk = Clock()
    state = tmp_path / "st"
    tx, rx = secoc(clk, state), secoc(clk, state)  # the autopilot's and the emulator's, both loaded empty
    codec, nodes = sender_with(tx), nodes_with(rx)
    for k in range(1, 4):
        clk.ms += 20
        for m in genuine(codec, k):
            nodes.handle(m, 0.02 * k)
    tx.close()
    rx.close()  # rx's own tx is empty, tx's rx is empty: neither erases the other
    d = json.loads(state.read_text())
    assert d["tx"] == {str(0x100): tx.next_freshness(0x100) - 1} and d["rx"] == {str(0x100): rx.last_accepted(0x100)}
    assert d["rx"][str(0x100)] == d["tx"][str(0x100)]


def test_written_at_exit_without_close(tmp_path):
    clk = Clock()
    state = tmp_path / "st"
    tx = secoc(clk, state)
    tx.next_freshness(0x100)  # the first value is written at once
    clk.mono += 0.1
    last = tx.next_freshness(0x100)  # within the second: not yet written
    assert json.loads(state.read_text())["tx"][str(0x100)] == last - 1
    del tx
    gc.collect()  # the finalizer writes it (as it does at the interpreter's exit)
    assert json.loads(state.read_text())["tx"][str(0x100)] == last


@pytest.mark.parametrize("content", ['{"tx": 3}', "not json", '{"tx": {"256": -1}, "rx": {}}', '{"rx": {}}'])
def test_a_state_file_that_is_not_ours_is_one_line(tmp_path, content):
    state = tmp_path / "st"
    state.write_text(content)
    with pytest.raises(UsageError) as e:
        secoc(Clock(), state)
    msg = str(e.value)
    assert msg.startswith(f"{state}: SecOC state file is not shiphil's") and "\n" not in msg


def test_a_state_file_that_cannot_be_written_is_one_line(tmp_path):
    with pytest.raises(UsageError, match="SecOC state file cannot be written.*missing or not writable"):
        FreshnessState(tmp_path / "no" / "such" / "dir" / "st")


# ------------------------------------------------------------------ the config


def _scenario(tmp_path, extra: str) -> str:
    text = scenario_path("can_line").read_text()
    vessels = scenario_path("can_line").parent.parent / "vessels"
    text = text.replace('vessel = "../vessels/', f'vessel = "{vessels}/') + "\n" + extra
    d = tmp_path / "scen"
    d.mkdir(exist_ok=True)
    p = d / "secoc.toml"
    p.write_text(text)
    return str(p)


def _key(path, mode=0o600):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(KEY)
    os.chmod(path, mode)


def test_state_file_from_the_config_beside_the_key_by_default(tmp_path, monkeypatch):
    from shiphil.can_setup import check_can

    _key(tmp_path / "scen" / "keys" / "can.key")
    monkeypatch.chdir(tmp_path)  # relative paths are from the scenario's directory, not here
    p = _scenario(tmp_path, '[can.secoc]\nkey_file = "keys/can.key"\n')
    codec = check_can(load_scenario(p), p)
    assert codec.auth.secoc.state.path == tmp_path / "scen" / "keys" / "can.key.secoc.state"
    assert state_path(tmp_path / "k") == tmp_path / "k.secoc.state"
    p = _scenario(tmp_path, '[can.secoc]\nkey_file = "keys/can.key"\nstate_file = "run/fresh.json"\n')
    (tmp_path / "scen" / "run").mkdir()
    sc = load_scenario(p)
    assert sc.can.secoc.state_file == str(tmp_path / "scen" / "run" / "fresh.json")
    assert check_can(sc, p).auth.secoc.state.path == tmp_path / "scen" / "run" / "fresh.json"
    (tmp_path / "scen" / "run" / "fresh.json").write_text("{}")
    with pytest.raises(ConfigError) as e:
        check_can(sc, p)
    assert str(e.value).startswith(f"{p}: can.secoc.state_file: {tmp_path / 'scen' / 'run' / 'fresh.json'}: ")
