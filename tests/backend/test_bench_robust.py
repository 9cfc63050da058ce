"""`rehab bench robust` end to end on a small population (the figures' keys, the table, the JSON file)."""

import json
import math
from pathlib import Path

import pytest

from backend import bench_robust

KEYS = (
    "sse_p95_deg",
    "sse_worst_deg",
    "rmse_1hz_p95_deg",
    "rmse_1hz_worst_deg",
    "rmse_2hz_p95_deg",
    "oscillating_plants",
    "diverging_plants",
    "calib_inertia_err_p95_pct",
    "calib_valve_err_p95_pct",
    "calib_gravity_err_p95_pct",
    "plants",
    "wall_s",
)


# a local dask cluster's workers may not start in time on a loaded machine ("Cluster closed without
# starting up"): once more before failing
@pytest.mark.flaky(reruns=1)
def test_bench_robust_prints_the_population_table_and_writes_its_figures(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "robust.json"
    s = bench_robust.run(2, 3, str(out), workers=1, long_run=False)
    data = json.loads(out.read_text())
    for key in KEYS:
        assert key in data, key
        assert data[key] == s[key]
    assert data["plants"] == 2 and len(data["per_plant"]) == 2
    assert data["oscillating_plants"] + data["diverging_plants"] <= 4
    for row in data["per_plant"]:
        # each figure of a plant measured, after its own calibration
        assert math.isfinite(row["sse_deg"]) and 0.0 <= row["sse_deg"] < 5.0
        assert 0.0 <= row["calib_gravity_err_pct"] < 100.0
    assert data["calib_gravity_err_pct_n"] == 2
    table = capsys.readouterr().out
    assert "2 plants (population seed 3)" in table
    assert "calibration: gravity torque error" in table and "of 2 within 10 %" in table


def test_bench_robust_refuses_a_bad_population_size_by_name() -> None:
    with pytest.raises(ValueError, match="--plants"):
        bench_robust.run(0, 0, None)
