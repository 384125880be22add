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
