"""Presets and parameter files: from data on disk to a validated :class:`~dea_twin.model.Params`.

A preset is a TOML file shipped in ``dea_twin/presets/``::

    [preset]
    name = "vhb4910"
    description = "..."
    recommended_dt_s = 1e-4

    [params]
    side_length_m = 0.01
    ...

A user's parameter file (TOML or YAML, by extension) has the same layout, or
names a preset to start from and overrides some fields::

    base = "vhb4910"            # optional; the --preset flag does the same
    recommended_dt_s = 1e-4     # optional
    [params]
    eta_alpha_Ns_m = 2.0

Without a base, the file must give every required field.
"""
from __future__ import annotations

import difflib
import math
import re
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping, Sequence

import yaml

from .model import Params, ParameterError

__all__ = ["ResolvedParams", "BankParams", "preset_names", "load_preset", "load_params_file",
           "resolve", "resolve_bank", "actuator_tables", "DEFAULT_PRESET"]

DEFAULT_PRESET = "vhb4910"

_TOP_KEYS = ("base", "preset", "params", "recommended_dt_s", "name", "description", "actuators",
             "tensile_law")
#: An actuator's name: what prefixes its joints and topics (`<name>/stretch`, `<name>/voltage_cmd`).
_ACTUATOR_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")


@dataclass(frozen=True)
class ResolvedParams:
    """Validated parameters with where they came from and the recommended step."""

    params: Params
    preset: str | None
    recommended_dt_s: float
    sources: tuple[str, ...] = field(default=())
    description: str = ""
    #: The dashpot law of the uniaxial film model the set was fitted with (a file's
    #: ``tensile_law``, written by ``dea-twin fit``); it plays no part in the membrane.
    tensile_law: str | None = None

    @property
    def label(self) -> str:
        """Where the set comes from, as commands print it: ``cal/fitted.toml (on vhb4910)``
        for a parameter file, the preset's name for a preset."""
        last = self.sources[-1] if self.sources else ""
        if not last or last.startswith("preset "):
            return self.preset or "custom"
        return f"{last} (on {self.preset})" if self.preset else last

    def as_dict(self) -> dict[str, Any]:
        """Plain-data view: defining fields, derived values and provenance."""
        return {
            "preset": self.preset,
            "sources": list(self.sources),
            "recommended_dt_s": self.recommended_dt_s,
            "params": self.params.to_mapping(),
            "derived": self.params.derived(),
        }


def preset_names() -> list[str]:
    """Names of the presets shipped with the package."""
    root = resources.files("dea_twin.presets")
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def _read_mapping(text: str, source: str, fmt: str) -> dict[str, Any]:
    try:
        data = tomllib.loads(text) if fmt == "toml" else yaml.safe_load(text)
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError(f"cannot parse parameter file {source}: {exc}") from None
    except yaml.YAMLError as exc:   # PyYAML's own text spans several lines: keep one
        raise ParameterError(f"cannot parse parameter file {source}: {_yaml_problem(exc)}") from None
    except RecursionError:
        raise ParameterError(f"cannot parse parameter file {source}: nested too deeply") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ParameterError(f"parameter file {source} must hold a mapping (table) at the top, "
                             f"got {type(data).__name__}")
    return data


def _shown(key: str) -> str:
    """A key as it goes into a one-line message (escaped if it holds a newline or the like)."""
    return key if key.isprintable() else repr(key)[1:-1]


def _yaml_problem(exc: Exception) -> str:
    """One line for a PyYAML error: the problem, its context and where it was found."""
    problem = getattr(exc, "problem", None)
    if not problem:
        return " ".join(str(exc).split())
    context = getattr(exc, "context", None)
    mark = getattr(exc, "problem_mark", None)
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    return f"{problem}{where}" + (f" ({context})" if context else "")


def _split(data: Mapping[str, Any], source: str) -> tuple[str | None, dict, float | None, str]:
    """(base preset, params mapping, recommended dt, description) of a file's content."""
    for key in data:
        if not isinstance(key, str):
            raise ParameterError(f"key {key!r} in {source} is not a name (keys must be strings)")
        if key not in _TOP_KEYS:
            raise ParameterError(
                f"unknown top-level key `{_shown(key)}` in {source}; parameters go in a `params` table "
                f"(allowed top-level keys: {', '.join(_TOP_KEYS)})")
    base = data.get("base")
    meta = data.get("preset")
    description = str(data.get("description", ""))
    dt = data.get("recommended_dt_s")
    if isinstance(meta, str):
        if base is not None and base != meta:
            raise ParameterError(f"{source} names two base presets: `base`={base!r}, `preset`={meta!r}")
        base = meta
    elif isinstance(meta, Mapping):
        for key in meta:
            if key not in ("name", "description", "recommended_dt_s", "base"):
                raise ParameterError(f"unknown key `preset.{_shown(key)}` in {source}")
        description = str(meta.get("description", description))
        dt = meta.get("recommended_dt_s", dt)
        base = meta.get("base", base)
    elif meta is not None:
        raise ParameterError(f"`preset` in {source} must be a preset name or a table")
    params = data.get("params", {})
    if not isinstance(params, Mapping):
        raise ParameterError(f"`params` in {source} must be a table of parameter values")
    for key in (*params, *(meta if isinstance(meta, Mapping) else ())):
        if not isinstance(key, str):
            raise ParameterError(f"key {key!r} in {source} is not a name (keys must be strings)")
    if dt is not None:
        if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not math.isfinite(dt) or dt <= 0:
            raise ParameterError(f"`recommended_dt_s` in {source} must be a positive number, got {dt!r}")
        dt = float(dt)
    if base is not None and not isinstance(base, str):
        raise ParameterError(f"`base` in {source} must be a preset name, got {base!r}")
    return base, dict(params), dt, description


def load_preset(name: str) -> ResolvedParams:
    """Load a shipped preset by name."""
    names = preset_names()
    if name not in names:
        raise ParameterError(f"unknown preset {name!r}; available presets: {', '.join(names)}")
    text = resources.files("dea_twin.presets").joinpath(f"{name}.toml").read_text()
    source = f"preset {name}"
    base, values, dt, description = _split(_read_mapping(text, source, "toml"), source)
    if dt is None:
        raise ParameterError(f"{source} lacks `recommended_dt_s`")
    return ResolvedParams(Params.from_mapping(values), name, dt, (source,), description)


def load_params_file(path: str | Path, *, base: str | None = None) -> ResolvedParams:
    """Load a user's TOML/YAML parameter file, on top of preset `base` if given (or named in it)."""
    path = Path(path)
    fmt = "toml" if path.suffix.lower() == ".toml" else (
        "yaml" if path.suffix.lower() in (".yaml", ".yml") else None)
    if fmt is None:
        raise ParameterError(f"parameter file {str(path)!r} must end in .toml, .yaml or .yml")
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ParameterError(f"cannot read parameter file {str(path)!r}: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ParameterError(f"parameter file {str(path)!r} is not UTF-8 text (byte {exc.start}: "
                             f"{exc.object[exc.start:exc.start + 1]!r})") from None
    except ValueError as exc:   # e.g. a NUL byte in the path
        raise ParameterError(f"cannot read parameter file {str(path)!r}: {exc}") from None
    data = _read_mapping(text, str(path), fmt)
    file_base, values, dt, description = _split(data, str(path))
    law = data.get("tensile_law")
    if law is not None and not isinstance(law, str):
        raise ParameterError(f"`tensile_law` in {path} must be a name (film or isotropic), "
                             f"got {law!r}")
    if base is not None and file_base is not None and base != file_base:
        raise ParameterError(f"{path} builds on preset {file_base!r} but --preset {base!r} was given")
    base = base or file_base
    if base is None:
        try:
            params = Params.from_mapping(values)
        except ParameterError as exc:
            raise ParameterError(f"{path}: {exc} (or start from a preset with `base = \"{DEFAULT_PRESET}\"`)") from None
        if dt is None:
            raise ParameterError(f"{path}: a complete parameter file needs `recommended_dt_s` "
                                 "(or a `base` preset to take it from)")
        return ResolvedParams(params, None, dt, (str(path),), description, law)
    start = load_preset(base)
    try:
        params = start.params.replace(**values)
    except ParameterError as exc:
        raise ParameterError(f"{path}: {exc}") from None
    return ResolvedParams(params, base, dt if dt is not None else start.recommended_dt_s,
                          start.sources + (str(path),), description or start.description, law)


def resolve(preset: str | None = None, params_file: str | Path | None = None) -> ResolvedParams:
    """Parameters from a preset, a file, or both (the file overrides the preset)."""
    if params_file is not None:
        return load_params_file(params_file, base=preset)
    return load_preset(preset or DEFAULT_PRESET)


# --- a bank of actuators ------------------------------------------------------------------
@dataclass(frozen=True)
class BankParams:
    """The parameters of a bank of named actuators: each one the base set plus its own table.

    ``names`` is empty for the single, unnamed actuator of a file without ``[actuators.*]``
    tables (then ``actuators`` holds just the base set).
    """

    base: ResolvedParams
    names: tuple[str, ...]
    actuators: tuple[ResolvedParams, ...]

    def as_dict(self) -> dict[str, Any]:
        return {"base": self.base.as_dict(), "names": list(self.names),
                "actuators": {n: a.as_dict() for n, a in zip(self.names, self.actuators)}}


def actuator_tables(path: str | Path) -> dict[str, dict]:
    """The ``[actuators.<name>]`` tables of a parameter file, in file order (names checked)."""
    path = Path(path)
    fmt = "toml" if path.suffix.lower() == ".toml" else "yaml"
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError, ValueError):
        return {}   # load_params_file, called first, reports the problem
    tables = _read_mapping(text, str(path), fmt).get("actuators", {})
    if not isinstance(tables, Mapping):
        raise ParameterError(f"`actuators` in {path} must be a table of tables "
                             "(`[actuators.left]`, `[actuators.right]`, ...)")
    out: dict[str, dict] = {}
    for name, table in tables.items():
        if not isinstance(name, str) or not _ACTUATOR_NAME.match(name):
            raise ParameterError(f"actuator name {name!r} in {path} must start with a letter and "
                                 "hold only letters, digits and '_' (it prefixes topics)")
        if not isinstance(table, Mapping):
            raise ParameterError(f"`actuators.{name}` in {path} must be a table of parameter values")
        out[name] = dict(table)
    return out


def resolve_bank(preset: str | None = None, params_file: str | Path | None = None,
                 names: Sequence[str] | None = None) -> BankParams:
    """Each actuator's parameters: the base set (:func:`resolve`) plus its ``[actuators.<name>]`` table.

    Parameters
    ----------
    names : sequence of str, optional
        The actuators, in order (the node's `actuators` parameter). Each takes its own
        table if the file has one, else the base set. ``None`` (or empty): the file's
        tables in file order, or the single unnamed actuator when it has none.

    Raises
    ------
    ParameterError
        Naming the actuator and the field, e.g. "actuator `left`: `mu_alpha_Pa` must be
        positive"; a table for a name that is not in `names`; a repeated name.
    """
    base = resolve(preset, params_file)
    tables = actuator_tables(params_file) if params_file is not None else {}
    if names:
        names = tuple(str(n) for n in names)
        for n in names:
            if not _ACTUATOR_NAME.match(n):
                raise ParameterError(f"actuator name {n!r} must start with a letter and hold only "
                                     "letters, digits and '_' (it prefixes topics)")
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ParameterError(f"actuator name(s) {', '.join(dup)} given more than once")
        extra = [n for n in tables if n not in names]
        if extra:
            hint = difflib.get_close_matches(extra[0], names, n=1)
            raise ParameterError(
                f"`actuators.{extra[0]}` in {params_file} is not one of the actuators "
                f"[{', '.join(names)}]" + (f"; did you mean `{hint[0]}`?" if hint else ""))
    else:
        names = tuple(tables)
    if not names:
        return BankParams(base, (), (base,))
    out = []
    for n in names:
        table = tables.get(n, {})
        try:
            params = base.params.replace(**table) if table else base.params
        except ParameterError as exc:
            raise ParameterError(f"actuator `{n}` in {params_file}: {exc}") from None
        except TypeError as exc:
            raise ParameterError(f"actuator `{n}` in {params_file}: {exc}") from None
        src = base.sources + ((f"{params_file} [actuators.{n}]",) if table else ())
        out.append(ResolvedParams(params, base.preset, base.recommended_dt_s, src,
                                  base.description))
    return BankParams(base, names, tuple(out))
