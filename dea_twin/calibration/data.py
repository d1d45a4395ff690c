"""Measured data for calibration: tensile-test CSVs, actuator CSVs and bags.

Every file becomes a :class:`Dataset` in SI units: a time base, the input the
model is driven by (stretch for a tensile test, voltage for an actuator run) and
the measured output the model must reproduce (nominal stress, or stretch).

Columns are recognised by name (case-insensitive; the unit as a suffix
``_kPa``, `` (kPa)`` or `` [kPa]``):

=============  =========================================================  ==============
role           names                                                      units
=============  =========================================================  ==============
time           ``t``, ``time``                                            s (default), ms, min
stretch        ``stretch``, ``lambda``                                    –
strain         ``strain`` (engineering, λ − 1)                            –, pct, %
displacement   ``displacement``, ``extension`` (needs the gauge length)   mm, m
stress         ``nominal_stress``, ``stress``                             Pa, kPa, MPa (required)
force          ``force``, ``load`` (needs the cross-section area)         N, kN
voltage        ``u``, ``voltage``                                         V (default), kV
=============  =========================================================  ==============

A file with a voltage column is an actuator run (``t, U, lambda``); one with a
stress or force column is a tensile test (``t, stretch, stress``). ``.mcap``
files are bags: the twin's own (applied inputs and states) or any bag with a
Float64/JointState voltage topic and stretch topic.

Rows with a missing or non-numeric value are dropped and reported in
:attr:`Dataset.notes`; everything else that is wrong (no rows, unknown columns,
a stress without unit, time that does not increase) raises :class:`DataError`
with one line that names the file and the remedy.
"""
from __future__ import annotations

import csv
import math
import os
import re
from dataclasses import dataclass, field

import numpy as np

from ..runtime.layout import held_voltages

__all__ = ["DataError", "Dataset", "DataOptions", "read_dataset", "parse_file_spec",
           "parse_columns", "TENSILE", "ACTUATOR"]

TENSILE = "tensile"
ACTUATOR = "actuator"


class DataError(ValueError):
    """A data file cannot be used; the message names the file and the remedy."""


@dataclass
class Dataset:
    """One measured run, in SI units.

    Attributes
    ----------
    name : str
        Label (the file name).
    kind : {"tensile", "actuator"}
    t_s : ndarray, shape (n,)
        Sample times, strictly increasing.
    drive : ndarray, shape (n,)
        Input at the samples: stretch (tensile) or voltage in V (actuator).
    measured : ndarray, shape (n,)
        Output at the samples: nominal stress in Pa (tensile) or stretch (actuator).
    unit : str
        Unit in which the output is reported ("kPa", "MPa", "Pa" or "-").
    unit_scale : float
        SI value of one `unit` (1000 for kPa).
    weight : float
        Weight of the file in the fit (multiplies its residuals squared).
    held : tuple or None
        How the voltage between samples is known. ``None``: piecewise linear through
        the samples (CSV). ``("steps", dt_s, u_steps, sample_steps)``: the exact
        per-step voltages of a twin bag from the first sample on, and the step index
        of each sample. ``("zoh", t_s, u_V)``: commands held from their times on.
    notes : list of str
        What was dropped or assumed while reading.
    mask : ndarray of bool or None
        Samples that enter the fit; outliers found after a first fit are masked out
        (they stay in the history that drives the model).
    """

    name: str
    kind: str
    t_s: np.ndarray
    drive: np.ndarray
    measured: np.ndarray
    unit: str
    unit_scale: float
    weight: float = 1.0
    path: str = ""
    held: tuple | None = None
    notes: list = field(default_factory=list)
    mask: np.ndarray | None = None      # samples used in the fit (None: all)

    @property
    def n(self) -> int:
        return int(self.t_s.size)

    @property
    def used(self) -> np.ndarray:
        """Boolean mask of the samples that enter the fit (outliers excluded)."""
        return np.ones(self.n, bool) if self.mask is None else self.mask

    def output_in_unit(self, values_si) -> np.ndarray:
        return np.asarray(values_si) / self.unit_scale


@dataclass(frozen=True)
class DataOptions:
    """How to read files: mapping of columns, geometry for force/displacement, bag topics."""

    columns: dict = field(default_factory=dict)     # canonical name -> column in the file
    area_mm2: float | None = None
    gauge_length_mm: float | None = None
    voltage_topic: str | None = None
    stretch_topic: str | None = None
    stress_unit: str = "kPa"                        # unit for reports when the data are in force


_UNIT_RE = re.compile(r"^(?P<base>.*?)\s*(?:[\[(]\s*(?P<u1>[^\])]*)\s*[\])]|_(?P<u2>[A-Za-z%]+))?\s*$")

_TIME_UNITS = {"": 1.0, "s": 1.0, "sec": 1.0, "ms": 1e-3, "min": 60.0}
_STRESS_UNITS = {"pa": (1.0, "Pa"), "kpa": (1e3, "kPa"), "mpa": (1e6, "MPa")}
_FORCE_UNITS = {"n": 1.0, "kn": 1e3}
_DISP_UNITS = {"mm": 1e-3, "m": 1.0}
_VOLT_UNITS = {"": 1.0, "v": 1.0, "kv": 1e3}
_STRAIN_UNITS = {"": 1.0, "pct": 0.01, "%": 0.01, "percent": 0.01}

_KNOWN_UNITS = frozenset({*_TIME_UNITS, *_STRESS_UNITS, *_FORCE_UNITS, *_DISP_UNITS,
                           *_VOLT_UNITS, *_STRAIN_UNITS})

_ROLES = {
    "time": ("t", "time"),
    "stretch": ("stretch", "lambda", "λ"),
    "strain": ("strain", "eng_strain", "engineering_strain"),
    "displacement": ("displacement", "extension", "elongation"),
    "stress": ("nominal_stress", "stress", "engineering_stress"),
    "force": ("force", "load"),
    "voltage": ("u", "voltage"),
}


def _split_name(name: str) -> tuple[str, str]:
    """(base, unit) of a column name: ``stress_kPa`` -> ("stress", "kpa"), lower-cased."""
    text = name.strip()
    m = _UNIT_RE.match(text)
    base, unit = text, ""
    if m:
        u = m.group("u1") if m.group("u1") is not None else m.group("u2")
        if u is not None:
            cand = m.group("base").strip()
            # a suffix is a unit only if the base is a known role name and, for an `_x`
            # suffix, a known unit (the twin's `stress_elec`, `stress_b1` are not stresses
            # of a tensile test)
            if any(cand.lower() in names for names in _ROLES.values()) and (
                    m.group("u1") is not None or u.strip().lower() in _KNOWN_UNITS):
                base, unit = cand, u.strip()
    return base.lower(), unit.lower()


def _role_of(base: str) -> str | None:
    for role, names in _ROLES.items():
        if base in names:
            return role
    return None


def parse_columns(text: str | None) -> dict:
    """``--columns`` value ``canonical=column,...`` as a dict (canonical name -> file column)."""
    out: dict[str, str] = {}
    if not text:
        return out
    for item in text.split(","):
        if not item.strip():
            continue
        key, eq, col = item.partition("=")
        if not eq or not key.strip() or not col.strip():
            raise DataError(f"`--columns` items must be NAME=COLUMN (e.g. "
                            f"nominal_stress_kPa=Spannung), got {item!r}")
        base, _ = _split_name(key)
        if _role_of(base) is None:
            raise DataError(f"`--columns`: {key.strip()!r} is not a known column name; use one of "
                            "t_s, stretch, strain, displacement_mm, nominal_stress_kPa (or _Pa, "
                            "_MPa), force_N, U_V, lambda")
        out[key.strip()] = col.strip()
    return out


def parse_file_spec(spec: str) -> tuple[str, dict]:
    """``PATH[:key=value,...]`` -> (path, options); keys ``kind`` and ``weight``."""
    path, opts = spec, {}
    head, sep, tail = spec.rpartition(":")
    if sep and "=" in tail and head:
        path = head
        for item in tail.split(","):
            key, eq, val = item.partition("=")
            key = key.strip().lower()
            if not eq or key not in ("kind", "weight"):
                raise DataError(f"{spec}: per-file options are kind=tensile|actuator and "
                                f"weight=W, got {item!r}")
            if key == "kind":
                if val.strip() not in (TENSILE, ACTUATOR):
                    raise DataError(f"{spec}: kind must be tensile or actuator, got {val!r}")
                opts["kind"] = val.strip()
            else:
                try:
                    w = float(val)
                except ValueError:
                    w = math.nan
                if not (math.isfinite(w) and w > 0):
                    raise DataError(f"{spec}: weight must be a positive number, got {val!r}")
                opts["weight"] = w
    return path, opts


def read_dataset(spec: str, options: DataOptions | None = None, *, kind: str | None = None,
                 weight: float | None = None, kind_hint: str | None = None) -> Dataset:
    """Read one file (CSV or MCAP bag) named by `spec` (``PATH[:kind=...,weight=...]``).

    `kind` is required of the file; `kind_hint` is assumed when the columns do not tell
    (a tensile file with only time and stretch, for ``dea-twin tensile --data``).
    """
    options = options or DataOptions()
    path, opts = parse_file_spec(spec)
    kind = kind or opts.get("kind")
    weight = weight if weight is not None else opts.get("weight", 1.0)
    if not os.path.exists(path):
        raise DataError(f"{path}: no such file")
    if os.path.isdir(path):
        raise DataError(f"{path}: is a folder; give the CSV or .mcap file")
    if path.lower().endswith(".mcap"):
        ds = _read_bag(path, options)
    else:
        ds = _read_csv(path, options, kind or kind_hint)
    if kind is not None and ds.kind != kind:
        raise DataError(f"{path}: given as kind={kind} but its columns make it a {ds.kind} file")
    ds.weight = float(weight)
    return ds


# --- CSV ------------------------------------------------------------------------------------
def _read_csv(path: str, options: DataOptions, kind_hint: str | None) -> Dataset:
    name = os.path.basename(path)
    try:
        with open(path, newline="") as fh:
            text = fh.read()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    lines = [(i + 1, row) for i, row in enumerate(csv.reader(text.splitlines()))
             if row and any(c.strip() for c in row) and not row[0].lstrip().startswith("#")]
    if not lines:
        raise DataError(f"{path}: the file is empty (expected a header line and data rows)")
    header_line, header = lines[0]
    header = [h.strip() for h in header]
    try:
        [float(h) for h in header]
        raise DataError(f"{path}: the first line holds numbers, not column names; add a header "
                        "such as t_s,stretch,nominal_stress_kPa or t_s,U_V,lambda")
    except ValueError:
        pass
    rows = lines[1:]
    if not rows:
        raise DataError(f"{path}: has a header but no data rows")
    # apply --columns: a file column given a canonical name
    rename = {col: canon for canon, col in options.columns.items()}
    names = [rename.get(h, h) for h in header]
    roles: dict[str, tuple[int, str, str]] = {}
    for j, nm in enumerate(names):
        base, unit = _split_name(nm)
        role = _role_of(base)
        if role is None:
            continue
        if role in roles:
            raise DataError(f"{path}: two columns for {role}: {header[roles[role][0]]!r} and "
                            f"{header[j]!r}; map one with --columns")
        roles[role] = (j, unit, header[j])
    # numbers, with bad rows dropped and reported
    ncol = len(header)
    data = np.full((len(rows), ncol), np.nan)
    bad_lines = []
    for r, (lineno, row) in enumerate(rows):
        if len(row) < ncol:
            bad_lines.append(lineno)
            continue
        vals = []
        for c in row[:ncol]:
            try:
                vals.append(float(c))
            except ValueError:
                vals.append(math.nan)
        data[r] = vals
    lineno_arr = np.array([ln for ln, _ in rows])
    used = [v[0] for v in roles.values()]
    ok = np.all(np.isfinite(data[:, used]), axis=1) if used else np.ones(len(rows), bool)
    notes = []
    if (~ok).any():
        dl = lineno_arr[~ok].tolist()
        shown = ", ".join(map(str, dl[:8])) + (", ..." if len(dl) > 8 else "")
        notes.append(f"dropped {len(dl)} row(s) with a missing or non-numeric value (line {shown})")
    data = data[ok]
    lines_kept = lineno_arr[ok]
    if data.shape[0] == 0:
        raise DataError(f"{path}: no row has a number in every used column")

    has_out = "stress" in roles or "force" in roles
    has_volt = "voltage" in roles
    if has_volt and has_out:
        raise DataError(f"{path}: has both a voltage and a stress/force column; a file is either "
                        "a tensile test (t,stretch,stress) or an actuator run (t,U,lambda)")
    kind = ACTUATOR if has_volt else TENSILE if has_out else kind_hint
    if kind is None:
        raise DataError(f"{path}: cannot tell the kind of file from columns {header}: expected "
                        "t_s,stretch,nominal_stress_kPa (tensile) or t_s,U_V,lambda (actuator); "
                        "rename or map them with --columns")
    if "time" not in roles:
        raise DataError(f"{path}: no time column in {header}; name it t_s (or map it: "
                        "--columns t_s=YOUR_NAME)")
    j, tu, tcol = roles["time"]
    if tu not in _TIME_UNITS:
        raise DataError(f"{path}: unknown time unit {tu!r} in column {tcol!r}; use _s, _ms or _min")
    t = data[:, j] * _TIME_UNITS[tu]
    dt = np.diff(t)
    if np.any(dt <= 0):
        i = int(np.nonzero(dt <= 0)[0][0])
        raise DataError(f"{path}: time must increase from row to row, but line {lines_kept[i + 1]} "
                        f"has t = {data[i + 1, j]:g} after {data[i, j]:g} (line {lines_kept[i]}); "
                        "sort the rows or split the file")
    if t.size < 3:
        raise DataError(f"{path}: only {t.size} usable rows; a fit needs at least 3")

    if kind == TENSILE:
        lam = _stretch_column(path, roles, data, options)
        if not has_out:
            # a stretch history only (``dea-twin tensile --data``): nothing measured
            return Dataset(name, TENSILE, t, lam, np.full(t.size, np.nan), "kPa", 1e3, path=path,
                           notes=notes)
        out, unit, scale = _stress_column(path, roles, data, options)
        return Dataset(name, TENSILE, t, lam, out, unit, scale, path=path, notes=notes)
    # actuator
    j, vu, vcol = roles.get("voltage", (None, "", ""))
    if j is None:
        raise DataError(f"{path}: an actuator run needs a voltage column U_V (or U_kV)")
    if vu not in _VOLT_UNITS:
        raise DataError(f"{path}: unknown voltage unit {vu!r} in column {vcol!r}; use _V or _kV")
    u = data[:, j] * _VOLT_UNITS[vu]
    if "stretch" not in roles:
        raise DataError(f"{path}: an actuator run needs a measured stretch column `lambda`")
    j, su, scol = roles["stretch"]
    if su not in ("", "-"):
        raise DataError(f"{path}: stretch column {scol!r} has a unit {su!r}; stretch is "
                        "dimensionless (name it `lambda`)")
    lam = data[:, j]
    if np.any(lam <= 0):
        raise DataError(f"{path}: stretch must be positive (column {scol!r})")
    return Dataset(name, ACTUATOR, t, u, lam, "-", 1.0, path=path, notes=notes)


def _stretch_column(path, roles, data, options) -> np.ndarray:
    if "stretch" in roles:
        j, su, col = roles["stretch"]
        if su not in ("", "-"):
            raise DataError(f"{path}: stretch column {col!r} has a unit {su!r}; stretch is "
                            "dimensionless (or give strain / displacement_mm)")
        lam = data[:, j]
    elif "strain" in roles:
        j, su, col = roles["strain"]
        if su not in _STRAIN_UNITS:
            raise DataError(f"{path}: unknown strain unit {su!r} in {col!r}; use strain or strain_pct")
        lam = 1.0 + data[:, j] * _STRAIN_UNITS[su]
    elif "displacement" in roles:
        j, du, col = roles["displacement"]
        if du not in _DISP_UNITS:
            raise DataError(f"{path}: displacement column {col!r} needs a unit: "
                            "displacement_mm or displacement_m")
        if options.gauge_length_mm is None:
            raise DataError(f"{path}: column {col!r} is a displacement; give the specimen's "
                            "--gauge-length-mm to turn it into a stretch")
        lam = 1.0 + data[:, j] * _DISP_UNITS[du] / (options.gauge_length_mm * 1e-3)
    else:
        raise DataError(f"{path}: a tensile test needs a stretch column (stretch, strain or "
                        "displacement_mm with --gauge-length-mm)")
    if np.any(lam <= 0):
        raise DataError(f"{path}: stretch must be positive")
    return lam


def _stress_column(path, roles, data, options) -> tuple[np.ndarray, str, float]:
    if "stress" in roles:
        j, su, col = roles["stress"]
        if su == "":
            raise DataError(f"{path}: stress column {col!r} has no unit; name it "
                            f"{col}_kPa (or _Pa, _MPa), or map it: --columns "
                            f"nominal_stress_kPa={col}")
        if su not in _STRESS_UNITS:
            raise DataError(f"{path}: unknown stress unit {su!r} in column {col!r}; use Pa, kPa "
                            "or MPa")
        scale, unit = _STRESS_UNITS[su]
        return data[:, j] * scale, unit, scale
    j, fu, col = roles["force"]
    if fu not in _FORCE_UNITS:
        raise DataError(f"{path}: force column {col!r} needs a unit: force_N or force_kN")
    if options.area_mm2 is None:
        raise DataError(f"{path}: column {col!r} is a force; give the specimen's undeformed "
                        "cross-section --area-mm2 to turn it into a nominal stress")
    scale, unit = _STRESS_UNITS[options.stress_unit.lower()]
    return data[:, j] * _FORCE_UNITS[fu] / (options.area_mm2 * 1e-6), unit, scale


# --- bags -------------------------------------------------------------------------------------
def _read_bag(path: str, options: DataOptions) -> Dataset:
    from ..bag.reader import BagReadError, scan
    name = os.path.basename(path)
    try:
        first = scan(path)
    except BagReadError as exc:
        raise DataError(f"{path}: {exc}") from None
    if options.voltage_topic is None and options.stretch_topic is None:
        if first.metadata_record("dea_twin") is not None:
            return _read_twin_bag(path, name)
        raise DataError(f"{path}: not a twin bag (no dea_twin record); name the topics with "
                        "--voltage-topic and --stretch-topic")
    if not (options.voltage_topic and options.stretch_topic):
        raise DataError(f"{path}: give both --voltage-topic and --stretch-topic")
    return _read_topic_bag(path, name, first, options)


def _read_twin_bag(path: str, name: str) -> Dataset:
    from ..bag import contract as C
    from ..bag.replay import ReplayError, load_run
    try:
        run = load_run(path)
    except ReplayError as exc:
        raise DataError(str(exc)) from None
    applied = run.applied
    if any(r.event == C.EVENT_RESET for r in applied[1:]):
        raise DataError(f"{path}: the run was reset while recording; calibration needs one "
                        "continuous run (split the bag at the reset)")
    dt = run.meta.dt_s
    k0 = int(run.state_steps[0])
    steps = run.state_steps - k0
    if np.any(np.diff(steps) <= 0):
        raise DataError(f"{path}: state messages repeat a step")
    n = int(steps[-1])
    # per-step held voltages, from the applied records (the last record of a step holds)
    rows = ([max(r.step - k0, 0) for r in applied], [r.voltage_V for r in applied])
    u = held_voltages(*rows, np.arange(n), u0=applied[0].voltage_V)
    lam = run.state_y[:, 0]
    t = steps * dt
    u_at = held_voltages(*rows, steps, u0=applied[0].voltage_V)
    ds = Dataset(name, ACTUATOR, t, u_at, lam.copy(), "-", 1.0, path=path,
                 held=("steps", dt, u, steps.astype(np.int64)))
    ds.notes += run.notes
    return ds


def _read_topic_bag(path: str, name: str, first, options: DataOptions) -> Dataset:
    from ..bag.cdr import CdrError, decode_float64, decode_joint_state
    from ..bag.reader import scan
    vt, st = options.voltage_topic, options.stretch_topic
    for topic in (vt, st):
        if first.topic(topic) is None:
            have = ", ".join(sorted(c.topic for c in first.channels.values())) \
                if hasattr(first, "channels") else "?"
            raise DataError(f"{path}: no topic {topic!r} in the bag (topics: {have})")
    res = scan(path, keep_topics=(vt, st))

    def series(topic):
        info = res.topic(topic)
        tname = info.type_name
        ts, vs = [], []
        for log_ns, _, data in res.messages.get(topic, []):
            try:
                if "JointState" in tname:
                    js = decode_joint_state(data)
                    if not js.position:
                        continue
                    ts.append(log_ns)
                    vs.append(js.position[0])
                elif "Float64" in tname:
                    ts.append(log_ns)
                    vs.append(decode_float64(data))
                else:
                    raise DataError(f"{path}: topic {topic!r} has type {tname!r}; use a "
                                    "std_msgs/Float64 or sensor_msgs/JointState topic")
            except CdrError as exc:
                raise DataError(f"{path}: bad message on {topic!r}: {exc}") from None
        if not ts:
            raise DataError(f"{path}: no messages on {topic!r}")
        order = np.argsort(np.array(ts), kind="stable")
        return np.array(ts, dtype=np.int64)[order], np.array(vs)[order]

    tv, v = series(vt)
    tl, lam = series(st)
    t0 = tl[0]
    keep = np.concatenate([[True], np.diff(tl) > 0])
    tl, lam = tl[keep], lam[keep]
    t = (tl - t0) * 1e-9
    # voltage held between commands (zero before the first one)
    idx = np.searchsorted(tv, tl, side="right") - 1
    u_at = np.where(idx >= 0, v[np.maximum(idx, 0)], 0.0)
    ds = Dataset(name, ACTUATOR, t, u_at, lam, "-", 1.0, path=path)
    ds.notes.append(f"voltage from {vt} held between messages; stretch from {st}")
    ds.held = ("zoh", (tv - t0) * 1e-9, v)
    return ds
