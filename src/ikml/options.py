"""The one validation of options from configs and keyword arguments: integers, finite numbers,
precisions. Each raises a ValueError naming the option, never a deep traceback later."""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np
import torch

__all__ = ["option_float", "option_int", "parse_dtype", "plain_option"]


def plain_option(name: str, value: Any) -> Any:
    """An option value from Python or numpy as plain Python: numpy scalars (``np.int64(50)``,
    ``np.float32(0.5)``, ``np.bool_``) become int, float, bool; lists, tuples and mappings are
    converted inside; a NaN or infinite number is refused by a ValueError naming the option
    (configs cannot hold numpy types, and no option means anything by NaN)."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if isinstance(value, list | tuple):
        return type(value)(plain_option(f"{name}[{i}]", v) for i, v in enumerate(value))
    if isinstance(value, dict):
        return {k: plain_option(f"{name}.{k}", v) for k, v in value.items()}
    return value


def option_int(name: str, value: Any, low: int | None = None, high: int | None = None) -> int:
    """An option that must be an integer in [low, high]; ValueError naming it.

    Integral floats (``30.0``, as sweeps produce) and numpy scalars pass; ``0.5``, bools,
    strings, NaN and infinities do not."""
    ok = isinstance(value, numbers.Integral) or (
        isinstance(value, numbers.Real)
        and math.isfinite(float(value))
        and float(value).is_integer()
    )
    ok = ok and not isinstance(value, bool | np.bool_)
    if ok and ((low is not None and value < low) or (high is not None and value > high)):
        ok = False
    if not ok:
        if low is not None and high is not None:
            bound = f" in [{low}, {high}]"
        elif low is not None:
            bound = f" >= {low}"
        else:
            bound = "" if high is None else f" <= {high}"
        raise ValueError(f"{name} must be an integer{bound}, got {value!r}")
    return int(value)


def option_float(
    name: str,
    value: Any,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
) -> float:
    """An option that must be a finite number in [low, high] (``low_open``: > low);
    ValueError naming it. NaN, infinities, bools and strings never pass."""
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if ok:
        value = float(value)
        ok = math.isfinite(value)
        if ok and low is not None:
            ok = value > low if low_open else value >= low
        if ok and high is not None:
            ok = value <= high
    if not ok:
        if low == 0.0 and low_open and high is None:
            raise ValueError(f"{name} must be a positive number, got {value!r}")
        lo = "" if low is None else f"{'>' if low_open else '>='} {low:g}"
        hi = "" if high is None else f"<= {high:g}"
        bounds = " and ".join(b for b in (lo, hi) if b)
        raise ValueError(
            f"{name} must be a finite number{' ' + bounds if bounds else ''}, got {value!r}"
        )
    return value


_DTYPES = {"float64": torch.float64, "float32": torch.float32}


def parse_dtype(name: str) -> torch.dtype:
    """A solver's working precision from its config name (``"float64"`` or ``"float32"``)."""
    if name not in _DTYPES:
        raise ValueError(f"dtype must be one of {sorted(_DTYPES)}, got {name!r}")
    return _DTYPES[name]
