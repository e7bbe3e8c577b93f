"""Reward-shaping arithmetic of Meta-World's v2 rewards, on Python scalars.

Meta-World's rewards build on dm_control's ``tolerance`` (only its ``long_tail`` and ``gaussian``
sigmoids occur, always with value 0.1 at the margin) and the Hamacher t-norm, evaluated with NumPy on
scalars. These functions give the same numbers and the same result types for the argument types those
rewards pass:

- plain ``+ - * /`` and comparisons are IEEE operations whatever the scalar type, so Python floats
  and NumPy float64 scalars give the same bits; ``x ** 2`` on either calls the C library's ``pow``;
- a NumPy scalar argument of the action's dtype (the gripper command: float32, float64, ...) keeps
  NumPy's promotion: Python floats meeting a float32 scalar are rounded to float32 first, as in
  Meta-World, because these functions leave the operators to the operand types;
- ``exp``/``log`` go through NumPy (its SIMD kernels may differ from ``math`` in the last bit);
- a Euclidean norm is ``sqrt(v.dot(v))``, what ``np.linalg.norm`` computes for a vector, so the same
  BLAS ``dot`` sums it.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

_VALUE_AT_MARGIN = 0.1
# Meta-World's scales are NumPy float64 scalars (computed here the same way), so they promote a float32
# or float16 distance to float64 (and keep a longdouble one), where a Python float would keep the
# distance's dtype; for a Python float or a float64 both agree, and the Python float is cheaper.
_LONG_TAIL_SCALE_64 = np.sqrt(1 / _VALUE_AT_MARGIN - 1)
_GAUSSIAN_SCALE_64 = np.sqrt(-2 * np.log(_VALUE_AT_MARGIN))
_LONG_TAIL_SCALE, _GAUSSIAN_SCALE = float(_LONG_TAIL_SCALE_64), float(_GAUSSIAN_SCALE_64)


def norm(v: np.ndarray) -> float:
    """Euclidean norm of a float64 vector, as ``float(np.linalg.norm(v))``."""
    return math.sqrt(v.dot(v))


def _margins_out(x: Any, lower: float, upper: float, margin: Any) -> Any:
    """How many margins ``x`` lies outside ``[lower, upper]``: None inside, 0 outside a zero margin."""
    if margin < 0:
        raise ValueError(f"`margin` must be non-negative. Current value: {margin}")
    if lower <= x <= upper:
        return None
    if margin == 0:
        return 0
    return (lower - x if x < lower else x - upper) / margin


def long_tail(x: Any, lower: float, upper: float, margin: Any) -> float:
    """1 inside ``[lower, upper]``, else ``1 / ((3 d)^2 + 1)``, ``d`` margins outside (0 for margin 0)."""
    d = _margins_out(x, lower, upper, margin)
    if d is None or margin == 0:
        return 1.0 if d is None else 0.0
    scaled = d * (_LONG_TAIL_SCALE_64 if isinstance(d, np.floating) else _LONG_TAIL_SCALE)
    return float(1 / (scaled**2 + 1))


def gaussian(x: Any, lower: float, upper: float, margin: Any) -> float:
    """1 inside ``[lower, upper]``, else ``exp(-(s d)^2 / 2)``, 0.1 at one margin out (0 for margin 0)."""
    d = _margins_out(x, lower, upper, margin)
    if d is None or margin == 0:
        return 1.0 if d is None else 0.0
    scaled = d * (_GAUSSIAN_SCALE_64 if isinstance(d, np.floating) else _GAUSSIAN_SCALE)
    return float(np.exp(-0.5 * scaled**2))


def hamacher(a: Any, b: Any) -> Any:
    """The Hamacher product ``ab / (a + b - ab)`` of two values in [0, 1] (0 when both are 0)."""
    if not ((0.0 <= a <= 1.0) and (0.0 <= b <= 1.0)):
        raise ValueError(f"a ({b}) and b ({b}) must range between 0 and 1")
    denominator = a + b - (a * b)
    product = ((a * b) / denominator) if denominator > 0 else 0
    assert 0.0 <= product <= 1.0
    return product
