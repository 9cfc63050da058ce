"""One server per data directory and per station (FLT-4): backend.host_lock, ``rehab serve`` and the app."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

with warnings.catch_warnings():  # starlette 1.x deprecates its httpx-based TestClient at import
    warnings.filterwarnings("ignore", message="Using `httpx` with")
    from fastapi.testclient import TestClient

from backend.host_lock import LOCK_NAME, DataDirLock, HostBusy, StationClaim

REPO = Path(__file__).resolve().parents[2]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO)
    return env


def test_FLT_4_a_second_rehab_serve_on_a_data_directory_is_refused_in_one_line_and_touches_nothing(
    tmp_path,
) -> None:
    with DataDirLock(tmp_path) as held:  # the first server (flock: another open file, like a process)
        assert held.held and (tmp_path / LOCK_NAME).read_text().split()[0] == str(os.getpid())
        r = subprocess.run(
            [sys.executable, "-c", "import sys; from backend.cli import main; sys.exit(main(sys.argv[1:]))"]
            + ["serve", "--data-dir", str(tmp_path), "--port", "1", "--viser-port", "0"],
            capture_output=True,
            text=True,
            timeout=120,
            env=_env(),
            cwd=tmp_path,
        )
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert (
        len(lines) == 1 and "is in use by another server" in lines[0] and f"process {os.getpid()}" in lines[0]
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == [LOCK_NAME]  # no database opened, nothing recovered


def test_FLT_4_the_lock_goes_with_its_process_however_it_ends(tmp_path) -> None:
    code = (
        "import sys, time; from backend.host_lock import DataDirLock; DataDirLock(sys.argv[1]).acquire(); "
        "print('held', flush=True); time.sleep(120)"
    )
    p = subprocess.Popen(
        [sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True, env=_env()
    )
    try:
        assert p.stdout is not None and p.stdout.readline().strip() == "held"
        with pytest.raises(HostBusy, match=f"process {p.pid}"):
            DataDirLock(tmp_path).acquire()
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(30)
    lock = DataDirLock(tmp_path).acquire()  # a kill -9 leaves the file, never the lock
    lock.release()


def test_FLT_4_a_station_is_claimed_once_per_database(tmp_path) -> None:
    url = f"sqlite:///{tmp_path / 'rehab.sqlite3'}"
    first = StationClaim(url, "st-1").acquire()
    try:
        with pytest.raises(HostBusy, match="station 'st-1' is already served"):
            StationClaim(url, "st-1").acquire()
        StationClaim(url, "st-2").acquire().release()  # another station on the same database
    finally:
        first.release()
    StationClaim(url, "st-1").acquire().release()


def test_FLT_4_an_app_on_a_held_data_directory_does_not_start(tmp_path) -> None:
    from backend.app import create_app
    from backend.settings import Settings

    app = create_app(Settings(data_dir=tmp_path, viser_port=0, stop_port=-1), viewer=False)
    with DataDirLock(tmp_path), pytest.raises(HostBusy, match="in use by another server"), TestClient(app):
        pass
    assert not (tmp_path / "rehab.sqlite3").exists()


@pytest.mark.postgres
@pytest.mark.skipif(
    not os.environ.get("REHAB_TEST_POSTGRES_URL"),
    reason="REHAB_TEST_POSTGRES_URL is not set (no PostgreSQL server; .ci/run provides one)",
)
def test_FLT_4_a_station_is_claimed_once_per_postgresql_database() -> None:
    import uuid

    url = os.environ["REHAB_TEST_POSTGRES_URL"]
    station = f"st-{uuid.uuid4().hex[:8]}"  # this test's own: other runs share the database
    first = StationClaim(url, station).acquire()
    try:
        with pytest.raises(HostBusy, match=f"station '{station}' is already served"):
            StationClaim(url, station).acquire()
        StationClaim(url, station + "-b").acquire().release()
    finally:
        first.release()
    StationClaim(url, station).acquire().release()  # released with its database session
