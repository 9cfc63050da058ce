"""The ``rehab`` command's manners: --version, a --help that imports nothing heavy, one-line refusals,
output flushed line by line when piped."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import backend
from backend.cli import SUBCOMMANDS, main

ROOT = Path(__file__).resolve().parents[1]
HEAVY = (
    "numba",
    "scipy",
    "matplotlib",
    "numpy",
    "fastapi",
    "sqlalchemy",
    "pydantic",
    "uvicorn",
    "alembic",
    "viser",
)


def _py(code: str, **kw: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
        **kw,  # type: ignore[arg-type]
    )


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"rehab {backend.__version__}"


def test_help_of_every_command_imports_nothing_heavy() -> None:
    names = [n.replace("_", "-") for n in SUBCOMMANDS]
    code = (
        "import sys, contextlib, io\n"
        "from backend.cli import main\n"
        f"for argv in [['--help'], *[[n, '--help'] for n in {names!r}]]:\n"
        "    with contextlib.suppress(SystemExit), contextlib.redirect_stdout(io.StringIO()):\n"
        "        main(argv)\n"
        f"print(','.join(sorted(m for m in sys.modules if m.split('.')[0] in {HEAVY!r})))\n"
    )
    done = _py(code)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "", f"--help imported {done.stdout.strip()}"


def test_the_study_names_written_out_are_the_studies() -> None:
    from backend.cli.study import STUDY_NAMES
    from control_core.studies import STUDIES

    assert tuple(STUDIES) == STUDY_NAMES


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["serve", "--port", "abc"], "argument --port: invalid int value: 'abc'"),
        (["nosuch"], "invalid choice: 'nosuch'"),
        (["db"], "the following arguments are required: ACTION"),
        (["study", "fig99"], "invalid choice: 'fig99'"),
        (["device-emulator", "--port", "0", "--seconds", "-1"], "--seconds=-1 is outside (0, 604800]"),
        (["device-emulator", "--port", "0", "--rate", "nan"], "--rate=nan is outside [1, 10000] Hz"),
        (["device-emulator", "--port", "70000"], "--port=70000 is outside [0, 65535]"),
    ],
)
def test_refusals_are_one_line_with_exit_code_2(
    argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert needle in err, err


def test_output_is_line_buffered_when_piped() -> None:
    done = _py(
        "import sys; from backend.cli import _line_buffered; _line_buffered(); print(sys.stdout.line_buffering)"
    )
    assert done.stdout.strip() == "True"


def test_a_piped_study_prints_each_line_as_it_is_done(tmp_path: Path) -> None:
    """The start line reaches the pipe while the study still runs (not buffered to the end)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "backend.cli", "study", "fig10", "--no-png", "--out", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        assert first.startswith("running 1 study into") and proc.poll() is None
        rest = proc.stdout.read()
        assert proc.wait(timeout=600) == 0
        assert rest.splitlines()[-1].startswith("1 study in")
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()
