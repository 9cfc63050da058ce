"""Every start-up failure of ``rehab serve`` is one line naming what is wrong, and exit code 2."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from sqlalchemy import text

from backend.cli import main
from sessions_db.db import Database


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for key in list(os.environ):
        if key.startswith("REHAB_"):
            monkeypatch.delenv(key)


def refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


def serve(tmp_path: Path, *extra: str) -> list[str]:
    return ["serve", "--data-dir", str(tmp_path / "data"), "--viser-port", "0", "--stop-port", "-1", *extra]


@pytest.mark.parametrize(
    ("env", "needle"),
    [
        ({"REHAB_DATABASE_URL": "mysql://u:p@localhost/db"}, "unsupported database 'mysql'"),
        ({"REHAB_DATABASE_URL": "postgresql://u@h:notaport/db"}, "malformed database URL"),
        (
            {"REHAB_DATABASE_URL": "postgresql://rehab:wrong@127.0.0.1:1/rehab"},
            "the database cannot be reached",
        ),
        ({"REHAB_ARM": "udp://127.0.0.1:99999"}, "REHAB_ARM='udp://127.0.0.1:99999'"),
        ({"REHAB_ARM": "udp://no-such-device.invalid:5005"}, "cannot be resolved"),
        ({"REHAB_PORT": "http"}, "REHAB_PORT='http'"),
        ({"REHAB_LOG_LEVEL": "chatty"}, "REHAB_LOG_LEVEL='chatty'"),
    ],
)
def test_bad_settings_and_unreachable_databases(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    env: dict[str, str],
    needle: str,
) -> None:
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    assert needle in refused(serve(tmp_path), capsys)


def test_a_taken_http_port(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        err = refused(serve(tmp_path, "--port", str(port)), capsys)
    assert f"HTTP port {port} on 127.0.0.1: cannot listen" in err and "taken" in err


def test_a_data_directory_that_is_a_file_or_cannot_be_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    assert "is not a directory" in refused(["serve", "--data-dir", str(f), "--viser-port", "0"], capsys)
    # /sys refuses a new directory even to root (a read-only place on every Linux host)
    err = refused(["serve", "--data-dir", "/sys/rehab-pam-data", "--viser-port", "0"], capsys)
    assert "data directory /sys/rehab-pam-data is not writable" in err


def test_a_corrupt_database_file_and_a_newer_schema(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = tmp_path / "data"
    data.mkdir()
    (data / "rehab.sqlite3").write_bytes(b"\x00garbage" * 4096)
    assert "not a SQLite database or is damaged" in refused(serve(tmp_path), capsys)
    (data / "rehab.sqlite3").unlink()
    db = Database(f"sqlite:///{data / 'rehab.sqlite3'}")
    db.upgrade()
    with db.engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = '0099_future'"))
    db.dispose()
    assert "newer than this rehab-pam knows" in refused(serve(tmp_path), capsys)


def test_pending_migrations_without_auto_upgrade(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from sessions_db.db import upgrade

    data = tmp_path / "data"
    db = Database(f"sqlite:///{data / 'rehab.sqlite3'}")
    upgrade(db.engine, "0001")
    db.dispose()
    monkeypatch.setenv("REHAB_AUTO_UPGRADE", "false")
    assert "run `rehab db upgrade`" in refused(serve(tmp_path), capsys)


def test_the_whole_process_prints_one_line_and_exits_2(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("REHAB_")}
    env["REHAB_DATABASE_URL"] = "mysql://u:p@localhost/db"
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[2])
    done = subprocess.run(
        [sys.executable, "-m", "backend.cli", *serve(tmp_path)],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip() == (
        "rehab serve: error: invalid setting REHAB_DATABASE_URL='mysql://u:***@localhost/db': "
        "unsupported database 'mysql': use sqlite:///PATH or postgresql://USER@HOST/DB"
    )
