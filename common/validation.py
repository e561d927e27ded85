"""Small argument validators shared by the public functions (they raise InvalidArgumentError)."""

from __future__ import annotations

import numpy as np

from common.errors import InvalidArgumentError


def as_array(
    value, name: str, shape: tuple[int | None, ...] | None = None, finite: bool = True
) -> np.ndarray:
    """Return ``value`` as a float64 array, checking its shape (None = any length) and finiteness."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidArgumentError(name, f"not a numeric array ({exc})") from None
    if shape is not None:
        if arr.ndim != len(shape) or any(
            s is not None and s != a for s, a in zip(shape, arr.shape, strict=False)
        ):
            want = "x".join("N" if s is None else str(s) for s in shape)
            raise InvalidArgumentError(name, f"expected shape {want}, got {arr.shape}")
    if finite and not np.all(np.isfinite(arr)):
        raise InvalidArgumentError(name, "contains NaN or inf")
    return arr


def positive(value: float, name: str) -> float:
    """Return ``value`` as a float, requiring it to be finite and > 0."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InvalidArgumentError(name, f"not a number: {value!r}") from None
    if not np.isfinite(v) or v <= 0.0:
        raise InvalidArgumentError(name, f"must be finite and > 0, got {value!r}")
    return v
