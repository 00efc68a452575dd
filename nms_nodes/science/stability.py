"""Closed-loop stability of pilot + neuromuscular system + aircraft (SPEC A4).

The blocks of :mod:`nms_nodes.science.models` are interconnected with Pade approximants of
the two delays; the loop is stable when every eigenvalue of the closed-loop state matrix has
a negative real part. The internal-model loop (1 + H_f G_q) is checked on its own too.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import factorial

import numpy as np
from scipy import signal

from nms_nodes.science.linear import StateSpace
from nms_nodes.science.models import (ADMITTANCE, arm_stick_ss, controller_ss, pilot_ss,
                                      roll_ss, ServoModel)
from nms_nodes.science.params import RollParams, StickParams, Subject

__all__ = ['closed_loop', 'connect', 'pade', 'Stability']


def pade(delay: float, order: int) -> StateSpace:
    """Pade approximant of e^{-s delay}: u = [v, v'], y = [v_delayed, d/dt v_delayed]."""
    n = order
    c = [factorial(2 * n - k) * factorial(n) / (factorial(2 * n) * factorial(k)
                                                * factorial(n - k)) for k in range(n + 1)]
    num = [ck * (-delay) ** k for k, ck in enumerate(c)][::-1]
    den = [ck * delay ** k for k, ck in enumerate(c)][::-1]
    A, B, C, D = signal.tf2ss(num, den)
    # derivative output: y' = C (A z + B v) + D v'
    C2 = np.vstack([C, C @ A])
    B2 = np.hstack([B, np.zeros_like(B)])
    D2 = np.array([[D[0, 0], 0.0], [(C @ B)[0, 0], D[0, 0]]])
    return StateSpace(A, B2, C2, D2)


def connect(blocks: list[StateSpace], wiring: dict) -> np.ndarray:
    """Closed-loop A of blocks with inputs u = K y.

    wiring: {(block, input): [(gain, block, output), ...]}; unlisted inputs are zero.
    """
    ms = [b.B.shape[1] for b in blocks]
    ps = [b.C.shape[0] for b in blocks]
    uo, yo = np.cumsum([0] + ms), np.cumsum([0] + ps)
    from scipy.linalg import block_diag
    A = block_diag(*[b.A for b in blocks])
    B = block_diag(*[b.B for b in blocks])
    C = block_diag(*[b.C for b in blocks])
    D = block_diag(*[b.D for b in blocks])
    K = np.zeros((uo[-1], yo[-1]))
    for (bi, ui), srcs in wiring.items():
        for gain, bj, yj in srcs:
            K[uo[bi] + ui, yo[bj] + yj] += gain
    M = np.linalg.solve(np.eye(yo[-1]) - D @ K, C)
    return A + B @ K @ M


@dataclass(frozen=True)
class Stability:
    """Verdict with the least-damped roots (1/s)."""

    stable: bool
    internal_model_stable: bool
    max_real: float
    max_real_internal: float
    roots: np.ndarray

    def as_dict(self):
        return {'stable': bool(self.stable), 'internal_model_stable':
                bool(self.internal_model_stable), 'max_real_part': float(self.max_real),
                'max_real_part_internal_model': float(self.max_real_internal),
                'least_damped_roots': [[float(r.real), float(r.imag)] for r in self.roots]}


def closed_loop(subject: Subject, stick: StickParams, roll: RollParams = RollParams(),
                order: int = 8) -> Stability:
    """Eigenvalues of the full loop of SPEC A4 with order-``order`` Pade delays."""
    servo = ServoModel.of(stick, ADMITTANCE)
    plant = arm_stick_ss(subject.arm, servo)   # u q_m, m_wl, u | y m_s, x_l, xd_l, x_s, xd_s
    ctrl = controller_ss(subject.controller, subject.arm, servo)  # u x_t, d_n, w | y q_m.. x_li
    dn = pade(subject.controller.dt_n, order)          # u d, d' | y d_n, d_n'
    rl = roll_ss(roll)                                  # u x_s, i_2 | y phi, phid
    dp = pade(subject.pilot.dt_p, order)               # u e, e' | y e_d, e_d'
    pil = pilot_ss(subject.pilot)                      # u u_d, ud_d, n | y x_t, r
    P, Cn, Dn, R, Dp, Pi = range(6)
    wiring = {
        (P, 0): [(1.0, Cn, 0)],
        (Cn, 0): [(1.0, Pi, 0)],
        (Cn, 1): [(1.0, Dn, 0)],
        (Dn, 0): [(1.0, Cn, 3), (-1.0, P, 1)],
        (Dn, 1): [(1.0, Cn, 4), (-1.0, P, 2)],
        (R, 0): [(1.0, P, 3)],
        (Dp, 0): [(-1.0, R, 0)],
        (Dp, 1): [(-1.0, R, 1)],
        (Pi, 0): [(1.0, Dp, 0)],
        (Pi, 1): [(1.0, Dp, 1)],
    }
    A = connect([plant, ctrl, dn, rl, dp, pil], wiring)
    roots = np.linalg.eigvals(A)
    # the remnant filter and the unused lead-lag state (pure gain) are decoupled stable modes
    im_roots = np.linalg.eigvals(ctrl.A[:6, :6])
    order_idx = np.argsort(-roots.real)
    return Stability(bool(roots.real.max() < 0), bool(im_roots.real.max() < 0),
                     float(roots.real.max()), float(im_roots.real.max()),
                     roots[order_idx[:6]])
