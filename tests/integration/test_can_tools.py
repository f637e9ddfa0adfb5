"""python-can's own tools on shiphil's local bus and on shiphil's logs.

The local bus is the python-can interface ``shiphil-local`` (the
``can.interface`` entry point in pyproject.toml), so ``python -m can.logger``
and ``python -m can.player`` open it, as subprocesses, next to a bus this
process uses. The entry point is seen once shiphil is installed
(``pip install -e .``); in an environment whose install predates it, the test
makes pyproject.toml's entry points visible to the tools through a minimal
distribution on their PYTHONPATH (tests/integration/test_packaging.py checks
the real install from the wheel).
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
import tomllib
from importlib.metadata import entry_points
from pathlib import Path

import can
import pytest

from drivers.can_link import CanPort
from drivers.can_local import INTERFACE, LocalCanBus
from shipbase.config import load_scenario
from shiphil.bridge import run_bridge, summarise
from tests.conftest import scenario_path, terminal_popen

ROOT = Path(__file__).resolve().parents[2]
DECLARED = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]["can.interface"]


def _channel(tag: str) -> str:
    return f"tools-{tag}-{os.getpid()}-{random.randrange(1 << 30)}"


@pytest.fixture(scope="module")
def tool_env(tmp_path_factory):
    """The environment python-can's tools run in: this tree first on the path,
    and the can.interface entry point registered."""
    assert DECLARED == {INTERFACE: "drivers.can_local:LocalCanBus"}
    path = [str(ROOT)]
    if not any(ep.name == INTERFACE for ep in entry_points(group="can.interface")):
        dist = tmp_path_factory.mktemp("entry-points") / "shiphil_can_interface-0.0.dist-info"
        dist.mkdir()
        (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: shiphil-can-interface\nVersion: 0.0\n")
        (dist / "entry_points.txt").write_text(
            "[can.interface]\n" + "".join(f"{k} = {v}\n" for k, v in DECLARED.items()))
        path.insert(0, str(dist.parent))
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(path + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    for k in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_CONFIG", "CAN_BITRATE"):
        env.pop(k, None)
    return env


def _wait_for_peer(bus: LocalCanBus, proc: subprocess.Popen, timeout_s: float = 20.0) -> None:
    end = time.monotonic() + timeout_s
    while not bus._peers():
        if proc.poll() is not None:
            raise AssertionError(f"the tool exited {proc.returncode}: {proc.stderr.read()}")
        assert time.monotonic() < end, "the tool never opened the bus"
        time.sleep(0.02)


def _queue_limit() -> int:
    try:
        return int(Path("/proc/sys/net/unix/max_dgram_qlen").read_text())
    except (OSError, ValueError):
        return 512


def _monotone(ts: list[float]) -> bool:
    return all(b >= a for a, b in zip(ts, ts[1:]))


def test_can_logger_records_a_bus_our_process_sends_on(tool_env, tmp_path):
    ch, out = _channel("logger"), tmp_path / "logger.asc"
    bus = LocalCanBus(ch)
    proc = terminal_popen([sys.executable, "-m", "can.logger", "-i", INTERFACE, "-c", ch, "-f", str(out)],
                          env=tool_env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_peer(bus, proc)
        sent = [can.Message(arbitration_id=(0x1ABC0000 + k) if k % 3 else 0x100 + k, is_extended_id=bool(k % 3),
                            data=bytes([k]) * (k % 9)) for k in range(60)]
        for m in sent:
            bus.send(m)
        # Unix datagrams back-pressure the sender: once this many more frames are
        # queued, the logger has taken (and written) every one above
        for _ in range(2 * _queue_limit() + 2):
            bus.send(can.Message(arbitration_id=0x7FF, is_extended_id=False))
        proc.send_signal(signal.SIGINT)  # can.logger stops on Ctrl-C and closes its file
        _, err = proc.communicate(timeout=60)  # a loaded machine: the logger writes its file first
    finally:
        proc.kill()
        bus.shutdown()
    got = list(can.LogReader(str(out)))
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got[:len(sent)]] == \
        [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in sent], err
    assert all(m.arbitration_id == 0x7FF for m in got[len(sent):])
    assert _monotone([m.timestamp for m in got])


def _replay(tool_env, log: Path, cwd: Path, timeout_s: float = 60.0) -> tuple[list[can.Message], float]:
    """``python -m can.player`` replays ``log`` onto a local channel; what a bus
    of this process read there, and how long the player ran."""
    ch = _channel("player")
    bus = LocalCanBus(ch)
    got: list[can.Message] = []
    start = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "can.player", "-i", INTERFACE, "-c", ch, str(log)],
                            env=tool_env, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        while True:
            m = bus.recv(0.05)
            if m is not None:
                got.append(m)
                continue
            if proc.poll() is not None:
                break
            assert time.monotonic() - start < timeout_s, f"can.player still replaying {log} (stalled)"
        took = time.monotonic() - start
        assert proc.returncode == 0, proc.stderr.read()
    finally:
        proc.kill()
        bus.shutdown()
    return got, took


def test_can_player_replays_onto_the_local_bus(tool_env, tmp_path):
    ch, log = _channel("log"), tmp_path / "ours.asc"
    peer = LocalCanBus(ch)
    port = CanPort(LocalCanBus(ch), "local", log)
    try:
        for k in range(40):
            port.send(0x300 + k, bytes([k, 1]))
            peer.send(can.Message(arbitration_id=0x18000000 + k, data=bytes([k])))
            assert len(port.receive(1.0)) == 1
    finally:
        port.close()
        peer.shutdown()
    logged = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(log))]
    assert len(logged) == 80
    got, _ = _replay(tool_env, log, tmp_path)
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == logged


def test_a_real_run_in_ardupilots_convention_logs_and_replays(tool_env, tmp_path):
    """A short lockstep run with [can.dronecan] as ArduPilot drives DroneCAN
    servos (steering SERVO1, throttle SERVO3: actuator ids 1 and 3, UNITLESS):
    both processes follow it (one ArrayCommand a step carries both, no
    RawCommand, nothing ignored or rejected); the autopilot's .asc has one
    clock (seconds since its start, never backwards, within the run) and
    can.player replays every frame in order in about the run's time."""
    from dronecan import transport

    from drivers import dronecan_codec as dc

    base = scenario_path("can_line_dronecan")
    text = base.read_text().replace('vessel = "../vessels/do_monohull.toml"',
                                    f'vessel = {str(ROOT / "configs/vessels/do_monohull.toml")!r}')
    path = tmp_path / "ardupilot.toml"
    path.write_text(text + '\n[can.dronecan]\ncommand_type = "unitless"\nrudder_actuator_id = 1\n'
                    'thrust_via = "actuator"\nthrust_actuator_id = 3\n')
    s = load_scenario(path, duration_s=2.0)
    log = tmp_path / "run.asc"
    t0 = time.monotonic()
    run = run_bridge(path, s, "lockstep", "nftsmc", sensors="none", duration_s=2.0, link="can", can_log=log)
    wall = time.monotonic() - t0
    n = int(2.0 * s.control_rate_hz)
    c = summarise(run, s, "nftsmc", "lockstep")["can"]
    assert c["tx_commands"] == n + 3 and c["node_accepted"] >= n
    assert c["rejected"] == 0 and c["node_faults"] == 0 and c["node_ignored_commands"] == 0

    frames = list(can.LogReader(str(log)))
    tx = [m for m in frames if not m.is_rx]
    arrays = [m for m in tx if (m.arbitration_id >> 8) & 0xFFFF == dc.DTID_ARRAY_COMMAND]
    assert not [m for m in tx if (m.arbitration_id >> 8) & 0xFFFF == dc.DTID_RAW_COMMAND]
    assert len(arrays) == 2 * (n + 3)  # two commands: a 2-frame transfer a step
    t = transport.Transfer()
    t.from_frames([transport.Frame(m.arbitration_id, bytes(m.data)) for m in arrays[:2]])
    assert [(e.actuator_id, e.command_type) for e in t.payload.commands] == \
        [(1, dc.COMMAND_TYPE_UNITLESS), (3, dc.COMMAND_TYPE_UNITLESS)]
    assert all(abs(float(e.command_value)) <= 1.0 for e in t.payload.commands)

    ts = [m.timestamp for m in frames]
    assert len([m for m in frames if m.is_rx]) >= 2 * (n - 5)  # actuator.Status and esc.Status a step
    assert _monotone(ts) and 0.0 <= ts[0] and ts[-1] <= wall, (ts[0], ts[-1], wall)
    got, took = _replay(tool_env, log, tmp_path)
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(m.arbitration_id, bytes(m.data)) for m in frames]
    assert took < ts[-1] + 10.0  # real time, plus the player's start (no stall on a gap)
