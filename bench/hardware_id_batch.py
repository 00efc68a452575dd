"""Time ``nms identify hardware`` on a full SPEC A5 session from bags, and check it.

Writes one session of a model subject (SPEC A2 subject S or ``unlike``): 9 calibration
holds and ``--tests`` tests (default 130: 13 offset forces x 2 signals x 5 repetitions,
SPEC's seeded order), as bags in the recorder's format (test/helpers_hw_bags.py: EMG at
twice the servo rate with heartbeat cross-feed); then identifies them with
``identify_sessions`` on ``--jobs`` processes (reading, EMG cleaning, calibration, the ML
fits) and prints the wall time, the Table-2 row against the truth (bias in % and in
standard errors of the mean), and the spread sigma_(n-1) over the Cramer-Rao sd (rms),
which is 1 if the reported sd is right.

Usage: python bench/hardware_id_batch.py [S|unlike] [--tests 130] [--jobs 2] [--keep DIR]
"""

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')

import argparse  # noqa: E402
from pathlib import Path  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'test'))

import helpers_hw_bags as H  # noqa: E402
from nms_nodes.identify_hardware import identify_sessions  # noqa: E402
from nms_nodes.science import hardware_id as hi  # noqa: E402
from nms_nodes.science import perturbation as pt  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('subject', nargs='?', default='3')
    ap.add_argument('--tests', type=int, default=130)
    ap.add_argument('--jobs', type=int, default=2)
    ap.add_argument('--seed', type=int, default=1)
    ap.add_argument('--keep', help='write the session here (kept) instead of a temporary '
                    'directory')
    a = ap.parse_args()
    key = a.subject if a.subject == 'unlike' else int(a.subject)
    tests = pt.protocol(a.seed)[:a.tests]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(a.keep) if a.keep else Path(tmp) / 'session'
        t0 = time.perf_counter()
        bags = H.write_session(out, key, tests, seed=a.seed)
        t_write = time.perf_counter() - t0
        t0 = time.perf_counter()
        res = identify_sessions([out], jobs=a.jobs, progress='auto')
        wall = time.perf_counter() - t0
    sub, = res['subjects'].values()
    model, _ = H.model_subject(key)
    truth = hi.truth_values(model.arm, hi.expected_K_q(model.arm), model.tau_q)
    print(f'subject {a.subject}: {len(bags)} bags ({len(tests)} tests) written in '
          f'{t_write:.0f} s; {sub["n_accepted"]} accepted, {sub["n_rejected"]} rejected, '
          f'{sub["n_skipped"]} skipped')
    print(f'  {"param":6s} {"truth":>9s} {"mean":>9s} {"bias %":>7s} {"bias/se":>8s} '
          f'{"sigma":>9s} {"CR sd":>9s} {"ratio":>6s}')
    for p in hi.FREE:
        t = sub['table2'][p]
        se = t['cr_sd'] / np.sqrt(t['n'])
        print(f'  {p:6s} {truth[p]:9.4g} {t["mean"]:9.4g} '
              f'{100 * (t["mean"] - truth[p]) / truth[p]:7.1f} '
              f'{(t["mean"] - truth[p]) / se:8.2f} {t["sigma"]:9.3g} {t["cr_sd"]:9.3g} '
              f'{t["sigma"] / t["cr_sd"]:6.2f}')
    print(f'identify_sessions: {wall:.1f} s wall for {res["n_tests_identified"]} tests and '
          f'{len(bags)} bags on {a.jobs} jobs ({res["cpu_s"]:.0f} s CPU in the fits, '
          f'{res["cpu_s"] / max(1, res["n_tests_identified"]):.2f} s per test)')


if __name__ == '__main__':
    main()
