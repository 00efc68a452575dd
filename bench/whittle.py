"""All-bin ML (criterion ``whittle``) against the two-input ML on the same runs.

For each configuration: 8 runs (remnant on, SPEC A6 protocol) simulated in-process (the
node graph reproduces them bit for bit, test/test_graph.py), each fitted by the two-input
ML (``--criterion ml``) and the all-bin ML (``--criterion whittle``) from the same
subject-independent starts; per parameter (estimate - true) / Cramer-Rao sd of each
criterion, and the bounds side by side. Then the cases where the model is wrong
(``--robust``): motor noise on q_m (a second noise source), a reflex delay dt_n other than
the fixed 0.02 s, and, in the frequency domain (``--ideal``'s data), a remnant of second
order (outside the family). ``--ideal N``: N Monte Carlo repetitions of the 8 runs in the
frequency domain (the likelihood's own noise, independent across bins) for the
estimator's efficiency, spread / bound with its 95 % interval.
Usage: python bench/whittle.py [--configs 3,1 made-up-high,1 ...] [--reps 1] [--jobs 2]
       [--robust] [--ideal N] [--bandwidth 20] [--family lowpass|first-order]
"""

import argparse
from concurrent.futures import ProcessPoolExecutor
import time

import numpy as np
from scipy.stats import chi2

from nms_msgs_py.convert import signals_from_records
from nms_nodes.graph.roll_tracking import make_cores, RunSpec, simulate
from nms_nodes.science import params as P
from nms_nodes.science import whittle as wh
from nms_nodes.science.cramer_rao import bound
from nms_nodes.science.describing import stick_responses
from nms_nodes.science.identification import fit_responses, FREE_DEFAULT
from nms_nodes.science.multisine import spec_i1, spec_i2

N0, N = 7500, 40960
# two subjects unlike SPEC's (every free parameter outside the table's range)
UNLIKE = {'made-up-high': P.UNLIKE['high gains'], 'made-up-low': P.UNLIKE['low gains']}
STABLE = [k for k in sorted(P.SOFTWARE) if k not in P.UNSTABLE_COLUMNS]


def subject_of(name: str, **kw) -> P.Subject:
    """'S,ST' (SPEC column) or 'made-up-high,ST'; kw: subject values to change."""
    who, _ = name.rsplit(',', 1)
    if who in UNLIKE:
        values = dict(P.UNLIKE_HW, **UNLIKE[who])
    else:
        s, st = (int(v) for v in name.split(','))
        values = dict(P.HARDWARE[s], **P.SOFTWARE[(s, st)])
    return P.subject_from_values(name, {**values, **kw})


def stick_of(name: str) -> P.StickParams:
    return P.StickParams.from_table(int(name.rsplit(',', 1)[1]))


def _simulate(args):
    name, kw, seed = args
    subj, stick = subject_of(name, **kw), stick_of(name)
    out = simulate(make_cores(subj, stick, RunSpec(N0 + N, seed=seed, i_1=spec_i1(stick.lever),
                                                   i_2=spec_i2())))
    s = signals_from_records(out)
    return {k: s[k][N0:N0 + N] for k in ('e', 'x_s', 'm_s', 'i_1', 'i_2')}


def both_fits(runs, fitted: P.Subject, stick, bandwidth, family=wh.FAMILY):
    """(two-input ML Fit, all-bin Fit) of the runs; ``fitted`` gives the fixed values."""
    i1, i2 = spec_i1(stick.lever), spec_i2()
    ml = fit_responses(stick_responses(runs, i1.k, i2.k), fitted, stick)
    sp = wh.spectra_from_runs(runs, i1.k, i2.k, i1.window, bandwidth=bandwidth)
    return ml, wh.fit(sp, fitted, stick, start=dict(zip(ml.names, ml.values)), family=family)


def z_line(label, values, true, sd):
    return f'{label:14s}' + ' '.join(f'{(v - t) / s:+6.2f}' for v, t, s in zip(values, true, sd))


def simulated(a, ex, cases):
    """Fit each case's runs by both criteria; print z against each criterion's bound."""
    names = FREE_DEFAULT + wh.FAMILIES[a.family]
    print(f'{"":14s}' + ' '.join(f'{n[:6]:>6s}' for n in names) + '   (z = (est - true) / CR sd)')
    worst = {'ml': 0.0, 'whittle': 0.0}
    for label, name, kw, fixed in cases:
        t0 = time.time()
        runs = []
        for rep in range(a.reps):
            seeds = range(1 + 100 * rep, 1 + 100 * rep + a.runs)
            runs.append(list(ex.map(_simulate, [(name, kw, s) for s in seeds])))
        stick = stick_of(name)
        fitted = subject_of(name, **fixed)  # the fixed values the fit assumes
        i1, i2 = spec_i1(stick.lever), spec_i2()
        ref = subject_of(name, **{k: v for k, v in kw.items() if k != 'motor_noise_std'})
        b2 = bound(ref, stick, i1, i2, a.runs)
        bw = wh.bound(ref, stick, i1, i2, a.runs, bandwidth=a.bandwidth, family=a.family)
        for r in runs:
            ml, wf = both_fits(r, fitted, stick, a.bandwidth, a.family)
            true = bw.values
            zm, zw = (ml.values - true[:5]) / b2.cr, (wf.values - true) / bw.cr
            c = wh.check(ml, wf, wh.two_input_J(stick_responses(r, i1.k, i2.k), fitted, stick,
                                                 wf.names, wf.values))
            print(z_line(f'{label} ml', ml.values, true[:5], b2.cr))
            print(z_line(f'{"":{len(label)}s} whittle', wf.values, true, bw.cr)
                  + f'   check p = {c["p"]:.3g} ({"agree" if c["agree"] else "FLAGGED"})')
            if not kw and not fixed:
                worst['ml'] = max(worst['ml'], float(np.max(np.abs(zm))))
                worst['whittle'] = max(worst['whittle'], float(np.max(np.abs(zw))))
        print(f'{"":14s}CR sd %: ml ' + ' '.join(f'{100 * s / v:.1f}' for s, v in
                                                 zip(b2.cr, bw.values[:5]))
              + '; whittle ' + ' '.join(f'{100 * s / v:.1f}' for s, v in zip(bw.cr, bw.values))
              + f'  ({time.time() - t0:.0f} s)')
    return worst


def ideal(a, name, psd=None, label=''):
    """Monte Carlo in the frequency domain: bias and spread / bound of the all-bin fit, the
    two-input ML's bias on the same data (its weights from the run scatter), and how often
    the check flags a disagreement."""
    subj, stick = subject_of(name), stick_of(name)
    i1, i2 = spec_i1(stick.lever), spec_i2()
    b = wh.bound(subj, stick, i1, i2, a.runs, bandwidth=a.bandwidth, family=a.family)
    b2 = bound(subj, stick, i1, i2, a.runs)
    rng = np.random.default_rng(a.seed)
    est, est_ml, flagged, rival = [], [], 0, []
    for _ in range(a.ideal):
        sp = wh.synthetic_spectra(subj, stick, i1, i2, a.runs, rng, bandwidth=a.bandwidth,
                                  psd=psd)
        sr = wh.stick_responses_of(sp)
        ml = fit_responses(sr, subj, stick)
        wf = wh.fit(sp, subj, stick, start=dict(zip(ml.names, ml.values)), family=a.family)
        est.append(wf.values)
        est_ml.append(ml.values)
        rival.append(bool(wh.rivals(wf)))
        flagged += not wh.check(ml, wf, wh.two_input_J(sr, subj, stick, wf.names,
                                                      wf.values))['agree']
    est, est_ml = np.array(est), np.array(est_ml)
    z = (est - b.values) / b.cr
    z_ml = (est_ml - b.values[:5]) / b2.cr
    n = len(est)
    lo, hi = (np.sqrt((n - 1) / chi2.ppf(q, n - 1)) for q in (0.975, 0.025))
    eff = np.std(est, axis=0, ddof=1) / b.cr
    one = ~np.array(rival)
    eff1 = np.std(est[one], axis=0, ddof=1) / b.cr if one.sum() > 2 else eff * np.nan
    print(f'{name} {label} ({n} repetitions of {a.runs} runs, band to {a.bandwidth:g} rad/s; '
          f'the check flagged {flagged} of {n}; a rival minimum warned in {n - one.sum()}, '
          f'spread/CR without them in brackets after the interval)')
    for i, nm in enumerate(b.names):
        ml_text = (f'   ml bias {np.mean(z_ml[:, i]):+6.2f} sd '
                   f'(CR {100 * b2.cr[i] / b.values[i]:5.1f} %)' if i < 5 else '')
        print(f'  {nm:15s} bias {np.mean(z[:, i]):+6.2f} sd   spread/CR {eff[i]:5.2f} '
              f'[{eff[i] * lo:.2f}, {eff[i] * hi:.2f}] ({eff1[i]:.2f})   '
              f'CR {100 * b.cr[i] / b.values[i]:5.1f} %' + ml_text)
    return eff


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('--configs', nargs='+', default=None, metavar='S,ST')
    ap.add_argument('--runs', type=int, default=8)
    ap.add_argument('--reps', type=int, default=1)
    ap.add_argument('--jobs', type=int, default=2)
    ap.add_argument('--bandwidth', type=float, default=wh.BANDWIDTH)
    ap.add_argument('--robust', action='store_true')
    ap.add_argument('--ideal', type=int, default=0)
    ap.add_argument('--seed', type=int, default=1)
    ap.add_argument('--family', default=wh.FAMILY, choices=tuple(wh.FAMILIES))
    a = ap.parse_args()
    configs = a.configs or ([f'{s},{st}' for s, st in STABLE]
                            + [f'{n},1' for n in UNLIKE])
    print(time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime()))
    if a.ideal:
        for c in configs:
            ideal(a, c)
        if a.robust:
            for c in configs:  # a second-order remnant of the same variance and corner
                s = subject_of(c).pilot
                wc, sd = s.remnant_corner, s.remnant_std

                def psd2(w, wc=wc, sd=sd):
                    return wh.remnant_psd(w, sd, wc, 2.0)
                ideal(a, c, psd2, 'remnant of second order')
        return
    cases = [(c, c, {}, {}) for c in configs]
    if a.robust:
        for c in configs:
            cases += [(f'{c} motor', c, {'motor_noise_std': 0.01}, {}),
                      (f'{c} dt_n', c, {'dt_n': 0.03}, {'dt_n': 0.02})]
    with ProcessPoolExecutor(a.jobs) as ex:
        worst = simulated(a, ex, cases)
    print(f'largest |z| on the model (no robustness cases): ml {worst["ml"]:.2f}, '
          f'whittle {worst["whittle"]:.2f}')


if __name__ == '__main__':
    main()
