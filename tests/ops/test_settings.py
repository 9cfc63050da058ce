"""Settings: pydantic-settings' sources in the usual order, errors named as given, the sample config."""

from __future__ import annotations

import logging
import tomllib
from pathlib import Path

import pytest

from backend.cli import main
from backend.settings import Settings, load_settings, sample_config, unknown_variables


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    for key in list(os.environ):
        if key.startswith("REHAB_"):
            monkeypatch.delenv(key)


def test_flags_beat_environment_beat_file_beat_defaults(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = tmp_path / "rehab.toml"
    cfg.write_text('port = 18555\nstation = "from-file"\nviser_port = 0\n')
    assert load_settings().port == 8000
    assert load_settings(cfg).port == 18555
    monkeypatch.setenv("REHAB_PORT", "18556")
    s = load_settings(cfg)
    assert (s.port, s.station, s.viser_port) == (18556, "from-file", 0)
    assert load_settings(cfg, port=18557).port == 18557
    monkeypatch.setenv("REHAB_CONFIG", str(cfg))
    assert load_settings().station == "from-file"  # REHAB_CONFIG names the file


def test_json_config_file(tmp_path: Path) -> None:
    cfg = tmp_path / "rehab.json"
    cfg.write_text('{"port": 18600, "arm": "udp://10.0.0.2:5005"}')
    s = load_settings(cfg)
    assert (s.port, s.arm) == (18600, "udp://10.0.0.2:5005")


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("prot = 18555\n", "unknown key 'prot' (did you mean 'port'?)"),
        ("port = 99999\n", "invalid key 'port' = 99999"),
        ('arm = "udp://127.0.0.1:99999"\n', "UDP port 99999 is outside [1, 65535]"),
        ("port = \n", "not TOML"),
        ("[port]\nx = 1\n", "invalid key 'port'"),
    ],
)
def test_config_file_errors_name_the_file_and_its_key(tmp_path: Path, text: str, needle: str) -> None:
    cfg = tmp_path / "rehab.toml"
    cfg.write_text(text)
    with pytest.raises(ValueError) as exc:
        load_settings(cfg)
    assert str(cfg) in str(exc.value) and needle in str(exc.value), exc.value
    assert "REHAB_" not in str(exc.value)


def test_a_missing_config_file_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="does not exist"):
        load_settings(tmp_path / "nope.toml")


def test_environment_errors_name_the_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("REHAB_ARM", "udp://127.0.0.1:99999")
    with pytest.raises(ValueError, match=r"REHAB_ARM='udp://127.0.0.1:99999'.*outside \[1, 65535\]"):
        load_settings()


@pytest.mark.parametrize("url", ["mysql://u:p@localhost/db", "oracle://x", "nonsense"])
def test_unsupported_database_urls_are_refused(url: str) -> None:
    with pytest.raises(ValueError, match="unsupported database"):
        load_settings(database_url=url)


def test_an_unknown_rehab_variable_is_warned_with_the_closest_name(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setenv("REHAB_OUTAGE_BUDGET_MSS", "20")
    monkeypatch.setenv("REHAB_TEST_POSTGRES_URL", "postgresql://x")  # the suite's own: no warning
    with caplog.at_level(logging.WARNING, logger="rehab.settings"):
        s = load_settings()
    assert s.outage_budget_ms == Settings().outage_budget_ms
    (line,) = [r.getMessage() for r in caplog.records if r.name == "rehab.settings"]
    assert "REHAB_OUTAGE_BUDGET_MSS" in line and "did you mean REHAB_OUTAGE_BUDGET_MS" in line
    assert unknown_variables({"REHAB_PORT": "1", "PATH": "/bin"}) == []


def test_the_sample_config_lists_every_setting_at_its_default(tmp_path: Path) -> None:
    text = sample_config()
    for name, info in Settings.model_fields.items():
        assert f"# {name} =" in text and f"REHAB_{name.upper()}" in text
        assert (info.description or "") in text
    # uncommented, the sample is a valid config file that changes nothing
    body = "\n".join(
        line[2:]
        for line in text.splitlines()
        if line.startswith("# ") and " = " in line and "(no default)" not in line
    )
    data = tomllib.loads(body)
    assert set(data) | {n for n, f in Settings.model_fields.items() if f.default is None} == set(
        Settings.model_fields
    )
    cfg = tmp_path / "sample.toml"
    cfg.write_text(body)
    assert load_settings(cfg) == load_settings()


def test_rehab_config_sample_prints_it(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "sample"]) == 0
    assert capsys.readouterr().out.strip() == sample_config().strip()


def test_rehab_config_check(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "rehab.toml"
    cfg.write_text("prot = 1\n")
    with pytest.raises(SystemExit) as exc:
        main(["config", "check", "--config", str(cfg)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "unknown key 'prot'" in err
    cfg.write_text("port = 18000\n")
    assert main(["config", "check", "--config", str(cfg)]) == 0
    assert "port = 18000" in capsys.readouterr().out
