"""The bridge's merge of the processes' recordings (shiphil/bridge.py ``_merge_parts``): a
process that recorded nothing is said, never a missing or partial recording in silence."""

from __future__ import annotations

import rerun as rr

from shiphil.bridge import _merge_parts
from tests.conftest import verify_rrd


def _part(path, name: str) -> None:
    """A small real recording, as a process's recorder writes one."""
    rec = rr.RecordingStream("shiphil", recording_id="merge-test")
    rec.save(str(path))
    for k in range(3):
        rec.set_time("sim", duration=0.02 * k)
        rec.log(f"/{name}/x", rr.Scalars(float(k)))
    rec.flush()
    rec.disconnect()


def test_no_part_is_said_and_writes_nothing(tmp_path):
    parts = [tmp_path / "autopilot.rrd", tmp_path / "emulator.rrd"]
    msg, stayed = _merge_parts(parts, tmp_path / "run.rrd")
    assert msg == f"no recording written to {tmp_path / 'run.rrd'}: no process recorded anything (each stopped, " \
                  "or was never started, before it recorded)"
    assert not stayed and not (tmp_path / "run.rrd").exists()


def test_a_missing_part_is_named_and_the_rest_merged(tmp_path):
    parts = [tmp_path / "autopilot.rrd", tmp_path / "emulator.rrd", tmp_path / "impair.rrd"]
    _part(parts[0], "autopilot")
    _part(parts[2], "impair")
    out = tmp_path / "run.rrd"
    msg, stayed = _merge_parts(parts, out)
    assert msg == f"{out} holds autopilot, impair only: emulator recorded nothing" and not stayed
    verify_rrd(out)
    assert not any(p.exists() for p in parts)  # merged: the parts go, as after a whole run


def test_every_part_merged_says_nothing(tmp_path):
    parts = [tmp_path / "autopilot.rrd", tmp_path / "emulator.rrd"]
    for p in parts:
        _part(p, p.stem)
    assert _merge_parts(parts, tmp_path / "run.rrd") == (None, False)
    verify_rrd(tmp_path / "run.rrd")
