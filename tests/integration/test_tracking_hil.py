"""The tracking targets through the real bridge: two processes over MAVLink on
127.0.0.1 (and the commands over the host-local CAN bus), RTK-INS sensors, the
autopilot's navigation filter, a propeller and a rudder."""

import pytest

from shiphil.bridge import run_bridge, summarise
from shipbase.config import load_scenario
from tests.conftest import scenario_path

DURATION_S = 60.0


@pytest.fixture(scope="module")
def summaries():
    """Both links' runs side by side (a lockstep pair mostly waits for its peer)."""
    import concurrent.futures as cf

    p = scenario_path("can_line")
    s = load_scenario(p, duration_s=DURATION_S)

    def one(link):
        return summarise(run_bridge(p, s, "lockstep", "nftsmc", duration_s=DURATION_S, link=link), s, "nftsmc",
                         "lockstep")

    with cf.ThreadPoolExecutor(2) as ex:
        futs = {link: ex.submit(one, link) for link in ("mavlink", "can")}
        return {link: f.result() for link, f in futs.items()}


@pytest.mark.parametrize("link", ["mavlink", "can"])
def test_can_line_with_rtk_ins_converges_and_rarely_saturates(link, summaries):
    """can_line (paper_line through a propeller and a rudder) in lockstep with
    the default sensors: inside 1 m within 60 s and at most 15% of the steps
    with a demand at its limit, rudder rate included (measured over 60 s: 24.0 s
    and 10.7% over both links, the share of the transient larger than over 90 s,
    7.1%; before: never converged, 87% saturated). 60 s: the convergence time
    counts only if the error then stays inside the band to the end, here 36 s.
    The CAN link costs about 3 ms of CPU a step, the run 7 s at 60 s, 12 s at 90 s."""
    summ = summaries[link]
    m = summ["metrics"]
    assert summ["sensors"] == "rtk-ins" and summ["command_link"] == link
    assert m["convergence_time_s"] is not None and m["convergence_time_s"] <= 60.0
    assert m["saturation_fraction"] <= 0.15
    assert summ["link"]["failsafe_events"] == 0
