"""The mission file's rule at start (shiphil/mission_file.py): an unfinished mission
is never silently started over; the config's hil.mission_start_usec."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from shipbase.config import ConfigError, load_scenario
from shipbase.errors import UsageError
from shiphil import mission_file
from tests.conftest import SCENARIOS, scenario_path

SC = load_scenario(scenario_path("paper_line"))


def test_a_new_mission_is_written_then_finished_and_read_back(tmp_path):
    p = tmp_path / "m.json"
    assert mission_file.start_rule(str(p), False, False, SC) is None  # no file: a new mission
    mission_file.write(p, SC, 123_456_789)
    d = mission_file.read(p)
    assert d["mission_start_usec"] == 123_456_789 and d["finished"] is False and d["scenario"] == "paper_line"
    mission_file.write(p, SC, 123_456_789, finished=True)
    assert mission_file.start_rule(str(p), False, False, SC) is None  # finished: a new one may start


def test_an_unfinished_mission_refuses_a_plain_start_and_resumes_or_starts_over_when_told(tmp_path):
    p = tmp_path / "m.json"
    mission_file.write(p, SC, 5_000_000)
    with pytest.raises(UsageError) as ei:
        mission_file.start_rule(str(p), False, False, SC)
    msg = str(ei.value)
    assert str(p) in msg and "--resume-mission" in msg and "--new-mission" in msg and "\n" not in msg
    assert mission_file.start_rule(str(p), True, False, SC) == 5_000_000
    assert mission_file.start_rule(str(p), False, True, SC) is None


def test_resume_without_a_mission_to_resume_is_refused(tmp_path):
    p = tmp_path / "m.json"
    with pytest.raises(UsageError, match="needs --mission-file"):
        mission_file.start_rule(None, True, False, SC)
    with pytest.raises(UsageError, match="no mission file"):
        mission_file.start_rule(str(p), True, False, SC)
    mission_file.write(p, SC, 5_000_000, finished=True)
    with pytest.raises(UsageError, match="is finished"):
        mission_file.start_rule(str(p), True, False, SC)


def test_another_vessel_s_mission_or_a_broken_file_is_refused(tmp_path):
    p = tmp_path / "m.json"
    other = SC.model_copy(update={"hil": SC.hil.model_copy(update={"vessel_system_id": 7})})
    mission_file.write(p, other, 5_000_000)
    with pytest.raises(UsageError, match="vessel system 7, not 1"):
        mission_file.start_rule(str(p), True, False, SC)
    p.write_text(json.dumps({"format": "shiphil-mission/1", "mission_start_usec": 1.5, "finished": False}))
    with pytest.raises(UsageError, match=r"m.json: not a mission file \(mission_start_usec 1.5"):
        mission_file.start_rule(str(p), False, False, SC)
    p.write_text("{")
    with pytest.raises(UsageError, match="not a mission file"):
        mission_file.read(p)


def test_the_config_s_mission_start_resumes_without_a_file(tmp_path):
    text = (SCENARIOS / "paper_line.toml").read_text().replace(
        '"../vessels/', f'"{(SCENARIOS.parent / "vessels").as_posix()}/')
    p = tmp_path / "s.toml"
    p.write_text(text + "\n[hil]\nmission_start_usec = 42000000\n")
    sc = load_scenario(p)
    assert sc.hil.mission_start_usec == 42_000_000
    assert mission_file.start_rule(None, False, False, sc) == 42_000_000
    assert mission_file.start_rule(None, False, True, sc) is None  # --new-mission overrides it
    p.write_text(text + "\n[hil]\nmission_start_usec = 1.5\n")
    with pytest.raises(ConfigError) as ei:
        load_scenario(p)
    assert "hil.mission_start_usec" in str(ei.value) and "\n" not in str(ei.value)


def test_autopilot_refuses_an_unfinished_mission_with_one_line_exit_2(tmp_path):
    p = tmp_path / "m.json"
    mission_file.write(p, SC, 5_000_000)
    r = subprocess.run([sys.executable, "-m", "shiphil.autopilot_app", "--config", str(scenario_path("paper_line")),
                        "--connect", "udpin:127.0.0.1:0", "--mission-file", str(p)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and str(p) in r.stderr and "Traceback" not in r.stderr
