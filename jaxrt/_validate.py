"""Reading JSON values with a field path, so every error names the file, the field and the problem."""

from __future__ import annotations

import math
from typing import Any, Iterable

import numpy as np

from ._errors import SceneError


def _describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


class Reader:
    """Validates parts of one scene document; ``file`` is only used in messages."""

    def __init__(self, file: str | None):
        self.file = file

    def fail(self, field: str, problem: str) -> SceneError:
        return SceneError(self.file, field, problem)

    def object(self, value: Any, field: str, allowed: Iterable[str], required: Iterable[str] = ()) -> dict:
        if not isinstance(value, dict):
            raise self.fail(field, f"expected an object, got {_describe(value)}")
        allowed = set(allowed)
        for key in value:
            if not isinstance(key, str):
                raise self.fail(field, f"keys must be strings, got {_describe(key)}")
            if key.startswith("_"):
                continue
            if key not in allowed:
                raise self.fail(_join(field, key), f"unknown field (expected one of: {', '.join(sorted(allowed))})")
        for key in required:
            if key not in value:
                raise self.fail(_join(field, key), "missing required field")
        return {k: v for k, v in value.items() if not k.startswith("_")}

    def number(self, value: Any, field: str, *, gt: float | None = None, ge: float | None = None,
               lt: float | None = None) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(field, f"expected a number, got {_describe(value)}")
        try:
            x = float(value)
        except OverflowError:  # an int beyond the float range
            raise self.fail(field, f"must be finite, got {_describe(value)}") from None
        if not math.isfinite(x):
            raise self.fail(field, f"must be finite, got {_describe(value)}")
        if gt is not None and not x > gt:
            raise self.fail(field, f"must be > {gt:g}, got {x:g}")
        if ge is not None and not x >= ge:
            raise self.fail(field, f"must be >= {ge:g}, got {x:g}")
        if lt is not None and not x < lt:
            raise self.fail(field, f"must be < {lt:g}, got {x:g}")
        return x

    def integer(self, value: Any, field: str, *, ge: int | None = None) -> int:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (
            isinstance(value, float) and not (math.isfinite(value) and value.is_integer())
        ):
            raise self.fail(field, f"expected an integer, got {_describe(value)}")
        n = int(value)
        if ge is not None and n < ge:
            raise self.fail(field, f"must be >= {ge}, got {n}")
        return n

    def boolean(self, value: Any, field: str) -> bool:
        if not isinstance(value, bool):
            raise self.fail(field, f"expected true or false, got {_describe(value)}")
        return value

    def string(self, value: Any, field: str, choices: Iterable[str] | None = None) -> str:
        if not isinstance(value, str):
            raise self.fail(field, f"expected a string, got {_describe(value)}")
        if choices is not None:
            choices = list(choices)
            if value not in choices:
                raise self.fail(field, f"must be one of {', '.join(map(repr, choices))}, got {value!r}")
        return value

    def vector(self, value: Any, field: str, n: int = 3, *, nonzero: bool = False) -> np.ndarray:
        if not isinstance(value, (list, tuple)) or len(value) != n:
            raise self.fail(field, f"expected a list of {n} numbers, got {_describe(value)}")
        v = np.array([self.number(x, f"{field}[{i}]") for i, x in enumerate(value)], dtype=np.float64)
        if nonzero and not np.any(v != 0):
            raise self.fail(field, "must not be the zero vector")
        return v

    def direction(self, value: Any, field: str) -> np.ndarray:
        """A non-zero 3-vector, returned as a unit vector (exact for tiny and huge inputs alike)."""
        return unit(self.vector(value, field, nonzero=True))

    def color(self, value: Any, field: str) -> np.ndarray:
        """A colour: a number ``x`` (meaning ``[x, x, x]``) or three numbers, each finite and >= 0."""
        if isinstance(value, (list, tuple)):
            v = self.vector(value, field, 3)
            for i, x in enumerate(v):
                if x < 0:
                    raise self.fail(f"{field}[{i}]", f"must be >= 0, got {x:g}")
            return v
        x = self.number(value, field, ge=0)
        return np.full(3, x)

    def array(self, value: Any, field: str, cols: int, *, integer: bool = False) -> np.ndarray:
        """An ``N x cols`` list of lists of numbers (JSON numbers only: no strings, no booleans)."""
        if not isinstance(value, (list, tuple)):
            raise self.fail(field, f"expected a list of {cols}-element lists, got {_describe(value)}")
        for i, row in enumerate(value):
            if not isinstance(row, (list, tuple)) or len(row) != cols:
                raise self.fail(f"{field}[{i}]", f"expected a list of {cols} numbers, got {_describe(row)}")
            for j, x in enumerate(row):
                if isinstance(x, bool) or not isinstance(x, (int, float)):
                    raise self.fail(f"{field}[{i}][{j}]", f"expected a number, got {_describe(x)}")
        try:
            a = np.array(value, dtype=np.float64).reshape(-1, cols)
        except OverflowError:  # an int beyond the float range
            for i, row in enumerate(value):
                for j, x in enumerate(row):
                    self.number(x, f"{field}[{i}][{j}]")
            raise  # unreachable: number() names the element
        bad = ~np.isfinite(a)
        if bad.any():
            i, j = map(int, np.argwhere(bad)[0])
            raise self.fail(f"{field}[{i}][{j}]", "must be finite")
        if integer:
            frac = a != np.round(a)
            if frac.any():
                i, j = map(int, np.argwhere(frac)[0])
                raise self.fail(f"{field}[{i}][{j}]", f"expected an integer, got {a[i, j]:g}")
            big = np.abs(a) >= 2.0**62
            if big.any():  # no mesh has that many vertices; keep the int64 cast exact
                i, j = map(int, np.argwhere(big)[0])
                raise self.fail(f"{field}[{i}][{j}]", f"index out of range, got {a[i, j]:g}")
            return a.astype(np.int64)
        return a


def unit(v: np.ndarray) -> np.ndarray:
    """``v / |v|`` for a finite non-zero vector, scaled first so that neither tiny nor huge
    components underflow or overflow in the norm."""
    w = v / np.max(np.abs(v))
    return w / np.linalg.norm(w)


def _join(field: str, key: str) -> str:
    return f"{field}.{key}" if field else key
