"""Nonparametric describing functions with two multisine inputs (SPEC A6, analysis step 2).

m_s = H_e e + H_x x_s. Each disturbance excites its own frequencies; at a frequency of one
disturbance the other input's normalised responses are interpolated to that frequency, and
the 2x2 system [E_1 X_1; E_2 X_2] [H_e; H_x] = [M_1; M_2] is solved.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from nms_nodes.science.multisine import WINDOW_S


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


def _interp(w_from, values, w_to):
    """Interpolate a smooth complex response: cubic spline of log|.| and unwrapped phase
    over log w (responses are close to straight lines there; delays only tilt the phase)."""
    lw = np.log(w_from)
    mag = CubicSpline(lw, np.log(np.abs(values)))(np.log(w_to))
    ph = CubicSpline(lw, np.unwrap(np.angle(values)))(np.log(w_to))
    return np.exp(mag + 1j * ph)


def spectra(x: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Fourier coefficients of x (..., N) at integer bins k (whole periods in the window)."""
    return np.fft.rfft(x, axis=-1)[..., k]


def _solve(E1, X1, M1, E2, X2, M2):
    det = E1 * X2 - X1 * E2
    return (M1 * X2 - X1 * M2) / det, (E1 * M2 - M1 * E2) / det


def _estimate_one(sig: dict, k1, k2, window):
    """DF from one set of signals (arrays over the measurement window).

    The interpolation is a cubic spline of log-magnitude and unwrapped phase over log w,
    so it does not matter which signal the responses are normalised by. Where the closed
    loop has a sharp resonance between two excited frequencies the interpolated response,
    and so the estimate, is biased (SPEC A6 expects bias at the lowest pairs).
    """
    w1, w2 = 2 * np.pi * k1 / window, 2 * np.pi * k2 / window
    I1, I2 = spectra(sig['i_1'], k1), spectra(sig['i_2'], k2)
    E1, X1, M1 = (spectra(sig[n], k1) / I1 for n in ('e', 'x_s', 'm_s'))
    E2, X2, M2 = (spectra(sig[n], k2) / I2 for n in ('e', 'x_s', 'm_s'))
    He1, Hx1 = _solve(E1, X1, M1, *(_interp(w2, r, w1) for r in (E2, X2, M2)))
    He2, Hx2 = _solve(*(_interp(w1, r, w2) for r in (E1, X1, M1)), E2, X2, M2)
    return w1, w2, He1, Hx1, He2, Hx2


def estimate(runs: list[dict], k1, k2, window: float = WINDOW_S) -> DescribingFunctions:
    """Describing functions from the runs of one configuration.

    Parameters
    ----------
    runs : list of {'e', 'x_s', 'm_s', 'i_1', 'i_2': (N,) arrays over the measurement
        window}, same disturbances in every run (SPEC A6).
    k1, k2 : excited bins (periods per window) of i_1 and i_2.

    The estimate uses the run average (SPEC A6 step 1); its variance is the run-to-run
    variance of per-run estimates divided by the number of runs.
    """
    k1, k2 = np.asarray(k1), np.asarray(k2)
    avg = {n: np.mean([r[n] for r in runs], axis=0) for n in ('e', 'x_s', 'm_s', 'i_1', 'i_2')}
    w1, w2, He1, Hx1, He2, Hx2 = _estimate_one(avg, k1, k2, window)
    nan = np.full(len(k1), np.nan)
    var = [nan, nan, nan, nan]
    if len(runs) > 1:
        per = np.array([_estimate_one(r, k1, k2, window)[2:] for r in runs])
        var = list(np.var(per, axis=0, ddof=1).real / len(runs))
    return DescribingFunctions(w1, w2, He1, Hx1, He2, Hx2, *var)
