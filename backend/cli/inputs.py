"""Checks of the offline tools' inputs before any work starts: file sizes, durations, units, parameter
files. Each refusal is a ValueError naming the file, the column or key and what was expected."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

MAX_INPUT_BYTES = 256 * 1024 * 1024  # ≈ 4 million rows of a record: an hour at 1 kHz
MAX_DURATION_S = 4 * 3600.0  # the longest replay: four hours of a record
FORCE_FACTOR = 10.0  # a force beyond 10x the muscle's largest active force is no force in newtons
X_FRACTION = 0.5  # a PAM contracts or stretches by far less than half its length
PRESSURE_FACTOR = 1.5  # a pressure beyond 1.5x the hardware cap is no pressure in bar
PLANT_SECTIONS = ("elbow", "valves", "sensors", "patient", "pam")


def check_input_file(path: Path) -> None:
    if not path.exists():
        raise ValueError(f"{path}: no such file")
    if not path.is_file():
        raise ValueError(f"{path} is not a file")
    size = path.stat().st_size
    if size > MAX_INPUT_BYTES:
        raise ValueError(
            f"{path}: {size / 2**20:.0f} MiB is over the {MAX_INPUT_BYTES / 2**20:.0f} MiB an input may have "
            "(split the record)"
        )


def check_duration(path: Path, t: Any) -> None:
    span = float(t[-1] - t[0]) if len(t) else 0.0
    if span > MAX_DURATION_S:
        raise ValueError(
            f"{path}: column 't' spans {span:.4g} s, over the {MAX_DURATION_S:g} s a replay may last "
            "(times must be in seconds)"
        )


def _no_booleans(node: Any, where: str, path: str) -> None:
    if isinstance(node, bool):
        raise ValueError(f"{path}: {where} = {json.dumps(node)} is not a number")
    if isinstance(node, dict):
        for k, v in node.items():
            _no_booleans(v, f"{where}.{k}" if where else str(k), path)
    elif isinstance(node, list):
        for i, v in enumerate(node):
            _no_booleans(v, f"{where}[{i}]", path)


def check_param_file(spec: str | None) -> dict[str, Any] | None:
    """A ``--params`` FILE (not a preset): readable, no booleans where numbers belong, and a plant file's
    sections tables. Returns its contents (None for a preset or no file)."""
    from control_core.pam import PRESETS, read_param_file

    if spec is None or spec in PRESETS or not Path(spec).exists():
        return None  # a preset, or the loader's own "neither a preset nor a file" refusal
    if not Path(spec).is_file():
        raise ValueError(f"--params {spec} is not a file")
    try:
        data = read_param_file(spec)
    except UnicodeDecodeError:
        raise ValueError(f"--params {spec}: not a text (JSON or TOML) file") from None
    # the parameters, not the notes an identification writes beside them ("identification")
    _no_booleans({k: v for k, v in data.items() if k != "identification"}, "", spec)
    for section in PLANT_SECTIONS:
        if section in data:
            value = data[section]
            if not isinstance(value, dict) and not (section == "patient" and isinstance(value, str)):
                raise ValueError(
                    f"--params {spec}: {section!r} must be a table of parameters, got {json.dumps(value)}"
                )
    return data


def max_active_force_n(params: Any) -> float:
    """The muscle's largest active force: f_a·P + f_b at rest length and the hardware cap [N]."""
    from control_core.pam import active_force

    return float(max(active_force(0.0, params.p_cap_bar, params), 1.0))


def _first_over(values: Any, limit: float) -> tuple[int, float] | None:
    import numpy as np

    bad = np.nonzero(np.abs(values) > limit)[0]
    return (int(bad[0]), float(values[bad[0]])) if bad.size else None


def check_force(path: Path, force: Any, params: Any) -> None:
    limit = FORCE_FACTOR * max_active_force_n(params)
    hit = _first_over(force, limit)
    if hit is not None:
        raise ValueError(
            f"{path}: column 'force_n' reaches {hit[1]:.4g} N (data row {hit[0] + 1}), over {limit:.4g} N "
            f"({FORCE_FACTOR:g}x the muscle's largest force): forces must be in newtons"
        )


def check_pressure(path: Path, pressure: Any, params: Any, name: str = "pressure_bar") -> None:
    limit = PRESSURE_FACTOR * params.p_cap_bar
    hit = _first_over(pressure, limit)
    if hit is not None:
        raise ValueError(
            f"{path}: column {name!r} reaches {hit[1]:.4g} (data row {hit[0] + 1}), over {limit:.4g} bar "
            f"({PRESSURE_FACTOR:g}x the {params.p_cap_bar:g} bar cap): pressures must be in bar, not kPa or psi"
        )


def check_contraction(path: Path, x: Any, params: Any) -> None:
    limit = X_FRACTION * params.nominal_length_m
    hit = _first_over(x, limit)
    if hit is not None:
        raise ValueError(
            f"{path}: column 'x_m' reaches {hit[1]:.4g} (data row {hit[0] + 1}) for a muscle "
            f"{params.nominal_length_m:g} m long: contractions must be in metres (not mm)"
        )
