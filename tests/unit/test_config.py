"""Bad input: one line naming file, field and value; exit code 2; nothing runs."""

import subprocess
import sys

import pytest

from shipbase.config import ConfigError, load_scenario
from tests.conftest import SCENARIOS, scenario_path
from tests.unit.cli_inproc import run_cli

BASE = (SCENARIOS / "paper_line.toml").read_text()


def write(tmp_path, text, name="bad.toml"):
    p = tmp_path / name
    p.write_text(text.replace('"../vessels/', f'"{(SCENARIOS.parent / "vessels").as_posix()}/'))
    return p


CASES = [
    ("unknown key", BASE.replace("seed = 0", "seed = 0\nbogus = 1"), "bogus", "unknown field"),
    ("unknown nested key", BASE.replace("eps = 0.9", "eps = 0.9\nepsilon = 1"), "controller.nftsmc.epsilon", "unknown"),
    ("missing field", BASE.replace("duration_s = 150.0\n", ""), "duration_s", "missing"),
    ("q/p >= 1", BASE.replace("q = 21", "q = 30"), "controller.nftsmc.q", "q/p"),
    ("eps <= 0", BASE.replace("eps = 0.9", "eps = 0.0"), "controller.nftsmc.eps", "0.0"),
    ("rate <= 0", BASE.replace("control_rate_hz = 50.0", "control_rate_hz = -5.0"), "control_rate_hz", "-5.0"),
    ("trajectory field", BASE.replace("vx_m_s = 10.0", "vx_m_s = 10.0\nspeed = 3"), "trajectory.speed", "unknown"),
    ("trajectory kind", BASE.replace('kind = "line"', 'kind = "spiral"'), "trajectory.kind", "spiral"),
    ("controller kind", BASE.replace('kind = "nftsmc"', 'kind = "pid"'), "controller.kind", "pid"),
    ("physics step", BASE.replace("physics_step_s = 0.01", "physics_step_s = 0.003"), "physics_step_s", "0.003"),
    ("not toml", "name = [", "", "invalid TOML"),
    # the edges that ran for ever, hung or overflowed instead of failing at once
    ("huge duration", BASE.replace("duration_s = 150.0", "duration_s = 1e300"), "duration_s", "2592000"),
    ("duration below a period", BASE.replace("duration_s = 150.0", "duration_s = 1e-9"), "duration_s",
     "shorter than one control period"),
    ("tiny physics step", BASE.replace("physics_step_s = 0.01", "physics_step_s = 1e-300"), "physics_step_s", "1e-300"),
    ("too many physics steps", BASE.replace("physics_step_s = 0.01", "physics_step_s = 2e-5").replace(
        "control_rate_hz = 50.0", "control_rate_hz = 1.0"), "physics_step_s",
     "at most 10000"),
    ("huge control rate", BASE.replace("control_rate_hz = 50.0", "control_rate_hz = 1e6"), "control_rate_hz", "1000"),
    ("tiny speed factor", BASE + "\n[hil]\nspeed_factor = 1e-300\n", "hil.speed_factor", "0.001"),
    ("huge speed factor", BASE + "\n[hil]\nspeed_factor = 1e9\n", "hil.speed_factor", "1000"),
]


@pytest.mark.parametrize("label,text,field,word", CASES, ids=[c[0] for c in CASES])
def test_bad_scenario_is_one_line_naming_field(tmp_path, label, text, field, word):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as ei:
        load_scenario(p)
    msg = str(ei.value)
    assert "\n" not in msg
    assert msg.startswith(str(p))
    assert field in msg and word in msg


@pytest.mark.parametrize("field,value", [("m11_kg", "-1.2e5"), ("d22_kg_s", "0.0"), ("d33_kg_m2_s", "-8e6")])
def test_negative_mass_or_damping(tmp_path, field, value):
    vtext = (SCENARIOS.parent / "vessels" / "do_monohull.toml").read_text()
    import re

    vtext = re.sub(rf"^{field} = .*$", f"{field} = {value}", vtext, flags=re.M)
    (tmp_path / "v.toml").write_text(vtext)
    p = tmp_path / "s.toml"
    p.write_text(BASE.replace('"../vessels/do_monohull.toml"', '"v.toml"'))
    with pytest.raises(ConfigError) as ei:
        load_scenario(p)
    msg = str(ei.value)
    assert "v.toml" in msg and field in msg and repr(float(value)) in msg and "\n" not in msg


def test_cli_bad_config_exit_2_one_line(tmp_path):
    p = write(tmp_path, BASE.replace("q = 21", "q = 27"))
    out = tmp_path / "summary.json"
    r = subprocess.run(
        [sys.executable, "-m", "shiphil.cli", "run", str(p), "--mode", "offline", "--summary", str(out)],
        capture_output=True, text=True, timeout=60,
    )
    assert r.returncode == 2
    assert r.stdout == ""
    assert len(r.stderr.strip().splitlines()) == 1 and "controller.nftsmc.q" in r.stderr
    assert "Traceback" not in r.stderr
    assert not out.exists()


@pytest.mark.parametrize(
    "args",
    [["run", "missing.toml"], ["run", str(scenario_path("paper_line")), "--controller", "pid"],
     ["run", str(scenario_path("paper_line")), "--duration", "-3"],
     ["run", str(scenario_path("paper_line")), "--mode", "lockstep", "--duration", "1e-9"],
     ["run", str(scenario_path("paper_line")), "--mode", "sideways"]],
)
def test_cli_bad_options_exit_2(args, tmp_path, capsys, monkeypatch):
    # in this process (test_cli_bad_config_exit_2_one_line is the real one), from an empty
    # directory: a run that went ahead would write there
    monkeypatch.chdir(tmp_path)
    rc, out, err = run_cli(args, capsys, monkeypatch)
    assert rc == 2
    assert "Traceback" not in err and err.strip()
    assert list(tmp_path.iterdir()) == []
