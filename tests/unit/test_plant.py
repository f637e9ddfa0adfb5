"""plant_emulator/plant.py: the environment prepared ahead changes no bit."""

import math

import numpy as np
import pytest

from plant_emulator.actuators import ActuatorCommand
from plant_emulator.plant import Plant
from shipbase.config import load_scenario
from tests.conftest import scenario_path


@pytest.mark.parametrize("name", ["paper_line", "can_line"])  # ideal actuators; propeller and rudder
def test_prepare_ahead_gives_the_same_transitions(name):
    sc = load_scenario(scenario_path(name))
    env = sc.environment
    sc = sc.model_copy(update={"environment": env.model_copy(update={
        "gauss_markov": env.gauss_markov.model_copy(update={"sigma_surge_N": 1e3, "sigma_sway_N": 5e2,
                                                            "sigma_yaw_Nm": 1e3}),
        "current": env.current.model_copy(update={"speed_m_s": 0.3, "variation_amplitude_m_s": 0.1})})})  # fmt: skip
    runs = []
    for ahead in (False, True):
        plant = Plant.from_scenario(sc)
        assert plant.env.has_gauss_markov
        rng = np.random.default_rng(3)
        st = plant.initial(rng)
        out = []
        for k in range(400):
            cmd = ActuatorCommand(1e5 * math.sin(0.01 * k) + 5e4, 0.3 * math.sin(0.02 * k))
            if ahead and k % 5:
                plant.prepare(st, sc.control_period_s)
            if ahead and k % 7 == 0:  # prepared for another step: not used
                plant.prepare(st._replace(steps=st.steps + 1), sc.control_period_s)
            st, info = plant.transition(st, cmd, sc.control_period_s, rng)
            out.append((st, info))
        runs.append((out, rng.standard_normal()))  # the generator drawn exactly as often
    assert runs[0] == runs[1]
