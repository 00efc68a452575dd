"""Old against new ``hardware_id.identify``: the speed-up must not change the estimates.

Simulates ``--reps`` recordings per subject (SPEC A2 subjects 1-4 and ``unlike``; q_e from
the simulated EMG, cardiac cross-feed and isometric calibration, as in a session), the
offset forces and both signals of SPEC A5 in turn, and identifies each with the package's
:func:`~nms_nodes.science.hardware_id.identify` and with the estimator as it was before
(2026-12-16: the covariance recursion step by step, ``innovations(method='recursive')``,
and the optimiser below, copied for this comparison only). Prints per parameter the
largest change of an accepted estimate in units of its Cramer-Rao sd, in the estimator's
coordinates (log tau_q; acceptance: below 0.05), the change of -log L, and the CPU time
per recording of each. Where a change is 0.05 sd or more, the old estimator is run again
with its filter's tolerance at 1e-12 instead of 1e-10 (equally exact: the rounding
control); an estimate that moves by 0.05 sd under that control is set by rounding, not by
the data. That happens where the fit runs onto a flat ridge of the likelihood, tau_q
beyond the window (q_c an integrator over it) or below one sample, K_q with it: the
verdict takes K_q and tau_q where the old tau_q lies between one sample and the window's
length, and the four hardware parameters everywhere. ``--old-cache FILE`` keeps the old
estimates (the slow part) between runs.

Usage: python bench/hardware_id_speed.py [--reps 20] [--jobs 2] [--old-cache FILE]
"""

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')   # small matrices: threads only cost

import argparse  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
import functools  # noqa: E402
from pathlib import Path  # noqa: E402
import pickle  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

import hardware_id_mc as mc  # noqa: E402
from nms_nodes.errors import IdentificationError  # noqa: E402
from nms_nodes.science import hardware_id as hi  # noqa: E402
from nms_nodes.science import perturbation as pt  # noqa: E402
from nms_nodes.science.hardware_id import (Config, discretize, Estimate,  # noqa: E402
                                           HARDWARE_FIRST, LOG_PARAMS, neg_log_likelihood,
                                           scoring, START, Window)

SUBJECTS = ('1', '2', '3', '4', 'unlike')
#: The old filter: the covariance recursion until it is stationary to 1e-10 (verbatim).
innovations = functools.partial(hi.innovations, method='recursive')
#: The rounding control: the old estimator with the recursion run to 1e-12 (as exact).
CONTROL_TOL = 1e-12


# --- the estimator before the speed-up (nms_nodes/science/hardware_id.py of 2026-12-16) --

class _OldProblem:
    """Likelihood of one window as a function of the free parameters (batched), in the
    optimiser's coordinates: the natural values, but log tau_q (:data:`LOG_PARAMS`)."""

    def __init__(self, win: Window, cfg: Config, free: tuple, base: dict):
        self.win, self.cfg, self.free = win, cfg, tuple(free)
        self.base = dict(base)
        self.log = np.array([n in LOG_PARAMS for n in self.free])
        self.scale = np.array([1.0 if lg else (abs(cfg.start.get(n, 1.0)) or 1.0)
                               for n, lg in zip(self.free, self.log)])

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

    def evaluate(self, theta, derivatives: bool):
        """(nll, e, S, de (p, N), dS (p, N)); nll = inf for an impossible model (unstable:
        e.g. I_a, B_m or tau_q <= 0). Central differences, one-sided next to that edge."""
        th = np.asarray(theta, float)
        steps = self.cfg.rel_step * self.scale
        if not derivatives:
            e, S = self._run([th])
            if e is None:
                return np.inf, None, None, None, None
            return float(neg_log_likelihood(e[0], S[0])), e[0], S[0], None, None
        thetas = [th]
        for i, s in enumerate(steps):
            for sg in (1.0, -1.0):
                t = th.copy()
                t[i] += sg * s
                thetas.append(t)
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


def _old_lm(prob: _OldProblem, th, cfg: Config, max_iter: int):
    """Levenberg-Marquardt on Fisher scoring from th: (th, nll, e, S, de, dS, it, ok)."""
    nll, e, S, de, dS = prob.evaluate(th, True)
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


def old_identify(win: Window, cfg: Config = Config()) -> Estimate:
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
    prob = _OldProblem(win, cfg, free, dict(START, **cfg.fixed))
    th0 = np.array([cfg.start[n] for n in free], float)
    if np.any(th0[prob.log] <= 0):
        raise IdentificationError(f'the start {dict(zip(free, th0))} gives no likelihood '
                                  f'(tau_q must be > 0)')
    starts = [prob.coords(th0)]
    grid = {k: v for k, v in cfg.grid.items() if k in free}
    if grid and cfg.n_starts > 1:
        keys = list(grid)
        combos = np.array(np.meshgrid(*grid.values())).reshape(len(keys), -1).T
        pts = [prob.coords([dict(zip(keys, c)).get(n, t) for n, t in zip(free, th0)])
               for c in combos]
        e, S = prob._run(pts)
        if e is not None:
            order = np.argsort(neg_log_likelihood(e, S))
            starts += [pts[i] for i in order[:cfg.n_starts - 1]]
    hw = tuple(n for n in free if n in HARDWARE_FIRST)
    runs = []
    for st in starts:
        if cfg.hardware_first and 0 < len(hw) < len(free):
            # the hardware alone first, the EMG path held at the start's: from a far start
            # the full fit can run off along K_q, tau_q with B_m and K_pec off (a local
            # maximum of the likelihood)
            sub = _OldProblem(win, cfg, hw, {**prob.base, **dict(zip(free, prob.natural(st)))})
            r = _old_lm(sub, np.array([st[free.index(n)] for n in hw]), cfg, cfg.hardware_iter)
            if np.isfinite(r[1]):
                st = st.copy()
                for n, v in zip(hw, r[0]):
                    st[free.index(n)] = v
        runs.append(_old_lm(prob, st, cfg, cfg.probe_iter))
    best = min(runs, key=lambda r: r[1])
    if not np.isfinite(best[1]):
        raise IdentificationError(f'the start {dict(zip(free, th0))} gives no likelihood')
    th, nll, e, S, de, dS, it, converged = best
    if not converged:
        th, nll, e, S, de, dS, it2, converged = _old_lm(prob, th, cfg, cfg.max_iter)
        it += it2
    g, F = scoring(e, S, de, dS)
    values = prob.natural(th)
    J = np.where(prob.log, values, 1.0)        # d natural / d coordinate
    cov = J[:, None] * np.linalg.pinv(F) * J[None, :]
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    corr = cov / np.outer(sd, sd)
    return Estimate(free, values, sd, corr, nll, float(np.mean(e * e / S)), it, converged)


# --- the comparison --------------------------------------------------------------------------

def recording(key: str, i: int) -> Window:
    """Recording i of subject key: offset force and signal of SPEC A5 in turn, seed
    1000 + i (q_e from the simulated EMG)."""
    sub = mc.subject(key)
    spec = pt.TestSpec(i, pt.OFFSET_FORCES_N[i % len(pt.OFFSET_FORCES_N)],
                       pt.SIGNALS[i % 2], 0)
    rec = pt.simulate_test(sub, spec, np.random.default_rng(1000 + i))
    tl = rec.timeline
    return hi.data_window(rec.x_s, rec.m_s, rec.q_e, tl.rate_hz, tl.start, tl.stop)


def _fit(args):
    """(estimate or error text, CPU s) of recording i of subject key by the new estimator,
    the old one, or the old one with the rounding control's filter tolerance."""
    global innovations
    key, i, which = args
    if which == 'control':
        innovations = functools.partial(hi.innovations, method='recursive', tol=CONTROL_TOL)
    win = recording(key, i)
    sub = mc.subject(key)     # K_e, K_c fixed at the subject's, as from its subject file
    cfg = Config(fixed={'K_e': sub.arm.K_e, 'K_c': sub.arm.K_c}, noise=sub.noise)
    fn = hi.identify if which == 'new' else old_identify
    c = time.process_time()
    try:
        est = fn(win, cfg)
    except IdentificationError as exc:
        est = str(exc)
    return est, time.process_time() - c


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--reps', type=int, default=20)
    ap.add_argument('--jobs', type=int, default=2)
    ap.add_argument('--old-cache', type=Path)
    ap.add_argument('--new-cache', type=Path, help='keep the new estimates and the controls '
                    '(to print again without fitting; delete it after changing the code)')
    a = ap.parse_args()
    keys = [(k, i) for k in SUBJECTS for i in range(a.reps)]
    old = None
    if a.old_cache and a.old_cache.exists():
        old = pickle.loads(a.old_cache.read_bytes())
        if set(old) != set(keys):
            old = None
    with ProcessPoolExecutor(a.jobs) as ex:
        if old is None:
            old = dict(zip(keys, ex.map(_fit, [(k, i, 'old') for k, i in keys])))
            if a.old_cache:
                a.old_cache.write_bytes(pickle.dumps(old))
        new = _cached(a.new_cache, 'new', None)
        if new is None or set(new) != set(keys):
            new = dict(zip(keys, ex.map(_fit, [(k, i, 'new') for k, i in keys])))
    ok_keys, flips, errors = _common(old, new, keys)
    # where the change is large: is the old estimate itself fixed by more than rounding?
    big = [k for k in ok_keys if any(_ratio(old[k][0], new[k][0], j) >= 0.05
                                     for j in range(len(hi.FREE)))]
    ctl = _cached(a.new_cache, 'control', {})
    if set(big) - set(ctl):
        with ProcessPoolExecutor(a.jobs) as ex:
            ctl = dict(zip(big, ex.map(_fit, [(k, i, 'control') for k, i in big])))
    if a.new_cache:
        a.new_cache.write_bytes(pickle.dumps({'new': new, 'control': ctl}))
    win_s = len(recording(*keys[0])) / hi.RATE_HZ
    ridge = {k for k in ok_keys
             if not 1.0 / hi.RATE_HZ < old[k][0].value('tau_q') < win_s}
    loose = {(k, j) for k in big for j in range(len(hi.FREE))
             if isinstance(ctl[k][0], str) or _ratio(old[k][0], ctl[k][0], j) >= 0.05}
    ridge_kj = {(k, j) for k in ridge for j, n in enumerate(hi.FREE) if n in ('K_q', 'tau_q')}
    cpu_o = np.array([old[k][1] for k in keys])
    cpu_n = np.array([new[k][1] for k in keys])
    print(f'{len(keys)} recordings (subjects {", ".join(SUBJECTS)}, {a.reps} each): '
          f'{len(ok_keys)} accepted by the old estimator and the new; acceptance changed in '
          f'{len(flips)} {flips if flips else ""}; errors differ in {len(errors)} '
          f'{errors if errors else ""}')
    print('largest change of an accepted estimate / its Cramer-Rao sd (old), in the '
          "estimator's coordinates (log tau_q); in brackets without the estimates the old "
          'estimator does not reproduce itself (rounding control):')
    worst_all = 0.0
    for j, n in enumerate(hi.FREE):
        r_all = max((_ratio(old[k][0], new[k][0], j), k) for k in ok_keys)
        r_det = max(((_ratio(old[k][0], new[k][0], j), k) for k in ok_keys
                     if (k, j) not in loose), default=(0.0, None))
        r_int = max(((_ratio(old[k][0], new[k][0], j), k) for k in ok_keys
                     if (k, j) not in ridge_kj), default=(0.0, None))
        n_loose = sum(1 for k in ok_keys if (k, j) in loose)
        worst_all = max(worst_all, r_int[0])
        print(f'  {n:6s} all {_where(r_all)};  reproducible {_where(r_det)} ({n_loose} not); '
              f'tau_q within [1 sample, window] {_where(r_int)}')
    print(f'tau_q outside [1 / {hi.RATE_HZ:g} Hz, the window of {win_s:.2f} s] (old estimate): '
          f'{len(ridge)} of {len(ok_keys)}: ' + ', '.join(
              f'{k[0]}/{k[1]} ({old[k][0].value("tau_q"):.3g} s)' for k in sorted(ridge)))
    dn = max(abs(new[k][0].nll - old[k][0].nll) for k in ok_keys)
    print(f'largest change of -log L: {dn:.2e}')
    for k in big:
        eo, en, ec = old[k][0], new[k][0], ctl[k][0]
        print(f'  subject {k[0]} recording {k[1]}: -log L old {eo.nll:.6f}, new {en.nll:.6f}, '
              f'control {ec.nll:.6f}')
        for j, n in enumerate(hi.FREE):
            print(f'    {n:6s} old {eo.values[j]:11.5g} (sd {eo.sd[j]:9.3g})  new '
                  f'{en.values[j]:11.5g} ({_ratio(eo, en, j):8.2g} sd)  control '
                  f'{ec.values[j]:11.5g} ({_ratio(eo, ec, j):8.2g} sd)'
                  + ('  not reproducible' if (k, j) in loose else ''))
    print(f'CPU per recording: old {cpu_o.mean():.2f} s, new {cpu_n.mean():.2f} s '
          f'({cpu_o.sum() / cpu_n.sum():.1f} x)')
    ok = worst_all < 0.05 and not flips and not errors
    print('acceptance (every accepted estimate within 0.05 CR sd, K_q and tau_q where tau_q is '
          'within [1 sample, window]; the same acceptance): ' + ('PASS' if ok else 'FAIL'))


def _where(rk) -> str:
    r, k = rk
    return f'{r:9.2e}' + (f' ({k[0]}/{k[1]})' if k else '')


def _cached(path, key, default):
    if path and path.exists():
        return pickle.loads(path.read_bytes()).get(key, default)
    return default


def _ratio(eo, en, j) -> float:
    """|new - old| / old's Cramer-Rao sd of parameter j in the estimator's coordinates (the
    logarithm for LOG_PARAMS: sd(log v) = sd(v) / v); 0 if equal, inf if the sd is 0."""
    a, b, sd = eo.values[j], en.values[j], eo.sd[j]
    if hi.FREE[j] in LOG_PARAMS:
        a, b, sd = np.log(a), np.log(b), sd / a
    d = abs(b - a)
    return 0.0 if d == 0 else (d / sd if sd > 0 else np.inf)


def _common(old, new, keys):
    """The recordings both estimators accept, those whose acceptance changed, and those
    where only one of the two failed."""
    both, flips, errors = [], [], []
    for k in keys:
        eo, en = old[k][0], new[k][0]
        if isinstance(eo, str) or isinstance(en, str):
            if not (isinstance(eo, str) and isinstance(en, str)):
                errors.append((k, eo if isinstance(eo, str) else 'ok',
                               en if isinstance(en, str) else 'ok'))
        elif eo.accepted != en.accepted:
            flips.append(k)
        elif eo.accepted:
            both.append(k)
    return both, flips, errors


if __name__ == '__main__':
    main()
