"""Hardware identification of SPEC A5: maximum likelihood with a Kalman filter per recording
(the filter-error method), its Cramer-Rao bound, the rejection rule, and the design check
of the test signal: the bound per recording, and with K_e and K_c freed as well.

Estimation model (SPEC A2, A5), continuous time, states
``[x_m, x_l, xd_l, q_c, q_w, qd_w]``, known inputs ``[x_s, xd_s, q_e]``:

    B_m x_m'  = m_max (q_c + q_w) - K_e (x_m - x_l)
    I_a x_l'' = K_e (x_m - x_l) - K_pec x_l - m_s
    m_s       = K_c (x_l - x_s) + B_c (x_l' - x_s') + v            (output, v white)
    tau_q q_c' = K_q q_e - q_c
    q_w'' + 2 zeta_w omega_w q_w' + omega_w^2 q_w = omega_w^2 w      (w white)

Discretised exactly at the record's rate: x_s on each step is the cubic Hermite
interpolant of the samples and their derivative (5-point central differences of the
measured x_s), xd_s is its derivative (so the two inputs are one consistent trajectory),
q_e is linear over the step (first-order hold); w's covariance over a step by Van Loan.
The data are deviations (each signal less its mean over the window's first 0.2 s, SPEC
A5); the Kalman filter starts from the equilibrium with the first inputs, with the noise's
stationary covariance plus :data:`PRIOR_SD` (the run-in leaves the arm off that
equilibrium), and a constant offset of m_s is profiled out (the mean subtraction leaves
one that no state can hold; :func:`innovations`). The innovations e_k and their variances
S_k give the exact Gaussian likelihood

    -log L = 1/2 sum_k (log 2 pi S_k + e_k^2 / S_k)

(tested against the dense Gaussian). The filter has no loop over time
(:func:`_innovations_exact`): the steady-state filter (its covariance by doubling) is a
convolution of the data (FFT), and the exact innovations follow from it by recursive least
squares on the initial state's deviation from the steady prior, in cumulative sums -- the
same as the covariance recursion (kept as the reference, ``method='recursive'``) to
rounding, at a third of its cost; where only -log L is needed (ranking the grid of starts),
:func:`likelihoods` takes it from the final sums. Fisher scoring with Levenberg-Marquardt
step control maximises L over B_m, I_a, K_pec, B_c, K_q, tau_q (K_e, K_c fixed; tau_q as
its logarithm) from the generic start and the best point of a coarse grid, each fitted over
the hardware alone first (:func:`identify`); the sensitivities of e_k and S_k are central
differences, for all parameters in one batched filter pass. The Fisher information of the
innovations,

    F_ij = sum_k de_k/dth_i de_k/dth_j / S_k + 1/2 dS_k/dth_i dS_k/dth_j / S_k^2,

is the scoring matrix, and its inverse the Cramer-Rao covariance of each estimate.

Noise [choice, documented in :class:`~nms_nodes.science.perturbation.NoiseModel`]: SPEC's
w = 2 Nm is the sd of the coloured moment m_max q_w (at any rate), v = 0.1 Nm the sd of
the moment's measurement noise per 500 Hz sample. Read so, the bound of one recording of
subject 3 (:func:`design_bound`, printed by bench/hardware_id_mc.py --design) is a quarter
to a third of SPEC A2's run-to-run sigma for B_m and K_pec (which also change with the
offset force), and tau_q's sd is of the order of its value: the EMG path is hard to pin
down in one recording. Read as 2 Nm per 500 Hz sample of m_max w, the bound is
2-5 % of that sigma: the spread of I_a, a rigid body's inertia, would then be 40 times
what the data allow.

The model has no likelihood where it is unstable: I_a, B_m or tau_q <= 0 (a negative
tau_q makes q_c grow e^(t/|tau_q|)-fold over the window), so those estimates stay
positive and SPEC's rule rejects, in practice, a negative K_pec or B_c; it is applied
to all five as SPEC states it.

statsmodels' state-space MLEModel would serve the filtering (its Cython Kalman filter takes
a time-varying state intercept for known inputs) but not this estimator: it is discrete
time only (the discretisation above stays ours), fits by quasi-Newton on the likelihood
without Fisher scoring, and brings pandas and patsy; it is not a dependency.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy import fft, signal

from nms_nodes.errors import IdentificationError
from nms_nodes.science.params import ArmParams, RATE_HZ
from nms_nodes.science.perturbation import (coloured_ss, NoiseModel, poly_hold, van_loan)

__all__ = ['AFTER_S', 'ALL', 'BEFORE_S', 'Bound', 'by_offset', 'Config', 'continuous_model',
           'data_window', 'derivative', 'design_bound', 'Discrete', 'discretize', 'Estimate',
           'expected_K_q', 'fisher_at', 'fit_alone', 'FREE', 'GRID', 'grid_points',
           'HARDWARE_FIRST', 'hold_values',
           'identify', 'innovations', 'likelihoods', 'LOG_PARAMS', 'MEAN_S', 'MUST_BE_POSITIVE',
           'neg_log_likelihood', 'PRIOR_SD', 'rejection', 'scoring', 'START', 'summarize',
           'truth_values', 'UNITS', 'Window']

#: SPEC A5: estimated per recording (K_e and K_c fixed).
FREE = ('B_m', 'I_a', 'K_pec', 'B_c', 'K_q', 'tau_q')
#: All model parameters (for the identifiability check).
ALL = FREE + ('K_e', 'K_c')
#: Fitted as logarithms: tau_q spans decades, and a step in it must not reach 0 (where the
#: likelihood is degenerate: a fit that runs into tau_q -> 0 stays there, with B_m and K_pec
#: off).
LOG_PARAMS = ('tau_q',)
#: The hardware parameters proper (fitted alone first from each start, :func:`identify`).
HARDWARE_FIRST = ('B_m', 'I_a', 'K_pec', 'B_c')
#: SPEC A5: a recording is rejected if any of these is negative.
MUST_BE_POSITIVE = ('B_m', 'I_a', 'K_pec', 'B_c', 'tau_q')
UNITS = {'B_m': 'Nm s/rad', 'I_a': 'kg m^2', 'K_pec': 'Nm/rad', 'B_c': 'Nm s/rad',
         'K_q': '1', 'tau_q': 's', 'K_e': 'Nm/rad', 'K_c': 'Nm/rad'}
#: Generic start (not any subject's values): the fit finds its own way.
START = {'B_m': 0.4, 'I_a': 0.06, 'K_pec': 7.0, 'B_c': 10.0, 'K_q': 1.0, 'tau_q': 0.08,
         'K_e': 30.0, 'K_c': 300.0}
#: Coarse grid of starts (its best points; others at START): the likelihood has
#: local maxima when the muscle's corner K_e / B_m, the skin-limb resonance or the EMG's lag
#: start far off.
GRID = {'B_m': (0.15, 0.3, 0.6, 1.2), 'I_a': (0.03, 0.06, 0.12), 'B_c': (5.0, 10.0, 15.0),
        'tau_q': (0.02, 0.1, 0.4)}
#: SPEC A5 data window around the test signal (s) and the mean-subtraction span (s).
BEFORE_S, AFTER_S, MEAN_S = 0.2, 0.1, 0.2


@dataclass(frozen=True)
class Window:
    """Estimator input (SPEC A5): signals from BEFORE_S before the test signal to AFTER_S
    after it, each less its mean over the first MEAN_S. x_s (rad), v_s (rad/s, derivative
    of the measured x_s), m_s (Nm), q_e (1); rate_hz (Hz)."""

    x_s: np.ndarray
    v_s: np.ndarray
    m_s: np.ndarray
    q_e: np.ndarray
    rate_hz: float = RATE_HZ

    def __len__(self) -> int:
        return len(self.m_s)


def derivative(x, rate_hz: float) -> np.ndarray:
    """d/dt of a sampled signal (per s): 5-point central differences (relative error
    (w h)^4 / 30: 3e-4 at 150 rad/s and 500 Hz), 3-point then one-sided at the ends."""
    x = np.asarray(x, float)
    v = np.gradient(x, 1.0 / rate_hz, edge_order=2)
    v[2:-2] = (x[:-4] - 8 * x[1:-3] + 8 * x[3:-1] - x[4:]) * rate_hz / 12.0
    return v


def data_window(x_s, m_s, q_e, rate_hz: float, start: int, stop: int, *,
                before_s: float = BEFORE_S, after_s: float = AFTER_S,
                mean_s: float = MEAN_S) -> Window:
    """Cut SPEC A5's window from whole-test signals (n,): ``start``/``stop`` are the sample
    indices of the test signal's first sample and of the first sample after it."""
    x_s, m_s, q_e = (np.asarray(a, float) for a in (x_s, m_s, q_e))
    n = len(x_s)
    if len(m_s) != n or len(q_e) != n:
        raise IdentificationError(f'signals differ in length: x_s {n}, m_s {len(m_s)}, '
                                  f'q_e {len(q_e)}')
    a, b = start - int(round(before_s * rate_hz)), stop + int(round(after_s * rate_hz))
    if a < 0 or b > n or stop <= start:
        raise IdentificationError(f'window [{a}, {b}) does not fit a recording of {n} '
                                  f'samples (test signal [{start}, {stop}))')
    v = derivative(x_s, rate_hz)[a:b]
    k = int(round(mean_s * rate_hz))
    out = [s[a:b] - s[a:a + k].mean() for s in (x_s, m_s, q_e)]
    return Window(out[0], v, out[1], out[2], rate_hz)


# --- the model, discretised ------------------------------------------------------------------

def continuous_model(p: dict, m_max: float = 40.0):
    """(A, B, G, C, D) of the estimation model (module text) for parameter mapping p."""
    Bm, Ia, Kp, Bc, Ke, Kc = (p[k] for k in ('B_m', 'I_a', 'K_pec', 'B_c', 'K_e', 'K_c'))
    Kq, tq = p['K_q'], p['tau_q']
    Aw, Gw = coloured_ss(p.get('omega_w', 2 * np.pi), p.get('zeta_w', 0.75))
    A = np.zeros((6, 6))
    A[0, 0], A[0, 1], A[0, 3], A[0, 4] = -Ke / Bm, Ke / Bm, m_max / Bm, m_max / Bm
    A[1, 2] = 1.0
    A[2, 0], A[2, 1], A[2, 2] = Ke / Ia, -(Ke + Kp + Kc) / Ia, -Bc / Ia
    A[3, 3] = -1.0 / tq
    A[4:, 4:] = Aw
    B = np.zeros((6, 3))
    B[2, 0], B[2, 1] = Kc / Ia, Bc / Ia
    B[3, 2] = Kq / tq
    G = np.zeros((6, 1))
    G[4:] = Gw
    C = np.array([[0.0, Kc, Bc, 0.0, 0.0, 0.0]])
    D = np.array([[-Kc, -Bc, 0.0]])
    return A, B, G, C, D


def _hold_matrices(h: float):
    """T_i (3 x 6), i = 0..3: coefficients of tau^i / i! of the inputs [x_s, xd_s, q_e] on
    a step, from the hold values p = [x_k, v_k, x_k+1, v_k+1, q_k, q_k+1] (cubic Hermite
    for x_s and its derivative for xd_s, linear for q_e)."""
    a2 = np.array([-3.0, -2.0 * h, 3.0, -h]) / h ** 2          # tau^2 coefficient of x_s
    a3 = np.array([2.0, h, -2.0, h]) / h ** 3                  # tau^3
    T = np.zeros((4, 3, 6))
    T[0, 0, 0], T[1, 0, 1] = 1.0, 1.0
    T[2, 0, :4], T[3, 0, :4] = 2 * a2, 6 * a3
    T[0, 1, 1] = 1.0
    T[1, 1, :4], T[2, 1, :4] = 2 * a2, 6 * a3
    T[0, 2, 4] = 1.0
    T[1, 2, 4], T[1, 2, 5] = -1.0 / h, 1.0 / h
    return T


@dataclass(frozen=True)
class Discrete:
    """x_k+1 = Phi x_k + Gamma p_k + w_k (cov Q); y_k = C x_k + D u_k + v_k (var R);
    the prior of x_0: mean X0 u_0 (the equilibrium with the first inputs), covariance P0."""

    Phi: np.ndarray
    Gamma: np.ndarray
    Q: np.ndarray
    C: np.ndarray
    D: np.ndarray
    R: float
    P0: np.ndarray
    X0: np.ndarray


#: [choice] sd of the initial state's deviation from the equilibrium with the first inputs,
#: beyond what the noise explains (x_m, x_l rad; xd_l rad/s; q_c; q_w, qd_w none): the known
#: inputs before the window (the activation's wander in the run-in, the stick moving in
#: admittance) leave the arm off that equilibrium.
PRIOR_SD = (0.02, 0.02, 0.5, 0.02, 0.0, 0.0)


def _stationary_covariance(Phi, Q, max_iter: int = 80):
    """P = sum_k Phi^k Q Phi^kT (the solution of P = Phi P Phi^T + Q) by doubling: after k
    steps the sum's first 2^k terms; a third of the Kronecker solve's cost for 6 states.
    Raises FloatingPointError if it does not converge (Phi not stable)."""
    P, A = Q.copy(), Phi.copy()
    for _ in range(max_iter):
        P = P + A @ P @ A.T
        A = A @ A
        A[np.abs(A) < 1e-150] = 0.0       # decayed fast modes: no denormal arithmetic
        a = np.abs(A).max()
        if not np.isfinite(a):
            break
        if a < 1e-9:                      # the next terms are below 1e-18 of P
            return 0.5 * (P + P.T)
    raise FloatingPointError('no stationary covariance')


def discretize(p: dict, noise: NoiseModel, rate_hz: float, m_max: float = 40.0, *,
               prior_sd=PRIOR_SD) -> Discrete:
    """The estimation model at rate_hz; raises FloatingPointError if it is unstable (no
    stationary prior: a physically impossible parameter set, e.g. I_a < 0). The prior of
    the first state is the noise's stationary covariance plus ``prior_sd`` squared."""
    h = 1.0 / rate_hz
    p = dict(p, omega_w=noise.omega_w, zeta_w=noise.zeta_w)
    A, B, G, C, D = continuous_model(p, m_max)
    Phi, *M = poly_hold(A, B, h, 3)
    T = _hold_matrices(h)
    Gamma = sum(Mi @ Ti for Mi, Ti in zip(M, T))
    Q = van_loan(A, G, noise.w_intensity(m_max), h)
    if not np.all(np.isfinite(Phi)) or np.max(np.abs(np.linalg.eigvals(Phi))) >= 1.0:
        raise FloatingPointError('unstable model')
    P0 = _stationary_covariance(Phi, Q)
    P0 = 0.5 * (P0 + P0.T) + np.diag(np.square(prior_sd))
    return Discrete(Phi, Gamma, Q, C, D, noise.v_sd ** 2, P0, -np.linalg.solve(A, B))


def hold_values(win: Window) -> np.ndarray:
    """(N - 1, 6) hold values p_k of each step (see :func:`_hold_matrices`)."""
    x, v, q = win.x_s, win.v_s, win.q_e
    return np.column_stack([x[:-1], v[:-1], x[1:], v[1:], q[:-1], q[1:]])


def innovations(models: list[Discrete], win: Window, *, offset: bool = True,
                method: str = 'exact', tol: float = 1e-10):
    """Kalman-filter innovations of one window under several models at once.

    Returns e (B, N) (Nm) and S (B, N) (Nm^2). With ``offset`` the innovations are those
    of m_s less a constant offset, the one that maximises the likelihood (generalised
    least squares on the filter's response to a unit step in m_s: innovations are linear
    in the data). Subtracting each signal's mean over the first 0.2 s (SPEC A5) leaves
    m_s off the model's equilibrium by what the wander of q_w and of the activation made
    of that mean; no state of the model can hold a constant for 3 s.

    ``method='exact'`` (:func:`_innovations_exact`): the steady-state filter plus recursive
    least squares on the initial state's deviation, with no loop over time (the exact
    innovations, to rounding). ``method='recursive'`` (:func:`_filter_recursive`, the
    reference): the covariance recursion step by step until every model's predicted
    covariance is stationary (relative change < ``tol``), then the steady gain.
    """
    if method == 'exact':
        parts = [_innovations_exact(models[i:i + _CHUNK], win, offset)
                 for i in range(0, len(models), _CHUNK)]
        return tuple(np.concatenate(x) for x in zip(*parts))
    if method != 'recursive':
        raise ValueError(f'method {method!r}: exact or recursive')
    nb, N = len(models), len(win)
    Phi = np.stack([m.Phi for m in models])
    Gam = np.stack([m.Gamma for m in models])
    Q = np.stack([m.Q for m in models])
    C = np.stack([m.C[0] for m in models])                     # (B, n)
    D = np.stack([m.D[0] for m in models])                     # (B, 3)
    R = np.array([m.R for m in models])
    P = np.stack([m.P0 for m in models])
    n = Phi.shape[1]
    U = np.column_stack([win.x_s, win.v_s, win.q_e])           # (N, 3)
    d = win.m_s[None, :] - D @ U.T                             # (B, N): y - D u
    drive = np.zeros((nb, N, n))
    drive[:, :-1] = hold_values(win) @ np.transpose(Gam, (0, 2, 1))   # (B, N - 1, n)
    x0 = np.stack([m.X0 for m in models]) @ U[0]
    if offset:   # the same filters on a unit step in m_s, no inputs, from rest
        e, S = _filter_recursive(Phi, np.concatenate([d, np.ones((nb, N))]),
                                 np.concatenate([drive, np.zeros_like(drive)]),
                                 np.concatenate([x0, np.zeros_like(x0)]), C, Q, R, P, tol)
        return _remove_offset(e[:nb], e[nb:], S[:nb])
    return _filter_recursive(Phi, d, drive, x0, C, Q, R, P, tol)


def likelihoods(models: list[Discrete], win: Window, *, offset: bool = True) -> np.ndarray:
    """-log L (B,) of one window under several models, as
    ``neg_log_likelihood(*innovations(models, win, offset=offset))`` but from the exact
    filter's final sums, without its per-sample solves (for ranking many models)."""
    return np.concatenate([_innovations_exact(models[i:i + _CHUNK], win, offset, True)
                           for i in range(0, len(models), _CHUNK)])


#: Models per batch of the exact filter (its arrays are 36 x N per model: beyond a few
#: dozen models memory traffic, not arithmetic, sets the pace).
_CHUNK = 16


def _remove_offset(e, g, S):
    """Innovations e less the maximum-likelihood multiple of g (those of a unit step)."""
    delta = np.sum(e * g / S, axis=1) / np.sum(g * g / S, axis=1)
    return e - delta[:, None] * g, S


def _steady_covariance(Phi, C, Q, R, max_iter: int = 80):
    """Predicted steady-state covariance (B, n, n) of the filter Riccati equation
    P = Phi P Phi^T - Phi P C^T (C P C^T + R)^-1 C P Phi^T + Q, by the structure-preserving
    doubling algorithm (its k-th iterate is the recursion's 2^k-th from P = 0: quadratic
    convergence, batched over the models)."""
    n = Phi.shape[1]
    eye = np.eye(n)
    A = np.transpose(Phi, (0, 2, 1)).copy()
    G = C[:, :, None] * C[:, None, :] / R[:, None, None]
    H = Q.copy()
    for _ in range(max_iter):
        W = eye + G @ H
        WA = np.linalg.solve(W, A)
        WG = np.linalg.solve(W, G)
        AT = np.transpose(A, (0, 2, 1))
        Hn = H + AT @ H @ WA
        G = G + A @ WG @ AT
        A = A @ WA
        Hn = 0.5 * (Hn + np.transpose(Hn, (0, 2, 1)))
        done = np.abs(Hn - H).max(axis=(1, 2)) <= 1e-15 * np.abs(Hn).max(axis=(1, 2))
        H = Hn
        if np.all(done):
            return H
    raise FloatingPointError('the Riccati doubling did not converge')


def _cholesky_forward(A, B):
    """L^-1 B for the Cholesky factor L (L L^T = A) of symmetric positive definite
    A (n, n, b, t) (its lower triangle is read) and B (n, m, b, t): vectorised over the
    trailing axes (a loop over n only; LAPACK would cost microseconds per 6 x 6 system)."""
    n = A.shape[0]
    L = np.empty(A.shape)
    Y = np.empty(B.shape)
    tmp = np.empty(A.shape[:1] + A.shape[2:])
    for j in range(n):
        col = A[j:, j].copy()                 # left-looking: column j less the earlier ones
        for k in range(j):
            np.multiply(L[j:, k], L[j, k], out=tmp[:n - j])
            col -= tmp[:n - j]
        L[j, j] = np.sqrt(col[0])
        inv = 1.0 / L[j, j]
        L[j + 1:, j] = col[1:] * inv
        y = B[j].copy()
        for k in range(j):
            y -= L[j, k] * Y[k]
        Y[j] = y * inv
    return Y


def _innovations_exact(models: list[Discrete], win: Window, offset: bool,
                       nll_only: bool = False):
    """Exact innovations (B, N) and variances of one window under several models, without
    a loop over time (:func:`innovations`).

    Split x_0 = a + b, a ~ N(X0 u_0, P) with P the predicted steady-state covariance and
    b ~ N(0, P0 - P) (P <= P0: the Riccati recursion from the stationary covariance
    decreases to P). The steady-state filter (gain K, closed loop F = Phi - K C) is then
    the optimal one for a: its innovations eps_k are white with variance S = C P C^T + R,
    plus C F^k b. eps is a convolution of the data with C F^k (FFT). The Kalman
    innovations of the data are those of eps, whose only unknown is the constant b:
    recursive least squares, i.e. cumulative sums of its information and of its score and
    a 6 x 6 Cholesky factor per sample, all vectorised. The same innovations as the
    recursion, to rounding (tested against it and against the dense Gaussian).

    ``nll_only``: -log L (B,) alone, from the final sums (Woodbury: eps ~ N(g w, S I)),
    without the per-sample solves."""
    nb, N = len(models), len(win)
    Phi = np.stack([m.Phi for m in models])
    Gam = np.stack([m.Gamma for m in models])
    C = np.stack([m.C[0] for m in models])                     # (B, n)
    D = np.stack([m.D[0] for m in models])                     # (B, 3)
    R = np.array([m.R for m in models])
    P0 = np.stack([m.P0 for m in models])
    Pss = _steady_covariance(Phi, C, np.stack([m.Q for m in models]), R)
    n = Phi.shape[1]
    PC = np.einsum('bij,bj->bi', Pss, C)
    Sss = np.einsum('bi,bi->b', C, PC) + R                     # (B,)
    K = np.einsum('bij,bj->bi', Phi, PC) / Sss[:, None]       # (B, n)
    F = Phi - K[:, :, None] * C[:, None, :]
    c = np.empty((nb, N, n))                                   # c_k = C F^k
    c[:, 0] = C
    Fm, m = F, 1
    while m < N:
        L = min(m, N - m)
        c[:, m:m + L] = c[:, :L] @ Fm
        Fm, m = Fm @ Fm, 2 * m
    # eps_k = d_k - c_k x_0 - sum_{j<k} c_{k-1-j} (Gamma p_j + K d_j), d = m_s - D u: the
    # kernels c Gamma and c K, one FFT each, against the hold values and d
    ker = np.concatenate([c @ Gam, (c @ K[:, :, None])], axis=2)    # (B, N, 7)
    ker = np.ascontiguousarray(np.transpose(ker, (0, 2, 1)))        # (B, 7, N)
    U = np.stack([win.x_s, win.v_s, win.q_e])                  # (3, N)
    d = win.m_s[None] - D @ U                                  # (B, N)
    nfft = fft.next_fast_len(2 * N - 1, real=True)
    kf = fft.rfft(ker, nfft)
    hf = fft.rfft(hold_values(win).T, nfft)                    # (6, nf)
    df = fft.rfft(d, nfft)                                     # (B, nf)
    conv = fft.irfft(np.einsum('bmf,mf->bf', kf[:, :-1], hf) + kf[:, -1] * df, nfft)
    x0 = np.stack([m.X0 for m in models]) @ U[:, 0]
    rows = [d - (c @ x0[:, :, None])[..., 0]]
    rows[0][:, 1:] -= conv[:, :N - 1]
    if offset:   # a unit step in m_s, no inputs, from rest: eps_k = 1 - sum_{j<k} c_j K
        step = np.ones((nb, N))
        step[:, 1:] -= np.cumsum(ker[:, -1, :-1], axis=1)
        rows.append(step)
    er = np.stack(rows)                                        # (r, B, N)
    # b = V w with w ~ N(0, I); g_k = c_k V is eps's response to w
    dP = P0 - Pss
    lam, E = np.linalg.eigh(0.5 * (dP + np.transpose(dP, (0, 2, 1))))
    g = c @ (E * np.sqrt(np.clip(lam, 0.0, None))[:, None, :])
    g = np.ascontiguousarray(np.transpose(g, (2, 0, 1)))       # (n, B, N)
    gs = g / Sss[:, None]
    if nll_only:
        info = np.eye(n) + np.einsum('ibk,jbk->bij', g, gs)                 # (B, n, n)
        h = np.einsum('ibk,rbk->rbi', gs, er)                             # (r, B, n)
        sol = np.linalg.solve(info[None], h[..., None])[..., 0]
        quad = (np.einsum('rbk,qbk->rqb', er, er) / Sss
                - np.einsum('rbi,qbi->rqb', h, sol))                      # (r, r, B)
        fit = quad[0, 0] - (quad[0, 1] ** 2 / quad[1, 1] if offset else 0.0)
        return 0.5 * (N * np.log(2 * np.pi * Sss) + np.linalg.slogdet(info)[1] + fit)
    # information on w before sample k, and the score of each row (and g itself)
    info = np.empty((n, n, nb, N))                             # lower triangle only
    for i in range(n):
        for j in range(i + 1):
            info[i, j, :, 0] = float(i == j)
            np.cumsum(g[i, :, :-1] * gs[j, :, :-1], axis=-1, out=info[i, j, :, 1:])
            if i == j:
                info[i, i, :, 1:] += 1.0
    rhs = np.empty((n, len(rows) + 1, nb, N))
    rhs[:, 0] = g
    rhs[:, 1:, :, 0] = 0.0
    np.cumsum(gs[:, None, :, :-1] * er[None, :, :, :-1], axis=-1, out=rhs[:, 1:, :, 1:])
    y = _cholesky_forward(info, rhs)                           # (n, r + 1, B, N)
    gz = np.einsum('nbt,nmbt->mbt', y[:, 0], y)                # g' info^-1 [g, score]
    S = Sss[:, None] + gz[0]
    e = er - gz[1:]
    return _remove_offset(e[0], e[1], S) if offset else (e[0], S)


def _filter_recursive(Phi, d, drive, x0, C, Q, R, P, tol):
    """Innovations (nd, N) and variances of data rows d (nd, N) -- nd a multiple of the
    nb models, row i under model i % nb -- with drives (nd, N, n) and start states x0."""
    nb, n = Phi.shape[0], Phi.shape[1]
    nd, N = d.shape
    PhiT = np.transpose(Phi, (0, 2, 1))
    rep = nd // nb
    PhiR, CR = np.concatenate([Phi] * rep), np.concatenate([C] * rep)
    S = np.empty((nb, N))
    K = np.empty((nb, N, n))
    e = np.empty((nd, N))
    x = x0.copy()
    k_ss = N
    thr = tol * np.max(np.abs(P), axis=(1, 2))
    for k in range(N):     # covariance and state together until the covariance is steady
        PC = (P @ C[:, :, None])[:, :, 0]
        S[:, k] = (C * PC).sum(axis=1) + R
        K[:, k] = (Phi @ PC[:, :, None])[:, :, 0] / S[:, k, None]
        Kk = np.concatenate([K[:, k]] * rep)
        e[:, k] = d[:, k] - (CR * x).sum(axis=1)
        x = (PhiR @ x[:, :, None])[:, :, 0] + drive[:, k] + Kk * e[:, k, None]
        Pn = Phi @ P @ PhiT + Q - S[:, k, None, None] * K[:, k, :, None] * K[:, k, None, :]
        if np.all(np.abs(Pn - P).max(axis=(1, 2)) <= thr):
            k_ss = k + 1
            break
        P = Pn
    S[:, k_ss:] = S[:, k_ss - 1:k_ss]
    K[:, k_ss:] = K[:, k_ss - 1:k_ss]
    KR = np.concatenate([K] * rep)
    S = np.concatenate([S] * rep)
    if k_ss >= N:
        return e, S
    modes = {}
    for b in range(nd):    # time-invariant from k_ss: x+ = F x + drive + K d, e = d - C x
        Kb = KR[b, k_ss]
        F = PhiR[b] - np.outer(Kb, CR[b])
        u = drive[b, k_ss:] + np.outer(d[b, k_ss:], Kb)       # (M, n): input at step k
        if b % nb not in modes:
            lam, V = np.linalg.eig(F)
            modes[b % nb] = lam, V, np.linalg.cond(V)
        lam, V, cond = modes[b % nb]
        if cond < 1e6:
            z0 = np.linalg.solve(V, x[b].astype(complex))
            w = np.linalg.solve(V, u.T.astype(complex))         # (n, M)
            z = np.empty_like(w)
            for i in range(n):   # z_k = lam z_k-1 + w_k-1, z at k_ss given
                zi, _ = signal.lfilter([1.0], [1.0, -lam[i]], w[i, :-1],
                                       zi=[lam[i] * z0[i]])
                z[i, 0] = z0[i]
                z[i, 1:] = zi
            xs = np.real(V @ z).T                                # (M, n)
        else:
            xs = np.empty((N - k_ss, n))
            xk = x[b]
            for j in range(N - k_ss):
                xs[j] = xk
                xk = F @ xk + u[j]
        e[b, k_ss:] = d[b, k_ss:] - xs @ CR[b]
    return e, S


def neg_log_likelihood(e: np.ndarray, S: np.ndarray) -> np.ndarray:
    """-log L of the innovations (per model, last axis is time)."""
    return 0.5 * np.sum(np.log(2 * np.pi * S) + e * e / S, axis=-1)


# --- the estimator ---------------------------------------------------------------------------

@dataclass(frozen=True)
class Config:
    """Estimator settings: the fixed parameters (SPEC A5: K_e = 30, K_c = 300; m_max = 40),
    the noise model, the free parameters, their start, and the iteration limits."""

    fixed: dict = field(default_factory=lambda: {'K_e': 30.0, 'K_c': 300.0})
    m_max: float = 40.0
    noise: NoiseModel = field(default_factory=NoiseModel)
    free: tuple = FREE
    start: dict = field(default_factory=lambda: dict(START))
    max_iter: int = 60
    rel_step: float = 1e-5      # central-difference step, relative to the typical value
    tol: float = 1e-4           # stop when the predicted decrease of -log L is below this
    grid: dict = field(default_factory=lambda: dict(GRID))
    n_starts: int = 2           # the start and the grid's best point, probed in turn
    probe_iter: int = 3
    hardware_first: bool = True  # from each start, fit B_m, I_a, K_pec, B_c alone first
    hardware_iter: int = 6      # ... for at most this many iterations


@dataclass(frozen=True)
class Estimate:
    """One recording's estimate: values and Cramer-Rao sds of ``names`` (natural units),
    correlations at the bound, -log L, the mean normalised innovation e^2/S (1 if the
    noise model fits), iterations, and SPEC A5's acceptance."""

    names: tuple
    values: np.ndarray
    sd: np.ndarray
    corr: np.ndarray
    nll: float
    nis: float
    iterations: int
    converged: bool

    def value(self, name: str) -> float:
        return float(self.values[self.names.index(name)])

    def sd_of(self, name: str) -> float:
        return float(self.sd[self.names.index(name)])

    @property
    def rejected_because(self) -> str | None:
        return rejection(dict(zip(self.names, self.values)))

    @property
    def accepted(self) -> bool:
        return self.rejected_because is None


def rejection(values: dict) -> str | None:
    """SPEC A5's rule: why a recording's estimate is rejected (a negative B_m, I_a, K_pec,
    B_c or tau_q), or None if it is accepted."""
    bad = [f'{k}={values[k]:.4g}' for k in MUST_BE_POSITIVE if k in values and values[k] < 0]
    return f'negative {", ".join(bad)}' if bad else None


class _Problem:
    """Likelihood of one window as a function of the free parameters (batched), in the
    optimiser's coordinates: the natural values, but log tau_q (:data:`LOG_PARAMS`)."""

    def __init__(self, win: Window, cfg: Config, free: tuple, base: dict):
        self.win, self.cfg, self.free = win, cfg, tuple(free)
        self.base = dict(base)
        self.log = np.array([n in LOG_PARAMS for n in self.free])
        self.scale = np.array([1.0 if lg else (abs(cfg.start.get(n, 1.0)) or 1.0)
                               for n, lg in zip(self.free, self.log)])
        self._last: tuple | None = None  # (theta, e, S) of the last single evaluation

    def natural(self, phi) -> np.ndarray:
        return np.where(self.log, np.exp(np.where(self.log, phi, 0.0)), phi)

    def coords(self, theta) -> np.ndarray:
        th = np.asarray(theta, float)
        return np.where(self.log, np.log(np.where(self.log, np.abs(th), 1.0)), th)

    def models(self, thetas):
        out = []
        for th in thetas:
            p = dict(self.base, **dict(zip(self.free, self.natural(th))))
            out.append(discretize(p, self.cfg.noise, self.win.rate_hz, self.cfg.m_max))
        return out

    def _run(self, thetas):
        try:
            with np.errstate(over='raise', invalid='raise', divide='raise'):
                e, S = innovations(self.models(thetas), self.win)
        except (FloatingPointError, np.linalg.LinAlgError, ValueError):
            return None, None
        if not (np.all(np.isfinite(e)) and np.all(S > 0)):
            return None, None
        return e, S

    def nlls(self, thetas):
        """-log L of each parameter set (:func:`likelihoods`), or None if one of them is
        impossible."""
        try:
            with np.errstate(over='raise', invalid='raise', divide='raise'):
                nll = likelihoods(self.models(thetas), self.win)
        except (FloatingPointError, np.linalg.LinAlgError, ValueError):
            return None
        return nll if np.all(np.isfinite(nll)) else None

    def evaluate(self, theta, derivatives: bool):
        """(nll, e, S, de (p, N), dS (p, N)); nll = inf for an impossible model (unstable:
        e.g. I_a, B_m or tau_q <= 0). Central differences, one-sided next to that edge."""
        th = np.asarray(theta, float)
        steps = self.cfg.rel_step * self.scale
        if not derivatives:
            e, S = self._run([th])
            if e is None:
                return np.inf, None, None, None, None
            self._last = th.copy(), e, S
            return float(neg_log_likelihood(e[0], S[0])), e[0], S[0], None, None
        thetas = [th]
        for i, s in enumerate(steps):
            for sg in (1.0, -1.0):
                t = th.copy()
                t[i] += sg * s
                thetas.append(t)
        if self._last is not None and np.array_equal(self._last[0], th):
            # the line search's accepted point: its filter pass is there already
            e, S = self._run(thetas[1:])
            if e is not None:
                e, S = np.concatenate([self._last[1], e]), np.concatenate([self._last[2], S])
        else:
            e, S = self._run(thetas)
        if e is None:                       # some neighbour is impossible: one by one
            e0, S0 = self._run([th])
            if e0 is None:
                return np.inf, None, None, None, None
            runs = [self._run([t]) for t in thetas[1:]]
            e = np.empty((len(thetas), len(e0[0])))
            S = np.empty_like(e)
            e[0], S[0] = e0[0], S0[0]
            for j, (ej, Sj) in enumerate(runs):
                e[j + 1], S[j + 1] = (ej[0], Sj[0]) if ej is not None else (e0[0], S0[0])
            ok = np.array([r[0] is not None for r in runs]).reshape(-1, 2)
            span = ok.sum(axis=1).astype(float)
            if np.any(span == 0):
                return np.inf, None, None, None, None
        else:
            span = np.full(len(steps), 2.0)
        nll = float(neg_log_likelihood(e[0], S[0]))
        de = (e[1::2] - e[2::2]) / (span * steps)[:, None]
        dS = (S[1::2] - S[2::2]) / (span * steps)[:, None]
        return nll, e[0], S[0], de, dS


def scoring(e, S, de, dS):
    """(gradient of -log L, Fisher information) from innovations and their sensitivities."""
    g = de @ (e / S) + 0.5 * dS @ (1.0 / S - e * e / S ** 2)
    F = (de / S) @ de.T + 0.5 * (dS / S ** 2) @ dS.T
    return g, 0.5 * (F + F.T)


def _lm(prob: _Problem, th, cfg: Config, max_iter: int, first=None):
    """Levenberg-Marquardt on Fisher scoring from th: (th, nll, e, S, de, dS, it, ok);
    ``first``: (nll, e, S, de, dS) at th if known."""
    nll, e, S, de, dS = prob.evaluate(th, True) if first is None else first
    if not np.isfinite(nll):
        return th, np.inf, None, None, None, None, 0, False
    lam, it, converged = 1e-3, 0, False
    for it in range(1, max_iter + 1):
        g, F = scoring(e, S, de, dS)
        dF = np.diag(F).copy()
        while True:
            try:
                with np.errstate(all='ignore'):
                    d = -np.linalg.solve(F + lam * np.diag(dF), g)
            except np.linalg.LinAlgError:
                d = np.full_like(th, np.nan)
            if (np.all(np.isfinite(d)) and prob.evaluate(th + d, False)[0] < nll) \
                    or lam > 1e8:
                break
            lam *= 4.0
        pred = -0.5 * float(g @ d) if np.all(np.isfinite(d)) else 0.0
        if lam > 1e8:               # no step lowers -log L: at the optimum to rounding
            converged = pred < 1e3 * cfg.tol
            break
        nll_n, e_n, S_n, de_n, dS_n = prob.evaluate(th + d, True)
        if not np.isfinite(nll_n):  # the step's neighbours leave the model's domain
            lam *= 4.0
            continue
        th, nll, e, S, de, dS = th + d, nll_n, e_n, S_n, de_n, dS_n
        lam = max(lam / 3.0, 1e-9)
        if pred < cfg.tol:
            converged = True
            break
    return th, nll, e, S, de, dS, it, converged


def grid_points(prob: _Problem, grid: dict, th0) -> list:
    """The points of ``grid`` (values per name; names not free in ``prob`` left out) in
    ``prob``'s coordinates, the other parameters at ``th0`` (natural units, ``prob.free``'s
    order); none for an empty grid."""
    grid = {k: v for k, v in grid.items() if k in prob.free}
    if not grid:
        return []
    keys = list(grid)
    combos = np.array(np.meshgrid(*grid.values())).reshape(len(keys), -1).T
    return [prob.coords([dict(zip(keys, c)).get(n, t) for n, t in zip(prob.free, th0)])
            for c in combos]


def fit_alone(prob: _Problem, th, names: tuple) -> np.ndarray:
    """``th`` (``prob``'s coordinates) with ``names`` refitted alone, the others held, for
    ``hardware_iter`` iterations; ``th`` unchanged if that fit finds no likelihood."""
    idx = [prob.free.index(n) for n in names]
    sub = _Problem(prob.win, prob.cfg, names,
                   {**prob.base, **dict(zip(prob.free, prob.natural(th)))})
    r = _lm(sub, np.asarray(th, float)[idx], prob.cfg, prob.cfg.hardware_iter)
    if not np.isfinite(r[1]):
        return th
    th = np.array(th, float)
    th[idx] = r[0]
    return th


def identify(win: Window, cfg: Config = Config()) -> Estimate:
    """SPEC A5 maximum-likelihood estimate of one recording (module text).

    Starts: ``cfg.start`` and the ``cfg.n_starts - 1`` best points of the coarse
    ``cfg.grid`` (by -log L, one batched filter pass; the same grid for every recording).
    From each, ``cfg.hardware_iter`` iterations over B_m, I_a, K_pec, B_c alone (the EMG
    path held), then ``cfg.probe_iter`` over all, of Levenberg-Marquardt on Fisher scoring --
    step (F + lam diag F) d = -g, accepted if -log L falls (then lam / 3), else lam * 4 --
    and the best goes on until the predicted decrease g.d / 2 < tol. The sds are the square
    roots of diag F^-1 at the optimum.
    """
    free = tuple(cfg.free)
    prob = _Problem(win, cfg, free, dict(START, **cfg.fixed))
    th0 = np.array([cfg.start[n] for n in free], float)
    if np.any(th0[prob.log] <= 0):
        raise IdentificationError(f'the start {dict(zip(free, th0))} gives no likelihood '
                                  f'(tau_q must be > 0)')
    starts = [prob.coords(th0)]
    pts = grid_points(prob, cfg.grid, th0)
    if pts and cfg.n_starts > 1:
        nll = prob.nlls(pts)
        if nll is not None:
            order = np.argsort(nll)
            starts += [pts[i] for i in order[:cfg.n_starts - 1]]
    hw = tuple(n for n in free if n in HARDWARE_FIRST)
    runs = []
    for st in starts:
        if cfg.hardware_first and 0 < len(hw) < len(free):
            # the hardware alone first, the EMG path held at the start's: from a far start
            # the full fit can run off along K_q, tau_q with B_m and K_pec off (a local
            # maximum of the likelihood)
            st = fit_alone(prob, st, hw)
        runs.append(_lm(prob, st, cfg, cfg.probe_iter))
    best = min(runs, key=lambda r: r[1])
    if not np.isfinite(best[1]):
        raise IdentificationError(f'the start {dict(zip(free, th0))} gives no likelihood')
    th, nll, e, S, de, dS, it, converged = best
    if not converged:
        th, nll, e, S, de, dS, it2, converged = _lm(prob, th, cfg, cfg.max_iter,
                                                    (nll, e, S, de, dS))
        it += it2
    g, F = scoring(e, S, de, dS)
    values = prob.natural(th)
    J = np.where(prob.log, values, 1.0)        # d natural / d coordinate
    cov = J[:, None] * np.linalg.pinv(F) * J[None, :]
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    corr = cov / np.outer(sd, sd)
    return Estimate(free, values, sd, corr, nll, float(np.mean(e * e / S)), it, converged)


def fisher_at(win: Window, values: dict, cfg: Config = Config(), free=FREE) -> np.ndarray:
    """Fisher information (scoring matrix) of one window at the given parameter values."""
    prob = _Problem(win, cfg, tuple(free), {**START, **cfg.fixed, **values})
    th = np.array([values[n] for n in free], float)
    nll, e, S, de, dS = prob.evaluate(prob.coords(th), True)
    if not np.isfinite(nll):
        raise IdentificationError(f'no likelihood at {values}')
    J = np.where(prob.log, th, 1.0)            # to natural units: F_nat = J^-1 F J^-1
    return scoring(e, S, de, dS)[1] / np.outer(J, J)


# --- design: what the test signal can identify ---------------------------------------------

@dataclass(frozen=True)
class Bound:
    """Cramer-Rao bound of one recording (expected Fisher information, averaged over
    simulated recordings): names, true values, sds, correlations, and the condition number
    of the scaled information (relative sds: F scaled by the values)."""

    names: tuple
    values: np.ndarray
    sd: np.ndarray
    corr: np.ndarray
    condition: float

    def text(self) -> str:
        lines = [f'  {"param":6s} {"value":>9s} {"CR sd":>10s} {"sd %":>8s}']
        for n, v, s in zip(self.names, self.values, self.sd):
            lines.append(f'  {n:6s} {v:9.4g} {s:10.4g} {100 * s / abs(v):7.1f}%')
        lines.append(f'  condition of the relative information: {self.condition:.3g}')
        return '\n'.join(lines)


def truth_values(arm: ArmParams, K_q: float, tau_q: float) -> dict:
    """Estimation-model values of a model subject (K_q as the calibrated q_e sees it:
    see :func:`expected_K_q`)."""
    return {'B_m': arm.B_m, 'I_a': arm.I_a, 'K_pec': arm.K_pec, 'B_c': arm.B_c, 'K_q': K_q,
            'tau_q': tau_q, 'K_e': arm.K_e, 'K_c': arm.K_c}


def expected_K_q(arm: ArmParams) -> float:
    """K_q the estimator should find for a model subject calibrated isometrically: the
    calibration makes q_e the held moment / m_max, which with the stick fixed is
    q_m / (1 + K_pec / K_c) (the skin and the parallel elastic take a share), so
    q_m = (1 + K_pec / K_c) q_e at low frequency, whatever the subject's own K_q."""
    return 1.0 + arm.K_pec / arm.K_c


def design_bound(windows: list[Window], values: dict, cfg: Config = Config(),
                 free=ALL) -> Bound:
    """Cramer-Rao bound per recording from the Fisher information averaged over
    ``windows`` (simulated recordings of one model subject at ``values``) -- with
    ``free = ALL`` it shows whether K_e and K_c could be estimated too.

    What it shows for SPEC A2's four subjects at the chosen noise (offset 4.5 N):
    freeing K_e and K_c inflates I_a's sd 1.5- to 6-fold and B_c's 1.4- to 2.3-fold; for
    subjects 1 and 4 K_e's sd is over a third of its value and I_a and K_c are correlated
    beyond 0.94 (not identifiable), but for subjects 2 and 3 this model and test signal
    would pin K_e to about 10 % and K_c to 1-9 %: SPEC's "not identifiable" holds for
    some subjects, not all. (The information is ill-conditioned, 1e5, in any case: K_q and
    tau_q are barely determined per recording.)
    """
    free = tuple(free)
    F = np.mean([fisher_at(w, values, replace(cfg, fixed={}), free) for w in windows],
                axis=0)
    th = np.array([values[n] for n in free])
    cov = np.linalg.pinv(F)
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    Fr = F * np.outer(th, th)
    return Bound(free, th, sd, cov / np.outer(sd, sd), float(np.linalg.cond(Fr)))


# --- summaries (SPEC A5's report) ----------------------------------------------------------

def summarize(estimates: list[Estimate]) -> dict:
    """Per parameter over the accepted estimates: mean, sigma_(n-1), the Cramer-Rao sd
    (root mean square of the recordings' sds) and n accepted (SPEC A5's report)."""
    acc = [e for e in estimates if e.accepted]
    if not acc:
        return {}
    names = acc[0].names
    V = np.array([e.values for e in acc])
    SD = np.array([e.sd for e in acc])
    return {n: {'mean': float(V[:, i].mean()),
                'sigma': float(V[:, i].std(ddof=1)) if len(acc) > 1 else float('nan'),
                'cr_sd': float(np.sqrt(np.mean(SD[:, i] ** 2))), 'n': len(acc)}
            for i, n in enumerate(names)}


def by_offset(estimates: list[Estimate], offsets) -> dict:
    """SPEC A5's per-offset-force averages: {offset: summarize(accepted at that offset)}."""
    out = {}
    for f in sorted(set(float(o) for o in offsets)):
        out[f] = summarize([e for e, o in zip(estimates, offsets) if float(o) == f])
    return out
