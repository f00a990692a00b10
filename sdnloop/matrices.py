"""Numbers and matrix arguments as users write them, and shape checks with one message form.

Accepted: a bare number ``0.25`` (a 1x1 matrix), JSON nested lists ``[[1,0],[0,2]]`` (a flat list
is a column when ``vector=True``, otherwise a single row), or rows separated by ``;`` with entries by
spaces or commas: ``"1 0; 0 2"``.
"""

from __future__ import annotations

import contextlib
import json
import math
import warnings
from collections.abc import Iterator
from typing import Any

import numpy as np

from sdnloop.errors import InputError


def parse_number(text: Any, name: str) -> float:
    """A finite number from user input (a flag's text, a spec's value), or :class:`InputError`
    naming ``name`` and what was given (its first 40 characters)."""
    shown = text[:40] if isinstance(text, str) else text
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a number, got {shown!r}") from None
    if not math.isfinite(value):
        raise InputError(f"{name}: expected a finite number, got {shown!r}")
    return value


def parse_count(text: Any, name: str, minimum: int) -> int:
    """A whole number ``>= minimum`` from user input, or :class:`InputError` naming ``name``."""
    try:
        value = int(str(text).strip())
    except ValueError:
        raise InputError(f"{name}: expected an integer >= {minimum}, got {text!r}") from None
    if value < minimum:
        raise InputError(f"{name}: expected an integer >= {minimum}, got {text!r}")
    return value


def parse_matrix(value: Any, name: str) -> np.ndarray:
    """Return ``value`` as a finite 2-D float array, or raise :class:`InputError` naming ``name``."""
    form = "a number, nested lists like [[1,0],[0,2]], or rows like '1 0; 0 2'"
    if isinstance(value, np.ndarray):
        arr = value
    elif isinstance(value, bool):
        raise InputError(f"{name}: expected {form}, got {value!r}")
    elif isinstance(value, int | float):
        arr = np.array([[float(value)]])
    elif isinstance(value, str):
        arr = _parse_text(value, name, form)
    elif isinstance(value, list | tuple):
        arr = _from_lists(value, name, form)
    else:
        raise InputError(f"{name}: expected {form}, got {type(value).__name__}")
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    elif arr.ndim == 1:
        arr = arr.reshape(1, -1)
    if arr.ndim != 2 or arr.size == 0:
        raise InputError(f"{name}: expected {form}, got an array of shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: entries must be finite numbers (no NaN or infinity)")
    return arr.astype(float)


def parse_vector(value: Any, name: str, length: int | None = None) -> np.ndarray:
    """Return ``value`` as a finite 1-D float array (a number, a list, or a column/row matrix)."""
    if isinstance(value, list | tuple) and value and not isinstance(value[0], list | tuple):
        arr = _from_lists([value], name, "a list of numbers").ravel()
    else:
        m = parse_matrix(value, name)
        if 1 not in m.shape:
            raise InputError(f"{name}: expected a vector (a list of numbers), got {_dims(m)}")
        arr = m.ravel()
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: entries must be finite numbers (no NaN or infinity)")
    if length is not None and arr.size != length:
        raise InputError(f"{name}: expected a vector of length {length}, got length {arr.size}")
    return arr


def check_shape(arr: np.ndarray, name: str, rows: int | None = None, cols: int | None = None,
                square: bool = False) -> None:
    """Raise :class:`InputError` unless ``arr`` has the expected dimensions."""
    r, c = arr.shape
    if square and r != c:
        raise InputError(f"{name}: expected a square matrix (n x n), got {_dims(arr)}")
    want_r = "n" if rows is None else str(rows)
    want_c = "q" if cols is None else str(cols)
    if (rows is not None and r != rows) or (cols is not None and c != cols):
        raise InputError(f"{name}: expected a {want_r} x {want_c} matrix, got {_dims(arr)}")


def check_positive_definite(arr: np.ndarray, name: str) -> None:
    """Raise :class:`InputError` unless ``arr`` is symmetric positive definite."""
    check_shape(arr, name, square=True)
    if not np.allclose(arr, arr.T, rtol=1e-10, atol=1e-12):
        raise InputError(f"{name}: expected a symmetric positive definite matrix, it is not symmetric")
    if np.linalg.eigvalsh(arr).min() <= 0:
        raise InputError(f"{name}: expected a symmetric positive definite matrix (all eigenvalues > 0)")


@contextlib.contextmanager
def quiet_float_errors() -> Iterator[None]:
    """Silence numpy's floating-point warnings (overflow, invalid value, ...) and any RuntimeWarning
    for one computation whose result the caller then checks for finiteness itself: a user's huge
    matrix must end in one clear error line, not in library warnings printed before it."""
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def as_lists(arr: np.ndarray) -> list[list[float]]:
    """A matrix as JSON-ready nested lists; a scalar becomes ``[[x]]``."""
    return np.atleast_2d(np.asarray(arr, dtype=float)).tolist()


def _dims(arr: np.ndarray) -> str:
    return " x ".join(str(s) for s in arr.shape)


def _parse_text(text: str, name: str, form: str) -> np.ndarray:
    text = text.strip()
    if not text:
        raise InputError(f"{name}: expected {form}, got an empty string")
    if text[0] == "[":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(f"{name}: expected {form}, got invalid JSON ({exc.msg})") from None
        if isinstance(data, int | float) and not isinstance(data, bool):
            return np.array([[float(data)]])
        if not isinstance(data, list):
            raise InputError(f"{name}: expected {form}, got {text!r}")
        return _from_lists(data, name, form)
    rows = [r for r in text.split(";")]
    try:
        parsed = [[float(tok) for tok in r.replace(",", " ").split()] for r in rows]
    except ValueError:
        raise InputError(f"{name}: expected {form}, got {text!r}") from None
    return _from_lists(parsed, name, form)


def _from_lists(data: Any, name: str, form: str) -> np.ndarray:
    if data and all(isinstance(v, int | float) and not isinstance(v, bool) for v in data):
        data = [data]
    if not data or not all(isinstance(r, list | tuple) for r in data):
        raise InputError(f"{name}: expected {form}, got {data!r}")
    widths = {len(r) for r in data}
    if len(widths) != 1 or 0 in widths:
        raise InputError(f"{name}: every row must have the same number of entries, got {sorted(widths)}")
    for row in data:
        for v in row:
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise InputError(f"{name}: entries must be numbers, got {v!r}")
    return np.array(data, dtype=float)
