"""shiphil.progress: the progress line of long runs, on a scripted clock."""

from __future__ import annotations

import io

import pytest

from shiphil.progress import Progress, make


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def run(p: Progress, clock: Clock, total: float, wall: float, steps: int = 200) -> None:
    """Report ``steps`` evenly spaced sim times over ``wall`` seconds of wall time."""
    for k in range(1, steps + 1):
        clock.t = wall * k / steps
        p.update(total * k / steps)
    p.done()


def test_a_short_run_prints_nothing():
    out, clock = io.StringIO(), Clock()
    p = Progress(100.0, "short", out, clock=clock, tty=False)
    run(p, clock, 100.0, wall=2.5)  # under the 3 s delay
    assert out.getvalue() == "" and p.lines == []


def test_plain_lines_every_tenth_at_most_every_interval_with_speed_and_eta():
    out, clock = io.StringIO(), Clock()
    p = Progress(150.0, "paper_line nftsmc lockstep", out, clock=clock, tty=False)
    run(p, clock, 150.0, wall=50.0)  # 3x real time, a tenth every 5 s
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue()
    # nothing before 3 s (the first tenth, 5 s); then one line per tenth
    assert 9 <= len(lines) <= 10, lines
    assert lines[0].startswith("paper_line nftsmc lockstep: 15.0 / 150 s sim (10%), 3x real time, ETA 45 s")
    assert lines[-1] == "paper_line nftsmc lockstep: 150.0 / 150 s sim (100%), 3x real time, done in 50 s"


def test_fast_tenths_are_rate_limited():
    out, clock = io.StringIO(), Clock()
    p = Progress(1000.0, "fast", out, clock=clock, tty=False, delay_s=0.0, interval_s=2.0)
    run(p, clock, 1000.0, wall=6.0)  # a tenth every 0.6 s
    stamps = [float(line.split("done in ")[-1].split(" s")[0]) if "done" in line else None
              for line in out.getvalue().splitlines()]
    assert 3 <= len(stamps) <= 5  # at most one line per 2 s, and the final one


def test_terminal_rewrites_one_line_and_ends_it_once():
    out, clock = io.StringIO(), Clock()
    p = Progress(60.0, "x", out, clock=clock, tty=True)
    run(p, clock, 60.0, wall=30.0)
    text = out.getvalue()
    assert text.count("\n") == 1 and text.endswith("\n")
    parts = [s for s in text.rstrip("\n").split("\r") if s]
    assert 10 <= len(parts) <= 15  # every 2 s from 3 s to 30 s, and the final state
    assert parts[-1].strip().endswith("done in 30 s")
    # a shorter line blanks what is left of the longer one before it
    assert all(len(b) >= len(a.rstrip()) for a, b in zip(parts, parts[1:]))


def test_interrupted_run_ends_on_what_it_reached():
    out, clock = io.StringIO(), Clock()
    p = Progress(100.0, "x", out, clock=clock, tty=False)
    for k in range(1, 41):
        clock.t = k * 0.5
        p.update(k * 1.0)  # 2x real time, stopped at 40 %
    p.done()
    last = out.getvalue().splitlines()[-1]
    assert last.startswith("x: 40.0 / 100 s sim (40%), 2x real time, ETA 30 s")


def test_the_pace_excludes_the_start_up_and_the_end_is_end_to_end():
    out, clock = io.StringIO(), Clock()
    p = Progress(20.0, "rt", out, clock=clock, tty=False)
    clock.t = 5.0  # 5 s of process start-up before the first sim time is known
    for k in range(0, 41):
        clock.t = 5.0 + 0.25 * k
        p.update(0.5 * k)  # then 2x real time
    p.done()
    lines = out.getvalue().splitlines()
    assert lines[0] == "rt: 2.0 / 20 s sim (10%), 2x real time, ETA 9 s"
    assert lines[-1] == "rt: 20.0 / 20 s sim (100%), 1.33x real time, done in 15 s"


def test_a_batch_adds_the_stage_offsets():
    out, clock = io.StringIO(), Clock()
    p = Progress(200.0, "paper", out, clock=clock, tty=False, delay_s=0.0, interval_s=0.0)
    for i in range(2):
        st = p.stage(100.0 * i, f"run {i + 1}/2")
        for k in range(1, 11):
            clock.t += 1.0
            st.update(10.0 * k)
        st.done()  # a stage never ends the batch's line
    p.done()
    lines = out.getvalue().splitlines()
    assert lines[0] == "paper: run 1/2: 20.0 / 200 s sim (10%), 10x real time, ETA 18 s"
    assert lines[-1] == "paper: run 2/2: 200.0 / 200 s sim (100%), 10x real time, done in 20 s"
    assert len(lines) == 10


def test_make_takes_a_flag_or_a_reporter():
    assert make(False, 10.0, "x") is None and make(None, 10.0, "x") is None
    assert isinstance(make(True, 10.0, "x"), Progress)
    p = Progress(1.0)
    assert make(p, 10.0, "x") is p


def test_offline_run_reports_its_sim_time():
    from shipbase.config import load_scenario
    from shipbase.resources import config_file
    from shiphil.offline import run_offline

    s = load_scenario(config_file("scenarios/paper_line.toml"), duration_s=4.0)
    out, clock = io.StringIO(), Clock()

    def tick() -> float:  # every report takes 0.1 s of "wall time"
        clock.t += 0.1
        return clock.t

    p = Progress(4.0, "line", out, clock=tick, tty=False, delay_s=0.0, interval_s=0.0)
    run_offline(s, "nftsmc", progress=p)
    lines = out.getvalue().splitlines()
    # reported every 50 steps (1 s of sim at 50 Hz; the first tenth was at 0.02 s) and at the end
    sims = [float(line.split(": ")[1].split(" /")[0]) for line in lines]
    assert sims == pytest.approx([1.02, 2.02, 3.02, 4.0], abs=0.06)
    assert lines[-1].startswith("line: 4.0 / 4 s sim (100%)")


@pytest.mark.parametrize("cmd", [["run", "paper_line"], ["paper"], ["demo"]])
def test_quiet_flag(cmd):
    from shiphil.cli import build_parser

    assert build_parser().parse_args([*cmd, "--quiet"]).quiet is True
    assert build_parser().parse_args(cmd).quiet is False
