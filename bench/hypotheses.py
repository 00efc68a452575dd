"""Study B's two hypotheses as model-subject studies, and the test that tells them apart
(issue 24).

H0: the model subject's internal model is naive (a force generator); H1: a prior
representation of muscle dynamics (``internal_model: muscle``), only its gain learned, from
the same prior gain. For each hypothesis, a study of ``--subjects`` subjects per group
(the shipped subject, full sessions, in process, the study's seeds) is analysed as SPEC B5
analyses the source study: learning time constants per group and their t-test, near / far
generalisation per block, switch errors. Then the hypothesis test
(``nms_nodes.analysis.limb_learning.compare_hypotheses``): calibrated on those studies
(the reference), it classifies four further sets of sessions of other seeds (each group
under each hypothesis) and is scored on naming each set's hypothesis.

Usage: python bench/hypotheses.py [--subjects 10] [--test-subjects 10] [--workers 2]
       [--out DIR]
"""

import argparse
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
import json
import math
from pathlib import Path
import sys
import time


sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

HYPOTHESES = ('h0', 'h1')
SUBJECT = 'limb_subject1'   # the shipped model subject (what nms study runs)
GROUPS = ('muscle', 'force_generator')


def one(job):
    import os
    os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
    hyp, group, k, seed, values = job
    from nms_nodes.analysis.limb_learning import hypothesis_likelihoods
    from nms_nodes.analysis.virtual_limb import SessionData
    from nms_nodes.config import HYPOTHESES as KIND, load_limb_subject
    from nms_nodes.science.limb import subject as S
    from nms_nodes.science.limb.simulate import simulate_session
    p = replace(S.SubjectParams(**load_limb_subject(SUBJECT)), internal_model=KIND[hyp],
                **values)
    sd = SessionData.from_session(simulate_session(group, p, seed=seed), f'{hyp}_{group}_{k}')
    sd.subject = k
    return hyp, group, k, sd, hypothesis_likelihoods(sd)


def measures(sds) -> dict:
    from nms_nodes.analysis.virtual_limb import analyze
    res = analyze(sds, detect_all=False)
    out = {'tau': {}, 'tau_t_test': res['statistics']['time_constant_t_test'],
           'fit_failures': len(res['learning']['fit_failures'])}
    for g, d in res['learning']['groups'].items():
        out['tau'][g] = d['tau']
    out['tau_performance'] = {g: d['performance'] for g, d in out['tau'].items()}
    for kind in ('near', 'far', 'switch'):
        out[kind] = {g: {b: math.degrees(v['mean']) for b, v in d['abs_error'].items()}
                     for g, d in res['relative'][kind]['groups'].items()}
    out['speeds'] = res['speeds']
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--subjects', type=int, default=10)
    ap.add_argument('--test-subjects', type=int, default=10)
    ap.add_argument('--workers', type=int, default=2)
    ap.add_argument('--out', default='bench/out/hypotheses')
    ap.add_argument('--set', action='append', default=[], metavar='FIELD=VALUE',
                    help="a subject parameter over the shipped subject's (both hypotheses)")
    a = ap.parse_args(argv)
    values = {k: float(v) for k, v in (kv.split('=', 1) for kv in a.set)}
    from nms_nodes.analysis.limb_learning import ratios_by_group, classify_ratios
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = []
    for h in HYPOTHESES:
        for gi, g in enumerate(GROUPS):
            for k in range(1, a.subjects + a.test_subjects + 1):
                # the study's seeds (nms study: seed + 1000 group + s), the same per hypothesis
                jobs.append((h, g, k, 1 + 1000 * gi + k, values))
    t0 = time.time()
    rows = []
    with ProcessPoolExecutor(a.workers) as ex:
        for i, r in enumerate(ex.map(one, jobs)):
            rows.append(r)
            print(f'session {i + 1}/{len(jobs)} ({r[0]} {r[1]} {r[2]}): log LR H1/H0 '
                  f'{r[4]["log_lr_h1_h0"]:+.1f}  [{time.time() - t0:.0f} s]', flush=True)
    study = {h: [r for r in rows if r[0] == h and r[2] <= a.subjects] for h in HYPOTHESES}
    test = {h: [r for r in rows if r[0] == h and r[2] > a.subjects] for h in HYPOTHESES}
    report: dict = {'subjects': a.subjects, 'test_subjects': a.test_subjects, 'set': values,
                    'wall_s': None, 'studies': {}, 'test': {}}
    for h in HYPOTHESES:
        report['studies'][h] = measures([r[3] for r in study[h]])
    reference = {h: ratios_by_group([r[4] for r in study[h]]) for h in HYPOTHESES}
    report['reference_log_lr'] = reference
    correct = 0
    for h in HYPOTHESES if a.test_subjects else ():
        for g in GROUPS:
            sds = [r[3] for r in test[h] if r[1] == g]
            # the ratios were computed with the sessions (compare_hypotheses' first step)
            lr = [r[4]['log_lr_h1_h0'] for r in test[h] if r[1] == g]
            res = classify_ratios(lr, reference, g) | {'log_lr_h1_h0': lr}
            report['test'][f'{h}_{g}'] = res
            correct += res.get('verdict') == h
            print(f'{h} {g} ({len(sds)} sessions): mean log LR '
                  f'{res["mean_log_lr_h1_h0"]:+.2f} -> verdict {res.get("verdict")} (log BF '
                  f'{res.get("log_bayes_factor_h1_h0", math.nan):+.1f})')
    report['test_correct'] = f'{correct}/4' if a.test_subjects else 'not run'
    report['wall_s'] = time.time() - t0
    for h in HYPOTHESES:
        s = report['studies'][h]
        tau = s['tau_performance']
        print(f'{h}: tau muscle {tau["muscle"]["mean"]:.1f} +- {tau["muscle"]["sd"]:.1f} '
              f'(n {tau["muscle"]["n"]}), force generator {tau["force_generator"]["mean"]:.1f}'
              f' +- {tau["force_generator"]["sd"]:.1f} (n {tau["force_generator"]["n"]}), '
              f'p {s["tau_t_test"]["p"]:.3f}')
        print('   time constants (trials; mean over the subjects whose fit is determined): '
              + '; '.join(f'{g} ' + ', '.join(f'{m} {v["mean"]:.1f} (n {v["n"]})'
                                               for m, v in d.items())
                          for g, d in s['tau'].items()))
        print('   practised speeds (deg/s, mean / peak): ' + '; '.join(
            f'{g} {v["mean_deg_s"]["mean"]:.0f} / {v["peak_deg_s"]["mean"]:.0f}'
            for g, v in s['speeds']['groups'].items()))
        for kind in ('near', 'far', 'switch'):
            print(f'   {kind} abs error minus standard (deg, blocks 1-4): ' + '; '.join(
                f'{g} ' + ' '.join(f'{v:+.1f}' for _, v in sorted(d.items()))
                for g, d in s[kind].items()))
    (out / 'hypotheses.json').write_text(json.dumps(report, indent=1, default=float))
    print(f'test: {report["test_correct"]} sets named correctly; {report["wall_s"]:.0f} s '
          f'-> {out / "hypotheses.json"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
