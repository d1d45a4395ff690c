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

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import yaml

from .model import Params, ParameterError

__all__ = ["ResolvedParams", "preset_names", "load_preset", "load_params_file", "resolve",
           "DEFAULT_PRESET"]

DEFAULT_PRESET = "vhb4910"

_TOP_KEYS = ("base", "preset", "params", "recommended_dt_s", "name", "description")


@dataclass(frozen=True)
class ResolvedParams:
    """Validated parameters with where they came from and the recommended step."""

    params: Params
    preset: str | None
    recommended_dt_s: float
    sources: tuple[str, ...] = field(default=())
    description: str = ""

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
    except (tomllib.TOMLDecodeError, yaml.YAMLError) as exc:
        raise ParameterError(f"cannot parse parameter file {source}: {exc}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ParameterError(f"parameter file {source} must hold a mapping (table) at the top, "
                             f"got {type(data).__name__}")
    return data


def _split(data: Mapping[str, Any], source: str) -> tuple[str | None, dict, float | None, str]:
    """(base preset, params mapping, recommended dt, description) of a file's content."""
    for key in data:
        if key not in _TOP_KEYS:
            raise ParameterError(
                f"unknown top-level key `{key}` in {source}; parameters go in a `params` table "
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
                raise ParameterError(f"unknown key `preset.{key}` in {source}")
        description = str(meta.get("description", description))
        dt = meta.get("recommended_dt_s", dt)
        base = meta.get("base", base)
    elif meta is not None:
        raise ParameterError(f"`preset` in {source} must be a preset name or a table")
    params = data.get("params", {})
    if not isinstance(params, Mapping):
        raise ParameterError(f"`params` in {source} must be a table of parameter values")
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
        text = path.read_text()
    except OSError as exc:
        raise ParameterError(f"cannot read parameter file {str(path)!r}: {exc.strerror}") from None
    file_base, values, dt, description = _split(_read_mapping(text, str(path), fmt), str(path))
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
        return ResolvedParams(params, None, dt, (str(path),), description)
    start = load_preset(base)
    try:
        params = start.params.replace(**values)
    except ParameterError as exc:
        raise ParameterError(f"{path}: {exc}") from None
    return ResolvedParams(params, base, dt if dt is not None else start.recommended_dt_s,
                          start.sources + (str(path),), description or start.description)


def resolve(preset: str | None = None, params_file: str | Path | None = None) -> ResolvedParams:
    """Parameters from a preset, a file, or both (the file overrides the preset)."""
    if params_file is not None:
        return load_params_file(params_file, base=preset)
    return load_preset(preset or DEFAULT_PRESET)
