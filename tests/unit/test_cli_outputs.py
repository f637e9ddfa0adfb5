"""``shiphil run``'s outputs and options checked before the run (in this process,
tests/unit/cli_inproc.py): an output path that cannot be written, an option offline has
no use for, a plant that diverges, the alarms of a bridge run said on the console."""

from __future__ import annotations

import json

import pytest

from shiphil import cli
from shipbase.errors import ALARM_PREFIX
from tests.conftest import scenario_copy
from tests.unit.cli_inproc import run_cli


def _one_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize("kind", ["file_as_dir", "proc", "a_dir"])
@pytest.mark.parametrize("option", ["--summary", "--rrd"])
def test_an_output_that_cannot_be_written_is_one_line_before_the_run(kind, option, tmp_path, capsys, monkeypatch):
    """Before: the run went to its end, then a FileExistsError or FileNotFoundError traceback,
    exit 1, and the results were lost. Now: one line naming the option and the path, exit 2,
    nothing run (no table printed)."""
    (tmp_path / "f.toml").write_text("")
    path = {"file_as_dir": tmp_path / "f.toml" / "out.x", "proc": "/proc/shiphil-test/out.x",
            "a_dir": tmp_path}[kind]
    rc, out, err = run_cli(["run", "paper_line", "--duration", "1", "--quiet", option, path], capsys, monkeypatch)
    line = _one_line(err)
    assert rc == 2 and line.startswith(f"shiphil: error: {option} {path}: ") and out == "", (rc, out, err)
    assert {"file_as_dir": "f.toml is not a directory", "proc": "cannot be written",
            "a_dir": "is a directory"}[kind] in line


def test_check_writable_keeps_an_existing_file_and_leaves_no_probe(tmp_path):
    kept = tmp_path / "kept.json"
    kept.write_text("old")
    cli.check_writable(kept, "--summary")
    assert kept.read_text() == "old"
    new = tmp_path / "a" / "b" / "new.json"
    cli.check_writable(new, "--summary")
    assert not new.exists() and new.parent.is_dir()  # the directory made, as the write would


@pytest.mark.parametrize("flags", [["--profile", "hil"], ["--link", "can"], ["--new-mission"], ["--resume-mission"],
                                   ["--signing-key", "k.key"], ["--impair", "loss=5%"]])
def test_a_link_option_offline_is_refused_not_ignored(flags, capsys, monkeypatch):
    rc, out, err = run_cli(["run", "paper_line", "--duration", "1", "--quiet", "--no-record", *flags], capsys, monkeypatch)
    assert rc == 2 and out == ""
    assert _one_line(err).startswith(f"shiphil: error: {flags[0]}: realtime or lockstep only (mode 'offline' has no ")


def test_a_diverging_offline_run_is_one_line_exit_1(tmp_path, capsys, monkeypatch):
    """A spin of 1e6 rad/s passes the schema; the plant overflows in its first step. Before:
    a FloatingPointError traceback; now one line, exit 1 (a run that failed, not a usage
    mistake). Campaign rows name it too (DivergedError: ..., tests/integration/test_campaign.py)."""
    p = scenario_copy(tmp_path, "paper_line").read_text().replace("r_rad_s = 0.0", "r_rad_s = 1e6")
    (tmp_path / "spin.toml").write_text(p)
    rc, out, err = run_cli(["run", tmp_path / "spin.toml", "--quiet", "--no-record"], capsys, monkeypatch)
    assert rc == 1 and _one_line(err) == "shiphil: error: plant state became non-finite at t = 0.02 s", err


def test_a_bridge_runs_alarms_are_said_and_summarised(tmp_path, capsys, monkeypatch):
    """The children's stderr is read only at the end of a bridge run, so their alarms were
    seen only in the recording: a rover left disarmed in HOLD ended with exit 0 and "0
    failsafe events". Now each alarm is a console line (at most MAX_ALARMS_SAID, then how
    many more), the summary line counts them and the summary JSON lists them all. The
    bridge and its summary are replaced here by what they return (the extraction from a
    real stderr: shiphil.bridge.alarm_lines, below)."""
    import shiphil.bridge as bridge

    texts = [f"vessel disarmed at t = {5 * i}.0 s: neutral command" for i in range(cli.MAX_ALARMS_SAID + 3)]
    stderr = "autopilot: connected\n" + "".join(f"{ALARM_PREFIX}{t}\n" for t in texts) + "autopilot: done\n"
    assert bridge.alarm_lines(stderr) == texts
    summ = {"scenario": "paper_line", "controller": "nftsmc", "mode": "lockstep", "metrics": {},
            "timing": {"realtime_factor": 50.0, "lateness_ms": {"p99": 0.0}, "compute_us": {"p99": 100.0}},
            "link": {"rx_frames": 10, "bad_frames": 0, "tx_commands": 5, "failsafe_events": 0},
            "alarms": bridge.alarm_lines(stderr)}
    monkeypatch.setattr(bridge, "run_bridge", lambda *a, **k: {})
    monkeypatch.setattr(bridge, "summarise", lambda *a, **k: dict(summ))
    monkeypatch.setattr("shiphil.metrics.format_metrics_table", lambda rows: "(table)")
    out_json = tmp_path / "s.json"
    rc, out, err = run_cli(["run", "paper_line", "--mode", "lockstep", "--duration", "1", "--quiet", "--no-record",
                            "--summary", out_json], capsys, monkeypatch)
    assert rc == 0, err
    said = [ln for ln in err.splitlines() if ln.startswith("alarm: ")]
    assert said[:-1] == [f"alarm: {t}" for t in texts[:cli.MAX_ALARMS_SAID]]
    assert said[-1].startswith("alarm: ... and 3 more")
    assert f"0 failsafe events, {len(texts)} alarms" in out
    assert json.loads(out_json.read_text())["alarms"] == texts


@pytest.mark.parametrize("argv", [["report", "RUN.rrd", "--out", "{file}"], ["report", "RUN.rrd", "--out", "/proc/shiphil-x"],
                                  ["inspect", "RUN.rrd", "--json", "{file}/x.json"],
                                  ["inspect", "RUN.rrd", "--json", "/proc/shiphil-x/x.json"],
                                  ["paper", "--out", "{file}/paper"], ["paper", "--runs", "/proc/shiphil-x"]])
def test_the_other_commands_outputs_are_checked_first(argv, tmp_path, capsys, monkeypatch):
    """report --out, inspect --json, paper --out/--runs: a path that cannot be written was a
    FileExistsError or FileNotFoundError traceback (exit 1) after the work; now one line
    naming the option, exit 2, before the recording is even read (RUN.rrd does not exist)."""
    f = tmp_path / "a_file"
    f.write_text("")
    argv = [a.replace("{file}", str(f)) for a in argv]
    option = next(a for a in argv if a.startswith("--"))
    rc, out, err = run_cli(argv, capsys, monkeypatch)
    line = _one_line(err)
    assert rc == 2 and line.startswith(f"shiphil: error: {option} "), (rc, err)
    assert "is not a directory" in line or "cannot be written" in line
