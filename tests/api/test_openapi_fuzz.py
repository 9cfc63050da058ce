"""Schemathesis over the clinical API's OpenAPI schema: a bounded number of cases, 0 server errors, and
every answer as the schema documents it (status, content type, headers, body).

Every operation is fuzzed (positive and negative data) as the admin (who may reach everything) through
the ASGI app, on a database seeded with a patient, a plan, a booking and a finished run so that valid ids
exist. Log-out and clinician updates are skipped (they would revoke or lock out the fuzzing session).
"""

from __future__ import annotations

import warnings

import apikit  # noqa: E402
import pytest
import schemathesis
from apikit import CONVEX, FakeClock, make_api, new_patient, new_plan
from fake_engine import FakeEngine
from hypothesis import HealthCheck, given, settings
from schemathesis.specs.openapi.checks import positive_data_acceptance

from backend.settings import Settings

# pytest fixtures (see apikit for why they are not in a conftest.py)
fast_argon2 = apikit.fast_argon2


CASES_PER_OPERATION = 15
SKIP = {("POST", "/api/auth/logout"), ("PATCH", "/api/clinicians/{clinician_id}")}


def test_Data_openapi_fuzz_no_server_errors(tmp_path) -> None:
    engine = FakeEngine()
    gen = make_api(
        Settings(data_dir=tmp_path, station="st-1", early_start_min=90.0),
        FakeClock(),
        engine_factory=lambda: engine,
    )
    api = next(gen)
    try:
        p = new_patient(api)
        plan = new_plan(api, p["id"], blocks=[CONVEX])
        sid = api.as_(
            "alice",
            "POST",
            "/api/schedule",
            json={
                "patient_id": p["id"],
                "plan_id": plan["id"],
                "station": "st-1",
                "starts_at": "2026-03-02T09:00:00Z",
            },
        ).json()["id"]
        api.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid})
        engine.play(2.0)
        engine.finish("completed")
        assert api.app.state.clinical.writer.flush(10.0)
        headers = api.h("admin")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            schema = schemathesis.openapi.from_asgi("/openapi.json", api.app)
        failures: list[str] = []
        contract: list[str] = []
        calls: list[int] = []
        ops = 0
        for result in schema.get_all_operations():
            op = result.ok()
            if (op.method.upper(), op.path) in SKIP:
                continue
            ops += 1

            @settings(
                max_examples=CASES_PER_OPERATION,
                deadline=None,
                database=None,
                derandomize=True,
                suppress_health_check=list(HealthCheck),
            )
            @given(case=op.as_strategy())
            def fuzz(case) -> None:  # noqa: ANN001
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    response = case.call(headers=headers)
                calls.append(response.status_code)
                try:  # every check: documented status, content type and headers, response schema; but
                    # the business rules (engineering caps, password policy, plan geometry, a booking in
                    # the past) refuse some schema-valid values with a 422 naming the field, by design
                    case.validate_response(response, excluded_checks=[positive_data_acceptance])
                except (Exception, BaseExceptionGroup) as exc:  # noqa: BLE001 - collected, reported below
                    text = str(exc) + "".join(str(e) for e in getattr(exc, "exceptions", ()))
                    what = next(
                        (ln.strip() for ln in text.splitlines() if ln.strip().startswith("- ")), text[:120]
                    )
                    contract.append(f"{case.method} {case.operation.path} -> {response.status_code}: {what}")
                if response.status_code >= 500:
                    failures.append(
                        f"{case.method} {case.formatted_path} -> {response.status_code}: "
                        f"{response.text[:200]}"
                    )

            fuzz()
        assert ops >= 30 and len(calls) >= 10 * ops
        assert sum(200 <= c < 300 for c in calls) > ops  # not only refusals: valid requests got through
        print(f"schemathesis: {ops} operations, {len(calls)} cases, statuses {sorted(set(calls))}")
        assert failures == [], "\n".join(failures[:20])
        assert contract == [], "\n".join(sorted(set(contract)))
    finally:
        with pytest.raises(StopIteration):
            next(gen)


def test_Data_openapi_stateful_links_no_server_errors(tmp_path) -> None:
    """The stateful phase: schemathesis follows the schema's links (a created record to its read) in
    sequences of calls, as the admin, checking every answer against the schema."""
    gen = make_api(Settings(data_dir=tmp_path, station="st-1", early_start_min=90.0), FakeClock())
    api = next(gen)
    try:
        new_plan(api, new_patient(api)["id"], blocks=[CONVEX])
        headers = api.h("admin")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            schema = schemathesis.openapi.from_asgi("/openapi.json", api.app)
        steps: list[int] = []

        class Workflow(schema.as_state_machine()):  # type: ignore[misc]
            def get_call_kwargs(self, case):  # noqa: ANN001, ANN202
                return {"headers": headers}

            def validate_response(self, response, case, **kwargs):  # noqa: ANN001, ANN003, ANN202
                steps.append(response.status_code)
                assert response.status_code < 500, (case.method, case.path, response.text[:200])
                case.validate_response(response, excluded_checks=[positive_data_acceptance])

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            Workflow.run(
                settings=settings(
                    max_examples=8,
                    stateful_step_count=4,
                    deadline=None,
                    database=None,
                    derandomize=True,
                    suppress_health_check=list(HealthCheck),
                )
            )
        assert steps and any(200 <= c < 300 for c in steps)
    finally:
        with pytest.raises(StopIteration):
            next(gen)
