"""``dea-twin estimate BAG [--out DIR]``: the observer over a recorded bag (ROS-free)."""
from __future__ import annotations

import json

from ..cli_support import fail

__all__ = ["add_commands"]


def _cmd_estimate(args) -> int:
    from ..bag.reader import BagReadError
    from .offline import OfflineError, config_for, read_bag, run_observer, write_outputs
    prog = "dea-twin estimate"
    overrides = {"measurement_noise": args.measurement_noise}
    if args.estimate_params is not None:
        overrides["estimate_params"] = args.estimate_params
    for item in args.set or ():
        key, sep, val = item.partition("=")
        if not sep:
            return fail(prog, f"`--set` {item!r} must be KEY=VALUE (an observer setting)")
        try:
            overrides[key.strip()] = json.loads(val)
        except json.JSONDecodeError:
            overrides[key.strip()] = val
    from .filter import ObserverConfig, ObserverError
    try:
        ObserverConfig.from_mapping({k: v for k, v in overrides.items() if v is not None})
    except ObserverError as exc:
        return fail(prog, str(exc))
    try:
        bag = read_bag(args.bag, topic=args.topic)
        cfg = config_for(bag, overrides)
    except (BagReadError, OfflineError) as exc:
        return fail(prog, str(exc))
    res = run_observer(bag.meta, bag.applied, bag.measurements, cfg)
    out = args.out or "estimate_out"
    try:
        summary = write_outputs(out, bag, res, with_plot=not args.no_plot)
    except OSError as exc:
        return fail(prog, f"cannot write `--out` {out!r}: {exc.strerror or exc}")
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
        return 0
    c = summary["counts"]
    taken = c["accepted"] + c["recovered"] + c["reinitialized"]
    refused = {k: v for k, v in c.items() if v and k not in ("accepted",)}
    ev = {k: v for k, v in summary["events"].items() if v}
    print(f"estimate over {args.bag} ({bag.topic}): {summary['measurements']} measurements, "
          f"{taken} taken" + (f", {refused}" if refused else "") + (f", events {ev}" if ev else ""))
    nm = summary["nis_mean"]
    print(f"  mean NIS of the accepted {nm:.3f} (1 for a consistent filter); "
          f"mismatch status {summary['mismatch']}"
          if nm is not None else f"  mismatch status {summary['mismatch']}")
    fin = summary["final"]
    print("  final: " + ", ".join(f"{k} {v:.6g}" for k, v in fin.items()))
    for n in bag.notes:
        print(f"  note: {n}")
    print(f"  {summary['us_per_measurement']:.0f} µs per measurement; wrote "
          f"{', '.join(summary['files'])} to {out}")
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser(
        "estimate", help="run the state/parameter observer over a recorded bag",
        description="Run the observer (an extended Kalman filter on the KV-GM model) over a bag "
                    "holding the twin's applied inputs and a `measurement` topic, exactly as the "
                    "live node does, and write the estimate, its covariance, the innovations "
                    "and a plot.")
    p.add_argument("bag", metavar="BAG", help="the .mcap file")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output folder (default ./estimate_out)")
    p.add_argument("--topic", default=None,
                   help="measurement topic (default: the one JointState topic named measurement)")
    p.add_argument("--measurement-noise", type=float, default=None, metavar="SIGMA",
                   help="standard deviation of the measured stretch (default: as recorded, "
                        "else 1e-3)")
    p.add_argument("--estimate-params", default=None, metavar="A,B",
                   help="parameter scales to track, e.g. mu_alpha_scale,eta_beta_scale")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="any other observer setting (repeatable), e.g. --set nis_window=500")
    p.add_argument("--no-plot", action="store_true", help="skip estimate.png")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_cmd_estimate)
