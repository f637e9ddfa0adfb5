"""The CAN frame log (drivers/can_link.py): one clock per log, and python-can's
own tools read and replay every format we write.

In process: a scripted bus delivers frames stamped by other clocks (as the
local bus delivers them: the sending process's ``time.time()`` at sending,
which may be before our own last frame), the port logs what it sends and
receives, and ``can.player`` (its ``main``, run in a thread on a python-can
virtual channel) replays the log.
"""

from __future__ import annotations

import random
import sys
import threading
import time

import can
import can.player
import pytest

from drivers.can_link import CanPort

FORMATS = [".asc", ".blf", ".log", ".csv"]


def _channel() -> str:
    return f"test-can-log-{random.randrange(1 << 30)}"


class ScriptedBus(can.BusABC):
    """Delivers the frames put in ``inbox`` with the stamps they carry."""

    def __init__(self, channel="scripted", **kwargs):
        self.inbox: list[can.Message] = []
        self.sent: list[can.Message] = []
        super().__init__(channel=channel, **kwargs)

    def send(self, msg, timeout=None):
        self.sent.append(msg)

    def _recv_internal(self, timeout):
        return (self.inbox.pop(0) if self.inbox else None), False


def _write_log(path) -> list[tuple[int, bytes]]:
    """Sends and receives interleaved, the received ones stamped by other clocks
    (before our last frame, far in the future, zero, before the log began);
    the frames in the order the port handled them."""
    bus = ScriptedBus()
    port = CanPort(bus, "scripted", path)
    order = []
    try:
        for k, foreign_ts in enumerate([time.time() - 0.001, 2e9, 0.0, time.time() - 3600.0]):
            port.send(0x100 + k, bytes([k]))
            order.append((0x100 + k, bytes([k])))
            bus.inbox.append(can.Message(arbitration_id=0x200 + k, data=bytes([k, k]), is_extended_id=False,
                                         timestamp=foreign_ts))
            (got,) = port.receive(0.0)
            order.append((got.arbitration_id, bytes(got.data)))
    finally:
        port.close()
    return order


@pytest.mark.parametrize("suffix", FORMATS)
def test_one_clock_per_log_whatever_the_senders_stamped(tmp_path, suffix):
    path = tmp_path / f"frames{suffix}"
    t0 = time.time()
    order = _write_log(path)
    elapsed = time.time() - t0
    frames = list(can.LogReader(str(path)))
    assert [(m.arbitration_id, bytes(m.data)) for m in frames] == order
    ts = [m.timestamp for m in frames]
    assert all(b >= a for a, b in zip(ts, ts[1:])), ts  # never backwards
    if suffix == ".asc":  # seconds since the port opened (the run's start)
        assert 0.0 <= ts[0] and ts[-1] <= elapsed + 1e-3
    else:  # epoch seconds of this process's clock, within the run
        assert t0 - 1e-3 <= ts[0] and ts[-1] <= t0 + elapsed + 1e-3


def _replay(path, channel: str, timeout_s: float = 10.0) -> tuple[list[can.Message], float]:
    """python-can's player replays ``path`` onto the virtual ``channel``; what a
    bus there received, and how long the replay took."""
    rx = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    argv = sys.argv
    sys.argv = ["can.player", "-i", "virtual", "-c", channel, str(path)]
    errors: list[BaseException] = []

    def play():
        try:
            can.player.main()
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            errors.append(exc)

    th = threading.Thread(target=play, daemon=True)
    start = time.monotonic()
    th.start()
    try:
        th.join(timeout_s)
    finally:
        sys.argv = argv
    took = time.monotonic() - start
    got = []
    while (m := rx.recv(0.0)) is not None:
        got.append(m)
    rx.shutdown()
    assert not th.is_alive(), f"can.player still replaying {path} after {timeout_s} s (stalled)"
    assert not errors, errors
    return got, took


@pytest.mark.parametrize("suffix", FORMATS)
def test_can_player_replays_every_log_we_write(tmp_path, suffix):
    path = tmp_path / f"frames{suffix}"
    order = _write_log(path)
    got, took = _replay(path, _channel())
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == order
    assert took < 5.0  # the log spans milliseconds: a backward or absolute stamp would sleep for it
