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


def test_search_samples_within_the_space_and_sorts_best_first() -> None:
    trials = tuning.search(2, seed=3, around={}, spread=0.05, workers=1)
    assert [t.violation for t in trials] == sorted(t.violation for t in trials)
    for t in trials:
        for k, v in t.setting.items():
            lo, hi, _ = tuning.SPACE[k]
            assert lo <= v <= hi, k


def test_unknown_or_out_of_range_setting_names_the_field() -> None:
    with pytest.raises(ValueError, match="pid_kpp"):
        tuning.controller({"pid_kpp": 1.0})
    with pytest.raises(ValueError, match="filter_hz"):
        tuning.controller({"filter_hz": -3.0})


def test_cli_bad_input_exits_2_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    for argv in (
        ["tune", "--samples", "0"],
        ["tune", "--around", str(bad)],
        ["tune", "--around", str(tmp_path / "no.json")],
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
