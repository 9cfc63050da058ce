"""control_core.tuning and ``rehab tune``: the shipped controller meets every accuracy target it scores."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from backend.cli import main
from control_core import tuning


def test_shipped_defaults_meet_every_target_of_the_tuning_objective() -> None:
    fig = tuning.evaluate({})
    assert set(tuning.TARGETS) <= set(fig)
    assert tuning.violation(fig) == 0.0, fig


def test_violation_is_relative_miss_per_target() -> None:
    met = {k: t for k, (t, _) in tuning.TARGETS.items()}
    assert tuning.violation(met) == 0.0
    worse = {**met, "sine_2hz_rmse_deg": 1.5, "cmac_vs_pid_rmse_ratio_10_cycles": 2.5}
    assert tuning.violation(worse) == pytest.approx(0.5 + 0.5)


def test_population_tune_resumes_its_optuna_study(tmp_path: Path) -> None:
    """Two trials on two plants, then one more: the study kept in its SQLite storage grows to three."""
    from backend.tune_population import SPACE, tune

    url = f"sqlite:///{tmp_path / 'tune.db'}"
    study = tune(2, 2, seed=5, storage=url, workers=1)
    assert len(study.trials) == 2 and study.best_value >= 0.0
    for k, v in study.best_params.items():
        lo, hi, _ = SPACE[k]
        assert lo <= v <= hi, k
    assert len(tune(1, 2, seed=5, storage=url, workers=1).trials) == 3


def test_unknown_or_out_of_range_setting_names_the_field() -> None:
    with pytest.raises(ValueError, match="pid_kpp"):
        tuning.controller({"pid_kpp": 1.0})
    with pytest.raises(ValueError, match="filter_hz"):
        tuning.controller({"filter_hz": -3.0})


def test_cli_bad_input_exits_2_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    for argv in (
        ["tune", "--trials", "0"],
        ["tune", "--check", "--around", str(bad)],
        ["tune", "--check", "--around", str(tmp_path / "no.json")],
        ["tune", "--trials", "1", "--storage", "mysql://nobody@127.0.0.1:1/x"],
    ):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith("rehab tune: error:") and err.count("\n") == 1, err
    bad.write_text(json.dumps({"cmac_eta": -1.0}))
    with pytest.raises(SystemExit):
        main(["tune", "--around", str(bad), "--check"])
    assert "eta" in capsys.readouterr().err
