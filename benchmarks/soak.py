"""Soak: long runs through ``shiphil run``, watching memory, fds and file sizes.

    python benchmarks/soak.py [--hours 3] [--minutes 10] [--scenario paper_line]
                              [--every 10] [--json OUT.json] [-- EXTRA shiphil run ARGS]

Two phases, each one ``shiphil run`` with a recording (``--rrd`` in a
temporary directory): ``--hours`` simulated hours of lockstep, then
``--minutes`` minutes of real time (0 skips a phase). Every ``--every``
seconds of wall time it samples, for both child processes (the autopilot and
the plant emulator, found by their command lines among the run's
descendants) and for the rest of the tree (the recorders): RSS (psutil, or
/proc/PID/status VmRSS), open fds (/proc/PID/fd), and the sizes of the
recording parts and the history files as they are written. It prints a table
per phase and the RSS slope of each child in MB per hour (least squares after
a warm-up: the first 20 % of the samples, at least 60 s), per simulated hour
in lockstep (the sim time of a sample read from the autopilot's history file,
which grows by one chunk a second: rows / control rate; without one the wall
time is mapped linearly onto the run's duration) and per wall hour in real
time. Then it checks that every step was recorded: the summary's step count
(``pairing.steps``) is duration x control rate.

A third phase (``--fault-hours``, default 3; 0 skips it): lockstep through
the impairment proxy (``--impair``, by default a realistic radio: RADIO) with
faults injected: the autopilot killed with SIGKILL every ``--kill-every``
simulated minutes and restarted with ``--resume-mission`` (the vessel waits
for it, re-sending its state, up to ``hil.lockstep_timeout_s``: 30 s here,
``--lockstep-timeout``, as a restart on a loaded machine can take more than
the default 5 s; the restarts' wall times are reported). The three
processes are started here (not through ``shiphil run``, which ends a run
whose child dies). It reports the same samples and slopes (the autopilot's
RSS across its restarts), that the vessel recorded every step, the re-sends
and re-answers, the restarts, and after each restart the tracking error
(the vessel's truth against the reference at its stamp): its peak, how long
until it is back within the bound (the scenario's convergence band, or the
clean part's max + 0.1 m when that is larger), and whether it stays there.

Arguments after ``--`` go to ``shiphil run`` as they are (e.g. ``--impair``).
Not part of ``make test``: ``make soak`` (SOAK_ARGS to shorten).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RADIO = "loss=2%,delay=5ms,jitter=2ms,dup=1%,reorder=1%,corrupt=0.1%"
ROLES = (("autopilot", "shiphil.autopilot_app"), ("emulator", "shiphil.emulator_app"))
MB = 1024 * 1024

try:
    import psutil
except ImportError:  # /proc instead
    psutil = None


def _children(pid: int) -> list[int]:
    if psutil is not None:
        try:
            return [c.pid for c in psutil.Process(pid).children(recursive=True)]
        except psutil.Error:
            return []
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            for tid in os.listdir(f"/proc/{p}/task"):
                kids = Path(f"/proc/{p}/task/{tid}/children").read_text().split()
                out += [int(k) for k in kids]
                todo += [int(k) for k in kids]
        except OSError:
            pass
    return out


def _cmdline(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return []


def _rss_mb(pid: int) -> float:
    if psutil is not None:
        try:
            return psutil.Process(pid).memory_info().rss / MB
        except psutil.Error:
            return float("nan")
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def _fds(pid: int) -> int:
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return -1


def _arg(cmd: list[str], flag: str) -> str | None:
    return cmd[cmd.index(flag) + 1] if flag in cmd and cmd.index(flag) + 1 < len(cmd) else None


def _size_mb(path: str | None) -> float:
    if not path:
        return 0.0
    total = 0
    for p in (path, path + ".part"):
        try:
            total += os.stat(p).st_size
        except OSError:
            pass
    return total / MB


def _hist_rows(path: str | None, ncols: int) -> int | None:
    """Rows in a .hist stream so far, from its size (header ~ 1-2 kB, 128 B per chunk header)."""
    if not path or not path.endswith(".hist"):
        return None
    try:
        size = os.stat(path).st_size
    except OSError:
        return None
    return max(0, int(size / (ncols * 8.0 + 128.0 / 50)))


def sample(root: int) -> dict:
    kids = _children(root)
    s: dict = {"wall_s": time.monotonic()}
    role_pids = {}
    for pid in kids:
        cmd = _cmdline(pid)
        for role, mod in ROLES:
            if mod in cmd and role not in role_pids:
                role_pids[role] = (pid, cmd)
    others = [p for p in kids if p not in {v[0] for v in role_pids.values()}]
    for role, _ in ROLES:
        pid, cmd = role_pids.get(role, (None, []))
        s[f"{role}_rss_mb"] = _rss_mb(pid) if pid else float("nan")
        s[f"{role}_fds"] = _fds(pid) if pid else -1
        s[f"{role}_rrd_mb"] = _size_mb(_arg(cmd, "--rrd"))
        s[f"{role}_hist_mb"] = _size_mb(_arg(cmd, "--history"))
        s[f"{role}_history"] = _arg(cmd, "--history")
    s["others_rss_mb"] = float(np.nansum([_rss_mb(p) for p in others])) if others else 0.0
    s["others_n"] = len(others)
    return s


def slope_mb_per_h(hours: np.ndarray, mb: np.ndarray) -> float | None:
    ok = np.isfinite(mb) & np.isfinite(hours)
    if ok.sum() < 3:
        return None
    h, m = hours[ok], mb[ok]
    warm = max(int(0.2 * len(h)), int(np.searchsorted(h, h[0] + 60.0 / 3600.0)))
    h, m = h[warm:], m[warm:]
    if len(h) < 3 or np.ptp(h) <= 0:
        return None
    return float(np.polyfit(h, m, 1)[0])


def run_phase(mode: str, duration_s: float, scenario: str, every_s: float, extra: list[str]) -> dict:
    from shipbase.config import load_scenario
    from shipbase.rows import AUTOPILOT_ROW
    from shipbase.resources import scenario_path

    sc = load_scenario(str(scenario_path(scenario)), duration_s=duration_s)
    tmp = Path(tempfile.mkdtemp(prefix="shiphil-soak-"))
    summary = tmp / "summary.json"
    shiphil = Path(sys.executable).with_name("shiphil")
    cmd = [str(shiphil) if shiphil.exists() else sys.executable, *([] if shiphil.exists() else ["-m", "shiphil.cli"]),
           "run", scenario, "--mode", mode, "--duration", repr(duration_s), "--rrd", str(tmp / "soak.rrd"),
           "--summary", str(summary), "--quiet", *extra]
    print(f"soak: {mode}, {duration_s:g} s of {scenario}: {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    samples = []
    try:
        while p.poll() is None:
            s = sample(p.pid)
            s["wall_s"] -= t0
            samples.append(s)
            try:
                p.wait(every_s)
            except subprocess.TimeoutExpired:
                pass
    finally:
        if p.poll() is None:
            p.terminate()
            p.wait(30)
    err = p.stderr.read()
    wall = time.monotonic() - t0
    result = {"mode": mode, "duration_s": duration_s, "wall_s": wall, "exit": p.returncode,
              "rrd_mb": _size_mb(str(tmp / "soak.rrd"))}
    # while both children run: start-up and teardown are not the run
    samples = [s for s in samples if np.isfinite(s["autopilot_rss_mb"]) and np.isfinite(s["emulator_rss_mb"])]
    # the sim time of each sample: the autopilot's history rows, else wall time mapped onto the run
    for s in samples:
        rows = _hist_rows(s.pop("autopilot_history"), len(AUTOPILOT_ROW))
        s.pop("emulator_history")
        s["sim_s"] = rows / sc.control_rate_hz if rows is not None else duration_s * s["wall_s"] / wall
    if mode == "realtime":
        hours = np.array([s["wall_s"] for s in samples]) / 3600.0
        result["slope_axis"] = "MB per wall hour"
    else:
        hours = np.array([s["sim_s"] for s in samples]) / 3600.0
        result["slope_axis"] = "MB per simulated hour"
    for role in ("autopilot", "emulator", "others"):
        result[f"{role}_slope_mb_h"] = slope_mb_per_h(hours, np.array([s[f"{role}_rss_mb"] for s in samples]))
    for role, _ in ROLES:
        rss = [s[f"{role}_rss_mb"] for s in samples if np.isfinite(s[f"{role}_rss_mb"])]
        result[f"{role}_rss_first_max_mb"] = (rss[0], max(rss)) if rss else None
        fds = [s[f"{role}_fds"] for s in samples if s[f"{role}_fds"] >= 0]
        result[f"{role}_fds_first_max"] = (fds[0], max(fds)) if fds else None
    expected = int(round(duration_s * sc.control_rate_hz))
    steps = skipped = None
    if summary.exists():
        summ = json.loads(summary.read_text())
        steps = (summ.get("pairing") or {}).get("steps")
        # realtime: steps a held-up loop missed are skipped, not replayed (counted, no row)
        skipped = (summ.get("timing") or {}).get("steps_skipped", 0)
    result.update(expected_steps=expected, recorded_steps=steps, steps_skipped=skipped,
                  all_steps=steps + skipped == expected if steps else None)
    if p.returncode != 0:
        result["error"] = [ln for ln in err.strip().splitlines() if ln.strip()][-1:] or [f"exit {p.returncode}"]
    result["samples"] = samples
    for f in tmp.iterdir():
        f.unlink()
    tmp.rmdir()
    return result


def _pid_sample(pids: dict[str, int | None], files: dict[str, list[str]]) -> dict:
    s: dict = {"wall_s": time.monotonic()}
    for role, pid in pids.items():
        s[f"{role}_rss_mb"] = _rss_mb(pid) if pid else float("nan")
        s[f"{role}_fds"] = _fds(pid) if pid else -1
    for name, paths in files.items():
        s[f"{name}_mb"] = sum(_size_mb(p) for p in paths)
    return s


def pooled_slope_mb_per_h(hours: np.ndarray, mb: np.ndarray, life: np.ndarray) -> float | None:
    """The RSS slope of a process restarted now and then: one slope for every
    life (``life``: which one each sample is of), each with its own offset,
    after each life's warm-up (its first 20 % of samples, at least 60 s)."""
    num = den = 0.0
    for i in np.unique(life):
        w = (life == i) & np.isfinite(mb) & np.isfinite(hours)
        h, m = hours[w], mb[w]
        if len(h) < 3:
            continue
        warm = max(int(0.2 * len(h)), int(np.searchsorted(h, h[0] + 60.0 / 3600.0)))
        h, m = h[warm:], m[warm:]
        if len(h) < 3:
            continue
        dh = h - h.mean()
        num += float(np.sum(dh * (m - m.mean())))
        den += float(np.sum(dh * dh))
    return num / den if den > 0 else None


def tracking_after_restarts(t: np.ndarray, err: np.ndarray, restarts: list[float], band: float,
                            settle_s: float = 5.0) -> list[dict]:
    """Per restart (mission time of the kill): the peak error from it to the next
    restart (or the end), the time until the error is back within ``band`` for
    good in that window, and whether it is within ``band`` after ``settle_s``."""
    out = []
    edges = [*restarts, math.inf]
    for a, b in zip(edges[:-1], edges[1:]):
        w = (t >= a) & (t < b)
        if not w.any():
            continue
        tw, ew = t[w], err[w]
        above = np.nonzero(ew > band)[0]
        back = 0.0 if len(above) == 0 else (float(tw[above[-1]] - a) if above[-1] + 1 < len(tw) else None)
        late = tw >= a + settle_s
        out.append({"kill_t_s": a, "peak_m": float(ew.max()), "back_within_s": back,
                    "max_after_settle_m": float(ew[late].max()) if late.any() else None,
                    "within": bool(ew[late].max() <= band) if late.any() else None})
    return out


def run_fault_phase(duration_s: float, scenario: str, every_s: float, kill_every_s: float, spec: str,
                    extra: list[str], lockstep_timeout_s: float | None = None) -> dict:
    """Lockstep through the proxy, the autopilot killed and resumed every ``kill_every_s`` (sim)."""
    import signal

    from shipbase.config import load_scenario
    from shipbase.resources import scenario_path
    from shipbase.rows import EMULATOR_ROW
    from shiphil.bridge import free_udp_port
    from shiphil.history import History
    from shiphil.impair_proxy import command as proxy_command

    tmp = Path(tempfile.mkdtemp(prefix="shiphil-soak-"))
    path = str(scenario_path(scenario))
    if lockstep_timeout_s is not None:  # a copy of the scenario waiting that long for a restarted autopilot
        text = Path(path).read_text()
        base = Path(path).parent
        text = "\n".join(f'vessel = "{(base / ln.split(chr(34))[1]).resolve().as_posix()}"'
                         if ln.replace(" ", "").startswith('vessel="') else ln for ln in text.splitlines())
        line = f"lockstep_timeout_s = {lockstep_timeout_s!r}"
        text = text.replace("\n[hil]\n", f"\n[hil]\n{line}\n", 1) if "\n[hil]\n" in text else f"{text}\n[hil]\n{line}\n"
        path = str(tmp / Path(path).name)
        Path(path).write_text(text)
    sc = load_scenario(path, duration_s=duration_s)
    ap_port, px_port = free_udp_port(), free_udp_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    py = sys.executable
    common = ["--config", path, "--mode", "lockstep", "--duration", repr(duration_s), "--link", "mavlink", *extra]
    mission = tmp / "mission.json"
    emu_hist = tmp / "emulator.hist"

    def ap_cmd(i: int) -> list[str]:
        return [py, "-m", "shiphil.autopilot_app", *common, "--connect", f"udpin:127.0.0.1:{ap_port}",
                "--mission-file", str(mission), "--history", str(tmp / f"autopilot{i}.hist"),
                "--rrd", str(tmp / f"autopilot{i}.rrd"), "--new-mission" if i == 0 else "--resume-mission"]

    emu_cmd = [py, "-m", "shiphil.emulator_app", *common, "--connect", f"udpout:127.0.0.1:{px_port}",
               "--history", str(emu_hist), "--rrd", str(tmp / "emulator.rrd")]
    px_cmd = proxy_command(px_port, ap_port, spec, sc.hil.speed_factor, tmp / "impair.json")
    print(f"soak: lockstep with faults, {duration_s:g} s of {scenario} through '{spec}', autopilot killed every "
          f"{kill_every_s:g} s", file=sys.stderr, flush=True)
    errs = {n: open(tmp / f"{n}.err", "wb") for n in ("autopilot", "emulator", "proxy")}
    t0 = time.monotonic()
    aps = [subprocess.Popen(ap_cmd(0), stdout=subprocess.DEVNULL, stderr=errs["autopilot"], env=env)]
    time.sleep(0.05)
    proxy = subprocess.Popen(px_cmd, stdout=subprocess.DEVNULL, stderr=errs["proxy"], env=env)
    from shiphil.impair_proxy import wait_ready

    wait_ready(proxy, tmp / "impair.json")
    emu = subprocess.Popen(emu_cmd, stdout=subprocess.DEVNULL, stderr=errs["emulator"], env=env)
    ncols = len(EMULATOR_ROW)
    samples, kills, gaps = [], [], []
    pending_gap = None  # (rows at the kill, wall time of the kill): until the vessel steps again
    next_kill = kill_every_s
    next_sample = 0.0
    try:
        while emu.poll() is None:
            rows = _hist_rows(str(emu_hist), ncols) or 0
            sim = rows / sc.control_rate_hz
            if pending_gap is not None and rows > pending_gap[0] + 2 * sc.control_rate_hz:  # 2 s on (a chunk a second)
                gaps.append(time.monotonic() - pending_gap[1])
                pending_gap = None
            if sim >= next_kill and sim < duration_s - kill_every_s / 2 and aps[-1].poll() is None:
                aps[-1].send_signal(signal.SIGKILL)
                aps[-1].wait()
                kills.append(sim)
                pending_gap = (rows, time.monotonic())
                aps.append(subprocess.Popen(ap_cmd(len(aps)), stdout=subprocess.DEVNULL, stderr=errs["autopilot"],
                                            env=env))
                next_kill += kill_every_s
            if time.monotonic() - t0 >= next_sample:
                next_sample += every_s
                s = _pid_sample({"autopilot": aps[-1].pid if aps[-1].poll() is None else None, "emulator": emu.pid,
                                 "proxy": proxy.pid},
                                {"emulator_rrd": [str(tmp / "emulator.rrd")], "emulator_hist": [str(emu_hist)],
                                 "autopilot_rrd": [str(tmp / f"autopilot{i}.rrd") for i in range(len(aps))],
                                 "autopilot_hist": [str(tmp / f"autopilot{i}.hist") for i in range(len(aps))]})
                s["wall_s"] -= t0
                s["sim_s"] = sim
                s["life"] = len(aps) - 1
                samples.append(s)
            time.sleep(0.2)
        for p in aps[-1:]:
            p.wait(60)
    finally:
        for p in (*aps, emu):
            if p.poll() is None:
                p.kill()
                p.wait()
        if proxy.poll() is None:
            proxy.terminate()
            proxy.wait(30)
        for f in errs.values():
            f.close()
    wall = time.monotonic() - t0
    result = {"mode": "lockstep-faults", "duration_s": duration_s, "wall_s": wall, "spec": spec,
              "exit": emu.returncode, "autopilot_exit": aps[-1].returncode, "restarts": len(kills),
              "kill_times_s": kills, "slope_axis": "MB per simulated hour",
              "lockstep_timeout_s": sc.hil.lockstep_timeout_s,
              # wall time from a kill until the vessel's history is 2 s further on (restart, resume, ~2 s of steps)
              "restart_wall_s": gaps}
    samples = [s for s in samples if np.isfinite(s["emulator_rss_mb"])]
    hours = np.array([s["sim_s"] for s in samples]) / 3600.0
    for role in ("autopilot", "emulator", "proxy"):
        mb = np.array([s[f"{role}_rss_mb"] for s in samples])
        result[f"{role}_slope_mb_h"] = (slope_mb_per_h(hours, mb) if role != "autopilot" else
                                        pooled_slope_mb_per_h(hours, mb, np.array([s["life"] for s in samples])))
        rss = [s[f"{role}_rss_mb"] for s in samples if np.isfinite(s[f"{role}_rss_mb"])]
        result[f"{role}_rss_first_max_mb"] = (rss[0], max(rss)) if rss else None
        fds = [s[f"{role}_fds"] for s in samples if s[f"{role}_fds"] >= 0]
        result[f"{role}_fds_first_max"] = (fds[0], max(fds)) if fds else None
    expected = int(round(duration_s * sc.control_rate_hz))
    e = History(emu_hist)
    stamps = e["stamp_us"]
    result.update(expected_steps=expected, recorded_steps=int(len(stamps)),
                  all_steps=bool(len(stamps) == expected and np.all(np.diff(stamps) > 0)),
                  lockstep_retransmits=int(e.get("lockstep_retransmits", -1)),
                  lockstep_answers_other=int(e.get("lockstep_answers_other", -1)))
    reans = 0
    for i in range(len(aps)):
        try:
            reans += int(History(tmp / f"autopilot{i}.hist").get("lockstep_reanswers", 0))  # a killed one: none
        except Exception:
            pass
    result["lockstep_reanswers_last_autopilot"] = reans
    proxy_stats = None
    try:
        proxy_stats = json.loads((tmp / "impair.json").read_text())
    except (OSError, ValueError):
        pass
    result["impair"] = {d: proxy_stats[d] for d in ("down", "up")} if proxy_stats else None
    # the tracking error of the vessel's truth against the reference at its stamp
    traj = sc.make_trajectory()
    t = stamps / 1e6
    step = max(1, int(round(sc.control_rate_hz / 10)))  # 10 per second
    ts = t[::step]
    ref = np.array([(r.x, r.y) for r in (traj.sample(float(x)) for x in ts)])
    err = np.hypot(e["x"][::step] - ref[:, 0], e["y"][::step] - ref[:, 1])
    band = sc.metrics.convergence_band_m
    conv = ts >= 60.0  # converged by then (paper_line: ~20 s)
    clean_max = float(err[conv & (ts < (kills[0] if kills else math.inf))].max()) if (conv & (ts < (kills[0] if kills else math.inf))).any() else None
    bound = max(band, clean_max + 0.1) if clean_max is not None else band
    result["error_bound_m"] = bound
    result["clean_max_error_m"] = clean_max
    result["after_restarts"] = tracking_after_restarts(ts, err, kills, bound)
    result["all_back_within"] = all(r["within"] is not False for r in result["after_restarts"])
    tail = [ln for ln in (tmp / "emulator.err").read_text(errors="replace").splitlines() if ln.strip()]
    if emu.returncode != 0:
        result["error"] = tail[-1:] or [f"exit {emu.returncode}"]
        result["autopilot_stderr_tail"] = (tmp / "autopilot.err").read_text(errors="replace").splitlines()[-8:]
    result["samples"] = samples
    del e
    shutil.rmtree(tmp, ignore_errors=True)
    return result


def _m(v) -> str:
    return "n/a" if v is None else f"{v:.3f} m"


def _secs(v) -> str:
    return "never" if v is None else f"{v:.1f} s"


def _slope(v) -> str:
    return "n/a" if v is None else f"{v:+.1f}"


def _sample_lines(res: dict, third: str, third_key: str) -> list[str]:
    """The samples' table, about 20 rows and the last: time, memory and files of each process;
    ``third``/``third_key``: the heading and the sample's key of the third process's RSS."""
    w = max(7, len(third))
    lines = [f"{'wall s':>8} {'sim s':>8} {'ap MB':>7} {'emu MB':>7} {third:>{w}} {'ap fd':>5} {'emu fd':>6} "
             f"{'ap rrd':>7} {'emu rrd':>7} {'ap hist':>7} {'emu hist':>8}"]
    ss = res["samples"]
    step = max(1, len(ss) // 20)
    for s in ss[::step] + ([ss[-1]] if ss and (len(ss) - 1) % step else []):
        lines.append(f"{s['wall_s']:8.0f} {s['sim_s']:8.0f} {s['autopilot_rss_mb']:7.1f} {s['emulator_rss_mb']:7.1f} "
                     f"{s[third_key]:{w}.1f} {s['autopilot_fds']:5d} {s['emulator_fds']:6d} "
                     f"{s['autopilot_rrd_mb']:7.1f} {s['emulator_rrd_mb']:7.1f} {s['autopilot_hist_mb']:7.1f} "
                     f"{s['emulator_hist_mb']:8.1f}")
    return lines


def fault_table(res: dict) -> str:
    lines = _sample_lines(res, "proxy MB", "proxy_rss_mb")
    f = _slope

    lines.append(f"RSS slope ({res['slope_axis']}, after warm-up): autopilot {f(res['autopilot_slope_mb_h'])} "
                 f"(each life its own offset), emulator {f(res['emulator_slope_mb_h'])}, proxy {f(res['proxy_slope_mb_h'])}")
    lines.append(f"steps recorded by the vessel: {res['recorded_steps']} of {res['expected_steps']}; restarts "
                 f"{res['restarts']}; re-sent states {res['lockstep_retransmits']}; re-answers (the last autopilot's: a killed "
                 f"one leaves no counters) {res['lockstep_reanswers_last_autopilot']}; answers to other states ignored "
                 f"{res['lockstep_answers_other']}; wall {res['wall_s']:.0f} s; exit {res['exit']}"
                 + (f" ({res['error'][0]})" if "error" in res else ""))
    if res.get("impair"):
        lines.append("proxy: " + "; ".join(f"{d}: " + ", ".join(f"{k} {res['impair'][d][k]}" for k in
                                                                 ("pushed", "dropped", "duplicated", "reordered",
                                                                  "corrupted")) for d in ("down", "up")))
    lines.append(f"tracking error bound {res['error_bound_m']:.3f} m (clean part's max "
                 f"{res['clean_max_error_m'] if res['clean_max_error_m'] is None else round(res['clean_max_error_m'], 3)} m)")
    for r in res["after_restarts"]:
        lines.append(f"  killed at t = {r['kill_t_s']:.1f} s: peak {r['peak_m']:.3f} m, back within the bound after "
                     f"{_secs(r['back_within_s'])}"
                     f", max after 5 s {_m(r['max_after_settle_m'])}: "
                 f"{ {True: 'ok', False: 'NOT within', None: 'no data'}[r['within']]}")
    if res.get("restart_wall_s"):
        g = res["restart_wall_s"]
        lines.append(f"restart (kill -> vessel 2 s on), wall s: median {np.median(g):.1f}, max {max(g):.1f} "
                     f"(hil.lockstep_timeout_s {res['lockstep_timeout_s']:g})")
    for ln in res.get("autopilot_stderr_tail", []):
        lines.append(f"  autopilot: {ln}")
    return "\n".join(lines)


def table(res: dict) -> str:
    lines = _sample_lines(res, "rec MB", "others_rss_mb")
    f = _slope

    lines.append(f"RSS slope ({res['slope_axis']}, after warm-up): autopilot {f(res['autopilot_slope_mb_h'])}, "
                 f"emulator {f(res['emulator_slope_mb_h'])}, recorders {f(res['others_slope_mb_h'])}")
    lines.append(f"steps recorded: {res['recorded_steps']} of {res['expected_steps']}"
                 + (f" ({res['steps_skipped']} skipped by a held-up loop)" if res.get("steps_skipped") else "")
                 + f"; recording {res['rrd_mb']:.1f} MB; "
                 f"wall {res['wall_s']:.0f} s; exit {res['exit']}" + (f" ({res['error'][0]})" if "error" in res else ""))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    extra: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    ap = argparse.ArgumentParser(prog="soak", description=__doc__.split("\n\n")[0])
    ap.add_argument("--hours", type=float, default=3.0, help="simulated hours of lockstep (0: none)")
    ap.add_argument("--minutes", type=float, default=10.0, help="minutes of real time (0: none)")
    ap.add_argument("--scenario", default="paper_line")
    ap.add_argument("--every", type=float, default=10.0, help="seconds between samples")
    ap.add_argument("--json", help="write the results (with every sample) here")
    ap.add_argument("--fault-hours", type=float, default=3.0,
                    help="simulated hours of lockstep through the impairment proxy with the autopilot killed (0: none)")
    ap.add_argument("--kill-every", type=float, default=10.0, help="simulated minutes between two kills")
    ap.add_argument("--impair", default=RADIO, help=f"the fault phase's impairment (default {RADIO!r})")
    ap.add_argument("--lockstep-timeout", type=float, default=30.0,
                    help="hil.lockstep_timeout_s of the fault phase: how long the vessel waits for a restarted "
                         "autopilot (default 30 s: a loaded machine's start-up; 0 keeps the scenario's)")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    results = []
    if args.fault_hours > 0:
        results.append(run_fault_phase(args.fault_hours * 3600.0, args.scenario, args.every, args.kill_every * 60.0,
                                       args.impair, extra, args.lockstep_timeout or None))
        print(f"\nlockstep with impairment and faults, {args.fault_hours:g} simulated h\n"
              + fault_table(results[-1]), flush=True)
    if args.hours > 0:
        results.append(run_phase("lockstep", args.hours * 3600.0, args.scenario, args.every, extra))
        print(f"\nlockstep, {args.hours:g} simulated h\n" + table(results[-1]), flush=True)
    if args.minutes > 0:
        results.append(run_phase("realtime", args.minutes * 60.0, args.scenario, args.every, extra))
        print(f"\nrealtime, {args.minutes:g} min\n" + table(results[-1]), flush=True)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
    bad = [r for r in results if r["exit"] != 0 or r["all_steps"] is False or r.get("all_back_within") is False]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
