"""Lockstep through the impairment proxy on real sockets (127.0.0.1): the run is
the clean run, bit for bit, only slower (README "Impairment").

paper_line, 10 s (500 steps), clean and through loss 10 %, duplication 2 %,
reordering 2 %, corruption 1 % (both directions; the proxy runs on the wall
clock): the vessel's whole history (truth, commands applied, sensor samples
sent) is equal to the clean run's to the last bit, and so is every column of
the autopilot's except its link counters, the step's CPU time and the
heartbeat's age (a re-sent datagram's heartbeat is heard again). The
re-sends and re-answers are counted. The two runs go concurrently (a few
seconds of wall).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np

from shipbase.config import load_scenario
from shiphil.bridge import run_bridge, summarise

from conftest import scenario_path

DURATION_S = 10.0
SPEC = "loss=10%,dup=2%,reorder=2%,corrupt=1%,seed=3"
AP_VARYING = {"n_rx_frames", "n_bad_frames", "compute_us", "age_heartbeat_ms"}


def _run(impair):
    path = str(scenario_path("paper_line"))
    sc = load_scenario(path, duration_s=DURATION_S)
    run = run_bridge(path, sc, "lockstep", "nftsmc", duration_s=DURATION_S, impair=impair)
    return run, summarise(run, sc, "nftsmc", "lockstep")


def test_impaired_lockstep_is_the_clean_run_bit_for_bit():
    with ThreadPoolExecutor(2) as pool:
        clean_f, imp_f = pool.submit(_run, None), pool.submit(_run, SPEC)
        (clean, cs), (imp, s) = clean_f.result(), imp_f.result()
    n = int(round(DURATION_S * 50))
    ce, ie = clean["emulator"], imp["emulator"]
    assert len(ce["stamp_us"]) == len(ie["stamp_us"]) == n
    from shipbase.rows import AUTOPILOT_ROW, EMULATOR_ROW

    for col in EMULATOR_ROW.names:
        np.testing.assert_array_equal(ce[col], ie[col], err_msg=f"emulator {col}")
    ca, ia = clean["autopilot"], imp["autopilot"]
    assert len(ca["t"]) == len(ia["t"]) == n
    cols = [k for k in AUTOPILOT_ROW.names if k not in AP_VARYING]
    assert {"x", "y", "psi", "stamp_us", "x_d", "tau_u_cmd", "tau_r_cmd", "thrust_n", "steer_n", "n_tx_commands"} <= set(cols)
    for col in cols:
        np.testing.assert_array_equal(ca[col], ia[col], err_msg=f"autopilot {col}")
    assert cs["metrics"] == s["metrics"]
    link, imp_counts = s["link"], s["impair"]
    lost = sum(imp_counts[d]["dropped"] + imp_counts[d]["corrupted"] for d in ("down", "up"))
    assert lost > 50  # the link was impaired: about 10 % of ~1000 datagrams each way
    # every loss of a state or an answer costs one re-send at least; a re-answer for each re-sent
    # state that reached the autopilot after it had answered
    assert link["lockstep_retransmits"] >= 0.5 * lost and link["lockstep_reanswers"] > 0
    # clean: a re-send only for an answer late past the retransmit timeout (a loaded machine: 13 of 500
    # steps once, in a full suite), never more than the latencies the vessel measured allow
    assert cs["link"]["lockstep_retransmits"] <= _resends_allowed(clean["emulator"]["latency_hist"])
    assert cs["link"]["lockstep_retransmits"] <= 0.1 * n


def _resends_allowed(hist: dict) -> int:
    """The most re-sends the answer latencies in ``hist`` (the vessel's LogHistogram, ms, from a
    state's first send to its answer) can account for: the k-th re-send of a state goes out once
    its wait passes RTO_MIN_S (1 + 2 + ... + 2^(k-1)), each step of the schedule capped at
    RTO_MAX_S (plant_emulator/emulator.py _await_answer); counted at each bin's upper edge (an
    upper bound: the timeout starts at 4x the median latency when that is longer)."""
    from plant_emulator.emulator import RTO_MAX_S, RTO_MIN_S
    from shipbase.stats import LogHistogram

    h = LogHistogram.from_dict(hist)
    upper_ms = h.lo * 10.0 ** ((np.arange(h.nbins) + 1) / h.per_decade)
    gaps_ms = np.minimum(RTO_MAX_S, RTO_MIN_S * 2.0 ** np.minimum(np.arange(2000), 60)) * 1e3  # > 6 min
    at_ms = np.cumsum(gaps_ms)  # when each re-send goes out, from the first send
    return int(np.sum(h.pos * np.searchsorted(at_ms, upper_ms)))


# The commands over CAN through the same impairment: test_can_bridge.py's
# test_impaired_can_lockstep_is_the_clean_run_but_for_corruption, against that file's clean
# 60 s CAN run (its first 10 s) instead of a clean run of its own.
