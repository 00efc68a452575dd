"""Parameter recovery of the learning-model fit (issue 24): a grid of model subjects with
known parameters, each a full session (276 trials) simulated in-process, fitted from its
recorded samples and trial table alone (``nms analyze virtual-limb --fit-learning``'s
code), and each estimate set against the truth in the session's own units
(:func:`nms_nodes.science.limb.learning.observable_truth`).

Reported per parameter: how often the truth lies inside the fit's 95 % profile-likelihood
interval (all subjects, and those where the fit did not flag the parameter undetermined),
the median z-score ((estimate - truth) / s.e.), the median relative bias and spread, how
often it was flagged; a figure of estimate against truth. The grid is a scrambled Sobol
sample (fixed seed) over the ranges below [choice: around Smith et al. 2006's values and
the shipped subject's], both groups alternating.

Usage: python bench/learning_recovery.py [--subjects 20] [--out DIR] [--workers 2]
"""

import argparse
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
import json
import math
from pathlib import Path
import sys
import time

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

#: the grid's ranges (SubjectParams fields)
RANGES = {'gain_prior': (45.0, 110.0), 'a_fast': (0.4, 0.8), 'b_fast': (0.1, 0.35),
          'a_slow': (0.99, 0.999), 'b_slow': (0.02, 0.08), 'amp_start': (0.05, 0.12),
          'amp_final': (0.15, 0.30), 'amp_trials': (20.0, 120.0), 'amp_cv': (0.03, 0.08),
          'dur_cv': (0.03, 0.08)}

#: the parameters compared with the truth (two-rate, then vigor)
TWO_RATE = ('gain_prior', 'b_fast', 'b_slow', 'tau_fast', 'tau_slow')
VIGOR = ('amp_start', 'amp_final', 'amp_trials')


def grid(n: int, seed: int = 24) -> list:
    import warnings
    from scipy.stats import qmc
    with warnings.catch_warnings():  # 20 is not a power of 2: the first 20 points still
        warnings.simplefilter('ignore', UserWarning)  # cover each range, that is enough
        u = qmc.Sobol(len(RANGES), scramble=True, seed=seed).random(n)
    return [{k: lo + float(x) * (hi - lo) for (k, (lo, hi)), x in zip(RANGES.items(), row)}
            for row in u]


def one(args) -> dict:
    k, values = args
    from nms_nodes.analysis.limb_learning import fit_session
    from nms_nodes.analysis.virtual_limb import SessionData
    from nms_nodes.science.limb import learning as L
    from nms_nodes.science.limb import subject as S
    from nms_nodes.science.limb.simulate import simulate_session
    group = ('muscle', 'force_generator')[k % 2]
    p = replace(S.SubjectParams(), **values)
    t0 = time.perf_counter()
    sd = SessionData.from_session(simulate_session(group, p, seed=1000 + k), f'r{k:02d}')
    t1 = time.perf_counter()
    r = fit_session(sd, model=S.SubjectParams())  # the subjects' believed limb and rule
    truth = L.observable_truth(p, sd.femg_rest, sd.femg_mvc, sd.thresh_factor)
    out = {'k': k, 'group': group, 'params': values, 'truth': truth,
           'simulate_s': t1 - t0, 'fit_s': time.perf_counter() - t1}
    if 'two_rate' in r:
        f = r['two_rate']
        out['two_rate'] = {'values': f.values, 'se': f.se, 'interval': f.interval,
                           'undetermined': f.undetermined, 'sigma': f.sigma}
    if 'vigor' in r:
        v = r['vigor']
        out['vigor'] = {'values': v['values'], 'se': v['se'], 'undetermined': v['undetermined']}
    return out


def _vigor_interval(v, k):
    return (v['values'][k] - 1.96 * v['se'][k], v['values'][k] + 1.96 * v['se'][k])


def summarise(rows: list) -> dict:
    table = {}
    for name in TWO_RATE + VIGOR:
        fam = 'two_rate' if name in TWO_RATE else 'vigor'
        rs = [r for r in rows if fam in r]
        inside, inside_det, n_det, z, rel, flagged = [], [], 0, [], [], 0
        for r in rs:
            f, t = r[fam], r['truth'][name]
            lo, hi = f['interval'][name] if fam == 'two_rate' else _vigor_interval(f, name)
            ok = lo <= t <= hi
            inside.append(ok)
            if name in f['undetermined']:
                flagged += 1
            else:
                n_det += 1
                inside_det.append(ok)
            est = f['values'][name]
            z.append((est - t) / f['se'][name] if f['se'][name] > 0 else math.nan)
            rel.append((est - t) / t)
        table[name] = {'subjects': len(rs), 'truth_in_95': float(np.mean(inside)),
                       'determined': n_det,
                       'truth_in_95_when_determined': (float(np.mean(inside_det))
                                                       if inside_det else math.nan),
                       'flagged_undetermined': flagged,
                       'median_z': float(np.nanmedian(z)),
                       'median_rel_bias': float(np.median(rel)),
                       'rel_spread_iqr': float(np.subtract(*np.percentile(rel, [75, 25])))}
    return table


def figure(rows: list, out: Path) -> Path:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    names = TWO_RATE + VIGOR
    fig, axs = plt.subplots(2, 4, figsize=(9.0, 4.6))
    for ax, name in zip(axs.flat, names):
        fam = 'two_rate' if name in TWO_RATE else 'vigor'
        for r in rows:
            if fam not in r:
                continue
            f = r[fam]
            t, est = r['truth'][name], f['values'][name]
            lo, hi = f['interval'][name] if fam == 'two_rate' else _vigor_interval(f, name)
            und = name in f['undetermined']
            ax.errorbar([t], [est], yerr=[[max(est - lo, 0)], [max(hi - est, 0)]], fmt='o',
                        ms=3, lw=0.8, color='0.6' if und else
                        ('#c0392b' if r['group'] == 'muscle' else '#2c5aa0'))
        lim = [min(r['truth'][name] for r in rows), max(r['truth'][name] for r in rows)]
        ax.plot(lim, lim, 'k-', lw=0.6)
        if name.startswith('tau'):
            ax.set_xscale('log')
            ax.set_yscale('log')
        ax.set_title(name, fontsize=8)
        ax.set_xlabel('truth', fontsize=7)
        ax.set_ylabel('estimate (95 %)', fontsize=7)
        ax.tick_params(which='both', labelsize=6)
    fig.suptitle('Learning-model recovery: estimate vs truth (red muscle, blue force '
                 'generator, grey flagged undetermined)', fontsize=8)
    fig.tight_layout()
    p = out / 'learning_recovery.png'
    fig.savefig(p, dpi=130)
    plt.close(fig)
    return p


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--subjects', type=int, default=20)
    ap.add_argument('--workers', type=int, default=2)
    ap.add_argument('--out', default='bench/out/learning_recovery')
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    jobs = list(enumerate(grid(a.subjects)))
    rows = []
    with ProcessPoolExecutor(a.workers) as ex:
        for i, r in enumerate(ex.map(one, jobs), 1):
            rows.append(r)
            print(f'\r{i}/{len(jobs)} subjects', end='', file=sys.stderr, flush=True)
    print(file=sys.stderr)
    table = summarise(rows)
    # motor noise: what the fit's noise figures are against the subject's own (the EMG's
    # envelope noise adds to both)
    cv = np.array([(r['vigor']['values']['amp_cv'], r['truth']['amp_cv']) for r in rows
                   if 'vigor' in r])
    sg = np.array([(r['two_rate']['sigma'], math.hypot(r['params']['amp_cv'],
                                                      r['params']['dur_cv']))
                   for r in rows if 'two_rate' in r])
    table['motor_noise'] = {
        'amp_cv_over_truth_median': float(np.median(cv[:, 0] / cv[:, 1])),
        'amp_cv_correlation': float(np.corrcoef(cv[:, 0], cv[:, 1])[0, 1]),
        'sigma_over_hypot_amp_dur_cv_median': float(np.median(sg[:, 0] / sg[:, 1])),
        'sigma_correlation': float(np.corrcoef(sg[:, 0], sg[:, 1])[0, 1])}
    table['seconds_per_subject'] = {
        'simulate': float(np.mean([r['simulate_s'] for r in rows])),
        'fit': float(np.mean([r['fit_s'] for r in rows]))}
    (out / 'rows.json').write_text(json.dumps(rows, indent=1, default=float))
    (out / 'summary.json').write_text(json.dumps(table, indent=1))
    fig = figure(rows, out)
    print(f'{a.subjects} subjects in {time.time() - t0:.0f} s; figure {fig}')
    print(f'{"parameter":12s} {"in 95%":>7s} {"det.":>5s} {"in 95% det.":>11s} '
          f'{"flagged":>7s} {"med z":>6s} {"med bias":>8s} {"IQR":>6s}')
    for name, t in table.items():
        if name in ('motor_noise', 'seconds_per_subject'):
            continue
        print(f'{name:12s} {t["truth_in_95"]:7.2f} {t["determined"]:5d} '
              f'{t["truth_in_95_when_determined"]:11.2f} {t["flagged_undetermined"]:7d} '
              f'{t["median_z"]:6.2f} {100 * t["median_rel_bias"]:7.1f}% '
              f'{100 * t["rel_spread_iqr"]:5.1f}%')
    m = table['motor_noise']
    print(f'motor noise: amplitude cv {m["amp_cv_over_truth_median"]:.2f} x the truth '
          f'(r = {m["amp_cv_correlation"]:.2f}); ln-gain sd '
          f'{m["sigma_over_hypot_amp_dur_cv_median"]:.2f} x hypot(amp_cv, dur_cv) '
          f'(r = {m["sigma_correlation"]:.2f})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
