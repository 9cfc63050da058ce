"""docs/deployment.md's "Several stations on PostgreSQL": the first administrator from the command line,
two servers on one database, a pg_dump backup (skipped, with the reason, without a PostgreSQL server)."""

from __future__ import annotations

import io
import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import create_engine, text

from backend.cli import main
from sessions_db.db import head_revision, normalise_url

PG_URL = os.environ.get("REHAB_TEST_POSTGRES_URL")
ROOT = Path(__file__).resolve().parents[2]
SECRET = "correct horse battery"
pytestmark = [
    pytest.mark.postgres,
    pytest.mark.skipif(
        not PG_URL, reason="REHAB_TEST_POSTGRES_URL is not set (no PostgreSQL server; .ci/run provides one)"
    ),
]


@pytest.fixture
def pg_url() -> Iterator[str]:
    """A database of its own for the test (pg_dump dumps a whole database)."""
    assert PG_URL
    name = f"rehab_ops_{uuid.uuid4().hex[:10]}"
    admin = create_engine(normalise_url(PG_URL), isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    base, _, _ = normalise_url(PG_URL).rpartition("/")
    yield f"{base}/{name}"
    with admin.connect() as conn:
        conn.execute(text(f'DROP DATABASE "{name}" WITH (FORCE)'))
    admin.dispose()


def rehab(
    argv: list[str], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], stdin: str = ""
) -> tuple[int, str, str]:
    monkeypatch.setattr("sys.stdin", io.StringIO(stdin))
    try:
        code = main(argv)
    except SystemExit as exc:
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def test_first_admin_and_schema_from_the_command_line(
    pg_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    db = ["--database-url", pg_url, "--data-dir", str(tmp_path)]
    code, out, err = rehab(["db", "current", *db], monkeypatch, capsys)
    assert code == 0 and "(empty database)" in out, err
    code, out, err = rehab(["admin", "create", "chief", "--password-stdin", *db], monkeypatch, capsys, SECRET)
    assert code == 0, err
    code, out, _ = rehab(["db", "current", *db], monkeypatch, capsys)
    assert f"current {head_revision()}" in out and "up to date" in out
    code, out, _ = rehab(["admin", "list", *db], monkeypatch, capsys)
    assert "chief" in out and "admin" in out
    assert not list(tmp_path.glob("*.sqlite3"))  # nothing went to a SQLite file


@pytest.mark.skipif(shutil.which("pg_dump") is None, reason="pg_dump is not installed")
def test_a_pg_dump_backup(
    pg_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    db = ["--database-url", pg_url, "--data-dir", str(tmp_path)]
    assert rehab(["admin", "create", "chief", "--password-stdin", *db], monkeypatch, capsys, SECRET)[0] == 0
    out_file = tmp_path / "station.pgdump"
    code, out, err = rehab(["db", "backup", "--out", str(out_file), *db], monkeypatch, capsys)
    assert code == 0, err
    listing = subprocess.run(
        ["pg_restore", "--list", str(out_file)], capture_output=True, text=True, check=True
    ).stdout
    assert "TABLE public clinicians" in listing and "TABLE DATA public clinicians" in listing
    assert not list(tmp_path.glob("*.partial"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _get(url: str, data: bytes | None = None) -> tuple[int, dict]:
    req = urllib.request.Request(url, data=data, headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read() or b"{}")


def test_two_servers_on_one_database(
    pg_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    assert (
        rehab(
            ["admin", "create", "chief", "--password-stdin", "--database-url", pg_url],
            monkeypatch,
            capsys,
            SECRET,
        )[0]
        == 0
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("REHAB_")}
    env.update(PYTHONPATH=str(ROOT), REHAB_DATABASE_URL=pg_url)
    servers = []
    try:
        for station in ("gym-1", "gym-2"):  # one after the other, as stations come up
            port = _free_port()
            argv = [sys.executable, "-m", "backend.cli", "serve", "--port", str(port), "--viser-port", "0",
                    "--stop-port", "-1", "--data-dir", str(tmp_path / station)]  # fmt: skip
            proc = subprocess.Popen(
                argv, env={**env, "REHAB_STATION": station}, cwd=tmp_path, stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT, text=True,
            )  # fmt: skip
            servers.append((station, port, proc))
            deadline = time.monotonic() + 300.0
            health: dict = {}
            while time.monotonic() < deadline and proc.poll() is None:
                try:
                    status, health = _get(f"http://127.0.0.1:{port}/api/health")
                    if status == 200:
                        break
                except OSError:
                    pass
                time.sleep(0.2)  # polling a real server's start-up
            assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
            assert health.get("station") == station and health.get("database") == "ok", health
        # one account, one database: a token from one station is a log-in on the other
        login = json.dumps({"username": "chief", "password": SECRET}).encode()
        (_, a_port, _), (_, b_port, _) = servers
        status, answer = _get(f"http://127.0.0.1:{a_port}/api/auth/token", login)
        assert status == 200
        req = urllib.request.Request(
            f"http://127.0.0.1:{b_port}/api/clinicians",
            headers={"Authorization": f"Bearer {answer['access_token']}"},
        )
        with urllib.request.urlopen(req, timeout=5) as r:
            assert [c["username"] for c in json.loads(r.read())] == ["chief"]
    finally:
        for _, _, proc in servers:
            proc.terminate()
        for _, _, proc in servers:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            if proc.stdout is not None:
                proc.stdout.close()


def test_a_restore_is_refused_while_a_server_serves_a_station_on_the_database(
    pg_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from backend.host_lock import StationClaim

    db = ["--database-url", pg_url, "--data-dir", str(tmp_path)]
    assert rehab(["admin", "create", "chief", "--password-stdin", *db], monkeypatch, capsys, SECRET)[0] == 0
    out_file = tmp_path / "station.pgdump"
    assert rehab(["db", "backup", "--out", str(out_file), *db], monkeypatch, capsys)[0] == 0
    claim = StationClaim(pg_url, "ward-3").acquire()  # what a running server holds
    try:
        code, _, err = rehab(["db", "restore", str(out_file), "--yes", *db], monkeypatch, capsys)
        assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
        assert "in use by a server" in err and "stop every server" in err
    finally:
        claim.release()
    code, out, err = rehab(["db", "restore", str(out_file), "--yes", *db], monkeypatch, capsys)
    assert code == 0, err
