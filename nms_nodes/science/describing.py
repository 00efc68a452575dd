"""Nonparametric describing functions with two multisine inputs (SPEC A6, analysis step 2).

m_s = H_e e + H_x x_s. Each disturbance excites its own frequencies; at a frequency of one
disturbance the other input's normalised responses are interpolated to that frequency, and
the 2x2 system [E_1 X_1; E_2 X_2] [H_e; H_x] = [M_1; M_2] is solved.
"""

from __future__ import annotations

from dataclasses import dataclass
import functools

import numpy as np
from scipy.interpolate import CubicSpline

from nms_nodes.errors import IdentificationError
from nms_nodes.science.multisine import WINDOW_S

__all__ = ['DescribingFunctions', 'estimate', 'from_responses', 'neighbour_halfwidth', 'psd_sqrt',
           'remove_drift', 'spectra', 'stick_responses', 'StickResponses']


@dataclass(frozen=True)
class DescribingFunctions:
    """Estimates at the excited frequencies of disturbance 1 (``*1``) and 2 (``*2``).

    w1, w2: (n,) rad/s; H_e1, H_x1, H_e2, H_x2: (n,) complex; var_*: (n,) variance of each
    estimate (NaN when it cannot be estimated, e.g. one noise-free run).
    """

    w1: np.ndarray
    w2: np.ndarray
    H_e1: np.ndarray
    H_x1: np.ndarray
    H_e2: np.ndarray
    H_x2: np.ndarray
    var_e1: np.ndarray
    var_x1: np.ndarray
    var_e2: np.ndarray
    var_x2: np.ndarray


@functools.lru_cache(maxsize=64)
def _spline_matrix(x_from: bytes, x_to: bytes) -> np.ndarray:
    """The cubic spline through values at x_from, evaluated at x_to, as a matrix (it is
    linear in the values): the fit calls the interpolation thousands of times on the same
    frequencies, and one spline costs ~0.2 ms to build."""
    a, b = np.frombuffer(x_from), np.frombuffer(x_to)
    return CubicSpline(a, np.eye(len(a)))(b)


def _interp(w_from, values, w_to):
    """Interpolate a smooth complex response: cubic spline of log|.| and unwrapped phase
    over log w (responses are close to straight lines there; delays only tilt the phase)."""
    M = _spline_matrix(np.log(w_from).tobytes(), np.log(w_to).tobytes())
    return np.exp(np.log(np.abs(values)) @ M.T + 1j * (np.unwrap(np.angle(values)) @ M.T))


def remove_drift(x: np.ndarray, k_excited: np.ndarray, order: int) -> np.ndarray:
    """Remove a polynomial drift of ``order`` from x (N,) or from each row of x (M, N),
    fitted jointly with sines and cosines at the excited bins so that the excited
    components stay exactly as they are.

    A slow drift inside the window (a transient, or the remnant's random low-frequency
    wander, e.g. with the spring-less stick) leaks into every bin coherently; left in, it is
    a common error across frequencies that biases the fitted parameters.
    """
    if order < 0:
        return x
    n = x.shape[-1]
    tt = np.linspace(-1.0, 1.0, n)
    ph = 2 * np.pi * np.outer(np.arange(n) / n, k_excited)
    poly = np.polynomial.legendre.legvander(tt, order)
    basis = np.hstack([poly, np.sin(ph), np.cos(ph)])
    # one factorisation for all rows: the basis is the same
    coef, *_ = np.linalg.lstsq(basis, np.atleast_2d(x).T, rcond=None)
    return x - (poly @ coef[:order + 1]).T.reshape(x.shape)


def spectra(x: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Fourier coefficients of x (..., N) at integer bins k (whole periods in the window)."""
    return np.fft.rfft(x, axis=-1)[..., k]


def _solve(E1, X1, M1, E2, X2, M2):
    det = E1 * X2 - X1 * E2
    return (M1 * X2 - X1 * M2) / det, (E1 * M2 - M1 * E2) / det


def from_responses(w1, w2, R1: dict, R2: dict):
    """Two-input solve from normalised responses.

    R1: {'e', 'x_s', 'm_s'} responses to i_1 at w1 (signal spectrum / i_1 spectrum); R2 the
    same for i_2 at w2. Returns (H_e1, H_x1, H_e2, H_x2). The interpolation is a cubic
    spline of log-magnitude and unwrapped phase over log w; where the closed loop has a
    sharp resonance between two excited frequencies the interpolated response, and so the
    estimate, is biased (SPEC A6 expects bias at the lowest pairs) -- the fit can remove
    this bias by passing the model through this same function (``bias_correction``).
    """
    names = ('e', 'x_s', 'm_s')
    He1, Hx1 = _solve(*(R1[n] for n in names), *(_interp(w2, R2[n], w1) for n in names))
    He2, Hx2 = _solve(*(_interp(w1, R1[n], w2) for n in names), *(R2[n] for n in names))
    return He1, Hx1, He2, Hx2


def _estimate_one(sig: dict, k1, k2, window):
    """DF from one set of signals (arrays over the measurement window)."""
    w1, w2 = 2 * np.pi * k1 / window, 2 * np.pi * k2 / window
    I1, I2 = spectra(sig['i_1'], k1), spectra(sig['i_2'], k2)
    R1 = {n: spectra(sig[n], k1) / I1 for n in ('e', 'x_s', 'm_s')}
    R2 = {n: spectra(sig[n], k2) / I2 for n in ('e', 'x_s', 'm_s')}
    return (w1, w2, *from_responses(w1, w2, R1, R2))


def _noise_bins(k: int, halfwidth: int, excited: np.ndarray, least: int = 2) -> list[int]:
    """The non-excited bins within +-halfwidth of bin k (``excited``: (bins,) mask with the
    excited bins and DC set), where the remnant alone shows; where fewer than ``least`` are
    that close (sines packed at the low end of a short window), the ``least`` nearest."""
    n = len(excited)
    nb = [j for j in range(k - halfwidth, k + halfwidth + 1) if 0 < j < n and not excited[j]]
    if len(nb) >= least:
        return nb
    free = np.flatnonzero(~excited)
    if len(free) < least:
        raise IdentificationError(f'only {len(free)} bins of the window are not excited: no '
                                  f'noise can be seen beside the sines')
    return sorted(free[np.argsort(np.abs(free - k), kind='stable')[:least]].tolist())


def _excited_mask(n_bins: int, k1, k2) -> np.ndarray:
    excited = np.zeros(n_bins, bool)
    excited[np.concatenate([k1, k2])] = True
    excited[0] = True
    return excited


def psd_sqrt(c: np.ndarray) -> np.ndarray:
    """A square root L (L L^H = c) of a Hermitian positive semi-definite matrix.

    The noise of (e, x_s, m_s) has one source (the remnant, or with noise-free runs what is
    left of the start-up transient), so its covariance is rank one up to the spread of the
    loop's responses across the neighbouring bins, and singular to rounding: a Cholesky
    factorisation fails on it. The eigen-decomposition takes it, rounding's negative
    eigenvalues set to zero.
    """
    lam, V = np.linalg.eigh(c)
    return V * np.sqrt(np.clip(lam, 0.0, None))[None, :]


def _noise_variance(avg: dict, k1, k2, window, n_mc: int, seed: int, halfwidth: int = 5):
    """Variance of the estimates from the remnant seen at non-excited bins.

    At each excited bin the (complex, correlated) noise of (e, x_s, m_s) in the averaged
    signals is estimated from the non-excited bins within +-halfwidth, then propagated
    through the estimator by Monte Carlo (noise in the three signals is strongly correlated:
    the remnant drives all of them through the loop).
    """
    names = ('e', 'x_s', 'm_s')
    F = np.array([np.fft.rfft(avg[n]) for n in names])          # (3, nbins)
    excited = _excited_mask(F.shape[1], k1, k2)

    def cov_at(k):
        nb = _noise_bins(k, halfwidth, excited)
        v = F[:, nb]
        return v @ v.conj().T / len(nb), len(nb)

    rng = np.random.default_rng(seed)
    R = []
    for kk, name in ((k1, 'i_1'), (k2, 'i_2')):
        L = np.array([psd_sqrt(cov_at(int(k))[0]) for k in kk])  # (n, 3, 3)
        z = rng.standard_normal((n_mc, len(kk), 3)) + 1j * rng.standard_normal(
            (n_mc, len(kk), 3))
        d = np.einsum('nij,mnj->mni', L, z / np.sqrt(2))           # (n_mc, n, 3)
        inp = spectra(avg[name], kk)
        R.append({n: (F[i, kk][None, :] + d[:, :, i]) / inp for i, n in enumerate(names)})
    w1, w2 = 2 * np.pi * k1 / window, 2 * np.pi * k2 / window
    est = from_responses(w1, w2, *R)                              # 4 x (n_mc, n)
    return [np.var(e, axis=0) for e in est], 2 * (2 * halfwidth - 1)


def estimate(runs: list[dict], k1, k2, window: float = WINDOW_S, *, variance: str = 'runs',
             detrend: int = 3, n_mc: int = 200, seed: int = 0) -> DescribingFunctions:
    """Describing functions from the runs of one configuration.

    Parameters
    ----------
    runs : list of {'e', 'x_s', 'm_s', 'i_1', 'i_2': (N,) arrays over the measurement
        window}, same disturbances in every run (SPEC A6).
    k1, k2 : excited bins (periods per window) of i_1 and i_2.
    variance : 'runs' (run-to-run scatter of per-run estimates / number of runs; needs 2+
        runs), 'noise' (remnant at the non-excited bins, propagated by Monte Carlo) or
        'pooled' (both, weighted by their degrees of freedom). Default 'runs'.
    detrend : order of the polynomial drift removed from e, x_s, m_s in each run (see
        :func:`remove_drift`); -1 keeps the signals as they are.

    The estimate itself uses the run average (SPEC A6 step 1).
    """
    if variance not in ('runs', 'noise', 'pooled'):
        raise ValueError(f'variance must be runs, noise or pooled, got {variance!r}')
    k1, k2 = np.asarray(k1), np.asarray(k2)
    if detrend >= 0:
        kx = np.concatenate([k1, k2])
        names = ('e', 'x_s', 'm_s')
        flat = remove_drift(np.array([r[n] for r in runs for n in names]), kx, detrend)
        runs = [{**r, **dict(zip(names, flat[3 * i:3 * i + 3]))} for i, r in enumerate(runs)]
    avg = {n: np.mean([r[n] for r in runs], axis=0) for n in ('e', 'x_s', 'm_s', 'i_1', 'i_2')}
    w1, w2, He1, Hx1, He2, Hx2 = _estimate_one(avg, k1, k2, window)
    R = len(runs)
    var_runs, dof_runs = None, 0
    if R > 1:
        per = np.array([_estimate_one(r, k1, k2, window)[2:] for r in runs])
        var_runs = list(np.var(per, axis=0, ddof=1).real / R)
        dof_runs = 2 * (R - 1)
    var_noise, dof_noise = None, 0
    if variance in ('noise', 'pooled'):
        var_noise, dof_noise = _noise_variance(avg, k1, k2, window, n_mc, seed)
    if variance == 'runs' or var_noise is None:
        var = var_runs
    elif variance == 'noise' or var_runs is None:
        var = var_noise
    else:
        var = [(dof_runs * a + dof_noise * b) / (dof_runs + dof_noise)
               for a, b in zip(var_runs, var_noise)]
    if var is None:
        var = [np.full(len(k1), np.nan), np.full(len(k1), np.nan),
               np.full(len(k2), np.nan), np.full(len(k2), np.nan)]
    return DescribingFunctions(w1, w2, He1, Hx1, He2, Hx2, *var)


@dataclass(frozen=True)
class StickResponses:
    """x_s's response to each disturbance, averaged over the runs: y1 = X_s / I_1 at w1,
    y2 = X_s / I_2 at w2 (complex, (n,)), and the variance of each (var1, var2).

    With the remnant the one noise source, the noise of e and m_s at an excited frequency
    is a fixed multiple of that of x_s (e = -H_c (x_s + i_2), m_s = Z_s x_s - i_1 hold
    exactly), so these 2n numbers carry all the data's information on the parameters
    (see :mod:`nms_nodes.science.cramer_rao`).
    """

    w1: np.ndarray
    w2: np.ndarray
    y1: np.ndarray
    y2: np.ndarray
    var1: np.ndarray
    var2: np.ndarray


def neighbour_halfwidth(k: int) -> int:
    """Non-excited bins on each side that estimate the noise at bin k: +-8 % of the
    frequency (at least 4 bins), narrow enough for the spectrum to be flat across it."""
    return max(4, int(0.08 * k))


def stick_responses(runs: list[dict], k1, k2, window: float = WINDOW_S, *,
                    detrend: int = 3) -> StickResponses:
    """Run-averaged x_s responses and their variance (``runs`` as for :func:`estimate`).

    The variance pools two independent estimates by their degrees of freedom: the
    run-to-run scatter at the excited bin (2 (R - 1) dof, needs 2+ runs) and the noise of
    the run average at the non-excited bins around it (2 per bin; see
    :func:`neighbour_halfwidth`). Weights from 14 dof alone (8 runs) scatter by +-38 % and
    cost the fit efficiency; pooled they are good to about +-15 %.
    """
    k1, k2 = np.asarray(k1), np.asarray(k2)
    kx = np.concatenate([k1, k2])
    xs = remove_drift(np.array([r['x_s'] for r in runs]), kx, detrend)
    X = np.fft.rfft(xs, axis=-1)                                   # (R, bins)
    Xa = X.mean(axis=0)
    excited = _excited_mask(X.shape[1], k1, k2)
    R = len(runs)
    out = []
    for k, name in ((k1, 'i_1'), (k2, 'i_2')):
        I_k = np.fft.rfft(np.mean([r[name] for r in runs], axis=0))[k]
        var = []
        for j, kk in enumerate(k):
            nb = _noise_bins(int(kk), neighbour_halfwidth(int(kk)), excited)
            v_nb, d_nb = np.mean(np.abs(Xa[nb]) ** 2), 2 * len(nb)
            v_run, d_run = 0.0, 0
            if R > 1:
                v_run = np.sum(np.abs(X[:, kk] - Xa[kk]) ** 2) / (R - 1) / R
                d_run = 2 * (R - 1)
            var.append((d_nb * v_nb + d_run * v_run) / (d_nb + d_run) / np.abs(I_k[j]) ** 2)
        out.append((Xa[k] / I_k, np.array(var)))
    w1, w2 = 2 * np.pi * k1 / window, 2 * np.pi * k2 / window
    return StickResponses(w1, w2, out[0][0], out[1][0], out[0][1], out[1][1])
