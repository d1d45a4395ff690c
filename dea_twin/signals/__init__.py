"""Voltage waveforms U(t), parsed from ``KIND:key=value,...`` spec strings.

Each waveform is a frozen object that the fixed-step kernel evaluates at the
Runge–Kutta stage times. Waveforms with edges or kinks (step, square, triangle,
piecewise-linear) are made of smooth *pieces*; the kernel picks the piece of
each step at the step's midpoint and evaluates it at every stage, so an edge
that falls on a step boundary costs no accuracy, and :meth:`Waveform.breakpoints`
lists the edges so that the scipy reference can split its time span there.

Kinds and keys (volts, seconds, hertz, radians)::

    constant:value=V
    step:level=V[,at=S][,base=V]                   base before `at`, level from `at` on
    sine:amplitude=V,freq=HZ[,offset=V][,phase=RAD]  offset + amplitude·sin(2π·freq·t + phase)
    square:amplitude=V,freq=HZ[,offset=V][,duty=D]   offset + amplitude for the first duty·T of each period, offset − amplitude after
    triangle:amplitude=V,freq=HZ[,offset=V]          starts at offset rising, peak at T/4, trough at 3T/4
    chirp:amplitude=V,f0=HZ,f1=HZ,t1=S[,offset=V]    linear chirp, frequency f0 at t = 0 and f1 at t = t1
    csv:path=FILE                                    piecewise-linear through the rows `t,U` of FILE
"""
from __future__ import annotations

import csv
import functools
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import kernel as _k

__all__ = ["Waveform", "WaveformError", "parse_waveform", "constant", "KINDS",
           "DEFAULT_WAVEFORM"]

#: The paper's excitation: 0–4 kV at 0.1 Hz, starting at 2 kV (U jumps at t = 0⁺).
DEFAULT_WAVEFORM = "sine:offset=2000,amplitude=2000,freq=0.1"


class WaveformError(ValueError):
    """A waveform spec is malformed; the message names the key and the remedy."""


# kind -> (code, [(key, default or None if required)], slot order in WP)
KINDS: dict[str, tuple[int, tuple[tuple[str, float | None], ...]]] = {
    "constant": (_k.W_CONSTANT, (("value", None),)),
    "step": (_k.W_STEP, (("level", None), ("at", 0.0), ("base", 0.0))),
    "sine": (_k.W_SINE, (("offset", 0.0), ("amplitude", None), ("freq", None), ("phase", 0.0))),
    "square": (_k.W_SQUARE, (("offset", 0.0), ("amplitude", None), ("freq", None), ("duty", 0.5))),
    "triangle": (_k.W_TRIANGLE, (("offset", 0.0), ("amplitude", None), ("freq", None))),
    "chirp": (_k.W_CHIRP, (("offset", 0.0), ("amplitude", None), ("f0", None), ("f1", None),
                           ("t1", None))),
    "csv": (_k.W_PWL, (("path", None),)),
}


@functools.cache
def _pure():
    """The pure-Python kernel, looked up once: the reference solver evaluates a waveform
    through it at every right-hand side call."""
    from ..integrate import pure_kernel
    return pure_kernel()


@dataclass(frozen=True)
class Waveform:
    """A voltage waveform (V) as data for the kernel.

    Attributes
    ----------
    kind : str
        One of :data:`KINDS`.
    values : dict
        The resolved keys of the spec (defaults filled in).
    code : int
        Kernel waveform code.
    wp : ndarray
        Parameter slots read by the kernel.
    table_t_s, table_u_V : ndarray
        Breakpoint table of the piecewise-linear kind (length 1 dummies otherwise).
    """

    kind: str
    values: dict
    code: int
    wp: np.ndarray = field(repr=False)
    table_t_s: np.ndarray = field(repr=False)
    table_u_V: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        # plain-list copies for the pure-Python evaluator (numpy scalars are slow there)
        object.__setattr__(self, "_lists", (self.wp.tolist(), self.table_t_s.tolist(),
                                            self.table_u_V.tolist(), int(self.table_t_s.shape[0])))

    @property
    def spec(self) -> str:
        """Canonical spec string that parses back to this waveform."""
        body = ",".join(f"{k}={v}" for k, v in self.values.items())
        return f"{self.kind}:{body}"

    @property
    def n_table(self) -> int:
        return int(self.table_t_s.shape[0])

    def piece(self, t_ref_s: float) -> int:
        """Index of the smooth piece containing `t_ref_s`."""
        wp, tt, _, n = self._lists
        return _pure().wave_piece(self.code, wp, tt, n, float(t_ref_s))

    def value_on_piece(self, piece: int, t_s: float) -> float:
        """U (V) at `t_s` on the given piece (the kernel's own evaluation)."""
        wp, tt, tu, n = self._lists
        return _pure().wave_eval(self.code, wp, tt, tu, n, piece, float(t_s))

    def __call__(self, t_s):
        """U (V) at time(s) `t_s`, right-continuous at edges. Accepts scalars or arrays."""
        pk = _pure()
        wp, tt, tu, n = self._lists
        arr = np.asarray(t_s, dtype=np.float64)
        flat = [pk.wave_eval(self.code, wp, tt, tu, n, pk.wave_piece(self.code, wp, tt, n, t), t)
                for t in arr.ravel().tolist()]
        out = np.array(flat, dtype=np.float64).reshape(arr.shape)
        return float(out) if out.ndim == 0 else out

    def breakpoints(self, t0_s: float, t1_s: float) -> list[float]:
        """Times in the open interval (t0, t1) where U or dU/dt jumps, sorted."""
        v = self.values
        pts: list[float] = []
        if self.kind == "step":
            pts = [v["at"]]
        elif self.kind in ("square", "triangle"):
            f = v["freq"]
            fracs = (0.0, v["duty"]) if self.kind == "square" else (0.25, 0.75)
            n0 = math.floor(t0_s * f) - 1
            n1 = math.ceil(t1_s * f) + 1
            if n1 - n0 > 10_000_000:
                raise WaveformError(f"{self.kind} wave has too many edges in [{t0_s}, {t1_s}]")
            pts = [(n + fr) / f for n in range(n0, n1 + 1) for fr in fracs]
        elif self.kind == "csv":
            pts = self.table_t_s.tolist()
        return sorted({p for p in pts if t0_s < p < t1_s})

    def bounds(self) -> tuple[float, float]:
        """(min U, max U) over all time (V)."""
        v = self.values
        if self.kind == "constant":
            return v["value"], v["value"]
        if self.kind == "step":
            return min(v["level"], v["base"]), max(v["level"], v["base"])
        if self.kind == "csv":
            return float(self.table_u_V.min()), float(self.table_u_V.max())
        a = abs(v["amplitude"])
        return v["offset"] - a, v["offset"] + a

    @property
    def max_abs_V(self) -> float:
        lo, hi = self.bounds()
        return max(abs(lo), abs(hi))

    @property
    def period_s(self) -> float | None:
        """Period (s) of a periodic waveform, else ``None``."""
        if self.kind in ("sine", "square", "triangle"):
            return 1.0 / self.values["freq"]
        return None


def _number(kind: str, key: str, text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise WaveformError(f"`{key}` of {kind} waveform must be a number, got {text!r}") from None
    if not math.isfinite(x):
        raise WaveformError(f"`{key}` of {kind} waveform must be finite, got {text!r}")
    return x


def _read_table(path_text: str) -> tuple[np.ndarray, np.ndarray]:
    path = Path(path_text).expanduser()
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise WaveformError(f"cannot read `path` of csv waveform {str(path)!r}: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise WaveformError(f"`path` of csv waveform {str(path)!r} is not UTF-8 text "
                            f"(byte {exc.start})") from None
    except ValueError as exc:   # e.g. a NUL byte in the path
        raise WaveformError(f"cannot read `path` of csv waveform {str(path)!r}: {exc}") from None
    ts: list[float] = []
    us: list[float] = []
    for lineno, row in enumerate(csv.reader(text.splitlines()), start=1):
        if not row or all(not c.strip() for c in row) or row[0].lstrip().startswith("#"):
            continue
        if len(row) < 2:
            raise WaveformError(f"{path}:{lineno}: expected two columns `t,U`, got {row!r}")
        try:
            t, u = float(row[0]), float(row[1])
        except ValueError:
            if not ts and lineno == 1:
                continue  # header line
            raise WaveformError(f"{path}:{lineno}: `t,U` must be numbers, got {row[:2]!r}") from None
        if not (math.isfinite(t) and math.isfinite(u)):
            raise WaveformError(f"{path}:{lineno}: `t,U` must be finite, got {row[:2]!r}")
        if ts and t < ts[-1]:
            raise WaveformError(f"{path}:{lineno}: times must not decrease ({t} after {ts[-1]})")
        ts.append(t)
        us.append(u)
    if not ts:
        raise WaveformError(f"csv waveform {str(path)!r} has no `t,U` rows")
    return np.array(ts), np.array(us)


def _build(kind: str, values: dict) -> Waveform:
    code, keys = KINDS[kind]
    dummy = np.zeros(1)
    if kind == "csv":
        tt, tu = _read_table(values["path"])
        return Waveform(kind, values, code, np.zeros(1), tt, tu)
    wp = np.array([values[k] for k, _ in keys], dtype=np.float64)
    return Waveform(kind, values, code, wp, dummy, dummy.copy())


def _validate(kind: str, v: dict) -> None:
    for key in ("freq", "f0", "f1"):
        if key in v and v[key] <= 0.0:
            raise WaveformError(f"`{key}` of {kind} waveform must be positive (Hz), got {v[key]}")
    if "t1" in v and v["t1"] <= 0.0:
        raise WaveformError(f"`t1` of chirp waveform must be positive (s), got {v['t1']}")
    if "amplitude" in v and not (math.isfinite(v["offset"] + abs(v["amplitude"]))
                                 and math.isfinite(v["offset"] - abs(v["amplitude"]))):
        raise WaveformError(f"`offset` ± `amplitude` of {kind} waveform overflows "
                            f"({v['offset']!r} ± {v['amplitude']!r})")
    if kind == "square" and not (0.0 < v["duty"] < 1.0):
        raise WaveformError(f"`duty` of square waveform must lie in (0, 1), got {v['duty']}")


def parse_waveform(spec: str) -> Waveform:
    """Parse a ``KIND:key=value,...`` spec into a :class:`Waveform`.

    Raises
    ------
    WaveformError
        For an unknown kind or key, a missing required key, or a bad value.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise WaveformError("waveform spec must be a non-empty string like "
                            "'sine:offset=2000,amplitude=2000,freq=0.1'")
    kind, _, body = spec.strip().partition(":")
    kind = kind.strip().lower()
    if kind not in KINDS:
        raise WaveformError(f"unknown waveform kind {kind!r}; known kinds: {', '.join(KINDS)}")
    _, keys = KINDS[kind]
    allowed = dict(keys)
    given: dict[str, str] = {}
    if body.strip():
        for item in body.split(","):
            key, eq, text = item.partition("=")
            key = key.strip().lower()
            if not eq or not key:
                raise WaveformError(f"malformed item {item!r} in {kind} waveform: expected key=value")
            if key not in allowed:
                raise WaveformError(f"unknown key `{key}` for {kind} waveform; "
                                    f"allowed: {', '.join(allowed)}")
            if key in given:
                raise WaveformError(f"key `{key}` given twice in {kind} waveform")
            given[key] = text.strip()
    values: dict = {}
    for key, default in keys:
        if key in given:
            values[key] = given[key] if kind == "csv" else _number(kind, key, given[key])
        elif default is None:
            raise WaveformError(f"{kind} waveform needs `{key}` (keys: "
                                f"{', '.join(k + ('' if d is None else f'={d:g}') for k, d in keys)})")
        else:
            values[key] = default
    _validate(kind, values)
    return _build(kind, values)


def constant(value_V: float) -> Waveform:
    """A constant voltage."""
    return _build("constant", {"value": float(value_V)})
