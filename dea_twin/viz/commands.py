"""``dea-twin view BAG`` (the twin's Rerun views from a recorded bag) and
``dea-twin screenshot FILE.rrd`` (a PNG of a recording's views, rendered by Rerun's
web viewer in headless Chromium).

Registered through ``dea_twin.cli._COMMAND_MODULES``; rerun and mcap are imported
only when a command runs.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from ..cli_support import fail, make_parents

__all__ = ["add_commands"]

PROG = "dea-twin view"
SHOT_PROG = "dea-twin screenshot"


def _positive(what: str):
    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be a number, got {text!r}") from None
        if not (math.isfinite(v) and v > 0):
            raise argparse.ArgumentTypeError(f"{what} must be positive and finite, got {text!r}")
        return v
    return conv


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a port must be an integer, got {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"a port must be in 0..65535, got {v}")
    return v


def _at_least_2(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--max-points must be an integer, got {text!r}") from None
    if v < 2:
        raise argparse.ArgumentTypeError(f"--max-points must be at least 2, got {v}")
    return v


def _cmd_view(args) -> int:
    from .bagview import BagError, log_bag, read_bag, read_bank
    from .bank import actuator_paths, log_summary, view_layout
    from .cycles import PeriodEstimate
    from .sink import SinkOptions, open_recording
    from .writer import ViewWriter

    bag = Path(args.bag)
    save = args.save
    if not (save or args.serve or args.web or args.spawn or args.connect):
        save = str(bag.with_suffix(".rrd"))  # no sink named: save beside the bag
    if save and Path(save).resolve() == bag.resolve():
        return fail(PROG, f"`--save` {save!r} would overwrite the bag")
    if args.no_period and args.period is not None:
        return fail(PROG, "`--no-period` and `--period` exclude each other")
    if args.t_ref is not None and args.period is None:
        return fail(PROG, "`--t-ref` needs `--period`")
    if save:
        try:
            make_parents(save, "`--save`")
        except ValueError as exc:
            return fail(PROG, str(exc))
    t0 = time.perf_counter()
    try:
        if args.all_actuators:
            every = read_bank(bag, namespace=args.namespace, actuator=args.actuator)
            data = next((d for d in every if d.actuator == args.actuator), every[0])
        else:
            every = None
            data = read_bag(bag, namespace=args.namespace, actuator=args.actuator)
    except BagError as exc:
        return fail(PROG, str(exc))
    if every is not None and not data.actuators:
        return fail(PROG, f"`--all-actuators`: {str(bag)!r} holds a single twin, not a bank; "
                          "leave --all-actuators out")
    t_read = time.perf_counter() - t0
    for note in data.notes:
        print(f"{PROG}: warning: {note}", file=sys.stderr)
    if data.actuators and args.actuator is None:
        names = ", ".join(data.actuators[:8]) + (", …" if len(data.actuators) > 8 else "")
        print(f"{PROG}: a bank of {len(data.actuators)} actuators ({names}); showing the first, "
              f"{data.actuator!r} (choose one with --actuator NAME)", file=sys.stderr)
    if args.no_period:
        period = None
    elif args.period is not None:
        span = float(data.t_s[-1] - data.t_s[0]) if data.t_s.size > 1 else 0.0
        if span / args.period > 1e6:
            return fail(PROG, f"`--period` = {args.period:g} s gives {span / args.period:.3g} "
                              f"cycles over the {span:g} s of the bag; give the drive's period")
        period = PeriodEstimate(args.period, args.t_ref or 0.0)
    else:
        period = "auto"
    paths, summary_root, blueprint = view_layout(data, args.root,
                                                 all_actuators=every is not None)
    problems = []
    opened = open_recording(
        SinkOptions(save_path=save, spawn=args.spawn, serve=args.serve or args.web,
                    grpc_port=args.grpc_port, web=args.web, web_port=args.web_port,
                    connect_url=args.connect, open_browser=args.open_browser),
        app_id="dea_twin", recording_id=args.recording_id,
        blueprint=blueprint,
        report=lambda m: (problems.append(m), print(f"{PROG}: warning: {m}", file=sys.stderr)))
    if opened.rec is None:
        return fail(PROG, "no Rerun sink could be opened (see the warnings above)")
    writer = ViewWriter(opened.rec, paths)
    try:
        info = log_bag(writer, data, period=period, trail_s=args.trail,
                       max_points=args.max_points, frame_rate_hz=args.frame_rate)
        summary = log_summary(opened.rec, data, summary_root) if summary_root else None
        for other in every or ():
            if other is not data:
                log_bag(ViewWriter(opened.rec, actuator_paths(args.root, other.actuator)), other,
                        period=period, trail_s=args.trail, max_points=args.max_points,
                        frame_rate_hz=args.frame_rate)
        opened.rec.flush(timeout_sec=30.0)
    except Exception as exc:  # noqa: BLE001 - a Rerun error is reported, not a traceback
        return fail(PROG, f"logging to Rerun failed: {exc}", 1)
    wall = time.perf_counter() - t0
    per = info["period_s"]
    how = (f"period {per:.6g} s, {info['cycles']} cycle starts, {info['strobe_points']} stroboscopic points"
           if per else "no periodic drive found in the recorded input (no stroboscopic points; "
                       "give --period S)")
    print(f"{PROG}: {info['rows']} states from {data.topics['state']} "
          f"({'voltage ' + data.topics['voltage_cmd'] if data.topics['voltage_cmd'] else 'no voltage_cmd: U = 0'}"
          f", {info['diagnostics']} diagnostics), {info['frames']} frames, {how}; "
          f"read {t_read:.2f} s, total {wall:.2f} s ({info['rows'] / wall:,.0f} rows/s)",
          file=sys.stderr)
    if summary:
        extra = (f" (of {summary['actuators']}, with their min/mean/max)"
                 if summary["envelope"] else "")
        who = (f"all {len(data.actuators)} actuators under {actuator_paths(args.root, 'NAME').root}/ "
               f"(one tab each, {data.actuator!r} open)" if every else
               f"actuator {data.actuator!r} under {paths.root}/")
        print(f"{PROG}: {who}; the stretches of "
              f"{summary['series']} actuators{extra} under {summary_root}/stretch/",
              file=sys.stderr)
    for name in opened.sinks:
        print(f"{PROG}: -> {name}", file=sys.stderr)
    if save and any(s.startswith("file") for s in opened.sinks):
        print(f"{PROG}: open it with: rerun {save}", file=sys.stderr)
    if opened.grpc_url or opened.web_url:
        if opened.grpc_url:
            print(f"{PROG}: connect a viewer with: rerun --connect {opened.grpc_url}", file=sys.stderr)
        if opened.web_url:
            print(f"{PROG}: web viewer: {opened.web_url}", file=sys.stderr)
        print(f"{PROG}: serving; press Ctrl-C to stop", file=sys.stderr)
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            pass
    opened.rec.disconnect()
    return 0


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size must look like 1600x1000, got {text!r}") from None
    if not (100 <= w <= 8000 and 100 <= h <= 8000):
        raise argparse.ArgumentTypeError(f"--size must be within 100..8000 a side, got {text!r}")
    return w, h


def _cmd_screenshot(args) -> int:
    from .screenshot import ScreenshotError, screenshot

    rrd = Path(args.file)
    out = Path(args.output) if args.output else rrd.with_suffix(".png")
    if args.wait is not None and args.wait > args.max_wait:
        return fail(SHOT_PROG, f"`--wait` {args.wait:g} s exceeds `--max-wait` {args.max_wait:g} s")
    if rrd.suffix.lower() != ".rrd" and rrd.is_file():
        return fail(SHOT_PROG, f"`FILE` {str(rrd)!r} is not an .rrd recording "
                               "(make one with `dea-twin view BAG`)")
    w, h = args.size
    try:
        res = screenshot(rrd, out, width=w, height=h,
                         min_wait_s=args.wait if args.wait is not None else 8.0,
                         max_wait_s=args.max_wait, chromium=args.chromium, rerun=args.rerun,
                         report=(lambda m: print(f"{SHOT_PROG}: {m}", file=sys.stderr))
                         if args.verbose else None)
    except ScreenshotError as exc:
        return fail(SHOT_PROG, str(exc))
    how = "the views had settled" if res.stable else f"still changing at --max-wait {args.max_wait:g} s"
    print(f"{SHOT_PROG}: wrote {res.path} ({res.width}x{res.height}, after {res.waited_s:.0f} s; {how})",
          file=sys.stderr)
    return 0


def add_commands(sub) -> None:
    """Add ``view`` and ``screenshot`` to the ``dea-twin`` subparsers."""
    p = sub.add_parser(
        "view", help="Rerun views (time series, phase portrait, hysteresis, Poincaré) from a bag",
        description="Build the twin's Rerun views from a recorded MCAP bag: time series of U, λ, "
                    "dλ/dt, ξ1..ξ3 (and the stresses), the phase portrait (λ, dλ/dt) with a trail, "
                    "the (U, λ) hysteresis loop of the current and previous cycle, stroboscopic "
                    "points and diagnostics, on the sim_time timeline. With no sink option the "
                    "recording is saved beside the bag as BAG.rrd.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("bag", metavar="BAG", help="MCAP file with a `state` (or `NS/state`) JointState topic")
    g = p.add_argument_group("sinks (any combination)")
    g.add_argument("-o", "--save", metavar="OUT.rrd", default=None,
                   help="save the recording to this .rrd file (default BAG.rrd when no sink is given)")
    g.add_argument("--spawn", action="store_true", help="start a local Rerun viewer (needs a display)")
    g.add_argument("--serve", action="store_true",
                   help="serve gRPC on 127.0.0.1 and keep running until Ctrl-C")
    g.add_argument("--grpc-port", type=_port, default=9877, metavar="N",
                   help="port for --serve (0 picks a free one)")
    g.add_argument("--web", action="store_true",
                   help="also serve the web viewer on 127.0.0.1 (implies --serve)")
    g.add_argument("--web-port", type=_port, default=9090, metavar="N", help="port for --web")
    g.add_argument("--open-browser", action="store_true", help="open the web viewer in a browser")
    g.add_argument("--connect", metavar="URL", default=None,
                   help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    v = p.add_argument_group("views")
    v.add_argument("--namespace", metavar="NS", default=None,
                   help="which actuator when the bag has several NS/state topics")
    v.add_argument("--actuator", metavar="NAME", default=None,
                   help="which actuator of a bank bag gets the full views, under /NAME (default: "
                        "the first); all the bank's stretches are summarised under /bank")
    v.add_argument("--all-actuators", action="store_true",
                   help="for a bank bag, log every actuator's full views (one tab each, under "
                        "/NAME), the --actuator one open; costs about N times the time and file size")
    v.add_argument("--root", metavar="ENTITY", default=None,
                   help="entity root (default: the namespace, or /dea; for a bank, ROOT/NAME and "
                        "ROOT/bank instead of /NAME and /bank)")
    v.add_argument("--period", type=_positive("--period"), default=None, metavar="S",
                   help="excitation period in s (default: detected from the voltage)")
    v.add_argument("--t-ref", type=float, default=None, metavar="S",
                   help="a cycle start in s, with --period (default 0)")
    v.add_argument("--no-period", action="store_true",
                   help="do not assume a period; find cycle starts online as the live sink does")
    v.add_argument("--trail", type=_positive("--trail"), default=None, metavar="S",
                   help="phase-portrait trail length in simulated s (default: one period of the "
                        "drive, at least 2 s; 2 s without a period)")
    v.add_argument("--frame-rate", type=_positive("--frame-rate"), default=30.0, metavar="HZ",
                   help="2-D frames per simulated second (time series keep every row)")
    v.add_argument("--max-points", type=_at_least_2, default=500, metavar="N",
                   help="most points per drawn strip")
    v.add_argument("--recording-id", default=None, help="Rerun recording id (default: a new UUID)")
    p.set_defaults(func=_cmd_view)

    q = sub.add_parser(
        "screenshot", help="PNG of a recording's Rerun views (web viewer in headless Chromium)",
        description="Render the default blueprint of FILE.rrd in Rerun's web viewer (the `rerun` "
                    "binary of rerun-sdk) in headless Chromium with software rendering, and write "
                    "a PNG once the views have drawn: when two screenshots a few seconds apart "
                    "agree, after --wait and before --max-wait. Needs `chromium` (Debian: "
                    "apt-get install chromium); everything stays on 127.0.0.1.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    q.add_argument("file", metavar="FILE.rrd", help="the recording (e.g. from `dea-twin view BAG`)")
    q.add_argument("-o", "--output", metavar="OUT.png", default=None,
                   help="the PNG to write (default: FILE.png)")
    q.add_argument("--size", type=_size, default=(1600, 1000), metavar="WxH",
                   help="viewport in pixels")
    q.add_argument("--wait", type=_positive("--wait"), default=None, metavar="S",
                   help="wait at least this long (default 8 s)")
    q.add_argument("--max-wait", type=_positive("--max-wait"), default=120.0, metavar="S",
                   help="take the screenshot at the latest after this long")
    q.add_argument("--chromium", metavar="PATH", default=None,
                   help="the Chromium binary (default: chromium on PATH)")
    q.add_argument("--rerun", metavar="PATH", default=None,
                   help="the rerun viewer binary (default: on PATH or beside Python)")
    q.add_argument("-v", "--verbose", action="store_true", help="say what it is doing")
    q.set_defaults(func=_cmd_screenshot)
