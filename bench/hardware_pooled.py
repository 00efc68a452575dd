"""K_q and tau_q pooled over a full session (issue 23): the pooled fit against the truth in
units of its own bound, with q_e as the estimation model assumes it (``--qe ideal``) and
as the EMG pipeline gives it (``--qe emg``: the session's calibration, SRE of the
simulated raw EMG).

    python bench/hardware_pooled.py [--subject 3|1|2|4|unlike] [--tests 130]
        [--qe ideal|emg] [--jobs 2] [--seed 1]

Each test is one SPEC A5 recording simulated exactly (perturbation.simulate_test, the 13
offset forces and both signals in turn), identified per test (hardware_id.identify, its
hardware the pooled fit's start), then pooled (hardware_pooled.identify_pooled). Prints the
pooled K_q and tau_q, their Cramer-Rao sd, the error in sds, and the per-test medians.
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor
import os
import time

import numpy as np

from nms_nodes.science import hardware_id as hi
from nms_nodes.science import hardware_pooled as hp
from nms_nodes.science import params as P
from nms_nodes.science import perturbation as pt

UNLIKE = dict(B_m=1.2, K_pec=3.0, B_c=4.0, I_a=0.12, K_e=30.0, K_c=300.0)


def subject_of(key: str) -> pt.ModelSubject:
    if key == 'unlike':
        return pt.ModelSubject(P.ArmParams(**UNLIKE), K_q=0.8, tau_q=0.1)
    return pt.ModelSubject(P.ArmParams(**P.HARDWARE[int(key)]))


def one(job):
    key, i, force, sg, qe, seed, cal = job
    sub = subject_of(key)
    rec = pt.simulate_test(sub, pt.TestSpec(i, force, sg, 0), np.random.default_rng([seed, i]),
                           calibration=cal, ideal_q_e=qe == 'ideal', cardiac=False)
    tl = rec.timeline
    win = hi.data_window(rec.x_s, rec.m_s, rec.q_e, tl.rate_hz, tl.start, tl.stop)
    cfg = hi.Config(fixed={'K_e': sub.arm.K_e, 'K_c': sub.arm.K_c}, m_max=sub.arm.m_max,
                    noise=sub.noise)
    return win, hi.identify(win, cfg)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--subject', default='3')
    ap.add_argument('--tests', type=int, default=130)
    ap.add_argument('--qe', choices=('ideal', 'emg'), default='ideal')
    ap.add_argument('--jobs', type=int, default=2)
    ap.add_argument('--seed', type=int, default=1)
    a = ap.parse_args()
    os.environ['OPENBLAS_NUM_THREADS'] = '1'
    sub = subject_of(a.subject)
    cal = None if a.qe == 'ideal' else pt.simulate_calibration(
        sub, np.random.default_rng([a.seed, 10 ** 6]))
    forces = pt.OFFSET_FORCES_N
    jobs = [(a.subject, i, float(forces[i % len(forces)]), pt.SIGNALS[(i // len(forces)) % 2],
             a.qe, a.seed, cal) for i in range(a.tests)]
    t0 = time.monotonic()
    with ProcessPoolExecutor(a.jobs) as ex:
        out = list(ex.map(one, jobs))
    t1 = time.monotonic()
    wins = [w for w, _ in out]
    ests = [e for _, e in out]
    acc = [i for i, e in enumerate(ests) if e.accepted]
    cfg = hi.Config(fixed={'K_e': sub.arm.K_e, 'K_c': sub.arm.K_c}, m_max=sub.arm.m_max,
                    noise=sub.noise)
    pe = hp.identify_pooled([wins[i] for i in acc], cfg,
                            [dict(zip(ests[i].names, ests[i].values)) for i in acc])
    t2 = time.monotonic()
    truth = hi.truth_values(sub.arm, hi.expected_K_q(sub.arm), sub.tau_q)
    print(f'subject {a.subject}, {a.tests} tests ({len(acc)} accepted), q_e {a.qe}, seed '
          f'{a.seed}: per-test fits {t1 - t0:.0f} s on {a.jobs} processes, pooled fit '
          f'{t2 - t1:.0f} s ({pe.iterations} iterations, converged {pe.converged})')
    print(f'  {"param":6s} {"truth":>8s} {"pooled":>8s} {"CR sd":>8s} {"sd %":>6s} '
          f'{"err/sd":>7s} {"per-test median":>16s}')
    for n in hp.POOLED:
        v, s = pe.value(n), pe.sd_of(n)
        med = float(np.median([ests[i].value(n) for i in acc]))
        print(f'  {n:6s} {truth[n]:8.4g} {v:8.4g} {s:8.3g} {100 * s / truth[n]:5.1f}% '
              f'{(v - truth[n]) / s:+7.2f} {med:16.4g}')
    for j, n in enumerate(hp.PER_TEST):
        m = pe.per_test[:, j].mean()
        print(f"  {n:6s} truth {truth[n]:.4g}, mean of the pooled fit's per-test values "
              f'{m:.4g} ({100 * (m / truth[n] - 1):+.1f} %)')


if __name__ == '__main__':
    main()
