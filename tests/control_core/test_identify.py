"""control_core.identify: recovery of known parameters from synthetic data, the force-map fit, bad input.

Synthetic records are generated and fitted with the same kernel step (dt_max_s), so a noise-free fit can
be exact; records are shortened (6-8 s instead of 20 s) to keep the module fast.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from control_core.identify import (
    FIT_FIELDS,
    IDENT_KINDS,
    VALIDATION_KINDS,
    IdentDataset,
    default_bounds,
    evaluate,
    fit_force_map,
    identify_pam,
    knowledge_guided_start,
    load_ident_csv,
    load_isometric_csv,
    synthetic_ident_data,
    synthetic_isometric_data,
    write_csv,
    write_identified_params,
)
from control_core.metrics import identification_metrics
from control_core.pam import PamParams, active_force, load_pam, simulate_pam

DT = 5e-4
DMSP = load_pam("dmsp-10-200n")
TABLE1 = load_pam("paper-table1")
DMSP2 = dataclasses.replace(
    DMSP, name="dmsp-n2", k_h_n_per_m=(1500.0, 200.0), c_h_ns_per_m=(15.0, 100.0)
)  # N = 2: τ = 10 ms, 0.5 s


def _vec(p: PamParams) -> np.ndarray:
    return np.r_[p.m_eq_kg, p.zeta_n, p.k_n_per_m, p.k_h_n_per_m, p.c_h_ns_per_m]


def _ident(p: PamParams, duration_s: float, noise_m: float = 0.0) -> list[IdentDataset]:
    return [
        synthetic_ident_data(p, k, seed=i, noise_m=noise_m, duration_s=duration_s, dt_max_s=DT)
        for i, k in enumerate(IDENT_KINDS)
    ]


# --- recovery ------------------------------------------------------------------------------------------


def test_recovers_order2_noise_free() -> None:
    data = _ident(DMSP2, 4.0)
    r = identify_pam(data, order=2, template=DMSP2, dt_max_s=DT)
    err = _vec(r.params) / _vec(DMSP2) - 1
    assert np.max(np.abs(err)) < 1e-3, err  # measured: < 1e-6 for every parameter
    assert r.success and r.params.order == 2
    assert all(f.r2 > 0.999999 for f in r.fits)
    # the rest of the model comes from the template
    assert r.params.fa_coef == DMSP2.fa_coef and r.params.contraction_max_m == DMSP2.contraction_max_m


def test_progress_hook_sees_every_iteration_and_the_cost_falls() -> None:
    seen: list[tuple[int, float]] = []
    r = identify_pam(
        _ident(DMSP2, 2.0), order=2, template=DMSP2, dt_max_s=DT, progress=lambda i, c: seen.append((i, c))
    )
    assert [i for i, _ in seen] == list(range(1, len(seen) + 1)) and r.njev == len(seen)
    assert seen[-1][1] < 1e-3 * seen[0][1]  # the trust region accepts only improving steps
    assert seen[-1][1] == pytest.approx(r.cost, rel=1e-6, abs=1e-15)


def test_recovers_order4_dmsp_noise_free_from_knowledge_guided_start() -> None:
    data = _ident(DMSP, 6.0)
    start = knowledge_guided_start(data, 4, DMSP)
    assert np.max(np.abs(np.log(_vec(start) / _vec(DMSP)))) > np.log(2)  # the start is genuinely off
    r = identify_pam(data, order=4, template=DMSP, dt_max_s=DT)
    err = _vec(r.params) / _vec(DMSP) - 1
    assert np.max(np.abs(err)) < 0.02, err  # "within a few %"; measured: < 1e-5
    for kind in VALIDATION_KINDS[::3]:
        v = evaluate(r.params, synthetic_ident_data(DMSP, kind, duration_s=4.0, dt_max_s=DT), dt_max_s=DT)
        assert v.r2 > 0.9999


def test_small_noise_metrics_and_stiffness() -> None:
    noise = 3e-4  # m; x spans about 0-45 mm
    data = _ident(DMSP2, 4.0, noise_m=noise)
    r = identify_pam(data, order=2, template=DMSP2, dt_max_s=DT)
    for f in r.fits:
        assert f.r2 > 0.95 and f.rmse_m < 1.5 * noise
    for kind in VALIDATION_KINDS:
        d = synthetic_ident_data(DMSP2, kind, seed=7, noise_m=noise, duration_s=4.0, dt_max_s=DT)
        v = evaluate(r.params, d, dt_max_s=DT)
        assert v.role == "validation" and v.r2 > 0.95
    # the well-excited parameters stay close; the standard errors are reported for all
    assert abs(r.params.k_n_per_m / DMSP2.k_n_per_m - 1) < 0.02
    assert abs(r.params.zeta_n / DMSP2.zeta_n - 1) < 0.05
    assert set(r.rel_std_error) == set(FIT_FIELDS)


def test_fits_are_table2_metrics() -> None:
    d = synthetic_ident_data(DMSP2, "triangle-1hz", duration_s=2.0, dt_max_s=DT)
    wrong = dataclasses.replace(DMSP2, k_n_per_m=400.0)
    f = evaluate(wrong, d, dt_max_s=DT)
    m = identification_metrics(
        d.x_m, simulate_pam(d.t_s, wrong, pressure_bar=d.pressure_bar, dt_max_s=DT).x_m
    )
    assert (f.mse_m2, f.mape, f.rmse_m, f.r2) == (m["mse"], m["mape"], m["rmse"], m["r2"])
    assert 0 < f.r2 < 1


def test_pressure_converted_mode_uses_measured_x() -> None:
    d = synthetic_ident_data(DMSP2, "sweep", duration_s=2.0, dt_max_s=DT)
    np.testing.assert_allclose(d.force_from_measured_x(), active_force(d.x_m, d.pressure_bar, DMSP2))
    f_loop = evaluate(DMSP2, d, dt_max_s=DT)
    f_conv = evaluate(DMSP2, d, dt_max_s=DT, pressure_in_loop=False)
    assert f_loop.r2 == 1.0 and f_conv.r2 < 1.0  # the truth model reproduces the closed-loop record exactly


def test_deterministic() -> None:
    data = _ident(DMSP2, 2.0, noise_m=1e-4)
    a = identify_pam(data, order=2, template=DMSP2, dt_max_s=DT, workers=1)
    b = identify_pam(data, order=2, template=DMSP2, dt_max_s=DT, workers=2)
    assert a.params == b.params and a.cost == b.cost


# --- start, bounds -------------------------------------------------------------------------------------


def test_knowledge_guided_start_is_physical() -> None:
    data = _ident(DMSP, 8.0)
    s = knowledge_guided_start(data, 4, DMSP)
    assert s.order == 4 and s.fa_coef == DMSP.fa_coef
    assert abs(s.k_n_per_m / DMSP.k_n_per_m - 1) < 0.3  # the DC force/displacement ratio
    taus = np.asarray(s.c_h_ns_per_m) / np.asarray(s.k_h_n_per_m)
    np.testing.assert_allclose(taus, np.geomspace(10 / 500, 0.8, 4), rtol=1e-9)  # 10 samples .. T/10
    b = default_bounds(s, 300.0)
    for name in FIT_FIELDS:
        lo, hi = b[name]
        v = np.atleast_1d(getattr(s, name))
        assert np.all(np.asarray(lo) > 0) and np.all(np.asarray(lo) < v) and np.all(v < np.asarray(hi))


def test_force_input_start_for_paper_model() -> None:
    d = synthetic_ident_data(TABLE1, "sweep", duration_s=3.0, dt_max_s=DT)
    assert d.force_n is not None and d.force_n.max() == pytest.approx(280.0, rel=1e-3)
    s = knowledge_guided_start([d], 4)
    assert all(np.isfinite(_vec(s))) and np.all(_vec(s) > 0)


def test_bounds_are_respected_and_validated(tmp_path) -> None:
    data = _ident(DMSP2, 3.0)
    b = default_bounds(knowledge_guided_start(data, 2, DMSP2), 300.0)
    b["k_n_per_m"] = (100.0, 250.0)  # the truth (300) is outside: the fit ends on the bound
    r = identify_pam(data, 2, bounds=b, template=DMSP2, dt_max_s=DT, max_nfev=20)
    assert 100.0 <= r.params.k_n_per_m <= 250.0 + 1e-9
    assert "k_n_per_m" in r.at_bound and np.isnan(r.rel_std_error["k_n_per_m"][0])
    out = tmp_path / "bounded.json"
    write_identified_params(out, r)  # strict JSON: the undefined error is null, not NaN
    doc = json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert doc["identification"]["rel_std_error"]["k_n_per_m"] == [None]
    assert doc["identification"]["at_bound"] == ["k_n_per_m"]
    with pytest.raises(ValueError, match="bounds\\['k_n_per_m'\\]"):
        identify_pam(data, 2, bounds={**b, "k_n_per_m": (0.0, 1.0)}, template=DMSP2)
    with pytest.raises(ValueError, match="bounds\\['zeta_n'\\]"):
        identify_pam(data, 2, bounds={**b, "zeta_n": (5.0, 1.0)}, template=DMSP2)
    with pytest.raises(ValueError, match="unknown field"):
        identify_pam(data, 2, bounds={**b, "mass": (1.0, 2.0)}, template=DMSP2)
    missing = dict(b)
    del missing["m_eq_kg"]
    with pytest.raises(ValueError, match="missing 'm_eq_kg'"):
        identify_pam(data, 2, bounds=missing, template=DMSP2)


def test_identify_errors() -> None:
    data = _ident(DMSP2, 2.0)
    with pytest.raises(ValueError, match="at least one"):
        identify_pam([], 2)
    with pytest.raises(ValueError, match="order"):
        identify_pam(data, 0)
    with pytest.raises(ValueError, match="order"):
        identify_pam(data, 11)
    with pytest.raises(ValueError, match="start has order N = 4"):
        identify_pam(data, 2, start=DMSP)
    flat = IdentDataset("flat", np.arange(5.0), np.zeros(5), force_n=np.zeros(5))
    with pytest.raises(ValueError, match="flat: the measured x_m is constant"):
        identify_pam([flat], 1, template=DMSP2)


# --- force map (eqs. 19-20) ----------------------------------------------------------------------------


@pytest.mark.parametrize("params", [TABLE1, DMSP], ids=["paper-table1", "dmsp"])
def test_fit_force_map_recovers_eq20(params: PamParams) -> None:
    p, x, f = synthetic_isometric_data(params)
    fa, fb, r2 = fit_force_map(p, x, f)
    np.testing.assert_allclose(fa, params.fa_coef, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(fb, params.fb_coef, rtol=1e-6, atol=1e-6)
    assert r2 == pytest.approx(1.0, abs=1e-12)


def test_fit_force_map_noisy_reports_r2() -> None:
    p, x, f = synthetic_isometric_data(TABLE1, seed=3, noise_n=2.0)
    fa, fb, r2 = fit_force_map(p, x, f)
    assert 0.99 < r2 < 1.0
    xs = np.linspace(0, 0.03, 7)
    np.testing.assert_allclose(
        active_force(xs, 4.0, dataclasses.replace(TABLE1, fa_coef=fa, fb_coef=fb)),
        active_force(xs, 4.0, TABLE1),
        atol=3.0,
    )


def test_fit_force_map_errors(tmp_path) -> None:
    with pytest.raises(ValueError, match="same length"):
        fit_force_map([1, 2], [0.0], [1.0])
    with pytest.raises(ValueError, match="'force_n' has non-finite"):
        fit_force_map([1.0] * 6, [0.0] * 6, [1.0, np.nan, 1, 1, 1, 1])
    with pytest.raises(ValueError, match="at least 6 samples"):
        fit_force_map([1.0] * 6, np.linspace(0, 0.01, 6), [0.0] * 6)
    with pytest.raises(ValueError, match="3 distinct x_m"):
        fit_force_map(np.arange(1.0, 9.0), [0.01] * 8, np.arange(1.0, 9.0))
    iso = tmp_path / "iso.csv"
    iso.write_text("pressure_bar,x_m\n1,0\n")
    with pytest.raises(ValueError, match="missing column.*force_n"):
        load_isometric_csv(iso)


# --- synthetic signals ---------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", IDENT_KINDS + VALIDATION_KINDS)
def test_synthetic_signals_pull_only_and_start_at_rest(kind: str) -> None:
    d = synthetic_ident_data(DMSP, kind, duration_s=4.0, dt_max_s=DT)
    assert d.pressure_bar is not None and d.force_n is None  # a physical muscle: driven by pressure
    assert d.pressure_bar[0] == 0.0 and d.x_m[0] == 0.0
    assert d.pressure_bar.min() >= 0.0 and d.pressure_bar.max() <= DMSP.p_max_bar
    assert DMSP.contraction_max_m is not None and d.x_m.max() <= DMSP.contraction_max_m
    f = synthetic_ident_data(TABLE1, kind, duration_s=4.0, dt_max_s=DT)
    assert f.force_n is not None and f.force_n.min() >= 0.0 and f.force_n[0] == 0.0
    assert f.force_n.max() <= 300.0


def test_synthetic_paper_amplitudes() -> None:
    ramp = synthetic_ident_data(TABLE1, "ramp", dt_max_s=DT)
    assert ramp.t_s[-1] == pytest.approx(20.0)
    first, last = ramp.force_n[ramp.t_s < 2.0].max(), ramp.force_n[ramp.t_s > 18.0].max()
    # 0.5 Hz peaks at t = 1, 3, ... 19 s: amplitude 30 + 270 t / 20 N
    assert first == pytest.approx(30 + 270 * 1.0 / 20, rel=0.02) and last == pytest.approx(286.5, rel=0.02)
    sweep = synthetic_ident_data(DMSP, "sweep", dt_max_s=DT)
    # 280 N at x = 0 needs (280 + 10) / 105 = 2.76 bar on the dmsp map
    assert sweep.pressure_bar.max() == pytest.approx(290 / 105, rel=1e-3)


def test_synthetic_seed_and_errors() -> None:
    a = synthetic_ident_data(DMSP2, "sweep", seed=1, noise_m=1e-4, duration_s=1.0, dt_max_s=DT)
    b = synthetic_ident_data(DMSP2, "sweep", seed=1, noise_m=1e-4, duration_s=1.0, dt_max_s=DT)
    c = synthetic_ident_data(DMSP2, "sweep", seed=2, noise_m=1e-4, duration_s=1.0, dt_max_s=DT)
    assert np.array_equal(a.x_m, b.x_m) and not np.array_equal(a.x_m, c.x_m)
    with pytest.raises(ValueError, match="kind='chirp'"):
        synthetic_ident_data(DMSP, "chirp")
    with pytest.raises(ValueError, match="input='volts'"):
        synthetic_ident_data(DMSP, "sweep", input="volts")
    with pytest.raises(ValueError, match="noise_m"):
        synthetic_ident_data(DMSP, "sweep", noise_m=-1.0)


# --- CSV loading and the parameter file ----------------------------------------------------------------


def _csv(tmp_path, text: str, name: str = "rec.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_load_ident_csv_round_trip(tmp_path) -> None:
    d = synthetic_ident_data(DMSP2, "square-1hz", duration_s=1.0, dt_max_s=DT)
    path = tmp_path / "sq.csv"
    write_csv(path, {"t": d.t_s, "pressure_bar": d.pressure_bar, "x_m": d.x_m})
    back = load_ident_csv(path, DMSP2)
    assert back.name == "sq.csv" and back.input_column == "pressure_bar"
    assert np.array_equal(back.x_m, d.x_m) and np.array_equal(back.pressure_bar, d.pressure_bar)
    f = load_ident_csv(_csv(tmp_path, "x_m,t,force_n\n0,0,1\n0.001,0.01,2\n"))
    assert f.input_column == "force_n" and f.t_s.tolist() == [0.0, 0.01]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "rec.csv: empty file"),
        ("t,force_n,x_m\n", "rec.csv: no data rows"),
        ("t,force_n\n0,1\n", r"rec.csv: missing column\(s\) \['x_m'\]"),
        ("t,x_m\n0,1\n", "needs exactly one of the columns"),
        ("t,force_n,pressure_bar,x_m\n0,1,1,0\n", "found both"),
        ("t,force_n,x_m\n0,1,0\n0,1,0\n", "'t' must be strictly increasing"),
        ("t,force_n,x_m\n0,1,0\n0.1,abc,0\n", "rec.csv: row 3, column 'force_n': 'abc' is not a number"),
        ("t,force_n,x_m\n0,1,0\n0.1,1,nan\n", "rec.csv: row 3, column 'x_m': 'nan' is not a finite"),
        ("t,force_n,x_m\n0,1,0\n0.1,1\n", "rec.csv: row 3 has 2 cells"),
        ("t,force_n,x_m\n0,1,0\n", "'t' needs at least 2 samples"),
        ("t,pressure_bar,x_m\n0,1,0\n0.1,1,0\n", "needs a force map"),
    ],
)
def test_load_ident_csv_errors(tmp_path, text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        load_ident_csv(_csv(tmp_path, text))


def test_load_ident_csv_pressure_above_cap(tmp_path) -> None:
    with pytest.raises(ValueError, match="'pressure_bar' must be within \\[0, 8\\] bar"):
        load_ident_csv(_csv(tmp_path, "t,pressure_bar,x_m\n0,1,0\n0.1,9,0\n"), DMSP)
    with pytest.raises(FileNotFoundError):
        load_ident_csv(tmp_path / "nope.csv")


def test_identified_parameter_file_loads_everywhere(tmp_path) -> None:
    data = _ident(DMSP2, 3.0)
    r = identify_pam(data, 2, template=DMSP2, dt_max_s=DT)
    val = [evaluate(r.params, synthetic_ident_data(DMSP2, "square-1hz", duration_s=2.0, dt_max_s=DT))]
    out = tmp_path / "params.json"
    write_identified_params(out, r, val)
    assert load_pam(out) == r.params
    doc = json.loads(out.read_text())
    assert [f["name"] for f in doc["identification"]["fits"]] == ["sweep", "ramp"]
    assert doc["identification"]["validation"][0]["role"] == "validation"
    assert {"mse_m2", "mape", "rmse_m", "r2"} <= set(doc["identification"]["fits"][0])
