"""Navigation EKF benchmark: step time, accuracy, consistency, closed loop.

Prints the numbers and writes them to ``benchmarks/results/navfilter.json``.
Asserts nothing (the tests in tests/unit/test_navfilter.py do).

1. Step time of :meth:`autopilot.navfilter.NavEkf.step` (target: median
   <= 30 us with the six basic measurements x, y, psi, u, v, r), per call,
   over a realistic sequence of noisy samples; the median over all calls, the
   p99, and the best of the repeats' medians (the machine is shared: the best
   repeat is the least disturbed).
2. Open-loop accuracy against the plant (the tests' harness): RMS error of
   the raw samples and of the estimate per state, both sensor profiles;
   equivalent-current and disturbance recovery.
3. Consistency: NIS per group over a Monte Carlo of 20 seeds.
4. Closed loop: the NFTSMC through the autopilot core (shiphil.offline) on
   paper_line, can_line and paper_curve, fed the true state, the raw samples,
   the complementary filter or the EKF, with the sensor profiles of
   shiphil/sensor_profiles.py (benchmarks/navfilter_closed_loop.py has the
   full matrix with SMC).

``--quick``: the step time only (the other sections of the JSON are kept).
"""

from __future__ import annotations

import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

sys.path.insert(0, str(ROOT / "benchmarks"))

from autopilot.navfilter import NavEkf, NavMeasurement, NavNoise, NavTuning  # noqa: E402
from plant_emulator.environment import EnvironmentModel  # noqa: E402
from plant_emulator.model import Loads, ShipParams, ShipState, rk4_step  # noqa: E402
from plant_emulator.sensors import get_profile  # noqa: E402
from shipbase.angles import ssa  # noqa: E402
from shipbase.config import load_vessel  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "navfilter.json"
VESSEL = load_vessel(ROOT / "configs" / "vessels" / "do_monohull.toml")
STATES = ("x", "y", "psi", "u", "v", "r")


# ------------------------------------------------------------------ 1. step time
def _samples(n: int, with_accel: bool, pos_every: int = 1, kinematic: bool = False) -> list[tuple]:
    """(sample, tau_u, tau_r) of a ship at about 8 m/s with standalone-GNSS noise (seeded).

    Default: the ship integrated by the plant's RK4 under the forces the filter
    is given (surge 8 d11 + 2e4 sin(0.05 t) N, yaw 4e5 sin(0.05 t) N m), as
    in the autopilot. ``kinematic``: the sequence of the previous benchmark, a
    turning ship drawn kinematically (r = 0.02 sin(0.05 t), v = 0) with no yaw
    moment given: inconsistent with the model, so the load-noise adaptation
    works on most steps (its cost).
    """
    rng = np.random.default_rng(0)
    prof = get_profile("standalone-gnss")
    sig = [prof.pos_sigma_m] * 2 + [prof.heading_sigma_rad, prof.vel_sigma_m_s, prof.vel_sigma_m_s,
                                    prof.yaw_rate_sigma_rad_s] + [prof.accel_sigma_m_s2] * 2
    par = ShipParams.from_config(VESSEL)
    out = []
    x = y = 0.0
    ship = ShipState(0.0, 0.0, 0.3, 8.0, 0.0, 0.0)
    prev = ship
    for k in range(n):
        t = 0.02 * k
        w = (rng.standard_normal(8) * sig).tolist()
        if kinematic:
            r = 0.02 * math.sin(0.05 * t)
            psi = 0.3 + 0.4 * (1 - math.cos(0.05 * t))
            x += 0.02 * 8.0 * math.cos(psi)
            y += 0.02 * 8.0 * math.sin(psi)
            tau_u, tau_r = 8.0 * VESSEL.d11_kg_s, 0.0
            z = NavMeasurement(x + w[0], y + w[1], psi + w[2], 8.0 + w[3], w[4], r + w[5],
                               w[6] if with_accel else None, w[7] if with_accel else None)
        else:
            tau_u = 8.0 * VESSEL.d11_kg_s + 2e4 * math.sin(0.05 * t)
            tau_r = 4e5 * math.sin(0.05 * t)
            ax = (ship.u - prev.u) / 0.02 - ship.r * ship.v
            ay = (ship.v - prev.v) / 0.02 + ship.r * ship.u
            z = NavMeasurement(ship.x + w[0], ship.y + w[1], ssa(ship.psi + w[2]), ship.u + w[3], ship.v + w[4],
                               ship.r + w[5], ax + w[6] if with_accel else None, ay + w[7] if with_accel else None)
            prev = ship
            ship = rk4_step(par, ship, 0.02, lambda _, tu=tau_u, tr=tau_r: Loads(tu, tr))
        if k % pos_every:
            z = z._replace(x=None, y=None)
        out.append((z, tau_u, tau_r))
    return out


def step_time(label: str, zs: list[tuple], repeats: int = 7) -> dict:
    """Per-call wall time of ``step`` over the sequence ``zs`` of (sample, tau_u, tau_r);
    each sample is fused with the forces applied over the period before it."""
    ekf = NavEkf.from_vessel(VESSEL, NavNoise.from_profile(get_profile("standalone-gnss")), 0.02)
    per_call: list[float] = []
    medians: list[float] = []
    cpu: list[float] = []
    seq = [(zs[k][0], zs[k - 1][1], zs[k - 1][2]) for k in range(1, len(zs))]
    active = 0
    for _ in range(repeats):
        st = ekf.initial(zs[0][0])
        times = []
        pc = time.perf_counter_ns
        for z, tu, tr in seq:
            t0 = pc()
            st, out = ekf.step(st, z, tu, tr)
            times.append(pc() - t0)
            active += max(out.noise_scale) > 1.0
        times = [t / 1e3 for t in times[200:]]  # after the start-up transient
        per_call += times
        medians.append(statistics.median(times))
        # the thread's CPU time per call over a batch: what preemption by other jobs does not inflate
        st = ekf.initial(zs[0][0])
        c0 = time.thread_time_ns()
        for z, tu, tr in seq:
            st, _ = ekf.step(st, z, tu, tr)
        cpu.append((time.thread_time_ns() - c0) / len(seq) / 1e3)
    per_call.sort()
    res = {
        "median_us": statistics.median(per_call),
        "p99_us": per_call[int(0.99 * (len(per_call) - 1))],
        "best_repeat_median_us": min(medians),
        "cpu_time_per_call_us": statistics.median(cpu),
        "calls": len(per_call),
        "adaptation_active_fraction": active / (repeats * len(seq)),
    }
    print(f"step {label}: median {res['median_us']:.1f} us, p99 {res['p99_us']:.1f} us, best repeat median "
          f"{res['best_repeat_median_us']:.1f} us, CPU time {res['cpu_time_per_call_us']:.1f} us per call "
          f"({res['calls']} calls; adaptation active on {100 * res['adaptation_active_fraction']:.0f} % of "
          "the steps)   target median <= 30 us")
    return res


def bench_step() -> dict:
    n = 3000
    return {
        "six (x, y, psi, u, v, r)": step_time("six (x, y, psi, u, v, r)", _samples(n, False)),
        "eight (+ ax, ay)": step_time("eight (+ ax, ay)", _samples(n, True)),
        "six, position 1 in 5": step_time("six, position 1 in 5", _samples(n, False, 5)),
        "six, kinematic sequence (adaptation active)": step_time(
            "six, kinematic sequence (adaptation active)", _samples(n, False, kinematic=True)),
        "load_average_1min": os.getloadavg()[0],
        "cpus": os.cpu_count(),
    }


# ------------------------------------------------------------------ 2. open-loop accuracy
def _rms(a) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


def open_loop() -> dict:
    """RMS errors, step-to-step noise (RMS of the first difference of the estimation
    error: what the yaw law turns into rudder demand), load and current recovery."""
    from tests.test_navfilter import SineSurge, errors, simulate

    out: dict = {}
    cases = {
        "calm": EnvironmentModel(),
        "paper": EnvironmentModel(surge_N=1e4, sway_N=1e2, yaw_Nm=1e3),
        "paper_hard+current": EnvironmentModel(surge_N=1e5, sway_N=1e2, yaw_Nm=1e6, current_speed_m_s=0.5,
                                               current_direction_rad=2.0),
    }
    for profile in ("standalone-gnss", "rtk-ins"):
        for cname, env in cases.items():
            for accel in (False, True):
                run = simulate(profile, T=90.0, seed=3, env=env, accel=accel)
                e_f, e_m = errors(run, run.est), errors(run, run.raw)
                row = {"bias_norm_m": float(np.hypot(*run.bias))}
                row["pos_rms_m"] = {"raw": _rms(np.hypot(e_m[:, 0], e_m[:, 1])),
                                    "ekf": _rms(np.hypot(e_f[:, 0], e_f[:, 1]))}
                b = run.bias
                row["pos_about_bias_rms_m"] = {"raw": _rms(np.hypot(e_m[:, 0] - b[0], e_m[:, 1] - b[1])),
                                               "ekf": _rms(np.hypot(e_f[:, 0] - b[0], e_f[:, 1] - b[1]))}
                for i, s in enumerate(STATES[2:], start=2):
                    row[f"{s}_rms"] = {"raw": _rms(e_m[:, i]), "ekf": _rms(e_f[:, i])}
                    row[f"{s}_step_rms"] = {"raw": _rms(np.diff(e_m[:, i])), "ekf": _rms(np.diff(e_f[:, i]))}
                late = run.t >= 30.0
                row["d_err_rms"] = {k: _rms(run.d_est[late, i] - run.d_true[late, i])
                                    for i, k in enumerate(("d_u_N", "d_v_N", "d_r_Nm"))}
                row["d_true_rms"] = {k: _rms(run.d_true[late, i]) for i, k in enumerate(("d_u_N", "d_v_N", "d_r_Nm"))}
                row["noise_scale_max"] = [float(x) for x in np.max([o.noise_scale for o in run.outs[1:]], axis=0)]
                row["alarms"] = sum(len(o.alarms) for o in run.outs[1:])
                key = f"{profile} / {cname} / {'with' if accel else 'without'} accelerations"
                out[key] = row
                print(f"{key}: bias {row['bias_norm_m']:.3f} m; position RMS raw {row['pos_rms_m']['raw']:.3f} "
                      f"ekf {row['pos_rms_m']['ekf']:.3f} m (about the bias: raw "
                      f"{row['pos_about_bias_rms_m']['raw']:.3f}, ekf {row['pos_about_bias_rms_m']['ekf']:.3f}); "
                      f"alarms {row['alarms']}")
                print("    RMS " + ", ".join(f"{s} {row[s + '_rms']['raw']:.3g} -> {row[s + '_rms']['ekf']:.3g}"
                                             for s in STATES[2:])
                      + "; d error RMS " + ", ".join(f"{k} {v:.3g}" for k, v in row["d_err_rms"].items()))
                print("    step-to-step " + ", ".join(
                    f"{s} {row[s + '_step_rms']['raw']:.2g} -> {row[s + '_step_rms']['ekf']:.2g}" for s in STATES[2:])
                      + f"; noise scale max {', '.join(f'{x:.3g}' for x in row['noise_scale_max'])}")
    # current: constant 0.5 m/s with the ship turning; an instantaneous 0.5 m/s step
    env = EnvironmentModel(current_speed_m_s=0.5, current_direction_rad=2.0)
    cur = {}
    for profile in ("standalone-gnss", "rtk-ins"):
        for accel in (False, True):
            run = simulate(profile, T=90.0, seed=2, env=env, accel=accel, moment=lambda t: 5e5 * math.sin(0.05 * t))
            late = run.t >= 60.0
            err = np.hypot(*(run.cur_est[late] - run.cur_true[late]).T)
            stp = simulate(profile, T=70.0, seed=4, env=SineSurge(t_on=30.0, speed_m_s=0.5, direction_rad=-1.0),
                           accel=accel)
            e_s = np.hypot(*(stp.cur_est - stp.cur_true).T)
            bad = np.where((stp.t >= 30.0) & (e_s > 0.1))[0]
            settle = float(stp.t[bad[-1]] - 30.0) if len(bad) else 0.0
            rej = sum(len(o.rejected) for o in stp.outs[1:])
            alarms = sum(len(o.alarms) for o in stp.outs[1:])
            key = f"{profile} / {'with' if accel else 'without'} accelerations"
            cur[key] = {"max_err_after_60s_m_s": float(err.max()), "rms_err_after_60s_m_s": _rms(err),
                        "step_settle_to_0.1_m_s_s": settle, "step_rejections": rej, "step_alarms": alarms}
            print(f"current 0.5 m/s, {key}: error after 60 s max {err.max():.4f} RMS {_rms(err):.4f} m/s; "
                  f"step: within 0.1 m/s after {settle:.1f} s ({rej} rejected samples, {alarms} alarms)")
    out["current"] = cur
    # yaw load steps the filter is not told about
    yaw = {}
    for profile in ("standalone-gnss", "rtk-ins"):
        for load in (1e3, 1e5, 1e6):
            class YawStep(SineSurge):
                def paper_forces(self, t, load=load):
                    return (0.0, 0.0, load if t >= 20.0 else 0.0)

            run = simulate(profile, T=40.0, seed=21, env=YawStep(), accel=False, moment=lambda t: 0.0)
            win = (run.t >= 20.0) & (run.t < 30.0)
            lst = (run.t >= 28.0) & (run.t < 32.0)
            lam = np.array([o.noise_scale.d_r for o in run.outs[1:]])
            calm = run.t[1:][lam > 2.0]
            row = {"r_err_rms_over_raw_10s": _rms(run.est[win, 5] - run.truth[win, 5])
                   / _rms(run.raw[win, 5] - run.truth[win, 5]),
                   "d_r_mean_28_32s_Nm": float(np.mean(run.d_est[lst, 2])),
                   "alarms": sum(len(o.alarms) for o in run.outs[1:]),
                   "calm_again_after_s": float(calm.max() - 20.0) if len(calm) else 0.0}
            yaw[f"{profile} / {load:g} N m"] = row
            print(f"yaw load step {load:g} N m, {profile}: r error RMS over the 10 s after / raw "
                  f"{row['r_err_rms_over_raw_10s']:.2f}, d_r mean at 28-32 s {row['d_r_mean_28_32s_Nm']:.4g}, "
                  f"alarms {row['alarms']}, adaptation back below 2 after {row['calm_again_after_s']:.1f} s")
    out["yaw_step"] = yaw
    return out


# ------------------------------------------------------------------ 3. NIS
def nis_monte_carlo() -> dict:
    """NIS means over 40 seeds x 8 s (after 4 s), the truth's loads and current random
    walks with the filter's own densities (as tests/unit/test_navfilter.py), and calm."""
    from tests.test_navfilter import RandomWalkEnv, simulate

    tn = NavTuning()
    res = {}
    for ename in ("random walks with the filter's densities", "calm"):
        for profile in ("standalone-gnss", "rtk-ins"):
            nis = {g: [] for g in ("position", "heading", "velocity", "yaw_rate", "accel")}
            for seed in range(40):
                env = RandomWalkEnv(tn, 500 + seed, 12.0) if ename != "calm" else EnvironmentModel()
                run = simulate(profile, T=12.0, seed=100 + seed, physics_step_s=0.02, env=env)
                for g in nis:
                    nis[g] += [getattr(o.nis, g) for o, t in zip(run.outs, run.t) if t >= 4.0]
            means = {g: float(np.mean(v)) for g, v in nis.items()}
            res[f"{profile} / {ename}"] = means
            print(f"NIS mean over 40 seeds, {profile}, {ename}: "
                  + ", ".join(f"{g} {m:.3f}" for g, m in means.items()) + "  (dof 2, 1, 2, 1, 2)")
    return res


# ------------------------------------------------------------------ 4. closed loop
def bench_closed_loop() -> dict:
    """Through the autopilot core and the offline runner (benchmarks/navfilter_closed_loop.py):
    the state filter fed the vessel's sensors; sensors "none" is the true state."""
    from navfilter_closed_loop import fmt, run_case

    res = {}
    for scenario in ("paper_line", "can_line", "paper_curve"):
        for profile, filters in (("none", ("none",)), ("standalone-gnss", ("none", "complementary", "ekf")),
                                 ("rtk-ins", ("none", "ekf"))):
            for filt in filters:
                r = run_case((scenario, profile, "nftsmc", filt, {}))
                res[f"{scenario} / {profile} / {filt}"] = r
                print("closed loop " + fmt(r))
    return res


def main() -> None:
    print(f"python {sys.version.split()[0]}, numpy {np.__version__}")
    res = {}
    if "--quick" in sys.argv and RESULTS.exists():  # keep the other sections of the last full run
        res = json.loads(RESULTS.read_text())
    res["step_time"] = bench_step()
    if "--quick" not in sys.argv:
        res["open_loop"] = open_loop()
        res["nis"] = nis_monte_carlo()
        res["closed_loop"] = bench_closed_loop()
    res["python"] = sys.version.split()[0]
    res["numpy"] = np.__version__
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(res, indent=2, sort_keys=False) + "\n")
    print(f"wrote {RESULTS.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
