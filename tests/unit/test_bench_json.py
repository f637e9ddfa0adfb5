"""The benchmark plumbing: the JSON of `make bench` (benchmarks/benchjson.py),
the README's tables rendered from it (benchmarks/readme_table.py), the
lockstep profile's timeline split and the floor's ping-pong. Nothing here
asserts a speed."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))

import benchjson  # noqa: E402
import lockstep_profile  # noqa: E402
import readme_table  # noqa: E402
import udp_floor  # noqa: E402


def _results() -> benchjson.Results:
    r = benchjson.Results()
    r.section_name = "micro"
    r.record("micro.a", 6.123456, "us", "a step", target=("<", 20.0))
    r.record("micro.b", 25.0, "us", "b step", target=("<=", 20.0))
    r.record("micro.c", 3.0, "us", "c, no target")
    r.section_name = "lockstep"
    r.record("lockstep.x", 91.5, "x", "real time", target=(">=", 50.0), runs=[90.1, 91.5, 93.2])
    r.record("lockstep.same", True, "", "tables equal", target=("==", True))
    r.record("lockstep.info", 4.2, "us", "shown without a target", readme=True)
    return r


def test_targets_and_rounding():
    r = _results()
    e = r.entries
    assert e["micro.a"]["value"] == 6.123 and e["micro.a"]["met"] is True
    assert e["micro.a"]["target"] == {"op": "<", "value": 20.0}
    assert e["micro.b"]["met"] is False
    assert e["micro.c"]["met"] is None and e["micro.c"]["target"] is None and e["micro.c"]["readme"] is False
    assert e["lockstep.x"]["met"] is True and e["lockstep.x"]["detail"] == {"runs": [90.1, 91.5, 93.2]}
    assert e["lockstep.same"]["met"] is True
    assert e["lockstep.info"]["readme"] is True
    assert e["lockstep.x"]["section"] == "lockstep"
    assert benchjson.met(None, {"op": "<", "value": 1}) is None
    assert benchjson.rounded(float("nan")) is None
    assert benchjson.rounded({"a": [1.23456789, 2]}) == {"a": [1.235, 2]}
    with pytest.raises(ValueError):
        r.record("bad", 1.0, target=("~", 1.0))


def test_written_json_has_machine_and_no_absolute_paths(tmp_path):
    r = _results()
    r.argv = ["--json", str(tmp_path / "out.json"), "--lockstep", "3"]
    r.detail("profile", {"x": 1.23456})
    out = r.write(tmp_path / "out.json")
    text = out.read_text()
    data = json.loads(text)
    assert data["schema"] == 1
    m = data["machine"]
    for key in ("cpu_model", "cores", "python", "os", "arch"):
        assert key in m
    run = data["run"]
    assert run["started_utc"].endswith("Z") and "commit" in run["git"]
    assert run["command"] == "benchmarks/run.py --json out.json --lockstep 3"
    assert list(data["results"]) == list(r.entries)  # the order they were recorded in
    assert data["details"]["profile"] == {"x": 1.235}
    assert str(ROOT) not in text and str(tmp_path) not in text


def test_a_run_records_the_machines_cpu_and_what_the_hypervisor_took(monkeypatch):
    """busy and steal seconds from /proc/stat over the run, and the stolen share: the timing
    figures of a shared virtual machine are only comparable at a similar share."""
    real = benchjson.cpu_times
    ticks = iter([(100.0, 10.0), (130.0, 30.0)])
    monkeypatch.setattr(benchjson, "cpu_times", lambda: next(ticks))
    r = benchjson.Results()
    assert r.to_dict()["run"]["cpu"] == {"busy_s": 30.0, "steal_s": 20.0, "steal_share": 0.4}
    assert benchjson.cpu_share(None, (1.0, 1.0)) is None
    now = real()
    if os.path.exists("/proc/stat"):  # Linux: real counters, growing
        busy, steal = now
        assert busy > 0 and steal >= 0
        later = real()
        assert later[0] >= busy and later[1] >= steal
    text = readme_table._provenance({"machine": {"cores": 2}, "run": {"cpu": {"busy_s": 30.0, "steal_s": 20.0,
                                                                                  "steal_share": 0.4}}})
    assert "the hypervisor took 40 % of the CPU the run wanted (20 s stolen against 30 s run)" in text


def test_render_tables_from_json():
    data = _results().to_dict()
    md = readme_table.render(data)
    assert "| Benchmark | Value | Target | Met |" in md
    assert "| a step | 6.12 us | < 20 us | yes |" in md
    assert "| b step | 25.0 us | <= 20 us | **no** |" in md
    assert "| real time | 91.5x | >= 50x | yes |" in md
    assert "| tables equal | yes | = yes | yes |" in md
    assert "| shown without a target | 4.20 us |  |  |" in md
    assert "c, no target" not in md
    assert md.index("Micro-benchmarks") < md.index("Lockstep against")
    assert "Targets not met: 1 of 4." in md
    assert data["machine"]["cpu_model"] in md


def test_splice_touches_only_the_marked_section():
    readme = f"# Title\n\nintro\n\n{readme_table.BEGIN}\nold figures\n{readme_table.END}\n\nafter\n"
    new = readme_table.splice(readme, "NEW")
    assert new == f"# Title\n\nintro\n\n{readme_table.BEGIN}\nNEW\n{readme_table.END}\n\nafter\n"
    assert readme_table.splice(new, "NEW") == new
    with pytest.raises(readme_table.RenderError):
        readme_table.splice("no markers", "x")
    with pytest.raises(readme_table.RenderError):
        readme_table.splice(f"{readme_table.END}\n{readme_table.BEGIN}\n", "x")


def test_cli_check_then_render(tmp_path):
    js = tmp_path / "latest.json"
    js.write_text(json.dumps(_results().to_dict()))
    md = tmp_path / "README.md"
    md.write_text(f"top\n{readme_table.BEGIN}\nold\n{readme_table.END}\nbottom\n")
    args = ["--json", str(js), "--readme", str(md)]
    assert readme_table.main([*args, "--check"]) == 1
    assert "old" in md.read_text()
    assert readme_table.main(args) == 0
    assert readme_table.main([*args, "--check"]) == 0
    text = md.read_text()
    assert text.startswith("top\n") and text.endswith("bottom\n") and "| a step |" in text
    assert readme_table.main(["--json", str(tmp_path / "missing.json"), "--readme", str(md)]) == 2


def test_repository_readme_has_the_markers_once():
    text = (ROOT / "README.md").read_text()
    assert text.count(readme_table.BEGIN) == 1 and text.count(readme_table.END) == 1
    assert text.index(readme_table.BEGIN) < text.index(readme_table.END)


def test_profile_timeline_split():
    """Stamps of three steps: emulator sends a state, the autopilot reads it,
    sends its command, the emulator reads it; a heartbeat between is ignored."""
    S, C, HB = 33, lockstep_profile.COMMAND_ID, 0
    emu, ap = [], []
    t = 1_000_000
    for k in range(3):
        emu.append((t, 1, S))
        ap.append((t + 10_000, -1, S))
        ap.append((t + 110_000, 1, C))
        ap.append((t + 120_000, 1, HB))
        emu.append((t + 130_000, -1, C))
        t += 200_000
    emu.append((t, 1, 24))  # the next state, led by GPS_RAW_INT
    tl = lockstep_profile._timeline({"events": ap, "reset_ns": 0}, {"events": emu, "reset_ns": 0})
    assert tl["handover_state"]["median_us"] == 10.0
    assert tl["autopilot_path"]["median_us"] == 100.0
    assert tl["handover_command"]["median_us"] == 20.0
    assert tl["emulator_path"]["median_us"] == 70.0
    assert tl["step"]["median_us"] == 200.0 and tl["step"]["n"] == 3


def test_floor_ping_pong_runs_on_loopback():
    out, back = udp_floor.lockstep_sizes()
    assert 100 <= out <= 300 and 40 <= back <= 120
    r = udp_floor.measure("blocking", None, steps=50, warmup=5, repeats=1, out=out, back=back)
    assert r["steps"] == 50 and r["median_us"] > 0 and r["placement"] == "unpinned"
