"""Campaigns through real local Ray: rows, statuses, determinism, an erroring
case, recordings, timeouts, Ctrl-C and --resume, lockstep, the report.

Ray is started once for the module (2 workers, bound to 127.0.0.1)."""

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from shiphil import cli
from shiphil.campaign import METRIC_COLUMNS, RTF_COLUMN, WORKER_ENV, read_rows, run_campaign
from shiphil.campaign_spec import STATUSES, load_campaign, tally
from shiphil.offline import run_offline
from tests.conftest import SCENARIOS

# one xdist worker runs this module: its tests share a module-scoped fixture
pytestmark = pytest.mark.xdist_group("campaign")

BASE = (SCENARIOS / "paper_line.toml").as_posix()

SMALL = f"""name = "small"
scenario = "{BASE}"
duration_s = 40.0
controllers = ["nftsmc", "smc"]
seed = 5
samples = 3

[grid]
"environment.current.speed_m_s" = [0.0, 0.8]

[random]
"initial_state.x_m" = [15.0, 60.0]
"initial_state.psi_rad" = [-0.5, 0.5]

[success]
convergence_time_s = {{ max = 20.0 }}

[[case]]
description = "nominal"

[[case]]
description = "diverges"            # an absurd initial speed: the plant state overflows at once
"initial_state.u_m_s" = 1e200
"""
PLANNED = 2 * 2 * 3 * 2


def without_wall(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


@pytest.fixture(scope="module")
def ray_local():
    from shiphil.campaign import ray_init

    # a user's OMP_NUM_THREADS=3: the workers still get 1 (WORKER_ENV), this process keeps its 3
    before = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = "3"
    try:
        ray, started = ray_init(2)
        seen_here = os.environ.get("OMP_NUM_THREADS")
    finally:
        if before is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = before
    assert started and ray.util.get_node_ip_address() == "127.0.0.1"
    assert seen_here == "3"

    @ray.remote
    def worker_env():
        return {k: os.environ.get(k) for k in WORKER_ENV}

    assert ray.get(worker_env.remote()) == WORKER_ENV
    yield ray
    ray.shutdown()


def _interrupted_then_resumed(spec, f, out):
    """``shiphil campaign`` (a process, one worker) stopped by SIGINT once 30% is done,
    what it left read, then --resume twice: {"rc", "err", "part", "summary", "resumed",
    "again", "resumed_rows", "again_rows"}."""
    p = subprocess.Popen([sys.executable, "-m", "shiphil.cli", "campaign", str(f), "--out", str(out),
                          "--workers", "1", "--record", "none"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = []
    try:
        for line in p.stderr:
            seen.append(line)
            m = re.search(r"\((\d+)%\)", line)
            if m and int(m.group(1)) >= 30:  # one plain line every 10% (stderr is not a terminal)
                p.send_signal(signal.SIGINT)
                break
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    got = {"rc": p.returncode, "err": "".join(seen) + err, "part": read_rows(out),
           "summary": json.loads((out / "summary.json").read_text())}
    got["resumed"] = run_campaign(spec, out, resume=True, workers=2, record="none", report=False, tty=False)
    got["resumed_rows"] = read_rows(out)
    got["again"] = run_campaign(spec, out, resume=True, workers=2, record="none", report=False, tty=False)
    got["again_rows"] = read_rows(out)
    return got


@pytest.fixture(scope="module")
def small(tmp_path_factory, ray_local):
    """The small campaign run twice: "a" at once; "b" stopped by Ctrl-C at 30% and
    resumed (every row of "b" computed again, the first ones in another process)."""
    d = tmp_path_factory.mktemp("campaign")
    f = d / "small.toml"
    f.write_text(SMALL)
    spec = load_campaign(f)
    a = run_campaign(spec, d / "a", workers=2, record="none", report=False, tty=False)
    stopped = _interrupted_then_resumed(spec, f, d / "interrupted")
    return {"dir": d, "file": f, "spec": spec, "a": a, "b": stopped["resumed"], "stopped": stopped}


def test_rows_columns_and_statuses(small):
    rows = read_rows(small["a"].out)
    assert len(rows) == PLANNED
    assert [(r["case_id"], r["controller"]) for r in rows] == [
        (f"c{i:04d}", k) for i in range(PLANNED // 2) for k in ("nftsmc", "smc")]
    cols = list(rows[0])
    assert cols[:4] == ["case_id", "controller", "status", "error"]
    assert cols[4:8] == ["description", "initial_state.u_m_s", "environment.current.speed_m_s", "initial_state.x_m"]
    assert cols[8:11] == ["initial_state.psi_rad", "seed", "wall_s"]
    assert cols[11:] == list(METRIC_COLUMNS) and RTF_COLUMN not in cols
    counts = tally([r["status"] for r in rows])
    nominal = [r for r in rows if r["description"] == "nominal"]
    # the nominal cases run; the bound of 20 s splits them (some converge later or never)
    assert {r["status"] for r in nominal} == {"ok", "failed"}
    for r in nominal:
        conv = r["metrics.convergence_time_s"]
        assert (r["status"] == "ok") == (conv is not None and conv <= 20.0), r
        if r["status"] == "ok":
            assert r["error"] == ""
        else:
            assert r["error"].startswith("convergence_time_s")  # the bound that did not hold
        assert 0 < r["wall_s"] < 10 and r["metrics.final_error_m"] >= 0
    # every diverging case is an error row with its message, not a dead campaign
    div = [r for r in rows if r["description"] == "diverges"]
    assert len(div) == PLANNED // 2 and counts["error"] == len(div)
    for r in div:
        assert r["status"] == "error"
        assert r["error"] == "DivergedError: plant state became non-finite at t = 0.00 s"
        assert all(r[c] is None for c in METRIC_COLUMNS)
    # both controllers of a case share its id, overrides and seed; seeds differ between cases
    for i in range(0, PLANNED, 2):
        a, b = rows[i], rows[i + 1]
        assert {k: v for k, v in a.items() if not k.startswith(("metrics.", "controller", "status", "error", "wall_s"))} == \
            {k: v for k, v in b.items() if not k.startswith(("metrics.", "controller", "status", "error", "wall_s"))}
    assert len({r["seed"] for r in rows}) == PLANNED // 2


def test_a_case_is_what_a_single_run_gives(small):
    """The table's metrics are those of shiphil's offline runner for the case's
    scenario, with the vessel's sensors as the scenario configures them."""
    spec = small["spec"]
    rows = {(r["case_id"], r["controller"]): r for r in read_rows(small["a"].out)}
    case, sc = spec.cases[3], spec.scenarios[3]
    assert sc.initial_state.x_m == case.overrides["initial_state.x_m"] and sc.seed == case.seed
    assert sc.hil.sensors == "rtk-ins"
    m = run_offline(sc, "smc", sensors=sc.hil.sensors).metrics(sc.metrics.convergence_band_m)
    got = rows[(case.case_id, "smc")]
    assert all(got[f"metrics.{k}"] == m[k] for k in m)


def test_same_file_twice_gives_identical_rows(small):
    """"b" is the same file run again (stopped and resumed: each of its rows computed anew)."""
    a, b = read_rows(small["a"].out), read_rows(small["b"].out)
    assert len(a) == len(b) == PLANNED
    assert without_wall(a) == without_wall(b)
    assert [r["wall_s"] for r in a] != [r["wall_s"] for r in b]  # the wall times are real measurements


def test_summary(small):
    s = json.loads((small["a"].out / "summary.json").read_text())
    rows = read_rows(small["a"].out)
    counts = tally([r["status"] for r in rows])
    assert (s["runs"], s["ok"], s["failed"], s["errors"]) == (PLANNED, counts["ok"], counts["failed"], counts["error"])
    assert s["cases"] == PLANNED // 2  # each case under both controllers
    for c in ("nftsmc", "smc"):
        mine = [r for r in rows if r["controller"] == c]
        assert s["success_rate"][c] == pytest.approx(sum(r["status"] == "ok" for r in mine) / len(mine), abs=1e-12)
    assert s["name"] == "small" and s["workers"] == 2 and s["complete"] and not s["interrupted"]
    assert s["throughput_runs_per_s"] == pytest.approx(PLANNED / s["wall_s"], rel=1e-9)
    meta = json.loads((small["a"].out / "campaign.json").read_text())
    assert meta["digest"] == small["spec"].digest and meta["planned_rows"] == PLANNED


def test_recordings_kept_for_the_cases_that_are_not_ok(tmp_path, ray_local):
    from shiphil.inspect import metrics_from_recording

    f = tmp_path / "rec.toml"
    f.write_text(f"""name = "rec"
scenario = "{BASE}"
duration_s = 40.0
controllers = ["nftsmc"]
[success]
final_error_m = {{ max = 0.5 }}
[[case]]
"initial_state.x_m" = 20.0        # converges
[[case]]
"initial_state.x_m" = 150.0       # 150 m behind: not within 0.5 m by 40 s
[[case]]
"initial_state.u_m_s" = 1e200     # diverges
""")
    o = run_campaign(load_campaign(f), tmp_path / "out", workers=2, report=False, tty=False)  # default: failures
    rows = read_rows(o.out)
    assert [r["status"] for r in rows] == ["ok", "failed", "error"]
    kept = sorted(p.name for p in (o.out / "recordings").glob("*.rrd"))
    assert kept == ["c0001-nftsmc.rrd", "c0002-nftsmc.rrd"]
    # the recording is of the same run: its metrics, computed from the .rrd, are the table's
    m = metrics_from_recording(o.out / "recordings" / "c0001-nftsmc.rrd")
    assert m["final_error_m"] == pytest.approx(rows[1]["metrics.final_error_m"], rel=1e-9)
    assert m["iae_m_s"] == pytest.approx(rows[1]["metrics.iae_m_s"], rel=1e-9)
    o = run_campaign(load_campaign(f), tmp_path / "none", workers=2, record="none", report=False, tty=False)
    assert not (o.out / "recordings").exists()
    assert without_wall(read_rows(o.out)) == without_wall(rows)  # recording changes nothing in the table


def test_ctrl_c_keeps_finished_rows_and_resume_gives_the_same_table(small):
    st, out = small["stopped"], small["dir"] / "interrupted"
    assert st["rc"] == 130, st["err"]
    last = st["err"].strip().splitlines()[-1]
    assert last.startswith("shiphil: interrupted: ") and f"--out {out} --resume" in last
    part = st["part"]
    assert 0.3 * PLANNED <= len(part) < PLANNED
    full = {(r["case_id"], r["controller"]): r for r in without_wall(read_rows(small["a"].out))}
    assert all(full[(r["case_id"], r["controller"])] == r for r in without_wall(part))  # finished rows are whole
    s = st["summary"]
    assert s["interrupted"] and not s["complete"] and s["runs"] == len(part)
    # --resume runs the rest only, and the table equals the uninterrupted one
    res = st["resumed"]
    assert res.out == out
    assert res.summary["ran_this_time"] == PLANNED - len(part) and res.summary["complete"]
    assert without_wall(st["resumed_rows"]) == without_wall(read_rows(small["a"].out))
    import pyarrow.parquet as pq

    assert pq.read_schema(out / "results.parquet").equals(pq.read_schema(small["a"].out / "results.parquet"))
    # nothing left to run: a second resume runs nothing and changes nothing
    again = st["again"]
    assert again.summary["ran_this_time"] == 0 and without_wall(st["again_rows"]) == without_wall(read_rows(small["a"].out))


def test_existing_results_need_resume_and_the_same_campaign(small, tmp_path):
    from shiphil.campaign_spec import CampaignError

    with pytest.raises(CampaignError, match="already holds results: --resume"):
        run_campaign(small["spec"], small["a"].out, report=False, tty=False)
    other = tmp_path / "other.toml"
    other.write_text(SMALL.replace("max = 20.0", "max = 21.0"))
    with pytest.raises(CampaignError, match="was made by a different campaign"):
        run_campaign(load_campaign(other), small["a"].out, resume=True, report=False, tty=False)


def test_case_over_its_time_limit_is_an_error_row(tmp_path, ray_local):
    f = tmp_path / "slow.toml"
    f.write_text(f'name = "slow"\nscenario = "{BASE}"\nduration_s = 3000.0\ncontrollers = ["nftsmc"]\n'
                 'timeout_s = 0.5\n[grid]\n"environment.current.speed_m_s" = [0.0, 0.1]\n'
                 '[success]\nfinal_error_m = { max = 0.5 }\n')
    t0 = time.perf_counter()
    o = run_campaign(load_campaign(f), tmp_path / "out", workers=2, record="none", report=False, tty=False)
    wall = time.perf_counter() - t0
    rows = read_rows(o.out)
    assert [r["status"] for r in rows] == ["error", "error"]
    assert all(r["error"] == "timed out after 0.5 s" for r in rows)
    assert all(0.5 <= r["wall_s"] < 3.0 for r in rows)
    assert wall < 20.0  # a 3000 s case takes about 5 s: it was stopped, not waited for
    # the report of a campaign none of whose runs finished: every figure drawn, none with a
    # distribution (the log-scaled ones with only a success bound's line raised AttributeError)
    from shiphil.campaign_report import write_report

    write_report(o.out)
    assert (o.out / "report.md").exists() and (o.out / "figures" / "final_error_m.png").stat().st_size > 0


def test_lockstep_campaign(tmp_path, ray_local):
    f = tmp_path / "ls.toml"
    f.write_text(f"""name = "ls"
scenario = "{BASE}"
mode = "lockstep"
duration_s = 4.0
controllers = ["nftsmc", "smc"]
[[case]]
"hil.sensors" = "none"
[[case]]
"hil.sensors" = "none"
"initial_state.u_m_s" = 1e200
[success]
final_error_m = {{ max = 30.0 }}            # offline: 22 m at 4 s
""")
    spec = load_campaign(f)
    o = run_campaign(spec, tmp_path / "out", workers=2, record="failures", report=False, tty=False)
    rows = read_rows(o.out)
    assert [(r["case_id"], r["controller"], r["status"]) for r in rows] == [
        ("c0000", "nftsmc", "ok"), ("c0000", "smc", "ok"), ("c0001", "nftsmc", "error"), ("c0001", "smc", "error")]
    assert list(rows[0])[-1] == RTF_COLUMN
    for r in rows[:2]:
        # the real-time factor is measured: the 4 s of sim time over the emulator loop's wall
        # time, which lies inside the case's (processes' start-up included). How much faster
        # than real time is a speed, the benchmarks' (under the suite's load it was 2.2x once,
        # 5x and more alone)
        assert 4.0 / r["wall_s"] <= r[RTF_COLUMN] < float("inf")
        # with sensors off, lockstep reproduces the offline run (README: to 1.3e-6 m)
        m = run_offline(spec.scenarios[0], r["controller"]).metrics(1.0)
        assert r["metrics.final_error_m"] == pytest.approx(m["final_error_m"], abs=1e-3)
        assert r["metrics.iae_m_s"] == pytest.approx(m["iae_m_s"], rel=1e-4)
    for r in rows[2:]:
        # the emulator dies of the overflow; run_bridge then stops the autopilot, and
        # names whichever child it looks at first (the autopilot, by SIGTERM, when it is
        # reaped before the emulator's exit is seen)
        assert re.fullmatch(r"BridgeError: (plant-emulator failed \(exit 1\): .*|autopilot failed \(exit -15\): .*)",
                            r["error"]), r["error"]
        assert r[RTF_COLUMN] is None and r["metrics.final_error_m"] is None
    assert {p.stem for p in (o.out / "recordings").glob("*.rrd")} == {"c0001-nftsmc", "c0001-smc"}
    s = o.summary
    assert (s["ok"], s["errors"], s["success_rate"]) == (2, 2, {"nftsmc": 0.5, "smc": 0.5})


def test_report_and_campaign_report_command(small, capsys):
    out = small["b"].out
    assert cli.main(["campaign-report", str(out)]) == 0
    printed = capsys.readouterr().out.split()
    figs = {p.split("/")[-1] for p in printed if p.endswith(".png")}
    assert {"success_rate.png", "convergence_time_s.png", "final_error_m.png", "sweep_description.png",
            "sweep_environment.current.speed_m_s.png", "sweep_initial_state.x_m.png"} <= figs
    for name in figs:
        png = (out / "figures" / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    md = (out / "report.md").read_text()
    rows = read_rows(out)
    c = tally([r["status"] for r in rows])
    assert f"ok {c['ok']}, failed {c['failed']}, errors {c['error']}." in md
    worst = md.split("## Worst cases")[1].splitlines()
    first = next(ln for ln in worst if re.match(r"\| c\d{4} \|", ln))
    assert "| error |" in first and "DivergedError" in first and "diverges" in first
    assert cli.main(["campaign-report", str(small["dir"])]) == 2  # not a campaign directory


def test_statuses_are_plain_strings(small):
    import pyarrow.parquet as pq

    t = pq.read_table(small["a"].out / "results.parquet")
    assert str(t.schema.field("status").type) == "string"
    assert set(t.column("status").to_pylist()) <= set(STATUSES)


def test_infeasible_cases_are_reported_not_run_and_not_counted(tmp_path, ray_local):
    """paper_curve's 11 m radius at 1 m/s is beyond a rudder: the feasibility
    check rejects it before the run; with ideal actuators it runs."""
    curve = (SCENARIOS / "paper_curve.toml").as_posix()
    f = tmp_path / "inf.toml"
    f.write_text(f'''name = "inf"
scenario = "{curve}"
duration_s = 30.0
controllers = ["nftsmc"]
seed = 1

[grid]
"actuators" = ["ideal", "propeller_rudder"]
"hil.sensors" = ["none"]

[success]
final_error_m = {{ max = 1e6 }}
''')
    res = run_campaign(load_campaign(f), tmp_path / "out", workers=2, record="none", report=True, tty=False)
    rows = {r["actuators"]: r for r in read_rows(res.out)}
    assert rows["ideal"]["status"] == "ok"
    inf = rows["propeller_rudder"]
    assert inf["status"] == "infeasible" and inf["wall_s"] < 1.0
    assert "radius" in inf["error"] and "propeller_rudder" in inf["error"]
    assert all(inf[c] is None for c in METRIC_COLUMNS)
    s = json.loads((res.out / "summary.json").read_text())
    assert s["infeasible"] == 1 and s["success_rate"] == {"nftsmc": 1.0}
    report = (res.out / "report.md").read_text()
    assert "Infeasible cases (1)" in report and "Success by `actuators`" in report
