"""Stage configs as JSON: one reader for every ``…Config`` dataclass, and the blocks several configs share.

A config saved in report.json can be replayed with ``--config FILE``; unknown
keys are errors naming the key (a typo must not silently fall back to a
default), nested dataclass fields are read recursively.

Configs are frozen: a stage that needs other settings makes a changed copy
(``dataclasses.replace``), so the config its caller holds, and records, is
the one that ran. A block of fields that several configs share is a small
frozen dataclass they inherit, not a nested one: its fields stay flat in each
config's JSON, so saved report.json entries and benchmark suites keep their keys.
"""
from __future__ import annotations

import dataclasses
import json
import typing
from pathlib import Path
from typing import TypeVar

from .errors import UserError
from .io.validate import boolean, number, text

C = TypeVar("C")


@dataclasses.dataclass(frozen=True)
class PhotometricFit:
    """Fitting Gaussians' appearance to photos: 3DGS's photometric loss, its Adam learning rates of opacity and
    SH, and the SH degree fitted. Prepare, the decouple stage's texture fits and the VR-GS baseline all fit with
    these, so their defaults are one."""

    lambda_dssim: float = 0.2
    """Weight of D-SSIM in the photometric loss (1−λ)L1 + λ(1−SSIM)."""
    lr_opacity: float = 0.05
    """Adam learning rate of the opacity logits."""
    lr_sh_dc: float = 0.0025
    """Adam learning rate of the SH DC coefficients."""
    lr_sh_rest: float = 0.0025 / 20
    """Adam learning rate of the higher SH bands."""
    sh_degree: int = 3
    """SH degree of the fitted Gaussians."""


@dataclasses.dataclass(frozen=True)
class GeometryRates:
    """3DGS's Adam learning rates of where a Gaussian is and how it is shaped, for the configs that also move
    Gaussians (prepare, the VR-GS baseline)."""

    lr_means: float = 1.6e-4
    """Learning rate of the centres, times a length of the scene the config names (prepare: the cameras'
    extent, and the rate it starts at; VR-GS: the longest side of the object's box)."""
    lr_scales: float = 0.005
    """Learning rate of the log-scales."""
    lr_quats: float = 0.001
    """Learning rate of the rotations."""


def _typed(where: str, kind, value):
    """``value`` checked against its field's annotation (``int``, ``float``, ``bool``, ``str``, ``X | None``,
    ``tuple[X, ...]``, ``tuple[X, Y, Z]``); JSON lists become tuples.

    JSON carries no types, so a string where a count goes, or NaN where a rate goes, would otherwise reach the
    stage and fail there, far from the file, or train on without a word.
    """
    args = typing.get_args(kind)
    if type(None) in args:
        if value is None:
            return None
        (kind,) = [a for a in args if a is not type(None)]
        args = typing.get_args(kind)
    if typing.get_origin(kind) is tuple:
        variable = args[1:] == (Ellipsis,)
        if not isinstance(value, (list, tuple)) or not variable and len(value) != len(args):
            raise UserError(f"{where} = {value!r:.60} must be a list of {'' if variable else f'{len(args)} '}values")
        items = [args[0]] * len(value) if variable else args
        return tuple(_typed(f"{where}[{i}]", k, v) for i, (k, v) in enumerate(zip(items, value)))
    if kind is bool:
        return boolean(where, value)
    if kind is str:
        return text(where, value)
    if kind in (int, float):
        return number(where, value, integer=kind is int)
    return value


def config_from_json(cls: type[C], data: dict, where: str) -> C:
    """Build dataclass ``cls`` from ``data``; ``where`` names it in errors ('prepare config')."""
    if not isinstance(data, dict):
        raise UserError(f"{where}: must be a JSON object")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise UserError(f"{where}: unknown key(s) {', '.join(map(repr, unknown))}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, value in data.items():
        kind = hints[name]
        if dataclasses.is_dataclass(kind):
            value = config_from_json(kind, value, f"{where}.{name}")
        else:
            value = _typed(f"{where}.{name}", kind, value)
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
