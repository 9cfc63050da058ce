"""The dashboard's view of the API against the server's own OpenAPI (no browser needed).

* ``web/api-schema.json`` (what the JS builds its forms and calls from) equals what
  ``python -m backend.web write-schema`` generates from the app's ``/openapi.json`` now.
* Every operation the JS calls (``call('METHOD /path')``), every schema and property it asks for
  (``component``, ``prop``, ``schemaField``) exists in the server's OpenAPI.
* Every wire field the JS reads (its snake_case property names: the JS's own names are camelCase) is a
  property of an OpenAPI schema or a name the engine / report code puts on the wire (``GET /api/engine``,
  ``WS /api/live`` and the progress report are untyped dicts, so they are checked against their source).
* The E-STOP sources and stop reasons the JS sends are ones the engine accepts.
* Every vendored file is listed in ``web/vendor/LICENSES.md`` with its SHA-256.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import re
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
WEB = REPO / "web"
JS_FILES = sorted(p for p in (WEB / "js").rglob("*.js"))


@cache
def openapi() -> dict[str, Any]:
    from backend.app import create_app
    from backend.settings import load_settings

    return create_app(load_settings(viser_port=0)).openapi()


def js_source() -> str:
    return "\n".join(p.read_text(encoding="utf-8") for p in JS_FILES)


def test_api_schema_json_matches_the_servers_openapi() -> None:
    from backend.web import SCHEMA_FILE, schema_text

    want = schema_text(openapi())
    have = SCHEMA_FILE.read_text(encoding="utf-8")
    if have != want:
        diff = "".join(
            list(
                difflib.unified_diff(
                    have.splitlines(True), want.splitlines(True), "web/api-schema.json", "server"
                )
            )[:60]
        )
        pytest.fail(
            "the server's API changed and web/api-schema.json is stale: check the dashboard still fits, then run "
            f"`python -m backend.web write-schema`\n{diff}"
        )


def test_every_operation_the_dashboard_calls_exists() -> None:
    ops = {f"{m.upper()} {p}" for p, item in openapi()["paths"].items() for m in item}
    used = set(re.findall(r"""call\(\s*['"`]([A-Z]+ /api/[^'"`]+)['"`]""", js_source()))
    assert len(used) >= 30, sorted(used)
    missing = sorted(used - ops)
    assert not missing, f"the dashboard calls operations the server does not have: {missing}"
    dynamic = re.findall(r"call\(\s*`[^`]*\$\{", js_source())
    assert not dynamic, "name operations literally (the drift check reads them from the source)"


def test_every_schema_and_property_the_dashboard_uses_exists() -> None:
    schemas = openapi()["components"]["schemas"]
    src = js_source()
    comps = set(re.findall(r"component\('(\w+)'\)", src))
    pairs = set(re.findall(r"(?:schemaField|prop)\('(\w+)', '(\w+)'", src))
    assert comps and pairs
    for name in comps | {c for c, _ in pairs}:
        assert name in schemas, f"web/js uses schema {name}, not in the OpenAPI"
    for name, key in pairs:
        assert key in schemas[name].get("properties", {}), f"web/js uses {name}.{key}, not in the OpenAPI"
    # the plan editor's block kinds come from the discriminator of PlanVersionCreate.blocks
    mapping = schemas["PlanVersionCreate"]["properties"]["blocks"]["items"]["discriminator"]["mapping"]
    for kind in ("convex", "stepped_square", "trapezoid", "saturated_sinusoid"):
        assert kind in mapping


def _wire_names() -> set[str]:
    names: set[str] = set()

    def walk(node: Any) -> None:
        if isinstance(node, dict):
            names.update(node.get("properties", {}))
            for v in node.values():
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(openapi()["components"]["schemas"])
    names.update(
        openapi()["components"]["schemas"]["PlanVersionCreate"]["properties"]["blocks"]["items"][
            "discriminator"
        ]["mapping"]
    )
    for p in openapi()["paths"].values():  # query parameters
        for op in p.values():
            names.update(q["name"] for q in op.get("parameters", ()))
    # untyped answers: engine snapshot (GET /api/engine), a run's fault record, live samples (WS /api/live), progress report
    import dataclasses

    from backend.engine.telemetry import LIVE_FIELDS
    from backend.engine.types import Alarm, EngineSnapshot, FaultRecord

    names.update(f.name for f in dataclasses.fields(EngineSnapshot))
    names.update(f.name for f in dataclasses.fields(FaultRecord))  # a run's fault_record
    names.update(f.name for f in dataclasses.fields(Alarm))
    names.update(LIVE_FIELDS)
    for path in [
        *(REPO / "backend" / "engine").glob("*.py"),
        REPO / "backend/api/engine.py",
        REPO / "backend/reports.py",
    ]:
        names.update(re.findall(r"""["']([a-z][a-z0-9_]*)["']""", path.read_text(encoding="utf-8")))
    return names


def test_every_wire_field_the_dashboard_reads_exists() -> None:
    src = js_source()
    src = re.sub(r"'[^'\n]*'|`[^`\n]*`", "''", src)  # property names, not text in strings
    used = set(re.findall(r"\.([a-z][a-z0-9]*_[a-z0-9_]+)\b", src))
    used |= set(re.findall(r"\b([a-z][a-z0-9]*_[a-z0-9_]+)\s*:", src))  # body keys {patient_id: ...}
    assert {"theta_deg", "p1_bar", "range_max_deg", "assistance_share", "block_index"} <= used
    missing = sorted(used - _wire_names())
    assert not missing, f"web/js reads fields no server schema or wire source has: {missing}"


def test_the_dashboards_live_channels_are_channels_the_engine_streams() -> None:
    """web/js/live.js keeps a ring per plotted channel: each must be a live channel of the engine's layout
    (the one channel list, ``backend.engine.layout.CHANNELS``; the live stream carries LIVE_CHANNELS)."""
    from backend.engine.layout import CHANNELS, LIVE_CHANNELS, NOT_LIVE
    from backend.engine.telemetry import LIVE_FIELDS, live_sample

    src = (WEB / "js" / "live.js").read_text(encoding="utf-8")
    m = re.search(r"const CHANNELS = \[([^\]]*)\]", src)
    assert m, "web/js/live.js has no CHANNELS list"
    plotted = re.findall(r"'([a-z0-9_]+)'", m.group(1))
    assert plotted and len(plotted) == len(set(plotted)), plotted
    missing = [c for c in plotted if c not in LIVE_CHANNELS]
    assert not missing, f"web/js/live.js plots channels the live stream does not carry: {missing}"
    assert set(NOT_LIVE) <= set(CHANNELS) and LIVE_FIELDS == LIVE_CHANNELS
    sample = live_sample(np.zeros(len(CHANNELS)), "7")  # what WS /api/live sends
    assert list(sample) == [*LIVE_CHANNELS, "run_id"] and sample["state"] == "idle"


def test_estop_sources_and_stop_reasons_are_ones_the_engine_accepts() -> None:
    from backend.engine.layout import ESTOP_SOURCES, STOP_REASONS

    src = js_source()
    sources = set(re.findall(r"estop(?:Now)?\('(\w+)'\)", src)) | set(re.findall(r"source = '(\w+)'", src))
    assert sources and sources <= set(ESTOP_SOURCES), sources
    # the e-stop's sources are a fixed list in the OpenAPI, the engine's (the request is never refused)
    op = openapi()["paths"]["/api/engine/estop"]["post"]
    body = op["requestBody"]["content"]["application/json"]["schema"]
    assert body["properties"]["source"]["enum"] == list(ESTOP_SOURCES) and not op["requestBody"]["required"]
    answer = openapi()["components"]["schemas"]["EStopAccepted"]["properties"]["source"]
    assert answer["enum"] == list(ESTOP_SOURCES)
    reasons = set(re.findall(r"reason: '(\w+)'", src))
    run_stop = set(openapi()["components"]["schemas"]["RunStop"]["properties"]["reason"]["enum"])
    assert reasons and reasons <= set(STOP_REASONS) & run_stop, reasons


def test_vendored_files_are_listed_with_their_licence_and_hash() -> None:
    listing = (WEB / "vendor" / "LICENSES.md").read_text(encoding="utf-8")
    files = [p for p in (WEB / "vendor").rglob("*") if p.is_file() and p.name != "LICENSES.md"]
    assert files
    for p in files:
        rel = p.relative_to(WEB / "vendor").as_posix()
        digest = hashlib.sha256(p.read_bytes()).hexdigest()
        assert rel in listing and digest in listing, f"web/vendor/{rel} ({digest}) is not in LICENSES.md"


def test_index_html_loads_only_local_assets_and_the_schema_is_json() -> None:
    html = (WEB / "index.html").read_text(encoding="utf-8")
    for ref in re.findall(r"""(?:src|href)=["']([^"'#]+)["']""", html):
        assert "://" not in ref and (WEB / ref).is_file(), ref
    assert json.loads((WEB / "api-schema.json").read_text(encoding="utf-8"))["operations"]


def test_every_cause_the_engine_reports_has_a_therapists_text() -> None:
    from backend.engine.layout import TRIP_NAMES

    src = (WEB / "js" / "causes.js").read_text(encoding="utf-8")
    known = set(re.findall(r"^  (\w+): ", src, re.M))
    missing = sorted(set(TRIP_NAMES.values()) - {"none"} - known)
    assert not missing, f"web/js/causes.js has no text for the engine's causes {missing}"
    stale = sorted(known - set(TRIP_NAMES.values()))
    assert not stale, f"web/js/causes.js explains causes the engine no longer reports: {stale}"
