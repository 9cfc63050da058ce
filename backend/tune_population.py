"""``rehab tune``: search the scheduling law's settings (``control_core.calibration.ScheduleLaw``) for the
best table over a plant population, with Optuna (TPE, seeded) and its storage (a SQLite file by default,
or the project's PostgreSQL: ``--storage postgresql+psycopg://...``), so a search can be resumed or run
by several machines at once; every candidate is scored on all plants through dask.distributed (a local
cluster, or ``--scheduler ADDRESS``).
"""

from __future__ import annotations

import sys
from typing import Any

# name -> (low, high, log scale)
SPACE: dict[str, tuple[float, float, bool]] = {
    "margin": (0.3, 1.3, True),
    "eta_scale": (0.2, 3.0, True),
    "preview_scale": (0.5, 1.5, False),
    "inertia_exponent": (0.0, 1.0, False),
    "hold_integral_exponent": (0.0, 2.0, False),
}


def _evaluate(plant_dict: dict[str, Any], law: dict[str, Any]) -> dict[str, Any]:
    from control_core.calibration import ScheduleLaw
    from control_core.plant import PlantParams
    from control_core.robustness import evaluate_plant

    return evaluate_plant(PlantParams.from_dict(plant_dict), ScheduleLaw(**law), long_run=False)


def tune(
    trials: int,
    plants: int,
    seed: int = 0,
    storage: str | None = None,
    study_name: str = "rehab-schedule",
    scheduler: str | None = None,
    workers: int = 2,
) -> Any:
    """Run ``trials`` more trials of the study (created, or resumed from ``storage``); returns it."""
    import optuna
    from tqdm import tqdm

    from backend.bench_robust import _client
    from control_core.errors import check_int
    from control_core.population import sample_plants
    from control_core.robustness import population_violation, summarise

    check_int("--trials", trials, 1, 10_000)
    check_int("--plants", plants, 1, 10_000)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        study = optuna.create_study(
            study_name=study_name,
            storage=storage,
            direction="minimize",
            sampler=optuna.samplers.TPESampler(seed=seed),
            load_if_exists=True,
        )
    except (ValueError, ImportError, optuna.exceptions.OptunaError) as exc:
        raise ValueError(f"cannot open the tuning study at {storage}: {exc}") from None
    except Exception as exc:  # a database driver's own error (unreachable server, bad URL)
        raise ValueError(f"cannot open the tuning study at {storage}: {type(exc).__name__}: {exc}") from None
    population = [p.to_dict() for p in sample_plants(plants, seed)]
    client, cluster = _client(scheduler, workers)
    try:
        bar = tqdm(total=trials, desc="trials", unit="trial", file=sys.stderr, mininterval=1.0)
        for _ in range(trials):
            trial = study.ask()
            law = {k: trial.suggest_float(k, lo, hi, log=log) for k, (lo, hi, log) in SPACE.items()}
            rows = client.gather(client.map(_evaluate, population, law=law, pure=False))
            s = summarise(rows)
            score = population_violation(s)
            for k in ("sse_deg_p95", "rmse_1hz_deg_p95", "rmse_2hz_deg_p95", "disturbance_peak_deg_worst"):
                trial.set_user_attr(k, s[k])
            study.tell(trial, score)
            bar.update(1)
            bar.set_postfix(best=f"{study.best_value:.3g}")
        bar.close()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return study
