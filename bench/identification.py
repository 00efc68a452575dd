"""Identification accuracy on model subjects: the seven stable SPEC A4 configurations.

For each configuration, 8 runs (remnant on, seeds 1..8, SPEC A6 protocol) are simulated
in-process (the node graph reproduces these bit for bit, see test/test_graph.py), then the
describing functions and the fit of ``nms identify roll-tracking`` are applied, with SPEC
A6's J and with the ML criterion. Prints, per parameter, (estimate - true) / sd and the
relative error, the fraction within 2 sd and within 15 %, and the closed-form Cramer-Rao
sd with the probability it gives of landing within 15 % (what any unbiased estimator can do
with these runs), and how many of the fit's starts (SPEC A4's population means and a Latin
hypercube around them, never a subject's values) reached the best minimum.
Usage: python bench/identification.py [--runs 8] [--jobs 2] [--configs 2,1 4,3 ...]
"""

import argparse
from concurrent.futures import ProcessPoolExecutor
import time


from nms_msgs_py.convert import signals_from_records
from nms_nodes.science import params as P
import numpy as np

from nms_nodes.science.cramer_rao import bound, p_within, runs_needed
from nms_nodes.science.describing import estimate, stick_responses
from nms_nodes.science.identification import fit, fit_responses, FREE_DEFAULT
from nms_nodes.science.multisine import spec_i1, spec_i2
from nms_nodes.graph.roll_tracking import make_cores, RunSpec, simulate
from nms_nodes.science.stability import closed_loop

N0, N = 7500, 40960


def _run(args):
    key, seed = args
    subj = P.subject_from_values('s', dict(P.HARDWARE[key[0]], **P.SOFTWARE[key]))
    stick = P.StickParams.from_table(key[1])
    out = simulate(make_cores(subj, stick, RunSpec(N0 + N, seed=seed, i_1=spec_i1(stick.lever),
                                                   i_2=spec_i2())))
    s = signals_from_records(out)
    return key, {k: s[k][N0:N0 + N] for k in ('e', 'x_s', 'm_s', 'i_1', 'i_2')}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('--runs', type=int, default=8)
    ap.add_argument('--jobs', type=int, default=2)
    ap.add_argument('--configs', nargs='+', default=None, metavar='S,ST',
                    help='only these stable configurations (subject,stick)')
    a = ap.parse_args()
    keys = [k for k in sorted(P.SOFTWARE) if k not in P.UNSTABLE_COLUMNS]
    if a.configs:
        keys = [k for k in keys if f'{k[0]},{k[1]}' in a.configs]
    t0 = time.time()
    with ProcessPoolExecutor(a.jobs) as ex:
        done = list(ex.map(_run, [(k, s) for k in keys for s in range(1, a.runs + 1)]))
    print(f'simulated {len(done)} runs in {time.time() - t0:.0f} s')
    p_all = 1.0
    print('Cramer-Rao sd (% of the true value) for these runs, and P(|error| <= 15 %) at it')
    for key in keys:
        subj = P.subject_from_values('s', dict(P.HARDWARE[key[0]], **P.SOFTWARE[key]))
        stick = P.StickParams.from_table(key[1])
        b = bound(subj, stick, spec_i1(stick.lever), spec_i2(), a.runs)
        rel = b.cr / b.values
        p15 = p_within(b, 0.15)
        p_all *= np.prod(p15)
        need = runs_needed(b, a.runs, 0.15).max()
        print(f'S{key[0]} st{key[1]}  ' + ' '.join(f'{n} {100 * r:5.1f}% ({p:.2f})'
                                                  for n, r, p in zip(b.names, rel, p15))
              + f'   runs for 95 % within 15 %: {need}')
    print(f'P(all {len(keys) * 5} within 15 %) for an efficient unbiased estimator: '
          f'{p_all:.1e}')
    for criterion in ('spec', 'ml'):
        within2 = within15 = total = 0
        print(f'\ncriterion {criterion}')
        print(f'{"config":8s} ' + ' '.join(f'{n:>16s}' for n in FREE_DEFAULT)
              + '       J  starts at best')
        for key in keys:
            runs = [r for k, r in done if k == key]
            subj = P.subject_from_values('s', dict(P.HARDWARE[key[0]], **P.SOFTWARE[key]))
            stick = P.StickParams.from_table(key[1])
            k1, k2 = spec_i1(stick.lever).k, spec_i2().k
            t1 = time.time()
            if criterion == 'ml':
                res = fit_responses(stick_responses(runs, k1, k2), subj, stick)
            else:
                df = estimate(runs, k1, k2, variance='runs' if len(runs) >= 6 else 'pooled')
                res = fit(df, subj, stick)
            cells = []
            for n, v, sd in zip(res.names, res.values, res.sd):
                tv = P.SOFTWARE[key][n]
                z, rel = (v - tv) / sd, (v - tv) / tv
                within2 += abs(z) <= 2
                within15 += abs(rel) <= 0.15
                total += 1
                cells.append(f'{z:+5.1f}sd {100 * rel:+5.0f}%')
            print(f'S{key[0]} st{key[1]}  ' + ' '.join(f'{c:>16s}' for c in cells)
                  + f'  {res.J:6.1f}  {res.n_best}/{len(res.starts)}'
                  + f'  ({time.time() - t1:.1f} s)')
        print(f'within 2 sd: {within2}/{total} = {within2 / total:.2f}; '
              f'within 15 %: {within15}/{total} = {within15 / total:.2f}')
    for key in P.UNSTABLE_COLUMNS:
        subj = P.subject_from_values('s', dict(P.HARDWARE[key[0]], **P.SOFTWARE[key]))
        st = closed_loop(subj, P.StickParams.from_table(key[1]))
        print(f'S{key[0]} st{key[1]}  stability check: {"stable" if st.stable else "UNSTABLE"}'
              f' (max Re {st.max_real:+.3f} 1/s)')


if __name__ == '__main__':
    main()
