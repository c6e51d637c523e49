"""Checks of the values in a user's JSON document (a simulation config, a dataset's cameras).

JSON gives no types, so every value is checked before it is used: a parser
that calls ``float()`` or ``int()`` on whatever is there turns a user's typo
into a traceback or, worse, into a silently wrong number. Each check raises one
:class:`UserError` naming the document and the field (``where``), so every
format reports a bad value the same way.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..errors import UserError


def _shown(value) -> str:
    """``repr(value)``, cut short: a message stays one readable line even when the value is a whole list."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def read_json(path: Path):
    """The JSON document in ``path``; an unreadable file or invalid JSON is a :class:`UserError` naming it."""
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise UserError(f"{path}: invalid JSON ({e.msg} at line {e.lineno})") from None
    except UnicodeDecodeError:
        raise UserError(f"{path}: not a JSON text file (it is not UTF-8)") from None
    except OSError as e:
        raise UserError(f"{path}: cannot read ({e.strerror})") from None


def json_object(where: str, value) -> dict:
    """``value`` when it is a JSON object."""
    if not isinstance(value, dict):
        raise UserError(f"{where} must be a JSON object")
    return value


def json_list(where: str, value, *, nonempty: bool = False) -> list:
    """``value`` when it is a JSON list (with at least one entry if ``nonempty``)."""
    if not isinstance(value, list):
        raise UserError(f"{where} must be a list")
    if nonempty and not value:
        raise UserError(f"{where} must not be empty")
    return value


def check_keys(where: str, d, allowed: set) -> None:
    """``d`` must be a JSON object whose keys are all in ``allowed``."""
    json_object(where, d)
    for k in d:
        if k not in allowed:
            raise UserError(f"{where}: unknown key {k!r}")


def string(where: str, value) -> str:
    """``value`` when it is a non-empty string without NUL characters (it may name a file)."""
    if not isinstance(value, str) or not value or "\0" in value:
        raise UserError(f"{where} = {_shown(value)} must be a non-empty string")
    return value


def optional_string(where: str, value) -> str | None:
    """An optional string such as a file name: absent (``None``) and ``""`` mean none."""
    return None if value is None or value == "" else string(where, value)


def boolean(where: str, value) -> bool:
    """``value`` when it is true or false (not 0, 1 or a string)."""
    if not isinstance(value, bool):
        raise UserError(f"{where} = {_shown(value)} must be true or false")
    return value


def text(where: str, value) -> str:
    """``value`` when it is a string, possibly empty (a setting, not a file name: see :func:`string`)."""
    if not isinstance(value, str):
        raise UserError(f"{where} = {_shown(value)} must be a string")
    return value


def number(where: str, value, *, positive=False, nonneg=False, integer=False) -> float:
    """``value`` as a float (an int with ``integer``) when it is a finite JSON number in range."""
    try:
        finite = not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
    except OverflowError:  # an integer beyond every float
        finite = False
    if not finite:
        raise UserError(f"{where} = {_shown(value)} must be a finite number")
    if integer and int(value) != value:
        raise UserError(f"{where} = {_shown(value)} must be an integer")
    if positive and not value > 0:
        raise UserError(f"{where} = {_shown(value)} must be > 0")
    if nonneg and not value >= 0:
        raise UserError(f"{where} = {_shown(value)} must be >= 0")
    return int(value) if integer else float(value)


def vector(where: str, value, n: int) -> tuple[float, ...]:
    """``value`` as ``n`` finite numbers."""
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise UserError(f"{where} = {_shown(value)} must be a list of {n} numbers")
    return tuple(number(f"{where}[{i}]", v) for i, v in enumerate(value))


def matrix(where: str, value, rows: int, cols: int) -> np.ndarray:
    """``value`` as a float64 ``[rows, cols]`` array of finite numbers (a list of ``rows`` rows)."""
    if not isinstance(value, list) or len(value) != rows or not all(isinstance(r, list) and len(r) == cols
                                                                     for r in value):
        raise UserError(f"{where} must be a {rows}x{cols} matrix (a list of {rows} rows of {cols} numbers)")
    return np.array([vector(f"{where}[{i}]", r, cols) for i, r in enumerate(value)], dtype=np.float64)
