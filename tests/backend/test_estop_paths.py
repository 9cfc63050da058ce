"""One e-stop request: every path calls ``Engine.request_estop``; only the engine writes the request."""

from __future__ import annotations

import re
from pathlib import Path

BACKEND = Path(__file__).resolve().parents[2] / "backend"
#: what writes an e-stop request without the engine's one call: the command, the opcode, the latch
WRITERS = re.compile(r"\bEStop\(|\bOP_ESTOP\b|\bK_ESTOP_(REQ|SRC|T)\b|request_estop\(\s*[^)]*K\b")


def test_STOP_1_no_module_outside_the_engine_writes_the_estop_request() -> None:
    offenders = []
    for path in sorted(BACKEND.rglob("*.py")):
        rel = path.relative_to(BACKEND).as_posix()
        if rel.startswith("engine/"):
            continue
        for i, line in enumerate(path.read_text().splitlines(), 1):
            if WRITERS.search(line.split("#", 1)[0]):
                offenders.append(f"backend/{rel}:{i}: {line.strip()}")
    assert not offenders, "e-stops outside Engine.request_estop:\n" + "\n".join(offenders)


def test_STOP_1_every_estop_path_calls_request_estop() -> None:
    paths = {
        "api/engine.py": 3,  # the helper, the REST route and the WebSocket
        "api/stop_port.py": 1,
        "viewer.py": 1,
    }
    for rel, n in paths.items():
        text = (BACKEND / rel).read_text()
        assert len(re.findall(r"request_estop\(", text)) >= n, rel
