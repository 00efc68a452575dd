"""SPEC B6's learning model fitted to one session's trials (issue 24).

The model subject (:mod:`.subject`) plans each primary burst (amplitude A, duration D) with
an internal model of the limb whose one learned quantity is the actuator's gain g; the log
gain is ``ln g0 + x_fast + x_slow`` (Smith et al. 2006's two-rate model), and each trial's
error ``e`` (the log gain with which the internal model ends where the limb stopped, minus
the log gain believed) updates ``x <- a x + b e`` per state. Its amplitude grows with
practice (use-dependent vigor), ``A_n = A_final + (A_start - A_final) exp(-n / n_A)``, with
signal-dependent noise.

What a session shows of that, person or model subject alike:

1. **The burst.** Each trial's excitation (after the EMG pipeline of SPEC B2) over its
   primary movement is matched by the rectangular burst that, through the B2 envelope filter
   (5th-order Butterworth, 4 Hz), best explains it (least squares; :func:`equivalent_burst`).
2. **The belief and the error.** With the internal model's limb (SPEC B1's inertia, viscous
   and Coulomb friction), the gain that makes that burst end on the target is the gain the
   subject believed (``y_n``, observed up to its motor noise), and the gain that makes it
   end where the primary movement stopped is what it saw (``z_n``); ``e_n = z_n - y_n`` is its
   error signal (the subject's own, up to second-order terms: the motor noise moves both).
3. **The two-rate fit.** ``y_n = ln g0 + b_f F_n(a_f) + b_s F_n(a_s) + noise``, with
   ``F_n(a) = sum_k<n a^(n-1-k) e_k``: linear in ``(ln g0, b_f, b_s)`` for given retentions,
   so the retentions are profiled on a grid (no starting value from the subject) and the
   five parameters then refined together. The residual at trial n does not enter the
   regressors of trial n (they hold earlier errors only), so least squares is the maximum
   likelihood estimate under Gaussian motor noise, and the standard errors are the Fisher
   information's (``s^2 (J'J)^-1``, by the delta method for derived quantities).
4. **The vigor fit.** ``ln A_n = ln(A_final + (A_start - A_final) exp(-n / n_A)) + noise``
   (noise sd: the amplitude's coefficient of variation), likewise profiled over ``n_A``.

A parameter whose 95 % interval spans more than a factor ``max_ratio`` (for a retention:
its time constant ``-1 / ln a``'s) is flagged undetermined; so is the fast/slow split when a
one-state model explains the data as well (its AIC no worse). The intervals of the two-rate
parameters are profile-likelihood intervals; the vigor's are +- 1.96 Fisher standard
errors.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np
from scipy import optimize, signal

from nms_nodes.science.limb.params import ExcitationParams
from nms_nodes.science.limb.subject import coast, model_end_angle, SubjectParams

__all__ = ['burst_response', 'equivalent_burst', 'FitParams', 'fit_two_rate', 'fit_vigor',
           'LearningFit', 'log_gains', 'observable_truth', 'predicted_stop', 'rest_offset',
           'retention_regressor', 'step_response']


@dataclass(frozen=True)
class FitParams:
    """Constants of the learning-model fit [choice values, documented].

    retention_grid : retentions profiled for each state (fast below slow).
    max_ratio : a parameter (all are positive) whose 95 % interval spans more than this
        factor (upper over lower end; for a retention, its time constant's) is flagged
        undetermined: 3 is about a standard error of 28 % of the value.
    min_duration, max_duration : the equivalent burst's duration range (s).
    vigor_tau_grid : practice time constants (trials) profiled by the vigor fit.
    """

    retention_grid: tuple = tuple(float(a) for a in 1.0 - np.geomspace(0.95, 1e-4, 90))
    max_ratio: float = 3.0
    min_duration: float = 0.02
    max_duration: float = 1.5
    vigor_tau_grid: tuple = tuple(float(t) for t in np.geomspace(2.0, 2000.0, 40))


# -- 1. the equivalent burst --------------------------------------------------------------------

_STEP_CACHE: dict = {}


def step_response(params: ExcitationParams = ExcitationParams(), span_s: float = 4.0):
    """The B2 envelope filter's unit step response at the raw rate: (t (s), s(t))."""
    key = (params.order, params.cutoff_hz, params.raw_rate_hz, span_s)
    if key not in _STEP_CACHE:
        sos = signal.butter(params.order, params.cutoff_hz, fs=params.raw_rate_hz,
                            output='sos')
        n = int(span_s * params.raw_rate_hz)
        _STEP_CACHE[key] = (np.arange(n) / params.raw_rate_hz,
                            signal.sosfilt(sos, np.ones(n)))
    return _STEP_CACHE[key]


def _step_at(tau, params):
    ts, s = step_response(params)
    return np.interp(tau, ts, s, left=0.0, right=1.0)


def burst_response(t, onset, amplitude, duration,
                   params: ExcitationParams = ExcitationParams()) -> np.ndarray:
    """The excitation a rectangular burst gives at times ``t`` through the B2 filter."""
    t = np.asarray(t, float)
    return amplitude * (_step_at(t - onset, params) - _step_at(t - onset - duration, params))


def equivalent_burst(t, excitation, params: ExcitationParams = ExcitationParams(),
                     fit: FitParams = FitParams(), offset: float = 0.0) -> dict:
    """The rectangular burst (onset, amplitude, duration) whose response through the B2
    filter best matches ``excitation`` at ``t`` (least squares): a grid over onset and
    duration (the amplitude in closed form), then refined with the normalisation's clipping:
    the model is ``max(0, response + offset)``, ``offset`` (<= 0) being where the resting
    envelope sits below the threshold in excitation units (:func:`rest_offset`): without
    it, the clipped edges read as a burst 2 % shorter and 4-9 % weaker. ``rms``: the
    residual's; NaN values if the excitation holds no burst."""
    t = np.asarray(t, float)
    y = np.asarray(excitation, float)
    out = {'onset': math.nan, 'amplitude': math.nan, 'duration': math.nan, 'rms': math.nan}
    if t.size < 4 or not np.any(y > 0.0):
        return out
    dt = float(np.median(np.diff(t)))
    # the burst begins before the excitation peaks (and at most 0.3 s before the window)
    onsets = np.arange(t[0] - 0.3, t[int(np.argmax(y))] + dt, dt)
    durs = np.geomspace(fit.min_duration, fit.max_duration, 24)
    ts, s = step_response(params)
    tau = t[None, :] - onsets[:, None]
    best = (math.inf, 0.0, 0.0, 0.0)
    for d in durs:
        m = np.interp(tau, ts, s, left=0.0, right=1.0) \
            - np.interp(tau - d, ts, s, left=0.0, right=1.0)
        mm = np.einsum('ij,ij->i', m, m)
        my = m @ y
        amp = np.maximum(my, 0.0) / np.where(mm > 0, mm, 1.0)
        rss = y @ y - amp * my
        i = int(np.argmin(rss))
        if rss[i] < best[0]:
            best = (float(rss[i]), float(onsets[i]), float(amp[i]), float(d))
    _, t0, a0, d0 = best
    if not a0 > 0.0:
        return out

    def res(p):
        return np.maximum(burst_response(t, p[0], p[1], math.exp(p[2]), params) + offset,
                          0.0) - y
    lo = [t[0] - 1.0, 0.0, math.log(fit.min_duration)]
    hi = [t[-1], 2.0, math.log(fit.max_duration)]
    x0 = np.clip([t0, a0 - offset, math.log(d0)], np.add(lo, 1e-9), np.subtract(hi, 1e-9))
    r = optimize.least_squares(res, x0, bounds=(lo, hi), x_scale=[0.02, 0.05, 0.1])
    out.update(onset=float(r.x[0]), amplitude=float(r.x[1]), duration=math.exp(r.x[2]),
               rms=float(np.sqrt(np.mean(r.fun ** 2))))
    return out


def rest_offset(femg_rest: float, femg_mvc: float, thresh_factor: float = 1.35) -> float:
    """Where the resting envelope sits in excitation units (SPEC B2's normalisation, not
    clipped): ``(FEMG_REST - FEMG_THRESH) / (FEMG_MVC - FEMG_THRESH)``, about -0.006; a
    burst's excitation is its envelope above rest plus this."""
    thresh = thresh_factor * femg_rest
    return (femg_rest - thresh) / (femg_mvc - thresh)


# -- 2. the belief and the error ---------------------------------------------------------------

def _log_gain(amplitude, duration, theta, p: SubjectParams) -> float:
    """ln of the gain with which the internal model ends a burst at theta (NaN if none)."""
    if not (amplitude > 0 and duration > 0 and theta > 0 and math.isfinite(theta)):
        return math.nan
    lo = math.log(p.model_coulomb / amplitude)

    def f(lg):
        return float(model_end_angle(math.exp(lg), amplitude, duration, p)) - theta
    hi = lo + 1.0
    while f(hi) < 0.0:
        hi += 2.0
        if hi > lo + 40.0:
            return math.nan
    return float(optimize.brentq(f, lo + 1e-12, hi, xtol=1e-10))


def log_gains(amplitude, duration, target, stop=None, p: SubjectParams = SubjectParams()):
    """Per trial: (y, z) = ln of the gain that ends the burst on the target (the belief)
    and where the primary movement stopped (the outcome; None without ``stop``), NaN where
    undefined."""
    y = np.array([_log_gain(a, d, th, p) for a, d, th in zip(amplitude, duration, target)])
    if stop is None:
        return y, None
    z = np.array([_log_gain(a, d, th, p) for a, d, th in zip(amplitude, duration, stop)])
    return y, z


def predicted_stop(t, theta, burst_end: float, p: SubjectParams = SubjectParams()) -> float:
    """Where the subject predicts a coasting limb stops (SPEC B6's model subject): at the
    first frame after ``burst_end`` with a speed (frame differences) below
    ``p.correction_fraction`` of the movement's peak, the frame's angle plus the internal
    model's coast from that speed; NaN if there is none."""
    t = np.asarray(t, float)
    th = np.asarray(theta, float)
    if t.size < 3:
        return math.nan
    w = np.diff(th) / np.diff(t)
    tw, thw = t[1:], th[1:]
    peak = np.maximum.accumulate(np.where(tw >= burst_end - 0.5, w, 0.0))
    sel = np.nonzero((tw > burst_end) & (w > 0.0) & (w < p.correction_fraction * peak))[0]
    if not sel.size:
        return math.nan
    j = int(sel[0])
    return float(thw[j] + coast(w[j], p))


# -- 3. the two-rate fit ----------------------------------------------------------------------

def retention_regressor(e, a: float) -> np.ndarray:
    """F_n = sum_k<n a^(n-1-k) e_k (F_0 = 0); a missing error (NaN) adds nothing."""
    e = np.nan_to_num(np.asarray(e, float))
    f = signal.lfilter([0.0, 1.0], [1.0, -a], e)
    return f


def _predict(e, lg0, af, bf, as_, bs) -> np.ndarray:
    """The two-rate model's belief (ln gain) per trial, driven by the errors ``e``."""
    return lg0 + bf * retention_regressor(e, af) + bs * retention_regressor(e, as_)


@dataclass
class LearningFit:
    """A fitted two-rate model: estimates, their Fisher-information standard errors and
    profile-likelihood 95 % intervals, flags, the fitted curve."""

    values: dict
    se: dict
    interval: dict
    undetermined: dict
    sigma: float
    n: int
    yhat: np.ndarray
    aic: float
    aic_one_state: float

    def as_dict(self) -> dict:
        return {'values': self.values, 'se': self.se, 'interval_95': self.interval,
                'undetermined': self.undetermined, 'motor_noise_log_gain_sd': self.sigma,
                'trials_used': self.n, 'aic': self.aic, 'aic_one_state': self.aic_one_state}


def _aic(rss, n, k):
    return n * math.log(max(rss, 1e-300) / n) + 2 * k


#: chi-square(1) 95 % point: a profile-likelihood interval's threshold
_CHI2_95 = 3.841458820694124


def _crossings(x, prof, thr, best: float):
    """The interval of ``x`` (increasing) where the profile ``prof`` <= ``thr``, the ends
    interpolated between grid points (an end at the grid's edge stays there); if no grid
    point is inside (an interval narrower than the grid), the grid points either side of
    the estimate ``best``."""
    inside = np.nonzero(prof <= thr)[0]
    if not inside.size:
        k = int(np.clip(np.searchsorted(x, best), 1, len(x) - 1))
        return float(x[k - 1]), float(x[k])
    i, j = int(inside[0]), int(inside[-1])

    def cross(k0, k1):  # from inside k0 to outside k1
        f = (thr - prof[k0]) / (prof[k1] - prof[k0])
        return float(x[k0] + f * (x[k1] - x[k0]))
    lo = x[0] if i == 0 else cross(i, i - 1)
    hi = x[-1] if j == len(x) - 1 else cross(j, j + 1)
    return float(lo), float(hi)


def fit_two_rate(y, e, fit: FitParams = FitParams()) -> LearningFit:
    """The two-rate model's maximum-likelihood fit to beliefs ``y`` (ln gain per trial, NaN
    where not observed) driven by errors ``e`` (see the module docstring).

    The model is linear in (ln g0, b_f, b_s) for given retentions: every pair of the grid
    (fast below slow) is solved exactly, the best refined with all five free. Each
    parameter's 95 % interval is its profile likelihood's (Gaussian noise: n ln(RSS/RSS_min)
    <= 3.84): a retention's over the grid, a rate's and the gain's exactly (its RSS is
    quadratic in it for each pair)."""
    y = np.asarray(y, float)
    e = np.asarray(e, float)
    ok = np.isfinite(y)
    n = int(ok.sum())
    if n < 12:
        raise ValueError(f'two-rate fit: {n} trials with a belief, need at least 12')
    grid = np.asarray(fit.retention_grid)
    m = len(grid)
    regs = np.array([retention_regressor(e, a)[ok] for a in grid])
    yo = y[ok]
    one = np.ones(n)
    # every pair at once from the normal equations: X = [1, F(a_i), F(a_j)]
    gram = regs @ regs.T
    ssum = regs.sum(axis=1)
    ry = regs @ yo
    XtX = np.empty((m, m, 3, 3))
    XtX[:, :, 0, 0] = n
    XtX[:, :, 0, 1] = XtX[:, :, 1, 0] = ssum[:, None]
    XtX[:, :, 0, 2] = XtX[:, :, 2, 0] = ssum[None, :]
    XtX[:, :, 1, 1] = np.diag(gram)[:, None]
    XtX[:, :, 2, 2] = np.diag(gram)[None, :]
    XtX[:, :, 1, 2] = XtX[:, :, 2, 1] = gram
    Xty = np.stack(np.broadcast_arrays(yo.sum(), ry[:, None], ry[None, :]), axis=-1)
    upper = np.triu(np.ones((m, m), bool), 1)   # [fast, slow], fast below slow
    det = np.linalg.det(XtX)
    usable = upper & (np.abs(det) > 1e-12 * np.abs(XtX).max() ** 3)
    V = np.zeros_like(XtX)
    V[usable] = np.linalg.inv(XtX[usable])
    coef = np.einsum('ijkl,ijl->ijk', V, Xty)
    vdiag = np.diagonal(V, axis1=2, axis2=3)
    rss = np.where(usable, yo @ yo - np.einsum('ijk,ijk->ij', coef, Xty), np.inf)
    rss = np.maximum(rss, 0.0)
    # one state: X = [1, F(a_i)]
    det1 = n * np.diag(gram) - ssum ** 2
    b1 = (n * ry - ssum * yo.sum()) / np.where(det1 > 0, det1, np.inf)
    c1 = (yo.sum() - b1 * ssum) / n
    rss1 = np.sum((yo[None, :] - c1[:, None] - b1[:, None] * regs) ** 2, axis=1)
    valid = np.isfinite(rss) & (coef[:, :, 1] >= 0) & (coef[:, :, 2] >= 0)
    boundary = not valid.any()
    if boundary:
        # every pair's least squares wants a negative rate: the constrained optimum has a
        # rate at 0, i.e. is a one-state fit (or no learning at all); refined from there
        one_ok = np.isfinite(rss1) & (b1 >= 0)
        i1 = int(np.argmin(np.where(one_ok, rss1, np.inf))) if one_ok.any() else m - 1
        i0, j0 = 0, i1
        c0 = ([c1[i1], 0.0, b1[i1]] if one_ok.any() else [float(np.mean(yo)), 0.0, 0.0])
    else:
        ij = np.unravel_index(np.argmin(np.where(valid, rss, np.inf)), rss.shape)
        i0, j0 = int(ij[0]), int(ij[1])
        c0 = coef[i0, j0]

    def unpack(p):
        return p[0], 1.0 / (1.0 + math.exp(-p[1])), p[2], 1.0 / (1.0 + math.exp(-p[3])), p[4]

    def res(p):
        return _predict(e, *unpack(p))[ok] - yo

    def logit(a):
        return math.log(a / (1.0 - a))
    x0 = [c0[0], logit(grid[i0]), max(c0[1], 1e-6), logit(grid[j0]), max(c0[2], 1e-6)]
    r = optimize.least_squares(res, x0, bounds=([-np.inf, -12, 0, -12, 0],
                                                [np.inf, 12, 5, 12, 5]))
    lg0, af, bf, as_, bs = unpack(r.x)
    if af > as_:  # the labels: the fast state forgets faster
        af, bf, as_, bs = as_, bs, af, bf
    rss_min = min(float(np.sum(r.fun ** 2)), float(rss[valid].min()) if not boundary
                  else math.inf)
    s2 = rss_min / max(n - 5, 1)
    # Fisher information of (ln g0, a_f, b_f, a_s, b_s) at the estimate
    h = 1e-6
    da_f = (retention_regressor(e, af + h) - retention_regressor(e, af - h))[ok] / (2 * h)
    da_s = (retention_regressor(e, min(as_ + h, 1 - 1e-12))
            - retention_regressor(e, as_ - h))[ok] / (2 * h)
    J = np.column_stack([one, bf * da_f, retention_regressor(e, af)[ok], bs * da_s,
                         retention_regressor(e, as_)[ok]])
    sd = np.sqrt(np.maximum(np.diag(np.linalg.pinv(J.T @ J / s2)), 0.0))
    values = {'gain_prior': math.exp(lg0), 'a_fast': af, 'b_fast': bf, 'a_slow': as_,
              'b_slow': bs}
    se = {'gain_prior': math.exp(lg0) * sd[0], 'a_fast': sd[1], 'b_fast': sd[2],
          'a_slow': sd[3], 'b_slow': sd[4]}
    # profile likelihood intervals
    thr = rss_min * math.exp(_CHI2_95 / n)
    prof = np.where(valid, rss, np.inf)
    interval = {'a_fast': _crossings(grid, prof.min(axis=1), thr, af),
                'a_slow': _crossings(grid, prof.min(axis=0), thr, as_)}
    for k, name in enumerate(('ln_gain_prior', 'b_fast', 'b_slow')):
        inside = prof <= thr
        # RSS(beta) = RSS_pair + (beta - beta_pair)^2 / V_kk for each pair
        half = np.sqrt(np.maximum(thr - prof[inside], 0.0) * vdiag[:, :, k][inside])
        c = coef[:, :, k][inside]
        est = (lg0, bf, bs)[k]
        lo = min(float(np.min(c - half)), est) if c.size else est
        hi = max(float(np.max(c + half)), est) if c.size else est
        if name == 'ln_gain_prior':
            interval['gain_prior'] = (math.exp(lo), math.exp(hi))
        else:
            interval[name] = (max(lo, 0.0), hi)
    if boundary:  # no pair inside the constraints to profile over: the whole grid, and
        # Fisher intervals for the gain and the rates
        interval['a_fast'] = interval['a_slow'] = (float(grid[0]), float(grid[-1]))
        interval['gain_prior'] = (math.exp(lg0 - 1.96 * sd[0]), math.exp(lg0 + 1.96 * sd[0]))
        for name, est, k in (('b_fast', bf, 2), ('b_slow', bs, 4)):
            interval[name] = (max(est - 1.96 * sd[k], 0.0), est + 1.96 * sd[k])
    for state in ('fast', 'slow'):  # retention time constants (trials): -1 / ln a
        a = values[f'a_{state}']
        tau = -1.0 / math.log(a)
        values[f'tau_{state}'] = tau
        se[f'tau_{state}'] = se[f'a_{state}'] * tau ** 2 / a
        lo, hi = interval[f'a_{state}']
        interval[f'tau_{state}'] = (-1.0 / math.log(lo), -1.0 / math.log(hi))
    aic2 = _aic(rss_min, n, 6)
    aic1 = _aic(float(rss1.min()), n, 4)
    und: dict[str, str] = {}
    for key in ('gain_prior', 'b_fast', 'b_slow', 'tau_fast', 'tau_slow'):
        lo, hi = interval[key]
        edge = key.startswith('tau') and (interval[f'a_{key[4:]}'][0] <= grid[0] or
                                          interval[f'a_{key[4:]}'][1] >= grid[-1])
        if not (lo > 0 and hi / lo <= fit.max_ratio) or edge:
            und[key] = (f'95 % interval {lo:.3g} to {hi:.3g}'
                        + (', at the edge of the grid' if edge else ''))
    if boundary:
        und['learning'] = ('every retention pair fits best with a negative learning rate: '
                           'the estimate has a rate at its bound 0 (less learning than the '
                           'noise shows)')
    if aic2 >= aic1:
        und['two_states'] = (f'a one-state model fits as well (AIC {aic1:.1f} against '
                             f'{aic2:.1f}): the fast/slow split is not determined')
    yhat = _predict(e, lg0, af, bf, as_, bs)
    return LearningFit(values, se, interval, und, math.sqrt(s2), n, yhat, aic2, aic1)


# -- 4. the vigor fit -------------------------------------------------------------------------

def fit_vigor(practice, amplitude, fit: FitParams = FitParams()) -> dict:
    """``ln A = ln(A_final + (A_start - A_final) exp(-n / n_A))`` fitted to the equivalent
    bursts' amplitudes: values, standard errors (Fisher information), amplitude noise (cv)."""
    n = np.asarray(practice, float)
    a = np.asarray(amplitude, float)
    ok = np.isfinite(a) & (a > 0)
    n, la = n[ok], np.log(a[ok])
    if n.size < 8:
        raise ValueError(f'vigor fit: {n.size} trials with a burst, need at least 8')

    def model(p):
        return np.log(np.maximum(p[1] + (p[0] - p[1]) * np.exp(-n / p[2]), 1e-9))
    best: tuple = (math.inf, None)
    for tau in fit.vigor_tau_grid:
        x = np.exp(-n / tau)
        X = np.column_stack([1.0 - x, x])  # A_final, A_start (in natural units, a start)
        c, *_ = np.linalg.lstsq(X, a[ok], rcond=None)
        if np.all(c > 0):
            rss = float(np.sum((la - model([c[1], c[0], tau])) ** 2))
            if rss < best[0]:
                best = (rss, [c[1], c[0], tau])
    if best[1] is None:
        raise ValueError('vigor fit: no positive start and final amplitude')
    r = optimize.least_squares(lambda p: model(p) - la, best[1],
                               bounds=([1e-4, 1e-4, 0.5], [2.0, 2.0, 1e5]))
    rss = float(np.sum(r.fun ** 2))
    s2 = rss / max(n.size - 3, 1)
    cov = np.linalg.pinv(r.jac.T @ r.jac / s2)
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    names = ('amp_start', 'amp_final', 'amp_trials')
    values = dict(zip(names, map(float, r.x)))
    se = dict(zip(names, map(float, sd)))
    values['amp_cv'] = math.sqrt(s2)
    se['amp_cv'] = math.sqrt(s2) / math.sqrt(2.0 * max(n.size - 3, 1))
    und = {}
    for k in names:
        lo, hi = values[k] - 1.96 * se[k], values[k] + 1.96 * se[k]
        if not (lo > 0 and hi / lo <= fit.max_ratio):
            und[k] = f'95 % interval {lo:.3g} to {hi:.3g} (+- 1.96 s.e.)'
    return {'values': values, 'se': se, 'undetermined': und, 'trials_used': int(n.size),
            'fitted': np.exp(model(r.x))}


# -- a model subject's parameters as a session shows them --------------------------------------

def observable_truth(p: SubjectParams, femg_rest: float, femg_mvc: float,
                     thresh_factor: float = 1.35) -> dict:
    """A model subject's learning parameters in the units its session shows them.

    Above the threshold, the excitation after SPEC B2's calibration is ``c u + d`` of the
    subject's own ``u``: the envelope of Gaussian EMG of sd ``baseline + gain u`` is
    ``sqrt(2/pi)`` times that sd, so ``c = sqrt(2/pi) emg_gain_v / (FEMG_MVC -
    FEMG_THRESH)`` (about 0.85: FEMG_MVC is the largest envelope sample, not the mean) and d
    is :func:`rest_offset`, which the burst fit models. A burst of amplitude A is seen as
    ``c A``, and the gain the subject believes (torque per unit of its own excitation) as
    ``gain / c`` per unit of recorded excitation. Retentions and rates are unitless."""
    c = math.sqrt(2.0 / math.pi) * p.emg_gain_v / (femg_mvc - thresh_factor * femg_rest)
    return {'excitation_scale': c,
            'excitation_offset': rest_offset(femg_rest, femg_mvc, thresh_factor),
            'gain_prior': p.gain_prior / c,
            'a_fast': p.a_fast, 'b_fast': p.b_fast, 'a_slow': p.a_slow, 'b_slow': p.b_slow,
            'tau_fast': -1.0 / math.log(p.a_fast), 'tau_slow': -1.0 / math.log(p.a_slow),
            'amp_start': c * p.amp_start, 'amp_final': c * p.amp_final,
            'amp_trials': p.amp_trials, 'amp_cv': p.amp_cv}
