"""``dea-twin tensile`` (a virtual tensile test) and ``dea-twin fit`` (calibration).

Heavy imports (scipy, matplotlib, dask) happen inside the command functions.
"""
from __future__ import annotations

import io
import json
import math
import os
import sys
import time

from ..cli_support import Progress, fail, make_parents

__all__ = ["add_commands"]


def _param_args(p) -> None:
    p.add_argument("--preset", default=None,
                   help="parameter preset (default vhb4910; see `dea-twin presets`)")
    p.add_argument("--params", dest="params_file", default=None, metavar="FILE",
                   help="TOML/YAML parameter file; overrides --preset (or its own `base`)")


def _data_args(p) -> None:
    p.add_argument("--columns", default=None, metavar="NAME=COL,...",
                   help="map file columns to known names, e.g. "
                        "nominal_stress_kPa=Spannung,t_s=Zeit")
    p.add_argument("--area-mm2", type=float, default=None, metavar="MM2",
                   help="undeformed cross-section, for a force column force_N")
    p.add_argument("--gauge-length-mm", type=float, default=None, metavar="MM",
                   help="gauge length, for a displacement column displacement_mm")


def _options(args):
    from .data import DataOptions, parse_columns
    for flag, v in (("--area-mm2", args.area_mm2), ("--gauge-length-mm", args.gauge_length_mm)):
        if v is not None and not (math.isfinite(v) and v > 0):
            raise ValueError(f"`{flag}` must be a positive number, got {v!r}")
    return DataOptions(columns=parse_columns(args.columns), area_mm2=args.area_mm2,
                       gauge_length_mm=args.gauge_length_mm,
                       voltage_topic=getattr(args, "voltage_topic", None),
                       stretch_topic=getattr(args, "stretch_topic", None))


def _resolve(args):
    from ..config import resolve
    return resolve(args.preset, args.params_file)


# --- tensile --------------------------------------------------------------------------------
def _cmd_tensile(args) -> int:
    import numpy as np
    from . import tensile as T
    from .data import TENSILE, read_dataset
    prog = "dea-twin tensile"
    try:
        rp = _resolve(args)
        if (args.data is None) == (args.history is None):
            raise ValueError("give exactly one of `--data FILE.csv` (its stretch history) and "
                             "`--history SPEC` (e.g. cycle:max=3,rate=0.05)")
        measured = None
        if args.data is not None:
            ds = read_dataset(args.data, _options(args), kind_hint=TENSILE)
            if ds.kind != TENSILE:
                raise ValueError(f"{args.data}: is an actuator run (t,U,lambda), not a tensile "
                                 "test; `tensile` needs t_s,stretch[,nominal_stress_kPa]")
            t, lam, measured = ds.t_s, ds.drive, ds
        else:
            t, lam = T.parse_history(args.history)
        law = args.law or rp.tensile_law or T.DEFAULT_LAW
        t0 = time.perf_counter()
        res = T.simulate_tensile(rp.params, t, lam, law=law)
        wall = time.perf_counter() - t0
    except ValueError as exc:
        return fail(prog, str(exc))
    buf = io.StringIO()
    buf.write("t_s,stretch,nominal_stress_kPa\n")
    for a, b, c in zip(res.t_s.tolist(), res.stretch.tolist(), (res.stress_Pa / 1e3).tolist()):
        buf.write(f"{a!r},{b!r},{c!r}\n")
    try:
        if args.out in (None, "-"):
            sys.stdout.write(buf.getvalue())
            sys.stdout.flush()
            dest = "stdout"
        else:
            make_parents(args.out, "`--out`")
            with open(args.out, "w") as fh:
                fh.write(buf.getvalue())
            dest = args.out
    except ValueError as exc:
        return fail(prog, str(exc))
    except OSError as exc:
        return fail(prog, f"cannot write `--out` {args.out!r}: {exc.strerror}")
    tau = ", ".join(f"{x:.4g}" for x in T.small_strain_tau_s(rp.params))
    msg = (f"virtual tensile test [{rp.label}, {law} law]: {res.t_s.size} samples "
           f"over {res.t_s[-1] - res.t_s[0]:g} s, stretch {lam.min():.4g}–{lam.max():.4g}, peak "
           f"{res.stress_Pa.max() / 1e3:.4g} kPa, {res.n_substeps} steps in {wall * 1e3:.1f} ms "
           f"(small-strain τ_i = {tau} s, = tau_beta_s/λ0²) -> {dest}")
    if measured is not None and np.isfinite(measured.measured).any():
        r = (res.stress_Pa - measured.measured) / measured.unit_scale
        msg += f"; RMS vs {measured.name}: {float(np.sqrt(np.mean(r * r))):.4g} {measured.unit}"
        for note in measured.notes:
            print(f"{prog}: {measured.name}: {note}", file=sys.stderr)
    print(msg, file=sys.stderr)
    return 0


# --- fit ------------------------------------------------------------------------------------
def _warm_actuator_kernels(prog: str, params, sensitivity: bool, print_fn=None) -> None:
    """Compile (or load) the kernels of an actuator fit (the twin's run, and the sensitivity
    pass where the Jacobian uses it) before the fit, saying so when they compile (a silent
    first start otherwise on a fresh install)."""
    from .. import kernel
    from ..jitcache import COLD_COMPILE_S, CompileNotice
    from . import fit as F
    from . import sensitivity as SENS
    say = print_fn or (lambda text, flush=False: print(text, file=sys.stderr, flush=True))
    kernels, estimate = [kernel.run], COLD_COMPILE_S["twin"]
    if sensitivity:
        kernels.append(SENS.run_held)
        estimate += COLD_COMPILE_S["sensitivity"]
    with CompileNotice(prog, kernels, estimate, print_fn=say):
        F.warm_actuator_kernels(params, sensitivity)


def _cmd_fit(args) -> int:
    import numpy as np
    from . import fit as F
    from .data import read_dataset
    from .report import (format_summary, publish_outputs, report_dict, write_fitted_toml,
                         write_plots)
    prog = "dea-twin fit"
    try:
        rp = _resolve(args)
        if args.starts < 1:
            raise ValueError(f"`--starts` must be >= 1, got {args.starts}")
        if args.bootstrap < 0:
            raise ValueError(f"`--bootstrap` must be >= 0, got {args.bootstrap}")
        if args.initial not in ("rest", "equilibrium"):
            raise ValueError("`--initial` must be rest or equilibrium")
        opts = _options(args)
        datasets = [read_dataset(s, opts) for s in args.data]
        validation = [read_dataset(s, opts) for s in (args.validate or [])]
        for d in datasets + validation:
            if not np.isfinite(d.measured).all():
                raise ValueError(f"{d.path}: has no stress or force column to compare with; "
                                 "add nominal_stress_kPa (or force_N with --area-mm2)")
        names = F.parse_names(args.free) or F.default_free(datasets)
        free = F.make_free(names, rp.params, datasets, F.parse_names(args.fixed))
        laws = F.laws_to_fit(args.law or F.AUTO_LAW, datasets)
        os.makedirs(args.out, exist_ok=True)
        problems = {law: F.Problem(rp.params, datasets, free, law=law,
                                   dt_s=rp.recommended_dt_s, initial=args.initial)
                    for law in laws}
    except OSError as exc:
        return fail(prog, f"cannot create `--out` {args.out!r}: {exc.strerror}")
    except ValueError as exc:
        return fail(prog, str(exc))
    for d in datasets + validation:
        for note in d.notes:
            print(f"{prog}: {d.name}: {note}", file=sys.stderr)
    if any(d.kind == "actuator" for d in datasets + validation):
        modes = {m for p in problems.values()
                 for m in (p.jacobian_mode(), p.jacobian_mode(F.start_plan(p, args.starts)[1]))}
        _warm_actuator_kernels(prog, rp.params, "sensitivity" in modes)
    fits, errors = {}, {}
    bar = Progress("fit", eta=False)
    try:
        for k, (law, problem) in enumerate(problems.items()):
            def step(fraction, note, k=k, law=law):
                head = f"{law} law ({k + 1}/{len(laws)}), " if len(laws) > 1 else ""
                bar((k + fraction) / len(laws), head + note)
            try:
                res = F.fit(problem, n_starts=args.starts, seed=args.seed,
                            outlier_sigma=args.outlier_sigma, progress=step)
            except ValueError as exc:
                errors[law] = str(exc)
                continue
            try:
                vp = F.predict(res.problem, res.params, validation)
            except ValueError as exc:
                errors[law] = f"validation: {exc}"
                vp = None
            fits[law] = (res, vp)
    finally:
        bar.close()
    usable = {law: fv for law, fv in fits.items() if fv[1] is not None}
    if not usable:
        return fail(prog, "; ".join(f"{law} law: {e}" if len(laws) > 1 else e
                                    for law, e in errors.items()))
    comparison = F.choose_law(usable, validation)
    if len(laws) == 1:
        comparison["chosen_by"] = ("given (--law)" if args.law not in (None, F.AUTO_LAW) else
                                   "not used: actuator runs do not depend on it")
    for law, e in errors.items():
        comparison["candidates"].setdefault(law, {})["error"] = e
        print(f"{prog}: the {law} law failed: {e}", file=sys.stderr)
    law = comparison["chosen"]
    result, val_preds = usable[law]
    for o in result.outliers:
        if o["note"]:
            print(f"{prog}: {o['file']}: {o['note']}", file=sys.stderr)
    if args.bootstrap:
        try:
            result.bootstrap = F.bootstrap(result, args.bootstrap, scheduler=args.scheduler,
                                           n_workers=args.workers, seed=args.seed + 1)
        except (OSError, ValueError, TimeoutError) as exc:
            return fail(prog, f"bootstrap on {args.scheduler or 'a local Dask cluster'}: {exc}")
    base_info = {"preset": rp.preset, "sources": list(rp.sources)}
    tensile = any(d.kind == "tensile" for d in datasets)
    out = {}

    def produce(tmp):
        names = []
        if len(usable) > 1:
            for other, (res, _) in usable.items():
                name = f"fitted_{other}.toml"
                write_fitted_toml(os.path.join(tmp, name), res, preset=rp.preset,
                                  recommended_dt_s=rp.recommended_dt_s,
                                  sources=[d.path for d in datasets], law=other)
                names.append(name)
        dt = write_fitted_toml(os.path.join(tmp, "fitted.toml"), result, preset=rp.preset,
                               recommended_dt_s=rp.recommended_dt_s,
                               sources=[d.path for d in datasets],
                               law=law if tensile else None)
        rep = report_dict(result, validation, val_preds, base_info=base_info,
                          extra={"fitted_toml": "fitted.toml", "recommended_dt_s": dt,
                                 "law_comparison": comparison})
        text = json.dumps(rep, indent=2, allow_nan=False, default=_json_default)
        with open(os.path.join(tmp, "report.json"), "w") as fh:
            fh.write(text + "\n")
        plots = [] if args.no_plots else write_plots(tmp, result, validation, val_preds,
                                                     title=f"dea-twin fit ({law} law)")
        out["report"] = rep
        return ["fitted.toml", "report.json"] + names + [os.path.basename(p) for p in plots]

    try:
        wrote = publish_outputs(args.out, produce)
    except OSError as exc:
        return fail(prog, f"cannot write into `--out` {args.out!r}: {exc.strerror or exc}; "
                          "nothing was written")
    except ValueError as exc:
        return fail(prog, f"cannot write the results: {exc}; nothing was written into "
                          f"{args.out!r}")
    rep = out["report"]
    if args.json:
        print(json.dumps(rep, indent=2, default=_json_default))
    else:
        print(format_summary(rep))
    toml_path = os.path.join(args.out, "fitted.toml")
    print(f"{prog}: wrote {', '.join(wrote)} to {args.out}; use it with "
          f"--params {toml_path}", file=sys.stderr)
    return 0


def _json_default(o):
    import numpy as np
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def add_commands(sub) -> None:
    from .tensile import DEFAULT_LAW, LAWS
    t = sub.add_parser(
        "tensile", help="virtual uniaxial tensile test of the film material",
        description="Run the KV-GM material law in quasi-static uniaxial tension over the "
                    "stretch history of a data file (or a --history spec) and write "
                    "t_s,stretch,nominal_stress_kPa.")
    _param_args(t)
    t.add_argument("--data", default=None, metavar="FILE.csv",
                   help="tensile CSV whose stretch history is replayed (its stress, if any, "
                        "is compared)")
    t.add_argument("--history", default=None, metavar="SPEC",
                   help="cycle:max=3,rate=0.05[,cycles=1][,dt=0.5] or "
                        "relax:to=2,rate=1,hold=120[,dt=0.25]")
    t.add_argument("--out", default=None, metavar="PRED.csv", help="output CSV (default stdout)")
    t.add_argument("--law", choices=tuple(LAWS), default=None,
                   help="dashpot law of the uniaxial model (default: the `tensile_law` a fitted "
                        f"file names, else {DEFAULT_LAW}; see msgs_doc/calibration.md)")
    _data_args(t)
    t.set_defaults(func=_cmd_tensile)

    f = sub.add_parser(
        "fit", help="fit the parameters to tensile tests and actuator runs",
        description="Calibrate the twin: bounded least squares in log space from several "
                    "starts, covariance and identifiability at the optimum, optional Dask "
                    "bootstrap; writes fitted.toml (for --params), report.json and plots.")
    f.add_argument("data", nargs="+", metavar="DATA",
                   help="CSV (tensile t_s,stretch,nominal_stress_kPa or actuator t_s,U_V,lambda) "
                        "or .mcap bag; PATH:kind=tensile|actuator,weight=W sets them per file")
    _param_args(f)
    f.add_argument("--free", default=None, metavar="NAMES",
                   help="parameters to fit, comma-separated as `dea-twin params` prints them "
                        "(list names free all entries, NAME[i] one); default: mu_alpha_Pa, J_alpha, "
                        "mu_beta_Pa, tau_beta_s, J_beta, plus eta_alpha_Ns_m, electrostatic_factor "
                        "with actuator data")
    f.add_argument("--fixed", default=None, metavar="NAMES", help="remove these from the free set")
    f.add_argument("--validate", nargs="+", default=None, metavar="DATA",
                   help="held-out files: predicted with the fitted parameters, not fitted")
    f.add_argument("--out", required=True, metavar="DIR", help="output folder")
    f.add_argument("--starts", type=int, default=4, help="least-squares starts (default 4)")
    f.add_argument("--seed", type=int, default=0, help="seed of the random starts (default 0)")
    f.add_argument("--bootstrap", type=int, default=0, metavar="N",
                   help="bootstrap replicates on Dask (default 0: none)")
    f.add_argument("--scheduler", default=None, metavar="ADDR",
                   help="Dask scheduler address, e.g. tcp://host:8786, or `sync` "
                        "(default: a local cluster)")
    f.add_argument("--workers", type=int, default=None,
                   help="workers of the local cluster (default: CPUs)")
    f.add_argument("--outlier-sigma", type=float, default=6.0, metavar="K",
                   help="drop points beyond K robust σ of the first fit and refit (default 6; 0: off)")
    f.add_argument("--initial", default="rest", choices=("rest", "equilibrium"),
                   help="actuator runs start at rest at λ0 (default) or at the relaxed "
                        "equilibrium of the first voltage")
    f.add_argument("--voltage-topic", default=None, metavar="TOPIC",
                   help="voltage topic (Float64 or JointState) of a non-twin bag")
    f.add_argument("--stretch-topic", default=None, metavar="TOPIC",
                   help="measured stretch topic (Float64 or JointState position[0]) of a non-twin bag")
    f.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    f.add_argument("--json", action="store_true", help="print report.json instead of the table")
    f.add_argument("--law", choices=("auto",) + tuple(LAWS), default="auto",
                   help="dashpot law of the uniaxial model for tensile files: auto (default) fits "
                        "each law and keeps the one with the smaller held-out RMS (--validate), "
                        "else the smaller fit cost; see msgs_doc/calibration.md")
    _data_args(f)
    f.set_defaults(func=_cmd_fit)
