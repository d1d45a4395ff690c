"""``dea-twin bag info|recover`` and ``dea-twin replay`` (ROS-free)."""
from __future__ import annotations

import json

__all__ = ["add_commands"]

from ..cli_support import EXIT_MISMATCH, fail as _fail, make_parents, nonnegative_float  # noqa: E402


def _cmd_info(args) -> int:
    from .reader import BagReadError, format_info, info_dict, scan
    prog = "dea-twin bag info"
    try:
        res = scan(args.bag)
    except BagReadError as exc:
        return _fail(prog, str(exc))
    d = info_dict(res)
    if args.json:
        print(json.dumps(d, indent=2))
    else:
        print(format_info(d))
    return 0


def _cmd_recover(args) -> int:
    from .reader import recover
    from .writer import BagWriteError
    prog = "dea-twin bag recover"
    try:
        make_parents(args.output, "`OUT`")
        res, n = recover(args.input, args.output)
    except ValueError as exc:   # BagReadError, or OUT's folder cannot be made
        return _fail(prog, str(exc))
    except BagWriteError as exc:
        return _fail(prog, f"`OUT`: {exc.strerror or exc}")
    except OSError as exc:
        return _fail(prog, f"cannot write `OUT` {args.output!r}: {exc.strerror or exc}")
    state = "complete already" if res.complete else f"incomplete ({res.error})"
    print(f"recovered {n} messages on {len(res.channels)} topics from {args.input} "
          f"({state}) into {args.output}")
    return 0


def _fmt_report(r: dict) -> str:
    lines = [f"replay of {r['bag']} against the {r['against']}: {r['messages_compared']} state "
             f"messages compared (steps {r['first_step']}..{r['last_step']}, dt {r['dt_s']!r} s, "
             f"{r['applied_inputs']} applied inputs)"]
    for n in r.get("notes", ()):
        lines.append(f"  note: {n}")
    if "actuators" in r:
        lines.append(f"  a bank of {r['n_actuators']} actuators, each replayed as a single twin "
                     "from its own parameters and applied inputs:")
        for name, a in r["actuators"].items():
            lines.append(f"  {name:>14s}: " + _fmt_actuator(a))
        if r["against"] == "reference" or not r["passed"]:
            lines.append(f"  worst actuator: {r['worst_actuator']}")
    if r["against"] == "twin":
        if r["bitwise_equal"]:
            lines.append("  every recorded state message is reproduced bit for bit")
        else:
            fm = r["first_mismatch"]
            lines.append(f"  MISMATCH: {r['mismatched_messages']} messages differ; first at step "
                         f"{fm['step']} (t = {fm['t_s']:.9g} s) in {fm['field']}: recorded "
                         f"{fm['recorded']!r}, replayed {fm['replayed']!r}")
            lines.append("  state (position, velocity[0]) bit-identical: "
                         f"{'yes' if r['state_bitwise_equal'] else 'no'}; max |diff| "
                         + ", ".join(f"{k} {v:.3e}" for k, v in r["max_abs_diff"].items()))
        for role, o in r.get("outputs", {}).items():
            if not o["bitwise_equal"]:
                lines.append(f"  MISMATCH on {role}: {o['mismatched_messages']} of "
                             f"{o['messages_compared']} messages differ, in "
                             f"{', '.join(o['mismatched_channels'])} (up to "
                             f"{o['max_ulps']:.3g} ulp); first at step "
                             f"{o['first_mismatch']['step']}")
        for failure in r.get("integrator_failures", ()):
            lines.append(f"  integrator stopped: {failure}")
    else:
        lines.append(f"  reference: {r['reference']}; tolerance {r['tolerance']:g} "
                     f"(dλ/dt: {r['rate_tolerance']:g} 1/s)")
        lines.append(f"  {'state':14s} {'max |error|':>12s}  {'at t (s)':>12s}  {'tolerance':>10s}")
        for name, v in r["states"].items():
            lines.append(f"  {name:14s} {v['max_abs_error']:12.3e}  {v['t_s']:12.6f}  "
                         f"{v['tolerance']:10.3g}{'' if v['passed'] else '  EXCEEDED'}")
    lines.append("  PASS" if r["passed"] else "  FAIL")
    return "\n".join(lines)


def _fmt_actuator(a: dict) -> str:
    if a["against"] == "twin":
        if not a["bitwise_equal"]:
            return f"MISMATCH in {a['mismatched_messages']} messages"
        bad = {role: o for role, o in a.get("outputs", {}).items() if not o["bitwise_equal"]}
        return "bit for bit" if not bad else "states bit for bit; " + "; ".join(
            f"{role} MISMATCH in {o['mismatched_messages']} messages "
            f"({', '.join(o['mismatched_channels'])})" for role, o in bad.items())
    return (f"max |error| {a['max_abs_error']:.3e} (dλ/dt {a['max_abs_error_rate']:.3e} 1/s)"
            + ("" if a["passed"] else "  EXCEEDED"))


def _cmd_replay(args) -> int:
    from .reader import BagReadError
    from .replay import ReplayError, replay
    prog = "dea-twin replay"
    try:
        rep = replay(args.bag, against=args.against, tolerance=args.tolerance,
                     rate_tolerance=args.rate_tolerance)
    except (BagReadError, ReplayError) as exc:
        return _fail(prog, str(exc))
    except ValueError as exc:
        return _fail(prog, str(exc))
    if args.json:
        print(json.dumps(rep, indent=2))
    else:
        print(_fmt_report(rep))
    return 0 if rep["passed"] else EXIT_MISMATCH


def add_commands(sub) -> None:
    """Register ``bag`` (info, recover) and ``replay``."""
    p = sub.add_parser("bag", help="inspect or repair an MCAP bag",
                       description="Inspect (info) or repair (recover) an MCAP bag written by "
                                   "the twin or any ROS 2 MCAP writer.")
    bsub = p.add_subparsers(dest="bag_command", metavar="ACTION")
    bsub.required = True
    q = bsub.add_parser("info", help="topics, types, counts, duration and run parameters",
                        description="Summarise a bag like `ros2 bag info`: topics, types, "
                                    "message counts, duration, and the twin's run metadata. "
                                    "Works on truncated files (reads up to the last chunk).")
    q.add_argument("bag", metavar="BAG", help="the .mcap file")
    q.add_argument("--json", action="store_true", help="machine-readable output")
    q.set_defaults(func=_cmd_info)
    q = bsub.add_parser("recover", help="rewrite a truncated bag into a complete one",
                        description="Read IN up to its last complete chunk (after a kill, "
                                    "crash or full disk) and write every message and metadata "
                                    "record into a complete, indexed OUT.")
    q.add_argument("input", metavar="IN")
    q.add_argument("output", metavar="OUT")
    q.set_defaults(func=_cmd_recover)

    r = sub.add_parser("replay", help="re-run a recorded twin and compare with the bag",
                       description="Rebuild the per-step voltages from the applied-input "
                                   "channel and re-run the model: against the twin every "
                                   "recorded state must be reproduced bit for bit; against "
                                   "the scipy reference the largest error per state must stay "
                                   "within --tolerance. Exit status 1 on a mismatch.")
    r.add_argument("bag", metavar="BAG", help="the .mcap file")
    r.add_argument("--against", choices=("twin", "reference"), default="twin",
                   help="twin (bit for bit, default) or reference (scipy DOP853)")
    r.add_argument("--tolerance", type=nonnegative_float, default=1e-6, metavar="X",
                   help="largest absolute error of the stretches λ, ξ1..3 allowed against the "
                        "reference (default 1e-6)")
    r.add_argument("--rate-tolerance", type=nonnegative_float, default=None, metavar="Y",
                   help="largest absolute error of dλ/dt in 1/s (default X/dt: the same bound "
                        "on the change of λ over one step)")
    r.add_argument("--json", action="store_true", help="machine-readable report")
    r.set_defaults(func=_cmd_replay)
