"""GET /api/engine's conversion of an engine snapshot to JSON's own types (backend.api.engine._jsonable)."""

from __future__ import annotations

import dataclasses
import enum
import json

import numpy as np

from backend.api.engine import _jsonable


class Mode(enum.StrEnum):
    SIM = "sim"


@dataclasses.dataclass(frozen=True)
class Inner:
    x: float
    tags: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class Snap:
    state: str
    n: int
    ok: bool
    missing: None
    inner: Inner
    by_id: dict
    arr: np.ndarray
    mode: Mode


def test_a_snapshot_becomes_json_types_with_non_finite_numbers_as_null() -> None:
    snap = Snap(
        state="armed",
        n=3,
        ok=True,
        missing=None,
        inner=Inner(x=float("nan"), tags=("a", "b")),
        by_id={1: np.float32(2.5), "inf": float("inf")},
        arr=np.array([1.0, np.nan, -np.inf, 4.0]),
        mode=Mode.SIM,
    )
    out = _jsonable(snap)
    assert out == {
        "state": "armed",
        "n": 3,
        "ok": True,
        "missing": None,
        "inner": {"x": None, "tags": ["a", "b"]},
        "by_id": {"1": 2.5, "inf": None},
        "arr": [1.0, None, None, 4.0],
        "mode": Mode.SIM,
    }
    assert json.loads(json.dumps(out, allow_nan=False))["mode"] == "sim"
    assert type(out["by_id"]["1"]) is float and type(out["n"]) is int and out["ok"] is True
