"""``rehab identify``: fit the PAM model (eqs. 8-9) and/or its force map (eqs. 19-20) to rig records.

    rehab identify --ident A.csv [B.csv ...] [--validate C.csv ...] --order 4 --out params.json
                   [--params PRESET|FILE] [--force-map ISO.csv]

Prints Table 2's metrics (MSE, MAPE, RMSE, R²) for every identification and validation record and writes
a parameter file that ``--params`` accepts everywhere (``load_pam`` reads its ``"pam"`` object), with
the metrics under ``"identification"``. With only ``--force-map`` it fits f_a, f_b and reports R².
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "identify",
        help="identify the PAM model from rig records (Table 2's metrics; writes a --params file)",
        description=(
            "Fit m̃, ζ, k, k_h, c_h of eqs. 8-9 (2N+3 parameters) by output error to the --ident records "
            "(CSV columns t [s], x_m [m] and force_n [N] or pressure_bar [bar]), print MSE, MAPE, RMSE and "
            "R² (Table 2) for every --ident and --validate record, and write a parameter file for --params. "
            "--force-map ISO.csv (columns pressure_bar, x_m, force_n; isometric) first fits f_a, f_b "
            "(eqs. 19-20) and reports R²; alone it is the second mode. See docs/identification.md."
        ),
    )
    p.add_argument("--ident", nargs="+", type=Path, default=[], metavar="CSV", help="identification records")
    p.add_argument("--validate", nargs="+", type=Path, default=[], metavar="CSV", help="validation records")
    p.add_argument("--order", type=int, default=4, help="model order N (default 4, as the paper)")
    p.add_argument("--out", type=Path, required=True, help="parameter file to write (JSON)")
    p.add_argument(
        "--params",
        default=None,
        metavar="PRESET|FILE",
        help="the force map, pressure limits and end stops to keep (default: paper-table1); pressure "
        "records are turned into force through it",
    )
    p.add_argument(
        "--force-map", type=Path, default=None, metavar="ISO.csv", help="isometric data: fit f_a, f_b"
    )
    p.add_argument(
        "--pressure-converted",
        action="store_true",
        help="convert pressure to force with the measured x before fitting (the paper's way) instead of "
        "applying the force map inside the simulation",
    )
    p.add_argument("--max-nfev", type=int, default=200, help="most residual evaluations (default 200)")
    p.add_argument("--dt-max-s", type=float, default=1e-4, help="simulation substep [s] (default 1e-4)")
    p.set_defaults(handler=run)


def _fmt(v: float, spec: str) -> str:
    return "nan" if not math.isfinite(v) else format(v, spec)


def metrics_table(fits: Any) -> str:
    rows = [("record", "role", "MSE [m²]", "MAPE", "RMSE [m]", "R²")]
    for f in fits:
        rows.append(
            (
                f.name,
                f.role,
                _fmt(f.mse_m2, ".4e"),
                _fmt(f.mape, ".4f"),
                _fmt(f.rmse_m, ".4g"),
                _fmt(f.r2, ".4f"),
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows)


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    import numpy as np

    from control_core.identify import (
        evaluate,
        fit_force_map,
        identify_pam,
        load_ident_csv,
        load_isometric_csv,
        write_identified_params,
    )
    from control_core.pam import load_pam

    if not args.ident and args.force_map is None:
        raise ValueError(
            "give --ident CSV [...] (and --validate) to identify the model, or --force-map ISO.csv"
        )
    if args.validate and not args.ident:
        raise ValueError("--validate needs --ident records to identify from")
    from backend.cli import inputs
    from backend.cli.failures import check_writable_file
    from control_core.errors import check_int, check_range
    from control_core.identify import MAX_ORDER

    if args.ident:  # the fit's own bounds, before any record is read
        check_int("order", args.order, 1, MAX_ORDER)
        check_range("dt_max_s", args.dt_max_s, 1e-7, 1e-2, "s")
        check_int("max_nfev", args.max_nfev, 1, 100000)
    inputs.check_param_file(args.params)
    for path in [*args.ident, *args.validate, *([args.force_map] if args.force_map else [])]:
        inputs.check_input_file(path)
    check_writable_file(args.out, "--out")
    template = load_pam(args.params if args.params is not None else "paper-table1")
    extra: dict[str, Any] = {"template": args.params or "paper-table1"}
    if args.force_map is not None:
        fa, fb, r2 = fit_force_map(*load_isometric_csv(args.force_map))
        template = replace(template, fa_coef=fa, fb_coef=fb)
        extra["force_map"] = {"file": str(args.force_map), "fa_coef": list(fa), "fb_coef": list(fb), "r2": r2}
        print(f"force map (eqs. 19-20) from {args.force_map}: R² = {r2:.4f}")
        print(f"  f_a(x) = {fa[0]:.6g} x² {fa[1]:+.6g} x {fa[2]:+.6g}  [N/bar]")
        print(f"  f_b(x) = {fb[0]:.6g} x² {fb[1]:+.6g} x {fb[2]:+.6g}  [N]")
    if not args.ident:
        doc_params = replace(template, name=f"{template.name}-force-map")
        _write_force_map_only(args.out, doc_params, extra)
        print(f"wrote {args.out}")
        return 0
    ident = [load_ident_csv(p, template) for p in args.ident]
    valid = [load_ident_csv(p, template) for p in args.validate]
    for path, d in zip([*args.ident, *args.validate], ident + valid, strict=True):
        inputs.check_duration(path, d.t_s)
        inputs.check_contraction(path, d.x_m, template)
        if d.force_n is not None:
            inputs.check_force(path, d.force_n, template)
        if d.pressure_bar is not None:
            inputs.check_pressure(path, d.pressure_bar, template)
    pressure_records = [p.name for p, d in zip([*args.ident, *args.validate], ident + valid, strict=True)
                        if d.pressure_bar is not None]  # fmt: skip
    if pressure_records and args.params is None and args.force_map is None:
        raise ValueError(
            f"{', '.join(pressure_records)}: pressure records need this rig's force map: give --params "
            "(a parameter file of this rig) or --force-map ISO.csv (isometric data, fitted first); "
            "paper-table1's force map is not this rig's"
        )
    n_fit = sum(d.t_s.size for d in ident)
    print(
        f"identifying N = {args.order} from {len(ident)} record(s), {n_fit:,} samples, at most "
        f"{args.max_nfev} model evaluations ...",
        flush=True,
    )
    for d in ident + valid:
        if abs(d.x_m[0]) > 0.05 * float(np.ptp(d.x_m)):
            print(f"note: {d.name} starts at x_m = {d.x_m[0]:.4g} m; the model starts at rest at x = 0")
    if args.params is None and args.force_map is None:
        print("note: no --params/--force-map given; the force map and limits are paper-table1's")
    in_loop = not args.pressure_converted
    from tqdm import tqdm

    # iterations, bounded by the evaluations allowed; the bar ends early when the fit converges
    with tqdm(
        total=args.max_nfev, desc="fit", unit="it", file=sys.stderr, mininterval=0.5, leave=False
    ) as bar:

        def progress(iteration: int, cost: float) -> None:
            bar.update(iteration - bar.n)
            bar.set_postfix(cost=f"{cost:.3g}", refresh=False)

        result = identify_pam(
            ident, order=args.order, template=template, dt_max_s=args.dt_max_s, max_nfev=args.max_nfev,
            pressure_in_loop=in_loop, progress=progress,
        )  # fmt: skip
    vfits = [
        evaluate(result.params, d, "validation", dt_max_s=args.dt_max_s, pressure_in_loop=in_loop)
        for d in valid
    ]
    p = result.params
    print(
        f"identified N = {p.order} in {result.runtime_s:.1f} s ({result.nfev} evaluations, "
        f"{'converged' if result.success else 'NOT converged'}: {result.message})"
    )
    print(f"  m̃ = {p.m_eq_kg:.6g} kg, ζ = {p.zeta_n:.6g} N, k = {p.k_n_per_m:.6g} N/m")
    for h, (kh, ch) in enumerate(zip(p.k_h_n_per_m, p.c_h_ns_per_m, strict=True), start=1):
        print(f"  k_{h} = {kh:.6g} N/m, c_{h} = {ch:.6g} N·s/m (τ = {ch / kh:.4g} s)")
    if result.at_bound:
        print(f"  on a bound (widen the bounds or the excitation): {', '.join(result.at_bound)}")
    print(metrics_table([*result.fits, *vfits]))
    write_identified_params(args.out, result, vfits, extra)
    print(f"wrote {args.out}")
    return 0


def _write_force_map_only(path: Path, params: Any, extra: dict[str, Any]) -> None:
    import json

    doc = {"pam": params.to_dict(), "identification": extra}
    path.write_text(json.dumps(doc, indent=2) + "\n")
