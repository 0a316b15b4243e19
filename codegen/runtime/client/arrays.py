"""Numbers in and out of the client: checked flat lists from sequences or numpy arrays, and
results as numpy arrays when numpy can be imported (else lists)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from types import ModuleType
from typing import Any

#: numpy when it can be imported, else None (the client then works on lists).
np: ModuleType | None
try:  # optional
    import numpy

    np = numpy
except ImportError:  # pragma: no cover - exercised in a subprocess test
    np = None


def vector(values: list[float]) -> Any:
    """`values` as a float array (numpy) or the list itself."""
    return np.array(values, dtype=float) if np is not None else values


def reshape(values: list[float], shape: tuple[int, ...]) -> Any:
    """Nested lists of `shape` from a flat row-major list."""
    out: Any = values
    for n in reversed(shape[1:]):
        out = [out[i : i + n] for i in range(0, len(out), n)]
    return out


def flatten(name: str, value: Any) -> tuple[tuple[int, ...], list[float]]:
    """(shape, row-major floats) of a number, nested sequence or numpy array."""
    if np is not None and isinstance(value, np.ndarray):
        if value.dtype.kind not in "iuf":
            raise ValueError(f"{name}: expected numbers, got an array of dtype {value.dtype}")
        return value.shape, value.astype(float).ravel().tolist()
    if isinstance(value, list) and all(type(v) is float for v in value):
        return (len(value),), value  # fast path: a flat list of floats
    return _nested(name, value)


def _nested(name: str, value: Any) -> tuple[tuple[int, ...], list[float]]:
    if isinstance(value, (bool, str, bytes, Mapping)):
        raise ValueError(f"{name}: expected numbers, found {type(value).__name__} {value!r:.60}")
    if isinstance(value, (int, float)):
        return (), [float(value)]
    if hasattr(value, "__float__") and not hasattr(value, "__len__"):
        return (), [float(value)]
    if np is not None and isinstance(value, np.ndarray):
        return flatten(name, value)
    try:
        items = list(value)
    except TypeError:
        raise ValueError(f"{name}: expected numbers, found {type(value).__name__}") from None
    shapes: set[tuple[int, ...]] = set()
    flat: list[float] = []
    for item in items:
        shp, sub = _nested(name, item)
        shapes.add(shp)
        flat.extend(sub)
    if len(shapes) > 1:
        raise ValueError(f"{name}: ragged nested sequence (rows of different lengths)")
    return (len(items),) + (shapes.pop() if shapes else ()), flat


def _index(shape: tuple[int, ...], k: int) -> str:
    idx = []
    for n in reversed(shape):
        k, r = divmod(k, n)
        idx.append(r)
    return "[" + ", ".join(str(i) for i in reversed(idx)) + "]"


def check_finite(name: str, shape: tuple[int, ...], flat: list[float]) -> None:
    """ValueError naming the first non-finite value of `flat` by its index in `shape`."""
    if all(map(math.isfinite, flat)):
        return
    k = next(i for i, v in enumerate(flat) if not math.isfinite(v))
    raise ValueError(
        f"{name}{_index(shape or (len(flat),), k)} = {flat[k]!r}: every value must be finite"
    )


def checked(name: str, value: Any, *shapes: tuple[int, ...]) -> tuple[tuple[int, ...], list[float]]:
    """Checked (shape, floats) of `value`, whose shape must be one of `shapes` (if given)."""
    shp, flat = flatten(name, value)
    if shapes and shp not in shapes:
        want = " or ".join(str(s) for s in shapes)
        raise ValueError(f"{name}: expected shape {want}, provided {shp}")
    check_finite(name, shp, flat)
    return shp, flat


def check_penalty(initial_penalty: float | None) -> float | None:
    """`initial_penalty` as a float (None stays None); ValueError unless finite and > 0."""
    if initial_penalty is None:
        return None
    try:
        c = float(initial_penalty)
    except (TypeError, ValueError):
        c = math.nan
    if not (math.isfinite(c) and c > 0):
        raise ValueError(
            f"initial_penalty: must be a finite number > 0, provided {initial_penalty!r}"
        )
    return c
