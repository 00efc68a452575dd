"""Issue 23: SPEC A5's identification on recordings from the graph's cores against the same
recordings' exact mechanics, paired, and against simulate_test.

Per test (the first N of subject S's protocol, seed + i per test), three recordings:

* G: the graph's cores in process (hardware.simulate_graph; the model subject with
  SPEC A5's noise, a silent EMG source: q_e is the ideal one, the same in all three);
* T: the same inputs -- the subject's q_m samples (linear between ticks, as the cores'
  stage values), the stick's command (continuous), the force sensor's noise v -- with the
  stick and arm integrated exactly (matrix exponential on ``--sub`` sub-steps per tick,
  each a first-order hold): the physics a real arm on a real stick gives at that sampling;
* S: simulate_test (exact per tick, command first-order hold; its own noise, so not
  paired).

Each is identified by hardware_id.identify on its data window; a test in which the stick
reached a limit in the window (its status flags; T has none) is left out, as ``nms identify
hardware`` skips it. Printed per parameter: the
mean relative error of each, and G - T paired: the mean difference in %, in standard errors
of the mean of the estimates (sigma_G / sqrt(N), the issue's unit), and in its own paired
standard error.

Usage: python bench/hardware_discretisation.py [--subject 3] [--tests 30] [--seed 1]
       [--jobs 2] [--sub 32] [--no-s] [--out results.json]
"""

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')   # small matrices: threads only cost

import argparse  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy import signal  # noqa: E402

from nms_msgs_py import PERTURBATION_STATE, STICK_STATE  # noqa: E402
from nms_nodes.graph import hardware as hw  # noqa: E402
from nms_nodes.graph import roll_tracking as rt  # noqa: E402
from nms_nodes.science import emg  # noqa: E402
from nms_nodes.science import hardware_id as hi  # noqa: E402
from nms_nodes.science import params as P  # noqa: E402
from nms_nodes.science import perturbation as pt  # noqa: E402
from nms_nodes.science.models import ADMITTANCE, arm_stick_ss, POSITION, ServoModel  # noqa: E402

RATE = 500.0
H = 1.0 / RATE
STICK = P.StickParams.from_table(1)
NAMES = ('B_m', 'I_a', 'K_pec', 'B_c')


class Silent:
    """An EMG source of zeros (q_e is taken from the subject's activation instead)."""

    kind, channels, rate_hz = 'model', emg.CHANNELS, 1000.0

    def start_run(self, n, seed):
        pass

    def read(self, n, activation=None):
        return np.zeros((n, 8))


def graph_test(sub: pt.ModelSubject, trial: hw.Trial, seed: int):
    """The cores' recording: x_s, m_meas, and the inputs the exact mechanics needs."""
    n = trial.n_ticks(RATE)
    run = rt.RunSpec(n, H, seed)
    subj = hw.HoldSubjectCore(sub, run, trial)
    stick = hw.PerturbationStickCore(STICK, run, trial, sub.noise.v_sd)
    cores = {'stick_servo': stick, 'arm_plant': hw.HwArmCore(sub.arm, run, trial),
             'nms_controller': subj, 'emg_acquisition': hw.EmgCore(Silent(), 2, run, trial)}
    out = hw.simulate_graph(cores, hw.block_sizes(8, 2), hw.planned_records(n, 2))
    x_s = out[hw.STICK_T][:n, STICK_STATE.index['x_s']]
    m_s = out[hw.PERT_T][:, PERTURBATION_STATE.index['m_meas']]
    tl = trial.timeline(RATE)
    a, b = tl.start - int(round(hi.BEFORE_S * RATE)), tl.stop + int(round(hi.AFTER_S * RATE))
    # a limit of the stick in the window: not the linear mechanics (and skipped by nms
    # identify hardware)
    limited = bool(out[hw.STICK_T][a:b, STICK_STATE.index['status']].any())
    return dict(x_s=x_s, m_s=m_s, q_m=subj.q_m[:n], a=subj.a[:n], v=stick.v[:n],
                x0=float(x_s[tl.start]), limited=limited)


def exact_mechanics(arm: P.ArmParams, trial: hw.Trial, q_m, x0: float, sub: int = 32):
    """(x_s, m_s) at the ticks of the stick (its command x0 + the test signal, continuous,
    in the test; the simulated stick with the servo's -M outside it) and the arm driven by
    q_m linear between ticks, integrated exactly on ``sub`` first-order-hold sub-steps per
    tick, from the equilibrium the cores start at."""
    n = len(q_m)
    tl = trial.timeline(RATE)
    M = trial.target_moment
    sig = pt.spec_test_signal(trial.signal)
    hs = H / sub
    frac = np.arange(sub + 1) / sub
    maps = {}
    for md in (ADMITTANCE, POSITION):
        ss = arm_stick_ss(arm, ServoModel.of(STICK, md))
        Phi, G0, G1 = pt.foh(ss.A, ss.B[:, [0, 2]], hs)
        # one tick as a map of x_k and the inputs at the sub + 1 sub-step points
        W = np.zeros((5, sub + 1, 2))
        Pj = np.eye(5)
        for j in reversed(range(sub)):   # x_k+1 = Phi^sub x_k + sum Phi^(sub-1-j) (...)
            W[:, j] += Pj @ G0
            W[:, j + 1] += Pj @ G1
            Pj = Pj @ Phi
        maps[md] = (Pj, W.reshape(5, -1))
    C = arm_stick_ss(arm, ServoModel.of(STICK, ADMITTANCE)).C[0]
    qs = q_m[:-1, None] + (q_m[1:] - q_m[:-1])[:, None] * frac[None, :]
    t = (np.arange(n - 1)[:, None] + frac[None, :]) * H
    us = np.full_like(t, -M)                 # admittance: the servo's offset moment
    test = slice(tl.start, tl.stop)
    us[test] = x0 + sig.x(t[test] - tl.start * H)
    U = np.stack((qs, us), axis=-1).reshape(n - 1, -1)
    modes = tl.mode()
    x = np.concatenate((hw.arm_equilibrium(arm, M), [0.0, 0.0]))
    X = np.empty((n, 5))
    for k in range(n):
        X[k] = x
        if k + 1 < n:
            Pk, Wk = maps[modes[k]]
            x = Pk @ x + Wk @ U[k]
    return X[:, 3], X @ C


def ideal_q_e(sub: pt.ModelSubject, a) -> np.ndarray:
    """q_e as a noise-free EMG and an exact calibration give it (simulate_test's
    ``ideal_q_e``)."""
    sos = signal.butter(emg.SRE_ORDER, emg.SRE_CUTOFF_HZ, fs=RATE, output='sos')
    q_ideal = signal.sosfilt(sos, a, zi=signal.sosfilt_zi(sos) * a[0])[0]
    return q_ideal * sub.K_q * pt.isometric_gain(sub.arm) / sub.arm.m_max


def _fit(x_s, m_s, q_e, trial):
    tl = trial.timeline(RATE)
    est = hi.identify(hi.data_window(x_s, m_s, q_e, RATE, tl.start, tl.stop))
    return [est.value(k) for k in NAMES] + [float(est.accepted)]


def one_test(args):
    which, spec, seed, sub_steps, with_s = args
    arm = P.ArmParams(**(P.HARDWARE[which]))
    sub = pt.ModelSubject(arm)
    trial = hw.Trial('test', spec.index, spec.offset_force, spec.signal, spec.repetition)
    g = graph_test(sub, trial, seed)
    q_e = ideal_q_e(sub, g['a'])
    out = {'G': _fit(g['x_s'], g['m_s'], q_e, trial), 'limited': g['limited']}
    x_t, m_t = exact_mechanics(arm, trial, g['q_m'], g['x0'], sub_steps)
    out['T'] = _fit(x_t, m_t + g['v'], q_e, trial)
    if with_s:
        rec = pt.simulate_test(sub, pt.TestSpec(spec.index, spec.offset_force, spec.signal,
                                                spec.repetition),
                               np.random.default_rng(seed), ideal_q_e=True, cardiac=False)
        tl = trial.timeline(RATE)
        est = hi.identify(hi.data_window(rec.x_s, rec.m_s, rec.q_e, RATE, tl.start, tl.stop))
        out['S'] = [est.value(k) for k in NAMES] + [float(est.accepted)]
    return out


def table(res: dict, truth: dict) -> str:
    G, T = np.array(res['G']), np.array(res['T'])
    limited = np.array(res['limited'])
    ok = (G[:, -1] > 0) & (T[:, -1] > 0) & ~limited
    n = int(ok.sum())
    lines = [f'{n} of {len(G)} accepted by G and T, the stick within its limits '
             f'({int(limited.sum())} limited)',
             '| param | truth | G err | T err | S err | G - T | (G - T) / se | paired se |',
             '|---|---|---|---|---|---|---|---|']
    S = np.array(res['S']) if 'S' in res else None
    for i, name in enumerate(NAMES):
        tv = truth[name]
        g, t = G[ok, i], T[ok, i]
        d = g - t
        se = np.std(g, ddof=1) / np.sqrt(n)
        s_err = ''
        if S is not None:
            s = S[S[:, -1] > 0, i]
            s_err = f'{100 * (s.mean() / tv - 1):+.2f} %'
        lines.append(f'| {name} | {tv:.4g} | {100 * (g.mean() / tv - 1):+.2f} % | '
                     f'{100 * (t.mean() / tv - 1):+.2f} % | {s_err} | '
                     f'{100 * d.mean() / tv:+.3f} % | {d.mean() / se:+.2f} | '
                     f'{100 * np.std(d, ddof=1) / np.sqrt(n) / tv:.3f} % |')
    return '\n'.join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--subject', type=int, default=3)
    ap.add_argument('--tests', type=int, default=30)
    ap.add_argument('--seed', type=int, default=1)
    ap.add_argument('--jobs', type=int, default=2)
    ap.add_argument('--sub', type=int, default=32)
    ap.add_argument('--no-s', action='store_true', help='skip simulate_test (S)')
    ap.add_argument('--out', help='write the estimates as JSON')
    a = ap.parse_args()
    specs = pt.protocol(a.seed)[:a.tests]
    jobs = [(a.subject, s, a.seed + i, a.sub, not a.no_s) for i, s in enumerate(specs)]
    t0 = time.time()
    with ProcessPoolExecutor(a.jobs) as ex:
        rows = list(ex.map(one_test, jobs))
    res = {k: [r[k] for r in rows] for k in rows[0]}
    arm = P.ArmParams(**P.HARDWARE[a.subject])
    truth = hi.truth_values(arm, hi.expected_K_q(arm), 0.05)
    print(f'subject {a.subject}, {a.tests} tests, seed {a.seed}, {time.time() - t0:.0f} s')
    print(table(res, truth))
    if a.out:
        with open(a.out, 'w') as f:
            json.dump({'args': vars(a), 'names': NAMES, **res}, f)


if __name__ == '__main__':
    main()
