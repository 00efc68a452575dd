"""The EMG path pooled over a session: one K_q and tau_q per subject, the hardware per test.

One recording cannot determine K_q and tau_q (SPEC A5's EMG-to-activation gain and lag):
their Cramer-Rao sd per recording is 66 % and 118-122 % of their values (``nms design
hardware``), and their per-test estimates are heavy-tailed, so a mean over the tests says
nothing. They describe the subject's EMG and its calibration, not the arm's state at an
offset force, so a session holds one value of each. The pooled estimator maximises the
session's likelihood

    log L(phi, theta_1 .. theta_n) = sum_i log L_i(theta_i, phi)

over the shared phi = (K_q, log tau_q) and each test's own theta_i = (B_m, I_a, K_pec, B_c),
each L_i the filter-error likelihood of :mod:`~nms_nodes.science.hardware_id` (the same
model, discretisation, noise and data window). Fisher scoring on all 4 n + 2 parameters at
once: the information is block-arrow shaped (each test's block couples only to phi), so
the step is solved through the Schur complement of phi,

    S = sum_i (F_phiphi,i - F_phitheta,i F_thetatheta,i^-1 F_thetaphi,i),

in O(n) small solves; Levenberg-Marquardt control on the whole step (diag of the full
information). The Cramer-Rao covariance of phi is S^-1 at the optimum: each test's
hardware is a nuisance the bound pays for. Starts: each test's hardware from its own
estimate (or :data:`~nms_nodes.science.hardware_id.START`), phi the best of a coarse
subject-independent grid by the session's likelihood; then each test's hardware alone,
phi held, for a few iterations, before the joint iterations.

With 1600 samples per test the incidental parameters (4 per test) bias phi by O(1/1600)
of its sd (Neyman-Scott), far below the bound.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nms_nodes.errors import IdentificationError
from nms_nodes.science import hardware_id as hi

__all__ = ['PER_TEST', 'POOLED', 'PHI_GRID', 'pooled_bound', 'identify_pooled',
           'PooledEstimate', 'undetermined']

#: Shared by a session's tests.
POOLED = ('K_q', 'tau_q')
#: Each test's own.
PER_TEST = hi.HARDWARE_FIRST
_ORDER = PER_TEST + POOLED
assert set(_ORDER) == set(hi.FREE)
#: Coarse grid of phi starts (subject-independent): K_q about the calibration's 1, tau_q
#: over the decade SPEC's EMG lag could lie in.
PHI_GRID = {'K_q': (0.5, 1.0, 2.0), 'tau_q': (0.02, 0.05, 0.1, 0.3)}
#: A parameter whose per-recording sd is above this fraction of its value is not
#: determined by one recording (its per-test mean is not reported).
UNDETERMINED_REL_SD = 0.5


@dataclass(frozen=True)
class PooledEstimate:
    """The session's K_q and tau_q (``names``, natural units) with their Cramer-Rao sds and
    correlation; each test's hardware at the joint optimum (``per_test``, rows in the
    windows' order, columns :data:`PER_TEST`, with their sds); -log L of the session,
    iterations and convergence."""

    names: tuple
    values: np.ndarray
    sd: np.ndarray
    corr: np.ndarray
    per_test: np.ndarray
    per_test_sd: np.ndarray
    nll: float
    iterations: int
    converged: bool

    @property
    def n(self) -> int:
        return int(self.per_test.shape[0])

    def value(self, name: str) -> float:
        return float(self.values[self.names.index(name)])

    def sd_of(self, name: str) -> float:
        return float(self.sd[self.names.index(name)])


def _problems(windows, cfgs):
    if isinstance(cfgs, hi.Config):
        cfgs = [cfgs] * len(windows)
    if len(cfgs) != len(windows):
        raise IdentificationError(f'{len(windows)} windows but {len(cfgs)} configurations')
    return [hi._Problem(w, c, _ORDER, dict(hi.START, **c.fixed)) for w, c in zip(windows, cfgs)]


class _Session:
    """The joint problem: per-test coordinates TH (n, 4), shared ph (2, log tau_q)."""

    def __init__(self, probs):
        self.probs = probs
        self.k = len(PER_TEST)

    def nll(self, TH, ph) -> float:
        tot = 0.0
        for p, th in zip(self.probs, TH):
            v = p.evaluate(np.concatenate([th, ph]), False)[0]
            if not np.isfinite(v):
                return np.inf
            tot += v
        return tot

    def derivatives(self, TH, ph):
        """(nll, g (n, 6), F (n, 6, 6)) or (inf, None, None)."""
        G, Fs, tot = [], [], 0.0
        for p, th in zip(self.probs, TH):
            nll, e, S, de, dS = p.evaluate(np.concatenate([th, ph]), True)
            if not np.isfinite(nll):
                return np.inf, None, None
            g, F = hi.scoring(e, S, de, dS)
            G.append(g)
            Fs.append(F)
            tot += nll
        return tot, np.array(G), np.array(Fs)

    def step(self, G, F, lam):
        """The damped scoring step (dTH, dph) through phi's Schur complement."""
        k = self.k
        A = F[:, :k, :k].copy()
        idx = np.arange(k)
        A[:, idx, idx] *= 1.0 + lam
        B = F[:, :k, k:]
        C = F[:, k:, k:].sum(axis=0)
        C = C + lam * np.diag(np.diag(C))
        gt, gp = G[:, :k], G[:, k:].sum(axis=0)
        AiB = np.linalg.solve(A, B)                       # (n, k, 2)
        Aig = np.linalg.solve(A, gt[:, :, None])[:, :, 0]  # (n, k)
        Sc = C - np.einsum('nki,nkj->ij', B, AiB)
        r = gp - np.einsum('nki,nk->i', B, Aig)
        dph = -np.linalg.solve(Sc, r)
        dTH = -(Aig + AiB @ dph)
        return dTH, dph

    @staticmethod
    def schur(F, k):
        A, B, C = F[:, :k, :k], F[:, :k, k:], F[:, k:, k:]
        return C.sum(axis=0) - np.einsum('nki,nkj->ij', B, np.linalg.solve(A, B))


def identify_pooled(windows, cfgs=hi.Config(), starts=None, *, max_iter: int = 60,
                    tol: float = 1e-3, progress=None) -> PooledEstimate:
    """Maximum-likelihood K_q and tau_q shared by ``windows`` (a session's tests), each
    test's B_m, I_a, K_pec, B_c its own (module text).

    Parameters
    ----------
    windows : list of Window
    cfgs : Config or list of Config (one per window: fixed K_e, K_c, m_max, noise)
    starts : list of dict or None
        Each test's hardware start (its own estimate); None: each test's best point of
        hardware_id's grid of starts.
    tol : float
        Stop when the predicted gain in the session's log L is below this.
    progress : callable(iteration, nll) or None
    """
    if not windows:
        raise IdentificationError('no test to pool')
    probs = _problems(windows, cfgs)
    ses = _Session(probs)
    given = starts is not None
    starts = starts or [{}] * len(windows)
    TH = np.array([[s.get(n, hi.START[n]) for n in PER_TEST] for s in starts], float)
    if not given:
        # no estimates to start from: each test's best point of identify's grid of starts
        # over the hardware, the EMG path at START
        for i, p in enumerate(probs):
            grid = {k: v for k, v in p.cfg.grid.items() if k in PER_TEST}
            pts = hi.grid_points(p, grid, list(TH[i]) + [hi.START[n] for n in POOLED])
            nll = p.nlls(pts) if pts else None
            if nll is not None:
                TH[i] = pts[int(np.argmin(nll))][:len(PER_TEST)]
    # phi: the grid's best by the session's likelihood, the hardware held at its starts
    cands = [(kq, tq) for kq in PHI_GRID['K_q'] for tq in PHI_GRID['tau_q']]
    scores = [ses.nll(TH, np.array([kq, np.log(tq)])) for kq, tq in cands]
    if not np.isfinite(min(scores)):
        raise IdentificationError('no likelihood at any start of the pooled fit (a test '
                                  "whose hardware start is impossible: give each test's "
                                  'own estimate)')
    kq, tq = cands[int(np.argmin(scores))]
    ph = np.array([kq, np.log(tq)])
    # each test's hardware alone first, phi held (as hardware_id.identify does from each
    # start): one damping factor for all tests would hold every test to the pace of the
    # one that starts farthest off
    for i, p in enumerate(probs):
        TH[i] = hi.fit_alone(p, np.concatenate([TH[i], ph]), PER_TEST)[:len(PER_TEST)]
    nll, G, F = ses.derivatives(TH, ph)
    if not np.isfinite(nll):
        raise IdentificationError("no likelihood at the pooled fit's start")
    lam, it, converged = 1e-3, 0, False
    for it in range(1, max_iter + 1):
        while True:
            try:
                with np.errstate(all='ignore'):
                    dTH, dph = ses.step(G, F, lam)
                ok = bool(np.all(np.isfinite(dTH)) and np.all(np.isfinite(dph)))
            except np.linalg.LinAlgError:
                ok = False
            if (ok and ses.nll(TH + dTH, ph + dph) < nll) or lam > 1e8:
                break
            lam *= 4.0
        if lam > 1e8:
            converged = True   # no step lowers -log L: at the optimum to rounding
            break
        pred = -0.5 * float(np.sum(G[:, :ses.k] * dTH) + G[:, ses.k:].sum(axis=0) @ dph)
        nll_n, G_n, F_n = ses.derivatives(TH + dTH, ph + dph)
        if not np.isfinite(nll_n):
            lam *= 4.0
            continue
        TH, ph, nll, G, F = TH + dTH, ph + dph, nll_n, G_n, F_n
        lam = max(lam / 3.0, 1e-9)
        if progress is not None:
            progress(it, nll)
        if pred < tol:
            converged = True
            break
    k = ses.k
    values = np.array([ph[0], np.exp(ph[1])])
    J = np.array([1.0, values[1]])                   # d natural / d coordinate
    cov = J[:, None] * np.linalg.inv(_Session.schur(F, k)) * J[None, :]
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    # each test's hardware sd with phi known to its bound: the test's own block inverted
    # plus the share of phi's uncertainty it inherits
    A, B = F[:, :k, :k], F[:, :k, k:]
    AiB = np.linalg.solve(A, B)
    cov_p = cov / np.outer(J, J)
    cov_t = np.linalg.inv(A) + AiB @ cov_p @ np.swapaxes(AiB, 1, 2)
    per_sd = np.sqrt(np.clip(np.diagonal(cov_t, axis1=1, axis2=2), 0.0, None))
    return PooledEstimate(POOLED, values, sd, cov / np.outer(sd, sd), TH.copy(), per_sd,
                          float(nll), it, converged)


def pooled_bound(windows, values: dict, cfg: hi.Config = hi.Config(), n_tests: int = 130):
    """Cramer-Rao sds of the pooled K_q and tau_q for a session of ``n_tests`` tests like
    ``windows`` (simulated recordings at ``values``), the hardware free per test: (sd
    (2,), the per-recording sds of K_q, tau_q with everything free (2,))."""
    Fs = np.array([hi.fisher_at(w, values, cfg, _ORDER) for w in windows])
    k = len(PER_TEST)
    S1 = _Session.schur(Fs, k) / len(windows)         # phi's information per test
    sd = np.sqrt(np.diag(np.linalg.inv(n_tests * S1)))
    one = np.sqrt(np.diag(np.linalg.inv(Fs.mean(axis=0)))[k:])
    return sd, one


def undetermined(estimates, names=POOLED, rel_sd: float = UNDETERMINED_REL_SD) -> dict:
    """Which of ``names`` one recording does not determine: {name: why} where the median
    over ``estimates`` of the recording's Cramer-Rao sd is above ``rel_sd`` of the
    median estimate's size."""
    out: dict[str, str] = {}
    if not estimates:
        return out
    for n in names:
        v = np.array([e.value(n) for e in estimates])
        s = np.array([e.sd_of(n) for e in estimates])
        rel = float(np.median(s) / max(abs(float(np.median(v))), 1e-12))
        if rel > rel_sd:
            out[n] = (f'one recording does not determine {n}: its Cramer-Rao sd is '
                      f'{100 * rel:.0f} % of its value (median over {len(v)} recordings), '
                      'so a mean over the tests says nothing')
    return out
