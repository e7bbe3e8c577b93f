"""Rotation matrix to quaternion, equal bit for bit to ``scipy.spatial.transform.Rotation``.

Meta-World observes some objects' orientation as
``Rotation.from_matrix(xmat.reshape(3, 3)).as_quat()`` (scalar last). That call costs tens of
microseconds per step; :func:`matrix_to_quat` computes the same four numbers in plain Python floats.

Exactness: SciPy converts an orthogonal matrix with Markley's method (the largest of the diagonal and
the trace picks which component is computed from the square root of the others), then divides by the
Euclidean norm, all in compiled double arithmetic without fused multiply-adds. The same operations in
the same order in Python give the same doubles. SciPy first orthogonalises a matrix whose Gram matrix
is not within ``atol=1e-12`` (``rtol=1e-5``) of the identity; MuJoCo's ``xmat`` comes from a unit
quaternion and is orthogonal to about 1e-16, far inside that tolerance. Where the Gram test is not
clearly passed, :func:`matrix_to_quat` repeats SciPy's own test and orthogonalisation with NumPy.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

_OFF_DIAGONAL_SURE = 0.5e-12
"""Half of SciPy's absolute tolerance: a Gram entry this small passes its test whatever the rounding."""
_DIAGONAL_SURE = 0.5e-5


def matrix_to_quat(m: Sequence[float]) -> tuple[float, float, float, float]:
    """``(x, y, z, w)`` of the row-major 3x3 rotation ``m`` (9 floats), as SciPy's ``as_quat()``."""
    if not _clearly_orthogonal(m):
        m = _orthogonalised(m)
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m
    trace = m00 + m11 + m22
    # The first largest of (m00, m11, m22, trace) decides, as numpy's argmax would.
    best, choice = m00, 0
    if m11 > best:
        best, choice = m11, 1
    if m22 > best:
        best, choice = m22, 2
    if trace > best:
        choice = 3
    if choice == 0:
        q = (1 - trace + 2 * m00, m10 + m01, m20 + m02, m21 - m12)
    elif choice == 1:
        q = (m01 + m10, 1 - trace + 2 * m11, m21 + m12, m02 - m20)
    elif choice == 2:
        q = (m02 + m20, m12 + m21, 1 - trace + 2 * m22, m10 - m01)
    else:
        q = (m21 - m12, m02 - m20, m10 - m01, 1 + trace)
    x, y, z, w = q
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    return x / norm, y / norm, z / norm, w / norm


def _clearly_orthogonal(m: Sequence[float]) -> bool:
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m
    off, on = _OFF_DIAGONAL_SURE, _DIAGONAL_SURE
    # Every comparison is False for NaN, so a matrix with NaN takes SciPy's own path.
    return (
        abs(m00 * m10 + m01 * m11 + m02 * m12) < off
        and abs(m00 * m20 + m01 * m21 + m02 * m22) < off
        and abs(m10 * m20 + m11 * m21 + m12 * m22) < off
        and abs(m00 * m00 + m01 * m01 + m02 * m02 - 1.0) < on
        and abs(m10 * m10 + m11 * m11 + m12 * m12 - 1.0) < on
        and abs(m20 * m20 + m21 * m21 + m22 * m22 - 1.0) < on
    )


def _orthogonalised(m: Sequence[float]) -> list[float]:
    """SciPy's own path for a matrix near its tolerance: its Gram test, then U @ Vt of the SVD."""
    matrix = np.asarray(m, dtype=np.float64).reshape(1, 3, 3)
    gram = matrix @ np.transpose(matrix, (0, 2, 1))
    if np.all(np.isclose(gram, np.eye(3), atol=1e-12)):
        return list(m)
    u, _, vt = np.linalg.svd(matrix)
    return (u @ vt).reshape(9).tolist()
