"""The integration in a process of its own (the node parameter ``engine_process``).

In the node's process the integration thread shares the GIL with the executor, the sinks
and the bag writer, whose Python holds it about a quarter of the wall time at N = 300 and
500 Hz (``msgs_doc/node.md``, *A bank in real time*); each time the integration thread
gives it up (every kernel call) it may wait that long to get it back, and so may the
publishing of each state. Here the :class:`~dea_twin.runtime.engine.Engine` runs in a child
process (``python -m dea_twin.node.engine_process FD``) with nothing else holding its GIL
but a thread receiving commands and one sending records: it builds the same integrator,
loads the kernels the node compiled, runs the same engine, encodes each state's messages
to CDR (:func:`~dea_twin.runtime.state_cdr.state_frames`) and publishes them itself, from a
node of its own (``<node name>_engine``, no parameters, no services) on the topic names the
twin node resolved, with the same QoS. Everything else stays with the twin node: the
subscriptions, services, parameters, lifecycle, ``/diagnostics``, ``~/applied_input`` and
the sinks, which get the same bytes and records over the socket. :class:`EngineProcess` is
the node's side, with the engine's interface.

The wire: one socket pair; each message a pickled tuple whose first item names it.

* node → engine: ``("spec", spec)`` first, then ``("submit", recv_mono_ns, actuator,
  value_V)``, ``("submit_many", recv_mono_ns, actuators or None, values_V)``,
  ``("call", id, what, args)`` (``start``, ``stop``, ``request``, ``stats``, ``info``).
* engine → node: ``("ready", info, stats)``; for the sinks, each published state as
  ``("ring", stamp_ns, fresh, published_ns, spans, end)`` (its bytes lie in
  :class:`StateRing`) or, when the ring is full, ``("state", stamp_ns, fresh, published_ns,
  frames)``; ``("record", record)`` (what the engine emits to its sinks); ``("log", level,
  text)``, ``("reply", id, ok, result, info)``, ``("error", text)``.

The engine's monotonic receive times and pacing origins are the machine's
``CLOCK_MONOTONIC``, the same in both processes. Commands reach the engine later than in
one process; before it takes the commands of an iteration, the integration thread reads
what waits on the socket itself (or waits, at most 2 ms, for the reading thread to finish
the message it is on), so a command is applied at the step its receive time maps to, as in
one process. The child ignores SIGINT and SIGTERM and lives as long as its socket:
when the node ends, however it ends, the child sees the socket close and exits. When the
child ends first, the node reports a fault (``/diagnostics``) and keeps serving.
"""
from __future__ import annotations

import dataclasses
import gc
import itertools
import os
import pickle
import queue
import select
import signal
import mmap
import socket
import struct
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection
from types import SimpleNamespace
from typing import Callable

from ..runtime.osthread import name_this_thread

__all__ = ["EngineProcess", "EngineProcessError"]

#: How long the node waits for the child to build its engine (it loads the kernels the
#: node compiled before; it compiles them itself only where the kernel cache is not written).
READY_TIMEOUT_S = 300.0
#: The ring that carries the states' bytes to the node's sinks (bytes; its pages are touched
#: as they are used): a quarter of a second of N = 1000 at 500 Hz.
RING_BYTES = 48 << 20
#: The child sends what it has for the node at most this often (s).
_BATCH_S = 0.004
#: The longest the integration thread waits for a command on its way (s).
_DELIVERY_S = 0.002
_PICKLE = pickle.HIGHEST_PROTOCOL


class EngineProcessError(RuntimeError):
    """The engine's process could not be started or did not answer; the message says why."""


class StateRing:
    """The states' bytes on their way from the engine's process to the node's sinks: a ring
    in memory both processes map (a ``memfd``, passed to the child), so that a state of a
    large bank (a few hundred kilobytes) is copied in once and out once instead of through a
    socket; the socket carries where each message lies.

    The child :meth:`put` s a state's messages at the ring's write position (a message that
    would run past the end starts the next turn at 0); the node :meth:`take` s them and
    writes how far it has read into the ring's first 8 bytes. A state finds no room when
    the node has not read far enough: it then goes through the socket whole (nothing is
    dropped).
    """

    HEADER = 64

    def __init__(self, fd: int, capacity: int) -> None:
        self.capacity = int(capacity)
        self.fd = fd
        self.mm = mmap.mmap(fd, self.HEADER + self.capacity)
        self.written = 0   # the child's: bytes put so far, turns included

    @classmethod
    def create(cls, capacity: int) -> "StateRing":
        fd = os.memfd_create("dea_twin-states")
        os.ftruncate(fd, cls.HEADER + int(capacity))
        return cls(fd, capacity)

    def put(self, frames) -> tuple | None:
        """Copy ``(role, bytes)`` `frames` in; ``(spans, end)`` to tell the node, or None
        when the ring has no room for them."""
        total = sum(len(d) for _, d in frames)
        start, pos = self.written, self.written % self.capacity
        if pos + total > self.capacity:
            start, pos = start + self.capacity - pos, 0
        read, = struct.unpack_from("<q", self.mm, 0)
        if start + total - read > self.capacity:
            return None
        spans = []
        at = self.HEADER + pos
        for role, data in frames:
            self.mm[at:at + len(data)] = data
            spans.append((role, at, len(data)))
            at += len(data)
        self.written = start + total
        return spans, self.written

    def take(self, spans, end: int) -> list[tuple[str, bytes]]:
        """The frames at `spans` (copied out), then the ring read up to `end`."""
        frames = [(role, self.mm[at:at + n]) for role, at, n in spans]
        struct.pack_into("<q", self.mm, 0, end)
        return frames

    def close(self) -> None:
        self.mm.close()
        os.close(self.fd)


def _info(eng) -> dict:
    """What the node reads of a running engine between calls."""
    return {"k": eng.integ.k, "running": eng.running, "epoch_ns": eng.epoch_ns,
            "stride": eng.stride, "gent_margin": eng.gent_margin,
            "command_timeout_ns": eng.command_timeout_ns, "priority": eng.priority,
            "priority_releases": eng.priority_releases, "u0": eng.u0,
            "backend": eng.integ.backend, "fault": eng.fault, "fault_step": eng.fault_step}


def _child_env() -> dict:
    """The node's environment, with the folder this ``dea_twin`` was imported from first on
    the child's path: the child runs the same code, however the node found it."""
    import site

    import dea_twin
    root = os.path.dirname(os.path.dirname(os.path.abspath(dea_twin.__file__)))
    if root in site.getsitepackages() or root == site.getusersitepackages():
        return dict(os.environ)   # an installed package: the child finds it as the node did
    path = os.environ.get("PYTHONPATH", "")
    return dict(os.environ, PYTHONPATH=root + (os.pathsep + path if path else ""))


class _Said:
    """An attribute of the child's engine, as its last reply said it (:func:`_info`)."""

    def __set_name__(self, owner, name: str) -> None:
        self.key = name

    def __get__(self, obj, objtype=None):
        return self if obj is None else obj._info[self.key]


class EngineProcess:
    """An :class:`~dea_twin.runtime.engine.Engine` in a child process, driven from the node.

    Parameters
    ----------
    names : sequence of str
        The bank's actuator names (empty: the single twin).
    params : sequence of Params
        One per actuator (the single twin: one).
    dt_s, dt_ns : float, int
        The step.
    publishers : dict
        :meth:`~dea_twin.node.outputs.StateOutput.publisher_spec`: what the child publishes
        on which topics, and how it encodes the states.
    ros : dict
        ``domain_id``, ``node_name`` and ``namespace`` of the child's node.
    to_sinks : callable
        ``to_sinks(stamp_ns, fresh, published_ns, frames)``, called on this object's
        receiving thread with each published state's messages
        (:meth:`~dea_twin.node.outputs.StateOutput.to_sinks`).
    dispatcher : SinkDispatcher
        Where the engine's records go.
    log : callable
        ``log(level, text)``, level ``"info"`` or ``"error"``.
    engine : dict
        The :class:`~dea_twin.runtime.engine.Engine`'s keyword arguments, except the
        integrator, the callbacks and the dispatcher.
    """

    def __init__(self, *, names, params, dt_s: float, dt_ns: int, publishers: dict, ros: dict,
                 to_sinks: Callable, dispatcher, log: Callable[[str, str], None],
                 engine: dict, prog: str = "dea-twin node") -> None:
        self.n = max(1, len(names))
        self.dt_ns = int(dt_ns)
        self.lockstep = bool(engine.get("lockstep", False))
        self.dispatcher = dispatcher
        self._to_sinks = to_sinks
        self._log = log
        self._send_lock = threading.Lock()
        self._ids = itertools.count(1)
        self._waiting: dict[int, list] = {}   # call id -> [Event, reply]
        self._ready = threading.Event()
        self._started = False
        self._closing = False
        self._dead: str | None = None         # why the child is gone, once it is
        self._end: str | None = None          # how it ended: its last word, its exit status
        self._info: dict = {}
        self._epoch_pending: int | None = None   # the epoch start() fixed, until the child says it
        self._stats = None
        parent, child = socket.socketpair()
        for s in (parent, child):   # a state of a large bank is a few hundred kilobytes
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 22)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self._ring = None
        try:
            self._ring = StateRing.create(RING_BYTES)
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "dea_twin.node.engine_process", str(child.fileno()),
                 str(self._ring.fd), str(RING_BYTES)],
                pass_fds=(child.fileno(), self._ring.fd), stdin=subprocess.DEVNULL,
                env=_child_env())
        except OSError as exc:
            parent.close()
            child.close()
            if self._ring is not None:
                self._ring.close()
            raise EngineProcessError(f"`engine_process`: could not start the engine's process "
                                     f"({exc}); set engine_process:=false") from None
        child.close()
        self._sock = parent   # shut down to end the link (it wakes the receiving thread)
        self._conn = Connection(os.dup(parent.fileno()))
        self._rx = threading.Thread(target=self._receive, name="dea_twin-eng-rx", daemon=True)
        self._rx.start()
        spec = {"names": list(names), "params": list(params), "dt_s": float(dt_s),
                "dt_ns": self.dt_ns, "publishers": dict(publishers), "ros": dict(ros),
                "engine": dict(engine), "prog": prog, "sinks": self._sink_flags(),
                "switch_interval_s": sys.getswitchinterval()}
        self._send(("spec", spec))
        if not self._ready.wait(READY_TIMEOUT_S) or self._dead is not None:
            why = self._end or f"no answer in {READY_TIMEOUT_S:g} s"
            self.close()
            raise EngineProcessError(f"`engine_process`: the engine's process did not start "
                                     f"({why}); set engine_process:=false")

    # -- the engine's interface -----------------------------------------------------
    @property
    def running(self) -> bool:
        return self._started and self._dead is None and self._info.get("running", True)

    @property
    def epoch_ns(self) -> int:
        return self._info["epoch_ns"] if self._epoch_pending is None else self._epoch_pending

    # the engine's settings and scheduling as the child last said them (every reply does)
    stride = _Said()
    gent_margin = _Said()
    command_timeout_ns = _Said()
    priority = _Said()
    priority_releases = _Said()
    u0 = _Said()

    @property
    def fault(self) -> str | None:
        return self._dead if self._dead is not None else self._info.get("fault")

    @property
    def integ(self) -> SimpleNamespace:
        """The integrator's step and backend, as the child has them now (as last heard,
        once it is gone)."""
        if self._dead is None:
            self._call("info")
        return SimpleNamespace(k=self._info["k"], backend=self._info["backend"])

    def submit(self, value_V: float, recv_mono_ns: int, actuator: int = 0) -> bool:
        """Queue a validated command; a full queue in the engine counts it there
        (``dropped_overflow``)."""
        return self._send(("submit", int(recv_mono_ns), int(actuator), float(value_V)))

    def submit_many(self, values_V, recv_mono_ns: int, actuators=None) -> bool:
        import numpy as np
        v = np.array(values_V, dtype=np.float64).reshape(-1)
        idx = None if actuators is None else np.array(actuators, dtype=np.int64).reshape(-1)
        if idx is not None and idx.size != v.size:
            raise ValueError(f"{v.size} values for {idx.size} actuators")
        return self._send(("submit_many", int(recv_mono_ns), idx, v))

    def request(self, kind: str, arg=None, timeout_s: float = 2.0):
        """As :meth:`Engine.request`: None when the engine did not answer in `timeout_s`."""
        return self._call("request", (kind, arg, timeout_s), timeout_s=timeout_s + 1.0)

    def start(self, *, wall_epoch: bool = False, on_started: Callable[[], None] | None = None) -> None:
        if self._started or self._dead is not None:
            return
        now, wall = time.monotonic_ns(), time.time_ns()   # back to back, as Engine.start reads them
        if wall_epoch:   # what the child's Engine.start makes of the same clock readings
            self._epoch_pending = wall - self._info["k"] * self.dt_ns
        try:
            if on_started is not None:   # before the engine emits any record of the run
                on_started()
            self._call("start", (wall_epoch, (now, wall)))
        finally:
            self._epoch_pending = None
        self._started = True

    def stats(self, *, new_period: bool = True):
        """The engine's :class:`~dea_twin.runtime.stats.EngineStats`; once its process is
        gone, the last ones with the reason as the fault."""
        if self._dead is None:
            st = self._call("stats", (new_period, self._sink_flags()))
            if st is not None:
                self._stats = st
                return st
        st = self._stats
        if self._dead is not None and st.fault != self._dead:
            st = self._stats = dataclasses.replace(st, fault=self._dead, fault_step=st.step)
        return st

    def stop(self, timeout_s: float = 2.0) -> None:
        if self._started and self._dead is None:
            self._call("stop", timeout_s, timeout_s=timeout_s + 3.0)
        self._started = False

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the engine, end its process (killed if it does not end in `timeout_s`)."""
        if self._closing:
            return
        self.stop()
        self._closing = True
        try:
            self._sock.shutdown(socket.SHUT_RDWR)   # the child reads the end and exits
        except OSError:
            pass
        try:
            self._proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(timeout_s)
        if self._rx is not threading.current_thread():
            self._rx.join(timeout_s)
        self._conn.close()
        self._sock.close()
        self._ring.close()

    @property
    def pid(self) -> int:
        """The engine process's id."""
        return self._proc.pid

    # -- wire ---------------------------------------------------------------------------
    def _sink_flags(self) -> tuple:
        """What the child sends for the sinks: states and records at all, samples, samples
        of every actuator."""
        d = self.dispatcher
        return (d.active, d.wants_samples, d.wants_all_samples)

    def _send(self, msg) -> bool:
        if self._dead is not None or self._closing:
            return False
        data = pickle.dumps(msg, protocol=_PICKLE)
        try:
            with self._send_lock:
                self._conn.send_bytes(data)
        except OSError:
            return False
        return True

    def _call(self, what: str, args=None, *, timeout_s: float = 3.0):
        cid = next(self._ids)
        slot = [threading.Event(), None]
        self._waiting[cid] = slot
        try:
            if not self._send(("call", cid, what, args)) or not slot[0].wait(timeout_s):
                return None
        finally:
            self._waiting.pop(cid, None)
        if slot[1] is None:   # woken without a reply: the child ended meanwhile
            return None
        ok, result = slot[1]
        if not ok:
            raise ValueError(result)
        return result

    def _receive(self) -> None:
        name_this_thread()
        self._why = "its socket closed"
        try:
            while True:
                for msg in pickle.loads(self._conn.recv_bytes()):   # a batch
                    self._handle(msg)
        except (EOFError, OSError):
            pass
        except Exception as exc:   # a message this side cannot take: say so, end the link
            self._why = f"the node could not read its message ({exc!r})"
        rc = self._proc.poll()
        if rc is None and not self._closing:
            try:
                rc = self._proc.wait(2.0)
            except subprocess.TimeoutExpired:
                rc = None
        if not self._closing:
            how = (f"killed by {signal.Signals(-rc).name}" if rc is not None and rc < 0
                   else f"exit code {rc}")
            self._end = f"{self._why}, {how}"
            self._dead = (f"the engine's process ended ({self._end}); the twin stopped: "
                          "deactivate, clean up and configure to start anew")
            self._log("error", self._dead)
        else:
            self._dead = "the engine's process was closed"
        self._ready.set()
        for slot in list(self._waiting.values()):
            slot[0].set()   # their reply stays None


    def _handle(self, msg) -> None:
        tag = msg[0]
        if tag == "ring":
            _, stamp, fresh, now, spans, end = msg
            self._to_sinks(stamp, fresh, now, self._ring.take(spans, end))
        elif tag == "state":
            self._to_sinks(msg[1], msg[2], msg[3], msg[4])
        elif tag == "record":
            self.dispatcher.emit(msg[1])
        elif tag == "reply":
            _, cid, ok, result, info = msg
            self._info.update(info)
            slot = self._waiting.get(cid)
            if slot is not None:
                slot[1] = (ok, result)
                slot[0].set()
        elif tag == "log":
            self._log(msg[1], msg[2])
        elif tag == "ready":
            self._info.update(msg[1])
            self._stats = msg[2]
            self._ready.set()
        elif tag == "error":
            self._why = msg[1]
            self._log("error", f"engine process: {msg[1]}")


# -- the child --------------------------------------------------------------------------
class _Forward:
    """The child engine's dispatcher: each record goes to the node's sinks, if it has any."""

    def __init__(self, send: Callable, flags: tuple) -> None:
        self._send = send
        self.set(flags)

    def set(self, flags: tuple) -> None:
        self.active, self.wants_samples, self.wants_all_samples = map(bool, flags)

    def emit(self, record) -> None:
        if self.active:
            self._send(("record", record))


class _Host:
    """The child: an engine, a thread sending what it publishes, one taking calls, and the
    main thread reading the socket (which the integration thread also reads before it takes
    its commands: :meth:`delivered`)."""

    def __init__(self, conn: Connection, ring: StateRing) -> None:
        self.conn = conn
        self.ring = ring
        self._out: queue.SimpleQueue = queue.SimpleQueue()
        self._calls: queue.SimpleQueue = queue.SimpleQueue()
        self.engine = None
        self._read_lock = threading.Lock()   # one reader of the socket at a time (delivered)
        self._ros = None
        self._tx = threading.Thread(target=self._sender, name="dea_twin-eng-tx", daemon=True)
        self._tx.start()

    def send(self, msg) -> None:
        self._out.put(msg)

    def _sender(self) -> None:
        """Send what is queued in batches, at most one per `_BATCH_S` (the sinks and the
        replies can wait that long): one message, and one wake-up of the node's receiving
        thread, per batch instead of per state."""
        name_this_thread()
        out = self._out
        while True:
            batch = [out.get()]
            t_next = time.monotonic() + _BATCH_S
            while True:
                try:
                    batch.append(out.get_nowait())
                except queue.Empty:
                    break
            end = batch[-1] is None
            if end:
                batch.pop()
            try:
                self.conn.send_bytes(pickle.dumps(batch, protocol=_PICKLE))
            except OSError:
                return
            if end:
                return
            time.sleep(max(0.0, t_next - time.monotonic()))

    def build(self, spec: dict) -> None:
        from ..jitcache import warm_up
        from ..runtime.engine import Engine
        from ..runtime.shape import shape_for
        from ..runtime.state_cdr import StateEncoders, state_frames
        sys.setswitchinterval(spec["switch_interval_s"])
        e = spec["publishers"]
        enc = StateEncoders(e["joint_names"], e["actuators"], e["frame_id"], e["bank"])
        integ = shape_for(spec["names"]).integrator(spec["params"], spec["dt_s"])
        # loads what the node compiled (says so, through the node, where it compiles)
        warm_up(integ, prog=spec["prog"] + " (engine process)",
                print_fn=lambda text, flush=False: self.send(("log", "info", text)))
        self.dispatcher = _Forward(self.send, spec["sinks"])
        pubs, clock = self._publishers(spec["ros"], e)
        ring = self.ring

        def on_publish(s) -> None:
            frames = state_frames(enc, s)
            now = time.time_ns()
            for role, data in frames:
                pubs[role].publish(data)
            if clock is not None and s.fresh:
                clock(s.stamp_ns)
            if self.dispatcher.active:   # the recorded ones (joint_states is not)
                kept = [f for f in frames if f[0] != "joint_states"]
                put = ring.put(kept)
                self.send(("state", s.stamp_ns, s.fresh, now, kept) if put is None
                          else ("ring", s.stamp_ns, s.fresh, now, *put))

        self.engine = Engine(integ, dt_ns=spec["dt_ns"], epoch_ns=0, on_publish=on_publish,
                             dispatcher=self.dispatcher,
                             log=lambda text: self.send(("log", "error", text)),
                             before_commands=self.delivered, **spec["engine"])
        threading.Thread(target=self._serve_calls, name="dea_twin-eng-cl",
                         daemon=True).start()
        gc.collect()
        gc.freeze()   # as the node: start-up objects never walked by a collection
        self.send(("ready", _info(self.engine), self.engine.stats(new_period=False)))

    def _publishers(self, ros: dict, spec: dict) -> tuple[dict, Callable | None]:
        """A node of this process's own and the states' publishers, as the twin node would
        have made them (the topic names it resolved, the same QoS); and what publishes
        ``/clock`` at a stamp, when the twin node has that topic."""
        import rclpy
        from builtin_interfaces.msg import Time
        from rosgraph_msgs.msg import Clock
        from rclpy.signals import SignalHandlerOptions
        from sensor_msgs.msg import JointState

        from .qos import qos_profile
        ctx = rclpy.Context()
        rclpy.init(args=[], context=ctx, domain_id=ros["domain_id"],
                   signal_handler_options=SignalHandlerOptions.NO)
        node = rclpy.create_node(ros["node_name"], namespace=ros["namespace"], context=ctx,
                                 start_parameter_services=False, enable_rosout=False,
                                 use_global_arguments=False)
        self._ros = (node, ctx)
        pubs = {role: node.create_publisher(JointState, topic,
                                            qos_profile(qos_role, spec["reliability"]))
                for role, (topic, qos_role) in spec["topics"].items()}
        if not spec["clock"]:
            return pubs, None
        clock_pub = node.create_publisher(Clock, "/clock", 10)

        def clock(stamp_ns: int) -> None:
            sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
            clock_pub.publish(Clock(clock=Time(sec=sec, nanosec=nanosec)))
        return pubs, clock

    def _serve_calls(self) -> None:
        name_this_thread()
        while True:
            msg = self._calls.get()
            if msg is None:
                return
            _, cid, what, args = msg
            try:
                result, ok = self._do(what, args), True
            except Exception as exc:   # said to the node, which raises it where it called
                result, ok = str(exc), False
            self.send(("reply", cid, ok, result, _info(self.engine)))

    def _do(self, what: str, args):
        eng = self.engine
        if what == "start":
            wall_epoch, clock = args
            eng.start(wall_epoch=wall_epoch, clock=clock)
        elif what == "stop":
            eng.stop(args)
        elif what == "request":
            kind, arg, timeout_s = args
            return eng.request(kind, arg, timeout_s)
        elif what == "stats":
            new_period, flags = args
            self.dispatcher.set(flags)
            return eng.stats(new_period=new_period)
        elif what != "info":
            raise ValueError(f"unknown call `{what}`")
        return None

    def _take(self, msg) -> None:
        tag = msg[0]
        if tag == "submit":
            _, recv, i, v = msg
            self.engine.submit(v, recv, i)
        elif tag == "submit_many":
            _, recv, idx, v = msg
            self.engine.submit_many(v, recv, idx)
        elif tag == "call":
            self._calls.put(msg)
        elif tag == "spec":
            self.build(msg[1])

    def delivered(self) -> None:
        """The engine's `before_commands`: what the node has sent by now is taken before the
        engine takes its commands, so that a command the node received before a boundary is
        applied at its step, as in one process. The integration thread reads what waits on
        the socket itself (it runs already; the reading thread would have to wake and take
        the GIL), or waits (at most `_DELIVERY_S`) for the reading thread to finish the
        message it is on. One ``select`` when nothing is on its way."""
        if not self._read_lock.acquire(timeout=_DELIVERY_S):
            return
        try:
            self._read_waiting()
        finally:
            self._read_lock.release()

    def _read_waiting(self) -> bool:
        """Take every message on the socket now (under `_read_lock`); False at its end."""
        fd = self.conn.fileno()
        while select.select([fd], [], [], 0)[0]:
            try:
                msg = pickle.loads(self.conn.recv_bytes())
            except (EOFError, OSError):
                return False
            self._take(msg)
        return True

    def serve(self) -> None:
        """Read the socket until it closes; then stop the engine and send what is left."""
        fd = self.conn.fileno()
        try:
            while True:
                select.select([fd], [], [])   # (the integration thread may take it first)
                with self._read_lock:
                    if not self._read_waiting():
                        return
        except Exception as exc:   # said to the node in one line (it reports the fault)
            self.send(("error", f"{type(exc).__name__}: {exc}"))
            raise
        finally:
            if self.engine is not None:
                self.engine.stop()
            self._calls.put(None)
            self._out.put(None)   # what is queued goes first
            self._tx.join(5.0)
            if self._ros is not None:   # leave the graph at once, not at the lease's end
                node, ctx = self._ros
                node.destroy_node()
                ctx.try_shutdown()


def _child_main(argv: list[str]) -> int:
    # the node stops this process by closing the socket; a terminal's Ctrl-C or a signal to
    # the process group is the node's to handle
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    name_this_thread("dea_twin-host")
    conn = Connection(int(argv[0]))
    try:
        _Host(conn, StateRing(int(argv[1]), int(argv[2]))).serve()
    except Exception:   # the node has the reason (serve sent it) and reports the fault
        return 1
    return 0


if __name__ == "__main__":
    sys.stdout.flush()
    os._exit(_child_main(sys.argv[1:]))
