"""The shipped deployment files and the guide agree with the product."""

from __future__ import annotations

import configparser
import re
from pathlib import Path

import pytest

from backend.cli import build_parser
from backend.settings import Settings

ROOT = Path(__file__).resolve().parents[2]
GUIDE = (ROOT / "docs" / "deployment.md").read_text()


def _unit(name: str) -> configparser.ConfigParser:
    cp = configparser.ConfigParser(strict=False, interpolation=None, comment_prefixes=("#",))
    cp.optionxform = str  # type: ignore[assignment,method-assign]
    cp.read_string((ROOT / "deploy" / name).read_text())
    return cp


def test_the_unit_gives_the_loop_its_real_time_limits_and_not_the_whole_service() -> None:
    svc = _unit("rehab-pam.service")["Service"]
    assert svc["LimitRTPRIO"] == "80"  # the loop thread asks for SCHED_FIFO priority 80 (backend/engine)
    assert svc["LimitMEMLOCK"] == "infinity"
    assert "CPUSchedulingPolicy" not in svc and "CPUSchedulingPriority" not in svc
    assert svc["RestrictRealtime"] == "no" and "MemoryDenyWriteExecute" not in svc  # numba writes code
    assert svc["ExecStart"] == "/opt/rehab-pam/bin/rehab serve"
    assert svc["RestartPreventExitStatus"] == "2"  # a refused setting is not retried
    assert svc["User"] == "rehab" and svc["StateDirectory"] == "rehab-pam"
    text = (ROOT / "deploy" / "rehab-pam.service").read_text()
    env = dict(m.split("=", 1) for m in re.findall(r"^Environment=(\S+)$", text, re.M))
    assert env == {
        "REHAB_CONFIG": "/etc/rehab-pam/rehab.toml",
        "REHAB_DATA_DIR": "/var/lib/rehab-pam",
        "NUMBA_CACHE_DIR": "/var/cache/rehab-pam/numba",
    }
    for value in env.values():
        assert value in GUIDE  # the guide's commands use the same places


def test_the_engine_asks_for_the_priority_the_unit_allows() -> None:
    source = (ROOT / "backend" / "engine" / "engine.py").read_text()
    priorities = {int(p) for p in re.findall(r"^RT_PRIORITY = (\d+)", source, re.M)}
    assert priorities and max(priorities) <= 80, priorities


def test_the_backup_timer_runs_the_backup_command() -> None:
    assert _unit("rehab-pam-backup.service")["Service"]["ExecStart"] == "/opt/rehab-pam/bin/rehab db backup"
    assert _unit("rehab-pam-backup.timer")["Timer"]["OnCalendar"]


def test_the_proxy_forwards_what_the_server_trusts() -> None:
    conf = (ROOT / "deploy" / "nginx-rehab-pam.conf").read_text()
    for header in ("X-Forwarded-For", "X-Forwarded-Proto", "Upgrade", "Host"):
        assert f"proxy_set_header {header}" in conf
    assert "proxy_pass http://127.0.0.1:8000" in conf
    assert "trusted_proxies" in GUIDE and "trusted_proxies" in Settings.model_fields


COMMANDS = sorted(set(re.findall(r"(?:bin/|`|^)rehab ((?:[a-z][a-z-]*)(?: (?:[a-z][a-z-]*))?)", GUIDE, re.M)))


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_of_the_guide_exists(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    words = command.split()
    parser = build_parser()
    with pytest.raises(SystemExit) as exc:
        parser.parse_args([*words, "--help"])
    if exc.value.code != 0:  # "rehab db backup" parses; "rehab station" would not
        pytest.fail(f"`rehab {command}` in docs/deployment.md is no command: {capsys.readouterr().err}")


def test_every_setting_the_guide_names_exists() -> None:
    named = set(re.findall(r"`([a-z_]+) = ", GUIDE)) | set(re.findall(r"\(`([a-z_]+)`", GUIDE))
    settings = named & {n for n in named if "_" in n or n in Settings.model_fields}
    missing = {n for n in settings if n not in Settings.model_fields}
    assert not missing, missing


def test_the_readme_points_to_the_guide() -> None:
    assert "docs/deployment.md" in (ROOT / "README.md").read_text()
