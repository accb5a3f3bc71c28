"""Small value checks shared by the input schemas (one line per failure, naming the key).

Each returns the checked value (converted to a plain Python type) or raises InputError with
``where`` first, so every format reports bad values the same way.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from app.errors import InputError

#: Largest coordinate or distance any input may hold [m]: sites are buildings, not planets.
MAX_DISTANCE_M = 1e5
#: Plausible RX levels [dBm]: the DW1000 reports about -120 ... -10 dBm; margin both ways.
MIN_RSSI_DBM = -150.0
MAX_RSSI_DBM = 10.0


def shown(value: Any, limit: int = 40) -> str:
    """``value`` as short, single-line JSON-like text for a message."""
    if isinstance(value, float):
        text = repr(value)
        return text if len(text) <= limit else f"{value:.6g}"
    try:
        text = json.dumps(value, ensure_ascii=True, allow_nan=True)
    except (TypeError, ValueError):
        text = type(value).__name__
    if isinstance(value, (list, dict)) and len(text) > limit:
        text = f"a {type(value).__name__} ({len(value)} entries)"
    return text if len(text) <= limit else text[:limit - 3] + "..."


def number(value: Any, where: str, *, lo: float | None = None, hi: float | None = None,
           null: bool = False) -> float:
    """A finite JSON number in [lo, hi]; None gives NaN when ``null`` is allowed."""
    if value is None and null:
        return float("nan")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"{where}: {shown(value)} is not a number")
    try:
        v = float(value)
    except OverflowError:
        raise InputError(f"{where}: {shown(value)} is not a finite number") from None
    if not math.isfinite(v):
        raise InputError(f"{where}: {shown(value)} is not a finite number")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise InputError(f"{where}: {v:g} is outside {_bound(lo)} ... {_bound(hi)}")
    return v


def _bound(b: float | None) -> str:
    return "any" if b is None else f"{b:g}"


def integer(value: Any, where: str, *, lo: int | None = None, hi: int | None = None,
            null: bool = False, default: int = 0) -> int:
    """An integral JSON number in [lo, hi] (``12.0`` accepted); None gives ``default``."""
    if value is None and null:
        return default
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"{where}: expected an integer, got {shown(value)}")
    if isinstance(value, float) and (not math.isfinite(value) or value != int(value)):
        raise InputError(f"{where}: expected an integer, got {shown(value)}")
    v = int(value)
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise InputError(f"{where}: {v} is outside {_bound(lo)} ... {_bound(hi)}")
    return v


def boolean(value: Any, where: str, *, null: bool = False, default: bool = False) -> bool:
    """A JSON true/false (None gives ``default`` when allowed)."""
    if value is None and null:
        return default
    if not isinstance(value, bool):
        raise InputError(f"{where}: expected true or false, got {shown(value)}")
    return value


def text(value: Any, where: str, *, null: bool = False, max_chars: int = 10_000) -> str:
    """A JSON string of at most ``max_chars`` (None gives '' when allowed)."""
    if value is None and null:
        return ""
    if not isinstance(value, str):
        raise InputError(f"{where}: expected a string, got {shown(value)}")
    if len(value) > max_chars:
        raise InputError(f"{where}: text of {len(value)} characters, at most {max_chars}")
    return value


def array(value: Any, where: str, *, null: bool = False, max_items: int = 100_000) -> list:
    """A JSON list (None gives [] when allowed)."""
    if value is None and null:
        return []
    if not isinstance(value, list):
        raise InputError(f"{where}: expected a list, got {shown(value)}")
    if len(value) > max_items:
        raise InputError(f"{where}: {len(value)} entries, at most {max_items}")
    return value


def mapping(value: Any, where: str, *, null: bool = False) -> dict:
    """A JSON object (None gives {} when allowed)."""
    if value is None and null:
        return {}
    if not isinstance(value, dict):
        raise InputError(f"{where}: expected an object, got {shown(value)}")
    return value


def matrix(value: Any, n: int, where: str, *, max_abs: float = 1e6) -> np.ndarray:
    """An n x n matrix of finite numbers of magnitude <= max_abs (a list of n lists)."""
    rows = array(value, where, max_items=n)
    if len(rows) != n or any(not isinstance(r, list) or len(r) != n for r in rows):
        raise InputError(f"{where}: expected a {n} x {n} matrix (a list of {n} lists of {n} numbers)")
    out = np.empty((n, n))
    for i, r in enumerate(rows):
        for j, x in enumerate(r):
            out[i, j] = number(x, f"{where}[{i}][{j}]", lo=-max_abs, hi=max_abs)
    return out


def covariance(value: Any, n: int, where: str, *, max_var: float = 1e6) -> np.ndarray:
    """An n x n covariance: finite, symmetric and positive semi-definite (within rounding)."""
    return covariance_array(matrix(value, n, where, max_abs=max_var), where, max_var=max_var)


def covariance_array(c: np.ndarray, where: str, *, max_var: float = 1e6) -> np.ndarray:
    """:func:`covariance` of a matrix already read (finite, square): magnitudes, symmetry
    and positive semi-definiteness."""
    n = c.shape[0]
    if c.size and float(np.max(np.abs(c))) > max_var:
        i, j = np.unravel_index(int(np.argmax(np.abs(c))), c.shape)
        raise InputError(f"{where}[{i}][{j}]: {c[i, j]:g} is outside {_bound(-max_var)} ... "
                         f"{_bound(max_var)}")
    scale = float(np.max(np.abs(c))) if c.size else 0.0
    tol = 1e-6 * scale + 1e-12
    if np.any(np.abs(c - c.T) > tol):
        i, j = np.unravel_index(int(np.argmax(np.abs(c - c.T))), c.shape)
        raise InputError(f"{where}: not symmetric ([{i}][{j}] = {c[i, j]:g} but "
                         f"[{j}][{i}] = {c[j, i]:g})")
    if np.any(np.diag(c) < -tol):
        k = int(np.argmin(np.diag(c)))
        raise InputError(f"{where}: negative variance {c[k, k]:g} on the diagonal ([{k}][{k}])")
    if n:
        w = np.linalg.eigvalsh(0.5 * (c + c.T))
        if w[0] < -1e-6 * max(scale, 1e-12) - 1e-12:
            raise InputError(f"{where}: not positive semi-definite (eigenvalue {w[0]:g})")
    return c
