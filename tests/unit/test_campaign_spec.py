"""Campaign files without Ray: expansion, seeding, success, validation, the
table's schema and the lockstep case files."""

import io
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from shiphil import cli
from shiphil.campaign import Progress, Table, write_case_files
from shiphil.campaign_spec import (
    Bound,
    CampaignError,
    CampaignFile,
    derive_seed,
    evaluate,
    expand_cases,
    flatten,
    load_campaign,
    success_rate,
)
from shipbase.config import load_scenario
from tests.conftest import ROOT, SCENARIOS
from tests.unit.cli_inproc import run_cli

BASE = SCENARIOS / "paper_line.toml"


def campaign_text(body: str, head: str | None = None) -> str:
    head = head if head is not None else (
        f'name = "t"\nscenario = "{BASE.as_posix()}"\ncontrollers = ["nftsmc", "smc"]\nduration_s = 20.0\nseed = 7\n'
    )
    return head + body


def write(tmp_path, text: str, name: str = "c.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


GRID_RANDOM = """samples = 4
[grid]
"environment.current.speed_m_s" = [0.0, 0.5, 1.0]
"actuators" = ["ideal", "propeller_rudder"]
[random]
"initial_state.x_m" = [-50.0, 50.0]
"initial_state.psi_rad" = [-3.14159, 3.14159]
[success]
final_error_m = { max = 0.5 }
"""


def test_expansion_is_product_of_explicit_grid_and_draws():
    f = CampaignFile.model_validate({
        "name": "t", "scenario": "x.toml", "controllers": ["nftsmc"], "seed": 3, "samples": 4,
        "grid": {"a.b": [1, 2, 3], "c": ["x", "y"]}, "random": {"d": [0.0, 10.0]},
        "case": [{"e": 1}, {"e": 2}],
    })
    cases = expand_cases(f)
    assert len(cases) == 2 * 3 * 2 * 4
    assert [c.case_id for c in cases[:3]] == ["c0000", "c0001", "c0002"]
    assert len({c.case_id for c in cases}) == len(cases)
    # explicit-case major, then the grid in key order, then the draws
    assert [(c.overrides["e"], c.overrides["a.b"], c.overrides["c"]) for c in cases[::4]][:7] == [
        (1, 1, "x"), (1, 1, "y"), (1, 2, "x"), (1, 2, "y"), (1, 3, "x"), (1, 3, "y"), (2, 1, "x")]
    for c in cases:
        assert 0.0 <= c.overrides["d"] <= 10.0
    # common random numbers: draw j is the same at every grid point and explicit case
    assert {round(c.overrides["d"], 12) for c in cases[::4]} == {round(cases[0].overrides["d"], 12)}
    assert len({c.overrides["d"] for c in cases[:4]}) == 4


def test_seeding_depends_on_campaign_seed_and_index_only():
    f = CampaignFile.model_validate({"name": "t", "scenario": "x.toml", "controllers": ["nftsmc"], "seed": 3,
                                     "samples": 5, "random": {"d": [0.0, 1.0]}})
    a, b = expand_cases(f), expand_cases(f)
    assert [(c.overrides, c.seed) for c in a] == [(c.overrides, c.seed) for c in b]
    assert [c.seed for c in a] == [derive_seed(3, i) for i in range(5)]
    assert len({c.seed for c in a}) == 5
    # adding a grid does not change the draws (they come from the seed alone)
    g = CampaignFile.model_validate({**f.model_dump(), "grid": {"e": [1, 2]}})
    assert [c.overrides["d"] for c in expand_cases(g)[:5]] == [c.overrides["d"] for c in a]
    other = CampaignFile.model_validate({**f.model_dump(), "seed": 4})
    assert [c.overrides["d"] for c in expand_cases(other)] != [c.overrides["d"] for c in a]
    assert [c.seed for c in expand_cases(other)] != [c.seed for c in a]


def test_explicit_seed_override_wins():
    f = CampaignFile.model_validate({"name": "t", "scenario": "x.toml", "controllers": ["nftsmc"],
                                     "grid": {"seed": [11, 12]}})
    assert [c.seed for c in expand_cases(f)] == [11, 12]


def test_flatten_walks_typed_sections_but_keeps_free_tables_whole():
    table = {"initial_state": {"x_m": 3.0, "y_m": -1.0}, "trajectory": {"kind": "circle", "radius_m": 100.0},
             "environment.current.speed_m_s": 0.4, "hil": {"sensors": "none"}, "vessel": {"limits": {"tau_u_max_N": 6e5}}}
    assert flatten(table) == {
        "initial_state.x_m": 3.0, "initial_state.y_m": -1.0,
        "trajectory": {"kind": "circle", "radius_m": 100.0},
        "environment.current.speed_m_s": 0.4, "hil.sensors": "none", "vessel.limits.tau_u_max_N": 6e5,
    }


def test_success_evaluation():
    bounds = {"convergence_time_s": Bound(max=60.0), "final_error_m": Bound(max=0.5)}
    assert evaluate({"convergence_time_s": 30.0, "final_error_m": 0.1}, bounds) == ("ok", "")
    status, msg = evaluate({"convergence_time_s": 30.0, "final_error_m": 0.7}, bounds)
    assert status == "failed" and "final_error_m = 0.7 > max 0.5" in msg and "convergence" not in msg
    status, msg = evaluate({"convergence_time_s": None, "final_error_m": 0.1}, bounds)
    assert status == "failed" and "never converged" in msg
    status, msg = evaluate({"convergence_time_s": 30.0, "final_error_m": math.nan}, bounds)
    assert status == "error" and "final_error_m" in msg
    assert evaluate({"saturation_fraction": 0.2}, {"saturation_fraction": Bound(min=0.3)})[0] == "failed"
    assert evaluate({"final_error_m": 3.0}, {}) == ("ok", "")


def test_success_rate_counts_ok_failed_error_only():
    assert success_rate(["ok", "failed", "error", "ok"]) == 0.5
    # a status outside the counted ones (a future "infeasible") counts neither way
    assert success_rate(["ok", "infeasible", "failed", "infeasible"]) == 0.5
    assert success_rate(["infeasible"]) is None


def test_every_case_scenario_has_its_overrides(tmp_path):
    text = campaign_text("""
[[case]]
description = "circle"
trajectory = { kind = "circle", radius_m = 150.0, omega_rad_s = 0.01 }
"vessel.limits.tau_u_max_N" = 6e5
[[case]]
description = "line, 2 m/s"
"trajectory.vx_m_s" = 2.0
"controller.nftsmc.mu" = 2.0
initial_state = { x_m = -5.0 }
[grid]
"hil.sensors" = ["rtk-ins", "standalone-gnss"]
"actuators" = ["ideal", "propeller_rudder"]
""")
    spec = load_campaign(write(tmp_path, text))
    assert len(spec.cases) == 8
    base = load_scenario(BASE)
    for case, sc in zip(spec.cases, spec.scenarios):
        assert sc.duration_s == 20.0 and sc.seed == case.seed
        assert sc.hil.sensors == case.overrides["hil.sensors"] and sc.actuators == case.overrides["actuators"]
        if case.overrides["description"] == "circle":
            assert sc.trajectory == {"kind": "circle", "radius_m": 150.0, "omega_rad_s": 0.01}
            assert sc.vessel.limits.tau_u_max_N == 6e5 and sc.controller.nftsmc.mu == base.controller.nftsmc.mu
            assert sc.initial_state == base.initial_state
        else:
            assert sc.trajectory == {**base.trajectory, "vx_m_s": 2.0}
            assert sc.controller.nftsmc.mu == 2.0 and sc.vessel.limits == base.vessel.limits
            # a table at a typed section sets its fields, the others stay
            assert sc.initial_state.x_m == -5.0 and sc.initial_state.y_m == base.initial_state.y_m
    assert spec.sources == {"description": "case", "trajectory": "case", "vessel.limits.tau_u_max_N": "case",
                            "trajectory.vx_m_s": "case", "controller.nftsmc.mu": "case",
                            "initial_state.x_m": "case", "hil.sensors": "grid", "actuators": "grid"}
    # same file, same cases, same digest; a changed bound changes the digest
    again = load_campaign(write(tmp_path, text, "d.toml"))
    assert again.digest == spec.digest and [c.seed for c in again.cases] == [c.seed for c in spec.cases]
    changed = load_campaign(write(tmp_path, text + "[success]\nfinal_error_m = { max = 1.0 }\n", "e.toml"))
    assert changed.digest != spec.digest


BAD = [
    ("unknown path", GRID_RANDOM.replace('"environment.current.speed_m_s"', '"environment.curent.speed_m_s"'),
     'grid."environment.curent.speed_m_s": unknown field'),
    ("bad value", GRID_RANDOM.replace("[0.0, 0.5, 1.0]", "[0.0, -0.5]"),
     'grid."environment.current.speed_m_s": -0.5: Input should be greater than or equal to 0'),
    ("bad value in a vessel path", GRID_RANDOM.replace('"actuators" = ["ideal", "propeller_rudder"]',
                                                       '"vessel.limits.tau_u_max_N" = [0.0]'),
     'grid."vessel.limits.tau_u_max_N": 0.0: Input should be greater than 0'),
    ("bad trajectory field", GRID_RANDOM.replace('"actuators" = ["ideal", "propeller_rudder"]',
                                                 '"trajectory.radius_m" = [100.0]'),
     "grid.\"trajectory.radius_m\": unknown field for kind 'line'"),
    ("bad drawn value", GRID_RANDOM.replace('"initial_state.x_m" = [-50.0, 50.0]',
                                            '"environment.gauss_markov.sigma_surge_N" = [-5.0, 5.0]'),
     'random."environment.gauss_markov.sigma_surge_N": -'),
    ("lo > hi", GRID_RANDOM.replace("[-50.0, 50.0]", "[50.0, -50.0]"),
     'random."initial_state.x_m": [50.0, -50.0]: lo > hi'),
    ("not a range", GRID_RANDOM.replace("[-50.0, 50.0]", "[1.0, 2.0, 3.0]"), 'random."initial_state.x_m": [1.0, 2.0, 3.0]'),
    ("unknown metric", GRID_RANDOM.replace("final_error_m = {", "final_eror_m = {"), 'success."final_eror_m": unknown metric'),
    ("empty bound", GRID_RANDOM.replace("{ max = 0.5 }", "{ }"), "success.final_error_m: {}: needs min or max"),
    ("samples without random", "samples = 3\n", "samples: 3: needs a [random] table"),
    ("random without samples", GRID_RANDOM.replace("samples = 4\n", ""), "random: needs samples >= 1"),
    ("unknown key", "bogus = 1\n", "bogus: unknown field"),
    ("empty grid list", GRID_RANDOM.replace("[0.0, 0.5, 1.0]", "[]"), 'grid."environment.current.speed_m_s": []: empty list'),
    ("overlapping paths", GRID_RANDOM.replace('"initial_state.psi_rad"', '"environment.current"'),
     'random."environment.current": overlaps grid."environment.current.speed_m_s"'),
]


@pytest.mark.parametrize("label,body,expected", BAD, ids=[b[0] for b in BAD])
def test_bad_campaign_is_one_line_naming_file_and_path(tmp_path, label, body, expected):
    p = write(tmp_path, campaign_text(body))
    with pytest.raises(CampaignError) as ei:
        load_campaign(p)
    msg = str(ei.value)
    assert "\n" not in msg
    assert msg.startswith(f"{p}: ")
    assert expected in msg


@pytest.mark.parametrize("controllers,expected", [
    ("[]", "controllers: []: needs at least one controller"),
    ('["nftsmc", "pid"]', "controllers[1]: 'pid': not one of nftsmc, smc"),
    ('["smc", "smc"]', "controllers[1]: 'smc': listed twice"),
])
def test_bad_controllers(tmp_path, controllers, expected):
    head = f'name = "t"\nscenario = "{BASE.as_posix()}"\ncontrollers = {controllers}\n'
    with pytest.raises(CampaignError, match=expected.replace("[", r"\[").replace("]", r"\]")):
        load_campaign(write(tmp_path, campaign_text("", head)))


def test_base_scenario_missing_or_broken(tmp_path):
    head = 'name = "t"\nscenario = "nope.toml"\ncontrollers = ["smc"]\n'
    with pytest.raises(CampaignError, match="scenario: 'nope.toml': file not found"):
        load_campaign(write(tmp_path, head))
    broken = tmp_path / "s.toml"
    broken.write_text(BASE.read_text().replace('"../vessels/', f'"{(SCENARIOS.parent / "vessels").as_posix()}/')
                      .replace("eps = 0.9", "eps = 0.0"))
    with pytest.raises(CampaignError, match=r"scenario: .*s.toml: controller.nftsmc.eps: 0.0"):
        load_campaign(write(tmp_path, 'name = "t"\nscenario = "s.toml"\ncontrollers = ["smc"]\n'))


def test_cli_bad_file_exits_2_with_one_line(tmp_path, capsys):
    p = write(tmp_path, campaign_text(GRID_RANDOM.replace("final_error_m = {", "final_eror_m = {")))
    assert cli.main(["campaign", str(p)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"shiphil: error: {p}: success.\"final_eror_m\"")


def test_cli_subprocess_bad_path_exit_2_no_traceback(tmp_path, capsys, monkeypatch):
    p = write(tmp_path, campaign_text(GRID_RANDOM.replace('"environment.current.speed_m_s"',
                                                          '"environment.curent.speed_m_s"')))
    r = subprocess.run([sys.executable, "-m", "shiphil.cli", "campaign", str(p)], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "Traceback" not in r.stderr
    assert f'{p}: grid."environment.curent.speed_m_s": unknown field' in r.stderr
    assert not (tmp_path / "runs").exists()  # nothing ran, nothing written
    # the bad option in this process (the real one above shows there is no traceback)
    monkeypatch.chdir(tmp_path)
    rc, _, err = run_cli(["campaign", p, "--workers", "0"], capsys, monkeypatch)
    assert rc == 2 and "--workers: 0: must be >= 1" in err and err.strip().count("\n") == 0
    assert not (tmp_path / "runs").exists()


def test_schema_is_fixed_by_the_campaign_not_the_rows(tmp_path):
    text = campaign_text("""
[[case]]
trajectory = { kind = "circle", radius_m = 150.0 }
[[case]]
"initial_state.x_m" = 3
[[case]]
"initial_state.x_m" = 2.5
"hil.sensors" = "none"
""")
    spec = load_campaign(write(tmp_path, text))
    t = Table(spec)
    assert t.override_kinds == {"trajectory": "json", "initial_state.x_m": "float", "hil.sensors": "string"}
    rows = [t.row(spec.cases[1], "smc", {"status": "ok", "error": "", "wall_s": 0.1})]
    t.write(tmp_path, rows)
    import pyarrow.parquet as pq

    table = pq.read_table(tmp_path / "results.parquet")
    assert table.schema.equals(t.schema())
    got = table.to_pylist()[0]
    assert got["initial_state.x_m"] == 3.0 and got["trajectory"] is None and got["hil.sensors"] is None
    assert got["seed"] == spec.cases[1].seed and got["metrics.final_error_m"] is None
    assert list(table.column_names[:4]) == ["case_id", "controller", "status", "error"]
    assert (tmp_path / "results.csv").read_text().splitlines()[0].startswith('"case_id","controller","status","error"')
    row0 = t.row(spec.cases[0], "nftsmc", {"status": "ok", "error": "", "wall_s": 0.1})
    assert json.loads(row0["trajectory"]) == {"kind": "circle", "radius_m": 150.0}


def test_lockstep_case_files_load_back_to_the_same_scenario(tmp_path):
    text = campaign_text('[[case]]\n"vessel.limits.tau_u_max_N" = 6e5\n"hil.sensors" = "none"\n'
                         'trajectory = { kind = "waypoints", waypoints_m = [[0.0, 0.0], [100.0, 0.0], [150.0, 80.0]], '
                         'speed_m_s = 2.0 }\n')
    spec = load_campaign(write(tmp_path, text))
    sc = spec.scenarios[0]
    path = write_case_files(sc, tmp_path / "case")
    back = load_scenario(path)
    assert back.model_dump(exclude={"vessel_file"}) == sc.model_dump(exclude={"vessel_file"})
    assert back.vessel.limits.tau_u_max_N == 6e5


def test_progress_without_a_terminal_prints_every_ten_percent():
    buf = io.StringIO()
    p = Progress(total=40, done=0, name="t", stream=buf, tty=False)
    for i in range(40):
        p.update("ok" if i % 3 else "failed")
    p.close()
    lines = buf.getvalue().splitlines()
    assert len(lines) == 10
    assert lines[0].startswith("t: 4/40 (10%), ok 2 failed 2 errors 0")
    assert lines[-1].startswith("t: 40/40 (100%), ok 26 failed 14 errors 0")
    # resumed at 25 of 40 (62%): the next line is at 70%, 28 of 40
    buf = io.StringIO()
    p = Progress(total=40, done=25, name="t", stream=buf, tty=False)
    for _ in range(15):
        p.update("ok")
    assert [ln.split(" (")[0] for ln in buf.getvalue().splitlines()] == ["t: 28/40", "t: 32/40", "t: 36/40", "t: 40/40"]


def test_shipped_campaigns_validate():
    demo = load_campaign(ROOT / "configs" / "campaigns" / "demo.toml")
    assert 20 <= len(demo.cases) * len(demo.controllers) <= 40
    rob = load_campaign(ROOT / "configs" / "campaigns" / "robustness.toml")
    assert len(rob.cases) >= 300
    kinds = {sc.trajectory["kind"] for sc in rob.scenarios}
    assert kinds == {"line", "circle", "sinusoid", "waypoints"}
    assert {sc.hil.sensors for sc in rob.scenarios} == {"rtk-ins", "standalone-gnss"}
    assert {sc.actuators for sc in rob.scenarios} == {"ideal", "propeller_rudder"}
    assert all(sc.trajectory.get("radius_m", 100.0) >= 100.0 for sc in rob.scenarios)
    off = [math.hypot(sc.initial_state.x_m - sc.make_trajectory().sample(0.0).x,
                      sc.initial_state.y_m - sc.make_trajectory().sample(0.0).y) for sc in rob.scenarios]
    assert max(off) <= 50.0 and max(off) > 30.0
    cur = [sc.environment.current.speed_m_s for sc in rob.scenarios]
    assert min(cur) >= 0.0 and max(cur) <= 1.0 and max(cur) > 0.8
    assert max(sc.environment.paper_disturbance.surge_N for sc in rob.scenarios) <= 1e5
