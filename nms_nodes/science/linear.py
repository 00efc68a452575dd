"""Continuous linear state-space blocks and RK4 with stage-value exchange.

Every model of Study A is linear between its limits, ``x' = A x + B u, y = C x + D u``.
One RK4 step evaluates the derivative at four stages (c = 0, 1/2, 1/2, 1). A block that
receives the *stage values* of its inputs from another block, and returns the stage values
of its outputs, computes exactly what one RK4 step of the coupled system would: splitting
the model across processes then costs no accuracy (SPEC A6, "Numerical accuracy").
:class:`ExactMap` is the same exchange with the step integrated exactly: each input the
quadratic through its stage values, the stages' outputs the exact solution at their times.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ['ExactMap', 'lead_lag', 'rk4_stages', 'Rk4Map', 'STAGE_C', 'StateSpace',
           'StepMap']

#: RK4 stage times as fractions of the step.
STAGE_C = (0.0, 0.5, 0.5, 1.0)


@dataclass(frozen=True)
class StateSpace:
    """``x' = A x + B u``, ``y = C x + D u``; shapes (n,n), (n,m), (p,n), (p,m)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray

    def __post_init__(self):
        n, m, p = self.A.shape[0], self.B.shape[1], self.C.shape[0]
        if (self.A.shape != (n, n) or self.B.shape != (n, m) or self.C.shape != (p, n)
                or self.D.shape != (p, m)):
            raise ValueError('inconsistent state-space shapes')

    def freqresp(self, w: np.ndarray) -> np.ndarray:
        """Frequency response at w (rad/s): complex array (len(w), p, m)."""
        n = self.A.shape[0]
        out = np.empty((len(w), self.C.shape[0], self.B.shape[1]), dtype=complex)
        for i, wi in enumerate(np.atleast_1d(w)):
            out[i] = self.C @ np.linalg.solve(1j * wi * np.eye(n) - self.A, self.B) + self.D
        return out


def rk4_stages(ss: StateSpace, x: np.ndarray, u_stages: np.ndarray, h: float):
    """One RK4 step with given input stage values.

    Parameters
    ----------
    ss : StateSpace
    x : (n,) state at the start of the step.
    u_stages : (4, m) inputs at the four RK4 stages.
    h : step (s).

    Returns
    -------
    x_next : (n,) state at the end of the step.
    y_stages : (4, p) outputs at the four stages (y_stages[0] is the output at the start).
    x_stages : (4, n) the stage states.
    """
    A, B = ss.A, ss.B
    xs = np.empty((4, x.shape[0]))
    xs[0] = x
    k1 = A @ x + B @ u_stages[0]
    xs[1] = x + 0.5 * h * k1
    k2 = A @ xs[1] + B @ u_stages[1]
    xs[2] = x + 0.5 * h * k2
    k3 = A @ xs[2] + B @ u_stages[2]
    xs[3] = x + h * k3
    k4 = A @ xs[3] + B @ u_stages[3]
    x_next = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    y = xs @ ss.C.T + u_stages @ ss.D.T
    return x_next, y, xs


def lead_lag(gain: float, tau_l: float, tau_i: float):
    """``gain (1 + tau_l s)/(1 + tau_i s)`` as (a, b, c, d) of ``z' = a z + b u, y = c z + d u``.

    With tau_i = 0 the block must be a pure gain (tau_l = 0); the caller checks.
    """
    if tau_i <= 0.0:
        return -1.0, 0.0, 0.0, gain
    return -1.0 / tau_i, 1.0 / tau_i, gain * (1.0 - tau_l / tau_i), gain * tau_l / tau_i


class StepMap:
    """One step of a linear block as an affine map of its start state and stage inputs:
    ``x_next = Phi x + Gamma u``, ``y_stages = Psi x + Omega u`` (u = U.ravel(), U (4, m)
    the inputs at the stages :data:`STAGE_C`). Subclasses say how the step is integrated."""

    n: int
    m: int
    p: int
    Phi: np.ndarray
    Gamma: np.ndarray
    Psi: np.ndarray
    Omega: np.ndarray

    def __call__(self, x: np.ndarray, U: np.ndarray):
        """(x_next (n,), y_stages (4, p)) for start state x and stage inputs U (4, m)."""
        u = U.ravel()
        return self.Phi @ x + self.Gamma @ u, (self.Psi @ x + self.Omega @ u).reshape(4, self.p)


class Rk4Map(StepMap):
    """One RK4 step of ``ss`` with step h, precomputed as an affine map of (x, U).

    RK4 on a linear system is linear in the start state and the stage inputs, so
    ``x_next = Phi x + Gamma u`` and ``y_stages = Psi x + Omega u`` (u = U.ravel(), U of
    shape (4, m)). Equal to :func:`rk4_stages` to rounding; two small products per step
    instead of a dozen keep a 500 Hz Python node cheap.
    """

    def __init__(self, ss: StateSpace, h: float):
        n, m = ss.A.shape[0], ss.B.shape[1]
        self.n, self.m, self.p = n, m, ss.C.shape[0]
        cols = np.eye(n + 4 * m)
        x_cols, y_cols = [], []
        for col in cols:  # exact: the map is linear, so its columns are responses to units
            x1, y, _ = rk4_stages(ss, col[:n], col[n:].reshape(4, m), h)
            x_cols.append(x1)
            y_cols.append(y.ravel())
        xn, ys = np.array(x_cols).T, np.array(y_cols).T
        self.Phi, self.Gamma = xn[:, :n].copy(), xn[:, n:].copy()
        self.Psi, self.Omega = ys[:, :n].copy(), ys[:, n:].copy()


class ExactMap(StepMap):
    """One step of ``ss`` integrated exactly, as an affine map of (x, U) like
    :class:`Rk4Map`: each input is the quadratic through its stage values at 0, h/2 (the
    mean of stages 2 and 3) and h, and the stage outputs are the exact solution at the stage
    times. A stiff block (a 50 Hz position servo: h lambda = -0.63 at 500 Hz) is then as
    accurate as its inputs; RK4's mid-step stage states are not (issue 23)."""

    def __init__(self, ss: StateSpace, h: float):
        from scipy.linalg import expm   # here: the roll-tracking nodes import this module
        n, m, p = ss.A.shape[0], ss.B.shape[1], ss.C.shape[0]
        self.n, self.m, self.p = n, m, p
        # u(tau) = c0 + c1 tau + c2 tau^2 / 2 as a chain of integrators behind B
        N = n + 3 * m
        Z = np.zeros((N, N))
        Z[:n, :n], Z[:n, n:n + m] = ss.A, ss.B
        Z[n:n + m, n + m:n + 2 * m] = Z[n + m:n + 2 * m, n + 2 * m:] = np.eye(m)
        # (c0, c1, c2) from the stage values u = U.ravel() (stage-major, m per stage)
        w = np.array([[1.0, 0.0, 0.0, 0.0],
                      [-3.0 / h, 2.0 / h, 2.0 / h, -1.0 / h],
                      [4.0 / h ** 2, -4.0 / h ** 2, -4.0 / h ** 2, 4.0 / h ** 2]])
        K = np.kron(w, np.eye(m))                                   # (3 m, 4 m)
        half, full = expm(Z * (0.5 * h)), expm(Z * h)
        self.Phi, self.Gamma = full[:n, :n].copy(), full[:n, n:] @ K
        sel = [np.kron(np.eye(4)[i], np.eye(m)) for i in range(4)]  # U[i] from u
        Psi, Omega = [], []
        for i, E in enumerate((None, half, half, full)):
            if E is None:
                Psi.append(ss.C)
                Omega.append(ss.D @ sel[0])
            else:
                Psi.append(ss.C @ E[:n, :n])
                Omega.append(ss.C @ E[:n, n:] @ K + ss.D @ sel[i])
        self.Psi, self.Omega = np.vstack(Psi), np.vstack(Omega)
