"""The suite file of `gslog suite` (docs/suite.md): which sessions, which configs, what tolerances.

``load_suite(path)`` reads and checks the whole file before any job runs: every key is known, every
session pattern matches a file, every named config resolves through the same resolver as
``gslog run --config/--set`` (so a bad ``--set`` fails here, with the LIMITS of slam/config.py), the
tolerances parse as ``gslog diff``'s (gslog.diff.Tolerances), and the baseline is a suite result
folder. Every problem is one InputError naming the file, the key and the problem (exit 2).
Relative paths are relative to the suite file's folder.
"""
from __future__ import annotations

import glob
import os
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from gslog.diff import Tolerances
from gslog.errors import InputError, read_yaml_file
from slam.config import LIMITS

TOP_KEYS = ("sessions", "configs", "tolerances", "baseline")
SESSION_KEYS = ("path", "frames", "scale")
CONFIG_KEYS = ("config", "set")
RESULTS_NAME = "results.json"  # what makes a folder a suite result (and a baseline)


@dataclass(frozen=True)
class SessionSpec:
    """One session of the suite, with its optional frame limit and resolution scale."""

    name: str  # unique within the suite: the file's stem (parent folders added when stems repeat)
    path: Path
    frames: int | None = None
    scale: float | None = None


@dataclass(frozen=True)
class ConfigSpec:
    """One named config: a YAML file and/or ``key=value`` overrides, as ``gslog run`` takes them."""

    name: str
    config_path: Path | None = None
    overrides: tuple[str, ...] = ()


@dataclass
class Suite:
    path: Path
    sessions: list[SessionSpec]
    configs: list[ConfigSpec]
    tolerances: Tolerances = field(default_factory=Tolerances)
    baseline: Path | None = None


def _mapping(value, where: str, path: Path, what: str) -> dict:
    if not isinstance(value, dict):
        raise InputError(path, f"{where}: expected {what}, got {type(value).__name__}")
    return value


def _unknown(d: dict, known: tuple[str, ...], where: str, path: Path) -> None:
    for k in d:
        if k not in known:
            raise InputError(path, f"{where}{k}: unknown key (known: {', '.join(known)})")


def _sessions(raw, path: Path) -> list[SessionSpec]:
    if not isinstance(raw, list) or not raw:
        raise InputError(path, "sessions: expected a non-empty list of session paths or globs")
    found: list[tuple[Path, int | None, float | None]] = []
    for i, item in enumerate(raw):
        where = f"sessions[{i}]"
        entry = {"path": item} if isinstance(item, str) else _mapping(item, where, path, "a path or a mapping")
        _unknown(entry, SESSION_KEYS, where + ".", path)
        pattern = entry.get("path")
        if not isinstance(pattern, str) or not pattern:
            raise InputError(path, f"{where}.path: expected a session path or glob")
        frames, scale = entry.get("frames"), entry.get("scale")
        if frames is not None and (isinstance(frames, bool) or not isinstance(frames, int) or frames < 1):
            raise InputError(path, f"{where}.frames: expected a whole number >= 1, got {frames!r}")
        if scale is not None and (isinstance(scale, bool) or not isinstance(scale, (int, float))):
            raise InputError(path, f"{where}.scale: expected a number, got {scale!r}")
        if scale is not None:
            try:
                LIMITS["input.scale"].check("input.scale", float(scale))
            except ValueError as e:
                raise InputError(path, f"{where}.scale: {e}") from None
        full = pattern if os.path.isabs(pattern) else str(path.parent / pattern)
        matches = sorted(glob.glob(full, recursive=True)) if glob.has_magic(pattern) else [full]
        matches = [m for m in matches if Path(m).is_file()]
        if not matches:
            raise InputError(path, f"{where}.path: {pattern!r} matches no session file")
        found += [(Path(m), frames, None if scale is None else float(scale)) for m in matches]
    return [SessionSpec(name, p, frames, scale) for name, (p, frames, scale) in zip(_names([p for p, _, _ in found], path), found)]


def _names(paths: list[Path], suite_path: Path) -> list[str]:
    """Stems, with parent folders added until they are unique; the same file twice is an error."""
    resolved = [p.resolve() for p in paths]
    for i, r in enumerate(resolved):
        if r in resolved[:i]:
            raise InputError(suite_path, f"sessions: {paths[i]} is listed twice")
    depth = 0
    while True:
        names = ["/".join(r.parts[-1 - depth:-1] + (r.stem,)) for r in resolved]
        if len(set(names)) == len(names):
            return names
        depth += 1


def _overrides(raw, where: str, path: Path) -> tuple[str, ...]:
    if raw is None:
        return ()
    if isinstance(raw, dict):  # {tracking.max_iterations: 10}
        return tuple(f"{k}={yaml.safe_dump(v, default_flow_style=True).strip().removesuffix('...').strip()}"
                     for k, v in raw.items())
    if isinstance(raw, list) and all(isinstance(s, str) for s in raw):
        return tuple(raw)
    raise InputError(path, f"{where}: expected a list of key=value strings or a mapping of keys to values")


def _configs(raw, path: Path) -> list[ConfigSpec]:
    from gslog.replay import resolve_config

    raw = _mapping(raw, "configs", path, "a mapping of config names to {config, set}")
    if not raw:
        raise InputError(path, "configs: expected at least one named config")
    out = []
    for name, entry in raw.items():
        where = f"configs.{name}"
        entry = {} if entry is None else _mapping(entry, where, path, "a mapping with config and/or set")
        _unknown(entry, CONFIG_KEYS, where + ".", path)
        cfg_path = entry.get("config")
        if cfg_path is not None:
            if not isinstance(cfg_path, str):
                raise InputError(path, f"{where}.config: expected a path to a YAML config file")
            cfg_path = Path(cfg_path) if os.path.isabs(cfg_path) else path.parent / cfg_path
        overrides = _overrides(entry.get("set"), where + ".set", path)
        try:  # the run's own resolver, with the default preset: unknown keys and LIMITS fail now
            resolve_config(None, cfg_path, overrides)
        except InputError as e:
            raise InputError(path, f"{where}: {e.problem if e.path == '--set' else e}") from None
        out.append(ConfigSpec(str(name), cfg_path, overrides))
    return out


def load_suite(path: str | os.PathLike) -> Suite:
    """Read and check a suite file (see the module docstring)."""
    path = Path(path)
    data = read_yaml_file(path, "suite file", missing="no such suite file")
    data = _mapping(data, "top level", path, "a mapping with sessions and configs")
    _unknown(data, TOP_KEYS, "", path)
    for key in ("sessions", "configs"):
        if key not in data:
            raise InputError(path, f"{key}: missing")
    sessions = _sessions(data["sessions"], path)
    configs = _configs(data["configs"], path)
    tol_raw = data.get("tolerances") or {}
    _mapping(tol_raw, "tolerances", path, "a mapping of gslog diff tolerance names to values")
    try:
        tolerances = Tolerances.from_mapping(tol_raw, path)
    except InputError as e:
        raise InputError(path, f"tolerances: {e.problem}") from None
    baseline = data.get("baseline")
    if baseline is not None:
        if not isinstance(baseline, str):
            raise InputError(path, "baseline: expected the path of a previous suite result folder")
        baseline = Path(baseline) if os.path.isabs(baseline) else path.parent / baseline
        if not (baseline / RESULTS_NAME).is_file():
            raise InputError(path, f"baseline: {baseline} is not a suite result folder (no {RESULTS_NAME})")
    return Suite(path, sessions, configs, tolerances, baseline)
