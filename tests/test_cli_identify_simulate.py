"""``rehab identify`` and ``rehab simulate pam|arm`` in-process: happy paths and one-line bad-input errors."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from backend.cli import main
from control_core.identify import (
    load_ident_csv,
    read_numeric_csv,
    synthetic_ident_data,
    synthetic_isometric_data,
    write_csv,
)
from control_core.pam import load_pam, simulate_pam

DT = 5e-4
DMSP = load_pam("dmsp-10-200n")
N1 = dataclasses.replace(DMSP, name="dmsp-n1", k_h_n_per_m=(400.0,), c_h_ns_per_m=(60.0,))


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Synthetic rig logs of a known N = 1 muscle: two identification records, one validation record."""
    d = tmp_path_factory.mktemp("rig")
    files = {}
    for kind, dur in (("sweep", 3.0), ("ramp", 3.0), ("square-1hz", 2.0)):
        rec = synthetic_ident_data(N1, kind, seed=1, noise_m=5e-5, duration_s=dur, dt_max_s=DT)
        files[kind] = d / f"{kind}.csv"
        write_csv(files[kind], {"t": rec.t_s, "pressure_bar": rec.pressure_bar, "x_m": rec.x_m})
    files["params"] = d / "n1.json"
    files["params"].write_text(json.dumps(N1.to_dict()))
    p, x, f = synthetic_isometric_data(N1, seed=2, noise_n=0.5)
    files["iso"] = d / "iso.csv"
    write_csv(files["iso"], {"pressure_bar": p, "x_m": x, "force_n": f})
    return files


def _run(argv: list[str]) -> int:
    return main([str(a) for a in argv])


def _fails(argv: list[str], capsys: pytest.CaptureFixture[str], *needles: str) -> str:
    with pytest.raises(SystemExit) as exc:
        _run(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    for n in needles:
        assert n in err, err
    return err


# --- identify ------------------------------------------------------------------------------------------


def test_identify_happy_path(
    rig: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "fit.json"
    argv = ["identify", "--ident", rig["sweep"], rig["ramp"], "--validate", rig["square-1hz"], "--order", "1"]
    argv += ["--out", out, "--params", rig["params"], "--dt-max-s", DT]
    assert _run(argv) == 0
    text = capsys.readouterr().out
    for needle in (
        "MSE [m²]",
        "MAPE",
        "RMSE [m]",
        "R²",
        "sweep.csv",
        "ramp.csv",
        "square-1hz.csv",
        "validation",
    ):
        assert needle in text
    fitted = load_pam(out)  # the file is a --params file
    assert fitted.order == 1 and fitted.fa_coef == N1.fa_coef
    assert abs(fitted.k_n_per_m / N1.k_n_per_m - 1) < 0.02
    doc = json.loads(out.read_text())
    assert all(f["r2"] > 0.99 for f in doc["identification"]["fits"] + doc["identification"]["validation"])
    # and it runs everywhere --params is accepted
    sim_out = tmp_path / "replay.csv"
    assert _run(["simulate", "pam", "--params", out, "--input", rig["square-1hz"], "--output", sim_out]) == 0
    assert read_numeric_csv(sim_out, ("t", "x_m", "v_mps"))["x_m"].max() > 0.01


def test_identify_with_force_map_and_force_map_only(
    rig: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    only = tmp_path / "fm.json"
    assert _run(["identify", "--force-map", rig["iso"], "--params", rig["params"], "--out", only]) == 0
    text = capsys.readouterr().out
    assert "force map (eqs. 19-20)" in text and "R² = " in text
    fm = load_pam(only)
    np.testing.assert_allclose(fm.fa_coef[2], N1.fa_coef[2], rtol=0.01)
    assert json.loads(only.read_text())["identification"]["force_map"]["r2"] > 0.99
    both = tmp_path / "both.json"
    argv = [
        "identify",
        "--ident",
        rig["sweep"],
        "--order",
        "1",
        "--force-map",
        rig["iso"],
        "--params",
        rig["params"],
    ]
    assert _run([*argv, "--out", both, "--dt-max-s", DT, "--max-nfev", "30"]) == 0
    assert load_pam(both).fa_coef == fm.fa_coef


def test_identify_force_records_default_template(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = synthetic_ident_data(N1, "sweep", duration_s=2.0, dt_max_s=DT, input="force")
    path = tmp_path / "force.csv"
    write_csv(path, {"t": rec.t_s, "force_n": rec.force_n, "x_m": rec.x_m})
    out = tmp_path / "f.json"
    assert _run(["identify", "--ident", path, "--order", "1", "--out", out, "--dt-max-s", DT]) == 0
    assert "paper-table1" in capsys.readouterr().out  # the note on where the force map came from
    shifted = tmp_path / "shifted.csv"
    write_csv(shifted, {"t": rec.t_s, "force_n": rec.force_n, "x_m": rec.x_m + 0.01})
    assert _run(["identify", "--ident", shifted, "--order", "1", "--out", out, "--max-nfev", "5"]) == 0
    assert "shifted.csv starts at x_m = 0.01 m" in capsys.readouterr().out
    assert load_pam(out).fa_coef == load_pam("paper-table1").fa_coef


# --- simulate pam --------------------------------------------------------------------------------------


def test_simulate_pam_force_and_pressure(tmp_path: Path) -> None:
    t = np.linspace(0.0, 1.0, 201)
    f = 8.0 * np.sin(2 * np.pi * 2 * t)  # negative half: a net force that pushes
    inp, out = tmp_path / "in.csv", tmp_path / "out.csv"
    write_csv(inp, {"t": t, "force_n": f})
    assert _run(["simulate", "pam", "--params", "dmsp-10-200n", "--input", inp, "--output", out]) == 0
    cols = read_numeric_csv(out, ("t", "x_m", "v_mps"))
    assert list(cols) == ["t", "x_m", "v_mps"]
    ref = simulate_pam(t, DMSP, force_n=f)
    np.testing.assert_array_equal(cols["x_m"], ref.x_m)
    np.testing.assert_array_equal(cols["t"], t)
    assert cols["x_m"].min() < 0.0  # applied as given: it stretches
    write_csv(inp, {"t": t, "pressure_bar": 3.0 * (1 - np.cos(2 * np.pi * t))})
    assert _run(["simulate", "pam", "--params", "paper-table1", "--input", inp, "--output", out]) == 0
    assert np.all(np.isfinite(read_numeric_csv(out, ("x_m",))["x_m"]))


# --- simulate arm --------------------------------------------------------------------------------------


def test_simulate_arm(tmp_path: Path) -> None:
    t = np.arange(0.0, 1.0, 1e-3)
    inp, out = tmp_path / "arm.csv", tmp_path / "arm_out.csv"
    write_csv(inp, {"t": t, "p1_bar": 2.0 + 2.0 * np.sin(2 * np.pi * t), "p2_bar": np.full_like(t, 2.0)})
    assert _run(["simulate", "arm", "--input", inp, "--output", out]) == 0
    with out.open() as fh:
        assert fh.readline().strip() == "t,theta_deg,x1_m,x2_m,p1_bar,p2_bar"
    cols = read_numeric_csv(out, ("t", "theta_deg", "x1_m", "x2_m", "p1_bar", "p2_bar"))
    assert cols["t"].size == t.size and np.all(np.isfinite(cols["theta_deg"]))
    assert cols["theta_deg"].min() >= -10.0 and cols["theta_deg"].max() <= 60.0
    assert np.ptp(cols["theta_deg"]) > 1.0  # the biceps pressure moves the arm
    assert cols["p1_bar"].min() >= 0.0 and cols["p1_bar"].max() <= 6.0
    again = tmp_path / "again.csv"
    assert _run(["simulate", "arm", "--input", inp, "--output", again, "--params", "dmsp-10-200n"]) == 0
    assert again.read_text() == out.read_text()  # deterministic, and the preset is the default muscle
    plant = tmp_path / "plant.json"
    plant.write_text(json.dumps({"valves": {"tau_s": 0.05}, "seed": 3}))
    slow = tmp_path / "slow.csv"
    assert _run(["simulate", "arm", "--input", inp, "--output", slow, "--params", plant]) == 0
    p_slow = read_numeric_csv(slow, ("p1_bar",))["p1_bar"]
    assert p_slow[50] < cols["p1_bar"][50]  # a slower valve lags more behind the 2 bar step at t = 0
    muscle = tmp_path / "muscle.json"
    muscle.write_text(json.dumps({**DMSP.to_dict(), "zeta_n": 6.0}))
    assert _run(["simulate", "arm", "--input", inp, "--output", slow, "--params", muscle]) == 0
    assert not np.array_equal(read_numeric_csv(slow, ("theta_deg",))["theta_deg"], cols["theta_deg"])
    meas = tmp_path / "meas.csv"
    assert _run(["simulate", "arm", "--input", inp, "--output", meas, "--measured"]) == 0
    m = read_numeric_csv(meas, ("theta_deg",))["theta_deg"]
    assert np.max(np.abs(m - cols["theta_deg"])) < 2.0 and not np.array_equal(m, cols["theta_deg"])


# --- --help and bad input ------------------------------------------------------------------------------


@pytest.mark.parametrize("argv", [["identify"], ["simulate"], ["simulate", "pam"], ["simulate", "arm"]])
def test_help(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        _run([*argv, "--help"])
    assert exc.value.code == 0
    assert "usage: rehab" in capsys.readouterr().out


def _w(tmp_path: Path, text: str, name: str = "bad.csv") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_identify_bad_input(rig: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "o.json"
    base = ["identify", "--order", "1", "--out", out, "--params", rig["params"], "--ident"]
    _fails([*base, _w(tmp_path, "t,pressure_bar\n0,1\n0.1,1\n")], capsys, "bad.csv", "missing column", "x_m")
    _fails(
        [*base, _w(tmp_path, "t,pressure_bar,x_m\n0,1,0\n0,1,0\n")], capsys, "bad.csv", "strictly increasing"
    )
    _fails([*base, _w(tmp_path, "t,pressure_bar,x_m\n0,1,0\n0.1,nan,0\n")], capsys, "row 3", "'pressure_bar'")
    _fails([*base, _w(tmp_path, "t,pressure_bar,x_m\n0,1,0\n0.1,x,0\n")], capsys, "row 3", "not a number")
    _fails([*base, _w(tmp_path, "")], capsys, "empty file")
    _fails([*base, tmp_path / "missing.csv"], capsys, "missing.csv")
    _fails([*base, rig["sweep"], "--validate", _w(tmp_path, "t,x_m\n0,0\n1,0\n", "v.csv")], capsys, "v.csv")
    _fails(
        ["identify", "--ident", rig["sweep"], "--out", out, "--params", "no-such-preset"],
        capsys,
        "no-such-preset",
    )
    _fails(["identify", "--out", out], capsys, "--ident")
    _fails(["identify", "--ident", rig["sweep"], "--order", "0", "--out", out], capsys, "order")
    _fails(
        ["identify", "--force-map", _w(tmp_path, "pressure_bar,x_m\n1,0\n", "iso.csv"), "--out", out],
        capsys,
        "force_n",
    )
    assert not out.exists()


def test_simulate_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    o = tmp_path / "o.csv"
    pam = ["simulate", "pam", "--params", "dmsp-10-200n", "--output", o, "--input"]
    _fails([*pam, _w(tmp_path, "t\n0\n1\n")], capsys, "bad.csv", "force_n", "pressure_bar")
    _fails(
        [*pam, _w(tmp_path, "t,force_n\n0,1\n0.2,1\n0.1,1\n")],
        capsys,
        "bad.csv",
        "strictly increasing",
        "sample 2 (0-based)",
    )
    _fails([*pam, _w(tmp_path, "t,force_n\n0,1\n0.1,NaN\n")], capsys, "row 3", "'force_n'", "finite")
    _fails([*pam, _w(tmp_path, "t,pressure_bar\n0,1\n0.1,9\n")], capsys, "pressure_bar", "[0, 8] bar")
    _fails([*pam, _w(tmp_path, "t,force_n\n0,1\n")], capsys, "at least 2 samples")
    _fails(["simulate", "pam", "--params", "festo", "--input", o, "--output", o], capsys, "festo", "preset")
    arm = ["simulate", "arm", "--output", o, "--input"]
    _fails([*arm, _w(tmp_path, "t,p1_bar\n0,1\n0.1,1\n")], capsys, "bad.csv", "missing column", "p2_bar")
    _fails([*arm, _w(tmp_path, "t,p1_bar,p2_bar\n0,1,1\n0,1,1\n")], capsys, "strictly increasing")
    _fails([*arm, _w(tmp_path, "t,p1_bar,p2_bar\n0,1,1\n0.1,inf,1\n")], capsys, "row 3", "'p1_bar'")
    _fails([*arm, _w(tmp_path, "t,p1_bar,p2_bar\n0,1,1\n0.1,1,-2\n")], capsys, "'p2_bar' must be within")
    ok = _w(tmp_path, "t,p1_bar,p2_bar\n0,1,1\n0.1,1,1\n", "ok.csv")
    _fails([*arm, ok, "--params", "nope"], capsys, "nope")
    bad_plant = _w(tmp_path, json.dumps({"valves": {"tau_s": -1}}), "plant.json")
    _fails([*arm, ok, "--params", bad_plant], capsys, "tau_s")
    assert not o.exists()
    assert load_ident_csv  # imported API used by the module fixture's files
