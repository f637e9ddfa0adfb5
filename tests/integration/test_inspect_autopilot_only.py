"""A real vessel's run is recorded by the autopilot alone (no plant emulator, no truth):
``shiphil inspect`` refused it ("no /truth/x samples") though it held every control step,
its alarms and its failsafes. It now reads the tracking from the autopilot's estimate and
says so in a line of its own. Checked on a by-hand pair (the README's two commands), each
process recording itself: with exact sensors the estimate is the truth at every step, so
the autopilot's recording alone gives the merged run's metrics."""

from __future__ import annotations

import subprocess
import sys

import pytest

from conftest import scenario_path
from shiphil.inspect import ESTIMATE_NOTE, inspect_text, metrics_from_recording, scan_recording
from shiphil.recording import merge


def test_an_autopilots_recording_alone_is_inspected_from_its_estimate(tmp_path):
    sc = str(scenario_path("paper_line"))
    # one recording id for both, as shiphil run gives them: their files merge into one run
    common = ["--config", sc, "--mode", "lockstep", "--duration", "10", "--sensors", "none",
              "--recording-id", "autopilot-only-test"]
    ap = subprocess.Popen([sys.executable, "-m", "shiphil.autopilot_app", *common, "--connect", "udpin:127.0.0.1:0",
                           "--port-file", str(tmp_path / "port"), "--rrd", str(tmp_path / "ap.rrd")],
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    emu = subprocess.Popen([sys.executable, "-m", "shiphil.emulator_app", *common, "--connect", "udpout:127.0.0.1:0",
                            "--connect-port-file", str(tmp_path / "port"), "--rrd", str(tmp_path / "emu.rrd")],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    for p in (ap, emu):
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    alone = tmp_path / "ap.rrd"
    merge([alone, tmp_path / "emu.rrd"], tmp_path / "both.rrd")
    text = inspect_text(alone)
    assert f"  truth      {ESTIMATE_NOTE}" in text.splitlines() and "  control    500 steps at 50 Hz" in text, text
    assert ESTIMATE_NOTE not in inspect_text(tmp_path / "both.rrd")  # with the vessel's truth: from it
    got, want = scan_recording(alone), scan_recording(tmp_path / "both.rrd")
    assert not got["truth"] and want["truth"] and got["steps"] == want["steps"] == 500
    # exact sensors, ideal actuators: the estimate is the truth, to MAVLink's float32 positions
    # (1e-5 m at 100 m: 2e-9 of the IAE here)
    for k, v in want["metrics"].items():
        assert got["metrics"][k] == (pytest.approx(v, rel=1e-6, abs=1e-9) if isinstance(v, float) else v), k
    whole = metrics_from_recording(alone)  # the recording read whole (compare, report): the same
    assert whole.keys() == got["metrics"].keys()
    for k, v in got["metrics"].items():
        assert whole[k] == (pytest.approx(v, rel=1e-9, abs=1e-12) if isinstance(v, float) else v), k
    # the vessel's recording alone has no control steps: said as such
    with pytest.raises(ValueError, match="the vessel's recording alone"):
        scan_recording(tmp_path / "emu.rrd")
