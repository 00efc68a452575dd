"""Monte Carlo of SPEC A5's hardware identification: the Cramer-Rao sds against the spread.

Simulates ``--reps`` recordings of one model subject (SPEC A2 subject S, or ``unlike``)
at one offset force with independent seeds, identifies each (hardware_id.identify, from
the generic start), and prints per parameter the truth, the mean estimate, the bias in sd
units, the spread sigma_(n-1), the root-mean-square Cramer-Rao sd, and their ratio (1 if
the bound is right) with its 95 % interval (chi-square law of a sample variance); then
the time per recording and the projection for SPEC A5's 130 recordings on ``--jobs``
processes.

``--design`` prints the design check instead: the bound per recording with all eight
parameters free (what freeing K_e and K_c costs), with the six of SPEC A5, and both
readings of SPEC's noise (the sd of the coloured moment m_max q_w, the choice, or the sd
per 500 Hz sample of m_max w) against subject 3's run-to-run sigma (SPEC A2).

``--emg`` uses q_e from the simulated EMG (SRE and isometric calibration) instead of the
ideal q_e: what the EMG's own noise (an input error the model does not hold) does.

Usage: python bench/hardware_id_mc.py [S|unlike] [--reps 40] [--force 4.5] [--jobs 2]
       [--emg] [--design]
"""

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')   # small matrices: threads only cost

import argparse  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
from dataclasses import replace  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy.stats import chi2  # noqa: E402

from nms_nodes.science import hardware_id as hi  # noqa: E402
from nms_nodes.science import params as P  # noqa: E402
from nms_nodes.science import perturbation as pt  # noqa: E402

#: A subject unlike SPEC A2's four: heavier, stiffer muscle damping, softer skin damping.
UNLIKE = dict(B_m=1.2, K_pec=3.0, B_c=4.0, I_a=0.12, K_e=30.0, K_c=300.0)
#: SPEC A2: subject 3's run-to-run sigma.
S3_SIGMA = {'B_m': 0.241, 'K_pec': 5.39, 'B_c': 1.14, 'I_a': 0.0059}


def subject(key: str, noise: pt.NoiseModel = pt.NoiseModel()) -> pt.ModelSubject:
    hw = UNLIKE if key == 'unlike' else P.HARDWARE[int(key)]
    kw = dict(K_q=0.8, tau_q=0.1) if key == 'unlike' else {}
    return pt.ModelSubject(P.ArmParams(**hw), noise=noise, **kw)


def window(sub, force, seed, emg):
    rec = pt.simulate_test(sub, pt.TestSpec(0, force, 1, 0), np.random.default_rng(seed),
                           ideal_q_e=not emg, cardiac=emg)
    tl = rec.timeline
    return hi.data_window(rec.x_s, rec.m_s, rec.q_e, tl.rate_hz, tl.start, tl.stop)


def _one(args):
    key, force, seed, emg = args
    sub = subject(key)
    win = window(sub, force, seed, emg)
    t, c = time.perf_counter(), time.process_time()
    est = hi.identify(win, hi.Config(noise=sub.noise))
    return est, time.perf_counter() - t, time.process_time() - c


def monte_carlo(a):
    sub = subject(a.subject)
    truth = hi.truth_values(sub.arm, hi.expected_K_q(sub.arm), sub.tau_q)
    jobs = [(a.subject, a.force, 1000 + i, a.emg) for i in range(a.reps)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(a.jobs) as ex:
        out = list(ex.map(_one, jobs))
    wall = time.perf_counter() - t0
    ests = [e for e, _, _ in out]
    times = np.array([t for _, t, _ in out])
    cpu = np.array([c for _, _, c in out])
    V = np.array([e.values for e in ests])
    SD = np.array([e.sd for e in ests])
    n = len(ests)
    lo, hi_ = (np.sqrt(chi2.ppf(q, n - 1) / (n - 1)) for q in (0.025, 0.975))
    print(f'subject {a.subject}, offset {a.force:g} N, {n} recordings, q_e from '
          f'{"EMG" if a.emg else "the ideal calibration"}; {sum(e.accepted for e in ests)} '
          f'accepted, {sum(e.converged for e in ests)} converged')
    print(f'  {"param":6s} {"truth":>9s} {"mean":>9s} {"bias/sd":>8s} {"spread":>9s} '
          f'{"CR sd":>9s} {"ratio":>6s}  (95 % of ratio if CR is right: '
          f'{lo:.2f}-{hi_:.2f})')
    for i, name in enumerate(ests[0].names):
        cr = np.sqrt(np.mean(SD[:, i] ** 2))
        spread = V[:, i].std(ddof=1)
        bias = (V[:, i].mean() - truth[name]) / cr
        print(f'  {name:6s} {truth[name]:9.4g} {V[:, i].mean():9.4g} {bias:8.2f} '
              f'{spread:9.3g} {cr:9.3g} {spread / cr:6.2f}')
    print(f'  mean normalised innovation e^2/S: {np.mean([e.nis for e in ests]):.3f}')
    print(f'identify: {cpu.mean():.2f} s CPU per recording (min {cpu.min():.2f}, max '
          f'{cpu.max():.2f}; wall {times.mean():.2f}, with the load of the machine), '
          f'{np.mean([e.iterations for e in ests]):.1f} iterations; wall {wall:.1f} s for '
          f'{n} on {a.jobs} processes with simulation; 130 recordings: '
          f'~{130 * cpu.mean() / a.jobs:.0f} s of CPU per core on {a.jobs} cores')


def design(a):
    s3 = subject('3')
    wins = [window(s3, a.force, 2000 + i, False) for i in range(a.reps)]
    truth = hi.truth_values(s3.arm, hi.expected_K_q(s3.arm), s3.tau_q)
    print(f'Cramer-Rao bound per recording, subject 3, offset {a.force:g} N, Fisher '
          f'information averaged over {a.reps} simulated recordings')
    print('all eight free (K_e, K_c too):')
    print(hi.design_bound(wins, truth, hi.Config(noise=s3.noise), hi.ALL).text())
    for label, nz in (('SPEC noise read as the sd of the coloured moment m_max q_w = 2 Nm '
                       '(the choice)', pt.NoiseModel()),
                      ('SPEC noise read as the sd per 500 Hz sample of m_max w = 2 Nm',
                       pt.NoiseModel.per_sample(2.0))):
        sub = replace(s3, noise=nz)
        ws = [window(sub, a.force, 3000 + i, False) for i in range(a.reps)]
        b = hi.design_bound(ws, truth, hi.Config(noise=nz), hi.FREE)
        print(f'{label}: m_max w {nz.w_sd_per_sample():.3g} Nm per sample, m_max q_w sd '
              f'{nz.qw_sd:.3g} Nm, v {nz.v_sd:g} Nm per sample')
        print(b.text())
        print("  against subject 3's run-to-run sigma (SPEC A2): " + ', '.join(
            f'{k} {b.sd[b.names.index(k)]:.3g} / {v:g} = {b.sd[b.names.index(k)] / v:.2f}'
            for k, v in S3_SIGMA.items()))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('subject', nargs='?', default='3')
    ap.add_argument('--reps', type=int, default=40)
    ap.add_argument('--force', type=float, default=4.5)
    ap.add_argument('--jobs', type=int, default=2)
    ap.add_argument('--emg', action='store_true')
    ap.add_argument('--design', action='store_true')
    a = ap.parse_args()
    if a.design:
        design(a)
    else:
        monte_carlo(a)


if __name__ == '__main__':
    main()
