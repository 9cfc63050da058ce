"""``rehab admin`` and ``rehab db``: the first administrator, accounts, schema, backups and restores."""

from __future__ import annotations

import io
import logging
import os
import sqlite3
import threading
from pathlib import Path

import pytest
from sqlalchemy import select, text

from backend.auth import verify_password
from backend.cli import main
from sessions_db.db import Database, current_revision, head_revision, upgrade
from sessions_db.models import AuditLog, Clinician

SECRET = "correct horse battery"


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for key in list(os.environ):
        if key.startswith("REHAB_") and key != "REHAB_TEST_POSTGRES_URL":
            monkeypatch.delenv(key)


def rehab(
    argv: list[str], capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, stdin: str = ""
) -> tuple[int, str, str]:
    monkeypatch.setattr("sys.stdin", io.StringIO(stdin))
    try:
        code = main(argv)
    except SystemExit as exc:
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def one_line_error(code: int, err: str) -> str:
    assert code == 2, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    return err.strip()


def test_first_admin_from_stdin_is_never_echoed_logged_or_audited(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    d = ["--data-dir", str(tmp_path)]
    with caplog.at_level(logging.DEBUG):
        code, out, err = rehab(
            ["admin", "create", "chief", "--display-name", "Dr Chief", "--password-stdin", *d],
            capsys, monkeypatch, SECRET + "\n",
        )  # fmt: skip
    assert code == 0, err
    assert "created admin 'chief'" in out
    assert SECRET not in out + err + caplog.text
    db = Database(f"sqlite:///{tmp_path / 'rehab.sqlite3'}")
    try:
        with db.read_session() as s:
            c = s.scalar(select(Clinician).where(Clinician.username == "chief"))
            assert c is not None and c.role == "admin" and c.active and c.display_name == "Dr Chief"
            assert verify_password(c.password_hash, SECRET) and SECRET not in c.password_hash
            audit = list(s.scalars(select(AuditLog)))
            assert [a.action for a in audit] == ["clinician.create"] and audit[0].actor_id is None
        raw = (tmp_path / "rehab.sqlite3").read_bytes() + (tmp_path / "rehab.sqlite3-wal").read_bytes()
        assert SECRET.encode() not in raw
    finally:
        db.dispose()
    code, out, _ = rehab(["admin", "list", *d], capsys, monkeypatch)
    assert code == 0 and "chief" in out and "admin" in out and "yes" in out


@pytest.mark.parametrize(
    ("argv", "stdin", "needle"),
    [
        (["admin", "create", "chief", "--password-stdin"], "short\n", "10-256 characters"),
        (["admin", "create", "chief"], "", "no terminal to ask the password on"),
        (["admin", "create", " chief", "--password-stdin"], SECRET + "\n", "edge spaces"),
        (["admin", "reset-password", "nobody", "--password-stdin"], SECRET + "\n", "no account 'nobody'"),
        (["admin", "deactivate", "nobody"], "", "no account 'nobody'"),
        (["admin", "create", "x", "--role", "root", "--password-stdin"], SECRET + "\n", "invalid choice"),
    ],
)
def test_admin_refusals_are_one_line(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    argv: list[str],
    stdin: str,
    needle: str,
) -> None:
    code, _, err = rehab([*argv, "--data-dir", str(tmp_path)], capsys, monkeypatch, stdin)
    assert needle in one_line_error(code, err)


def test_duplicate_reset_and_deactivate(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    d = ["--data-dir", str(tmp_path)]
    assert rehab(["admin", "create", "chief", "--password-stdin", *d], capsys, monkeypatch, SECRET)[0] == 0
    code, _, err = rehab(["admin", "create", "chief", "--password-stdin", *d], capsys, monkeypatch, SECRET)
    assert "already taken" in one_line_error(code, err)
    code, _, err = rehab(["admin", "deactivate", "chief", *d], capsys, monkeypatch)
    assert "last active administrator" in one_line_error(code, err)
    new = "another long secret"
    assert (
        rehab(["admin", "reset-password", "chief", "--password-stdin", *d], capsys, monkeypatch, new)[0] == 0
    )
    assert rehab(["admin", "create", "nurse", "--role", "clinician", "--password-stdin", *d], capsys, monkeypatch, SECRET)[0] == 0  # fmt: skip
    assert rehab(["admin", "deactivate", "nurse", *d], capsys, monkeypatch)[0] == 0
    db = Database(f"sqlite:///{tmp_path / 'rehab.sqlite3'}")
    try:
        with db.read_session() as s:
            chief = s.scalar(select(Clinician).where(Clinician.username == "chief"))
            nurse = s.scalar(select(Clinician).where(Clinician.username == "nurse"))
            assert chief is not None and nurse is not None
            assert verify_password(chief.password_hash, new) and not verify_password(
                chief.password_hash, SECRET
            )
            assert not nurse.active and chief.active
            audit = [a.new for a in s.scalars(select(AuditLog).where(AuditLog.action == "clinician.update"))]
            assert all(new not in str(a) for a in audit)
    finally:
        db.dispose()


def test_db_current_and_history(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    d = ["--data-dir", str(tmp_path)]
    code, out, err = rehab(["db", "current", *d], capsys, monkeypatch)
    assert code == 0, err
    assert f"current (empty database)  latest {head_revision()}" in out
    assert rehab(["db", "upgrade", *d], capsys, monkeypatch)[0] == 0
    code, out, _ = rehab(["db", "current", *d], capsys, monkeypatch)
    assert f"current {head_revision()}  latest {head_revision()}  (up to date)" in out
    code, out, _ = rehab(["db", "history", *d], capsys, monkeypatch)
    assert out.splitlines()[0].startswith("0001") and "<- current" in out.splitlines()[-1]


def _writer(db: Database, stop: threading.Event, acked: list[int]) -> None:
    """Commits one row after another; a row's number is appended once its commit returned."""
    i = 0
    while not stop.is_set():
        i += 1
        with db.transaction() as s:
            s.add(Clinician(username=f"u{i}", display_name="x", password_hash="x", role="clinician"))
        acked.append(i)


def test_backup_while_writing_keeps_every_acknowledged_row_and_restore_brings_it_back(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    d = ["--data-dir", str(tmp_path)]
    db = Database(f"sqlite:///{tmp_path / 'rehab.sqlite3'}")
    db.upgrade()
    stop, acked = threading.Event(), []
    t = threading.Thread(target=_writer, args=(db, stop, acked))
    t.start()
    try:
        deadline = threading.Event()
        while len(acked) < 50 and t.is_alive():
            deadline.wait(0.001)
        before = len(acked)
        out_file = tmp_path / "b" / "live.sqlite3"
        code, out, err = rehab(["db", "backup", "--out", str(out_file), *d], capsys, monkeypatch)
        target = len(acked) + 50
        while len(acked) < target and t.is_alive():  # the writer kept going during and after the backup
            deadline.wait(0.001)
    finally:
        stop.set()
        t.join(timeout=30)
    assert code == 0, err
    assert "integrity_check ok" in out
    conn = sqlite3.connect(out_file)
    try:
        assert conn.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
        names = {r[0] for r in conn.execute("SELECT username FROM clinicians")}
    finally:
        conn.close()
    assert {f"u{i}" for i in range(1, before + 1)} <= names  # every acknowledged row
    total = len(acked)
    assert len(names) < total  # the writer went on after the backup
    db.dispose()
    code, _, err = rehab(["db", "restore", str(out_file), *d], capsys, monkeypatch)
    assert "--yes" in one_line_error(code, err)
    code, out, err = rehab(["db", "restore", str(out_file), "--yes", *d], capsys, monkeypatch)
    assert code == 0, err
    db = Database(f"sqlite:///{tmp_path / 'rehab.sqlite3'}")
    try:
        with db.read_session() as s:
            restored = {c.username for c in s.scalars(select(Clinician))}
            assert s.execute(text("PRAGMA integrity_check")).all() == [("ok",)]
        assert restored == names
    finally:
        db.dispose()
    saved = next(iter((tmp_path / "backups").glob("*before-restore*")))
    conn = sqlite3.connect(saved)
    try:
        assert conn.execute("SELECT count(*) FROM clinicians").fetchone()[0] == total
    finally:
        conn.close()


def test_upgrade_from_the_previous_schema_backs_up_first(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    db = Database(f"sqlite:///{tmp_path / 'rehab.sqlite3'}")
    upgrade(db.engine, "0001")
    with db.transaction() as s:
        s.add(Clinician(username="old", display_name="x", password_hash="x", role="admin"))
    db.dispose()
    code, out, err = rehab(["db", "upgrade", "--data-dir", str(tmp_path)], capsys, monkeypatch)
    assert code == 0, err
    assert f"upgraded from 0001 to {head_revision()}" in out
    (backup,) = (tmp_path / "backups").glob("*before-*.sqlite3")
    conn = sqlite3.connect(backup)
    try:
        assert conn.execute("SELECT version_num FROM alembic_version").fetchone() == ("0001",)
        assert conn.execute("SELECT username FROM clinicians").fetchall() == [("old",)]
    finally:
        conn.close()
    db = Database(f"sqlite:///{tmp_path / 'rehab.sqlite3'}")
    try:
        assert current_revision(db.engine) == head_revision()
    finally:
        db.dispose()


def test_start_up_upgrade_backs_up_a_database_of_the_previous_schema(tmp_path: Path) -> None:
    from backend.cli.common import open_database
    from backend.settings import load_settings

    db = Database(f"sqlite:///{tmp_path / 'rehab.sqlite3'}")
    upgrade(db.engine, "0001")
    db.dispose()
    settings = load_settings(data_dir=tmp_path)
    opened = open_database(settings)
    try:
        assert current_revision(opened.engine) == head_revision()
    finally:
        opened.dispose()
    assert len(list((tmp_path / "backups").glob("*.sqlite3"))) == 1
    open_database(settings).dispose()  # at head: no second backup
    assert len(list((tmp_path / "backups").glob("*.sqlite3"))) == 1


def test_a_newer_schema_and_a_corrupt_file_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    db = Database(f"sqlite:///{tmp_path / 'rehab.sqlite3'}")
    db.upgrade()
    with db.engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = '0099_future'"))
    db.dispose()
    for argv in (["db", "current"], ["db", "upgrade"], ["admin", "list"]):
        code, _, err = rehab([*argv, "--data-dir", str(tmp_path)], capsys, monkeypatch)
        assert "'0099_future' is newer than this rehab-pam knows" in one_line_error(code, err)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "rehab.sqlite3").write_bytes(b"this is no database at all" * 100)
    code, _, err = rehab(["db", "current", "--data-dir", str(bad)], capsys, monkeypatch)
    assert "not a SQLite database or is damaged" in one_line_error(code, err)


@pytest.mark.parametrize("case", ["exists", "directory", "readonly"])
def test_backup_refuses_an_output_it_cannot_write(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, case: str
) -> None:
    if case == "readonly" and os.geteuid() == 0:
        pytest.skip("root writes into a read-only directory")
    d = ["--data-dir", str(tmp_path / "data")]
    assert rehab(["db", "upgrade", *d], capsys, monkeypatch)[0] == 0
    out = tmp_path / "out"
    out.mkdir()
    target = {"exists": out / "x.sqlite3", "directory": out, "readonly": out / "x.sqlite3"}[case]
    if case == "exists":
        target.write_bytes(b"keep me")
    if case == "readonly":
        out.chmod(0o500)
    try:
        code, _, err = rehab(["db", "backup", "--out", str(target), *d], capsys, monkeypatch)
    finally:
        out.chmod(0o700)
    one_line_error(code, err)
    if case == "exists":
        assert target.read_bytes() == b"keep me"


def test_data_dir_that_is_a_file_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    code, _, err = rehab(["db", "current", "--data-dir", str(f)], capsys, monkeypatch)
    assert "is not a directory" in one_line_error(code, err)


def test_alembic_itself_works_in_the_checkout(tmp_path: Path) -> None:
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    db = Database(f"sqlite:///{tmp_path / 'rehab.sqlite3'}")
    db.upgrade()
    db.dispose()
    env = {k: v for k, v in os.environ.items() if not k.startswith("REHAB_")}
    env.update(REHAB_DATA_DIR=str(tmp_path), PYTHONPATH=str(root))
    alembic = [sys.executable, "-m", "alembic", "-c", str(root / "alembic.ini")]
    done = subprocess.run(
        [*alembic, "current"], capture_output=True, text=True, env=env, cwd=root, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert f"{head_revision()} (head)" in done.stdout
    sql = subprocess.run(
        [*alembic, "upgrade", "head", "--sql"], capture_output=True, text=True, env=env, cwd=root, timeout=120
    )
    assert sql.returncode == 0, sql.stderr
    assert (
        "CREATE TABLE clinicians" in sql.stdout
        and "UPDATE alembic_version SET version_num='0002'" in sql.stdout
    )


def test_rehab_db_upgrade_sql_prints_the_migrations(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    code, out, err = rehab(["db", "upgrade", "--sql", "--data-dir", str(tmp_path)], capsys, monkeypatch)
    assert code == 0, err
    assert "CREATE TABLE clinicians" in out and not (tmp_path / "rehab.sqlite3").exists()


@pytest.mark.parametrize("held_by", ["data directory", "station claim"])
def test_restore_is_refused_while_a_server_uses_the_database_and_changes_nothing(
    held_by: str, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from backend.host_lock import DataDirLock, StationClaim

    d = ["--data-dir", str(tmp_path)]
    assert rehab(["admin", "create", "chief", "--password-stdin", *d], capsys, monkeypatch, SECRET)[0] == 0
    backup_file = tmp_path / "b" / "empty.sqlite3"
    assert rehab(["db", "backup", "--out", str(backup_file), *d], capsys, monkeypatch)[0] == 0
    assert rehab(["admin", "create", "second", "--password-stdin", *d], capsys, monkeypatch, SECRET)[0] == 0
    url = f"sqlite:///{(tmp_path / 'rehab.sqlite3').resolve()}"
    # what a running `rehab serve` holds: its data directory, its station's claim beside the database
    held = DataDirLock(tmp_path) if held_by == "data directory" else StationClaim(url, "ward-2")
    held.acquire()
    try:
        code, _, err = rehab(["db", "restore", str(backup_file), "--yes", *d], capsys, monkeypatch)
        line = one_line_error(code, err)
        assert ("in use by another server" in line) if held_by == "data directory" else ("'ward-2'" in line)
        assert str(os.getpid()) in line  # the holder named
    finally:
        held.release()
    with sqlite3.connect(tmp_path / "rehab.sqlite3") as conn:
        names = {r[0] for r in conn.execute("SELECT username FROM clinicians")}
    assert names == {"chief", "second"}
    assert not list(tmp_path.glob("backups/*before-restore*"))  # refused before it touched anything
    # the server gone, the same restore goes through
    code, out, err = rehab(["db", "restore", str(backup_file), "--yes", *d], capsys, monkeypatch)
    assert code == 0, err
    with sqlite3.connect(tmp_path / "rehab.sqlite3") as conn:
        assert {r[0] for r in conn.execute("SELECT username FROM clinicians")} == {"chief"}
