"""Command lines over frozen config dataclasses: field docstrings are the ``--help``."""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
from typing import Sequence, TypeVar

import tyro

T = TypeVar("T")


def parse(cls: type[T], presets: dict[str, tuple[str, T]], default: str, args: Sequence[str] | None = None,
          description: str = "") -> T:
    """Parse ``[--preset NAME] [--field value ...]``: the preset gives the defaults, flags override them."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", choices=list(presets), default=default)
    known, rest = pre.parse_known_args(sys.argv[1:] if args is None else list(args))
    listing = "; ".join(f"{name}: {text}" for name, (text, _) in presets.items())
    text = f"{description}\n\n--preset {{{','.join(presets)}}} picks the defaults below (now: {known.preset}). {listing}."
    return tyro.cli(cls, default=presets[known.preset][1], args=rest, description=text.strip())


def write_config(config, path: pathlib.Path) -> None:
    """Write the resolved config as JSON (nested dataclasses become objects)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(dataclasses.asdict(config), indent=2, default=str) + "\n")


def from_dict(cls, data: dict):
    """Rebuild a (nested) config dataclass from ``dataclasses.asdict``-style JSON."""
    import typing

    hints = typing.get_type_hints(cls)
    kwargs = {}
    for field in dataclasses.fields(cls):
        if field.name not in data:
            continue
        value, kind = data[field.name], hints[field.name]
        if dataclasses.is_dataclass(kind):
            value = from_dict(kind, value)
        elif kind is pathlib.Path:
            value = pathlib.Path(value)
        kwargs[field.name] = value
    return cls(**kwargs)
