"""Multisine disturbances of SPEC A6: 15 sines, integer periods in an 81.92 s window."""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

__all__ = ['Multisine', 'SPEC_A6', 'spec_i1', 'spec_i2', 'WINDOW_S']

#: Measurement window (s): 4096 samples at 50 Hz.
WINDOW_S = 81.92

#: SPEC A6 table: (k1, phase1 rad, amp1 N at the grip, k2, phase2 rad, amp2 deg).
SPEC_A6 = (
    (6, 1.3758, 0.6995, 5, 2.6231, 1.5245),
    (14, 0.2956, 0.6975, 13, 4.3151, 1.6538),
    (23, 4.2654, 0.6932, 22, 3.7006, 1.8813),
    (38, 4.2681, 0.6819, 37, 5.8461, 2.2539),
    (53, 5.8728, 0.6660, 51, 5.3166, 2.4156),
    (73, 2.4096, 0.6394, 71, 3.3108, 2.3154),
    (103, 3.2636, 0.5926, 101, 0.5778, 1.9152),
    (139, 5.2211, 0.5338, 137, 4.1087, 1.5026),
    (194, 0.2172, 0.4517, 193, 2.6138, 1.0991),
    (227, 0.3359, 0.4097, 226, 4.4057, 0.9453),
    (263, 3.3282, 0.3701, 262, 5.7197, 0.8192),
    (313, 4.2170, 0.3246, 311, 4.7890, 0.6926),
    (383, 0.0484, 0.2753, 382, 1.6490, 0.5655),
    (458, 2.4091, 0.2358, 457, 0.2982, 0.4735),
    (547, 0.4200, 0.2009, 546, 4.6249, 0.3967),
)


@dataclass(frozen=True)
class Multisine:
    """``sum_j amp_j sin(w_j t + phase_j)``; w_j = 2 pi k_j / window (rad/s)."""

    k: np.ndarray
    amp: np.ndarray
    phase: np.ndarray
    window: float = WINDOW_S
    scale: float = 1.0

    @property
    def w(self) -> np.ndarray:
        return 2.0 * math.pi * self.k / self.window

    def __call__(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        arg = np.multiply.outer(t, self.w) + self.phase
        return self.scale * (np.sin(arg) @ self.amp)

    def scaled(self, scale: float) -> 'Multisine':
        return Multisine(self.k, self.amp, self.phase, self.window, scale)


def spec_i1(lever: float) -> Multisine:
    """i_1: moment on the stick (Nm) = force amplitude at the grip x lever."""
    tab = np.array(SPEC_A6)
    return Multisine(tab[:, 0].astype(int), tab[:, 2] * lever, tab[:, 1])


def spec_i2() -> Multisine:
    """i_2: disturbance at the controlled-system input (rad; SPEC gives degrees)."""
    tab = np.array(SPEC_A6)
    return Multisine(tab[:, 3].astype(int), np.radians(tab[:, 5]), tab[:, 4])
