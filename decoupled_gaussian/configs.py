"""Stage configs as JSON: one reader for every ``…Config`` dataclass.

A config saved in report.json can be replayed with ``--config FILE``; unknown
keys are errors naming the key (a typo must not silently fall back to a
default), nested dataclass fields are read recursively.
"""
from __future__ import annotations

import dataclasses
import json
import typing
from pathlib import Path
from typing import TypeVar

from .errors import UserError

C = TypeVar("C")


def config_from_json(cls: type[C], data: dict, where: str) -> C:
    """Build dataclass ``cls`` from ``data``; ``where`` names it in errors ('prepare config')."""
    if not isinstance(data, dict):
        raise UserError(f"{where}: must be a JSON object")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise UserError(f"{where}: unknown key(s) {', '.join(unknown)}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, value in data.items():
        kind = hints[name]
        if dataclasses.is_dataclass(kind):
            value = config_from_json(kind, value, f"{where}.{name}")
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise UserError(f"{where}: {e}") from None


def load_config_file(path: str | Path, cls: type[C], where: str, run_keys: tuple[str, ...] = ()) -> C:
    """Read a JSON config file into ``cls``; unreadable files are a UserError naming the file.

    ``run_keys`` are settings a stage records in report.json beside its config
    (device, …); a replayed report entry may carry them, so they are dropped.
    """
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise UserError(f"{path}: cannot read the {where} ({e})") from None
    if isinstance(data, dict):
        data = {k: v for k, v in data.items() if k not in run_keys}
    return config_from_json(cls, data, f"{path}: {where}")
