"""Bad inputs to the offline tools: each refused in one line with exit code 2, before any work."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from backend.cli import main
from control_core.pam import load_pam


def refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


def csv(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.fixture
def ok(tmp_path: Path) -> Path:
    return csv(tmp_path, "ok.csv", "t,force_n\n0,10\n0.1,20\n0.2,30\n")


def test_an_absurd_force_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = csv(tmp_path, "f.csv", "t,force_n\n0,10\n0.1,20\n0.2,1e300\n")
    err = refused(
        ["simulate", "pam", "--params", "paper-table1", "--input", bad, "--output", tmp_path / "o.csv"],
        capsys,
    )
    assert "'force_n' reaches 1e+300 N (data row 3)" in err and "newtons" in err
    assert not (tmp_path / "o.csv").exists()


def test_pressures_in_kpa_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = csv(tmp_path, "p.csv", "t,pressure_bar\n0,100\n0.1,300\n")
    err = refused(
        ["simulate", "pam", "--params", "paper-table1", "--input", bad, "--output", tmp_path / "o.csv"],
        capsys,
    )
    assert "'pressure_bar' reaches 100" in err and "not kPa" in err


def test_a_boolean_parameter_is_refused(tmp_path: Path, ok: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = load_pam("paper-table1").to_dict()
    data["zeta_n"] = True
    f = tmp_path / "zeta.json"
    f.write_text(json.dumps(data))
    err = refused(["simulate", "pam", "--params", f, "--input", ok, "--output", tmp_path / "o.csv"], capsys)
    assert "zeta_n = true is not a number" in err


@pytest.mark.parametrize(
    ("doc", "needle"), [({"elbow": 5}, "'elbow' must be a table"), ({"valves": {"nope": 1}}, "nope")]
)
def test_a_malformed_plant_file_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], doc: dict, needle: str
) -> None:
    f = tmp_path / "plant.json"
    f.write_text(json.dumps(doc))
    inp = csv(tmp_path, "in.csv", "t,p1_bar,p2_bar\n0,1,1\n0.01,1,1\n")
    err = refused(["simulate", "arm", "--params", f, "--input", inp, "--output", tmp_path / "o.csv"], capsys)
    assert needle in err


def test_an_unbounded_duration_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    inp = csv(tmp_path, "long.csv", "t,p1_bar,p2_bar\n0,1,1\n1e12,1,1\n")
    err = refused(["simulate", "arm", "--input", inp, "--output", tmp_path / "o.csv"], capsys)
    assert "spans 1e+12 s, over the 14400 s" in err


def test_an_oversized_input_is_refused_before_it_is_read(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, ok: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr("backend.cli.inputs.MAX_INPUT_BYTES", 16)
    err = refused(
        ["simulate", "pam", "--params", "paper-table1", "--input", ok, "--output", tmp_path / "o.csv"], capsys
    )
    assert "MiB an input may have" in err


@pytest.mark.parametrize("target", ["/dev/full", "dir", "sys"])
def test_outputs_that_cannot_be_written(
    tmp_path: Path, ok: Path, capsys: pytest.CaptureFixture[str], target: str
) -> None:
    out = {"/dev/full": Path("/dev/full"), "dir": tmp_path, "sys": Path("/sys/rehab-out.csv")}[target]
    err = refused(["simulate", "pam", "--params", "paper-table1", "--input", ok, "--output", out], capsys)
    assert str(out) in err


def test_study_out_naming_a_file(tmp_path: Path, ok: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert "is a file, not a directory" in refused(["study", "fig10", "--out", ok], capsys)
    assert "cannot create the directory" in refused(["study", "fig10", "--out", "/sys/rehab-studies"], capsys)


def test_tune_and_bench_check_their_output_first(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert "is a directory" in refused(
        ["tune", "--trials", "1", "--storage", f"sqlite:///{tmp_path}"], capsys
    )
    assert "is a directory" in refused(["bench", "cli", "--json", tmp_path], capsys)


def test_identify_refuses_lengths_in_millimetres(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    mm = csv(tmp_path, "mm.csv", "t,x_m,force_n\n0,0,10\n0.1,45,20\n0.2,50,30\n")
    err = refused(["identify", "--ident", mm, "--out", tmp_path / "p.json"], capsys)
    assert "'x_m' reaches 45 (data row 2) for a muscle 0.2 m long" in err and "metres" in err


def test_identify_refuses_pressure_records_without_this_rigs_force_map(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pr = csv(tmp_path, "pr.csv", "t,x_m,pressure_bar\n0,0,1\n0.1,0.01,2\n0.2,0.02,3\n")
    err = refused(["identify", "--ident", pr, "--out", tmp_path / "p.json"], capsys)
    assert "pr.csv: pressure records need this rig's force map" in err and "--force-map" in err
    assert not (tmp_path / "p.json").exists()
