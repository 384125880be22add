"""Command lines over frozen config dataclasses: field docstrings are the ``--help``."""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
from collections.abc import Sequence
from typing import TypeVar

import tyro

T = TypeVar("T")


def parse(cls: type[T], presets: dict[str, tuple[str, T]], default: str, args: Sequence[str] | None = None,
          description: str = "", prog: str | None = None) -> T:
    """Parse ``[--preset NAME] [--field value ...]``: the preset gives the defaults, flags override them.

    A value the config refuses (its ``validate``) exits with one line that names the field and its range."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", choices=list(presets), default=default)
    known, rest = pre.parse_known_args(sys.argv[1:] if args is None else list(args))
    listing = "; ".join(f"{name}: {text}" for name, (text, _) in presets.items())
    text = f"{description}\n\n--preset {{{','.join(presets)}}} picks the defaults below (now: {known.preset}). {listing}."
    return parse_plain(cls, rest, text.strip(), prog, default=presets[known.preset][1])


def parse_plain(cls: type[T], args: Sequence[str] | None = None, description: str = "", prog: str | None = None,
                default: T | None = None) -> T:
    """Parse ``[--field value ...]`` into ``cls`` (its defaults, or ``default``'s); a value the config refuses exits
    with one line that names the field and its range."""
    try:
        return tyro.cli(cls, default=default, args=args, description=description, prog=prog)
    except ValueError as e:
        raise SystemExit(f"{prog or cls.__name__}: {e}") from None


def config_text(config) -> str:
    """The resolved config as JSON text (nested dataclasses become objects): what ``config.json`` holds."""
    return json.dumps(dataclasses.asdict(config), indent=2, default=str) + "\n"


def write_config(config, path: pathlib.Path) -> None:
    """Write the resolved config as JSON (``config_text``), atomically."""
    from fallmace.infra.storage import atomic_write_text

    atomic_write_text(path, config_text(config))


def given_fields(cls, args: Sequence[str]) -> set[str]:
    """The (dotted) fields of the config dataclass ``cls`` that the command line ``args`` sets (``--learner.iterations
    40``, ``--no-progress``: 'learner.iterations', 'run.progress' where ``run`` is nested without its prefix,
    ``tyro.conf.OmitArgPrefixes``); also 'preset' where ``--preset`` is given."""
    flags = {"preset": "preset"} | {flag: dotted for flag, dotted in _flags(cls)}
    out = set()
    for token in args:
        if not token.startswith("--"):
            continue
        name = token[2:].split("=", 1)[0].replace("-", "_")
        head, _, last = name.rpartition(".")
        negated = (f"{head}." if head else "") + last.removeprefix("no_")
        out |= {flags[n] for n in (name, negated) if n in flags}
    return out


def flag_of(cls, dotted: str) -> str:
    """The command-line flag of the (dotted) field ``dotted`` of ``cls`` ('run.resume': '--resume')."""
    for flag, name in _flags(cls):
        if name == dotted:
            return "--" + flag.replace("_", "-")
    return "--" + dotted.replace("_", "-")


def _flags(cls, prefix: str = "", flag_prefix: str = ""):
    """(flag, dotted field) of every leaf field of ``cls``; a field annotated with ``OmitArgPrefixes`` lends its
    fields their names alone."""
    import typing

    from tyro.conf import OmitArgPrefixes

    hints = typing.get_type_hints(cls, include_extras=True)
    for f in dataclasses.fields(cls):
        hint, omit = hints[f.name], False
        if typing.get_origin(hint) is typing.Annotated:
            omit = any(m is OmitArgPrefixes for m in typing.get_args(hint)[1:])
            hint = typing.get_args(hint)[0]
        if dataclasses.is_dataclass(hint):
            yield from _flags(hint, f"{prefix}{f.name}.", flag_prefix if omit else f"{flag_prefix}{f.name}.")
        else:
            yield flag_prefix + f.name, prefix + f.name


def from_dict(cls, data: dict, where: str = ""):
    """Rebuild a (nested) config dataclass from ``dataclasses.asdict``-style JSON.

    Every field must be present and no other: a missing or unknown one is refused with its dotted name (a config
    must never fall back to defaults silently)."""
    import typing

    where = where or cls.__name__
    if not isinstance(data, dict):
        raise ValueError(f"{where} must be an object; got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    missing, unknown = sorted(names - set(data)), sorted(set(data) - names)
    if missing or unknown:
        raise ValueError(f"{where}: " + "; ".join(([f"missing {', '.join(missing)}"] if missing else [])
                                                   + ([f"unknown {', '.join(unknown)}"] if unknown else [])))
    kwargs = {}
    for field in dataclasses.fields(cls):
        value, kind = data[field.name], hints[field.name]
        if dataclasses.is_dataclass(kind):
            value = from_dict(kind, value, f"{where}.{field.name}")
        elif kind is pathlib.Path:
            value = pathlib.Path(value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[field.name] = value
    return cls(**kwargs)
