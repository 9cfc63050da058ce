"""The wheel carries what an installed station needs: the dashboard, the migrations, the presets.

The installation test follows docs/deployment.md ("One station") as far as this machine allows: it builds
the wheel with ``pip wheel --no-deps``, installs it into a fresh virtual environment outside the checkout
(the dependencies reached through a ``.pth`` to links into this environment's site-packages, so nothing
is downloaded but the build backend), compiles the kernels (``python -m backend.warmup``), creates the
first administrator with ``rehab admin create``, starts ``rehab serve`` from there, loads the dashboard
and logs in.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import sysconfig
import time
import tomllib
import urllib.error
import urllib.request
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_every_package_of_the_checkout_is_in_the_wheel_list() -> None:
    listed = set(_pyproject()["tool"]["setuptools"]["packages"])
    found = {
        ".".join(p.parent.relative_to(ROOT).parts)
        for top in ("control_core", "backend", "sessions_db")
        for p in (ROOT / top).rglob("__init__.py")
        if "__pycache__" not in p.parts
    }
    assert found - listed == set(), f"add these packages to pyproject.toml: {sorted(found - listed)}"
    assert "backend.dashboard" in listed


def test_one_version_source() -> None:
    import backend
    from backend.app import create_app
    from backend.settings import load_settings

    cfg = _pyproject()
    assert "version" in cfg["project"]["dynamic"] and "version" not in cfg["project"]
    assert cfg["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "backend.__version__"}
    assert create_app(load_settings(viser_port=0)).version == backend.__version__


def test_the_runtime_does_not_pull_the_development_tools() -> None:
    deps = " ".join(_pyproject()["project"]["dependencies"])
    for tool in ("pytest", "playwright", "mypy", "ruff", "schemathesis", "hypothesis"):
        assert tool not in deps
    assert "python-multipart" not in deps  # never imported
    assert (ROOT / "LICENSE").read_text().lstrip().startswith("Apache License")


def test_the_constraints_pin_every_runtime_dependency_and_make_uses_them() -> None:
    pins = {
        line.split("==")[0].lower().replace("_", "-")
        for line in (ROOT / "constraints.txt").read_text().splitlines()
        if "==" in line and not line.startswith("#")
    }
    for dep in _pyproject()["project"]["dependencies"]:
        name = dep.split("[")[0].split(">")[0].split("<")[0].split("=")[0].strip().lower()
        assert name.replace("_", "-") in pins, f"{name} is not pinned in constraints.txt"
    assert not any(p.startswith("rehab") for p in pins)
    make = (ROOT / "Makefile").read_text()
    assert "-c $(CONSTRAINTS) -e .\n" in make  # demo: the runtime only
    assert "-c $(CONSTRAINTS) -e '.[dev]'" in make


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _get(url: str) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()


def test_wheel_installed_outside_the_checkout_serves_the_dashboard(tmp_path: Path) -> None:
    wheel_dir = tmp_path / "wheel"
    built = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheel_dir), str(ROOT)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert built.returncode == 0, built.stderr[-2000:]
    (wheel,) = wheel_dir.glob("rehab_pam-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for needed in (
        "backend/dashboard/index.html",
        "backend/dashboard/js/main.js",
        "backend/dashboard/css/app.css",
        "sessions_db/migrations/env.py",
        "sessions_db/migrations/versions/0001_initial.py",
        "control_core/presets/pam-paper-table1.json",
    ):
        assert needed in names, needed
    assert any(n.endswith("licenses/LICENSE") for n in names)

    venv = tmp_path / "station"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    site = Path(
        subprocess.run(
            [str(venv / "bin" / "python"), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    )
    # The dependencies: this environment's packages, linked one by one into a directory of their own
    # that the station's site-packages lists after itself. rehab-pam's own entries there (this
    # checkout's editable install) are left out, so pip and Python see only the wheel's copy.
    deps = tmp_path / "dependencies"
    deps.mkdir()
    for entry in Path(sysconfig.get_path("purelib")).iterdir():
        name = entry.name.lower()
        if name.startswith(("rehab_pam", "__editable__", "backend", "control_core", "sessions_db")):
            continue
        if entry.suffix == ".pth":
            continue
        (deps / entry.name).symlink_to(entry)
    (site / "zz-dependencies.pth").write_text(f"{deps}\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith("REHAB_") and k != "PYTHONPATH"}
    installed = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(venv / "bin" / "python"),
            "install",
            "-q",
            "--no-deps",
            str(wheel),
        ],  # fmt: skip
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert installed.returncode == 0, installed.stderr[-2000:]
    work = tmp_path / "cwd"
    work.mkdir()
    rehab = str(venv / "bin" / "rehab")
    found = subprocess.run(
        [str(venv / "bin" / "python"), "-c", "import backend, backend.web as w; print(backend.__file__, w.WEB_DIR)"],
        capture_output=True, text=True, cwd=work, env=env,
    )  # fmt: skip
    assert found.returncode == 0, found.stderr
    where = found.stdout.split()
    assert all(Path(p).is_relative_to(venv) for p in where), where
    version = subprocess.run([rehab, "--version"], capture_output=True, text=True, cwd=work, env=env)
    assert version.returncode == 0 and version.stdout.strip().startswith("rehab "), version

    # as the guide: the kernels compiled once into the cache the service uses, before the first start
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "numba-cache")
    warm = subprocess.run(
        [str(venv / "bin" / "python"), "-m", "backend.warmup"], capture_output=True, text=True, cwd=work,
        env=env, timeout=900,
    )  # fmt: skip
    assert warm.returncode == 0, warm.stderr[-2000:]
    data = tmp_path / "data"
    env["REHAB_DATA_DIR"] = str(data)
    admin = subprocess.run(
        [rehab, "admin", "create", "chief", "--display-name", "Chief", "--password-stdin"],
        input="a long enough secret\n", capture_output=True, text=True, cwd=work, env=env, timeout=300,
    )  # fmt: skip
    assert admin.returncode == 0, admin.stderr
    assert "a long enough secret" not in admin.stdout + admin.stderr

    port = _free_port()
    server = subprocess.Popen(
        [rehab, "serve", "--port", str(port), "--viser-port", "0", "--stop-port", "-1"],
        cwd=work, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 300.0
        status = 0
        while time.monotonic() < deadline and server.poll() is None:
            try:
                status, body = _get(f"http://127.0.0.1:{port}/api/health")
                if status == 200:
                    break
            except OSError:
                pass
            time.sleep(0.2)  # polling a real server's start-up
        assert status == 200, server.stdout.read() if server.poll() is not None else "no answer"
        assert json.loads(body)["database"] == "ok"
        status, page = _get(f"http://127.0.0.1:{port}/")
        assert status == 200 and b"<main" in page
        assert _get(f"http://127.0.0.1:{port}/js/main.js")[0] == 200
        assert _get(f"http://127.0.0.1:{port}/css/app.css")[0] == 200
        login = urllib.request.Request(
            f"http://127.0.0.1:{port}/api/auth/token",
            data=json.dumps({"username": "chief", "password": "a long enough secret"}).encode(),
            headers={"Content-Type": "application/json"},
        )
        with urllib.request.urlopen(login, timeout=10) as r:
            assert r.status == 200 and json.loads(r.read())["access_token"]
    finally:
        server.terminate()
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
        if server.stdout is not None:
            server.stdout.close()
