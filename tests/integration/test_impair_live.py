"""The impairment proxy on real sockets (127.0.0.1): in-process forwarding, and
two short realtime runs of both processes through it (run concurrently, about
15 s of wall for the module):

* loss 20 % and an outage of 2 s at mission time 2 s (longer than
  hil.stale_s = 0.5 s): failsafe fires and recovers; the summary's ``impair``
  counts and the recording's ``/link/impair/*`` say what was done;
* loss 5 %: never 0.5 s without a sample, failsafe does not fire.

The stage's rates, order and windows are unit tests (tests/unit/test_impair_stage.py).
"""

from __future__ import annotations

import socket
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from shipbase.config import load_scenario
from shipbase.impair_spec import parse_spec
from shiphil.bridge import free_udp_port, run_bridge, summarise
from shiphil.impair_proxy import Proxy

from conftest import scenario_path, verify_rrd

DURATION_S = 6.0
OUTAGE = (2.0, 2.0)
LAG_S = 0.5  # the autopilot's mission time behind the proxy's clock, at most (start-up under load)


def read_scalars(path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """entity -> (sim_time s, value) of every Scalars column, via rerun.chunk."""
    import rerun.chunk as rc

    out: dict = {}
    for ch in rc.RrdReader(str(path)).stream().to_chunks():
        if ch.is_static:
            continue
        b = ch.to_record_batch()
        if "Scalars:scalars" not in b.schema.names or "sim_time" not in b.schema.names:
            continue
        t = b.column("sim_time").cast("int64").to_numpy() / 1e9
        v = np.array([x[0] for x in b.column("Scalars:scalars").to_pylist()], dtype=np.float64)
        ts, vs = out.get(str(ch.entity_path), (np.empty(0), np.empty(0)))
        out[str(ch.entity_path)] = (np.concatenate([ts, t]), np.concatenate([vs, v]))
    return {k: (t[np.argsort(t, kind="stable")], v[np.argsort(t, kind="stable")]) for k, (t, v) in out.items()}


def test_proxy_forwards_both_ways_and_impairs_one_direction():
    ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap.bind(("127.0.0.1", 0))
    vessel = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vessel.bind(("127.0.0.1", 0))
    for s in (ap, vessel):
        s.settimeout(1.0)
    listen = free_udp_port()
    p = Proxy(listen, ap.getsockname()[1], parse_spec("loss=100%,dir=up"))
    try:
        vessel.sendto(b"state-1", ("127.0.0.1", listen))
        got = None
        for _ in range(50):
            p.step()
            try:
                ap.settimeout(0.01)
                got, proxy_addr = ap.recvfrom(100)
                break
            except TimeoutError:
                continue
        assert got == b"state-1"  # down: clean (dir=up)
        ap.sendto(b"cmd-1", proxy_addr)
        for _ in range(10):
            p.step()
        assert p.stages["up"].counters.dropped == 1 and p.stages["up"].counters.sent == 0
        assert p.stages["down"].counters.sent == 1
        assert p.vessel_addr == vessel.getsockname()
    finally:
        p.close()
        ap.close()
        vessel.close()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    path = scenario_path("paper_line")
    sc = load_scenario(path)
    tmp = tmp_path_factory.mktemp("impair")
    cases = {
        "outage": (f"loss=20%,outage={OUTAGE[0]:g}s+{OUTAGE[1]:g}s,seed=1", tmp / "outage.rrd"),
        "loss5": ("loss=5%,seed=1", None),
    }

    def one(spec, rrd):
        run = run_bridge(str(path), sc, "realtime", "nftsmc", sensors="none", duration_s=DURATION_S, rrd=rrd,
                         impair=spec)  # fmt: skip
        return run, summarise(run, sc, "nftsmc", "realtime")

    with ThreadPoolExecutor(len(cases)) as ex:
        futs = {k: ex.submit(one, *v) for k, v in cases.items()}
        return {k: f.result() for k, f in futs.items()}


def test_outage_longer_than_stale_fires_failsafe_and_recovers(runs):
    run, summ = runs["outage"]
    ln, imp = summ["link"], summ["impair"]
    assert ln["failsafe_events"] >= 1 and ln["recoveries"] >= 1
    assert imp["spec"] == "loss=20%,outage=2s+2s,dir=both,seed=1" and imp["time_zero"] == "first vessel datagram"
    for d in ("down", "up"):
        c = imp[d]
        assert c["pushed"] == c["sent"] + c["dropped"] + c["outage_dropped"]  # no dup, no hold
        # the window is 2 s of ~50 datagrams/s down (state) and ~50/s up (commands, until failsafe holds them)
        assert c["outage_dropped"] >= (60 if d == "down" else 1), (d, c)
        p = c["dropped"] / (c["pushed"] - c["outage_dropped"])
        assert abs(p - 0.20) < 0.08, (d, c)  # 4.5 sigma of a binomial over >= 150 datagrams
    # the failsafe is on from stale_s (0.5 s) into the outage to its end (autopilot rows). The
    # autopilot's mission time starts at its first state, up to LAG_S after the proxy's clock
    # (the vessel's first datagram) on a loaded machine: each edge is given that much slack
    a = run["autopilot"]
    t, fs = a["t"], a["failsafe"] > 0.5
    assert fs[(t > OUTAGE[0] + 0.5 + 0.5) & (t < sum(OUTAGE) - LAG_S)].all()
    assert not fs[(t > OUTAGE[0] - 1.0) & (t < OUTAGE[0])].any()
    assert not fs[t > sum(OUTAGE) + 1.0].any()  # recovered


def test_recording_has_the_impairment_counters(runs):
    run, summ = runs["outage"]
    series = read_scalars(run["rrd"])
    for d in ("down", "up"):
        for k in ("pushed", "sent", "dropped", "outage_dropped", "outage"):
            assert f"/link/impair/{d}/{k}" in series, sorted(s for s in series if "impair" in s)
    t, flag = series["/link/impair/down/outage"]
    on = t[flag > 0.5]
    assert on.min() == pytest.approx(OUTAGE[0], abs=0.15) and on.max() == pytest.approx(sum(OUTAGE), abs=0.15)
    t, n = series["/link/impair/down/outage_dropped"]
    assert n[-1] == summ["impair"]["down"]["outage_dropped"] and np.all(np.diff(n) >= 0)
    assert "/control/mission_time" in series  # one recording with the processes' own parts
    verify_rrd(run["rrd"])


def test_loss_5_percent_does_not_fire_failsafe(runs):
    _, summ = runs["loss5"]
    assert summ["link"]["failsafe_events"] == 0
    c = summ["impair"]["down"]
    assert 0 < c["dropped"] < 0.15 * c["pushed"] and c["outage_dropped"] == 0
