"""Safety IDs: every ID that a test name, a trip cause or a source comment uses is a statement of
docs/safety-requirements.md (the product's requirements), so an ID cannot drift or be mistyped."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
REQUIREMENTS = REPO / "docs" / "safety-requirements.md"
FAMILIES = "STOP|WDG|LIM|CTL|FLT|ALM|LOG"


def stated_ids() -> set[str]:
    text = REQUIREMENTS.read_text(encoding="utf-8")
    return set(re.findall(rf"^- \*\*((?:{FAMILIES})-\d+)\*\*", text, flags=re.MULTILINE))


def test_the_requirements_state_each_id_once() -> None:
    text = REQUIREMENTS.read_text(encoding="utf-8")
    found = re.findall(rf"^- \*\*((?:{FAMILIES})-\d+)\*\*", text, flags=re.MULTILINE)
    assert len(found) == len(set(found)) >= 26, found
    assert {"STOP-1", "WDG-4", "LIM-4", "FLT-3", "ALM-1", "LOG-3"} <= set(found)


def test_every_id_in_a_test_name_is_a_stated_requirement() -> None:
    used: dict[str, str] = {}
    for path in sorted((REPO / "tests").rglob("test_*.py")):
        for name in re.findall(
            r"^\s*(?:async )?def (test_\w+)", path.read_text(encoding="utf-8"), re.MULTILINE
        ):
            for fam, num in re.findall(rf"(?<![A-Za-z])({FAMILIES})_(\d+)(?![0-9])", name):
                used.setdefault(f"{fam}-{num}", f"{path.relative_to(REPO)}::{name}")
    assert len(used) >= 20, sorted(used)
    unknown = {i: where for i, where in used.items() if i not in stated_ids()}
    assert not unknown, f"test names carry IDs that docs/safety-requirements.md does not state: {unknown}"


def test_every_id_the_product_reports_or_cites_is_a_stated_requirement() -> None:
    from backend.engine.layout import TRIP_SAFETY_IDS

    stated = stated_ids()
    assert set(TRIP_SAFETY_IDS.values()) <= stated, set(TRIP_SAFETY_IDS.values()) - stated
    cited: dict[str, str] = {}
    for pkg in ("backend", "control_core", "sessions_db", "web"):
        for path in sorted((REPO / pkg).rglob("*")):
            if path.suffix not in (".py", ".js", ".html") or not path.is_file():
                continue
            for i in re.findall(rf"\b((?:{FAMILIES})-\d+)\b", path.read_text(encoding="utf-8")):
                cited.setdefault(i, str(path.relative_to(REPO)))
    unknown = {i: where for i, where in cited.items() if i not in stated}
    assert not unknown, f"the source cites IDs that docs/safety-requirements.md does not state: {unknown}"
