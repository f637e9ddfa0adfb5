"""Tests for shiphil.metrics on synthetic signals with known answers.

Tolerances: where the trapezoidal rule is exact (constant / piecewise-linear
integrands, or a closed-form trapezoid sum) we use rtol=1e-12, i.e. only
floating-point rounding is allowed.  Comparisons against a continuous
integral that the trapezoid only approximates state their own tolerance,
derived from the trapezoid error bound h^2/12 * max|f''| * T.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from shiphil.metrics import (
    METRIC_KEYS,
    format_metrics_table,
    metrics_markdown_table,
    tracking_metrics,
)

EXACT = dict(rtol=1e-12, atol=1e-12)


def run(t, err, tau_u=None, tau_r=None, sat=None, band=1.0):
    t = np.asarray(t, dtype=float)
    n = t.size
    tau_u = np.zeros(n) if tau_u is None else tau_u
    tau_r = np.zeros(n) if tau_r is None else tau_r
    sat = np.zeros(n, dtype=bool) if sat is None else sat
    return tracking_metrics(t, err, tau_u, tau_r, sat, convergence_band_m=band)


def nonuniform_grid(T, n, seed=0):
    """Strictly increasing grid on [0, T] with random, very uneven steps."""
    rng = np.random.default_rng(seed)
    inner = np.sort(rng.uniform(0.0, T, n - 2))
    t = np.concatenate([[0.0], inner, [T]])
    assert np.all(np.diff(t) > 0)
    return t


# --------------------------------------------------------------------------
# interface
# --------------------------------------------------------------------------

def test_metric_keys_order_matches_spec():
    assert METRIC_KEYS == (
        "convergence_time_s",
        "convergence_band_m",
        "iae_m_s",
        "ise_m2_s",
        "itae_m_s2",
        "rms_error_m",
        "max_error_after_convergence_m",
        "final_error_m",
        "tv_tau_u_N",
        "tv_tau_r_Nm",
        "energy_tau_u_N2s",
        "energy_tau_r_N2m2s",
        "saturation_fraction",
    )


@pytest.mark.parametrize("err", [[3.0, 2.0, 0.5, 0.2], [3.0, 2.0, 2.0, 2.0]])
def test_output_keys_types_and_json(err):
    m = run([0.0, 1.0, 2.0, 3.0], err, tau_u=np.array([1, 2, 3, 4]),
            sat=np.array([True, False, False, True]))
    assert tuple(m) == METRIC_KEYS
    for k, v in m.items():
        assert v is None or type(v) is float, (k, type(v))
    json.dumps(m, allow_nan=False)  # must not raise


def test_band_is_reported():
    m = run([0.0, 1.0], [0.1, 0.1], band=0.25)
    assert m["convergence_band_m"] == 0.25


# --------------------------------------------------------------------------
# error integrals
# --------------------------------------------------------------------------

def test_constant_error_integrals():
    c, T = 2.5, 8.0
    t = np.linspace(0.0, T, 81)
    m = run(t, np.full_like(t, c), band=1.0)  # c > band: never converges
    np.testing.assert_allclose(m["iae_m_s"], c * T, **EXACT)
    np.testing.assert_allclose(m["ise_m2_s"], c**2 * T, **EXACT)
    np.testing.assert_allclose(m["itae_m_s2"], c * T**2 / 2, **EXACT)
    np.testing.assert_allclose(m["rms_error_m"], c, **EXACT)  # whole run
    assert m["final_error_m"] == c
    assert m["convergence_time_s"] is None
    assert m["max_error_after_convergence_m"] is None


def test_constant_error_nonuniform_steps():
    c, T = 0.7, 13.0
    t = nonuniform_grid(T, 57)
    m = run(t, np.full_like(t, c), band=1.0)  # always inside
    np.testing.assert_allclose(m["iae_m_s"], c * T, **EXACT)
    np.testing.assert_allclose(m["ise_m2_s"], c**2 * T, **EXACT)
    np.testing.assert_allclose(m["itae_m_s2"], c * T**2 / 2, **EXACT)
    np.testing.assert_allclose(m["rms_error_m"], c, **EXACT)
    assert m["convergence_time_s"] == 0.0


def test_itae_and_convergence_are_relative_to_t0():
    c, T, t0 = 1.5, 4.0, 1000.0
    t = t0 + np.linspace(0.0, T, 41)
    m = run(t, np.full_like(t, c), band=2.0)
    np.testing.assert_allclose(m["itae_m_s2"], c * T**2 / 2, **EXACT)
    assert m["convergence_time_s"] == 0.0

    e = np.where(t < t0 + 1.0, 5.0, 0.5)  # last outside sample at t0 + 0.9
    m = run(t, e, band=1.0)
    np.testing.assert_allclose(m["convergence_time_s"], 1.0, rtol=0, atol=1e-9)


def test_linear_ramp_uniform():
    # e = t on [0, T] with step h.  Trapezoid is exact for IAE (linear
    # integrand); for e^2 = t^2 the trapezoid sum has the closed form
    # T^3/3 + T h^2/6 (error term (T h^2 / 12) * f'' with f'' = 2).
    T, n = 10.0, 101
    t = np.linspace(0.0, T, n)
    h = T / (n - 1)
    m = run(t, t.copy(), band=1.0)
    np.testing.assert_allclose(m["iae_m_s"], T**2 / 2, **EXACT)
    trap_t2 = T**3 / 3 + T * h**2 / 6
    np.testing.assert_allclose(m["ise_m2_s"], trap_t2, **EXACT)
    np.testing.assert_allclose(m["itae_m_s2"], trap_t2, **EXACT)  # (t-0)*|t|
    # ... and within the stated bound of the continuous integral T^3/3.
    np.testing.assert_allclose(m["ise_m2_s"], T**3 / 3, rtol=h**2 / (2 * T**2) * 1.01)
    assert m["convergence_time_s"] is None  # ramps away from zero
    np.testing.assert_allclose(m["rms_error_m"], math.sqrt(trap_t2 / T), **EXACT)
    assert m["final_error_m"] == T


def test_linear_ramp_nonuniform_iae_exact():
    T = 6.0
    t = nonuniform_grid(T, 40, seed=3)
    m = run(t, 2.0 * t + 1.0, band=100.0)
    np.testing.assert_allclose(m["iae_m_s"], T**2 + T, **EXACT)


def test_nonuniform_piecewise_trapezoid_by_hand():
    t = [0.0, 0.1, 0.5, 2.0]
    e = [1.0, 3.0, 2.0, 0.0]
    m = run(t, e, band=5.0)
    # IAE: 0.1*(1+3)/2 + 0.4*(3+2)/2 + 1.5*(2+0)/2 = 0.2 + 1.0 + 1.5
    np.testing.assert_allclose(m["iae_m_s"], 2.7, **EXACT)
    # ISE: 0.1*(1+9)/2 + 0.4*(9+4)/2 + 1.5*(4+0)/2 = 0.5 + 2.6 + 3.0
    np.testing.assert_allclose(m["ise_m2_s"], 6.1, **EXACT)
    # ITAE: (t*e) = [0, 0.3, 1.0, 0] -> 0.1*0.15 + 0.4*0.65 + 1.5*0.5
    np.testing.assert_allclose(m["itae_m_s2"], 0.015 + 0.26 + 0.75, **EXACT)


# --------------------------------------------------------------------------
# convergence
# --------------------------------------------------------------------------

def test_exponential_decay_crosses_band_at_known_sample():
    # e = 10 exp(-t) crosses band 1 at t* = ln 10 = 2.3026 s; samples every
    # 0.1 s, so the last sample outside is t = 2.3 (e = 1.0026) and the
    # convergence time is the next sample, 2.4 s.
    h, T = 0.1, 10.0
    t = np.arange(101) * h
    e = 10.0 * np.exp(-t)
    m = run(t, e, band=1.0)
    k = math.floor(math.log(10.0) / h) + 1
    assert k == 24
    np.testing.assert_allclose(m["convergence_time_s"], 2.4, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m["max_error_after_convergence_m"], 10 * math.exp(-2.4), **EXACT)
    # Continuous integrals; trapezoid relative error <= h^2/12 * |f''/f|:
    # 8.3e-4 for exp(-t), 3.3e-3 for exp(-2t).
    np.testing.assert_allclose(m["iae_m_s"], 10 * (1 - math.exp(-T)), rtol=1e-3)
    np.testing.assert_allclose(m["ise_m2_s"], 50 * (1 - math.exp(-2 * T)), rtol=4e-3)
    a = t[k]
    rms_exact = math.sqrt(50 * (math.exp(-2 * a) - math.exp(-2 * T)) / (T - a))
    np.testing.assert_allclose(m["rms_error_m"], rms_exact, rtol=2e-3)


def test_dip_below_then_out_again_uses_later_crossing():
    t = np.arange(8) * 0.5
    e = np.array([3.0, 2.0, 0.5, 0.4, 1.5, 0.8, 0.3, 0.2])
    m = run(t, e, band=1.0)
    assert m["convergence_time_s"] == 2.5  # t[5], after the excursion at t[4]
    assert m["max_error_after_convergence_m"] == 0.8


def test_dip_on_nonuniform_grid():
    t = np.array([0.0, 0.1, 0.5, 2.0, 2.2, 5.0])
    e = np.array([4.0, 0.5, 0.9, 1.2, 0.6, 0.1])
    m = run(t, e, band=1.0)
    np.testing.assert_allclose(m["convergence_time_s"], 2.2, **EXACT)


def test_error_equal_to_band_counts_as_outside():
    m = run([0.0, 1.0, 2.0], [2.0, 1.0, 0.5], band=1.0)
    assert m["convergence_time_s"] == 2.0


def test_never_converging_signal():
    t = np.linspace(0.0, 5.0, 11)
    e = np.full_like(t, 0.2)
    e[-1] = 3.0  # inside the whole run except the final sample
    m = run(t, e, band=1.0)
    assert m["convergence_time_s"] is None
    assert m["max_error_after_convergence_m"] is None
    # RMS falls back to the whole run.
    np.testing.assert_allclose(m["rms_error_m"], math.sqrt(m["ise_m2_s"] / 5.0), **EXACT)
    assert m["final_error_m"] == 3.0


def test_always_inside_converges_at_t0():
    t = np.array([0.0, 0.3, 1.0, 1.1])
    e = np.array([0.9, 0.0, 0.5, 0.99])
    m = run(t, e, band=1.0)
    assert m["convergence_time_s"] == 0.0
    assert m["max_error_after_convergence_m"] == 0.99


def test_converged_only_at_last_sample():
    m = run([0.0, 1.0, 3.0], [5.0, 5.0, 0.2], band=1.0)
    assert m["convergence_time_s"] == 3.0
    assert m["rms_error_m"] == 0.2
    assert m["max_error_after_convergence_m"] == 0.2


def test_rms_after_convergence_by_hand():
    # Converges at t=2; after that e = 0.8, 0.6, 0.4 at t = 2, 3, 5.
    # int e^2 = 1*(0.64+0.36)/2 + 2*(0.36+0.16)/2 = 0.5 + 0.52 over 3 s.
    t = [0.0, 1.0, 2.0, 3.0, 5.0]
    e = [9.0, 4.0, 0.8, 0.6, 0.4]
    m = run(t, e, band=1.0)
    assert m["convergence_time_s"] == 2.0
    np.testing.assert_allclose(m["rms_error_m"], math.sqrt(1.02 / 3.0), **EXACT)
    assert m["max_error_after_convergence_m"] == 0.8


# --------------------------------------------------------------------------
# control effort
# --------------------------------------------------------------------------

def test_total_variation_square_wave():
    A, B, per_half, halves = 50.0, 7.0, 5, 8
    levels_u = np.tile([A, -A], halves // 2)  # bipolar +-A: jumps of 2A
    levels_r = np.tile([0.0, B], halves // 2)  # unipolar 0..B: jumps of B
    tau_u = np.repeat(levels_u, per_half)
    tau_r = np.repeat(levels_r, per_half)
    t = np.arange(tau_u.size) * 0.01
    m = run(t, np.zeros_like(t), tau_u=tau_u, tau_r=tau_r)
    n_jumps = halves - 1
    np.testing.assert_allclose(m["tv_tau_u_N"], n_jumps * 2 * A, **EXACT)
    np.testing.assert_allclose(m["tv_tau_r_Nm"], n_jumps * B, **EXACT)


def test_total_variation_of_constant_and_monotone():
    t = np.linspace(0.0, 1.0, 11)
    m = run(t, np.zeros_like(t), tau_u=np.full_like(t, 3.0), tau_r=-4.0 * t)
    assert m["tv_tau_u_N"] == 0.0
    np.testing.assert_allclose(m["tv_tau_r_Nm"], 4.0, **EXACT)  # |end - start|


def test_control_energy():
    F, M, T, n = 120.0, 2.0, 4.0, 41
    t = np.linspace(0.0, T, n)
    h = T / (n - 1)
    m = run(t, np.zeros_like(t), tau_u=np.full_like(t, F), tau_r=M * t)
    np.testing.assert_allclose(m["energy_tau_u_N2s"], F**2 * T, **EXACT)
    # trapezoid of M^2 t^2: M^2 (T^3/3 + T h^2/6), closed form
    np.testing.assert_allclose(m["energy_tau_r_N2m2s"], M**2 * (T**3 / 3 + T * h**2 / 6), **EXACT)


def test_control_energy_nonuniform():
    F, T = -35.0, 9.0
    t = nonuniform_grid(T, 30, seed=7)
    m = run(t, np.zeros_like(t), tau_u=np.full_like(t, F), tau_r=np.full_like(t, 0.5))
    np.testing.assert_allclose(m["energy_tau_u_N2s"], F**2 * T, **EXACT)
    np.testing.assert_allclose(m["energy_tau_r_N2m2s"], 0.25 * T, **EXACT)


def test_saturation_fraction():
    t = np.arange(8.0)
    sat = np.array([True, True, False, False, True, False, False, False])
    assert run(t, np.zeros(8), sat=sat)["saturation_fraction"] == 0.375
    assert run(t, np.zeros(8), sat=np.zeros(8, bool))["saturation_fraction"] == 0.0
    assert run(t, np.zeros(8), sat=np.ones(8, bool))["saturation_fraction"] == 1.0
    # 0/1 integers are accepted as booleans
    assert run(t, np.zeros(8), sat=sat.astype(int))["saturation_fraction"] == 0.375


# --------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------

def _good(n=5):
    t = np.arange(n, dtype=float)
    return dict(t_s=t, err_m=np.ones(n), tau_u_N=np.zeros(n), tau_r_Nm=np.zeros(n),
                saturated=np.zeros(n, bool), convergence_band_m=1.0)


def _with(**changes):
    kw = _good()
    kw.update(changes)
    return kw


NAN5 = np.array([0.0, 1.0, np.nan, 3.0, 4.0])
INF5 = np.array([0.0, 1.0, 2.0, np.inf, 4.0])

BAD_INPUTS = [
    ("t_s", _with(t_s=NAN5)),
    ("err_m", _with(err_m=NAN5)),
    ("tau_u_N", _with(tau_u_N=NAN5)),
    ("tau_r_Nm", _with(tau_r_Nm=INF5)),
    ("t_s", _with(t_s=INF5)),
    ("err_m", _with(err_m=np.ones(4))),
    ("tau_u_N", _with(tau_u_N=np.ones(6))),
    ("tau_r_Nm", _with(tau_r_Nm=np.ones(3))),
    ("saturated", _with(saturated=np.zeros(4, bool))),
    ("t_s", _with(t_s=np.arange(4.0))),  # t_s itself the odd one out
    ("t_s", _with(t_s=np.array([0.0, 1.0, 1.0, 2.0, 3.0]))),
    ("t_s", _with(t_s=np.array([0.0, 1.0, 3.0, 2.0, 4.0]))),
    ("t_s", _with(t_s=np.arange(5.0)[::-1])),
    ("t_s", dict(_good(1))),
    ("t_s", dict(_good(0))),
    ("convergence_band_m", _with(convergence_band_m=0.0)),
    ("convergence_band_m", _with(convergence_band_m=-1.0)),
    ("convergence_band_m", _with(convergence_band_m=float("nan"))),
    ("convergence_band_m", _with(convergence_band_m=float("inf"))),
    ("convergence_band_m", _with(convergence_band_m="1.0x")),
    ("t_s", _with(t_s=np.arange(10.0).reshape(2, 5))),
    ("err_m", _with(err_m=np.float64(1.0))),
    ("err_m", _with(err_m=np.array([1.0, -0.1, 0.0, 0.0, 0.0]))),
    ("saturated", _with(saturated=np.array([0, 1, 2, 0, 0]))),
    ("tau_u_N", _with(tau_u_N=np.array(["a"] * 5))),
]


@pytest.mark.parametrize("name,kwargs", BAD_INPUTS, ids=[f"{i}-{n}" for i, (n, _) in enumerate(BAD_INPUTS)])
def test_bad_inputs_raise_value_error_naming_argument(name, kwargs):
    with pytest.raises(ValueError) as info:
        tracking_metrics(**kwargs)
    msg = str(info.value)
    assert name in msg
    assert "\n" not in msg


def test_good_inputs_accept_lists():
    kw = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in _good().items()}
    m = tracking_metrics(**kw)
    assert m["final_error_m"] == 1.0


# --------------------------------------------------------------------------
# tables
# --------------------------------------------------------------------------

def _two_runs():
    t = np.linspace(0.0, 10.0, 101)
    good = run(t, 5.0 * np.exp(-t), tau_u=np.full_like(t, 100.0),
               sat=t < 1.0, band=0.5)
    bad = run(t, np.full_like(t, 2.0), tau_u=123456.0 * np.sign(np.sin(7 * t)), band=0.5)
    return [("NFTSMC", good), ("SMC", bad)]


def test_text_table_layout():
    rows = _two_runs()
    text = format_metrics_table(rows)
    lines = text.split("\n")
    assert len(lines) == 2 + len(METRIC_KEYS)
    assert lines[0].split() == ["metric", "NFTSMC", "SMC"]
    assert set(lines[1].replace(" ", "")) == {"-"}
    for key, line in zip(METRIC_KEYS, lines[2:]):
        assert line.split()[0] == key
    # fixed width: value columns are right-aligned, so every line has equal length
    assert len({len(line) for line in lines}) == 1
    conv = dict((ln.split()[0], ln.split()[1:]) for ln in lines[2:])
    assert conv["convergence_time_s"][1] == "never"
    assert conv["max_error_after_convergence_m"][1] == "-"
    assert conv["final_error_m"][1] == "2.000"
    assert conv["saturation_fraction"][0] == "0.099"  # 10 of 101 samples
    assert conv["tv_tau_u_N"][0] == "0"
    assert "e+" in conv["tv_tau_u_N"][1]  # large values go scientific


def test_value_formatting():
    t = [0.0, 1.0]
    m = run(t, [12.3456, 12.3456], band=100.0)
    text = format_metrics_table([("a", m)])
    row = {ln.split()[0]: ln.split()[1] for ln in text.split("\n")[2:]}
    assert row["final_error_m"] == "12.35"
    assert row["convergence_time_s"] == "0"
    assert row["convergence_band_m"] == "100.0"
    m2 = run(t, [0.0001234, 0.0001234], band=100.0)
    row2 = {ln.split()[0]: ln.split()[1]
            for ln in format_metrics_table([("b", m2)]).split("\n")[2:]}
    assert row2["final_error_m"] == "1.234e-04"


def test_markdown_table_matches_text_table():
    rows = _two_runs()
    md = metrics_markdown_table(rows).split("\n")
    text = format_metrics_table(rows).split("\n")
    assert len(md) == len(text)
    assert md[0] == "| metric | NFTSMC | SMC |"
    assert md[1].replace(" ", "") == "|---|---:|---:|"
    for md_line, txt_line in zip(md[2:], text[2:]):
        assert md_line.startswith("| ") and md_line.endswith(" |")
        cells = [c.strip() for c in md_line.strip("|").split("|")]
        assert cells == txt_line.split()


def test_markdown_escapes_pipe_in_label():
    m = run([0.0, 1.0], [0.1, 0.1])
    md = metrics_markdown_table([("SMC|tuned", m)])
    assert md.split("\n")[0] == "| metric | SMC\\|tuned |"


def test_tables_with_missing_keys_and_no_runs():
    text = format_metrics_table([("partial", {"final_error_m": 1.0})])
    row = {ln.split()[0]: ln.split()[1] for ln in text.split("\n")[2:]}
    assert row["final_error_m"] == "1.000"
    assert row["convergence_time_s"] == "-"
    assert format_metrics_table([]).split("\n")[0] == "metric"
