"""Monte Carlo of the roll-tracking identification: bias and efficiency of the estimator.

Repeats the 8-run experiment of one configuration with independent remnant seeds and
prints, per parameter, the mean of (estimate - true)/sd (bias in sd units; ~0 if unbiased),
the spread of the estimates divided by the mean reported sd (1 if the Fisher sd is right),
the efficiency (spread / the closed-form Cramer-Rao sd, 1 at best) and the mean relative
error, for SPEC A6's J (``spec``, with each --variance and --skip-low) and for the
maximum-likelihood criterion on the stick responses (``ml``). The spread / CR ratio comes
with its 95 % interval (chi-square law of a sample variance over ``--reps`` repetitions).
Usage: python bench/identification_mc.py S ST [--reps 10] [--variance runs|noise|pooled ...]
       [--skip-low N ...] [--criterion spec ml] [--ideal [--dof N]]

``--ideal`` replaces the simulated runs by the closed-form responses plus the bound's own
noise (independent, Gaussian): what the ML estimator itself does at this run count (its
finite-sample spread against the asymptotic bound), apart from anything the simulated data
add.
"""

import argparse
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
import time

import numpy as np
from scipy.stats import chi2

from nms_nodes.science import params as P
from nms_nodes.science.cramer_rao import bound, synthetic_responses
from nms_nodes.science.describing import estimate, stick_responses
from nms_nodes.science.identification import fit, fit_responses
from nms_nodes.science.multisine import spec_i1, spec_i2

from identification import _run as _run_keyed  # noqa: E402  (bench/ is the script dir)


def _run(args):
    return _run_keyed(args)[1]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('subject', type=int)
    ap.add_argument('stick', type=int)
    ap.add_argument('--reps', type=int, default=10)
    ap.add_argument('--runs', type=int, default=8)
    ap.add_argument('--variance', nargs='+', default=['runs'],
                    choices=('runs', 'noise', 'pooled'),
                    help='how the describing-function variances (the fit weights) are made; '
                         'several: each on the same simulated runs')
    ap.add_argument('--skip-low', type=int, nargs='+', default=[0],
                    help='leave the lowest N frequency pairs out of J (several: each)')
    ap.add_argument('--criterion', nargs='+', default=['spec', 'ml'], choices=('spec', 'ml'))
    ap.add_argument('--ideal', action='store_true',
                    help='no simulation: the ML fit on the closed-form responses plus the '
                         "bound's own noise (what the estimator does at this run count)")
    ap.add_argument('--dof', type=int, default=None,
                    help='with --ideal: weights from variance estimates of this many degrees '
                         'of freedom (default: the true variances)')
    ap.add_argument('--seed', type=int, default=1, help='with --ideal: the noise draws')
    a = ap.parse_args()
    key = (a.subject, a.stick)
    subj = P.subject_from_values('s', dict(P.HARDWARE[key[0]], **P.SOFTWARE[key]))
    stick = P.StickParams.from_table(key[1])
    t0 = time.time()
    i1, i2 = spec_i1(stick.lever), spec_i2()
    cr = bound(subj, stick, i1, i2, a.runs)
    if a.ideal:
        a.criterion, runs = ['ideal'], []
    else:
        seeds = [(key, 1000 + i) for i in range(a.reps * a.runs)]
        with ProcessPoolExecutor(2) as ex:
            runs = list(ex.map(_run, seeds))
    cases = [('spec', v, n) for v in a.variance for n in a.skip_low] * ('spec' in a.criterion)
    cases += [('ml', None, 0)] * ('ml' in a.criterion)
    cases += [('ideal', None, 0)] * a.ideal
    rng = np.random.default_rng(a.seed)
    for criterion, variance, skip in cases:
        est, sds, best = [], [], []
        for r in range(a.reps):
            group = runs[r * a.runs:(r + 1) * a.runs]
            if criterion == 'ideal':
                sr = synthetic_responses(subj, stick, i1, i2, a.runs, rng, dof=a.dof)
                res = fit_responses(sr, subj, stick)
            elif criterion == 'ml':
                res = fit_responses(stick_responses(group, i1.k, i2.k), subj, stick)
            else:
                df = estimate(group, i1.k, i2.k, variance=variance)
                if skip:  # a huge variance takes a pair out of J
                    df = replace(df, **{n: np.where(np.arange(len(getattr(df, n))) < skip,
                                                    1e30, getattr(df, n))
                                        for n in ('var_e1', 'var_x1', 'var_e2', 'var_x2')})
                res = fit(df, subj, stick)
            est.append(res.values)
            sds.append(res.sd)
            best.append(res.n_best / len(res.starts))
        est, sds = np.array(est), np.array(sds)
        true = np.array([P.SOFTWARE[key][n] for n in res.names])
        what = {'ml': 'maximum likelihood on the stick responses',
                'ideal': "maximum likelihood on closed-form responses with the bound's noise"
                         f' ({"true variances" if a.dof is None else f"{a.dof}-dof variances"})',
                }.get(criterion,
                      f"SPEC A6's J, variance from {variance}, lowest {skip} pairs left out")
        print(f'S{key[0]} st{key[1]}: {a.reps} x {a.runs} runs ({time.time() - t0:.0f} s), '
              f'{what}')
        # 95 % interval of spread / CR from the chi-square law of a sample variance
        lo_hi = np.sqrt((a.reps - 1) / chi2.ppf([0.975, 0.025], a.reps - 1))
        print(f'{"param":8s} {"true":>8s} {"mean est":>9s} {"bias/sd":>8s} {"spread/sd":>10s} '
              f'{"CR sd %":>8s} {"spread/CR":>10s} {"95 % interval":>14s} '
              f'{"mean |rel err|":>15s}')
        for i, n in enumerate(res.names):
            z = (est[:, i] - true[i]) / sds[:, i]
            spread = est[:, i].std(ddof=1)
            print(f'{n:8s} {true[i]:8.4f} {est[:, i].mean():9.4f} {z.mean():+8.2f} '
                  f'{spread / sds[:, i].mean():10.2f} {100 * cr.cr[i] / true[i]:8.1f} '
                  f'{spread / cr.cr[i]:10.2f} '
                  f'{spread / cr.cr[i] * lo_hi[0]:7.2f}-{spread / cr.cr[i] * lo_hi[1]:.2f} '
                  f'{100 * np.mean(np.abs(est[:, i] / true[i] - 1)):14.1f}%')
        z = (est - true) / sds
        print(f'within 2 sd: {np.mean(np.abs(z) <= 2):.2f}, within 15 %: '
              f'{np.mean(np.abs(est / true - 1) <= 0.15):.2f}; starts reaching the best '
              f'minimum: {100 * np.mean(best):.0f} % on average')


if __name__ == '__main__':
    main()
