"""Navigation EKF benchmark: step time, accuracy, consistency, closed loop.

Prints the numbers and writes them to ``benchmarks/results/navfilter.json``.
Asserts nothing (the tests in tests/test_navfilter.py do).

1. Step time of :meth:`autopilot.navfilter.NavEkf.step` (target: median
   <= 30 us with the six basic measurements x, y, psi, u, v, r), per call,
   over a realistic sequence of noisy samples; the median over all calls, the
   p99, and the best of the repeats' medians (the machine is shared: the best
   repeat is the least disturbed).
2. Open-loop accuracy against the plant (the tests' harness): RMS error of
   the raw samples and of the estimate per state, both sensor profiles;
   equivalent-current and disturbance recovery.
3. Consistency: NIS per group over a Monte Carlo of 20 seeds.
4. Closed loop: the NFTSMC on the paper scenarios fed the true state (the
   reference), the raw samples, the complementary filter or the EKF, with the
   sensor profiles of plant_emulator/sensors.py (position error to the
   truth, saturation).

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

from autopilot.controller import Measured, make_controller  # noqa: E402
from autopilot.estimator import ComplementaryFilter  # noqa: E402
from autopilot.navfilter import NavEkf, NavMeasurement, NavNoise, NavTuning  # noqa: E402
from plant_emulator.actuators import ActuatorCommand  # noqa: E402
from plant_emulator.environment import EnvironmentModel  # noqa: E402
from plant_emulator.model import Loads, ShipParams, ShipState, rk4_step  # noqa: E402
from plant_emulator.plant import Plant  # noqa: E402
from plant_emulator.sensors import Origin, SensorModel, get_profile  # noqa: E402
from shiphil.angles import ssa  # noqa: E402
from shiphil.config import load_scenario, load_vessel  # noqa: E402
from shiphil.metrics import tracking_metrics  # noqa: E402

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
    from tests.test_navfilter import SineSurge, errors, simulate

    out: dict = {}
    cases = {
        "calm": EnvironmentModel(),
        "paper_hard+current": EnvironmentModel(surge_N=1e5, sway_N=1e2, yaw_Nm=1e6, current_speed_m_s=0.5,
                                               current_direction_rad=2.0),
    }
    for profile in ("standalone-gnss", "rtk-ins"):
        for cname, env in cases.items():
            for accel in (True, False):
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
                late = run.t >= 30.0
                row["d_err_rms"] = {k: _rms(run.d_est[late, i] - run.d_true[late, i])
                                    for i, k in enumerate(("d_u_N", "d_v_N", "d_r_Nm"))}
                row["d_true_rms"] = {k: _rms(run.d_true[late, i]) for i, k in enumerate(("d_u_N", "d_v_N", "d_r_Nm"))}
                key = f"{profile} / {cname} / {'with' if accel else 'without'} accelerations"
                out[key] = row
                print(f"{key}: bias {row['bias_norm_m']:.3f} m; position RMS raw {row['pos_rms_m']['raw']:.3f} "
                      f"ekf {row['pos_rms_m']['ekf']:.3f} m (about the bias: raw "
                      f"{row['pos_about_bias_rms_m']['raw']:.3f}, ekf {row['pos_about_bias_rms_m']['ekf']:.3f})")
                print("    " + ", ".join(f"{s} {row[s + '_rms']['raw']:.3g} -> {row[s + '_rms']['ekf']:.3g}"
                                         for s in STATES[2:])
                      + "; d error RMS " + ", ".join(f"{k} {v:.3g}" for k, v in row["d_err_rms"].items()))
    # current: constant 0.5 m/s, and a step
    env = EnvironmentModel(current_speed_m_s=0.5, current_direction_rad=2.0)
    cur = {}
    for profile in ("standalone-gnss", "rtk-ins"):
        for accel in (True, False):
            run = simulate(profile, T=90.0, seed=2, env=env, accel=accel, moment=lambda t: 5e5 * math.sin(0.05 * t))
            late = run.t >= 60.0
            err = np.hypot(*(run.cur_est[late] - run.cur_true[late]).T)
            inst = np.array([o.current_instant for o in run.outs[1:]])[late[1:]]
            err_i = np.hypot(*(inst - run.cur_true[late]).T)
            stp = simulate(profile, T=70.0, seed=4, env=SineSurge(t_on=30.0, speed_m_s=0.5, direction_rad=-1.0),
                           accel=accel)
            e_s = np.hypot(*(stp.cur_est - stp.cur_true).T)
            bad = np.where((stp.t >= 30.0) & (e_s > 0.1))[0]
            settle = float(stp.t[bad[-1]] - 30.0) if len(bad) else 0.0
            key = f"{profile} / {'with' if accel else 'without'} accelerations"
            cur[key] = {"max_err_after_60s_m_s": float(err.max()), "rms_err_after_60s_m_s": _rms(err),
                        "instant_rms_err_after_60s_m_s": _rms(err_i), "step_settle_to_0.1_m_s_s": settle}
            print(f"current 0.5 m/s, {key}: error after 60 s max {err.max():.3f} RMS {_rms(err):.3f} m/s "
                  f"(unfiltered {_rms(err_i):.3f}); step: within 0.1 m/s after {settle:.1f} s")
    out["current"] = cur
    return out


# ------------------------------------------------------------------ 3. NIS
def nis_monte_carlo() -> dict:
    from tests.test_navfilter import simulate

    tn = NavTuning()
    tc = 20.0
    envs = {
        "gauss-markov forces matching the random walks": EnvironmentModel(
            gm_time_constant_s=tc,
            gm_sigma=tuple(math.sqrt(q * tc / 2) for q in (tn.q_du_N2_s, tn.q_dv_N2_s, tn.q_dr_N2m2_s))),
        "calm": EnvironmentModel(),
    }
    res = {}
    for ename, env in envs.items():
        for profile in ("standalone-gnss", "rtk-ins"):
            nis = {g: [] for g in ("position", "heading", "velocity", "yaw_rate", "accel")}
            for seed in range(20):
                run = simulate(profile, T=8.0, seed=100 + seed, physics_step_s=0.02, env=env)
                for g in nis:
                    nis[g] += [getattr(o.nis, g) for o, t in zip(run.outs, run.t) if t >= 2.0]
            means = {g: float(np.mean(v)) for g, v in nis.items()}
            res[f"{profile} / {ename}"] = means
            print(f"NIS mean over 20 seeds, {profile}, {ename}: "
                  + ", ".join(f"{g} {m:.3f}" for g, m in means.items()) + "  (dof 2, 1, 2, 1, 2)")
    return res


# ------------------------------------------------------------------ 4. closed loop
def closed_loop(scenario: str, profile: str, filt: str, seed: int = 0) -> dict:
    sc = load_scenario(ROOT / "configs" / "scenarios" / f"{scenario}.toml")
    ctrl = make_controller("nftsmc", sc.controller, sc.vessel)
    plant = Plant.from_scenario(sc)
    traj = sc.make_trajectory()
    rng = np.random.default_rng(seed)
    srng = np.random.default_rng(seed + 1)
    prof = get_profile(profile)
    sens = SensorModel(prof, Origin(45.0, 10.0, 0.0))
    sst = sens.initial(srng)
    Ts = sc.control_period_s
    n = int(round(sc.duration_s / Ts))
    pst, cst = plant.initial(rng), ctrl.initial_state()
    ekf = NavEkf.from_vessel(sc.vessel, NavNoise.from_profile(prof), Ts)
    cf = ComplementaryFilter()
    fst, prev, tau = None, None, (0.0, 0.0)
    T, E, EE, TU, TR, SAT = [], [], [], [], [], []
    for k in range(n):
        t = k * Ts
        ship = pst.ship
        ax = ay = 0.0
        if prev is not None:
            ax = (ship.u - prev.u) / Ts - ship.r * ship.v
            ay = (ship.v - prev.v) / Ts + ship.r * ship.u
        vs = sens.measure(sst, ship, (ax, ay), t, srng)
        m = Measured(vs.x_m, vs.y_m, vs.psi_rad, vs.u_m_s, vs.v_m_s, vs.r_rad_s)
        if filt == "ekf":
            z = NavMeasurement(*m, vs.ax_m_s2 if prev else None, vs.ay_m_s2 if prev else None)
            if fst is None:
                fst, meas = ekf.initial(z), m
            else:
                fst, out = ekf.step(fst, z, *tau)
                meas = out.estimate
        elif filt == "truth":
            meas = Measured(*ship)
        elif filt == "complementary":
            fst = cf.initial(m) if fst is None else cf.step(fst, m, Ts)
            meas = fst
        else:
            meas = m
        ref = traj.sample(t)
        o = ctrl.step(cst, ref, meas, Ts)
        cst, cmd, it = o.state, o.command, o.internals
        acmd = ActuatorCommand(cmd.tau_u_N, cmd.tau_r_Nm)
        prev = ship
        pst, info = plant.transition(pst, acmd, Ts, rng)
        tau = (info.tau_u_N, info.tau_r_Nm)  # applied over the period just simulated
        SAT.append(plant.actuators.saturated(acmd) or it.tau_u_raw_N != cmd.tau_u_N
                   or it.tau_r_raw_Nm != cmd.tau_r_Nm)
        T.append(t)
        E.append(math.hypot(ship.x - ref.x, ship.y - ref.y))
        EE.append(math.hypot(meas.x - ship.x, meas.y - ship.y))
        TU.append(info.tau_u_N)
        TR.append(info.tau_r_Nm)
    T, E = np.array(T), np.array(E)
    met = tracking_metrics(T, E, np.array(TU), np.array(TR), np.array(SAT), sc.metrics.convergence_band_m)
    late = T >= 60.0
    return {
        "rms_error_after_60s_m": _rms(E[late]),
        "estimate_error_rms_after_60s_m": _rms(np.array(EE)[late]),
        "bias_norm_m": math.hypot(sst.bias_n_m, sst.bias_e_m),
        "saturation_fraction": met["saturation_fraction"],
        "tv_tau_r_Nm": met["tv_tau_r_Nm"],
        "tv_tau_u_N": met["tv_tau_u_N"],
    }


def bench_closed_loop() -> dict:
    res = {}
    for scenario in ("paper_line", "paper_line_hard", "paper_curve"):
        for profile, filters in (("standalone-gnss", ("truth", "raw", "complementary", "ekf")),
                                 ("rtk-ins", ("raw", "ekf"))):
            for filt in filters:
                r = closed_loop(scenario, profile, filt)
                key = f"{scenario} / {profile} / {filt}"
                res[key] = r
                print(f"closed loop {key}: position error RMS after 60 s {r['rms_error_after_60s_m']:.3f} m "
                      f"(estimate error {r['estimate_error_rms_after_60s_m']:.3f}, bias {r['bias_norm_m']:.3f}), "
                      f"saturation {100 * r['saturation_fraction']:.1f} %, TV tau_r {r['tv_tau_r_Nm']:.3g} N m")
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
