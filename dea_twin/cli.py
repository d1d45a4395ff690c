"""The ``dea-twin`` command line.

Each subcommand lives in a ``_cmd_*`` function; ROS-dependent ones import their
modules lazily, so the offline commands start fast and work without a ROS graph.
Errors in user input end with exit status 2 and a one-line message; a run that
stops on a model failure (Gent lock, non-finite state) ends with status 3.
"""
from __future__ import annotations

import argparse
import faulthandler
import io
import json
import math
import os
import signal
import sys
from typing import Callable

# OpenBLAS on one thread unless told otherwise, set before numpy loads it: the linear algebra
# here is on small matrices (a fit's SVDs), where its worker threads only spin. A tensile fit
# took 25 s wall and 37 s CPU on two cores, 19 s and 19 s on one, with the same bits.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__all__ = ["main", "build_parser"]

from .cli_support import (EXIT_MODEL_FAILURE, Progress, add_param_args, fail,
                          nonnegative_float, positive_float, positive_int, resolve_args)


# --- simulate ----------------------------------------------------------------------
def _cmd_simulate(args) -> int:
    import numpy as np

    from .integrate import default_dt
    from .signals import parse_waveform
    from .simulate import simulate, write_csv

    prog = "dea-twin simulate"
    try:
        rp = resolve_args(args)
        wave = parse_waveform(args.waveform)
        if args.dt is None:
            choice = default_dt(rp.params, rp.recommended_dt_s, wave.max_abs_V)
            dt = choice.dt_s
            if choice.note:
                print(f"{prog}: note: {choice.note}", file=sys.stderr)
        else:
            dt = args.dt
        u_min = wave.bounds()[0]
        if u_min < 0:
            print(f"{prog}: warning: the waveform goes down to {u_min:g} V; the model depends on "
                  "U² only, so a negative voltage stretches the membrane like a positive one "
                  "(the node refuses negative commands unless allow_negative is set; add an "
                  "offset to keep U >= 0)", file=sys.stderr)
        bar = Progress("simulate")
        try:
            traj = simulate(rp.params, wave, args.duration, dt, args.sample_period,
                            solver=args.solver, progress=bar)
        finally:
            bar.close()
    except ValueError as exc:
        return fail(prog, str(exc))
    if args.out not in (None, "-"):
        from .cli_support import make_parents
        try:
            make_parents(args.out, "`--out`")
        except ValueError as exc:
            return fail(prog, str(exc))
    try:
        if args.out in (None, "-"):
            write_csv(traj, sys.stdout, rp.params)
            sys.stdout.flush()
            dest = "stdout"
        else:
            write_csv(traj, args.out, rp.params)
            dest = args.out
    except OSError as exc:
        return fail(prog, f"cannot write `--out` {args.out!r}: {exc.strerror}")
    sim_s = float(traj.t_s[-1]) if traj.t_s.size else 0.0
    lam = traj.y[:, 0]
    rtf = sim_s / traj.wall_s if traj.wall_s > 0 else math.inf
    if traj.solver == "fixed":
        how = (f"{traj.n_steps} steps of dt={dt:g} s ({traj.backend}) in {traj.wall_s:.3f} s, "
               f"{rtf:.0f}x real time, max local error estimate {traj.max_error_estimate:.2e}")
    else:
        how = f"scipy DOP853 reference (rtol 1e-10) in {traj.wall_s:.3f} s"
    rig = ""
    if traj.electrical is not None and traj.t_s.size:
        rig = f"; breakdown margin up to {float(np.max(traj.electrical.breakdown_margin)):.3g}"
    if rp.params.amplifier_limited:
        rig += (f"; amplifier: {traj.slew_limited_steps} steps slew-limited, "
                f"{traj.current_limited_steps} current-limited")
    print(f"simulated {sim_s:g} s of {wave.spec} [{rp.label}]: {how}; "
          f"lambda in [{lam.min():.6f}, {lam.max():.6f}]{rig}; {traj.t_s.size} rows -> {dest}",
          file=sys.stderr)
    if traj.failure is not None:
        return fail(prog, str(traj.failure), EXIT_MODEL_FAILURE)
    return 0


def _add_simulate(sub) -> None:
    from .signals import DEFAULT_WAVEFORM
    p = sub.add_parser("simulate", help="simulate offline and write CSV",
                       description="Integrate the model under a voltage waveform from the rest "
                                   "state and write t,U,lambda,dlambda,xi1,xi2,xi3 and the "
                                   "electrical outputs capacitance,charge,current,power,energy,"
                                   "field,breakdown_margin as CSV (U: the voltage the membrane "
                                   "gets, after the amplifier). A dielectric breakdown or Gent "
                                   "lock ends the run with exit status 3.")
    add_param_args(p)
    p.add_argument("--waveform", default=DEFAULT_WAVEFORM, metavar="SPEC",
                   help=f"voltage waveform KIND:key=value,... (default {DEFAULT_WAVEFORM})")
    p.add_argument("--duration", type=float, default=100.0, metavar="S",
                   help="simulated time in s (default 100)")
    p.add_argument("--dt", type=float, default=None, metavar="S",
                   help="fixed step in s (default: the preset's recommended step, or one below "
                        "the stability bound when a params file makes that one unstable)")
    p.add_argument("--sample-period", type=float, default=0.01, metavar="S",
                   help="time between CSV rows in s, a multiple of dt (default 0.01)")
    p.add_argument("--solver", choices=("fixed", "reference"), default="fixed",
                   help="fixed-step twin (default) or the scipy reference")
    p.add_argument("--out", default=None, metavar="FILE", help="CSV file (default stdout)")
    p.set_defaults(func=_cmd_simulate)


# --- params / presets --------------------------------------------------------------
def _cmd_params(args) -> int:
    from .config import resolve_bank
    from .integrate import default_dt
    try:
        rp = resolve_args(args)
        bank = resolve_bank(args.preset, args.params_file)
        choice = default_dt(rp.params, rp.recommended_dt_s, args.u_max)
        bounds = {}
        for name, a in zip(bank.names, bank.actuators):
            try:
                bounds[name] = default_dt(a.params, a.recommended_dt_s, args.u_max).bound
            except ValueError as exc:
                raise ValueError(f"actuator `{name}`: {exc}") from None
    except ValueError as exc:   # StepSizeError too: name `--u-max`, the range it judged
        msg = str(exc).replace("the voltage range", "`--u-max`")
        return fail("dea-twin params", msg)
    from .electrical import envelope
    info = rp.as_dict()
    info["envelope"] = envelope(rp.params).as_dict()
    b = choice.bound
    info["stability"] = {"u_max_V": args.u_max, "dt_max_s": b.dt_max_s,
                         "limiting_eigenvalue_per_s": [b.eigenvalue.real, b.eigenvalue.imag],
                         "recommended_dt_stable": choice.note is None,
                         "default_dt_s": choice.dt_s}
    if bank.names:
        info["actuators"] = {}
        for name, a in zip(bank.names, bank.actuators):
            d = a.as_dict()
            d["stability"] = {"u_max_V": args.u_max, "dt_max_s": bounds[name].dt_max_s}
            info["actuators"][name] = d
    if args.json:
        print(json.dumps({**info, "envelope": {k: (None if isinstance(v, float) and not math.isfinite(v)
                                                  else v) for k, v in info["envelope"].items()}},
                         indent=2))
        return 0
    if bank.names:
        _print_bank(bank, info, args.u_max)
        return 0
    print(f"preset: {info['preset'] or '(none)'}   sources: {', '.join(info['sources'])}")
    print(f"recommended dt: {rp.recommended_dt_s:g} s   stability bound (0-{args.u_max:g} V): "
          f"{b.dt_max_s:.4g} s")
    if choice.note:
        print(f"WARNING: {choice.note} (simulate, node and demo use it when no dt is given)")
    print("parameters:")
    for k, v in info["params"].items():
        print(f"  {k:24s} {v}")
    for k, unset in (("amplifier_slew_V_s", "unlimited"), ("amplifier_current_A", "unlimited"),
                     ("leakage_resistance_Ohm", "none")):
        if k not in info["params"]:
            print(f"  {k:24s} {unset} (unset)")
    print("derived:")
    for k, v in info["derived"].items():
        if isinstance(v, list):
            v = "[" + ", ".join(f"{x:.6g}" for x in v) + "]"
        elif isinstance(v, float):
            v = f"{v:.6g}"
        print(f"  {k:24s} {v}")
    env = info["envelope"]
    print("envelope (where operation ends):")
    print(f"  breakdown voltage at rest (λ0 = {rp.params.lambda0:g}): "
          f"{env['breakdown_voltage_rest_V']:.6g} V")
    if math.isfinite(env["breakdown_voltage_relaxed_V"]):
        print(f"  breakdown voltage, relaxed (quasi-static): {env['breakdown_voltage_relaxed_V']:.6g} V "
              f"at λ = {env['breakdown_stretch_relaxed']:.6g}")
    else:
        print("  breakdown voltage, relaxed (quasi-static): none below the Gent lock")
    if math.isfinite(env["limit_point_voltage_V"]):
        print(f"  limit point (pull-in): {env['limit_point_voltage_V']:.6g} V at "
              f"λ = {env['limit_point_stretch']:.6g}")
    else:
        print("  limit point (pull-in): none (the relaxed curve rises up to the Gent lock)")
    print(f"  Gent lock stretch: {env['lock_stretch']:.6g}")
    return 0


def _fmt_value(v) -> str:
    if isinstance(v, list):
        return "/".join(f"{x:.6g}" for x in v)
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def _print_bank(bank, info: dict, u_max: float) -> None:
    """One table: a row per parameter, a column for the base set and for each actuator."""
    names = list(bank.names)
    cols = [("base", info)] + [(n, info["actuators"][n]) for n in names]
    print(f"preset: {info['preset'] or '(none)'}   sources: {', '.join(info['sources'])}")
    print(f"{len(names)} actuators: {', '.join(names)} (each: the base set plus its "
          "[actuators.<name>] table; * marks a value that differs from the base)")
    rows = [(k, [_fmt_value(c["params"].get(k)) for _, c in cols]) for k in info["params"]]
    rows += [(k, [_fmt_value(c["derived"].get(k)) for _, c in cols]) for k in info["derived"]]
    rows.append((f"dt bound 0-{u_max:g} V (s)",
                 [f"{c['stability']['dt_max_s']:.4g}" for _, c in cols]))
    width = [max(len(h), *(len(r[1][j]) + 1 for r in rows)) for j, (h, _) in enumerate(cols)]
    print(f"  {'parameter':28s}" + "".join(f"{h:>{w + 2}s}" for (h, _), w in zip(cols, width)))
    for key, vals in rows:
        cells = [vals[0]] + [v + ("*" if v != vals[0] else "") for v in vals[1:]]
        print(f"  {key:28s}" + "".join(f"{c:>{w + 2}s}" for c, w in zip(cells, width)))
    print(f"recommended dt: {bank.base.recommended_dt_s:g} s (one step for the whole bank: "
          "the smallest bound above limits it)")


def _cmd_presets(args) -> int:
    from .config import DEFAULT_PRESET, load_preset, preset_names
    for name in preset_names():
        rp = load_preset(name)
        label = f"{name} (default)" if name == DEFAULT_PRESET else name
        print(f"{label:20s} {f'dt={rp.recommended_dt_s:g} s':13s} {rp.description}")
    return 0


def _add_params(sub) -> None:
    p = sub.add_parser("params", help="print the resolved parameters with derived values",
                       description="Resolve a preset and/or parameter file and print every "
                                   "parameter, the derived dead load σ, η_βi, τ_i, and the "
                                   "explicit step-size bound.")
    add_param_args(p)
    p.add_argument("--u-max", type=nonnegative_float, default=4000.0, metavar="V",
                   help="voltage range for the stability bound (default 4000)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=_cmd_params)
    q = sub.add_parser("presets", help="list the shipped presets")
    q.set_defaults(func=_cmd_presets)


# --- bench -------------------------------------------------------------------------
def _cmd_bench(args) -> int:
    from .bench import main as bench_main
    return bench_main(args)


def _add_bench(sub) -> None:
    p = sub.add_parser("bench", help="kernel speed: numba vs pure Python vs solve_ivp",
                       description="Time the fixed-step kernel (numba and pure Python) and "
                                   "scipy's RK45 at rtol 1e-8 on the same problem, round-robin, "
                                   "and print µs/step, real-time factors and ratios.")
    add_param_args(p)
    p.add_argument("--repeats", type=positive_int, default=5,
                   help="round-robin repeats (default 5)")
    p.add_argument("--sim-seconds", type=positive_float, default=2.0,
                   help="simulated seconds per numba run (default 2)")
    p.add_argument("--no-c", dest="with_c", action="store_false",
                   help="skip the plain C reference loop (built with cc -O3 when a compiler exists)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=_cmd_bench)


def _cmd_warmup(args) -> int:
    from .jitcache import WARM, warmup_command
    only = [w.strip() for w in args.only.split(",") if w.strip()] if args.only else list(WARM)
    unknown = [w for w in only if w not in WARM]
    if unknown:
        print(f"dea-twin warmup: error: unknown kernel set {unknown[0]!r} in `--only` "
              f"(known: {', '.join(WARM)})", file=sys.stderr)
        return 2
    return warmup_command(only)


def _add_warmup(sub) -> None:
    from .jitcache import WARM
    p = sub.add_parser("warmup", help="compile the numba kernels ahead of a first run",
                       description="Compile the numba kernels into numba's on-disk cache, one "
                                   "process per kernel set, side by side, so that a first node, "
                                   "demo or simulation loads them in about a second instead of "
                                   "compiling for tens of seconds. Sets: " +
                                   "; ".join(f"{k}: {v}" for k, v in WARM.items()) + ".")
    p.add_argument("--only", default="", metavar="SETS",
                   help=f"comma-separated kernel sets ({','.join(WARM)}; default all)")
    p.set_defaults(func=_cmd_warmup)


# Subcommand builders defined here, and modules that define more: each of those has a
# function `add_commands(subparsers)` and imports its heavy dependencies lazily.
_BUILDERS: list[Callable] = [_add_simulate, _add_params, _add_bench, _add_warmup]
_COMMAND_MODULES: list[str] = ["dea_twin.bag.commands", "dea_twin.analysis.commands",
                               "dea_twin.node.commands", "dea_twin.viz.commands",
                               "dea_twin.node.bag_tools", "dea_twin.calibration.commands",
                               "dea_twin.observer.commands", "dea_twin.control.commands",
                               "dea_twin.node.control_commands"]


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``PROG: error: MESSAGE (see PROG --help)``, exit 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="dea-twin",
        description="Digital twin of a viscoelastic dielectric elastomer actuator (KV-GM model).")
    from . import __version__
    parser.add_argument("--version", action="version", version=f"dea-twin {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for build in _BUILDERS:
        build(sub)
    import importlib
    for name in _COMMAND_MODULES:
        importlib.import_module(name).add_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if hasattr(signal, "SIGUSR1"):
        # `kill -USR1 PID` prints every thread's stack to stderr: what a stuck command is doing
        try:
            faulthandler.register(signal.SIGUSR1, file=sys.__stderr__, all_threads=True)
        except (AttributeError, OSError, ValueError, io.UnsupportedOperation):
            pass   # no real stderr (called in-process with a captured one): nothing to print to
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
