"""What every ``dea-twin`` subcommand shares: exit codes, errors, progress, options, number types.

Command modules (``dea_twin/*/commands.py``) import from here, never from
:mod:`dea_twin.cli` (which only builds the parser from them). Errors in user input
end with exit status 2 and one line ``dea-twin CMD: error: MESSAGE``; a run that stops
on a model failure (Gent lock, non-finite state) ends with status 3.
"""
from __future__ import annotations

import argparse
import math
import sys
import time

from .jitcache import _isatty

__all__ = ["EXIT_OK", "EXIT_MISMATCH", "EXIT_USAGE", "EXIT_MODEL_FAILURE", "fail", "Progress",
           "add_param_args", "resolve_args", "finite_float", "positive_float",
           "nonnegative_float", "positive_int", "ros_args_option", "ros_argv", "make_parents",
           "make_folder"]

EXIT_OK = 0
EXIT_MISMATCH = 1        # replay found a difference; a run did not reach its goal
EXIT_USAGE = 2           # bad input: one line on stderr says what and how to fix it
EXIT_MODEL_FAILURE = 3   # the model failed (Gent lock, non-finite state)


def fail(prog: str, message: str, code: int = EXIT_USAGE) -> int:
    """Print ``PROG: error: MESSAGE`` (one line) on stderr and return the exit status."""
    text = " ".join(str(message).split("\n"))
    print(f"{prog}: error: {text}", file=sys.stderr)
    return code


class Progress:
    """A progress bar on stderr that appears only once a run has lasted `delay_s`.

    With `eta` (the default) it prints the time left, extrapolated from the fraction
    done: right for work of a known size (steps of a simulation). Work whose size is not
    known in advance (the iterations of a fit) passes ``eta=False`` and a `note` that says
    what is being done instead of a time it cannot back.

    On a terminal the bar is redrawn in place (carriage return), at most ten times a
    second; to a file or a pipe (a log) it writes whole lines, at most one every
    :attr:`LOG_INTERVAL_S`, and the full bar once.
    """

    #: Seconds between two lines written to a stream that is no terminal.
    LOG_INTERVAL_S = 10.0

    def __init__(self, label: str, *, delay_s: float = 1.0, stream=None, eta: bool = True) -> None:
        self.label = label
        self.delay_s = delay_s
        self.stream = stream if stream is not None else sys.stderr
        self.eta = eta
        self.t0 = time.perf_counter()
        self.shown = False
        self.last = 0.0
        self._width = 0
        self._full = False
        self.tty = _isatty(self.stream)

    def __call__(self, fraction: float, note: str | None = None) -> None:
        now = time.perf_counter()
        # at most ten lines a second; the first one at 100 % always (the bar ends full), not
        # every later one (a fit's refit and covariance report each model run at 100 %)
        first_full = fraction >= 1.0 and not self._full
        interval = 0.1 if self.tty else self.LOG_INTERVAL_S
        if now - self.t0 < self.delay_s or (
                self.shown and now - self.last < interval and not first_full):
            return
        self._full = self._full or fraction >= 1.0
        self.last = now
        self.shown = True
        width = 30
        filled = int(round(width * min(max(fraction, 0.0), 1.0)))
        elapsed = now - self.t0
        if self.eta:
            left = elapsed * (1 - fraction) / fraction if fraction > 0 else float("nan")
            tail = f"{100 * fraction:5.1f}%  {elapsed:5.1f} s elapsed, ~{left:4.1f} s left"
        else:
            tail = f"{note or f'{100 * fraction:.0f}%'}; {elapsed:.1f} s elapsed"
        text = f"{self.label} [{'#' * filled}{'.' * (width - filled)}] {tail} "
        if self.tty:
            self.stream.write("\r" + text.ljust(self._width))
            self._width = max(self._width, len(text))
        else:
            self.stream.write(text.rstrip() + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.shown and self.tty:
            self.stream.write("\n")
            self.stream.flush()


def make_parents(path, option: str) -> None:
    """Create the missing parent folders of the output file `path` (``mkdir -p``).

    The one rule of every command that writes a file: a missing folder on the way is
    created; one that cannot be (a file in the way, no permission) is a ValueError that
    names `option` and the reason.
    """
    import os
    parent = os.path.dirname(os.path.abspath(os.fspath(path)))
    try:
        os.makedirs(parent, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{option} {os.fspath(path)!r}: cannot create the folder {parent}: "
                         f"{exc.strerror or exc}") from None


def make_folder(path, option: str) -> None:
    """Create the output folder `path` and its missing parents (``mkdir -p``); ValueError
    naming `option` when it cannot be (a file of that name, no permission)."""
    import os
    try:
        os.makedirs(os.fspath(path), exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{option} {os.fspath(path)!r}: cannot create the folder: "
                         f"{exc.strerror or exc}") from None


def add_param_args(p: argparse.ArgumentParser) -> None:
    """``--preset NAME`` and ``--params FILE``, as every command that loads parameters has them."""
    p.add_argument("--preset", default=None,
                   help="parameter preset (default vhb4910; see `dea-twin presets`)")
    p.add_argument("--params", dest="params_file", default=None, metavar="FILE",
                   help="TOML/YAML parameter file; overrides --preset (or its own `base`)")


def resolve_args(args):
    """The :class:`~dea_twin.config.ResolvedParams` of ``--preset``/``--params``."""
    from .config import resolve
    return resolve(args.preset, args.params_file)


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def finite_float(text: str) -> float:
    """argparse type: any finite number."""
    v = _number(text)
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return v


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    v = _number(text)
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return v


def nonnegative_float(text: str) -> float:
    """argparse type: a finite number >= 0."""
    v = _number(text)
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return v


def positive_int(text: str) -> int:
    """argparse type: an integer > 0."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return v


def ros_args_option(p: argparse.ArgumentParser) -> None:
    """``--ros-args ...`` last on the line: everything after it goes to ROS untouched."""
    p.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=[],
                   metavar="ARG",
                   help="ROS arguments, last: --ros-args -r __ns:=/dea1 -p dt:=0.0001 ...")


def ros_argv(args) -> list[str]:
    """The ``--ros-args ...`` part of the command line, to hand to rclpy."""
    return ["--ros-args", *args.ros_args] if args.ros_args else []
