"""The null space of a dof x n structure matrix without an SVD, for the kernels of the closed form and the QP.

With J = [A | B] (A the first dof columns, B the other r = n - dof), one LU solve with partial pivoting (LAPACK
dgesv) gives X = A^-1 [B | w]: the columns of V = [-A^-1 B; I] span the null space of J and x = [A^-1 w; 0]
solves J x = w. For r = 2, `orthonormal2` turns V into an orthonormal basis N = V L^-T (L L^T = V^T V, the
Cholesky factor of the 2 x 2 Gram matrix: Gram-Schmidt on the columns of V) and x into p = x - N N^T x =
pinv(J) w, in Python floats. A singular A (LAPACK's info > 0) or a badly conditioned one (|A^-1 B|_F > 1e4) is
reported (None), and the caller hands the solve to its SVD or full-QP reference, which also judges the rank of J.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg.lapack import dgesv

GROWTH_LIMIT = 1e4  # |A^-1 B|_F above this: A is too badly conditioned for the kernels


class LuNullSpace:
    """Preallocated buffers for X = A^-1 [B | w] of a dof x n structure matrix."""

    def __init__(self, dof: int, n: int):
        self.dof, self.n = dof, n
        # [A | B | w] in column-major order: A and [B | w] are views that LAPACK overwrites in place
        self._buf = np.zeros((dof, n + 1), order="F")
        self._a = self._buf[:, :dof]
        self._b = self._buf[:, dof:]
        self.finite = True  # False: the last solve's J or w was not finite

    def solve(self, J: np.ndarray, w: np.ndarray):
        """X = A^-1 [B | w] as dof rows of r + 1 floats, or None if A is singular or J, w hold a NaN or an
        infinity (then ``finite`` is False)."""
        buf = self._buf
        buf[:, : self.n] = J
        buf[:, -1] = w
        s = float(buf.sum())  # one reduction checks J and w: the sum of finite values is finite
        self.finite = s - s == 0.0
        if not self.finite:
            return None
        _, _, X, info = dgesv(self._a, self._b, overwrite_a=1, overwrite_b=1)
        if info != 0:
            return None
        return X.tolist()


def orthonormal2(Xl):
    """For r = 2: (rows of N as (N_i0, N_i1) pairs, p = pinv(J) w as a list) from the rows of X = A^-1 [B | w],
    or None if |A^-1 B|_F > GROWTH_LIMIT (or not finite)."""
    g00 = g11 = 1.0  # V^T V = X_B^T X_B + I and V^T x = -X_B^T X_w
    g01 = h0 = h1 = 0.0
    for x0, x1, xw in Xl:
        g00 += x0 * x0
        g01 += x0 * x1
        g11 += x1 * x1
        h0 -= x0 * xw
        h1 -= x1 * xw
    if not g00 + g11 <= GROWTH_LIMIT * GROWTH_LIMIT:  # also NaN
        return None
    l00 = math.sqrt(g00)
    l10 = g01 / l00
    l11 = math.sqrt(g11 - l10 * l10)
    i00, i11 = 1.0 / l00, 1.0 / l11
    c1 = h0 * i00  # N^T x = L^-1 V^T x
    c2 = (h1 - l10 * c1) * i11
    Nl = []
    p = []
    for x0, x1, xw in Xl:  # rows of A: v = (-x0, -x1)
        a = -x0 * i00
        b = (-x1 - l10 * a) * i11
        Nl.append((a, b))
        p.append(xw - c1 * a - c2 * b)
    b = -l10 * i00 * i11  # the identity rows of V: (1, 0) and (0, 1)
    Nl.append((i00, b))
    Nl.append((0.0, i11))
    p.append(-c1 * i00 - c2 * b)
    p.append(-c2 * i11)
    return Nl, p
