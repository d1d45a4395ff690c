"""CLI wiring of ``dea-twin control`` (rclpy is imported only when the command runs)."""
from __future__ import annotations

__all__ = ["add_commands"]


def _cmd_control(args) -> int:
    try:
        from .control_node import run_controller
    except ImportError as exc:
        from ..cli_support import fail
        return fail("dea-twin control", f"cannot import rclpy ({exc}); install ros-jazzy-rclpy")
    return run_controller(args)


def add_commands(sub) -> None:
    from ..cli_support import add_param_args, positive_float, ros_args_option
    c = sub.add_parser(
        "control", help="closed-loop controller node: voltage_cmd for a stretch target",
        description="Run a ROS 2 node that makes an actuator (a twin or a rig) in its namespace "
                    "follow a stretch target: feedforward from the model inversion plus PI "
                    "feedback on the measured stretch (`state`, or the observer's `estimate`), "
                    "with anti-windup at 0 V and the voltage limit. Publishes voltage_cmd, "
                    "stretch_target, tracking_error and /diagnostics; stretch_cmd overrides the "
                    "target live. Parameters go after --ros-args; see msgs_doc/control.md.")
    add_param_args(c)
    c.add_argument("--target", required=True, metavar="SPEC",
                   help="target stretch (waveform grammar in stretch units), e.g. "
                        "sine:offset=3.1,amplitude=0.05,freq=1 or constant:value=3.1")
    c.add_argument("--duration", type=positive_float, default=None, metavar="S",
                   help="stop after S s of tracking and hold 0 V (default: until Ctrl-C)")
    ros_args_option(c)
    c.set_defaults(func=_cmd_control)
