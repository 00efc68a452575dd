"""All-bin maximum likelihood of roll tracking (criterion ``whittle``): every bin of x_s.

The two-input criteria use the 30 bins the multisines excite. Every other bin of an 81.92 s
period carries the remnant's response through the closed loop, and with it information on
the loop. Which information, follows from where the noise enters (SPEC A4): the remnant r
is added to the pilot's output x_t, upstream of every recorded signal, and at a bin no
disturbance excites

    m_s = Z_s x_s,   e = -H_c x_s      (exactly: the stick and the aircraft are known).

So no ratio of two recorded signals says anything about the pilot at such a bin: all three
are x_s seen through known dynamics. What such a bin holds is x_s's power,

    S_x(w) = |T_x(w)|^2 S_r(w),   T_x = G / (1 + H_p H_c G),   G = G_s H_f / (1 + H_f G_q),

G the arm-and-stick response to x_t through the internal-model loop (G_s from q to x_s).
The internal model is an exact copy of the arm and stick, so the real limb follows the
predicted one (x_l = x_li) and the reflex loop H_n carries nothing: K_n, tau_nI (and
tau_nL, dt_n) are absent from T_x. The remnant-only bins inform K_p, dt_p and K_f, as much
as the remnant's own shape S_r (a parametric family, fitted beside them) leaves apart from
T_x's.

The likelihood is the exact Gaussian (Whittle) one over the bins of a band: the excited
bins of both disturbances (their mean the closed-form response times the disturbance, their
spread S_x) and every other bin from ``k_lo`` up to ``bandwidth`` (mean zero). Excited bins
above the bandwidth enter by their mean alone, their spread the data's (the two-input ML's
variance): there the remnant, not periodic in the window, leaks through the rectangular
window by more than S_x itself (+50 % at 30-40 rad/s), and a model spread would read that
leakage as loop dynamics. Each repetition r (a whole period of a run) gives at bin k a
coefficient Z_rk, scaled so that a stationary signal's E|Z|^2 is its two-sided spectrum
(rad^2 per rad/s); they are independent circular Gaussians across bins and repetitions,
so

    -log L = sum_k [ R log S_k + sum_r |Z_rk - mu_k|^2 / S_k ] + const.

Minimised by Fisher scoring (Levenberg-Marquardt control) in log parameters; the
information F = sum_k R (g_k g_k^T + 2 Re(M_k^* M_k^T) / S_k) (g = d log S, M = d mu) gives
the sd, and at the true values the Cramer-Rao bound (:func:`bound`).

This rests on the remnant family: a remnant shaped otherwise is read as loop dynamics (a
second-order one moves K_f by 15-36 % with the first-order family); motor noise on q_m of
std 0.01 shows as remnant and moves the loop by at most 1.2 sd. docs/methods.md has the
robustness table; :func:`check` and :func:`rivals` say what a user must know.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
import math

import numpy as np

from nms_nodes.errors import IdentificationError
from nms_nodes.science.closed_form import responses
from nms_nodes.science.cramer_rao import remnant_to_signals
from nms_nodes.science.describing import remove_drift, stick_responses, StickResponses
from nms_nodes.science.identification import (bounds, covariance, Fit, FREE_DEFAULT, SAME_J,
                                              SAME_VALUE, START, with_values)
from nms_nodes.science.multisine import Multisine
from nms_nodes.science.params import RollParams, StickParams, Subject
from nms_nodes.science.stability import closed_loop

__all__ = ['BANDWIDTH', 'Band', 'band_bins', 'bound', 'check', 'CHECK_P',
           'CORNER_GRID', 'FAMILIES', 'FAMILY', 'family_names', 'fit', 'K_LO',
           'ORDER_GRID', 'REMNANT', 'remnant_psd', 'RIVAL_NLL', 'RIVAL_SD', 'rivals',
           'SPEC_ORDER', 'Spectra', 'true_value',
           'spectra_from_runs', 'stick_responses_of', 'subject_at', 'synthetic_spectra',
           'two_input_J', 'WhittleBound']

#: The remnant families and their parameters [choice]. 'first-order' (default): SPEC A4's
#: own model, a first-order low-pass of std and corner; the estimator reaches its bound on
#: the loop's parameters (spread / bound 0.84-1.20 on eight of nine subjects,
#: bench/whittle.py). 'lowpass': std, corner and roll-off order n of
#: S_r ~ 1 / (1 + (w / corner)^2)^n, which holds the first-order low-pass (n = 1) and
#: steeper ones: a second-order remnant no longer reads as loop dynamics, at a cost: K_f's
#: bound grows (S4 st1: 6.8 -> 13.0 %), and the corner and order trade along a ridge
#: (docs/methods.md).
FAMILIES = {'lowpass': ('remnant_std', 'remnant_corner', 'remnant_order'),
            'first-order': ('remnant_std', 'remnant_corner')}
FAMILY = 'first-order'
REMNANT = FAMILIES[FAMILY]
#: SPEC A4's remnant (a model subject's): a first-order low-pass.
SPEC_ORDER = 1.0
#: Default top of the band of remnant-only bins (rad/s) [choice]: the remnant's response
#: falls with the stick's inertia above it, and the information with it (docs/methods.md).
BANDWIDTH = 20.0
#: Lowest bin used: below it the drift removal (a cubic over the window) takes power.
K_LO = 4
#: Starts of the remnant corner (rad/s), each with its profiled std: no subject's value.
CORNER_GRID = (1.0, 3.0, 10.0, 30.0)
#: Starts of the roll-off order where it is free.
ORDER_GRID = (1.0, 2.0)
_BOX = {'remnant_std': (1e-5, 1.0), 'remnant_corner': (0.1, 1000.0),
        'remnant_order': (0.55, 8.0)}


def remnant_psd(w, std: float, corner: float, order: float = SPEC_ORDER) -> np.ndarray:
    """Two-sided spectrum of variance std^2, std^2 c / (1 + (w / corner)^2)^order (c from
    the integral: Gamma(n) / (corner sqrt(pi) Gamma(n - 1/2)); n = 1: SPEC A4's first-order
    low-pass, std^2 (corner / pi) / (w^2 + corner^2))."""
    from scipy.special import gammaln
    c = math.exp(gammaln(order) - gammaln(order - 0.5)) / (corner * math.sqrt(math.pi))
    return std ** 2 * c / (1.0 + (np.asarray(w) / corner) ** 2) ** order


def family_names(family: str) -> tuple:
    """The remnant parameters of ``family``; IdentificationError naming the choices."""
    if family not in FAMILIES:
        raise IdentificationError(f'remnant family must be one of {", ".join(FAMILIES)}, '
                                  f'got {family!r}')
    return FAMILIES[family]


def true_value(subject: Subject, name: str) -> float:
    """A loop or remnant parameter's value in ``subject`` (a model subject's remnant is
    SPEC A4's first-order low-pass: order 1)."""
    if name == 'remnant_order':
        return SPEC_ORDER
    return float(getattr(subject.pilot if hasattr(subject.pilot, name) else subject.controller,
                         name))


@dataclass(frozen=True)
class Band:
    """The bins of the likelihood: their frequencies (rad/s), the disturbances' scaled
    coefficients there (u1 at i_1's bins, u2 at i_2's, zero elsewhere), and for the excited
    bins above the bandwidth the spread of one repetition's coefficient, fixed (``fixed_S``;
    NaN where the model's S_x applies)."""

    w: np.ndarray
    u1: np.ndarray
    u2: np.ndarray
    fixed_S: np.ndarray | None = None

    @property
    def excited(self) -> np.ndarray:
        return (self.u1 != 0) | (self.u2 != 0)


def band_bins(k1, k2, window: float, bandwidth: float = BANDWIDTH,
              k_lo: int = K_LO) -> np.ndarray:
    """Bins of the band: every excited bin, and every bin from k_lo to the bandwidth."""
    k_hi = int(math.floor(bandwidth * window / (2 * math.pi) + 1e-9))
    return np.union1d(np.arange(k_lo, k_hi + 1), np.concatenate([k1, k2])).astype(int)


def _scale(n: int, window: float) -> float:
    """rfft coefficient -> Z with E|Z|^2 the two-sided spectrum: sqrt(W / 2 pi) / N."""
    return math.sqrt(window / (2 * math.pi)) / n


def _design_band(i_1: Multisine, i_2: Multisine, bandwidth: float, k_lo: int,
                 S_true=None) -> Band:
    """The band of an experiment from its disturbances (their exact coefficients); above
    the bandwidth the excited bins' spread is fixed at ``S_true(w)`` (None: NaN, to fill)."""
    k = band_bins(i_1.k, i_2.k, i_1.window, bandwidth, k_lo)
    u1, u2 = np.zeros(len(k), complex), np.zeros(len(k), complex)
    amp = math.sqrt(i_1.window / (8 * math.pi))  # a sine of amplitude a: |u| = a sqrt(W/8pi)
    for u, sine in ((u1, i_1), (u2, i_2)):
        idx = np.searchsorted(k, sine.k)
        # rfft of a sin(w t + ph) over whole periods: (a N / 2) e^{i (ph - pi/2)}
        u[idx] = sine.scale * sine.amp * amp * np.exp(1j * (sine.phase - np.pi / 2))
    w = 2 * np.pi * k / i_1.window
    fixed = np.full(len(k), np.nan)
    above = w > bandwidth
    if S_true is not None and above.any():
        fixed[above] = S_true(w[above])
    return Band(w, u1, u2, fixed)


@dataclass(frozen=True)
class Spectra:
    """x_s's scaled coefficients Z (repetitions, bins) over a band."""

    band: Band
    Z: np.ndarray

    @property
    def R(self) -> int:
        return self.Z.shape[0]


def spectra_from_runs(segs: list[dict], k1, k2, window: float, *,
                      bandwidth: float = BANDWIDTH, k_lo: int = K_LO,
                      detrend: int = 3) -> Spectra:
    """The band's coefficients from repetitions (dicts of x_s, i_1, i_2 over one period),
    x_s's drift removed as for the other criteria."""
    k1, k2 = np.asarray(k1), np.asarray(k2)
    kx = np.concatenate([k1, k2])
    xs = remove_drift(np.array([s['x_s'] for s in segs], float), kx, detrend)
    n = xs.shape[1]
    if bandwidth * window / (2 * math.pi) >= n // 2:
        raise IdentificationError(f'bandwidth {bandwidth:g} rad/s is above the Nyquist '
                                  f'frequency of these runs ({math.pi * n / window:g} rad/s)')
    k = band_bins(k1, k2, window, bandwidth, k_lo)
    c = _scale(n, window)
    Z = np.fft.rfft(xs, axis=-1)[:, k] * c
    u1, u2 = np.zeros(len(k), complex), np.zeros(len(k), complex)
    for u, kk, name in ((u1, k1, 'i_1'), (u2, k2, 'i_2')):
        idx = np.searchsorted(k, kk)
        u[idx] = np.fft.rfft(np.mean([s[name] for s in segs], axis=0))[kk] * c
    w = 2 * np.pi * k / window
    # above the bandwidth the excited bins' spread is the data's (the two-input ML's
    # variances: run scatter pooled with the neighbouring bins), not the model's
    sr = stick_responses(segs, k1, k2, window, detrend=detrend)
    fixed = np.full(len(k), np.nan)
    for u, kk, var in ((u1, k1, sr.var1), (u2, k2, sr.var2)):
        idx = np.searchsorted(k, kk)
        fixed[idx] = var * np.abs(u[idx]) ** 2 * len(segs)
    fixed[w <= bandwidth] = np.nan
    return Spectra(Band(w, u1, u2, fixed), Z)


def stick_responses_of(sp: Spectra) -> StickResponses:
    """The two-input ML's data from the same coefficients: x_s's run-averaged response at
    each excited bin and its variance from the run-to-run scatter (2 (R - 1) dof)."""
    if sp.R < 2:
        raise IdentificationError('need at least 2 repetitions for the run-to-run variance')
    out = []
    for u in (sp.band.u1, sp.band.u2):
        idx = np.flatnonzero(u)
        Zi = sp.Z[:, idx]
        var = np.sum(np.abs(Zi - Zi.mean(axis=0)) ** 2, axis=0) / (sp.R - 1) / sp.R
        out.append((sp.band.w[idx], Zi.mean(axis=0) / u[idx], var / np.abs(u[idx]) ** 2))
    (w1, y1, v1), (w2, y2, v2) = out
    return StickResponses(w1, w2, y1, y2, v1, v2)


def subject_at(subject: Subject, names, p) -> Subject:
    """``subject`` with the loop's and the remnant family's parameters ``names`` at ``p``."""
    vals = dict(zip(names, p))
    remnant = FAMILIES['lowpass']
    sub = with_values(subject, {n: v for n, v in vals.items() if n not in remnant})
    rem = {n: vals[n] for n in ('remnant_std', 'remnant_corner') if n in vals}
    return replace(sub, pilot=replace(sub.pilot, **rem)) if rem else sub


def _model(subject, names, p, band: Band, stick, roll):
    """(log S_k, mu_k) at parameters p (natural units)."""
    sub = subject_at(subject, names, p)
    T = remnant_to_signals(band.w, sub, stick, roll)['x_s']
    order = p[names.index('remnant_order')] if 'remnant_order' in names else SPEC_ORDER
    S = np.abs(T) ** 2 * remnant_psd(band.w, sub.pilot.remnant_std, sub.pilot.remnant_corner,
                                     order)
    if band.fixed_S is not None:  # excited bins above the bandwidth: their mean alone
        fixed = np.isfinite(band.fixed_S)
        S = np.where(fixed, band.fixed_S, S)
    r = responses(band.w, sub, stick, roll)
    return np.log(S), r.xs_i1 * band.u1 + r.xs_i2 * band.u2


def _derivs(subject, names, p, band, stick, roll, rel=1e-6, floor=1e-3):
    """log S, mu and their derivatives in the natural parameters p (central differences, a
    step of ``rel`` of each value, of ``floor`` where it is 0: a lead SPEC leaves at 0)."""
    p = np.asarray(p, float)
    logS, mu = _model(subject, names, p, band, stick, roll)
    g = np.empty((len(band.w), len(p)))
    M = np.empty((len(band.w), len(p)), complex)
    for i in range(len(p)):
        d = np.zeros(len(p))
        d[i] = rel * (abs(p[i]) or floor)
        lp, mp = _model(subject, names, p + d, band, stick, roll)
        lm, mm = _model(subject, names, p - d, band, stick, roll)
        g[:, i], M[:, i] = (lp - lm) / (2 * d[i]), (mp - mm) / (2 * d[i])
    return logS, mu, g, M


def _log_derivs(subject, names, x, band, stick, roll):
    """As :func:`_derivs`, in log parameters x (d/dx = p d/dp)."""
    p = np.exp(x)
    logS, mu, g, M = _derivs(subject, names, p, band, stick, roll)
    return logS, mu, g * p, M * p


def _information(R, S, g, M) -> np.ndarray:
    """Expected information (log parameters) of R repetitions over the band."""
    return R * (g.T @ g + 2 * np.real(M.conj().T @ (M / S[:, None])))


def _nll(sp: Spectra, logS, mu) -> float:
    Q = np.sum(np.abs(sp.Z - mu) ** 2, axis=0)
    return float(np.sum(sp.R * logS + Q * np.exp(-logS)))


def _box(names):
    lo, hi = zip(*(_BOX.get(n) or bounds(n) for n in names))
    return np.log(lo), np.log(hi)


def _score(sp, subject, names, x0, stick, roll, max_iter):
    """Fisher scoring from x0 (log parameters), Levenberg-Marquardt control, inside the
    box. Returns (x, -log L, information, iterations, converged)."""
    lo, hi = _box(names)
    x = np.clip(x0, lo + 1e-9, hi - 1e-9)
    lo, hi = lo + 1e-9, hi - 1e-9
    lam = 1e-3
    logS, mu, g, M = _log_derivs(subject, names, x, sp.band, stick, roll)
    f = _nll(sp, logS, mu)
    it, done = 0, False
    while it < max_iter and not done:
        it += 1
        S = np.exp(logS)
        Q = np.sum(np.abs(sp.Z - mu) ** 2, axis=0)
        dev = np.sum(sp.Z - mu, axis=0)
        grad = g.T @ (sp.R - Q / S) - 2 * np.real(M.conj().T @ (dev / S))
        F = _information(sp.R, S, g, M)
        # a parameter on its bound that the gradient pushes out stays there (active set)
        free = ~(((x <= lo + 1e-8) & (grad > 0)) | ((x >= hi - 1e-8) & (grad < 0)))
        Ff = F[np.ix_(free, free)]
        while True:
            step = np.zeros(len(x))
            try:
                step[free] = np.linalg.solve(Ff + lam * np.diag(np.diag(Ff)), -grad[free])
            except np.linalg.LinAlgError:  # no information along some direction here
                step[free] = -grad[free] / (np.max(np.abs(np.diag(Ff))) * (1 + lam) + 1e-300)
            xn = np.clip(x + step, lo, hi)
            try:
                ln, mn = _model(subject, names, np.exp(xn), sp.band, stick, roll)
                fn = _nll(sp, ln, mn) if np.all(np.isfinite(ln)) else np.inf
            except (FloatingPointError, ValueError):
                fn = np.inf
            if fn <= f:
                lam = max(lam / 10, 1e-9)
                break
            lam *= 10
            if lam > 1e8:
                done = True
                break
        if done:
            break
        # converged: -log L moves by under 1e-6 (its 1-sd scale is 0.5), or the steps have
        # stopped (a flat valley where the data determine nothing)
        done = f - fn <= 1e-9 * (1 + abs(f)) or np.max(np.abs(xn - x)) < 1e-9
        x, f = xn, fn
        logS, mu, g, M = _log_derivs(subject, names, x, sp.band, stick, roll)
    return x, f, _information(sp.R, np.exp(logS), g, M), it, done


def _remnant_start(sp, subject, names, theta, stick, roll) -> np.ndarray:
    """The remnant's start at the loop values ``theta``: the corner (and order) from
    CORNER_GRID (and ORDER_GRID) and the std its profile likelihood gives in closed form
    (S is proportional to std^2)."""
    orders = ORDER_GRID if 'remnant_order' in names else (None,)
    # the std scales the model's spectrum, not the fixed spread of bins above the band
    model = (np.ones(len(sp.band.w), bool) if sp.band.fixed_S is None
             else ~np.isfinite(sp.band.fixed_S))
    best: tuple[float, list] | None = None
    for wc in CORNER_GRID:
        for n in orders:
            rem = [1.0, wc] + ([] if n is None else [n])
            p = np.concatenate([theta, rem])
            logS, mu = _model(subject, names, p, sp.band, stick, roll)
            Q = np.sum(np.abs(sp.Z - mu) ** 2, axis=0)
            var = float(np.mean((Q * np.exp(-logS))[model]) / sp.R)
            f = _nll(sp, logS + math.log(var) * model, mu)
            if best is None or f < best[0]:
                best = (f, [math.sqrt(var)] + rem[1:])
    assert best is not None
    return np.array(best[1])


def fit(sp: Spectra, subject: Subject, stick: StickParams, *, free=FREE_DEFAULT,
        start: dict | None = None, roll: RollParams = RollParams(),
        family: str = FAMILY, max_iter: int = 200) -> Fit:
    """All-bin ML fit of ``free`` and the remnant ``family``'s parameters to ``sp``.

    Starts: the loop at ``start`` (for the CLI, the two-input ML fit's estimate, itself
    from subject-independent starts) and at START (SPEC A4's population means), each with
    the remnant's start from :func:`_remnant_start`; an end whose closed loop is unstable
    is set aside, as in the two-input fit. Fit.J is the deviance against the saturated
    spectrum (each bin its own S), Fit.model holds (mu, S) over the band.
    """
    free = tuple(free)
    names = free + family_names(family)
    centres = [np.array([START[n] for n in free], float)]
    if start:
        centres.insert(0, np.array([start.get(n, START[n]) for n in free], float))
    ends = []
    for th in centres:
        p0 = np.concatenate([th, _remnant_start(sp, subject, names, th, stick, roll)])
        x, f, F, it, ok = _score(sp, subject, names, np.log(p0), stick, roll, max_iter)
        ends.append((p0, x, f, F, it, ok))
    stable = [e for e in ends
              if closed_loop(subject_at(subject, names, np.exp(e[1])), stick, roll).stable]
    best = min(stable or ends, key=lambda e: e[2])
    p0, x, f, F, it, ok = best
    theta = np.exp(x)
    _, sd, corr = covariance(F, theta)
    logS, mu = _model(subject, names, theta, sp.band, stick, roll)
    Q = np.sum(np.abs(sp.Z - mu) ** 2, axis=0)
    # deviance against the saturated spectrum S_k = Q_k / R
    J = float(2 * np.sum(Q / np.exp(logS) - sp.R - sp.R * np.log(Q / (sp.R * np.exp(logS)))))

    def same(e):
        return (e[2] - f <= SAME_J * (1.0 + abs(f))
                and bool(np.all(np.abs(np.exp(e[1]) / theta - 1.0) <= SAME_VALUE)))
    runs = tuple((tuple(map(float, e[0])), tuple(map(float, np.exp(e[1]))), float(e[2]),
                  bool(same(e))) for e in ends)
    subj = subject_at(subject, names, theta)
    return Fit(names, theta, sd, corr, J, len(sp.band.w), it, bool(ok),
               'converged' if ok else 'iteration limit or no descent', subj,
               closed_loop(subj, stick, roll), (mu, np.exp(logS)), runs,
               len(ends) - len(stable))


#: Another start's end within this much of the best -log L (a likelihood ratio of 4) and
#: more than RIVAL_SD of the best's sd away is a rival minimum the data do not rule out.
RIVAL_NLL, RIVAL_SD = 2.0, 3.0


def rivals(res: Fit) -> list[str]:
    """Warnings for ends of other starts nearly as likely as the best and far from it: the
    likelihood has two basins there (seen for S2 st1, where the two-input fit leaves K_p at
    51 %: a remnant corner of 85 rad/s with a higher K_p against the true 10 rad/s), and the
    reported sd, the curvature at the best, does not cover the other."""
    best = min(e[2] for e in res.starts if e[2] is not None)
    out = []
    for _, end, f, same in res.starts:
        if end is None or same or f - best > RIVAL_NLL:
            continue
        dz = (np.array(end) - res.values) / res.sd
        i = int(np.argmax(np.abs(dz)))
        if abs(dz[i]) > RIVAL_SD:
            out.append(f'another minimum of the all-bin likelihood is only {f - best:.2f} '
                       f'above the best ({res.names[i]} {end[i]:.4g} against '
                       f'{res.values[i]:.4g}, {dz[i]:+.0f} sd): the data do not decide '
                       f'between them, and the sd does not cover the other')
    return out


#: Below this p-value the two-input check says the remnant-only bins disagree with the
#: excited ones, and the printout recommends the two-input estimate.
CHECK_P = 0.01


def two_input_J(sr: StickResponses, subject: Subject, stick: StickParams, names, values,
                roll: RollParams = RollParams()) -> float:
    """The two-input ML criterion J_ml (:func:`~nms_nodes.science.identification.
    fit_responses`) of the stick responses ``sr`` at the loop values ``names`` = ``values``
    (remnant parameters ignored)."""
    sub = subject_at(subject, names, values)
    r1, r2 = responses(sr.w1, sub, stick, roll), responses(sr.w2, sub, stick, roll)
    return float(np.sum(np.abs(sr.y1 - r1.xs_i1) ** 2 / sr.var1)
                 + np.sum(np.abs(sr.y2 - r2.xs_i2) ** 2 / sr.var2))


def check(ml: Fit, wf: Fit, J_ml_at_wf: float) -> dict:
    """Does the all-bin estimate agree with the two-input data of the same runs?

    A likelihood-ratio test on the two-input criterion: under the model the all-bin
    estimate is (nearly) the truth as seen by the two-input fit, so 2 (J_ml(all-bin) -
    J_ml(ml)) is chi^2 on as many degrees of freedom as free loop parameters (slightly
    conservative: the all-bin estimate has an error of its own). Where the model is wrong in
    a way only the remnant-only bins see (the remnant's shape, a second noise source), the
    all-bin estimate moves and the two-input data do not follow it. Unlike a Hausman test on
    the two estimates it does not trust the two-input fit's linearised sd, which fails where
    that fit is poorly determined.

    Its power is the two-input fit's: a bias of the all-bin estimate below the two-input sd
    passes. So the result also says, per parameter, the share of the all-bin information
    that comes from the remnant-only bins (``family_share``, 1 - var_w / var_ml): that much
    of the tighter sd holds only if the remnant is of the fitted family.
    """
    from scipy.stats import chi2
    names = ml.names
    idx = [wf.names.index(n) for n in names]
    share = {n: float(np.clip(1 - (wf.sd[j] / ml.sd[i]) ** 2, 0.0, 1.0))
             for i, (n, j) in enumerate(zip(names, idx)) if np.isfinite(ml.sd[i])}
    stat = max(0.0, 2.0 * (J_ml_at_wf - ml.J))
    dof = len(names)
    p = float(chi2.sf(stat, dof))
    z = {n: float((wf.values[j] - ml.values[i]) / ml.sd[i])
         for i, (n, j) in enumerate(zip(names, idx)) if ml.sd[i] > 0}
    leans = [n for n, v in share.items() if v >= 0.5]
    rest = (f'; {", ".join(f"{n} {100 * share[n]:.0f} %" for n in leans)} of the information '
            f'comes from the remnant-only bins and holds only if the remnant is of the fitted '
            f'family' if leans else '')
    agree = p >= CHECK_P
    if agree:
        verdict = (f'the two-input data accept the all-bin estimate (likelihood ratio '
                   f'{stat:.1f} on {dof} dof, p = {p:.2f})' + rest)
    else:
        worst = max(z, key=lambda n: abs(z[n]))
        verdict = (f'the two-input data reject the all-bin estimate (likelihood ratio '
                   f'{stat:.1f} on {dof} dof, p = {p:.2g}; {worst} {z[worst]:+.1f} two-input sd '
                   f'from the ml estimate): the remnant-only bins do not follow the model '
                   f'(remnant shape, a second noise source); trust the two-input (ml) '
                   f'estimate')
    return {'likelihood_ratio': stat, 'dof': dof, 'p': p, 'z_two_input_sd': z,
            'agree': agree, 'verdict': verdict, 'family_share': share,
            'warnings': [] if agree else [verdict]}


@dataclass(frozen=True)
class WhittleBound:
    """Cramer-Rao sd of the all-bin likelihood (natural units) for R repetitions: the loop's
    free parameters and the remnant family's (``names``), their values and correlations."""

    names: tuple[str, ...]
    values: np.ndarray
    cr: np.ndarray
    corr: np.ndarray
    n_bins: int


def bound(subject: Subject, stick: StickParams, i_1: Multisine, i_2: Multisine,
          n_runs: int, *, free=FREE_DEFAULT, roll: RollParams = RollParams(),
          bandwidth: float = BANDWIDTH, k_lo: int = K_LO,
          family: str = FAMILY) -> WhittleBound:
    """Cramer-Rao bound of the all-bin likelihood at ``subject`` (its remnant the truth,
    SPEC A4's first-order low-pass), the remnant ``family`` estimated too; ValueError where
    the remnant is off or a second source (motor noise) is on."""
    p = subject.pilot
    if not p.remnant or p.remnant_std <= 0:
        raise ValueError('remnant is off: there is no noise to bound')
    if p.motor_noise > 0:
        raise ValueError('the bound covers the remnant only (motor_noise_std > 0)')
    free = tuple(free)
    names = free + family_names(family)
    theta = np.array([true_value(subject, n) for n in names], float)
    band = _design_band(i_1, i_2, bandwidth, k_lo, S_true=_true_S(subject, stick, roll))
    logS, _, g, M = _derivs(subject, names, theta, band, stick, roll)
    cov = np.linalg.inv(_information(n_runs, np.exp(logS), g, M))
    sd = np.sqrt(np.diag(cov))
    return WhittleBound(names, theta, sd, cov / np.outer(sd, sd), len(band.w))


def _true_S(subject, stick, roll, psd=None):
    """S_x(w) of ``subject``'s own remnant (or of ``psd``)."""
    def S(w):
        T = remnant_to_signals(w, subject, stick, roll)['x_s']
        S_r = psd(w) if psd is not None else remnant_psd(
            w, subject.pilot.remnant_std, subject.pilot.remnant_corner)
        return np.abs(T) ** 2 * S_r
    return S


def synthetic_spectra(subject: Subject, stick: StickParams, i_1: Multisine, i_2: Multisine,
                      n_runs: int, rng: np.random.Generator, *,
                      roll: RollParams = RollParams(), bandwidth: float = BANDWIDTH,
                      k_lo: int = K_LO, psd=None) -> Spectra:
    """Coefficients as the likelihood sees them: the closed-form mean plus independent
    circular Gaussian noise of spectrum S_x (``psd(w)``: another remnant spectrum, for the
    robustness study; default the subject's own family), the excited bins above the
    bandwidth with their true spread fixed. For telling what the estimator does from what
    the simulated data add."""
    S_true = _true_S(subject, stick, roll, psd)
    band = _design_band(i_1, i_2, bandwidth, k_lo, S_true=S_true)
    r = responses(band.w, subject, stick, roll)
    mu = r.xs_i1 * band.u1 + r.xs_i2 * band.u2
    sd = np.sqrt(S_true(band.w) / 2)
    noise = sd * (rng.standard_normal((n_runs, len(band.w)))
                  + 1j * rng.standard_normal((n_runs, len(band.w))))
    return Spectra(band, mu + noise)
