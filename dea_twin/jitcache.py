"""Whether numba will compile a kernel now or load it from its on-disk cache, and saying so.

The kernels are ``numba.njit(cache=True)`` functions: the first call of a process loads
machine code from the cache (about a second), or, when the cache holds none for this
source and machine (a fresh install, an edited kernel, another CPU), compiles it, which
takes tens of seconds on a small machine. :func:`uncached` answers the question from
numba's own cache index (the same file, source stamp and codegen key that numba checks
before it compiles), so a command can say "compiling" only when it is true.
:class:`CompileNotice` prints that line and, on a terminal, the seconds elapsed;
:func:`warm_up` runs an integrator's first step under it (the node's configure, however
it is triggered) and :func:`kernels_for` says which kernels that step needs: a single
twin never compiles the bank's, a bank never the single twin's.

Where the cache lives. numba writes it beside the source (``dea_twin/__pycache__``) when
that is writable, else in the user's cache directory (``~/.cache/numba``); where neither
is (a read-only install under a read-only home), :func:`ensure_cache_dir`, called when
``dea_twin`` is imported, points ``NUMBA_CACHE_DIR`` at a directory under the system's
temporary directory, so a first run compiles once and later runs load instead of numba
refusing to import the kernels. An explicit ``NUMBA_CACHE_DIR`` always wins.
``dea-twin warmup`` compiles every kernel ahead of a first run, side by side.
"""
from __future__ import annotations

import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Callable, Iterable

__all__ = ["uncached", "CompileNotice", "COLD_COMPILE_S", "kernels_for", "warm_up",
           "ensure_cache_dir", "cache_dir_fallback", "WARM", "warm"]

_PACKAGE = Path(__file__).resolve().parent


def _writable(d: Path) -> bool:
    """Whether a file can be created in `d` (created if missing): tried, not guessed (root
    passes every permission check, a read-only mount still refuses)."""
    try:
        d.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(dir=d, prefix=".dea_twin_probe_")
        os.close(fd)
        os.unlink(name)
        return True
    except OSError:
        return False


def _user_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "numba"


def cache_dir_fallback(package_dir: Path, user_cache_dir: Path, env=None) -> str | None:
    """The ``NUMBA_CACHE_DIR`` to set, or None: None when the environment names one, or when
    numba can write beside the sources (`package_dir`'s ``__pycache__``) or in
    `user_cache_dir`; else a per-user directory under the temporary directory."""
    env = os.environ if env is None else env
    if env.get("NUMBA_CACHE_DIR"):
        return None
    if _writable(Path(package_dir) / "__pycache__") or _writable(Path(user_cache_dir)):
        return None
    uid = os.getuid() if hasattr(os, "getuid") else "user"
    return os.path.join(tempfile.gettempdir(), f"dea_twin-numba-cache-{uid}")


def ensure_cache_dir() -> str | None:
    """Set ``NUMBA_CACHE_DIR`` where numba would find no writable cache location (see the
    module's text); returns the directory set, or None. Cheap: two probes, once."""
    d = cache_dir_fallback(_PACKAGE, _user_cache_dir())
    if d is None:
        return None
    os.environ["NUMBA_CACHE_DIR"] = d
    cfg = sys.modules.get("numba.core.config")
    if cfg is not None:            # numba already imported: its config was read already
        cfg.CACHE_DIR = d
    return d

#: Cold compiles measured on the project's 2-core machine (numba 0.68; a fresh clone: the first
#: demo 20 s, the first 8-actuator demo 55 s, the observer's filter kernels 6 s more, the fit's
#: sensitivity kernel 18 s; several times that on a loaded machine), per kernel: what
#: CompileNotice quotes as "~N s".
COLD_COMPILE_S = {"twin": 20.0, "bank": 35.0, "observer": 6.0, "sensitivity": 18.0}


def _has_machine_code(dispatcher) -> bool:
    """True when the cache index of `dispatcher` is fresh (this numba, this source file's
    stamp) and holds an overload compiled for this machine's codegen."""
    cache = getattr(dispatcher, "_cache", None)
    index_file = getattr(cache, "_cache_file", None)
    if index_file is None:        # not a caching dispatcher: nothing to load, compiles always
        return False
    try:
        overloads = index_file._load_index()   # {} when missing, stale or of another numba
        magic = dispatcher.targetctx.codegen().magic_tuple()
    except Exception:             # an unreadable index: numba would compile
        return False
    return any(isinstance(key, tuple) and len(key) > 1 and key[1] == magic for key in overloads)


def uncached(dispatchers: Iterable) -> list[str]:
    """Names of the numba `dispatchers` whose first call will compile rather than load
    cached machine code. Plain Python functions (numba missing or disabled) are never
    compiled and are left out."""
    out = []
    for d in dispatchers:
        if getattr(d, "py_func", None) is None:   # not a numba dispatcher
            continue
        if not _has_machine_code(d):
            out.append(d.py_func.__qualname__)
    return out


#: CompileNotice blocks open now: a warm-up inside one (a demo configuring its node) says no
#: more than the block around it.
_OPEN = 0


class CompileNotice:
    """Say that the kernels are being compiled while the `with` block runs, when they are.

    Prints ``PROG: compiling the numba kernels (NAMES), once: ~N s on a 2-core machine;
    later runs load them from the cache`` before the block and ``PROG: compiled in X s``
    after it, when a kernel was compiled (a block that fails before calling one, e.g. on a
    bad configuration, says no more). On a terminal (`stream` is a TTY) a short line in
    between counts the seconds, rewritten in place every second and erased at the end.
    Prints nothing when nothing is to be compiled.
    """

    def __init__(self, prog: str, dispatchers: Iterable, estimate_s: float,
                 print_fn: Callable[..., None] = print, stream=None) -> None:
        self.prog = prog
        dispatchers = list(dispatchers)
        self.names = uncached(dispatchers)
        self._cold = [d for d in dispatchers if getattr(d, "py_func", None) is not None
                      and d.py_func.__qualname__ in self.names]
        self.estimate_s = estimate_s
        self.print_fn = print_fn
        self.stream = sys.stderr if stream is None else stream
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = 0.0

    @property
    def compiling(self) -> bool:
        return bool(self.names)

    def _head(self) -> str:
        return (f"{self.prog}: compiling the numba kernels ({', '.join(self.names)}), once: "
                f"~{self.estimate_s:.0f} s on a 2-core machine; later runs load them from "
                "the cache")

    def _tick(self) -> None:
        while not self._done.wait(1.0):
            self.stream.write(f"\r  compiling ... {time.monotonic() - self._t0:3.0f} s\033[K")
            self.stream.flush()

    def __enter__(self) -> "CompileNotice":
        global _OPEN
        _OPEN += 1
        if not self.compiling:
            return self
        self._t0 = time.monotonic()
        self.print_fn(self._head(), flush=True)
        if _isatty(self.stream):
            self._thread = threading.Thread(target=self._tick, name="dea_twin-compile",
                                            daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        global _OPEN
        _OPEN -= 1
        if not self.compiling:
            return
        self._done.set()
        if self._thread is not None:
            self._thread.join()
            self.stream.write("\r\033[K")   # erase the counter line
            self.stream.flush()
        # a block that failed before the first call (a bad configuration) compiled nothing
        if any(getattr(d, "signatures", True) for d in self._cold):
            self.print_fn(f"{self.prog}: compiled in {time.monotonic() - self._t0:.1f} s",
                          flush=True)


def _isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def kernels_for(integ) -> list:
    """The numba dispatchers the first step of `integ` compiles or loads: the single twin's
    kernel (behind an amplifier, its amplifier loop), or for a bank the bank kernel and the
    loop that makes its message arrays (a bank of one: the scalar kernel and the single
    twin's arrays); none on the python backend, which compiles nothing."""
    from . import kernel
    if getattr(integ, "backend", "numba") != "numba":
        return []
    if hasattr(integ, "n_actuators"):
        if getattr(integ, "route", "") == "scalar":   # one actuator: the single twin's arrays
            return [kernel.run]
        from .bank import kernel as bank_kernel
        return [bank_kernel.run_bank, bank_kernel.message_rows]
    return [integ.held_kernel]


def observer_kernels() -> list:
    """The self-sensing observer's filter kernels (what its first run compiles or loads)."""
    from .observer import _kernels as K
    return [K.aug_jacobian, K.propagate_cov, K.joseph_update, K.is_spd, K.symmetrize]


def warm_up(integ, *, prog: str, print_fn: Callable[..., None] = print,
            observer: Callable[[], None] | None = None) -> None:
    """One step of `integ` from its initial state, then back to step 0: what compiles (or
    loads) its kernels before a clock starts, said while it compiles (:class:`CompileNotice`).

    `observer`, when given, warms the observer's filter kernels inside the same notice
    (:func:`observer_kernels`, named after the twin's)."""
    import numpy as np
    bank = hasattr(integ, "n_actuators")
    estimate = COLD_COMPILE_S["bank" if bank and getattr(integ, "route", "") != "scalar"
                              else "twin"]
    kernels = kernels_for(integ)
    if observer is not None:
        kernels += observer_kernels()
        estimate += COLD_COMPILE_S["observer"]
    with CompileNotice(prog, kernels if _OPEN == 0 else [],   # inside a notice: said already
                       estimate, print_fn=print_fn):
        integ.advance_held(np.zeros(integ.n_actuators) if bank else 0.0, 1)
        warm_margin()
        if bank:
            from .bank import kernel as bank_kernel
            if bank_kernel.message_rows in kernels:   # a bank of several, compiled
                warm_bank_messages()
        if observer is not None:
            observer()
    integ.reset(k0=0)


def warm_margin() -> None:
    """Compile (or load) the breakdown margin's loop (:func:`dea_twin.kernel.pow_each`, a
    second at most), which the first electrical message of a node calls: before its clock."""
    import numpy as np

    from . import kernel
    kernel.pow_each(np.ones(1), np.ones(1), np.empty(1))


def warm_bank_messages() -> None:
    """Compile (or load) the loop that makes a bank's message arrays
    (:func:`dea_twin.bank.kernel.message_rows`, a second at most), which a bank node's first
    state calls: before its clock. Called through
    :func:`dea_twin.runtime.layout.bank_message_arrays`, which hands it the one signature."""
    import numpy as np

    from .model import P_SIZE
    from .runtime.layout import bank_message_arrays
    n = 2
    bank_message_arrays(np.ones((n, 5)), np.zeros((n, 5)), np.ones(n), np.ones((P_SIZE, n)))


#: What ``dea-twin warmup`` compiles, one process each: name -> what it covers.
WARM = {"twin": "the single twin (held and waveform inputs, amplifier)",
        "bank": "a bank of actuators",
        "observer": "the self-sensing observer"}


def warm(which: str) -> None:
    """Compile (or load) the kernels of `which` (:data:`WARM`) with the calls the node,
    ``simulate`` and the demos make."""
    import numpy as np

    from .config import resolve
    p = resolve("vhb4910").params
    if which == "twin":
        from .integrate import FixedStepDP5
        from .signals import parse_waveform
        ig = FixedStepDP5(p, 1e-4)
        ig.advance_held(3000.0, 50)
        ig.advance_held(np.full(50, 2000.0), stride=7, store_err=True)
        sine = parse_waveform("sine:offset=2000,amplitude=2000,freq=1")
        ig.advance_waveform(sine, 50, stride=10, store_err=True)
        ig.advance_waveform(sine, 50)                   # nothing recorded: one compiled call
        amp = FixedStepDP5(p.replace(amplifier_slew_V_s=1e6), 1e-4)
        amp.advance_held(3000.0, 20)
        warm_margin()
    elif which == "bank":
        from .bank import BankIntegrator
        bank = BankIntegrator([p, p.replace(mu_alpha_Pa=16000.0)], 1e-4)
        bank.advance_held(np.array([1000.0, 2000.0]), 50)
        bank.advance_held(np.array([3000.0, 0.0]), 50, stride=10)
        bank.advance_held(np.full((20, 2), 1500.0), stride=10)      # a voltage per step
        amp = BankIntegrator([p.replace(amplifier_current_A=2e-4), p], 1e-4)
        amp.advance_held(np.array([3000.0, 2000.0]), 20)             # behind an amplifier
        warm_margin()
        warm_bank_messages()
    elif which == "observer":
        from .model import pack
        from .observer import _kernels as K
        y = np.array([3.05, 0.0, 3.0, 3.0, 3.0])
        A = np.zeros((7, 7))
        K.aug_jacobian(y, 2000.0, pack(p), np.array([0, 1], dtype=np.int64), np.ones(2), A)
        C = np.eye(7)
        K.propagate_cov(A, np.full(7, 1e-6), 1e-4, 20, C)
        K.joseph_update(np.zeros(7), C, 0.1, 1e-6)
        K.is_spd(C)
    else:
        raise ValueError(f"unknown kernel set {which!r} (known: {', '.join(WARM)})")


def _dispatchers(which: str) -> list:
    """The kernels :func:`warm` (`which`) compiles, for :func:`uncached`."""
    if which == "twin":
        from . import kernel
        return [kernel.run_held_ws7, kernel.run, kernel.run_amp, kernel.wave_commands]
    if which == "bank":
        from .bank import kernel as bank_kernel
        return [bank_kernel.run_bank, bank_kernel.message_rows]
    from .observer import _kernels as K
    return [K.aug_jacobian, K.propagate_cov, K.joseph_update, K.is_spd]


def _warm_one(which: str) -> None:   # the child process of `dea-twin warmup`
    todo = uncached(_dispatchers(which))
    t0 = time.monotonic()
    warm(which)
    how = "compiled" if todo else "loaded from the cache"
    print(f"{which}: {how} in {time.monotonic() - t0:.1f} s", flush=True)


def warmup_command(only: Iterable[str], print_fn: Callable[..., None] = print) -> int:
    """``dea-twin warmup``: compile the kernel sets `only` (:data:`WARM`), one process each,
    side by side; 0 when all succeeded, 1 otherwise."""
    import subprocess
    only = list(only)
    where = os.environ.get("NUMBA_CACHE_DIR") or f"{_PACKAGE}/**/__pycache__ (else ~/.cache/numba)"
    print_fn(f"dea-twin warmup: compiling what is not cached yet ({', '.join(only)}), side by side; "
             f"numba's cache: {where}", flush=True)
    t0 = time.monotonic()
    procs = {w: subprocess.Popen([sys.executable, "-c", "import sys; from dea_twin.jitcache import "
                                  "_warm_one; _warm_one(sys.argv[1])", w],
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for w in only}
    bad = 0
    for w, p in procs.items():
        out, _ = p.communicate()
        lines = [ln for ln in out.splitlines() if ln.strip()]
        if p.returncode == 0 and lines:
            print_fn(f"  {lines[-1]}", flush=True)
        else:
            bad += 1
            print_fn(f"  {w}: failed (exit {p.returncode}): {lines[-1] if lines else 'no output'}",
                     flush=True)
    print_fn(f"dea-twin warmup: done in {time.monotonic() - t0:.1f} s", flush=True)
    return 1 if bad else 0
