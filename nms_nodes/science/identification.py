"""Roll-tracking identification (SPEC A6, analysis step 3): weighted Gauss-Newton fit.

Minimises SPEC A6's criterion
    J = sum_j |He^ - He~|^2 / var He^ + |Hx^ - Hx~|^2 / var Hx^   (both frequency sets)
over the free parameters (default K_p, dt_p, K_n, tau_nI, K_f), the others fixed. The model
H~ is either the closed form itself or -- ``bias_correction`` (default) -- the closed form
passed through the same two-input interpolation as the data, so the estimator's known
interpolation bias does not leak into the parameters. Standard deviations and correlations
come from the Fisher information (J^T J of the whitened residuals) at the optimum.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import least_squares

from nms_nodes.errors import IdentificationError
from nms_nodes.science.closed_form import H_e_H_x, responses
from nms_nodes.science.describing import (DescribingFunctions, from_responses,
                                          StickResponses)
from nms_nodes.science.params import (RollParams, SOFTWARE, StickParams, Subject,
                                      UNSTABLE_COLUMNS)
from nms_nodes.science.stability import closed_loop, Stability

__all__ = ['bounds', 'check_free', 'covariance', 'Fit', 'fit', 'fit_responses', 'fit_warnings',
           'FITTABLE', 'FREE_DEFAULT', 'model_df', 'N_LHS', 'population_means', 'response_sets',
           'SAME_J', 'SAME_VALUE', 'START', 'start_points', 'START_SEED', 'START_SPREAD',
           'with_values']

FREE_DEFAULT = ('K_p', 'dt_p', 'K_n', 'tau_nI', 'K_f')
FITTABLE = ('K_p', 'tau_pL', 'tau_pI', 'dt_p', 'K_n', 'tau_nL', 'tau_nI', 'dt_n', 'K_f',
            'tau_fL', 'tau_fI')


def population_means() -> dict[str, float]:
    """Mean of each software parameter over the seven stable columns of SPEC A4's table."""
    cols = [v for k, v in SOFTWARE.items() if k not in UNSTABLE_COLUMNS]
    return {n: float(np.mean([c[n] for c in cols])) for n in FITTABLE}


#: Where the fit starts: the population means of SPEC A4 (no one subject's values); a mean
#: of zero (tau_pL, tau_pI: not reported, zero in the table) starts at 0.1 s, since the
#: search runs in log space.
START = {n: (m if m > 0 else 0.1) for n, m in population_means().items()}
#: Multi-start around START: a Latin hypercube of this many points in log space, each
#: parameter within a factor START_SPREAD either way (fixed seed: the same starts each time).
N_LHS, START_SPREAD, START_SEED = 8, 3.0, 20240611
#: A start reached the best minimum when its J is within SAME_J (1 + J_best) of the best
#: and each of its values within SAME_VALUE (relative) of the best one's.
SAME_J, SAME_VALUE = 1e-6, 1e-3


def with_values(subject: Subject, values: dict) -> Subject:
    """A copy of ``subject`` with software parameters replaced."""
    ctrl_keys = {k: v for k, v in values.items() if hasattr(subject.controller, k)}
    pil_keys = {k: v for k, v in values.items() if hasattr(subject.pilot, k)}
    return replace(subject, controller=replace(subject.controller, **ctrl_keys),
                   pilot=replace(subject.pilot, **pil_keys))


def model_df(subject: Subject, stick: StickParams, w1, w2, *, bias_correction=True,
             roll: RollParams = RollParams()):
    """Model (H_e1, H_x1, H_e2, H_x2) at the excited frequencies, optionally 'as estimated'."""
    if not bias_correction:
        he1, hx1 = H_e_H_x(w1, subject.arm, subject.controller, subject.pilot, stick)
        he2, hx2 = H_e_H_x(w2, subject.arm, subject.controller, subject.pilot, stick)
        return he1, hx1, he2, hx2
    return from_responses(w1, w2, *response_sets(subject, stick, w1, w2, roll))


def response_sets(subject: Subject, stick: StickParams, w1, w2,
                  roll: RollParams = RollParams()) -> tuple[dict, dict]:
    """Closed-form responses of e, x_s, m_s to i_1 at w1 and to i_2 at w2, in the form
    :func:`~nms_nodes.science.describing.from_responses` takes."""
    r1, r2 = responses(w1, subject, stick, roll), responses(w2, subject, stick, roll)
    return ({'e': r1.e_i1, 'x_s': r1.xs_i1, 'm_s': r1.ms_i1},
            {'e': r2.e_i2, 'x_s': r2.xs_i2, 'm_s': r2.ms_i2})


@dataclass(frozen=True)
class Fit:
    """Fitted parameters with their uncertainty and the criterion."""

    names: tuple[str, ...]
    values: np.ndarray
    sd: np.ndarray
    corr: np.ndarray
    J: float
    n_residuals: int
    iterations: int
    converged: bool
    message: str
    subject: Subject
    stability: Stability
    model: tuple  # (H_e1, H_x1, H_e2, H_x2) at the optimum, as compared with the data
    starts: tuple = ()  # (start values, end values, J, reached the best minimum) per start
    unstable_ends: int = 0  # starts that ended where the closed loop is unstable (set aside)

    @property
    def n_best(self) -> int:
        """How many starts reached the best minimum."""
        return sum(1 for s in self.starts if s[3])


def bounds(name: str) -> tuple[float, float]:
    """Search box of a free parameter (natural units)."""
    return (0.01 if name == 'dt_p' else 1e-3,
            2.0 if name.startswith(('tau', 'dt')) else 100.0)


def fit_warnings(fit: 'Fit', corr_limit: float = 0.99, rel_sd_limit: float = 0.5) -> list:
    """What a user must know before trusting the values: a parameter on its search bound,
    pairs the data cannot separate (|correlation| > corr_limit), and parameters whose sd is
    more than ``rel_sd_limit`` of their value. The values are still the minimum of J; these
    say which of them the data do not determine."""
    out = []
    for i, n in enumerate(fit.names):
        lo, hi = bounds(n)
        v = fit.values[i]
        if v <= lo * 1.01 or v >= hi / 1.01:
            out.append(f'{n} = {v:.4g} is at its search bound [{lo:g}, {hi:g}]: the data '
                       f'do not determine it')
    for i in range(len(fit.names)):
        for j in range(i + 1, len(fit.names)):
            c = fit.corr[i, j]
            if abs(c) > corr_limit:
                out.append(f'{fit.names[i]} and {fit.names[j]} are nearly interchangeable in '
                           f'these data (correlation {c:+.3f}): trust their combination more '
                           f'than either')
    for i, n in enumerate(fit.names):
        if fit.sd[i] > rel_sd_limit * abs(fit.values[i]):
            out.append(f'{n}: sd is {100 * fit.sd[i] / abs(fit.values[i]):.0f} % of the '
                       f'value: not identified at this noise level (more runs help)')
    return out


def _weights(var: np.ndarray, what: str) -> np.ndarray:
    if not np.all(np.isfinite(var)) or np.any(var <= 0):
        raise IdentificationError(f'{what} have no usable variance (need several runs or '
                                  f'remnant noise)')
    return 1.0 / np.sqrt(var / 2.0)  # real and imaginary parts each carry var/2


def check_free(free) -> tuple:
    """The free parameters as a tuple; IdentificationError naming any that is not fittable."""
    free = tuple(free)
    bad = [n for n in free if n not in FITTABLE]
    if bad or not free:
        raise IdentificationError(f'cannot fit {bad or "nothing"}; fittable: '
                                  f'{", ".join(FITTABLE)}')
    twice = sorted({n for n in free if free.count(n) > 1})
    if twice:
        raise IdentificationError(f'free parameters given twice: {", ".join(twice)}')
    return free


def start_points(free, start: dict | None = None) -> np.ndarray:
    """The fit's starts (n, len(free)) in natural units: the centre (START, or ``start``
    where given) and a Latin hypercube of N_LHS points around it (log space, within a
    factor START_SPREAD of the centre each way), inside the search box."""
    from scipy.stats import qmc
    c = {**START, **(start or {})}
    x0 = np.log([c[n] for n in free])
    u = qmc.LatinHypercube(d=len(free), rng=START_SEED).random(N_LHS)
    xs = np.vstack([x0, x0 + np.log(START_SPREAD) * (2.0 * u - 1.0)])
    lo, hi = (np.log(b) for b in zip(*(bounds(n) for n in free)))
    return np.exp(np.clip(xs, lo + 1e-9, hi - 1e-9))


def covariance(fisher: np.ndarray, scale=None) -> tuple:
    """(covariance, sd, correlation) from a Fisher information (``scale``: the parameters,
    when the information is in their logarithms); IdentificationError where it is
    singular."""
    try:
        cov = np.linalg.inv(fisher)
    except np.linalg.LinAlgError:
        raise IdentificationError('parameters are not identifiable from these data '
                                  '(singular Fisher information)') from None
    if scale is not None:
        cov = cov * np.outer(scale, scale)
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    with np.errstate(invalid='ignore', divide='ignore'):
        corr = cov / np.outer(sd, sd)
    return cov, sd, corr


def _minimise(data, wts, model, parts, free, start, max_nfev, subject, stick, roll) -> Fit:
    """Multi-start trust-region Gauss-Newton of ``model(theta)`` against complex ``data``,
    each weighted by ``wts`` (parameters in log space); sd and correlations from the Fisher
    information at the optimum. Fit.model is the model at the optimum in ``parts`` pieces."""
    def resid(x):
        d = (data - model(np.exp(x))) * wts
        return np.concatenate([d.real, d.imag])

    lo, hi = (np.log(b) for b in zip(*(bounds(n) for n in free)))
    # Multi-start: the criterion has local minima (a gain traded against a delay), and no
    # start may depend on the subject (see start_points)
    starts = start_points(free, start)
    sols = []
    for x0 in starts:
        try:
            sols.append(least_squares(resid, np.log(x0), bounds=(lo, hi), x_scale='jac',
                                      max_nfev=max_nfev, method='trf'))
        except ValueError:  # residuals not finite at this start: the others may do
            sols.append(None)
    done = [s for s in sols if s is not None and np.isfinite(s.cost)]
    if not done:
        raise IdentificationError('fit failed: the model is not finite at any start')
    # The data are responses of a loop that ran stable for minutes: an end whose closed
    # loop is unstable cannot have made them (its frequency responses describe no steady
    # state), however low its J. Seen: a lower ML minimum at K_f = 59, dt_p = 0.42.
    def stable(s):
        return closed_loop(with_values(subject, dict(zip(free, np.exp(s.x)))), stick,
                           roll).stable
    ok = [s for s in done if stable(s)]
    sol = min(ok or done, key=lambda s: s.cost)
    unstable_ends = len(done) - len(ok)
    theta = np.exp(sol.x)

    def same(s):
        return (s is not None and s.cost - sol.cost <= SAME_J * (1.0 + sol.cost)
                and bool(np.all(np.abs(np.exp(s.x) / theta - 1.0) <= SAME_VALUE)))
    runs = tuple((tuple(map(float, x0)), None if s is None else tuple(map(float, np.exp(s.x))),
                  None if s is None else float(s.cost), bool(same(s)))
                 for x0, s in zip(starts, sols))
    # Fisher information in the natural parameters: d r / d theta = (d r / d x) / theta
    Jac = sol.jac / theta[None, :]
    _, sd, corr = covariance(Jac.T @ Jac)
    subj = with_values(subject, dict(zip(free, theta)))
    J = float(np.sum(sol.fun ** 2) / 2.0)  # |.|^2 / var, both parts
    return Fit(free, theta, sd, corr, J, sol.fun.size, int(sol.nfev), bool(sol.success),
               str(sol.message), subj, closed_loop(subj, stick, roll),
               tuple(np.split(model(theta), parts)), runs, unstable_ends)


def fit(df: DescribingFunctions, subject: Subject, stick: StickParams, *,
        free=FREE_DEFAULT, start: dict | None = None, bias_correction: bool = True,
        roll: RollParams = RollParams(), max_nfev: int = 400) -> Fit:
    """Weighted Gauss-Newton (trust-region, scipy.optimize.least_squares) fit of SPEC A2-A4
    minimising SPEC A6's J over the describing functions.

    ``subject`` supplies the fixed parameters (hardware and the non-free software values).
    Parameters are searched in log space (all are positive), bounded to a physical box.
    """
    free = check_free(free)
    wts = _weights(np.concatenate([df.var_e1, df.var_x1, df.var_e2, df.var_x2]),
                   'describing functions')
    data = np.concatenate([df.H_e1, df.H_x1, df.H_e2, df.H_x2])

    def model(theta):
        subj = with_values(subject, dict(zip(free, theta)))
        return np.concatenate(model_df(subj, stick, df.w1, df.w2,
                                       bias_correction=bias_correction, roll=roll))

    return _minimise(data, wts, model, 4, free, start, max_nfev, subject, stick, roll)


def fit_responses(sr: StickResponses, subject: Subject, stick: StickParams, *,
                  free=FREE_DEFAULT, start: dict | None = None,
                  roll: RollParams = RollParams(), max_nfev: int = 400) -> Fit:
    """Maximum-likelihood fit (criterion ``ml``): the closed-loop model's x_s responses to
    i_1 and i_2 against the measured ones, each weighted by its variance,

        J_ml = sum_j |y1^ - y1~|^2 / var y1^ + |y2^ - y2~|^2 / var y2^.

    These 30 numbers carry all the information (:class:`StickResponses`) and their errors
    are independent, so J_ml is the likelihood and the estimator reaches the Cramer-Rao
    bound (:mod:`nms_nodes.science.cramer_rao`); SPEC A6's J weighs 60 correlated
    describing-function estimates as if independent and does not. Fit.model holds
    (y1~, y2~).
    """
    free = check_free(free)
    wts = _weights(np.concatenate([sr.var1, sr.var2]), 'stick responses')
    data = np.concatenate([sr.y1, sr.y2])

    def model(theta):
        subj = with_values(subject, dict(zip(free, theta)))
        return np.concatenate([responses(sr.w1, subj, stick, roll).xs_i1,
                               responses(sr.w2, subj, stick, roll).xs_i2])

    return _minimise(data, wts, model, 2, free, start, max_nfev, subject, stick, roll)
