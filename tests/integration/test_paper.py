"""Tests for shiphil.paper: the comparison figures and the results files.

Short real runs (a few seconds of simulated time) keep the whole file fast;
the figures' content is checked by eye, here only that they are real PNGs.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

from shipbase.resources import config_file
from shiphil.metrics import METRIC_KEYS
from shiphil.paper import _robust_range, make_paper, plot_comparison
from shiphil.progress import Progress

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
LINE = config_file("scenarios/paper_line.toml")
SUFFIXES = ("trajectory", "position", "position_error", "velocity_error", "controls")


def assert_png(path, min_bytes=5_000):
    assert path.is_file(), path
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, f"{path.name} is not a PNG"
    assert len(data) > min_bytes, f"{path.name} is only {len(data)} bytes"


def test_plot_comparison_needs_a_run(tmp_path):
    with pytest.raises(ValueError):
        plot_comparison({}, "none", tmp_path, "x")


def test_robust_range_clips_short_spikes():
    y = np.concatenate([[1e3] * 5, np.sin(np.linspace(0, 50, 5000))])
    lo, hi = _robust_range([y], symmetric=True)
    assert lo == -hi and 1.0 < hi < 2.0
    lo, hi = _robust_range([y + 10.0], symmetric=False)
    assert lo == 0.0 and 11.0 < hi < 13.0  # includes 0, spike clipped


def test_make_paper_short(tmp_path, monkeypatch):
    # The default scenarios are the shipped ones, found from any CWD.
    # make_paper draws through plot_comparison: each call's paths are checked (the five
    # figures of a scenario and variant, named by stem and figure, in the directory
    # make_paper creates: it does not exist yet), the PNGs themselves below
    import shiphil.paper as paper

    calls = []

    def spy(runs, title, out_dir, stem):
        paths = plot_comparison(runs, title, out_dir, stem)
        calls.append((sorted(runs), Path(out_dir), stem, paths))
        return paths

    monkeypatch.setattr(paper, "plot_comparison", spy)
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "paper" / "out"
    prog = Progress(32.0, "paper", io.StringIO(), delay_s=0.0, interval_s=0.0, tty=False)
    res = make_paper(out, duration_s=4.0, progress=prog)
    assert [c[2] for c in calls] == ["paper_line", "paper_line_robust", "paper_curve", "paper_curve_robust"]
    for labels, out_dir, stem, paths in calls:
        assert labels == ["NFTSMC", "SMC"] and out_dir == out
        assert [p.name for p in paths] == [f"{stem}_{s}.png" for s in SUFFIXES]
        assert all(p.parent == out for p in paths)
    # one line over the batch: 2 scenarios x 2 variants x 2 controllers x 4 s
    assert prog.lines[-1].startswith("paper: run 8/8 paper_curve_robust smc: 32.0 / 32 s sim (100%)")
    assert len(prog.lines) == 10

    assert set(res) == {"paper_line", "paper_curve"}
    for scen in res.values():
        assert set(scen) == {"paper", "robust"}
        for var in scen.values():
            assert set(var) == {"nftsmc", "smc"}
            for m in var.values():
                assert list(m) == list(METRIC_KEYS)

    for stem in ("paper_line", "paper_curve", "paper_line_robust", "paper_curve_robust"):
        for s in SUFFIXES:
            assert_png(out / f"{stem}_{s}.png")

    md = (out / "results.md").read_text(encoding="utf-8")
    assert "| metric | NFTSMC | SMC |" in md
    for key in METRIC_KEYS:
        assert key in md
    assert "configs/scenarios/paper_line.toml" in md
    assert "configs/scenarios/paper_curve.toml" in md
    assert "50 Hz" in md
    assert md.count("| metric |") == 4
    assert "paper variant" in md and "robust variant" in md

    loaded = json.loads((out / "results.json").read_text(encoding="utf-8"))
    assert loaded == json.loads(json.dumps(res))
    for name in ("paper_line", "paper_curve"):
        for var in ("paper", "robust"):
            assert set(loaded[name][var]) == {"nftsmc", "smc"}
            assert loaded[name][var]["smc"]["final_error_m"] > 0.0
        # the two variants are different controllers
        assert loaded[name]["paper"]["nftsmc"] != loaded[name]["robust"]["nftsmc"]


def test_make_paper_one_controller_and_actuators(tmp_path, monkeypatch):
    """One controller: make_paper draws a single run; drawn here under a label of no known
    controller (the fallback style): the five figures are real PNGs. (Drawing costs 0.5 s
    of CPU a figure: one single-run set, not a second one in a test of its own.)"""
    import shiphil.paper as paper

    drawn = []

    def relabelled(runs, title, out_dir, stem):
        assert list(runs) == ["NFTSMC"]
        paths = plot_comparison({"other": runs["NFTSMC"]}, title, out_dir, stem)
        drawn.extend(paths)
        return paths

    monkeypatch.setattr(paper, "plot_comparison", relabelled)
    res = make_paper(
        tmp_path,
        scenarios=(str(LINE),),
        controllers=("nftsmc",),
        actuators="propeller_rudder",
        duration_s=2.0,
        variants=("paper",),  # both variants: test_make_paper_short
    )
    assert list(res) == ["paper_line"] and list(res["paper_line"]) == ["paper"]
    assert list(res["paper_line"]["paper"]) == ["nftsmc"]
    md = (tmp_path / "results.md").read_text(encoding="utf-8")
    assert "propeller_rudder" in md and "| metric | NFTSMC |" in md
    assert [p.name for p in drawn] == [f"paper_line_{s}.png" for s in SUFFIXES]
    for p in drawn:
        assert_png(p)
