"""sessions_db.patients / limits: LIM-4 in the data layer, visibility (Access) on both databases."""

from __future__ import annotations

import dbkit  # noqa: E402
import pytest
from dbkit import patient_values, setup_patient

from sessions_db.clinicians import create_clinician
from sessions_db.db import Database
from sessions_db.errors import NotFound
from sessions_db.limits import LimitRefused, Limits, check_limits
from sessions_db.models import Clinician
from sessions_db.patients import create_patient, get_patient, list_patients

# the db / sqlite_db fixtures (see dbkit for why they are not in a conftest.py)
db, sqlite_db = dbkit.db, dbkit.sqlite_db


@pytest.mark.parametrize(
    ("limits", "field"),
    [
        (Limits(-10.5, 30, 30, 3), "theta_min_deg"),
        (Limits(0, 60.01, 30, 3), "theta_max_deg"),
        (Limits(0, 30, 120.5, 3), "speed_limit_deg_s"),
        (Limits(0, 30, 30, 6.01), "p_max_bar"),
        (Limits(0, 30, 30, float("nan")), "p_max_bar"),
        (Limits(0, 30, 0.0, 3), "speed_limit_deg_s"),
        (Limits(20, 20.5, 30, 3), "theta_max_deg"),
    ],
)
def test_LIM_4_check_limits_against_engineering_caps(limits: Limits, field: str) -> None:
    with pytest.raises(LimitRefused) as e:
        check_limits(limits)
    assert e.value.field == field and field in e.value.message


def test_LIM_4_data_layer_refuses_caps_without_storing(db: Database) -> None:
    with pytest.raises(LimitRefused), db.transaction() as s:
        c = create_clinician(s, username="a", display_name="A", password_hash="x")
        create_patient(s, c, patient_values(p_max_bar=7.0))
    with db.read_session() as s:
        assert s.query(Clinician).count() == 0  # the whole transaction rolled back


def test_Access_visibility_in_the_data_layer(db: Database) -> None:
    a_cid, a_pid, _ = setup_patient(db, "alice", "A")
    b_cid, b_pid, _ = setup_patient(db, "bob", "B")
    with db.transaction() as s:
        admin = create_clinician(s, username="root", display_name="R", password_hash="x", role="admin")
    with db.read_session() as s:
        alice, admin = s.get(Clinician, a_cid), s.get(Clinician, admin.id)
        assert [p.id for p in list_patients(s, alice)] == [a_pid]
        assert {p.id for p in list_patients(s, admin)} == {a_pid, b_pid}
        with pytest.raises(NotFound):
            get_patient(s, alice, b_pid)
        assert get_patient(s, admin, b_pid).code == "B"
