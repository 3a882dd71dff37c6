"""The sources `gslog record` knows: each converter module declares its ``FORMATS`` here, found by name,
by file suffix or by a folder's contents, each with its own options dataclass (which also makes its
command-line flags).

Adding a source: a module in converters/ with a Source class, an options dataclass (``SourceOptions``,
fields made with ``flag``) and ``FORMATS = (SourceFormat(...),)``, named in ``MODULES`` below. The CLI imports every converter module at start (for its flags): keep heavy
imports (cv2, pyrealsense2) inside the functions that use them.
"""
from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

from gslog.errors import InputError
from gslog.source_types import Source

# the order is the order of detection (a folder is the first folder format that claims it)
MODULES = ("synthetic", "tum", "replica", "scannet", "realsense")
KINDS = ("name", "file", "folder")  # SOURCE is a word, a file, or a dataset folder


def flag(default: Any, name: str, help: str, **click_kwargs) -> Any:
    """An options field that is also the command-line flag ``name`` (click.option's keyword arguments).

    The flag itself defaults to unset, so several sources can share it (--width: synthetic and live),
    each with its own default; ``help`` says what it does for this source ("synthetic: ...").
    """
    return dataclasses.field(default=default, metadata={"flag": name, "help": help, "click": click_kwargs})


@dataclass(frozen=True)
class SourceOptions:
    """Base of a source's options; its fields made with ``flag`` are its command-line flags."""

    @classmethod
    def flags(cls) -> list[dataclasses.Field]:
        return [f for f in dataclasses.fields(cls) if "flag" in f.metadata]

    @classmethod
    def from_flags(cls, values: Mapping[str, Any]) -> SourceOptions:
        """The options from command-line values (keyed by field name); unset (None) ones keep the default."""
        return cls(**{f.name: values[f.name] for f in cls.flags() if values.get(f.name) is not None})


@dataclass(frozen=True)
class NoOptions(SourceOptions):
    """A source that takes no options."""


@dataclass(frozen=True)
class SourceFormat:
    """One kind of input: ``name`` (the --format choice for folders), ``what`` it is (for messages),
    whether SOURCE is a word, a file or a folder (``kind``), whether it ``claims`` one, its options,
    and how it ``open``s it. A source whose options have a ``frames`` field takes the count itself;
    for the others --frames caps the recorded frames."""

    name: str
    what: str
    kind: str
    claims: Callable[[str], bool]
    open: Callable[[str, Any], Source]
    options: type[SourceOptions] = NoOptions

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, not {self.kind!r}")

    @property
    def counts_frames(self) -> bool:
        return any(f.name == "frames" for f in dataclasses.fields(self.options))


def formats() -> tuple[SourceFormat, ...]:
    """Every registered format, in detection order."""
    return tuple(f for m in MODULES for f in importlib.import_module(f"converters.{m}").FORMATS)


def folder_formats() -> tuple[str, ...]:
    return tuple(f.name for f in formats() if f.kind == "folder")


def command_line_flags() -> list[tuple[str, str, str, dict]]:
    """(flag, field name, help, click.option keywords) of every source's options, each flag once: sources
    that share a flag share its field name and click type, and their helps are joined."""
    merged: dict[str, tuple[str, list[str], dict]] = {}
    counts_all = True
    for f in formats():
        counts_all &= f.counts_frames
        for field in f.options.flags():
            name, help, kwargs = field.metadata["flag"], field.metadata["help"], field.metadata["click"]
            dest, helps, first = merged.setdefault(name, (field.name, [], kwargs))
            if dest != field.name or repr(first) != repr(kwargs):
                raise TypeError(f"{name}: {f.options.__name__} declares it unlike another source")
            if help not in helps:
                helps.append(help)
    rows = []
    for name, (dest, helps, kwargs) in merged.items():
        if dest == "frames" and not counts_all:
            helps = [*helps, "recorded data: at most N"]
        rows.append((name, dest, "; ".join(helps) + ".", kwargs))
    return rows


def find_format(source: str, fmt: str | None = None) -> SourceFormat:
    """The format of SOURCE (a source's name, a file, or a dataset folder); ``fmt`` names a folder's format."""
    all_formats = formats()
    for f in all_formats:
        if f.kind == "name" and f.claims(source):
            return f
    path = Path(source)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    kind = "file" if path.is_file() else "folder"
    candidates = [f for f in all_formats if f.kind == kind]
    if kind == "folder" and fmt is not None:
        named = [f for f in candidates if f.name == fmt]
        if not named:
            raise InputError(path, f"unknown format {fmt!r} (one of {', '.join(f.name for f in candidates)})")
        return named[0]
    for f in candidates:
        if f.claims(source):
            return f
    whats = [f.what for f in candidates]
    if kind == "file":
        raise InputError(path, f"not a recognised input ({', '.join(whats)}, or a dataset folder)")
    raise InputError(path, f"not a {', '.join(whats[:-1])} or {whats[-1]} folder; name one with --format")


def open_source(source: str, fmt: str | None = None, options: SourceOptions | None = None) -> Source:
    """The Source behind SOURCE, opened with ``options`` (its format's options; default: their defaults)."""
    f = find_format(source, fmt)
    return f.open(source, options if options is not None else f.options())
