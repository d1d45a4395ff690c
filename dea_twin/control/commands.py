"""CLI subcommand ``plan``: the offline inversion (``control`` lives in the node layer,
:mod:`dea_twin.node.control_node`)."""
from __future__ import annotations

import json
import math
import sys

from ..cli_support import (EXIT_MISMATCH, add_param_args, fail, nonnegative_float,
                           positive_float, resolve_args)

__all__ = ["add_commands"]

_MAX_LISTED = 20


def _fmt_interval(iv) -> str:
    span = f"{iv.t0_s:9.4f} – {iv.t1_s:9.4f} s  {iv.status:16s}"
    if iv.status == "infeasible":
        need = (f"needs U² down to {-(iv.u_needed_min_V ** 2):.4g} V² (0 V held)")
    elif iv.status == "voltage_limited":
        need = f"needs up to {iv.u_needed_max_V:.1f} V (the limit held)"
    else:
        need = f"U {max(iv.u_needed_min_V, 0.0):.1f} .. {iv.u_needed_max_V:.1f} V"
    got = ""
    if math.isfinite(iv.max_deviation):
        got = f"  twin λ {iv.lam_min:.6f} .. {iv.lam_max:.6f}, |λ − λ*| <= {iv.max_deviation:.2e}"
    return f"  {span} {need:44s}{got}"


def _cmd_plan(args) -> int:
    from ..integrate import default_dt
    from .plan import RigLimits, check_plan, make_plan, write_detail_csv, write_plan_csv
    from .reference import TargetError
    prog = "dea-twin plan"
    try:
        rp = resolve_args(args)
        limits = RigLimits(u_max_V=args.u_max)
        plan = make_plan(rp.params, args.target, args.duration, row_period_s=args.row_period,
                         lead_in_s=args.lead_in, transition_s=args.transition, limits=limits)
        u_peak = float(plan.u_V.max())
        if args.dt is None:
            choice = default_dt(rp.params, rp.recommended_dt_s, max(u_peak, 1.0))
            dt = choice.dt_s
        else:
            dt = args.dt
        ratio = args.row_period / dt
        if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
            raise TargetError(f"`--row-period` {args.row_period!r} s must be a whole multiple of the "
                              f"twin's step dt = {dt!r} s (rows on step boundaries)")
        check_plan(plan, rp.params, dt)
    except (TargetError, ValueError) as exc:
        return fail(prog, str(exc))
    try:
        write_plan_csv(plan, args.out)
        if args.detail:
            write_detail_csv(plan, args.detail)
    except OSError as exc:
        return fail(prog, f"cannot write {exc.filename!r}: {exc.strerror}")
    if args.json:
        print(json.dumps(plan.summary(), indent=2))
    else:
        _print_report(plan, rp, dt, args)
    if not plan.feasible:
        bad = sum(iv.t1_s - iv.t0_s for iv in plan.intervals if iv.status != "feasible")
        kinds = sorted({iv.status for iv in plan.intervals if iv.status != "feasible"})
        print(f"{prog}: warning: the target is not feasible for {bad:.4g} s of {plan.duration_s:g} s "
              f"({', '.join(kinds)}); the plan holds the nearest voltage there (written to "
              f"{args.out}), and the twin misses the target by up to "
              f"{plan.check['max_error_all']:.3g}", file=sys.stderr)
        return EXIT_MISMATCH
    return 0


def _print_report(plan, rp, dt: float, args) -> None:
    print(f"plan: target {plan.spec} (stretch) for {plan.duration_s:g} s on "
          f"{rp.preset or 'custom parameters'} -> {args.out} ({plan.t_s.size} rows `t,U`, "
          f"every {plan.row_period_s:g} s)")
    print(f"lead-in: {plan.lead_in_s:g} s from the rest state λ0 = {plan.lam_start:g} (7th-order "
          f"smoothstep: U starts at 0 V and rises like t)")
    if plan.transition_s is None:
        print("smoothing: none (a smooth target)")
    else:
        print(f"smoothing: minimum-jerk transitions of {plan.transition_s:g} s centred on each "
              "edge and corner")
    lim = "no limit" if plan.limits.u_max_V is None else f"limit {plan.limits.u_max_V:g} V"
    print(f"voltage: {plan.u_V.min():.1f} .. {plan.u_V.max():.1f} V ({lim}); ξ integrated with "
          f"RK4 steps of {plan.xi_step_s:g} s")
    print(f"intervals ({len(plan.intervals)}):")
    for iv in plan.intervals[:_MAX_LISTED]:
        print(_fmt_interval(iv))
    if len(plan.intervals) > _MAX_LISTED:
        print(f"  ... {len(plan.intervals) - _MAX_LISTED} more (`--json` or `--detail FILE` "
              "lists every one)")
    c = plan.check
    if c.get("failure"):
        print(f"check: the twin stopped: {c['failure']}")
    print(f"check: the twin (dt {dt:g} s) under this plan follows λ* with RMS {c['rms_error']:.2e}, "
          f"max {c['max_error']:.2e} from t = {c['from_s']:g} s (the end of the lead-in); max "
          f"{c['max_error_all']:.2e} over the whole plan")


def add_commands(sub) -> None:
    from .plan import DEFAULT_ROW_PERIOD_S
    from .reference import DEFAULT_LEAD_IN_S, DEFAULT_TRANSITION_S
    p = sub.add_parser(
        "plan", help="the voltage plan (CSV t,U) that makes the twin follow a stretch target",
        description="Invert the model along a target stretch (a waveform spec in stretch units, "
                    "or csv:path= with t,lambda rows): integrate the branches' ξ_i along it, "
                    "solve eq. (1) for U², report per interval feasible / infeasible (U² < 0, "
                    "0 V held) / voltage_limited, write the voltage as `t,U` rows that simulate "
                    "and drive take as csv:path=, and check it by running the twin. Exit status "
                    "1 when some interval is not feasible (the plan is written anyway).")
    add_param_args(p)
    p.add_argument("--target", required=True, metavar="SPEC",
                   help="target stretch, e.g. sine:offset=3.1,amplitude=0.05,freq=1, "
                        "step:level=3.2,at=1,base=3 or csv:path=FILE (rows t,lambda)")
    p.add_argument("--duration", type=positive_float, required=True, metavar="S",
                   help="planned time in s, a whole number of row periods")
    p.add_argument("--out", required=True, metavar="FILE", help="voltage plan CSV (t,U)")
    p.add_argument("--row-period", type=positive_float, default=DEFAULT_ROW_PERIOD_S, metavar="S",
                   help=f"time between rows in s, a multiple of the twin's dt (default "
                        f"{DEFAULT_ROW_PERIOD_S:g})")
    p.add_argument("--lead-in", type=nonnegative_float, default=DEFAULT_LEAD_IN_S, metavar="S",
                   help=f"smooth start from the rest state into the target (default "
                        f"{DEFAULT_LEAD_IN_S:g} s)")
    p.add_argument("--transition", type=positive_float, default=DEFAULT_TRANSITION_S, metavar="S",
                   help=f"minimum-jerk transition time of steps, squares and corners (default "
                        f"{DEFAULT_TRANSITION_S:g} s)")
    p.add_argument("--u-max", type=positive_float, default=None, metavar="V",
                   help="the amplifier's largest voltage (default: no limit)")
    p.add_argument("--dt", type=positive_float, default=None, metavar="S",
                   help="the twin's step for the check (default: the preset's recommended step)")
    p.add_argument("--detail", default=None, metavar="FILE",
                   help="also write t, λ*, λ*', λ*'', U² needed, U, status and the twin's λ per row")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=_cmd_plan)
