"""The message catalogues (web/i18n/*.json): every message the dashboard asks for exists in English, the
fallback, and German has every English message; placeholders agree between the languages."""

from __future__ import annotations

import json
import re
from pathlib import Path

WEB = Path(__file__).resolve().parents[2] / "web"


def catalogue(lang: str) -> dict[str, str]:
    return json.loads((WEB / "i18n" / f"{lang}.json").read_text(encoding="utf-8"))


def used_ids() -> set[str]:
    src = "\n".join(p.read_text(encoding="utf-8") for p in (WEB / "js").rglob("*.js"))
    ids = {i for i in re.findall(r"\bt\('([\w.]+)'", src) if "." in i}  # message ids are dotted
    ids |= set(
        re.findall(
            r'data-i18n(?:-title|-label)?="([\w.]+)"', (WEB / "index.html").read_text(encoding="utf-8")
        )
    )
    return ids


def test_every_message_the_dashboard_uses_is_in_the_english_catalogue() -> None:
    en = catalogue("en")
    ids = used_ids()
    assert len(ids) > 100, len(ids)
    missing = sorted(ids - set(en))
    assert not missing, f"messages used but not in web/i18n/en.json: {missing}"


def test_german_has_every_english_message_with_the_same_placeholders() -> None:
    en, de = catalogue("en"), catalogue("de")
    assert not sorted(set(en) - set(de)), sorted(set(en) - set(de))
    for k, text in en.items():
        assert set(re.findall(r"\{(\w+)", text)) == set(re.findall(r"\{(\w+)", de[k])), k
        assert de[k].strip(), k
