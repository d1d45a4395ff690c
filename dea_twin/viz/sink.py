"""The live Rerun sink: a non-blocking feed for the node, a worker thread that logs.

The producer (the node's publishing path) calls :meth:`RerunSink.feed_sample`,
:meth:`RerunSink.feed_samples` or :meth:`RerunSink.feed_diagnostics`. Those only
copy the values into a bounded queue under a lock held for an append; when the
queue is full the oldest entry goes and is counted in :attr:`RerunSink.dropped`.
A worker thread wakes at most `rate_hz` times a second, drains the queue and
makes every Rerun call (time series in columns, one 2-D frame per wake-up), so
the producer never waits on Rerun, a viewer or a disk.

Problems (no display, no viewer binary, a port in use, an unwritable file, an
error inside Rerun) are reported once each through the ``dea_twin.viz`` logger
(or the `report` callable) and recorded in :attr:`RerunSink.problems`; the sink
carries on with whatever sinks did open, and never raises into the producer.
"""
from __future__ import annotations

import atexit
import logging
import math
import os
import shutil
import socket
import sys
import threading
import time
import uuid
import weakref
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping
from urllib.parse import quote

import numpy as np

from ..runtime.layout import output_topics
from .cycles import PeriodEstimate, ViewState
from .blueprint import EntityPaths, default_blueprint
from .writer import Diagnostic, ViewWriter

__all__ = ["SinkOptions", "RerunSink", "open_recording", "OpenedRecording", "viewer_problem"]

log = logging.getLogger("dea_twin.viz")

#: Default ports: a spawned viewer listens on 9876 (Rerun's default); our own
#: gRPC server uses 9877 so that both can run at once; the web viewer 9090.
SPAWN_PORT = 9876
GRPC_PORT = 9877
WEB_PORT = 9090


@dataclass
class SinkOptions:
    """Where the Rerun data goes; any combination, including none.

    Attributes
    ----------
    save_path : str or Path, optional
        Write an ``.rrd`` file here.
    spawn : bool
        Start a local viewer (needs a display and the ``rerun`` binary) and stream to it.
    spawn_port : int
        Port of the spawned viewer (an already running viewer on it is reused).
    serve : bool
        Serve gRPC on 127.0.0.1:`grpc_port`; connect with ``rerun --connect URL``.
    grpc_port : int
        0 picks a free port.
    web : bool
        Also serve the web viewer on 127.0.0.1:`web_port`, connected to the gRPC server
        (implies `serve`).
    web_port : int
    connect_url : str, optional
        Stream to a viewer or server that is already running (``rerun+http://…/proxy``).
    open_browser : bool
        Open the web viewer in a browser.
    viewer_executable : str, optional
        The viewer binary to spawn (default: ``rerun`` on PATH or beside the interpreter).
    """

    save_path: str | os.PathLike | None = None
    spawn: bool = False
    spawn_port: int = SPAWN_PORT
    serve: bool = False
    grpc_port: int = GRPC_PORT
    web: bool = False
    web_port: int = WEB_PORT
    connect_url: str | None = None
    open_browser: bool = False
    viewer_executable: str | None = None

    def any(self) -> bool:
        return bool(self.save_path or self.spawn or self.serve or self.web or self.connect_url)


@dataclass
class OpenedRecording:
    """The result of :func:`open_recording`.

    Attributes
    ----------
    rec : rerun.RecordingStream or None
        ``None`` when no sink could be opened (nothing should be logged then).
    sinks : list of str
        What is attached, in words (e.g. ``"file out.rrd"``, ``"grpc rerun+http://…"``).
    grpc_url : str or None
        URL of our gRPC server, for ``rerun --connect``.
    web_url : str or None
    problems : list of str
    """

    rec: object | None
    sinks: list[str]
    grpc_url: str | None
    web_url: str | None
    problems: list[str]


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _port_listening(port: int, timeout_s: float = 0.5) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=timeout_s):
            return True
    except OSError:
        return False


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _check_port(name: str, port) -> str | None:
    if not isinstance(port, int) or isinstance(port, bool) or not 0 <= port <= 65535:
        return f"`{name}` must be an integer port in 0..65535, got {port!r}"
    return None


def viewer_problem(executable: str | None = None) -> tuple[str | None, str | None]:
    """Why a local viewer cannot be spawned here, or ``None``; and the binary found.

    Checks for the ``rerun`` binary (on PATH, beside the Python interpreter, or
    `executable`) and, on Linux, for a display (``DISPLAY`` / ``WAYLAND_DISPLAY``).
    Without this check Rerun would block for several seconds and then fail.
    """
    if executable is not None:
        exe = executable if os.access(executable, os.X_OK) and os.path.isfile(executable) else None
        if exe is None:
            return f"the viewer binary {executable!r} does not exist or is not executable", None
    else:
        exe = shutil.which("rerun")
        if exe is None:
            beside = Path(sys.executable).with_name("rerun")
            exe = str(beside) if beside.is_file() and os.access(beside, os.X_OK) else None
        if exe is None:
            return ("no Rerun viewer binary (`rerun`) on PATH or beside the Python interpreter; "
                    "install rerun-sdk in this environment, or use --save/--serve"), None
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                 or os.environ.get("WAYLAND_DISPLAY")
                                                 or os.environ.get("WAYLAND_SOCKET")):
        return ("no display (DISPLAY and WAYLAND_DISPLAY are unset), so no local viewer; "
                "use --save FILE.rrd or --serve and open it elsewhere"), exe
    return None, exe


def open_recording(options: SinkOptions, *, app_id: str = "dea_twin", recording_id: str | None = None,
                   blueprint=None, report: Callable[[str], None] | None = None) -> OpenedRecording:
    """Create a recording stream (never the global one) and attach the chosen sinks.

    Each sink that cannot be opened is reported through `report` (default: a
    warning on the ``dea_twin.viz`` logger) and left out; the others still open.

    Parameters
    ----------
    options : SinkOptions
    app_id, recording_id : str
        Rerun application and recording ids (the recording id defaults to a fresh UUID).
    blueprint : rerun.blueprint.Blueprint, optional
        Sent as the default blueprint to every sink.
    report : callable, optional
        Called with one message per problem.

    Returns
    -------
    OpenedRecording
    """
    import rerun as rr

    report = report or log.warning
    problems: list[str] = []

    def problem(msg: str) -> None:
        problems.append(msg)
        report(msg)

    rec = rr.RecordingStream(app_id, recording_id=recording_id or str(uuid.uuid4()))
    sinks, names = [], []
    grpc_url = web_url = None
    if options.save_path:
        path = Path(options.save_path)
        if not path.parent.is_dir():
            problem(f"cannot save to {str(path)!r}: folder {str(path.parent)!r} does not exist")
        else:
            sinks.append(rr.FileSink(str(path)))
            names.append(f"file {path}")
    if options.serve or options.web:
        bad = _check_port("grpc_port", options.grpc_port)
        port = options.grpc_port if not bad else None
        if bad:
            problem(bad)
        elif port == 0:
            port = _free_port()
        elif not _port_free(port):
            problem(f"cannot serve gRPC on 127.0.0.1:{port}: the port is in use; choose another "
                    f"with --grpc-port (0 picks a free one)")
            port = None
        if port is not None:
            sinks.append(rr.GrpcServerSink(bind_ip="127.0.0.1", port=port))
            grpc_url = f"rerun+http://127.0.0.1:{port}/proxy"
            names.append(f"grpc server {grpc_url}")
    if options.spawn:
        why, exe = viewer_problem(options.viewer_executable)
        bad = _check_port("spawn_port", options.spawn_port)
        if why or bad:
            problem(f"cannot spawn a viewer: {why or bad}")
        else:
            port = options.spawn_port
            try:
                rr.spawn(port=port, connect=False, executable_path=exe, recording=rec)
            except Exception as exc:  # noqa: BLE001 - Rerun raises RuntimeError and others
                problem(f"cannot spawn a viewer: {exc}")
            else:
                if _port_listening(port):
                    url = f"rerun+http://127.0.0.1:{port}/proxy"
                    sinks.append(rr.GrpcSink(url))
                    names.append(f"viewer {url}")
                else:
                    problem(f"the spawned viewer is not listening on 127.0.0.1:{port} "
                            "(it may have failed to open a window)")
    if options.connect_url:
        url = str(options.connect_url)
        if not url.startswith(("rerun://", "rerun+http://", "rerun+https://")):
            problem(f"`connect_url` must look like rerun+http://HOST:PORT/proxy, got {url!r}")
        else:
            sinks.append(rr.GrpcSink(url))
            names.append(f"viewer {url}")
    if not sinks:
        if options.any():
            problem("no Rerun sink could be opened; the Rerun views are off")
        return OpenedRecording(None, [], None, None, problems)
    try:
        rec.set_sinks(*sinks, default_blueprint=blueprint)
    except Exception as exc:  # noqa: BLE001
        problem(f"cannot attach the Rerun sinks: {exc}")
        return OpenedRecording(None, [], None, None, problems)
    if options.web and grpc_url is not None:
        bad = _check_port("web_port", options.web_port)
        if bad:
            problem(bad)
        elif options.web_port != 0 and not _port_free(options.web_port):
            problem(f"cannot serve the web viewer on port {options.web_port}: it is in use")
        else:
            wport = options.web_port or _free_port()
            try:
                rr.serve_web_viewer(web_port=wport, open_browser=options.open_browser, connect_to=grpc_url)
                web_url = f"http://127.0.0.1:{wport}/?url={quote(grpc_url, safe='')}"
                names.append(f"web viewer {web_url}")
            except Exception as exc:  # noqa: BLE001
                problem(f"cannot serve the web viewer: {exc}")
    return OpenedRecording(rec, names, grpc_url, web_url, problems)


def _as_float_list(v, n: int, what: str) -> list[float] | None:
    if v is None:
        return None
    out = [float(x) for x in v]
    if len(out) != n:
        raise ValueError(f"`{what}` needs {n} values, got {len(out)}")
    return out


class RerunSink:
    """Live Rerun views of one actuator, fed without blocking.

    Parameters
    ----------
    options : SinkOptions, optional
        Where to send the data (keyword arguments of :class:`SinkOptions` may be
        given directly instead, e.g. ``RerunSink(save_path="run.rrd")``).
    root : str
        Entity root, e.g. the node's namespace (default ``/dea``).
    period_s : float, optional
        Excitation period, if known (e.g. ``Waveform.period_s``); cycles then start at
        ``t_ref_s + k·period_s``. Without it, cycles are found from the voltage.
    t_ref_s : float
        A cycle start when `period_s` is given (default 0, the start of the drive).
    rate_hz : float
        Most worker wake-ups (Rerun batches, 2-D frames) per second of wall time.
    trail_s : float, optional
        Length of the phase-portrait trail in simulated seconds (default: 2 s, and one
        period of the drive once that is known and longer, so the trail closes).
    max_points : int
        Most points per strip drawn.
    queue_size : int
        Most queued feed calls; beyond that the oldest are dropped and counted.
    app_id, recording_id : str
        Rerun ids.
    blueprint : bool
        Send the default blueprint.
    report : callable, optional
        Called once per problem with a message (default: logger ``dea_twin.viz``).
    start : bool
        Start the worker now (default). With ``False``, call :meth:`start` later.
    """

    def __init__(self, options: SinkOptions | None = None, *, root: str = "/dea",
                 period_s: float | None = None, t_ref_s: float = 0.0, rate_hz: float = 20.0,
                 trail_s: float | None = None, max_points: int = 500, queue_size: int = 65536,
                 app_id: str = "dea_twin", recording_id: str | None = None, blueprint: bool = True,
                 report: Callable[[str], None] | None = None, start: bool = True,
                 **sink_kwargs) -> None:
        if options is None:
            options = SinkOptions(**sink_kwargs)
        elif sink_kwargs:
            raise TypeError(f"give `options` or sink keywords, not both: {sorted(sink_kwargs)}")
        if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"`rate_hz` must be positive and finite, got {rate_hz!r}")
        if not (isinstance(queue_size, int) and queue_size >= 1):
            raise ValueError(f"`queue_size` must be a positive integer, got {queue_size!r}")
        self.options = options
        self.paths = EntityPaths(root)
        self.period = None if period_s is None else PeriodEstimate(float(period_s), float(t_ref_s))
        self._follow = trail_s is None
        self.views = self._new_views(2.0 if trail_s is None else trail_s, max_points)
        self.rate_hz = float(rate_hz)
        self.app_id, self.recording_id = app_id, recording_id or str(uuid.uuid4())
        self._blueprint = blueprint
        self._report = report or log.warning
        self._lock = threading.Lock()
        self._samples: deque = deque(maxlen=queue_size)
        self._diags: deque = deque(maxlen=1024)
        self.dropped = 0  # samples lost to a full queue
        self.fed = 0  # samples accepted
        self.logged = 0  # samples handed to Rerun
        self.batches = 0
        self.problems: list[str] = []
        self._reported: set[str] = set()
        self._wake = threading.Event()
        self._stop = False
        self._flush_gen = 0
        self._done_gen = 0
        self._cond = threading.Condition()
        self.ready = threading.Event()  # set once the sinks are open (or failed to)
        self.opened: OpenedRecording | None = None
        self._writer: ViewWriter | None = None
        self._thread: threading.Thread | None = None
        self._new_period: tuple | None = None
        self._closed = False
        if start:
            self.start()

    def _new_views(self, trail_s: float, max_points: int) -> ViewState:
        return ViewState(self.period, trail_s=trail_s, max_points=max_points,
                         trail_follows_period=self._follow)

    # -- producer side: cheap, never blocks on Rerun, never raises for bad values --------------
    def feed_sample(self, t_s: float, u_V: float, y, dy=None, stresses=None, *,
                    outputs=None) -> bool:
        """Queue one sample; returns ``False`` if it was not taken (closed, or not finite time).

        Parameters
        ----------
        t_s : float
            Simulated time (s).
        u_V : float
            Applied voltage (V).
        y : sequence of float, length 5
            [λ, dλ/dt, ξ1, ξ2, ξ3].
        dy : sequence of float, optional
            dy/dt; accepted for the node's sample contract, not drawn.
        stresses : sequence of float, length 4, optional
            [electrostatic, branch 1, branch 2, branch 3] (Pa).
        outputs : sequence of float, optional
            Values of the output-topic channels (``Sample.outputs``), drawn as
            ``ROOT/series/<name>``.
        """
        if self._closed:
            return False
        # copy only (the caller may reuse its arrays); the worker checks the values
        try:
            item = (t_s, u_V, y.tolist() if type(y) is np.ndarray else list(y),
                    None if stresses is None else
                    (stresses.tolist() if type(stresses) is np.ndarray else list(stresses)),
                    None if outputs is None else [float(v) for v in outputs])
        except TypeError as exc:
            self._problem(f"a sample was ignored: {exc}")
            return False
        with self._lock:
            if len(self._samples) == self._samples.maxlen:
                self.dropped += 1
            self._samples.append(item)
            self.fed += 1
        return True

    def feed_samples(self, t_s, u_V, y, dy=None, stresses=None) -> bool:
        """Queue a block of samples: `t_s`, `u_V` shape (n,), `y` (n, 5), `stresses` (n, 4) or None."""
        if self._closed:
            return False
        try:
            t = np.array(t_s, dtype=float, ndmin=1)
            item = (t, np.array(u_V, dtype=float, ndmin=1).reshape(t.size),
                    np.array(y, dtype=float).reshape(t.size, 5),
                    None if stresses is None else np.array(stresses, dtype=float).reshape(t.size, 4))
        except (TypeError, ValueError) as exc:
            self._problem(f"a block of samples was ignored: {exc}")
            return False
        with self._lock:
            if len(self._samples) == self._samples.maxlen:
                old = self._samples[0]
                self.dropped += old[0].size if isinstance(old[0], np.ndarray) else 1
            self._samples.append(item)
            self.fed += t.size
        return True

    def feed_diagnostics(self, t_s: float, level: int, message: str = "", *,
                         real_time_factor: float | None = None,
                         values: Mapping[str, object] | None = None) -> bool:
        """Queue a diagnostics report (level 0 OK, 1 WARN, 2 ERROR, 3 STALE)."""
        if self._closed:
            return False
        try:
            d = Diagnostic(float(t_s), int(level), str(message),
                           None if real_time_factor is None else float(real_time_factor),
                           {str(k): str(v) for k, v in (values or {}).items()})
        except (TypeError, ValueError) as exc:
            self._problem(f"a diagnostics report was ignored: {exc}")
            return False
        with self._lock:
            self._diags.append(d)
        return True

    def feed_event(self, t_s: float, text: str, level: str = "INFO") -> bool:
        """Queue a line for the diagnostics text log (e.g. ``"reset at step 1200"``)."""
        if self._closed:
            return False
        try:
            item = (float(t_s), str(text), str(level))
        except (TypeError, ValueError) as exc:
            self._problem(f"an event was ignored: {exc}")
            return False
        with self._lock:
            self._diags.append(item)
        return True

    def set_period(self, period_s: float | None, t_ref_s: float = 0.0) -> None:
        """Change the excitation period (``None``: detect it); takes effect for new samples.

        The cycle tracking starts afresh, so the views lose the partial cycle.
        """
        period = None if period_s is None else PeriodEstimate(float(period_s), float(t_ref_s))
        with self._lock:
            self._new_period = (period,)

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self) -> None:
        """Start the worker thread (opens the sinks in it, so a slow viewer start does not block)."""
        if self._thread is None and not self._closed:
            self._thread = threading.Thread(target=self._run, name="dea_twin-rerun", daemon=True)
            self._thread.start()
            # a sink left open at exit still gets flushed (the thread is a daemon)
            ref = weakref.ref(self)
            atexit.register(lambda: ref() is not None and ref().close(timeout_s=5.0))

    def wait_ready(self, timeout_s: float | None = None) -> bool:
        """Wait until the sinks are open (or failed); ``True`` if at least one opened."""
        self.ready.wait(timeout_s)
        return self.opened is not None and self.opened.rec is not None

    def flush(self, timeout_s: float = 10.0) -> bool:
        """Log everything queued so far and flush Rerun; ``False`` on timeout."""
        if self._thread is None or not self._thread.is_alive():
            return False
        with self._cond:
            self._flush_gen += 1
            gen = self._flush_gen
            self._wake.set()
            return self._cond.wait_for(lambda: self._done_gen >= gen or not self._thread.is_alive(),
                                       timeout_s)

    def close(self, timeout_s: float = 10.0) -> None:
        """Log what is queued, flush, detach the sinks and stop the worker (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._stop = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                self._problem(f"the Rerun worker did not stop within {timeout_s} s")

    def __enter__(self) -> "RerunSink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def active(self) -> bool:
        """Whether data goes anywhere (``False`` until the sinks are open, or when none opened)."""
        return self._writer is not None

    # -- worker ---------------------------------------------------------------------------------
    def _problem(self, msg: str) -> None:
        key = msg.split(":")[0]
        if key in self._reported:
            return
        self._reported.add(key)
        self.problems.append(msg)
        try:
            self._report(msg)
        except Exception:  # noqa: BLE001 - a broken reporter must not stop the sink
            pass

    def _run(self) -> None:
        try:
            self.opened = open_recording(
                self.options, app_id=self.app_id, recording_id=self.recording_id,
                blueprint=default_blueprint(self.paths) if self._blueprint else None,
                report=self._problem)
            if self.opened.rec is not None:
                self._writer = ViewWriter(self.opened.rec, self.paths, cooperative=True)
                self._writer.log_styles()
        except Exception as exc:  # noqa: BLE001
            self._problem(f"the Rerun views are off: {exc}")
            self._writer = None
        finally:
            self.ready.set()
        period = 1.0 / self.rate_hz
        while True:
            t0 = time.monotonic()
            stop = self._stop
            with self._cond:
                gen = self._flush_gen
            self._tick(flush=stop or gen > self._done_gen)
            with self._cond:
                self._done_gen = gen
                self._cond.notify_all()
            if stop:
                break
            self._wake.wait(max(0.0, period - (time.monotonic() - t0)))
            self._wake.clear()
        if self._writer is not None:
            try:
                self.opened.rec.flush(timeout_sec=5.0)
                self.opened.rec.disconnect()
            except Exception as exc:  # noqa: BLE001
                self._problem(f"flushing the Rerun sinks failed: {exc}")
        with self._cond:
            self._done_gen = self._flush_gen
            self._cond.notify_all()

    def _drain(self):
        with self._lock:
            samples, self._samples = self._samples, deque(maxlen=self._samples.maxlen)
            diags, self._diags = self._diags, deque(maxlen=self._diags.maxlen)
            new_period, self._new_period = self._new_period, None
        return samples, diags, new_period

    def _tick(self, flush: bool) -> None:
        samples, diags, new_period = self._drain()
        if new_period is not None:
            self.period = new_period[0]
            self.views = self._new_views(self.views.trail_s, self.views.max_points)
            if self._writer is not None:
                self._writer.reset_cycles()
        if self._writer is None:
            return
        try:
            self._log(samples, diags)
            if flush:
                self.opened.rec.flush(timeout_sec=5.0)
        except Exception as exc:  # noqa: BLE001 - Rerun errors must not reach the producer
            self._problem(f"Rerun logging failed: {exc}")

    def _log(self, samples, diags) -> None:
        w = self._writer
        stacked = _stack(samples, self._problem) if samples else None
        if stacked is not None:
            t, u, y, s, o = stacked
            w.log_series(t, u, y, s, o)
            # sim time going back (a reset of the twin) starts the cycle tracking afresh
            cuts = [0] + (np.flatnonzero(np.diff(t) < 0) + 1).tolist() + [t.size]
            bounds = []
            for a, b in zip(cuts[:-1], cuts[1:]):
                last = self.views.rows[-1, 0] if self.views.rows.shape[0] else -math.inf
                if t[a] < last:
                    self.views = self._new_views(self.views.trail_s, self.views.max_points)
                    w.log_boundaries(bounds)
                    bounds = []
                    w.reset_cycles()
                bounds += self.views.push(t[a:b], u[a:b], y[a:b, 0], y[a:b, 1])
            w.log_boundaries(bounds)
            w.log_frames([self.views.frame()])
            self.logged += t.size
            self.batches += 1
        if diags:
            w.log_diagnostics(sorted((d for d in diags if isinstance(d, Diagnostic)),
                                     key=lambda d: d.t_s))
            w.log_events(sorted((d for d in diags if not isinstance(d, Diagnostic)),
                                key=lambda e: e[0]))


def _stack(samples, problem: Callable[[str], None]):
    """Queue items (single samples and blocks) -> t (n,), u (n,), y (n, 5), stresses (n, 4) or None.

    Single samples are checked here, off the producer's path; a bad one is left out
    and reported (once) through `problem`.
    """
    ts, us, ys, ss, os_ = [], [], [], [], []
    any_s = any_o = False
    singles = []
    nan4 = [math.nan] * 4
    n_out = sum(len(c) for c in output_topics().values())
    nan_o = [math.nan] * n_out

    def flush_singles():
        if singles:
            ts.append(np.array([it[0] for it in singles]))
            us.append(np.array([it[1] for it in singles]))
            ys.append(np.array([it[2] for it in singles]))
            ss.append(np.array([it[3] if it[3] is not None else nan4 for it in singles]))
            os_.append(np.array([it[4] if it[4] is not None else nan_o for it in singles],
                                dtype=float).reshape(len(singles), n_out))
            singles.clear()

    for it in samples:
        if isinstance(it[0], np.ndarray):
            flush_singles()
            ts.append(it[0])
            us.append(it[1])
            ys.append(it[2])
            ss.append(it[3] if it[3] is not None else np.full((it[0].size, 4), math.nan))
            os_.append(np.full((it[0].size, n_out), math.nan))
            any_s = any_s or it[3] is not None
            continue
        try:
            outs = it[4] if len(it) > 4 else None
            checked = (float(it[0]), float(it[1]), _as_float_list(it[2], 5, "y"),
                       _as_float_list(it[3], 4, "stresses"),
                       None if outs is None or not n_out else _as_float_list(outs, n_out, "outputs"))
        except (TypeError, ValueError) as exc:
            problem(f"a sample was ignored: {exc}")
            continue
        singles.append(checked)
        any_s = any_s or checked[3] is not None
        any_o = any_o or checked[4] is not None
    flush_singles()
    if not ts:
        return None
    return (np.concatenate(ts), np.concatenate(us), np.concatenate(ys),
            np.concatenate(ss) if any_s else None, np.concatenate(os_) if any_o else None)
