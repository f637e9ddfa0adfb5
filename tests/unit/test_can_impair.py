"""drivers/can_impair.py: the CAN commands through the impairment stage, on a
simulated clock and a bus that only records what reaches it."""

from __future__ import annotations

import can
import pytest

from drivers.can_impair import ImpairedBus, impair_port
from shipbase.clock import SimClock
from shipbase.impair_spec import parse_spec


class RecordingBus:
    def __init__(self) -> None:
        self.sent: list[tuple[float, can.Message]] = []
        self.clock = None
        self.closed = False

    def send(self, msg, timeout=None):
        self.sent.append((self.clock.now(), msg))

    def recv(self, timeout=None):
        return None

    def fileno(self):
        return 42

    def shutdown(self):
        self.closed = True


def _bus(spec: str, speed: float = 1.0):
    clock = SimClock(1000.0)
    raw = RecordingBus()
    raw.clock = clock
    return ImpairedBus(raw, parse_spec(spec), speed, clock=clock.now), raw, clock


def _frame(i: int) -> can.Message:
    data = bytes([i & 0xFF, (i >> 8) & 0xFF, 0, 0, 0, 0, 0, 0xAA])
    return can.Message(arbitration_id=0x100 + (i % 2), data=data, is_extended_id=False)


def _drive(bus, clock, n=2000, period=0.02, poll=0.005):
    """n commands every period, the loop polling every poll s (as the autopilot's _wait does)."""
    for i in range(n):
        bus.send(_frame(i))
        for _ in range(round(period / poll)):
            clock.sleep(poll)
            bus.recv(0.0)


def test_delay_is_released_by_the_polls_in_order_and_ids_kept():
    bus, raw, clock = _bus("delay=20ms")
    _drive(bus, clock, n=200)
    bus.shutdown()  # the last one may still be on its way
    assert len(raw.sent) == 200
    idx = [m.data[0] | m.data[1] << 8 for _, m in raw.sent]
    assert idx == list(range(200))
    assert all(m.arbitration_id == 0x100 + (i % 2) and m.dlc == 8 and not m.is_extended_id
               for i, (_, m) in enumerate(raw.sent))  # fmt: skip
    # sent at 1000 + 0.02 i, leaves at the first poll at or after + 20 ms (polls every 5 ms;
    # the sum of 5 ms steps lands either side of the exact instant by rounding)
    lag = [t - (1000.0 + 0.02 * i) for i, (t, _) in enumerate(raw.sent[:-1])]
    assert min(lag) >= 0.02 - 1e-9 and max(lag) <= 0.025 + 1e-9


def test_loss_and_corruption_of_the_data_field_only():
    bus, raw, clock = _bus("loss=20%,corrupt=10%,seed=3")
    _drive(bus, clock, n=2000)
    c = bus.stage.counters
    assert c.dropped + c.sent == 2000 and 330 < c.dropped < 470  # 400 +- 4.5 sigma (17.9)
    flipped = 0
    for _, m in raw.sent:
        i = m.data[0] | m.data[1] << 8
        ref = _frame(i).data
        bits = sum(bin(a ^ b).count("1") for a, b in zip(m.data, ref))
        assert m.arbitration_id in (0x100, 0x101) and bits <= 1
        flipped += bits
    # a flip of bytes 0-1 (the index) makes the frame look like another; count those as flips too
    assert flipped <= c.corrupted and c.corrupted == pytest.approx(0.1 * c.sent, abs=4.5 * (0.09 * c.sent) ** 0.5)
    assert bus.counts()["can_impair_dropped"] == c.dropped


def test_outage_from_the_first_frame_in_mission_time():
    bus, raw, clock = _bus("outage=1s+0.5s", speed=2.0)  # 0.5 s mission = 0.25 s of wall
    _drive(bus, clock, n=100, period=1 / 64, poll=1 / 256)  # times exact in binary
    got = [m.data[0] for _, m in raw.sent]
    # frame i at wall i/64 = mission i/32: [1, 1.5) s of mission time -> i in 32..47
    assert sorted(set(range(100)) - set(got)) == list(range(32, 48))


def test_shutdown_sends_what_is_on_its_way_and_port_wrapping():
    bus, raw, clock = _bus("delay=200ms")
    bus.send(_frame(1))
    assert raw.sent == []
    bus.shutdown()
    assert len(raw.sent) == 1 and raw.closed

    class Port:
        def __init__(self):
            self.bus = RecordingBus()

    p = Port()
    wrapped = impair_port(p, parse_spec("loss=1%"))
    assert p.bus is wrapped and wrapped.fileno() == 42  # the rest is the wrapped bus's
