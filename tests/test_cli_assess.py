"""``rehab assess``: the table of estimates beside the truth, the JSON it writes, and its one-line refusals."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from backend.cli import main


def refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


def test_assess_prints_each_estimate_beside_the_truth_and_writes_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "iso.json"
    assert main(["assess", "isometric", "--patient", "mild", "--seed", "3", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    lines = text.splitlines()
    assert lines[0].startswith("patient mild, range -5..55 deg, speed cap 150 deg/s, own muscle model")
    assert lines[1].split() == ["assessment", "quantity", "estimate", "truth", "tolerance", "met"]
    row = next(line for line in lines if "isometric_flex_mean_nm" in line).split()
    estimate, truth = float(row[2]), float(row[3])
    assert truth == pytest.approx(1.125) and abs(estimate - truth) <= 0.1125 and row[-1] == "yes"
    assert lines[-1] == "8 of 8 within tolerance"
    doc = json.loads(out.read_text())
    (plant,) = doc["plants"]
    assert plant["seed"] == 3
    findings = plant["assessments"][0]["findings"]
    assert {f["quantity"] for f in findings} >= {"isometric_flex_mean_nm", "isometric_ext_mean_nm"}
    assert all(f["met"] for f in findings)


def test_assess_prom_on_a_plant_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from control_core.population import plant_to_json, sample_plants

    f = tmp_path / "plant.json"
    f.write_text(json.dumps(plant_to_json(sample_plants(1, 0)[0])))
    assert main(["assess", "prom", "--plant", str(f)]) == 0
    text = capsys.readouterr().out
    assert "prom_range_deg" in text and text.splitlines()[-1].endswith("within tolerance")


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["assess", "prom", "--patient", "frail"],
            "--patient 'frail' is not a preset (none, mild, moderate, severe)",
        ),
        (
            ["assess", "prom", "--min-deg", "30", "--max-deg", "20"],
            "theta_max_deg=20 must be above theta_min_deg=30",
        ),
        (["assess", "prom", "--min-deg", "-40"], "leaves the device's range -10..60 deg"),
        (["assess", "prom", "--min-deg", "10", "--max-deg", "15"], "too narrow for a range of motion"),
        (["assess", "stretch", "--speed-cap", "60"], "a stretch test needs at least 3"),
        (["assess", "prom", "--speed-cap", "nan"], "speed_cap_deg_s=nan is outside the allowed range"),
        (["assess", "prom", "--seed", "-1"], "--seed=-1 is outside the allowed range [0, 2147483647]"),
        (["assess", "prom", "--population", "0"], "--population=0 is outside the allowed range [1, 500]"),
        (["assess", "grip"], "invalid choice: 'grip'"),
    ],
)
def test_assess_refuses_bad_inputs_in_one_line(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    err = refused(argv, capsys)
    assert message in err, err


def test_assess_refuses_a_missing_plant_file_and_an_unwritable_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    err = refused(["assess", "prom", "--plant", tmp_path / "nope.json"], capsys)
    assert "cannot read plant file" in err
    err = refused(["assess", "prom", "--json", tmp_path], capsys)
    assert "is a directory" in err


def test_assess_after_a_calibration_uses_its_controller(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["assess", "isometric", "--patient", "mild", "--calibrate"]) == 0
    text = capsys.readouterr().out
    assert "each arm calibrated first" in text.splitlines()[0]
    assert text.splitlines()[-1] == "8 of 8 within tolerance"
