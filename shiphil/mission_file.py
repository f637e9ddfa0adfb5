"""The mission state file: what a restarted autopilot needs to go on with its
mission instead of starting it over (README "Mission clock and restarts").

A small JSON file, written (atomically) when the mission's t = 0 is known and
again when the mission is finished::

    {"format": "shiphil-mission/1", "scenario": "paper_line", "vessel_system_id": 1,
     "mission_start_usec": 123456789, "duration_s": 60.0, "finished": false,
     "frame": {"offset_m": [0.0, 0.0], "origin": [24.588, 118.097, 0.0]}}

``frame`` (once known): the offset from the vessel's local frame to ours and our
plane's origin, so a resumed mission keeps its frame (``frame_of``).

``mission_start_usec`` is the vessel's ``time_usec`` of mission t = 0: the
mission clock is the vessel's, so it survives our restart (not the vessel's).

The rule at start (``start_rule``): an unfinished mission in the file is never
silently started over: ``--resume-mission`` continues it, ``--new-mission``
starts another, neither is an error (exit 2) naming the file and the options.
``hil.mission_start_usec`` in the config resumes that start without a file.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from shipbase.errors import UsageError

FORMAT = "shiphil-mission/1"


def read(path: str | Path) -> dict | None:
    """The mission file's content, None when there is none; UsageError (one line) when unreadable."""
    p = Path(path)
    if not p.exists():
        return None
    try:
        d = json.loads(p.read_text())
        if d.get("format") != FORMAT:
            raise ValueError(f"format {d.get('format')!r}, expected {FORMAT!r}")
        start = d["mission_start_usec"]
        if type(start) is not int:
            raise ValueError(f"mission_start_usec {start!r} is not a stamp (us)")
        if not isinstance(d.get("finished"), bool):
            raise ValueError(f"finished {d.get('finished')!r} is not true/false")
        fr = d.get("frame")
        if fr is not None:
            off, org = fr["offset_m"], fr["origin"]
            if not (len(off) == 2 and len(org) == 3 and all(isinstance(v, (int, float)) and v == v
                                                            for v in (*off, *org))):
                raise ValueError(f"frame {fr!r} is not an offset (n, e) and an origin (lat, lon, alt)")
        return d
    except (OSError, ValueError, KeyError, AttributeError) as exc:
        raise UsageError(f"mission file {p}: not a mission file ({exc}): --new-mission to start over") from None


def write(path: str | Path, scenario, start_usec: int, finished: bool = False, frame=None) -> None:
    """``frame``: (offset (n, e) m, origin (lat, lon, alt)) once known."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    d = {"format": FORMAT, "scenario": scenario.name, "vessel_system_id": scenario.hil.vessel_system_id,
         "mission_start_usec": int(start_usec), "duration_s": scenario.duration_s, "finished": finished}
    if frame is not None:
        d["frame"] = {"offset_m": [float(v) for v in frame[0]], "origin": [float(v) for v in frame[1]]}
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(d, indent=1) + "\n")
    os.replace(tmp, p)


def start_rule(path: str | None, resume: bool, new: bool, scenario) -> int | None:
    """The mission start stamp to resume (None: a new mission), or UsageError."""
    cfg = scenario.hil.mission_start_usec
    if new:
        return None
    d = read(path) if path else None
    if d is not None and not d["finished"]:
        if d["vessel_system_id"] != scenario.hil.vessel_system_id:
            raise UsageError(f"mission file {path}: a mission of vessel system {d['vessel_system_id']}, "
                             f"not {scenario.hil.vessel_system_id}: --new-mission to start one for this vessel")
        if not resume and cfg is None:
            raise UsageError(
                f"mission file {path}: an unfinished mission ({d['scenario']}, started at vessel time "
                f"{d['mission_start_usec'] / 1e6:.3f} s): --resume-mission to continue it, "
                "--new-mission to start over")
        if cfg is None or resume:
            return d["mission_start_usec"]
    if cfg is not None:
        return cfg
    if resume:
        if not path:
            raise UsageError("--resume-mission needs --mission-file PATH (or hil.mission_start_usec)")
        if d is None:
            raise UsageError(f"--resume-mission: no mission file {path}")
        raise UsageError(f"--resume-mission: the mission in {path} is finished (--new-mission to start another)")
    return None


def frame_of(path: str | None, start_usec: int | None):
    """The frame (offset, origin) of the mission resumed from ``path`` at ``start_usec``
    (None: not resumed from this file, or its frame not known yet)."""
    if not path or start_usec is None:
        return None
    d = read(path)
    if d is None or d["mission_start_usec"] != start_usec or d.get("frame") is None:
        return None
    return tuple(d["frame"]["offset_m"]), tuple(d["frame"]["origin"])
