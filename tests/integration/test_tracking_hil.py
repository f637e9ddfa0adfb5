"""The tracking targets through the real bridge: two processes, the state over MAVLink on
127.0.0.1 and the commands over the host-local CAN bus, RTK-INS sensors, the autopilot's
navigation filter, a propeller and a rudder; and the same run offline (the core and the
emulator's noise seeding: the lockstep run's computation). The commands over MAVLink with a
rudder are test_can_bridge.py's lockstep = offline run; a live MAVLink run of this was the
offline one's numbers to the step (24.0 s, 10.7 %), for about 4 s of CPU more."""

import pytest

from shiphil.bridge import run_bridge, summarise
from shiphil.offline import run_offline
from shipbase.config import load_scenario
from tests.conftest import scenario_path

DURATION_S = 60.0


@pytest.fixture(scope="module")
def summaries():
    """{"can": the live CAN run's summary, "offline": the offline run (a RunHistory)}."""
    p = scenario_path("can_line")
    s = load_scenario(p, duration_s=DURATION_S)
    return {"can": summarise(run_bridge(p, s, "lockstep", "nftsmc", duration_s=DURATION_S, link="can"), s, "nftsmc",
                             "lockstep"),
            "offline": run_offline(s, "nftsmc", sensors=s.hil.sensors)}


@pytest.mark.parametrize("link", ["offline", "can"])
def test_can_line_with_rtk_ins_converges_and_rarely_saturates(link, summaries):
    """can_line (paper_line through a propeller and a rudder) in lockstep with
    the default sensors: inside 1 m within 60 s and at most 15% of the steps
    with a demand at its limit, rudder rate included (measured over 60 s: 24.0 s
    and 10.7% over both links, the share of the transient larger than over 90 s,
    7.1%; before: never converged, 87% saturated). 60 s: the convergence time
    counts only if the error then stays inside the band to the end, here 36 s."""
    if link == "can":
        summ = summaries["can"]
        m = summ["metrics"]
        assert summ["sensors"] == "rtk-ins" and summ["command_link"] == "can"
        assert summ["link"]["failsafe_events"] == 0
    else:
        h = summaries["offline"]
        m = h.metrics()
        assert h.sensors == "rtk-ins"
    assert m["convergence_time_s"] is not None and m["convergence_time_s"] <= 60.0
    assert m["saturation_fraction"] <= 0.15
