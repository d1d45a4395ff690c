"""CLI subcommands of the ROS layer: ``node``, ``drive`` and ``demo``.

Only argparse wiring lives here; rclpy is imported inside the command functions,
so ``dea-twin --help`` and the offline commands stay fast.
"""
from __future__ import annotations

import sys

__all__ = ["add_commands"]


from ..cli_support import (fail as _fail, finite_float, positive_float, positive_int,  # noqa: E402
                           ros_args_option, ros_argv)


def _cmd_node(args) -> int:
    try:
        from .process import main
    except ImportError as exc:
        return _fail("dea-twin node", f"cannot import rclpy ({exc}); install ros-jazzy-rclpy")
    return main(["dea-twin-node", *ros_argv(args)])


def _cmd_drive(args) -> int:
    prog = "dea-twin drive"
    from ..signals import parse_waveform
    specs = args.waveform
    names = [n.strip() for n in args.actuators.split(",")] if args.actuators else []
    try:
        if not names and len(specs) > 1:
            raise ValueError("several `--waveform`s need `--actuators NAME,NAME,...`")
        if not names and args.phase_step:
            raise ValueError("`--phase-step` needs `--actuators NAME,NAME,...`")
        if any(not n for n in names):
            raise ValueError(f"`--actuators` {args.actuators!r} has an empty name")
        waves = [parse_waveform(sp) for sp in specs]
        from .driver import bank_waveforms
        bank = bank_waveforms(waves, len(names), args.phase_step) if names else None
    except ValueError as exc:
        return _fail(prog, str(exc))
    wave = waves[0]
    from .driver import WaveformDriver
    from .session import start_ros
    stop, finish = start_ros(["dea-twin-drive", *ros_argv(args)])
    node = None
    try:
        node = WaveformDriver(wave, rate_hz=args.rate, reliability=args.reliability, bank=bank)
        print(f"{prog}: waiting for a subscriber on {node.pub.topic_name}", file=sys.stderr, flush=True)
        what = (f"{len(names)} waveforms ({', '.join(names)})" if names else wave.spec)
        node.on_matched = lambda: print(f"{prog}: subscriber matched, sending {what} at "
                                        f"{args.rate:g} Hz", file=sys.stderr, flush=True)
        res = node.run(args.duration, stop)
        if res.matched:
            print(f"{prog}: sent {res.samples} samples of {what} at {args.rate:g} Hz over "
                  f"{res.duration_s:.3f} s (latest sample {1e3 * res.late_max_s:.2f} ms late)",
                  file=sys.stderr)
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        finish()


def _cmd_demo(args) -> int:
    prog = "dea-twin demo"
    from .demo import run_demo
    try:
        if args.observe:
            if args.actuators:
                raise ValueError("`--observe` runs the single twin; leave out `--actuators`")
            from .observe_demo import run_observe_demo
            return run_observe_demo(duration_s=args.duration or 20.0, waveform_spec=args.waveform,
                                    out_dir=args.out, preset=args.preset,
                                    params_file=args.params_file, drive_rate_hz=args.rate,
                                    measurement_rate_hz=args.measurement_rate,
                                    drift_at_s=args.drift_at, estimate_params=tuple(
                                        s for s in (args.estimate_params or "").replace(",", " ").split()
                                        if s != "none"),
                                    self_sensing=args.self_sensing)
        if args.duration is None:
            args.duration = 60.0
        if args.actuators:
            from .bank_demo import run_bank_demo
            return run_bank_demo(n_actuators=args.actuators, duration_s=args.duration,
                                 waveform_spec=args.waveform, out_dir=args.out, preset=args.preset,
                                 params_file=args.params_file, drive_rate_hz=args.rate)
        return run_demo(duration_s=args.duration, waveform_spec=args.waveform, out_dir=args.out,
                        preset=args.preset, params_file=args.params_file, drive_rate_hz=args.rate)
    except ValueError as exc:
        return _fail(prog, str(exc))
    except OSError as exc:
        return _fail(prog, f"cannot write the output folder: {exc}")
    except RuntimeError as exc:
        return _fail(prog, str(exc), 1)


def add_commands(sub) -> None:
    from ..signals import DEFAULT_WAVEFORM
    p = sub.add_parser("node", help="run the twin as a ROS 2 node (real time)",
                       description="Run the DEA twin as a managed ROS 2 node that activates itself: "
                                   "voltage_cmd (std_msgs/Float64, V) in, state "
                                   "(sensor_msgs/JointState) and /diagnostics out. Parameters, "
                                   "remappings and namespaces go after --ros-args; see msgs_doc/node.md.")
    ros_args_option(p)
    p.set_defaults(func=_cmd_node)

    d = sub.add_parser("drive", help="publish a voltage waveform on voltage_cmd",
                       description="Publish U(t) of a waveform spec on voltage_cmd as its own node. "
                                   "t = 0 is the first sample, sent once a subscriber is matched.")
    d.add_argument("--waveform", required=True, metavar="SPEC", action="append",
                   help=f"KIND:key=value,... as for simulate (e.g. {DEFAULT_WAVEFORM}); with "
                        "--actuators one for all or one per actuator (repeat the option)")
    d.add_argument("--actuators", default=None, metavar="A,B,...",
                   help="drive a bank: publish the voltages of these actuators, in the bank's "
                        "order, together on `commands` (std_msgs/Float64MultiArray)")
    d.add_argument("--phase-step", type=finite_float, default=0.0, metavar="DEG",
                   help="with one periodic waveform for all actuators: actuator i runs it "
                        "i·DEG of a period later (a travelling wave across the bank)")
    d.add_argument("--rate", type=positive_float, default=500.0, metavar="HZ",
                   help="samples per second (default 500)")
    d.add_argument("--duration", type=positive_float, default=None, metavar="S",
                   help="seconds to drive (default: until Ctrl-C)")
    d.add_argument("--reliability", choices=("reliable", "best_effort"), default="reliable",
                   help="publisher QoS reliability (default reliable; the twin accepts both)")
    ros_args_option(d)
    d.set_defaults(func=_cmd_drive)

    m = sub.add_parser("demo", help="run the twin and a driver, record the states, print a summary",
                       description="Start the twin (from rest) and a driver (the paper's 0.1 Hz sine "
                                   "by default) in one process, record the received states into a "
                                   "folder and print amplitude, phase lag and real-time figures.")
    m.add_argument("--duration", type=positive_float, default=None, metavar="S",
                   help="seconds (default 60; 20 with --observe)")
    m.add_argument("--waveform", default=None, metavar="SPEC",
                   help=f"voltage waveform (default {DEFAULT_WAVEFORM}; with --observe "
                        "sine:offset=2000,amplitude=1000,freq=0.5)")
    m.add_argument("--out", default=None, metavar="DIR",
                   help="output folder (default: a new dea_demo_<time> folder here)")
    m.add_argument("--preset", default=None, help="parameter preset (default vhb4910)")
    m.add_argument("--params", dest="params_file", default=None, metavar="FILE",
                   help="TOML/YAML parameter file")
    m.add_argument("--rate", type=positive_float, default=500.0, metavar="HZ",
                   help="driver rate (default 500)")
    m.add_argument("--actuators", type=positive_int, default=0, metavar="N",
                   help="run a bank of N actuators (a0..aN-1) with the waveform travelling "
                        "across them on `commands` (actuator i 360/N·i degrees later)")
    m.add_argument("--observe", action="store_true",
                   help="run the observer (estimator:=true) against a plant twin with a hidden "
                        "drift (mu_alpha_scale 1 -> 0.8 at --drift-at) measured by a noisy sensor "
                        "on `measurement`; prints the tracking errors and when the mismatch "
                        "status turned on, and writes Rerun views (observe.rrd)")
    m.add_argument("--self-sensing", action="store_true",
                   help="with --observe: measure the plant's capacitance C(λ) (0.1 %% noise) "
                        "instead of its stretch (entry `capacitance` of `measurement`)")
    m.add_argument("--measurement-rate", type=positive_float, default=200.0, metavar="HZ",
                   help="with --observe: sensor rate (default 200)")
    m.add_argument("--drift-at", type=finite_float, default=None, metavar="S",
                   help="with --observe: when the plant's drift begins (default: half the duration)")
    m.add_argument("--estimate-params", default="mu_alpha_scale", metavar="A,B",
                   help="with --observe: parameter scales the observer tracks (default "
                        "mu_alpha_scale; 'none': the states only, and the mismatch stays on)")
    m.set_defaults(func=_cmd_demo)
