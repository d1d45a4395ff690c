"""``dea-twin sweep``, ``dea-twin statics`` and ``dea-twin map``.

Heavy imports (matplotlib, rerun, dask) happen inside the command functions.
"""
from __future__ import annotations

import io
import json
import math
import os
import sys
import time

__all__ = ["add_commands"]

EXIT_USAGE = 2
DEFAULT_FREQS = "0.01,0.02,0.05,0.1,0.2,1,10"


from ..cli_support import fail as _fail, positive_int  # noqa: E402  (one error convention for every command)


def _floats(text: str, flag: str, positive: bool = False) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"`{flag}` must be a comma-separated list of numbers, got {text!r}")
    if not vals or not all(math.isfinite(v) for v in vals):
        raise ValueError(f"`{flag}` must list finite numbers, got {text!r}")
    if positive and any(v <= 0 for v in vals):
        raise ValueError(f"`{flag}` values must be positive, got {text!r}")
    return vals


def _outdir(prog: str, path: str | None):
    if path is None:
        return None
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"cannot create `--out` {path!r}: {exc.strerror}")
    return path


def _resolve(args):
    from ..config import resolve
    return resolve(args.preset, args.params_file)


def _meta(rp, args, extra=None) -> dict:
    m = {"preset": rp.preset, "params": rp.params.to_mapping(), "offset_V": args.offset,
         "recommended_dt_s": rp.recommended_dt_s}
    m.update(extra or {})
    return m


# --- sweep ----------------------------------------------------------------------
def _cmd_sweep(args) -> int:
    from .report import format_table, rows_to_json
    from .sweep import sweep
    prog = "dea-twin sweep"
    try:
        rp = _resolve(args)
        freqs = _floats(args.freqs, "--freqs", positive=True)
        if not (args.settle_tol > 0 and math.isfinite(args.settle_tol)):
            raise ValueError(f"`--settle-tol` must be positive and finite, got {args.settle_tol}")
        if args.workers is not None and args.workers < 1:
            raise ValueError(f"`--workers` must be >= 1, got {args.workers}")
        out = _outdir(prog, args.out)
        t0 = time.perf_counter()
        results = sweep(rp.params, freqs, dt_max_s=rp.recommended_dt_s, workers=args.workers,
                        offset_V=args.offset, amplitude_V=args.amplitude,
                        settle_rel_tol=args.settle_tol)
        wall = time.perf_counter() - t0
    except ValueError as exc:
        return _fail(prog, str(exc))
    rows = [r.row for r in results]
    meta = _meta(rp, args, {"amplitude_V": args.amplitude, "settle_rel_tol": args.settle_tol,
                            "wall_s": wall})
    if args.json:
        rows_to_json(rows, meta, sys.stdout)
    else:
        print(f"sweep [{rp.preset or 'custom'}] U = {args.offset:g} + {args.amplitude:g}·sin(2πft) V, "
              f"{len(freqs)} frequencies in {wall:.1f} s")
        print(format_table(rows))
        print("settle: first nT after which the Poincaré distance stays within "
              f"{args.settle_tol:g}·amplitude_pp; '~' = extrapolated from the slowest multiplier")
    for r in results:
        if r.message:
            print(f"{prog}: {r.row['freq_hz']:g} Hz: {r.message}", file=sys.stderr)
    if out is not None:
        try:
            _write_sweep_outputs(out, results, rows, meta, rp.preset or "custom")
        except OSError as exc:
            return _fail(prog, f"cannot write into `--out` {out!r}: {exc.strerror}")
        print(f"{prog}: wrote sweep.csv, sweep.json and figures to {out}", file=sys.stderr)
    return 0


def _write_sweep_outputs(out, results, rows, meta, label) -> None:
    from .plots import freq_tag, plot_frequency, plot_sweep_summary, write_rrd
    from .report import rows_to_csv, rows_to_json
    with open(os.path.join(out, "sweep.csv"), "w", newline="") as fh:
        rows_to_csv(rows, fh)
    with open(os.path.join(out, "sweep.json"), "w") as fh:
        rows_to_json(rows, meta, fh)
    plot_sweep_summary(results, os.path.join(out, "sweep_summary.png"), title=label)
    for r in results:
        plot_frequency(r, os.path.join(out, f"response_{freq_tag(r.row['freq_hz'])}.png"),
                       title=f"{label}, {r.row['freq_hz']:g} Hz")
    write_rrd(results, os.path.join(out, "sweep.rrd"))


def _add_param_args(p) -> None:
    p.add_argument("--preset", default=None,
                   help="parameter preset (default vhb4910; see `dea-twin presets`)")
    p.add_argument("--params", dest="params_file", default=None, metavar="FILE",
                   help="TOML/YAML parameter file; overrides --preset (or its own `base`)")


# --- statics --------------------------------------------------------------------
def _cmd_statics(args) -> int:
    from .statics import static_curve
    prog = "dea-twin statics"
    try:
        rp = _resolve(args)
        out = _outdir(prog, args.out)
        curve = static_curve(rp.params, stretch=args.stretch)
        from ..electrical import envelope
        env = envelope(rp.params)
    except ValueError as exc:
        return _fail(prog, str(exc))
    info = curve.as_dict()
    for key in ("breakdown_voltage_rest_V", "breakdown_voltage_relaxed_V",
                "breakdown_stretch_relaxed"):
        info[key] = getattr(env, key)
    info["preset"] = rp.preset
    if args.json:
        print(json.dumps({k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                          for k, v in info.items()}, indent=2))
    else:
        print(f"statics [{rp.preset or 'custom'}], relaxed branches (ξ = λ)")
        print(f"  Gent lock stretch (branch α): {curve.lock_stretch:.6g}")
        if curve.limit_stretch is None:
            print("  limit point (pull-in): none, U(λ) rises monotonically up to the lock")
        else:
            print(f"  limit point (pull-in): λ = {curve.limit_stretch:.6g} at U = "
                  f"{curve.limit_voltage_V:.6g} V")
        if math.isfinite(env.breakdown_voltage_relaxed_V):
            print(f"  dielectric breakdown (relaxed): λ = {env.breakdown_stretch_relaxed:.6g} at "
                  f"U = {env.breakdown_voltage_relaxed_V:.6g} V (the envelope ends there); "
                  f"at rest from U = {env.breakdown_voltage_rest_V:.6g} V")
        else:
            print(f"  dielectric breakdown (relaxed): none below the Gent lock; at rest from "
                  f"U = {env.breakdown_voltage_rest_V:.6g} V")
        if curve.query_stretch is not None:
            print(f"  voltage at λ = {curve.query_stretch:g}: {curve.query_voltage_V:.6g} V")
        print(f"  {'λ':>8} {'U (V)':>10}")
        import numpy as np
        for lam in np.linspace(rp.params.lambda0, curve.lock_stretch, 12)[:-1]:
            from .statics import voltage_at_stretch
            print(f"  {lam:8.4f} {voltage_at_stretch(lam, rp.params):10.1f}")
    if out is not None:
        import csv
        from .plots import plot_statics
        try:
            with open(os.path.join(out, "statics.csv"), "w", newline="") as fh:
                w = csv.writer(fh, lineterminator="\n")
                w.writerow(["lambda", "voltage_V"])
                for lam, u in zip(curve.stretch, curve.voltage_V):
                    w.writerow([repr(float(lam)), "" if not math.isfinite(u) else repr(float(u))])
            plot_statics(curve, os.path.join(out, "statics.png"), title=rp.preset or "custom",
                         breakdown=(env.breakdown_stretch_relaxed, env.breakdown_voltage_relaxed_V))
        except OSError as exc:
            return _fail(prog, f"cannot write into `--out` {out!r}: {exc.strerror}")
    return 0


# --- map ------------------------------------------------------------------------
def _cmd_map(args) -> int:
    import numpy as np
    from .dmap import MAP_KEYS, make_cases, run_dask
    from .report import rows_to_csv, rows_to_json
    prog = "dea-twin map"
    try:
        rp = _resolve(args)
        freqs = _floats(args.freqs, "--freqs", positive=True)
        amps = _floats(args.amplitudes, "--amplitudes")
        out = _outdir(prog, args.out)
        cases = make_cases(freqs, amps)
        t0 = time.perf_counter()
        rows = run_dask(rp.params, cases, offset_V=args.offset, dt_max_s=rp.recommended_dt_s,
                        scheduler=args.scheduler, n_workers=args.workers)
        wall = time.perf_counter() - t0
    except (ValueError, OSError) as exc:
        return _fail(prog, str(exc))
    meta = _meta(rp, args, {"freqs_hz": freqs, "amplitudes_V": amps, "wall_s": wall,
                            "scheduler": args.scheduler or "local"})
    if args.json:
        rows_to_json(rows, meta, sys.stdout, keys=MAP_KEYS)
    else:
        buf = io.StringIO()
        rows_to_csv(rows, buf, keys=("freq_hz", "amplitude_V", "amplitude_pp", "loop_area_V",
                                     "max_floquet_abs", "verdict", "breakdown_margin_max",
                                     "failure"))
        print(buf.getvalue(), end="")
        print(f"{len(rows)} cases in {wall:.1f} s on {args.scheduler or 'a local Dask cluster'}",
              file=sys.stderr)
    if out is not None:
        from .plots import plot_map
        try:
            with open(os.path.join(out, "map.csv"), "w", newline="") as fh:
                rows_to_csv(rows, fh, keys=MAP_KEYS)
            for key, label in (("amplitude_pp", "amplitude p-p (-)"),
                               ("loop_area_V", "loop area (V)"),
                               ("breakdown_margin_max", "max breakdown margin E/E_B (-)"),
                               ("max_floquet_abs", "max |Floquet multiplier|")):
                grid = np.array([r[key] for r in rows], dtype=float).reshape(len(amps), len(freqs))
                plot_map(freqs, amps, grid, os.path.join(out, f"map_{key}.png"), label)
        except OSError as exc:
            return _fail(prog, f"cannot write into `--out` {out!r}: {exc.strerror}")
    return 0


def add_commands(sub) -> None:
    """Register ``sweep``, ``statics`` and ``map`` on the ``dea-twin`` subparsers."""
    p = sub.add_parser("sweep", help="frequency sweep: periodic orbits, Floquet multipliers, "
                                     "hysteresis metrics, plots",
                       description="For each frequency, find the periodic steady state under "
                                   "U = offset + amplitude·sin(2πft) by shooting, its Floquet "
                                   "multipliers, the settle time from rest and the loop metrics.")
    _add_param_args(p)
    p.add_argument("--freqs", default=DEFAULT_FREQS, metavar="LIST",
                   help=f"comma-separated frequencies in Hz (default {DEFAULT_FREQS})")
    p.add_argument("--offset", type=float, default=2000.0, metavar="V", help="default 2000")
    p.add_argument("--amplitude", type=float, default=2000.0, metavar="V", help="default 2000")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="write sweep.csv, sweep.json, PNG figures (and sweep.rrd) here")
    p.add_argument("--json", action="store_true", help="print JSON instead of the table")
    p.add_argument("--workers", type=positive_int, default=None, metavar="N",
                   help="processes (default: number of CPUs; 1 = in this process)")
    p.add_argument("--settle-tol", type=float, default=1e-2, metavar="REL",
                   help="settle tolerance relative to amplitude_pp (default 0.01)")
    p.set_defaults(func=_cmd_sweep)

    q = sub.add_parser("statics", help="quasi-static voltage–stretch curve, pull-in, Gent lock",
                       description="The relaxed (ξ = λ) equilibrium curve U(λ), its limit point "
                                   "if any, the Gent lock stretch and U at a given stretch.")
    _add_param_args(q)
    q.add_argument("--stretch", type=float, default=None, metavar="LAMBDA",
                   help="report the equilibrium voltage at this stretch")
    q.add_argument("--out", default=None, metavar="DIR", help="write statics.csv and statics.png")
    q.add_argument("--json", action="store_true", help="machine-readable output")
    q.set_defaults(func=_cmd_statics)

    m = sub.add_parser("map", help="frequency × amplitude stability map on Dask",
                       description="Run the per-frequency analysis over a frequency × amplitude "
                                   "grid on a Dask cluster (a local one by default).")
    _add_param_args(m)
    m.add_argument("--freqs", default="0.1,1,10", metavar="LIST", help="Hz (default 0.1,1,10)")
    m.add_argument("--amplitudes", default="500,1000,2000", metavar="LIST",
                   help="V (default 500,1000,2000)")
    m.add_argument("--offset", type=float, default=2000.0, metavar="V", help="default 2000")
    m.add_argument("--scheduler", default=None, metavar="ADDR",
                   help="Dask scheduler address, e.g. tcp://host:8786 (default: local cluster)")
    m.add_argument("--workers", type=positive_int, default=None, metavar="N",
                   help="workers of the local cluster (default: CPUs)")
    m.add_argument("--out", default=None, metavar="DIR", help="write map.csv and heat maps")
    m.add_argument("--json", action="store_true", help="print JSON of all cases")
    m.set_defaults(func=_cmd_map)
