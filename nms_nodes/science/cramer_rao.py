"""Cramer-Rao bound of the roll-tracking identification, in closed form (SPEC A4, A6).

What the data can tell at all, before any estimator: with the remnant the only noise, the
three recorded signals carry one noise source, so at every excited frequency the noise of
(e, x_s, m_s) is fully coherent (e = -H_c x_s and m_s = Z_s x_s - i_1 hold exactly). The
information is that of x_s's response to each disturbance,

    y_1(w_1j) = X_s / I_1 (to i_1),   y_2(w_2j) = X_s / I_2 (to i_2),

each with circular complex noise of variance

    var y = 8 pi S_r(w) |T_x(w)|^2 / (R W a^2)

(S_r: two-sided remnant spectrum, rad^2 per rad/s; T_x: closed loop from the remnant added
to x_t to x_s; R runs averaged; W the window, s; a the sine's amplitude). The bound is the
inverse Fisher information 2 Re(G^H C^-1 G) of these 30 numbers, G = dy/dtheta.

The same noise pushed through the two-input estimator (its complex Jacobian: the estimator
is holomorphic in the responses, the spline acting on log of them) gives the covariance of
the describing functions, and with it the covariance of SPEC A6's fit, whose J weighs the
60 estimates with their variances alone (a sandwich: the estimates are correlated).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nms_nodes.science.closed_form import (pilot_response, responses, roll_response,
                                           stick_impedance)
from nms_nodes.science.describing import from_responses, StickResponses
from nms_nodes.science.identification import (FREE_DEFAULT, model_df, response_sets,
                                              with_values)
from nms_nodes.science.multisine import Multisine
from nms_nodes.science.params import RollParams, StickParams, Subject

__all__ = ['Bound', 'bound', 'bound_error', 'design_text', 'p_within', 'remnant_psd',
           'remnant_to_signals', 'remnant_variance_of_xt', 'response_noise_var', 'runs_needed',
           'synthetic_responses']


def remnant_psd(w, subject: Subject, h: float | None = None) -> np.ndarray:
    """Two-sided spectrum (rad^2 per rad/s) of the remnant r: first-order low-pass with
    std ``remnant_std`` of white noise held over each step of ``h`` (s), which shapes it by
    sinc^2(w h / 2) (at 500 Hz 0.9994 at the top excited frequency; None: not held)."""
    p = subject.pilot
    wc = p.remnant_corner
    w = np.asarray(w, dtype=float)
    hold = 1.0 if h is None else np.sinc(w * h / (2 * np.pi)) ** 2
    return p.remnant_std ** 2 * (wc / np.pi) / (w ** 2 + wc ** 2) * hold


def remnant_to_signals(w, subject: Subject, stick: StickParams,
                       roll: RollParams = RollParams()) -> dict:
    """Closed-loop responses of x_t, e, x_s, m_s to the remnant r added to x_t (SPEC A4)."""
    w = np.asarray(w, dtype=float)
    s = 1j * w
    r = responses(w, subject, stick, roll)   # r.xs_i1 = 1 / (Z_s + H_e H_c - H_x)
    Z_s = stick_impedance(s, stick)
    x_s = r.H_e / pilot_response(s, subject.pilot) * r.xs_i1
    return {'x_t': (Z_s - r.H_x) * r.xs_i1, 'e': -roll_response(s, roll) * x_s, 'x_s': x_s,
            'm_s': Z_s * x_s}


def _noise_var(w, T_xs, subject: Subject, sine: Multisine, n_runs: int,
               h: float | None = None) -> np.ndarray:
    return 8 * np.pi * remnant_psd(w, subject, h) * np.abs(T_xs) ** 2 \
        / (n_runs * sine.window * sine.amp ** 2)


def response_noise_var(w, subject: Subject, stick: StickParams, sine: Multisine,
                       n_runs: int, roll: RollParams = RollParams(),
                       h: float | None = None) -> np.ndarray:
    """Variance of the run-averaged x_s response to ``sine`` at its frequencies ``w``
    (8 pi S_r |T_x|^2 / (R W a^2), see the module text)."""
    return _noise_var(w, remnant_to_signals(w, subject, stick, roll)['x_s'], subject, sine,
                      n_runs, h)


def synthetic_responses(subject: Subject, stick: StickParams, i_1: Multisine,
                        i_2: Multisine, n_runs: int, rng: np.random.Generator, *,
                        dof: int | None = None, roll: RollParams = RollParams()):
    """Stick responses as the bound sees them: the closed form plus circular Gaussian
    noise of the bound's variance, independent across frequencies. The variances handed
    to the fit are the true ones, or (``dof``) estimates with that many degrees of freedom
    (scaled chi-square), as the data give them. For telling what the estimator does at a
    run count from what the simulated data add (bench/identification_mc.py --ideal)."""
    ys, vs = [], []
    for w, sine, part in ((i_1.w, i_1, 'xs_i1'), (i_2.w, i_2, 'xs_i2')):
        v = response_noise_var(w, subject, stick, sine, n_runs, roll)
        n = np.sqrt(v / 2) * (rng.standard_normal(len(w)) + 1j * rng.standard_normal(len(w)))
        ys.append(getattr(responses(w, subject, stick, roll), part) + n)
        vs.append(v if dof is None else v * rng.chisquare(dof, len(w)) / dof)
    return StickResponses(i_1.w, i_2.w, ys[0], ys[1], vs[0], vs[1])


def remnant_variance_of_xt(subject: Subject, stick: StickParams, i_1: Multisine,
                           i_2: Multisine, roll: RollParams = RollParams()) -> tuple:
    """(linear, remnant) parts of var(x_t) in a run: SPEC A4's remnant calibration."""
    r1, r2 = responses(i_1.w, subject, stick, roll), responses(i_2.w, subject, stick, roll)
    H_p1, H_p2 = (pilot_response(1j * w, subject.pilot) for w in (i_1.w, i_2.w))
    lin = (np.sum(np.abs(H_p1 * r1.e_i1 * i_1.amp) ** 2)
           + np.sum(np.abs(H_p2 * r2.e_i2 * i_2.amp) ** 2)) / 2
    w = np.logspace(-3, 4, 40000)
    T_t = remnant_to_signals(w, subject, stick, roll)['x_t']
    rem = 2 * np.trapezoid(np.abs(T_t) ** 2 * remnant_psd(w, subject), w)
    return float(lin), float(rem)


@dataclass(frozen=True)
class Bound:
    """Standard deviations (natural units) of the free parameters for R averaged runs.

    cr: the Cramer-Rao bound (any unbiased estimator); fit: SPEC A6's J with the true
    variances as weights (linearised); df_var: (60,) variance of the describing functions
    (He1, Hx1, He2, Hx2, 15 each); corr: correlations at the bound.
    """

    names: tuple[str, ...]
    values: np.ndarray
    cr: np.ndarray
    fit: np.ndarray
    corr: np.ndarray
    df_var: np.ndarray


def _jac(f, theta, rel=1e-6, floor=1e-3):
    """Central differences, a step of ``rel`` of each value (of ``floor`` where the value is
    0, e.g. a lead time constant that SPEC leaves at zero)."""
    cols = []
    for i in range(len(theta)):
        d = np.zeros(len(theta))
        d[i] = rel * (abs(theta[i]) or floor)
        cols.append((f(theta + d) - f(theta - d)) / (2 * d[i]))
    return np.array(cols).T


def bound_error(subject: Subject) -> str | None:
    """Why the bound does not apply to ``subject``'s noise, or None."""
    p = subject.pilot
    if not p.remnant or p.remnant_std <= 0:
        return 'remnant is off (no remnant noise): noise-free data determine the parameters ' \
            'exactly'
    if p.motor_noise > 0:
        return 'the bound covers the remnant only (motor_noise_std > 0)'
    return None


def bound(subject: Subject, stick: StickParams, i_1: Multisine, i_2: Multisine,
          n_runs: int, *, free=FREE_DEFAULT, roll: RollParams = RollParams(),
          h: float | None = None) -> Bound:
    """Cramer-Rao bound and the fit's covariance at ``subject``'s parameters (closed form).

    ``subject`` carries the remnant intensity; motor noise (a second source) is not covered
    (ValueError, see :func:`bound_error`). ``n_runs``: repetitions of the multisine period
    averaged (runs x whole periods per run: the information grows with each); ``h``: the
    simulation step (s), over which the remnant's white noise is held (:func:`remnant_psd`).
    """
    why = bound_error(subject)
    if why:
        raise ValueError(why)
    free = tuple(free)
    theta0 = np.array([getattr(subject.pilot if hasattr(subject.pilot, n)
                               else subject.controller, n) for n in free], float)
    w1, w2 = i_1.w, i_2.w
    T1, T2 = (remnant_to_signals(w, subject, stick, roll) for w in (w1, w2))
    var_y = np.concatenate([_noise_var(w, T['x_s'], subject, sine, n_runs, h)
                            for w, T, sine in ((w1, T1, i_1), (w2, T2, i_2))])

    def y(theta):
        sub = with_values(subject, dict(zip(free, theta)))
        return np.concatenate([responses(w1, sub, stick, roll).xs_i1,
                               responses(w2, sub, stick, roll).xs_i2])

    G = _jac(y, theta0) / np.sqrt(var_y)[:, None]
    F = 2 * np.real(G.conj().T @ G)
    cov_cr = np.linalg.inv(F)

    # noise of every response is a fixed multiple of that of y (one noise source)
    ratio = {tag: {n: T[n] / T['x_s'] for n in ('e', 'x_s', 'm_s')}
             for tag, T in (('1', T1), ('2', T2))}
    R1, R2 = response_sets(subject, stick, w1, w2, roll)
    base = np.concatenate(from_responses(w1, w2, R1, R2))
    n1 = len(w1)
    Jy = np.zeros((base.size, var_y.size), complex)
    for j in range(var_y.size):
        eps = 1e-7 * abs(R1['x_s'][j] if j < n1 else R2['x_s'][j - n1])
        P1 = {n: v.copy() for n, v in R1.items()}
        P2 = {n: v.copy() for n, v in R2.items()}
        P, rt, jj = (P1, ratio['1'], j) if j < n1 else (P2, ratio['2'], j - n1)
        for n in P:
            P[n][jj] += eps * rt[n][jj]
        Jy[:, j] = (np.concatenate(from_responses(w1, w2, P1, P2)) - base) / eps
    cov_df = (Jy * var_y[None, :]) @ Jy.conj().T             # circular: E[d d^H]
    df_var = np.real(np.diag(cov_df))

    def model(theta):  # what SPEC's J compares: the model as the estimator sees it
        sub = with_values(subject, dict(zip(free, theta)))
        return np.concatenate(model_df(sub, stick, w1, w2, roll=roll))

    Gm = _jac(model, theta0)
    Wd = 1.0 / df_var
    A = 2 * np.real(Gm.conj().T @ (Wd[:, None] * Gm))
    B = 2 * np.real(Gm.conj().T @ (Wd[:, None] * cov_df * Wd[None, :]) @ Gm)
    Ai = np.linalg.inv(A)
    cov_fit = Ai @ B @ Ai
    sd = np.sqrt(np.diag(cov_cr))
    return Bound(free, theta0, sd, np.sqrt(np.diag(cov_fit)), cov_cr / np.outer(sd, sd),
                 df_var)


def runs_needed(b: Bound, n_runs: int, target: float, confidence: float = 0.95) -> np.ndarray:
    """Runs for each parameter to land within ``target`` (relative) of the truth with
    probability ``confidence`` at the bound (sd scales as 1/sqrt(runs))."""
    from scipy.stats import norm
    z = norm.ppf(0.5 + confidence / 2)
    with np.errstate(divide='ignore'):
        rel = b.cr / np.abs(b.values)
    need = np.ceil(n_runs * (rel * z / target) ** 2)
    # a relative precision of a true value 0 is never reached: -1 says 'never'
    return np.where(np.isfinite(need), need, -1).astype(np.int64)


def p_within(b: Bound, target: float) -> np.ndarray:
    """Probability, at the bound, that each estimate lands within ``target`` (relative)."""
    from scipy.stats import norm
    return 2 * norm.cdf(target * np.abs(b.values) / b.cr) - 1


def design_text(b: Bound, n_runs: int, target: float = 0.15, periods: int = 1,
                what: str = 'the ML criterion reaches it') -> str:
    """The bound as an experiment-design table (``nms design``); ``b`` is the bound for
    ``n_runs`` runs of ``periods`` averaged multisine periods each (or a
    :class:`~nms_nodes.science.whittle.WhittleBound`, ``what`` saying whose it is), and the
    runs needed are runs of as many periods."""
    need = runs_needed(b, n_runs, target)
    each = f' of {periods} periods each' if periods > 1 else ''
    lines = [f'Cramer-Rao bound for {n_runs} runs{each} (the least sd any unbiased estimator '
             f'can have; {what}):',
             f'  {"param":8s} {"value":>9s} {"CR sd":>9s} {"sd %":>7s} '
             f'{f"P(within {100 * target:g} %)":>18s} {"runs for 95 %":>14s}']
    nw = max(8, *(len(n) for n in b.names))
    lines[-1] = lines[-1].replace(f'{"param":8s}', f'{"param":{nw}s}')
    for n, v, sd, p, k in zip(b.names, b.values, b.cr, p_within(b, target), need):
        if v == 0:  # no relative precision of a value that is zero
            lines.append(f'  {n:{nw}s} {v:9.4f} {sd:9.4f} {"n/a":>7s} {"n/a":>18s} '
                         f'{"n/a":>14s}')
            continue
        lines.append(f'  {n:{nw}s} {v:9.4f} {sd:9.4f} {100 * sd / abs(v):6.1f}% {p:18.2f} '
                     f'{k:14d}')
    if len(b.names) > 1:
        i, j = np.triu_indices(len(b.names), 1)
        big = int(np.argmax(b.corr[i, j] ** 2))
        lines.append(f'  strongest correlation: {b.names[i[big]]}-{b.names[j[big]]} '
                     f'{b.corr[i[big], j[big]]:+.3f}')
    return '\n'.join(lines)
