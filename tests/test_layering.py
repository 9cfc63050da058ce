"""control_core is pure computation: importing it must not pull in the web or database stack."""

import subprocess
import sys


def test_control_core_imports_no_web_or_database_layer() -> None:
    code = (
        "import sys, importlib, pkgutil, control_core\n"
        "for m in pkgutil.walk_packages(control_core.__path__, 'control_core.'):\n"
        "    importlib.import_module(m.name)\n"
        "bad = sorted(n for n in sys.modules if n.split('.')[0] in "
        "{'fastapi','starlette','sqlalchemy','viser','uvicorn','backend','sessions_db','alembic'})\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"control_core imported: {out.stdout.strip()}"
