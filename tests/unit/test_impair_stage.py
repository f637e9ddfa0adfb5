"""drivers/impair.py: the seeded impairment stage on a simulated clock, and its spec parser.

Rates are checked against binomial tolerances: for n datagrams at probability
p the count is within 4.5 standard deviations of n p (a false failure about
once in 150 000 seeds; the seeds here are fixed, so a pass repeats).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.impair import DOWN, REORDER_HOLD_S, UP, ImpairSpec, ImpairSpecError, ImpairStage, parse_spec
from drivers.mav import mavlink2, new_mav, pack
from drivers.mavlink_codec import parse_stream

TS = 0.02  # 50 Hz datagrams


def _run(spec, n=20_000, dt=TS, stream=DOWN, payload=None):
    """Push n numbered datagrams every dt, draining at each push and at the end:
    (list of (t_out, index), stage)."""
    st = ImpairStage(spec, stream=stream)
    out = []
    for i in range(n):
        t = i * dt
        st.push(t, payload(i) if payload else i.to_bytes(4, "big"))
        out += [(t, d) for d in st.due(t)]
    t = n * dt
    while st.next_due() is not None:
        t = max(t, st.next_due())
        out += [(t, d) for d in st.due(t)]
    return out, st


def _idx(out):
    return [int.from_bytes(d[:4], "big") for _, d in out]


def _binomial_ok(k, n, p):
    return abs(k - n * p) <= 4.5 * math.sqrt(n * p * (1 - p)) + 1


# ------------------------------------------------------------------ parser
def test_parse_full_spec_and_canonical_text_round_trip():
    sp = parse_spec("loss=5%,delay=20ms,jitter=10ms,dup=1%,reorder=1%,corrupt=0.1%,outage=35s+2s")
    assert sp == ImpairSpec(loss=0.05, delay_s=0.02, jitter_s=0.01, dup=0.01, reorder=0.01, corrupt=0.001,
                            outages=((35.0, 2.0),))  # fmt: skip
    assert parse_spec(sp.text()) == sp
    assert sp.active and not parse_spec("").active and not parse_spec("dir=up,seed=3").active


def test_parse_several_outages_direction_seed():
    a = parse_spec("outage=80s+0.3s;35s+2s,dir=up,seed=7")
    b = parse_spec("outage=35s+2s, outage=80s+300ms, dir=up, seed=7")
    assert a == b
    assert a.outages == ((35.0, 2.0), (80.0, 0.3)) and a.direction == "up" and a.seed == 7
    assert a.applies(UP) and not a.applies(DOWN)
    assert parse_spec("loss=1%", direction="down", seed=4).seed == 4  # the table's defaults


@pytest.mark.parametrize(
    "text, message",
    [
        ("loss=5", "impair 'loss=5': expected a percentage like 5%"),
        ("loss=150%", "impair 'loss=150%': 150% is out of range (0-100%)"),
        ("dup=-1%", "impair 'dup=-1%': expected a percentage like 5%"),
        ("delay=20", "impair 'delay=20': expected a duration like 20ms or 0.1s"),
        ("delay=20s", "impair 'delay=20s': 20s is out of range (0 to 10 s)"),
        ("jitter=-5ms", "impair 'jitter=-5ms': expected a duration like 20ms or 0.1s"),
        ("outage=35s", "impair 'outage=35s': expected START+LENGTH in seconds like 35s+2s"),
        ("outage=35s+0s", "impair 'outage=35s+0s': 35s+0s: start must be >= 0 and length > 0"),
        ("dir=sideways", "impair 'dir=sideways': expected dir=both, dir=up"),
        ("seed=x", "impair 'seed=x': expected a whole number >= 0"),
        ("los=5%", "impair 'los=5%': unknown impairment 'los'"),
        ("loss", "impair 'loss': expected loss=VALUE"),
        ("loss=1%,loss=2%", "impair 'loss=2%': loss given twice"),
    ],
)
def test_parse_errors_name_the_item(text, message):
    with pytest.raises(ImpairSpecError) as exc:
        parse_spec(text)
    assert str(exc.value).startswith(message), str(exc.value)
    assert "\n" not in str(exc.value)


# ------------------------------------------------------------------ rates
@pytest.mark.parametrize("p", [0.01, 0.05, 0.20])
def test_loss_rate_within_binomial_tolerance(p):
    n = 20_000
    out, st = _run(ImpairSpec(loss=p, seed=11), n)
    c = st.counters
    assert c.dropped == n - len(out) and c.sent == len(out) and c.pushed == n
    assert _binomial_ok(c.dropped, n, p), (c.dropped, n * p)
    assert _idx(out) == sorted(_idx(out))  # loss alone keeps order


def test_duplicates_follow_their_original_and_rate():
    n = 20_000
    out, st = _run(ImpairSpec(dup=0.01, seed=2), n)
    idx = _idx(out)
    assert len(idx) == n + st.counters.duplicated
    assert _binomial_ok(st.counters.duplicated, n, 0.01)
    assert idx == sorted(idx) and sorted(set(idx)) == list(range(n))  # every one, copies adjacent


def test_corruption_flips_exactly_one_bit_at_the_rate():
    n = 20_000
    out, st = _run(ImpairSpec(corrupt=0.01, seed=5), n, payload=lambda i: i.to_bytes(4, "big") + bytes(12))
    assert _binomial_ok(st.counters.corrupted, n, 0.01)
    flipped = 0
    for i, (_, d) in enumerate(out):
        ref = i.to_bytes(4, "big") + bytes(12)
        bits = sum(bin(a ^ b).count("1") for a, b in zip(d, ref))
        assert bits in (0, 1)
        flipped += bits
    assert flipped == st.counters.corrupted


def test_corrupted_mavlink_frames_never_decode():
    """A flipped bit anywhere in a MAVLink 2 frame: the CRC (or the framing) rejects it."""
    mav = new_mav(1, 1)
    frame = pack(mav, mavlink2.MAVLink_attitude_message(1234, 0.1, -0.2, 0.3, 0.01, 0.02, 0.03))
    st = ImpairStage(ImpairSpec(corrupt=1.0, seed=9))
    bad = 0
    for k in range(500):
        st.push(k * TS, frame)
        for d in st.due(k * TS):
            assert d != frame
            msgs, n_bad = parse_stream(new_mav(245, 191), d)
            assert msgs == []
            bad += n_bad
    assert st.counters.corrupted == 500
    assert bad >= 450  # the rest: a flipped length or magic byte leaves an incomplete frame, also not decoded


# ------------------------------------------------------------------ delay and order
def test_constant_delay_is_exact_and_keeps_order():
    out, st = _run(ImpairSpec(delay_s=0.1), 1000, dt=0.01)
    # drained at each push: a datagram pushed at t leaves at the first push at or after t + 0.1
    assert _idx(out) == list(range(1000))
    assert st.counters.delay_mean_s == pytest.approx(0.1, abs=1e-12)
    st2 = ImpairStage(ImpairSpec(delay_s=0.1))
    st2.push(1.0, b"a")
    assert st2.next_due() == pytest.approx(1.1) and st2.due(1.0999) == [] and st2.due(1.1) == [b"a"]


def test_jitter_keeps_order_by_default_and_delay_mean():
    n = 10_000
    sp = ImpairSpec(delay_s=0.02, jitter_s=0.01, seed=3)
    st = ImpairStage(sp)
    leave = []
    for i in range(n):
        st.push(i * TS, i.to_bytes(4, "big"))
        while st.next_due() is not None and st.next_due() <= (i + 1) * TS:
            t = st.next_due()
            leave += [(t, int.from_bytes(d, "big")) for d in st.due(t)]
    idx = [k for _, k in leave]
    assert idx == sorted(idx)
    d = np.array([t - k * TS for t, k in leave])
    assert d.min() >= 0.01 - 1e-12 and d.max() <= 0.03 + 1e-12
    # U(10, 30) ms with spacing 20 ms >= the jitter range: FIFO rarely binds; the mean is 20 ms
    assert d.mean() == pytest.approx(0.02, abs=0.01 / math.sqrt(3 * n) * 4.5 + 1e-4)


def test_jitter_with_reorder_may_reorder_like_netem():
    sp = ImpairSpec(delay_s=0.05, jitter_s=0.05, reorder=1e-9, seed=3)  # reorder given: order not kept
    out, _ = _run(sp, 2000, dt=0.005)
    idx = _idx(out)
    assert sorted(idx) == list(range(2000)) and idx != sorted(idx)


def test_reorder_swaps_neighbours_at_the_rate():
    n = 20_000
    out, st = _run(ImpairSpec(reorder=0.01, seed=4), n)
    idx = _idx(out)
    assert sorted(idx) == list(range(n))
    swaps = [k for k in range(n - 1) if idx[k] > idx[k + 1]]
    assert all(idx[k] == idx[k + 1] + 1 for k in swaps)  # only neighbours swapped
    assert len(swaps) == st.counters.reordered
    assert _binomial_ok(st.counters.reordered, n, 0.01 * 0.99)  # a held one is never held again


def test_a_held_datagram_leaves_after_the_hold_when_nothing_follows():
    st = ImpairStage(ImpairSpec(reorder=1.0))
    st.push(0.0, b"x")
    assert st.due(0.0) == [] and st.next_due() == pytest.approx(REORDER_HOLD_S)
    assert st.due(REORDER_HOLD_S - 1e-9) == [] and st.due(REORDER_HOLD_S) == [b"x"]
    assert st.next_due() is None and st.pending() == 0


# ------------------------------------------------------------------ outages
def test_outage_windows_are_exact_from_the_first_push():
    # times exact in binary (1/64 s steps): the window edges are exact, start in, end out
    sp = parse_spec("outage=1s+0.25s;2s+0.5s")
    st = ImpairStage(sp)
    t0, dt = 100.0, 1 / 64  # origin: the first push
    passed = []
    for i in range(256):
        st.push(t0 + i * dt, i.to_bytes(2, "big"))
        passed += [int.from_bytes(d, "big") for d in st.due(t0 + i * dt)]
    lost = sorted(set(range(256)) - set(passed))
    assert lost == list(range(64, 80)) + list(range(128, 160))  # [1, 1.25) and [2, 2.5) s
    assert st.counters.outage_dropped == 16 + 32 and st.counters.sent == 256 - 48


def test_explicit_origin():
    st = ImpairStage(parse_spec("outage=0s+1s"), origin_s=5.0)
    st.push(5.5, b"a")
    st.push(6.0, b"b")
    assert st.due(6.0) == [b"b"]


# ------------------------------------------------------------------ determinism and directions
def test_same_seed_same_output_bit_for_bit_and_different_seed_differs():
    sp = parse_spec("loss=5%,delay=20ms,jitter=10ms,dup=1%,reorder=1%,corrupt=1%,outage=10s+2s")
    a, sa = _run(sp, 5000, payload=lambda i: i.to_bytes(4, "big") + bytes(8))
    b, sb = _run(sp, 5000, payload=lambda i: i.to_bytes(4, "big") + bytes(8))
    c, _ = _run(ImpairSpec(**{**sp.__dict__, "seed": 1}), 5000, payload=lambda i: i.to_bytes(4, "big") + bytes(8))
    assert a == b and sa.counters == sb.counters
    assert a != c


def test_directions_are_independent_streams_and_dir_passes_the_other_through():
    sp = parse_spec("loss=20%,seed=3")
    down, _ = _run(sp, 2000, stream=DOWN)
    up, _ = _run(sp, 2000, stream=UP)
    assert _idx(down) != _idx(up)
    only_up = parse_spec("loss=20%,dir=up")
    passed, st = _run(only_up, 2000, stream=DOWN)
    assert _idx(passed) == list(range(2000)) and st.counters.dropped == 0


def test_a_clean_stage_passes_everything_at_once():
    out, st = _run(ImpairSpec(), 100)
    assert [t for t, _ in out] == [i * TS for i in range(100)] and st.counters.delay_max_s == 0.0
