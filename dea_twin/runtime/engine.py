"""The twin's integration thread: fixed steps paced by wall time, commands applied at step boundaries.

:class:`Engine` owns a :class:`~dea_twin.integrate.FixedStepDP5` (the single
twin) or a :class:`~dea_twin.bank.integrator.BankIntegrator` (N actuators stepped
together, each with its own parameters and held voltage) and runs it on a thread
of its own. Time is always t = k·dt from the integer step counter k;
the wall clock decides only *how many* steps are due (catch-up), never dt. The
numba kernel releases the GIL, so the ROS executor keeps running while a batch
is computed.

Pacing. In real-time mode the steps due at monotonic time ``now`` are
``origin_k + (now − origin_mono) // dt_ns``; the thread sleeps until the next
publish boundary (a multiple of ``publish_stride`` steps), then integrates up to
the step due at that moment, handing the state at each boundary it crosses to
``on_publish`` (so a late wake-up delays one state but leaves sim time no more
behind wall time than the batch takes). In lockstep mode the thread advances by
whole publish periods with time scaled by the real-time factor, or, with factor
0, as fast as it can, one publish period per iteration; with a command wait
(``command_wait_s``) it holds after each published period until a command comes (or
the wait runs out), so a controller answering each state acts at that state's step.
Pause and a fault of the single twin freeze k (a fault of one actuator of a bank
freezes only that actuator); on
resume or reset the pacing origin moves to the current wall time (time keeps
moving forward: k continues, it is never set back).

Commands. :meth:`Engine.submit` queues a value with its monotonic receive time.
In real-time mode a command received at ``r`` is applied at the first step
boundary at or after it, ``ceil((r − origin_mono)/dt_ns) + origin_k`` (or the
current step, if the integration has already passed that point); in lockstep
mode it is applied at the current step of the thread when it picks it up.
Two commands that map to the same step: the later one wins. Every change of the
held voltage is reported as an :class:`~dea_twin.runtime.sinks.AppliedInput`.

This module does not import rclpy.
"""
from __future__ import annotations

import collections
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..bank.integrator import worker_thread_ids
from ..electrical import breakdown_margin
from ..model import Params, pack
from .layout import (bank_message_arrays, finite_derivative, output_topics, output_values,
                     state_arrays)
from .osthread import name_this_thread
from .plants import plant_of
from .priority import ThreadPriority, rt_priority_from_env
from .sinks import AppliedInput, AppliedInputs, RunEvent, Sample, SinkDispatcher
from .stats import LAG_BIN_NS, LAG_BINS, ActuatorRecords, EngineStats, percentile_ns

__all__ = ["Engine", "EngineStats", "StateOut", "ActuatorOut", "LAG_BIN_NS"]

#: Longest batch per iteration (s of sim time) so that control requests stay responsive.
_MAX_BATCH_S = 0.05
#: In real time, with publish periods longer than this (s), the thread also wakes every
#: slice before a boundary to catch up, so that the boundary finds at most one slice to compute.
_SLICE_S = 0.002
#: Where a boundary would find more than `_LEAD_WORK` actuator-steps (a bank: a single twin's
#: steps cost microseconds), the thread also wakes `_LEAD_S` before each boundary, so that the
#: boundary finds only those steps to compute, and its slices before that point are at most a
#: quarter of the publish period (never under `_LEAD_S`): the steps refined after a voltage
#: jump (up to 9 times a step's cost) then spread over several wake-ups.
_LEAD_S = 0.0005
_LEAD_WORK = 2000
#: ``Engine._last_cmd_mono`` of an actuator that has had no command yet.
_NO_COMMAND = np.iinfo(np.int64).min


@dataclass(frozen=True)
class ActuatorOut:
    """One actuator's part of a state message, for viewers (see :mod:`.layout`)."""

    y: tuple           # [λ, dλ/dt, ξ1, ξ2, ξ3]
    dydt: tuple        # f of the integrator, or [dλ/dt, nan, ...] when unknown
    u_V: float         # the voltage in force from this step on
    stresses_Pa: tuple # the effort entries of its joints
    outputs: tuple = ()   # values of the output-topic channels, in ``output_topics`` order


class StateOut:
    """What the engine hands to the publisher for one state message (see :mod:`.layout`).

    ``position``, ``velocity`` and ``effort`` are the message arrays of all actuators, in
    :func:`~dea_twin.runtime.layout.joint_names` order; ``outputs`` the ``position``
    arrays of every output topic (topic role -> values, actuator after actuator);
    ``u`` the voltage each membrane gets from this step on (N,); ``actuators`` the same
    state per actuator (:class:`ActuatorOut`), for viewers: built on first access, so a
    bank of 1000 costs nothing per message unless someone looks.
    """

    __slots__ = ("step", "stamp_ns", "fresh", "position", "velocity", "effort", "outputs", "u",
                 "_actuators", "_make")

    def __init__(self, step: int, stamp_ns: int, fresh: bool, position, velocity, effort,
                 actuators=None, outputs: dict | None = None, *, u=None,
                 make_actuators: Callable[[], tuple] | None = None) -> None:
        self.step = step
        self.stamp_ns = stamp_ns
        self.fresh = fresh           # False when a frozen state is republished (paused or faulted)
        self.position = position
        self.velocity = velocity
        self.effort = effort
        self.outputs = {} if outputs is None else outputs
        self._actuators = None if actuators is None else tuple(actuators)
        self._make = make_actuators
        self.u = (np.array([a.u_V for a in self._actuators]) if u is None and self._actuators
                  is not None else u)

    @property
    def actuators(self) -> tuple:
        """:class:`ActuatorOut` per actuator."""
        if self._actuators is None:
            self._actuators = self._make() if self._make is not None else ()
        return self._actuators


class _Request:
    __slots__ = ("kind", "arg", "done", "result")

    def __init__(self, kind: str, arg=None) -> None:
        self.kind = kind
        self.arg = arg
        self.done = threading.Event()
        self.result = None


class Engine:
    """Real-time (or lockstep) integration thread of the twin: one actuator or a bank of N.

    Parameters
    ----------
    integrator : FixedStepDP5 or BankIntegrator
        Its current step k is step 0 of the pacing; its state the initial state. A
        :class:`~dea_twin.integrate.FixedStepDP5` is the single twin: a fault freezes
        it and k. A :class:`~dea_twin.bank.integrator.BankIntegrator` is a bank: a
        fault freezes only that actuator, k and the others go on.
    dt_ns : int
        The step in integer nanoseconds (``integrator.dt_s == dt_ns * 1e-9``).
    publish_stride : int
        Steps between published states.
    epoch_ns : int
        Stamp of step 0: stamp_ns = epoch_ns + k·dt_ns.
    on_publish : callable
        ``on_publish(StateOut)``, called on the engine thread.
    dispatcher : SinkDispatcher, optional
        Where :class:`AppliedInput`, :class:`RunEvent` and :class:`Sample` records go.
    lockstep : bool
        Decouple from wall time (pace by `real_time_factor`, 0 = as fast as possible).
    real_time_factor : float
        Only in lockstep mode.
    command_timeout_s : float
        A command older than this falls back to 0 V (0 disables).
    command_wait_s : float
        Lockstep only: after each publish period's states go out, wait up to this long (wall
        time) for a command before the next period (0: never wait). A controller that
        answers every state then acts at the step of the state it answered, however late it
        runs; a wait that runs out is counted and the twin goes on with the held voltages.
    gent_margin : float
        Fault when a Gent denominator falls below this (1 unloaded, 0 locked).
    initial_voltage_V : float
        Held voltage at start and after a reset.
    nice_increment : int
        Change of the integration thread's nice value where permitted and SCHED_FIFO is not
        (0: leave it); see runtime/priority.py.
    before_commands : callable, optional
        Called on the integration thread before it takes the queued commands of an
        iteration: an engine whose commands arrive through another process waits there
        until what was sent by then has been submitted (:mod:`dea_twin.node.engine_process`).
    """

    def __init__(self, integrator, *, dt_ns: int, publish_stride: int, epoch_ns: int,
                 on_publish: Callable[[StateOut], None], dispatcher: SinkDispatcher | None = None,
                 lockstep: bool = False, real_time_factor: float = 1.0,
                 command_timeout_s: float = 0.0, gent_margin: float = 0.02,
                 command_wait_s: float = 0.0, initial_voltage_V: float = 0.0,
                 max_pending: int = 100_000,
                 nice_increment: int = -10, log: Callable[[str], None] | None = None,
                 before_commands: Callable[[], None] | None = None) -> None:
        self.integ = integrator
        self._plant = plant_of(integrator)
        self.n = self._plant.n
        self.params: Params = self._plant.params[0]
        self.params_all = self._plant.params
        self._Ps = [pack(p) for p in self._plant.params]
        self._P = self._Ps[0]
        self._PT = np.stack(self._Ps, axis=1)   # (P_SIZE, N), for the bank's message arrays
        # a bank's message arrays by the compiled loop, unless it runs on the python backend
        self._compiled = getattr(integrator, "backend", "numba") == "numba"
        self._output_topics = tuple(output_topics())
        self._wants_prev = any(c.uses_prev for t in output_topics().values() for c in t)
        self._prev: tuple | None = None     # (k, λ per actuator, U per actuator) of a step
        self._published_k = -1              # step of the last state published
        self.dt_ns = int(dt_ns)
        self.epoch_ns = int(epoch_ns)
        self.on_publish = on_publish
        self.dispatcher = dispatcher or SinkDispatcher()
        self.lockstep = bool(lockstep)
        self.rtf = float(real_time_factor)
        self.stride = publish_stride     # the setter clamps it to >= 1 and sets the wake-ups
        self.command_timeout_ns = int(round(command_timeout_s * 1e9))
        self.command_wait_ns = int(round(command_wait_s * 1e9)) if self.lockstep else 0
        self._cmd_seq = 0            # commands queued so far (submit and submit_many calls)
        self._await_seq: int | None = None   # _cmd_seq when the last states went out, awaiting
        self._await_since = 0
        self.command_waits_timed_out = 0
        self.gent_margin = float(gent_margin)
        self.u0 = float(initial_voltage_V)
        # SCHED_FIFO while the thread keeps up, normal while it needs more than its release
        # share of a core (runtime/priority.py), else nice `nice_increment`
        # the bank's worker threads compute while this thread waits: they share its policy
        self._priority = ThreadPriority(realtime=not self.lockstep,
                                        rt_priority=rt_priority_from_env(),
                                        nice_increment=nice_increment,
                                        followers=worker_thread_ids)
        self._log = log or (lambda text: None)
        self._pending: collections.deque = collections.deque()
        self._pending_values = 0     # commands queued (a batch of submit_many counts each)
        self._max_pending = int(max_pending)
        self._before_commands = before_commands
        self._all = np.arange(self.n)
        # where the electrical topic carries each actuator's breakdown margin (tracked from it)
        self._margin_col = next(((j, c) for j, t in enumerate(self._output_topics)
                                 for c, ch in enumerate(output_topics()[t])
                                 if ch.name == "breakdown_margin"), None)
        self._requests: collections.deque = collections.deque()
        self._wake = threading.Event()
        self._stop = False
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()   # guards the statistics read by stats()
        # run state
        n = self.n
        self.u = np.full(n, self.u0)                 # held voltage per actuator
        self.u_since = np.full(n, integrator.k, dtype=np.int64)
        self.paused = False
        self.fault: str | None = None                # freezes the whole engine
        self.fault_step: int | None = None
        self.faults: list[str | None] = [None] * n   # freezes one actuator (bank)
        self.fault_steps: list[int | None] = [None] * n
        self._faulted = np.zeros(n, dtype=bool)      # faults[i] is not None, for masks
        # monotonic receive time of the last command per actuator (_NO_COMMAND: none yet)
        self._last_cmd_mono = np.full(n, _NO_COMMAND, dtype=np.int64)
        self._timed_out = np.zeros(n, dtype=bool)
        self.dropped_overflow = 0
        self.timeouts = np.zeros(n, dtype=np.int64)
        self.first_step = integrator.k
        from ..analysis.statics import static_curve
        lim = static_curve(self.params, n=2000).limit_voltage_V
        self.limit_voltage_V = math.nan if lim is None else float(lim)
        self.warn_margin = float(self.params.breakdown_warn_margin)
        self._reset_stats()

    # -- the single twin's names ---------------------------------------------------
    @property
    def u_held(self) -> float:
        """The voltage held now (V) by the first actuator."""
        return float(self.u[0])

    @property
    def u_since_step(self) -> int:
        return int(self.u_since[0])

    # -- statistics ------------------------------------------------------------
    def _reset_stats(self) -> None:
        n = self.n
        self.hist_run = np.zeros(LAG_BINS, dtype=np.int64)
        self.hist_period = np.zeros(LAG_BINS, dtype=np.int64)
        self.lag_max_run_ns = 0
        self.lag_max_period_ns = 0
        self.overruns = 0
        self.iterations = 0
        self.published = 0
        self.min_gent_period = np.full(n, math.inf)
        self.max_err_period = np.zeros(n)
        self.min_gent_run = np.full(n, math.inf)
        self.max_err_run = np.zeros(n)
        self.margin_period = np.zeros(n)
        self.margin_run = np.zeros(n)
        self.paused_total_ns = 0
        self._pause_start_mono: int | None = None
        now = time.monotonic_ns()
        self._period_mono = now
        self._period_k = self._plant.k
        self._run_mono = now
        self._run_k = self._plant.k

    def stats(self, *, new_period: bool = True) -> EngineStats:
        """Counters and figures since the run start and over the period since the last call.

        The lock that the integration thread takes at the end of each iteration is held only
        to copy the figures (tens of microseconds at N = 1000); the per-actuator records
        (milliseconds at N = 1000) are built from the copies after it is released, each when
        it is read, so a diagnostics period never stalls the integration."""
        with self._lock:
            now = time.monotonic_ns()
            k = self._plant.k
            paused_ns = self.paused_total_ns + (now - self._pause_start_mono
                                                if self._pause_start_mono is not None else 0)
            wall_period = (now - self._period_mono) * 1e-9
            wall_run = (now - self._run_mono - paused_ns) * 1e-9
            period_k, run_k = self._period_k, self._run_k
            hist_run = self.hist_run.copy()
            lag_max_period, lag_max_run = self.lag_max_period_ns, self.lag_max_run_ns
            overruns, iterations, published = self.overruns, self.iterations, self.published
            min_gent_run, max_err_run = self.min_gent_run.copy(), self.max_err_run.copy()
            margin_run = self.margin_run.copy()
            if new_period:   # the period's arrays are handed over whole and begin anew
                hist_period, min_gent_period = self.hist_period, self.min_gent_period
                max_err_period, margin_period = self.max_err_period, self.margin_period
                self.hist_period = np.zeros(LAG_BINS, dtype=np.int64)
                self.lag_max_period_ns = 0
                self.min_gent_period = np.full(self.n, math.inf)
                self.max_err_period = np.zeros(self.n)
                self.margin_period = np.zeros(self.n)
                self._period_mono = now
                self._period_k = k
            else:
                hist_period, min_gent_period = self.hist_period.copy(), self.min_gent_period.copy()
                max_err_period, margin_period = self.max_err_period.copy(), self.margin_period.copy()
        u_all = self._plant.applied(self.u)
        u_held, u_since = self.u.tolist(), self.u_since.tolist()
        last_cmd, timed_out = self._last_cmd_mono.tolist(), self._timed_out.tolist()
        timeouts = self.timeouts.tolist()
        slew_n, cur_n = self._plant.amplifier_counts()
        faults, fault_steps = list(self.faults), list(self.fault_steps)
        fault, fault_step = self.fault, self.fault_step
        mg_p, mg_r = min_gent_period.tolist(), min_gent_run.tolist()
        me_p, mb_p, mb_r = max_err_period.tolist(), margin_period.tolist(), margin_run.tolist()
        acts = ActuatorRecords(self.n, dict(
            u_held_V=u_held, u_since_step=u_since,
            fault=[fault or f for f in faults],
            fault_step=[fault_step if fault else s for s in fault_steps],
            gent_min_denominator=mg_p, gent_min_denominator_run=mg_r,
            integrator_error_estimate=me_p,
            command_age_s=[(now - t) * 1e-9 if t != _NO_COMMAND else math.inf for t in last_cmd],
            command_timed_out=timed_out, timeouts=timeouts,
            breakdown_margin=mb_p, breakdown_margin_run=mb_r,
            breakdown_warn_margin=[float(p.breakdown_warn_margin) for p in self.params_all],
            membrane_voltage_V=np.asarray(u_all, dtype=np.float64).tolist(),
            slew_limited_steps=np.asarray(slew_n).astype(int).tolist(),
            current_limited_steps=np.asarray(cur_n).astype(int).tolist()))
        a0 = acts[0]
        u_mem = a0.membrane_voltage_V
        return EngineStats(
            step=k,
            t_s=k * self.dt_ns * 1e-9,
            stamp_ns=self.epoch_ns + k * self.dt_ns,
            u_held_V=a0.u_held_V,
            u_since_step=a0.u_since_step,
            paused=self.paused,
            fault=fault,
            fault_step=fault_step,
            real_time_factor=((k - period_k) * self.dt_ns * 1e-9 / wall_period
                              if wall_period > 0 else math.nan),
            sim_over_wall_run=((k - run_k) * self.dt_ns * 1e-9 / wall_run
                               if wall_run > 0 else math.nan),
            lag_p50_ms=percentile_ns(hist_period, 0.50) * 1e-6,
            lag_p99_ms=percentile_ns(hist_period, 0.99) * 1e-6,
            lag_max_ms=lag_max_period * 1e-6,
            lag_p50_run_ms=percentile_ns(hist_run, 0.50) * 1e-6,
            lag_p99_run_ms=percentile_ns(hist_run, 0.99) * 1e-6,
            lag_max_run_ms=lag_max_run * 1e-6,
            step_overruns=overruns,
            iterations=iterations,
            published=published,
            gent_min_denominator=float(min_gent_period.min()),
            gent_min_denominator_run=float(min_gent_run.min()),
            integrator_error_estimate=float(max_err_period.max()),
            integrator_error_estimate_run=float(max_err_run.max()),
            paused_total_s=paused_ns * 1e-9,
            command_age_s=a0.command_age_s,
            command_timed_out=a0.command_timed_out,
            timeouts=int(sum(timeouts)),
            dropped_overflow=self.dropped_overflow,
            pending_commands=self._pending_values,
            stamp_offset_s=((time.time_ns() - (self.epoch_ns + k * self.dt_ns)) * 1e-9
                            if not self.lockstep and self.epoch_ns else math.nan),
            actuators=acts,
            breakdown_margin=float(margin_period.max()),
            breakdown_margin_run=float(margin_run.max()),
            breakdown_warn_margin=self.warn_margin,
            membrane_voltage_V=u_mem,
            slew_limited_steps=a0.slew_limited_steps,
            current_limited_steps=a0.current_limited_steps,
            limit_point_voltage_V=self.limit_voltage_V,
            limit_point_margin=abs(u_mem) / self.limit_voltage_V,
            command_waits_timed_out=self.command_waits_timed_out,
        )

    # -- control (any thread) ----------------------------------------------------
    def start(self, *, wall_epoch: bool = False, on_started: Callable[[], None] | None = None,
              clock: tuple[int, int] | None = None) -> None:
        """Start the integration thread.

        With `wall_epoch`, ``epoch_ns`` becomes the wall time at this step's
        pacing origin (read back to back with the monotonic origin), so a stamp
        equals the wall time at which the state is due. `on_started` runs after
        that and before any record of the run is emitted (for run metadata).
        `clock` is that origin, ``(monotonic_ns, time_ns)``, when another process read it
        (:mod:`dea_twin.node.engine_process`: the monotonic clock is the machine's).
        """
        if self._thread is not None:
            return
        self._stop = False
        now, wall = (time.monotonic_ns(), time.time_ns()) if clock is None else map(int, clock)
        k = self._plant.k
        if wall_epoch:
            self.epoch_ns = wall - k * self.dt_ns
        self._origin_mono = now
        self._origin_k = k
        with self._lock:
            self._run_mono = self._period_mono = now
            self._run_k = self._period_k = k
        if on_started is not None:
            on_started()
        self._emit_applied(k, self._all, self.u.copy(), "start")
        self._thread = threading.Thread(target=self._run_guarded, name="dea_twin-engine", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def close(self) -> None:
        """Stop for good (an engine in a process of its own also ends that process)."""
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def submit(self, value_V: float, recv_mono_ns: int, actuator: int = 0) -> bool:
        """Queue an already validated command for `actuator`; False (counted) when the queue is full."""
        if self._pending_values >= self._max_pending:
            self.dropped_overflow += 1
            return False
        self._pending.append((recv_mono_ns, int(actuator), float(value_V)))
        self._pending_values += 1
        self._cmd_seq += 1
        if self.lockstep:
            self._wake.set()
        return True

    def submit_many(self, values_V, recv_mono_ns: int, actuators=None) -> bool:
        """Queue already validated commands received together: ``values_V[j]`` for actuator
        ``actuators[j]`` (None: actuator j, all N in order), in that order, as if submitted one
        by one at `recv_mono_ns`. False (all counted in ``dropped_overflow``) when the queue
        cannot take them all."""
        v = np.array(values_V, dtype=np.float64).reshape(-1)
        idx = (np.arange(v.size) if actuators is None
               else np.array(actuators, dtype=np.int64).reshape(-1))
        if idx.size != v.size:
            raise ValueError(f"{v.size} values for {idx.size} actuators")
        if v.size == 0:
            return True
        if actuators is not None and not (idx[1:] > idx[:-1]).all() and np.unique(idx).size != idx.size:
            # an actuator twice in one batch: one change after the other, as submitted
            return all([self.submit(x, recv_mono_ns, i) for i, x in zip(idx.tolist(), v.tolist())])
        if self._pending_values + v.size > self._max_pending:
            self.dropped_overflow += int(v.size)
            return False
        self._pending.append((recv_mono_ns, idx, v))
        self._pending_values += int(v.size)
        self._cmd_seq += 1
        if self.lockstep:
            self._wake.set()
        return True

    def request(self, kind: str, arg=None, timeout_s: float = 2.0):
        """Run a control action on the engine thread and wait for its result.

        Kinds: ``reset`` (arg None: all actuators, or an actuator index) → step of the
        reset; ``pause`` (arg bool) → step at which the state is frozen or resumes;
        ``set`` (arg dict of settings) → None. Returns None if the engine did not
        answer within `timeout_s`.
        """
        req = _Request(kind, arg)
        if not self.running:
            self._apply_request(req, time.monotonic_ns())
            return req.result
        self._requests.append(req)
        self._wake.set()
        if not req.done.wait(timeout_s):
            return None
        return req.result

    # -- engine thread ---------------------------------------------------------------
    def _reset_one(self, i: int, k: int) -> None:
        self._plant.reset(i, k0=k)
        self._forget_prev(i)
        self.faults[i] = None
        self.fault_steps[i] = None
        self._faulted[i] = False
        self._drop_pending(i)
        self._last_cmd_mono[i] = _NO_COMMAND
        self._timed_out[i] = False
        self.timeouts[i] = 0
        self.u[i] = self.u0
        self.u_since[i] = k
        with self._lock:
            self.min_gent_run[i] = math.inf
            self.max_err_run[i] = 0.0
            self.margin_run[i] = 0.0
        self.dispatcher.emit(AppliedInput(k, self.u0, "reset", i))
        self.dispatcher.emit(RunEvent("reset", k, time.time_ns(), f"actuator {i}"))

    def _apply_request(self, req: _Request, now: int) -> None:
        k = self._plant.k
        if req.kind == "reset" and req.arg is not None:
            self._reset_one(int(req.arg), k)
            req.result = k
        elif req.kind == "reset":
            was_frozen = self.fault is not None
            self._plant.reset(k0=k)
            self._forget_prev()
            self.fault = None
            self.fault_step = None
            self.faults = [None] * self.n
            self.fault_steps = [None] * self.n
            self._faulted[:] = False
            self._pending.clear()
            self._pending_values = 0
            self._last_cmd_mono[:] = _NO_COMMAND
            self._timed_out[:] = False
            self.timeouts[:] = 0
            self.dropped_overflow = 0
            with self._lock:
                self._reset_stats()
            if self.paused:
                self._pause_start_mono = now
            self.u[:] = self.u0
            self.u_since[:] = k
            if was_frozen:
                # k stood still during the fault: pace on from now (stamps then lag wall time
                # by the time spent faulted, reported as stamp_offset_s)
                self._origin_mono, self._origin_k = now, k
            elif self.running and not self.paused:
                # sim/wall since the reset counts from the time step k was due, not from now
                with self._lock:
                    self._run_mono = self._period_mono = int(self._mono_of_step(k))
            self._emit_applied(k, self._all, self.u.copy(), "reset")
            self.dispatcher.emit(RunEvent("reset", k, time.time_ns()))
            req.result = k
        elif req.kind == "pause":
            want = bool(req.arg)
            if want and not self.paused:
                self.paused = True
                self._pause_start_mono = now
                self.dispatcher.emit(RunEvent("pause", k, time.time_ns()))
            elif not want and self.paused:
                self.paused = False
                with self._lock:
                    if self._pause_start_mono is not None:
                        self.paused_total_ns += now - self._pause_start_mono
                    self._pause_start_mono = None
                self._origin_mono, self._origin_k = now, k
                self.dispatcher.emit(RunEvent("resume", k, time.time_ns()))
            req.result = k
        elif req.kind == "set":
            for key, value in dict(req.arg).items():
                if key == "publish_stride":
                    self.stride = value
                elif key == "command_timeout_s":
                    self.command_timeout_ns = int(round(float(value) * 1e9))
                elif key == "gent_margin":
                    self.gent_margin = float(value)
                elif key == "real_time_factor":
                    self.rtf = float(value)
                    self._origin_mono, self._origin_k = now, k
                else:
                    raise ValueError(f"unknown engine setting `{key}`")
            req.result = None
        req.done.set()

    @property
    def priority(self) -> str:
        """The integration thread's scheduling, as diagnostics report it (`thread_priority`)."""
        return self._priority.label

    @property
    def priority_releases(self) -> int:
        """How often the integration thread gave SCHED_FIFO up since it started, its share of a
        core over a window above the release share (`thread_priority_releases`)."""
        return self._priority.releases

    def _run_guarded(self) -> None:
        name_this_thread()
        self._priority.enter()
        try:
            self._run()
        except Exception as exc:  # keep the node alive and say why the twin stopped
            self.fault = f"internal error in the integration thread: {exc!r}"
            self.fault_step = self._plant.k
            self._log(self.fault)
        finally:
            self._priority.leave()   # the process's workers outlive this engine

    def _awaited(self, now: int) -> bool:
        """Lockstep with a command wait: True once a command came after the last published
        states (or the wait ran out, counted); else waits a little for one (False)."""
        if self._cmd_seq == self._await_seq:
            left = self._await_since + self.command_wait_ns - now
            if left > 0:
                self._wake.wait(min(left * 1e-9, 0.01))
                self._wake.clear()
                return False
            self.command_waits_timed_out += 1
        self._await_seq = None
        self._origin_mono, self._origin_k = time.monotonic_ns(), self._plant.k   # pace from here
        return True

    def _due(self, now: int) -> int:
        k = self._plant.k
        if self.lockstep:
            if self.rtf <= 0:
                return k + self.stride - (k % self.stride)
            return self._origin_k + int((now - self._origin_mono) * self.rtf // self.dt_ns)
        return self._origin_k + (now - self._origin_mono) // self.dt_ns

    def _mono_of_step(self, k: int) -> float:
        if self.lockstep:
            if self.rtf <= 0:
                return time.monotonic_ns()
            return self._origin_mono + (k - self._origin_k) * self.dt_ns / self.rtf
        return self._origin_mono + (k - self._origin_k) * self.dt_ns

    def _step_of_mono(self, t_mono: int) -> int:
        # first step boundary at or after t_mono
        if self.lockstep:
            return self._plant.k
        return self._origin_k + -((self._origin_mono - t_mono) // self.dt_ns)

    def _snapshot(self) -> tuple:
        """(k, ys, fs, us, prev) of the current step: what a state message is made of (us: the
        voltages the membranes get from k on, after the amplifier; prev: λ and U of each
        actuator at step k − 1 when it was kept, else None). Taken when the step is reached:
        a batch that crosses several publish boundaries publishes them after it. The single
        twin's rows are lists, a bank's arrays (N, 5)."""
        ys, fs = self._plant.rows()
        k = self._plant.k
        prev = None
        if self._prev is not None and self._prev[0] == k - 1:
            prev = (self._prev[1], self._prev[2], self.integ.dt_s)
        return (k, ys, fs, self._plant.applied(self.u), prev)

    def _keep_prev(self) -> None:
        """Keep λ and the applied voltages of the current step: the step before the next
        published state, for the step-averaged current of the electrical outputs."""
        self._prev = (self._plant.k, self._plant.stretches(), self._plant.applied(self.u))

    def _track_margin(self, m: np.ndarray) -> None:
        """The breakdown margins `m` of each actuator at a published state (under the voltage
        its membrane gets): the largest of the period and of the run."""
        with self._lock:   # stats() hands the period's array over under the lock
            np.fmax(self.margin_period, m, out=self.margin_period)
            np.fmax(self.margin_run, m, out=self.margin_run)

    def _publish(self, fresh: bool, snap: tuple | None = None) -> None:
        k, ys, fs, us, prev = self._snapshot() if snap is None else snap
        self._published_k = k
        n = self.n
        if n == 1:
            p, v, e = state_arrays(ys[0], fs[0], us[0], self._P)
            d = [tuple(finite_derivative(ys[0], fs[0]))]
            pos, vel, eff = tuple(p), tuple(v), tuple(e)
            per_e = [tuple(e)]
            y_rows = [tuple(ys[0])]
            U = np.array(us, dtype=np.float64)
            values = [output_values(t, ys, us, self._PT, fs, prev=prev) for t in self._output_topics]
        else:   # every actuator at once, bit for bit the single twin's arrays
            Y, U = ys, us
            P4, V4, E4, by_topic = bank_message_arrays(Y, fs, U, self._PT, prev,
                                                       compiled=self._compiled)
            pos, vel, eff = P4.ravel(), V4.ravel(), E4.ravel()
            values = [by_topic[t] for t in self._output_topics]
            d = per_e = y_rows = None
        outputs = {t: v.ravel() for t, v in zip(self._output_topics, values)}
        if fresh:
            if self._margin_col is not None:
                m = values[self._margin_col[0]][:, self._margin_col[1]]
            else:
                m = breakdown_margin(np.asarray(ys, dtype=np.float64)[:, 0], U, self._PT)
            self._track_margin(m)

        def one(i: int) -> ActuatorOut:
            o = tuple(x for v in values for x in v[i].tolist())
            if n == 1:
                return ActuatorOut(y_rows[0], d[0], us[0], per_e[0], o)
            # made only when a per-actuator record is asked for, by the single twin's rule
            f = finite_derivative(Y[i], fs[i])
            return ActuatorOut(tuple(Y[i].tolist()), tuple(f), float(U[i]),
                               tuple(E4[i].tolist()), o)

        def make() -> tuple:
            return tuple(one(i) for i in range(n))

        out = StateOut(k, self.epoch_ns + k * self.dt_ns, fresh, pos, vel, eff, outputs=outputs,
                       u=U, make_actuators=make)
        try:
            self.on_publish(out)
        except Exception as exc:   # publishing after shutdown started, etc.
            self._log(f"state publish failed: {exc!r}")
        self.published += 1
        if self.dispatcher.wants_samples:
            # a sink sees the first actuator unless it asks for all (the dispatcher filters)
            acts = out.actuators if self.dispatcher.wants_all_samples else (one(0),)
            for i, a in enumerate(acts):
                self.dispatcher.emit(Sample(k, k * self.dt_ns * 1e-9, a.u_V, a.y, a.dydt,
                                            a.stresses_Pa, out.stamp_ns, i, a.outputs))

    def _forget_prev(self, i: int | None = None) -> None:
        """The states of actuator `i` (all: None) from now until their next step have no step
        before them (after a reset, or frozen by a fault): their current is U/R_leak, the
        first-row rule of the electrical outputs, as replay expects."""
        if i is None or self._prev is None:
            self._prev = None
            return
        lam = np.array(self._prev[1], dtype=np.float64)
        us = np.array(self._prev[2], dtype=np.float64)
        lam[i] = us[i] = math.nan
        self._prev = (self._prev[0], lam, us)

    def _emit_applied(self, k: int, idx: np.ndarray, values: np.ndarray, cause: str) -> None:
        """Report that actuators `idx` hold `values` from step `k` on: one AppliedInput for the
        single twin, one AppliedInputs record (rows in `idx` order) for a bank."""
        if self.n == 1:
            for v in values.tolist():
                self.dispatcher.emit(AppliedInput(k, v, cause, 0))
        elif idx.size:
            self.dispatcher.emit(AppliedInputs(k, idx, values, cause))

    def _drop_pending(self, i: int) -> None:
        """Forget the queued commands of actuator `i` (it was reset)."""
        kept: collections.deque = collections.deque()
        count = 0
        for recv, idx, v in self._pending:
            if isinstance(idx, np.ndarray):
                m = idx != i
                if m.any():
                    kept.append((recv, idx[m], v[m]))
                    count += int(m.sum())
            elif idx != i:
                kept.append((recv, idx, v))
                count += 1
        self._pending = kept
        self._pending_values = count

    def _set_fault(self, reason: str) -> None:
        """Freeze the whole engine (the single twin, or an internal error)."""
        k = self._plant.k
        self._forget_prev()
        self.fault = reason
        self.fault_step = k
        self._pause_start_mono = None
        self.dispatcher.emit(RunEvent("fault", k, time.time_ns(), reason))
        self._log(f"fault at step {k}: {reason}")

    def _set_actuator_fault(self, i: int, step: int, reason: str) -> None:
        """Freeze actuator `i` of a bank at its last valid state; the others go on."""
        self._plant.freeze(i)
        self._forget_prev(i)
        self.faults[i] = reason
        self._faulted[i] = True
        self.fault_steps[i] = step
        self.dispatcher.emit(RunEvent("fault", step, time.time_ns(), f"actuator {i}: {reason}"))
        self._log(f"fault of actuator {i} at step {step}: {reason}")

    def _frozen_wait(self) -> None:
        # republish the frozen state at the publish rate (wall time), stay responsive
        period_s = self.stride * self.dt_ns * 1e-9 / (self.rtf if self.lockstep and self.rtf > 0 else 1.0)
        self._publish(fresh=False)
        self._wake.wait(max(period_s, 1e-3))
        self._wake.clear()

    def _steps_of_mono(self, t_mono: np.ndarray) -> np.ndarray:
        """:meth:`_step_of_mono` of an array of monotonic times."""
        if self.lockstep:
            return np.full(t_mono.shape, self._plant.k, dtype=np.int64)
        return self._origin_k + -((self._origin_mono - t_mono) // self.dt_ns)

    def _take_commands(self, target: int) -> list[tuple]:
        """The changes of the held voltages due up to step `target`, sorted by step (stable:
        arrival order within a step): ``(step, actuator, value, cause)``, where a command
        batch (:meth:`submit_many`) and the timeouts of one step carry arrays of actuators and
        values."""
        changes: list[tuple] = []
        k = self._plant.k
        # in real time, a change that comes after the state of step k went out holds from
        # k + 1: that state was published with the voltage it had, and the applied-input
        # rows (from which a replay rebuilds each message's voltage) must say the same
        # (lockstep applies a command at the current step, as documented)
        first = k + 1 if (not self.lockstep and k == self._published_k) else k
        keep = []
        while self._pending:
            entry = self._pending.popleft()
            recv, i, v = entry
            ks = max(self._step_of_mono(recv), first)
            if ks > target:
                keep.append(entry)   # for the next iteration
                continue
            changes.append((ks, i, v, "command"))
            if isinstance(i, np.ndarray):
                self._pending_values -= int(i.size)
                self._last_cmd_mono[i] = np.maximum(self._last_cmd_mono[i], recv)
            else:
                self._pending_values -= 1
                self._last_cmd_mono[i] = max(int(self._last_cmd_mono[i]), recv)
            self._timed_out[i] = False
        self._pending.extendleft(reversed(keep))
        if self.command_timeout_ns > 0:
            idx = np.flatnonzero((self._last_cmd_mono != _NO_COMMAND) & ~self._timed_out)
            if idx.size:
                kt = np.maximum(self._steps_of_mono(self._last_cmd_mono[idx]
                                                    + self.command_timeout_ns), first)
                last_cmd_step = np.full(self.n, -1, dtype=np.int64)
                for c in changes:
                    last_cmd_step[c[1]] = np.maximum(last_cmd_step[c[1]], c[0])
                due = (kt <= target) & (kt > last_cmd_step[idx])
                idx, kt = idx[due], kt[due]
                for step in np.unique(kt).tolist():
                    which = idx[kt == step]
                    if self.n == 1:
                        changes.append((step, 0, 0.0, "timeout"))
                    else:
                        changes.append((step, which, np.zeros(which.size), "timeout"))
                self._timed_out[idx] = True
                self.timeouts[idx] += 1
        changes.sort(key=lambda c: c[0])   # stable: arrival order within a step
        return changes

    def _apply_changes(self, changes: list, ci: int, k: int) -> int:
        """Apply every change due at step `k` (the last one of a step wins); next index."""
        while ci < len(changes) and changes[ci][0] <= k:
            _, i, v, cause = changes[ci]
            ci += 1
            if isinstance(i, np.ndarray):
                m = ~self._faulted[i]
                if cause != "timeout":
                    m &= v != self.u[i]
                sel, vals = i[m], v[m]
                self.u[sel] = vals
                self.u_since[sel] = k
                self._emit_applied(k, sel, vals, cause)
            elif (v != self.u[i] or cause == "timeout") and self.faults[i] is None:
                self.u[i] = v
                self.u_since[i] = k
                self.dispatcher.emit(AppliedInput(k, v, cause, i))
        return ci

    @property
    def stride(self) -> int:
        """Steps per published state. Setting it (before the start, or by a live
        ``publish_stride`` request) also sets the wake-ups between boundaries that it implies."""
        return self._stride

    @stride.setter
    def stride(self, value) -> None:
        self._stride = max(1, int(value))
        self._set_wakes(self._stride)

    def _set_wakes(self, stride: int) -> None:
        """The real-time wake-ups between boundaries at publish stride `stride`: the slice and
        the lead, in steps (:data:`_SLICE_S`, :data:`_LEAD_S`; both 0 in lockstep)."""
        self._slice_steps = self._lead_steps = 0
        if self.lockstep:
            return
        self._slice_steps = max(1, int(_SLICE_S * 1e9 // self.dt_ns))
        lead = max(1, int(_LEAD_S * 1e9 // self.dt_ns))
        left = min(stride, self._slice_steps)     # the steps a boundary finds without a lead
        if lead < left and left * self.n > _LEAD_WORK:
            self._lead_steps = lead
            self._slice_steps = max(lead, min(self._slice_steps, stride // 4))

    def _next_wake_step(self) -> int:
        """The step to sleep until: the next publish boundary, or sooner, in real time, the
        first after k of the slices (:data:`_SLICE_S`) counted back from the boundary, or
        from the lead (:data:`_LEAD_S`) before it where there is one, so that a boundary
        finds one slice, or only the lead's steps, left to compute (the lag of a state is
        the compute of a few steps, not of its period's)."""
        k = self._plant.k
        nb = (k // self.stride + 1) * self.stride
        w = nb - self._lead_steps
        if not self._slice_steps or w <= k:
            return nb
        return w - ((w - k - 1) // self._slice_steps) * self._slice_steps

    def _run(self) -> None:
        plant = self._plant
        while not self._stop:
            now = time.monotonic_ns()
            self._priority.update(now)
            while self._requests:
                self._apply_request(self._requests.popleft(), now)
            if self.paused or self.fault is not None:
                self._frozen_wait()
                continue
            if self._await_seq is not None and not self._awaited(now):
                continue
            target = self._due(now)
            if self.lockstep:
                target -= target % self.stride   # lockstep advances by whole publish periods
            # in real time, catch up to the step due now (publishing at each boundary on the
            # way), so a late wake-up delays one state but never leaves sim time behind
            k = plant.k
            if target < self._next_wake_step():
                # the next boundary (or slice) is not due yet: never chase single steps
                self._sleep_until_boundary()
                continue
            cap = k + max(self.stride, int(_MAX_BATCH_S * 1e9 // self.dt_ns))
            capped = target > cap
            target = min(target, cap)
            if self._before_commands is not None:
                self._before_commands()
            changes = self._take_commands(target)
            ci = 0
            to_publish = []
            while plant.k < target:
                k = plant.k
                ci = self._apply_changes(changes, ci, k)
                b = min(target, (k // self.stride + 1) * self.stride)
                if ci < len(changes):
                    b = min(b, changes[ci][0])
                if self._wants_prev and b % self.stride == 0:
                    if b - k > 1:
                        b -= 1          # stop one step short of the published state ...
                    else:
                        self._keep_prev()   # ... and keep the step before it
                failures = plant.advance(self.u, b - k)
                if failures:
                    if plant.freezes_all:
                        self._set_fault(str(failures[0]))
                        break
                    for i, f in sorted(failures.items()):
                        self._set_actuator_fault(i, f.step, str(f))
                if plant.k % self.stride == 0:
                    # the voltage from this step on belongs with the published state
                    ci = self._apply_changes(changes, ci, plant.k)
                    to_publish.append(self._snapshot())
            if plant.k == target:
                # a command due at the batch's last step, when that step is no publish
                # boundary (a late wake-up in real time, or a slice): it holds from there and
                # the next batch starts with it, so no command is taken without being applied
                ci = self._apply_changes(changes, ci, plant.k)
            # sim time has caught up: the lag of each state is measured here, and the states
            # of the boundaries crossed go out right after (their stamps are those of their steps)
            after = time.monotonic_ns()
            seq = self._cmd_seq
            for snap in to_publish:
                self._publish(fresh=True, snap=snap)
            if to_publish and self.command_wait_ns > 0:
                self._await_seq, self._await_since = seq, after   # answers count from here

            # changes mapped beyond a fault are dropped with the run; monitors per iteration
            mg, me = plant.monitors()
            with self._lock:
                self.iterations += 1
                np.minimum(self.min_gent_period, mg, out=self.min_gent_period)
                np.minimum(self.min_gent_run, mg, out=self.min_gent_run)
                np.maximum(self.max_err_period, me, out=self.max_err_period)
                np.maximum(self.max_err_run, me, out=self.max_err_run)
                if not self.lockstep or self.rtf > 0:
                    # the lag figures are those of the published states: a bank's wake-ups
                    # between boundaries publish nothing, and counting them would dilute the
                    # percentiles with their short lags (three of four wake-ups at 500 Hz)
                    for snap in to_publish:
                        lag = max(int(after - self._mono_of_step(snap[0])), 0)
                        b = min(lag // LAG_BIN_NS, LAG_BINS - 1)
                        self.hist_run[b] += 1
                        self.hist_period[b] += 1
                        self.lag_max_run_ns = max(self.lag_max_run_ns, lag)
                        self.lag_max_period_ns = max(self.lag_max_period_ns, lag)
                    if capped or after - self._mono_of_step(plant.k) > self.stride * self.dt_ns:
                        self.overruns += 1
            self._check_margin(mg)
            if self.lockstep and self.rtf <= 0:
                time.sleep(0)   # let the executor thread take the GIL
        self.dispatcher.emit(RunEvent("stop", plant.k, time.time_ns()))

    def _check_margin(self, mg: np.ndarray) -> None:
        """Fault when a Gent denominator fell below `gent_margin` (the engine, or one actuator)."""
        if self.fault is not None:
            return
        for i in np.flatnonzero(mg < self.gent_margin):
            i = int(i)
            reason = (f"approaching the Gent lock: a Gent denominator reached {mg[i]:.4g}, "
                      f"below `gent_margin` = {self.gent_margin:g}")
            if self._plant.freezes_all:
                self._set_fault(reason)
                return
            if self.faults[i] is None:
                self._set_actuator_fault(i, self._plant.k, reason)

    def _sleep_until_boundary(self) -> None:
        t_wake = self._mono_of_step(self._next_wake_step())
        # time.sleep costs less CPU per wake-up than Event.wait here; sleep in slices
        # of at most 10 ms so that requests and stop are seen soon at low publish rates
        while not self._wake.is_set():
            wait_ns = t_wake - time.monotonic_ns()
            if wait_ns <= 0:
                break
            time.sleep(min(wait_ns * 1e-9, 0.01))
        self._wake.clear()
