"""shiphil inspect read a chunk at a time gives the output the whole-file read gave
(shiphil.inspect._inspect_text_loaded, the former inspect_text), on an offline
recording (one chunk per entity) and on a bridge recording (two processes' parts
merged, tens of chunks per entity: the window-by-window join is exercised)."""

from __future__ import annotations

import pytest

from shipbase.config import load_scenario
from shipbase.resources import config_file
from shiphil.inspect import RecordingError, _inspect_text_loaded, inspect_text, scan_recording
from shiphil.offline import run_offline

from liveruns import RECORDED_S, recorded_lockstep

SCENARIO = config_file("scenarios/paper_line.toml")


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """An offline recording, and the bridge recording test_recording reads (liveruns.py:
    60 s of paper_line in lockstep, NFTSMC, sensor noise off), made once for the session."""
    d = tmp_path_factory.mktemp("rec")
    s = load_scenario(SCENARIO, duration_s=20.0)
    off = d / "offline.rrd"
    run_offline(s, "smc", rrd=str(off))
    return {"offline": off, "bridge": recorded_lockstep(tmp_path_factory)["rrd"]}


@pytest.mark.parametrize("kind", ["offline", "bridge"])
@pytest.mark.parametrize("band", [1.0, 0.3])
def test_streaming_inspect_text_is_the_whole_file_one(recordings, kind, band, monkeypatch):
    import shiphil.inspect as ins

    p = recordings[kind]
    expected = _inspect_text_loaded(p, band)
    monkeypatch.setattr(ins, "_scan_loaded", lambda *a: pytest.fail("read whole, not in chunks"))
    assert inspect_text(p, band) == expected


def test_bridge_recording_reads_back_every_step(recordings):
    s = scan_recording(recordings["bridge"])
    assert s["steps"] == int(round(RECORDED_S * 50.0))
    assert s["mode"] == "lockstep"  # from the autopilot's /static/autopilot_run (was "bridge" for both clocks)


def _synthetic(path, cut_base, cut_truth):
    """A recording written as a bridge's parts are: the autopilot's entities in chunks
    cut at ``cut_base``, then the vessel's cut elsewhere; held stamps (repeated
    sim_times) straddle the cuts; a gap in the truth drops those steps."""
    import numpy as np
    import rerun as rr

    rng = np.random.default_rng(2)
    n = 1200
    step = np.r_[0, np.where(rng.random(n - 1) < 0.15, 0, 1)]
    step[cut_base[1] - 1: cut_base[1] + 2] = 0  # a held run across a chunk boundary
    stamp_ns = np.cumsum(step) * 20_000_000
    t_loop = np.arange(n) * 0.02
    truth_t = np.unique(stamp_ns)
    truth_t = truth_t[(truth_t < 5_000_000_000) | (truth_t > 5_400_000_000)]
    ts = truth_t / 1e9
    rec = rr.RecordingStream("shiphil", recording_id="synthetic-chunks")
    rec.save(str(path))
    rec.log("/static/scenario", rr.TextDocument("# Scenario synthetic_line"), static=True)
    base_cols = {"/reference/x_d": 10 * t_loop, "/reference/y_d": t_loop, "/control/mission_time": t_loop,
                 "/control/saturated": (rng.random(n) < 0.2).astype(float)}
    truth_cols = {"/truth/x": 10 * ts + 2 * np.exp(-ts), "/truth/y": ts + 0.1 * np.sin(ts),
                  "/actuators/tau_u": rng.normal(0, 1e4, len(ts)), "/actuators/tau_r": rng.normal(0, 1e3, len(ts))}
    for cols, times, cuts in ((base_cols, stamp_ns, cut_base), (truth_cols, truth_t, cut_truth)):
        for lo, hi in zip([0, *cuts], [*cuts, len(times)]):
            for ent, v in cols.items():
                rec.send_columns(ent, indexes=[rr.TimeColumn("sim_time", duration=times[lo:hi] / 1e9)],
                                 columns=rr.Scalars.columns(scalars=v[lo:hi]))
            rec.flush()
    rec.send_columns("/log/events", indexes=[rr.TimeColumn("sim_time", duration=[3.0, 1.0, 2.0])],
                     columns=rr.TextLog.columns(text=["ALARM: c", "mode: CONTROL (NFTSMC) at t = 0", "ALARM: b"],
                                                level=["WARN", "INFO", "WARN"]))
    rec.flush()
    rec.disconnect()


@pytest.mark.parametrize("cuts", [([100, 233, 600, 601, 1000], [50, 400, 700]), ([7, 8, 9, 1190], [1, 2, 900])])
def test_windows_across_chunks_join_as_the_whole_file(tmp_path, cuts, monkeypatch):
    import rerun.chunk as rc

    import shiphil.inspect as ins

    monkeypatch.setattr(ins, "_scan_loaded", lambda *a: pytest.fail("read whole, not in chunks"))

    p = tmp_path / "synthetic.rrd"
    _synthetic(p, *cuts)
    store = rc.RrdReader(str(p)).store()
    assert sum(1 for _ in store.stream().filter(content="/reference/x_d", is_static=False)) >= 3
    for band in (1.0, 0.05):
        assert inspect_text(p, band) == _inspect_text_loaded(p, band)
    sc = scan_recording(p)
    assert sc["alarms"] == ["ALARM: b", "ALARM: c"] and sc["controller"] == "nftsmc"


def test_streaming_errors_are_one_line(tmp_path):
    with pytest.raises(RecordingError, match="file not found"):
        inspect_text(tmp_path / "nope.rrd")
    p = tmp_path / "junk.rrd"
    p.write_bytes(b"\x00" * 64)
    with pytest.raises(RecordingError) as ei:
        inspect_text(p)
    assert str(ei.value).startswith(f"{p}:") and "\n" not in str(ei.value)
