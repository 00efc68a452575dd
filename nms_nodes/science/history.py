"""Sample history with cubic Hermite interpolation, for delays exact to well under a sample.

A delayed signal is needed at RK4 stage times, between samples. Holding samples adds half a
sample of delay (6 % error in SPEC A6); cubic Hermite on value and derivative is 4th-order
accurate, matching RK4. Before the first sample the system is at rest: value 0.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ['HermiteHistory']


def _hermite(y0, y1, d0, d1, s: float, h: float):
    """Cubic Hermite value and derivative at fraction s of a step h (d0, d1 scaled by h)."""
    s2 = s * s
    s3 = s2 * s
    value = ((2 * s3 - 3 * s2 + 1) * y0 + (s3 - 2 * s2 + s) * d0
             + (-2 * s3 + 3 * s2) * y1 + (s3 - s2) * d1)
    deriv = ((6 * s2 - 6 * s) * y0 + (3 * s2 - 4 * s + 1) * d0
             + (-6 * s2 + 6 * s) * y1 + (3 * s2 - 2 * s) * d1) / h
    return value, deriv


class HermiteHistory:
    """Values and derivatives of ``width`` signals at ticks 0..n-1 (step h).

    ``at(q)`` interpolates at q ticks (q may be fractional and negative).
    """

    def __init__(self, n: int, width: int, h: float):
        self.h = h
        self.val = np.zeros((n, width))
        self.der = np.zeros((n, width))
        self.count = 0  # samples 0..count-1 are set
        self._v: list[float] = []  # first signal as Python floats, for at1()
        self._d: list[float] = []

    def push(self, k: int, value, deriv):
        if k != self.count:
            raise ValueError(f'history: sample {k} pushed, expected {self.count}')
        self.val[k] = value
        self.der[k] = deriv
        self._v.append(float(self.val[k, 0]))
        self._d.append(float(self.der[k, 0]))
        self.count += 1

    def _segment(self, q: float) -> tuple[int, float]:
        """(j, s): q = j + s ticks with 0 <= s < 1, after checking the samples exist."""
        j = math.floor(q)
        s = q - j
        last = j if s == 0.0 else j + 1
        if last >= self.count:
            raise IndexError(f'history: sample {last} not yet available')
        return j, s

    def at1(self, q: float) -> tuple[float, float]:
        """:meth:`at` for the first signal, in Python floats (the per-stage hot path)."""
        if q < 0.0:
            return 0.0, 0.0
        j, s = self._segment(q)
        if s == 0.0:
            return self._v[j], self._d[j]
        h = self.h
        return _hermite(self._v[j], self._v[j + 1], self._d[j] * h, self._d[j + 1] * h, s, h)

    @staticmethod
    def needed(q: float) -> int:
        """Highest sample index needed to evaluate at q ticks (-1: none)."""
        if q <= 0.0:
            return -1 if q < 0.0 else 0
        j = math.floor(q)
        return j if q == j else j + 1

    def at(self, q: float) -> tuple[np.ndarray, np.ndarray]:
        """Value and derivative at q ticks; zero before tick 0."""
        if q < 0.0:
            z = np.zeros(self.val.shape[1])
            return z, z
        j, s = self._segment(q)
        if s == 0.0:
            return self.val[j], self.der[j]
        h = self.h
        return _hermite(self.val[j], self.val[j + 1], self.der[j] * h, self.der[j + 1] * h,
                        s, h)
