"""The core's side of realtime timing (autopilot/core.py): a sample older than its step,
a quantity held from the step before, steps missed by a held-up loop.

* ``at_step_time``: a sample carried to the step's time with its own velocity;
* ``command(..., held_pos, held_att)``: the held groups predicted, not fused: the same
  filter state, to the bit, as a measurement without them;
* ``coast``: the filter predicts over missed steps, so the sample after them fits.
"""

from __future__ import annotations

import math

import pytest

from autopilot.controller import Measured
from autopilot.core import AutopilotCore, at_step_time
from autopilot.navfilter import NavMeasurement
from shipbase.config import load_scenario

from conftest import scenario_path

SC = load_scenario(scenario_path("paper_line"))
TS = SC.control_period_s
PSI = math.atan2(1.0, 10.0)
U = math.hypot(10.0, 1.0)


def _on_line(t: float, r: float = 0.0) -> Measured:
    """The ship on x = 10 t, y = t at 10.05 m/s."""
    return Measured(10.0 * t, t, PSI + r * t, U, 0.0, r)


def test_a_sample_is_carried_to_the_step_s_time_with_its_own_velocity():
    m = at_step_time(_on_line(1.0), 2 * TS, 2 * TS)
    ref = _on_line(1.0 + 2 * TS)
    assert m.x == pytest.approx(ref.x, abs=1e-12) and m.y == pytest.approx(ref.y, abs=1e-12)
    assert m[3:] == ref[3:]
    turning = at_step_time(_on_line(1.0, r=0.05), 0.0, 0.1)
    assert turning.psi == pytest.approx(PSI + 0.05 * 1.1) and turning[:2] == _on_line(1.0, r=0.05)[:2]
    assert at_step_time(_on_line(1.0), 0.0, 0.0) == _on_line(1.0)


def _core():
    return AutopilotCore.from_scenario(SC, "nftsmc", sensors="rtk-ins")


def _run(core, steps: int):
    cs = core.initial()
    for k in range(steps):
        cs, _ = core.step(cs, _on_line(k * TS), k * TS)
    return cs


@pytest.mark.parametrize("held", [(True, False), (False, True), (True, True)])
def test_held_quantities_are_predicted_not_fused_again(held):
    core_a, core_b = _core(), _core()
    ca, cb = _run(core_a, 100), _run(core_b, 100)
    t = 100 * TS
    stale = _on_line(99 * TS)  # the last step's sample again
    held_pos, held_att = held
    a = core_a.finish(ca, core_a.command(ca, stale, t, held_pos, held_att), t)[0]
    x, y, psi, u, v, r = stale
    z = NavMeasurement(None if held_pos else x, None if held_pos else y, None if held_att else psi,
                       None if held_pos else u, None if held_pos else v, None if held_att else r)
    filt_b, _ = core_b.filter.step(cb.filt, z, *cb.applied)
    assert repr(a.filt) == repr(filt_b)
    # and fused as this step's, the held position is a step's motion behind: rejected
    fused = core_a.command(ca, stale, t)
    assert any("position innovation outlier" in x for x in fused[14])


def test_missed_steps_coasted_the_next_sample_fits():
    core = _core()
    cs = _run(core, 100)
    n = 15  # a 0.3 s hold-up
    coasted, alarms = core.coast(cs, n, cs.act.thrust_N, cs.act.steer)
    assert alarms == [] and coasted.filt.k == cs.filt.k + n
    t = (100 + n) * TS
    pre = core.command(coasted, _on_line(t), t)
    assert pre[14] == [] and pre[15][2] < 9.21  # the position's NIS under its 99 % gate (2 dof)
    assert abs(pre[6].x - 10.0 * t) < 0.05
    # not coasted, the same sample is a 3 m jump of the whole gap
    pre = core.command(cs, _on_line(t), t)
    assert any("position innovation outlier" in x for x in pre[14])


def test_a_coast_past_the_vessel_s_command_timeout_goes_neutral():
    """The vessel holds the last command for ``hold_steps`` of the missed steps, then applies
    its neutral (its watchdog): the filter is then predicted without the thrust."""
    core = _core()
    cs = _run(core, 100)
    thrust = 2.0e5
    held, _ = core.coast(cs, 50, thrust, 0.0)
    timed_out, _ = core.coast(cs, 50, thrust, 0.0, hold_steps=10)
    never, _ = core.coast(cs, 50, thrust, 0.0, hold_steps=0)
    assert held.act.thrust_N == pytest.approx(thrust)  # ideal actuators: the demand applied
    assert timed_out.act.thrust_N == 0.0 and never.act.thrust_N == 0.0 and timed_out.applied == (0.0, 0.0)
    # 10 steps of thrust went into the filter's prediction, not 50, nor none
    u = lambda c: c.filt.xs[3]  # noqa: E731  the filter's surge speed
    assert u(never) < u(timed_out) < u(held)


def test_the_filter_takes_an_old_sample_at_its_own_time():
    """A sample a period older than its step (its message late): with its age the filter
    compares it with where the ship was then; taken for the step's own, it is a period's
    motion behind (0.2 m at 10 m/s), an outlier under RTK noise."""
    core = _core()
    cs = _run(core, 100)
    t = 100 * TS
    old = _on_line(99 * TS)
    pre = core.command(cs, old, t, ages=(TS, TS))
    assert pre[14] == [] and pre[15][2] < 9.21 and abs(pre[6].x - 10.0 * t) < 0.01
    pre = core.command(cs, old, t)
    assert any("position innovation outlier" in a for a in pre[14])
