"""Lock-step speed of a stick-perturbation session (SPEC A5) through the real node graph.

Runs ``nms experiment config/experiments/hardware_perturbation.yaml`` as a user would,
with a short session by default (``--holds`` calibration holds of the configured length
and one repetition of one signal at the 13 offset forces: 3 holds + 13 tests), then reads
the runs' manifests and prints per kind of run (hold, test) the simulated seconds over the
wall seconds of the run itself (from "go" to the last record), the overhead between runs
(the next run's ``started_at`` minus this one's ``started_at + wall_s``: closing the bag,
the manifest, preparing and arming the next run), the graph's start-up (the command's
start to the first run's "go") and shutdown (the last run's end to the command's exit);
then the projection for the full session of the experiment file (9 holds + 130 tests)
from these figures, and for comparison the in-process reference's time for one test
(``nms_nodes.graph.reference_simulation``, the same cores without the graph).

Usage: python bench/hardware_session.py [--holds 3] [--keep DIR] [--set KEY=VALUE ...]
"""

import argparse
import json
import os
from pathlib import Path
import subprocess
import tempfile
import time

import numpy as np

from nms_nodes import config as C
from nms_nodes.graph import reference_simulation

ROOT = Path(__file__).resolve().parents[1]
HW_FILE = C.config_dir() / 'experiments' / 'hardware_perturbation.yaml'


def short_session(holds: int) -> list[str]:
    moments = ', '.join(f'{m:g}' for m in np.linspace(-8.0, 8.0, holds))
    return [f'calibration_moments_nm=[{moments}]',
            'repetitions=1', 'signals=[1]']


def run_session(out: Path, sets: list[str]) -> tuple[float, float, str]:
    """``nms experiment``: (Unix time at the command's start, at its end, stdout)."""
    args = [str(ROOT / '.venv' / 'bin' / 'nms'), 'experiment', str(HW_FILE), '--out',
            str(out)]
    for s in sets:
        args += ['--set', s]
    t0 = time.time()
    p = subprocess.run(args, capture_output=True, text=True)
    t1 = time.time()
    if p.returncode != 0:
        raise SystemExit(f'nms experiment failed ({p.returncode}): {p.stderr}')
    return t0, t1, p.stdout


def reference_test_s(sets: list[str]) -> tuple[float, float]:
    """(wall s of the in-process reference for the session's first test, its simulated s)."""
    exp = C.load_experiment(HW_FILE, ['domain_id=0', *sets])
    params = C.node_parameters(exp)
    r, trial = next((r, t) for r, t in enumerate(exp.trials(), 1) if t.kind == 'test')
    n = trial.n_ticks(exp.values['rate_hz'])
    t0 = time.perf_counter()
    reference_simulation(params, n, exp.values['seed'] + r - 1, exp.values['block_ticks'],
                         trial.as_dict())
    return time.perf_counter() - t0, n / exp.values['rate_hz']


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--holds', type=int, default=3)
    ap.add_argument('--keep', help='write the session here (kept)')
    ap.add_argument('--set', action='append', default=[], dest='sets')
    a = ap.parse_args()
    sets = short_session(a.holds) + a.sets
    print(f'{time.strftime("%Y-%m-%d %H:%M")}, load average '
          f'{" ".join(f"{x:.2f}" for x in os.getloadavg())}, {os.cpu_count()} cores; '
          f'--set {" ".join(sets)}')
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(a.keep) if a.keep else Path(tmp) / 'session'
        t_start, t_end, stdout = run_session(out, sets)
        ms = [json.loads((d / 'manifest.json').read_text()) for d in sorted(out.glob('run*'))]
    full = C.load_experiment(HW_FILE, ['domain_id=0'])
    lines = [ln for ln in stdout.splitlines() if ln.startswith('graph connected')]
    kinds = {}
    for m in ms:
        k = kinds.setdefault(m['trial']['kind'], {'sim': [], 'wall': []})
        k['sim'].append(m['n_ticks'] / m['rate_hz'])
        k['wall'].append(m['wall_s'])
    gaps = np.array([b['started_at'] - (a_['started_at'] + a_['wall_s'])
                     for a_, b in zip(ms, ms[1:])])
    startup = ms[0]['started_at'] - t_start
    shutdown = t_end - (ms[-1]['started_at'] + ms[-1]['wall_s'])
    sim_total = sum(m['n_ticks'] / m['rate_hz'] for m in ms)
    counts = ', '.join(f'{len(v["sim"])} {k}' for k, v in kinds.items())
    print(f'{len(ms)} runs ({counts}), '
          f'{sim_total:.1f} s simulated in {t_end - t_start:.1f} s wall: '
          f'{sim_total / (t_end - t_start):.2f}x real time overall'
          + (f'; {lines[0]}' if lines else ''))
    print('| run kind | runs | simulated s each | wall s each (mean, min-max) | sim s / wall s |')
    print('|---|---|---|---|---|')
    for k, v in kinds.items():
        s, w = np.array(v['sim']), np.array(v['wall'])
        print(f'| {k} | {len(s)} | {s.mean():.2f} | {w.mean():.2f} ({w.min():.2f}-'
              f'{w.max():.2f}) | {s.sum() / w.sum():.2f}x |')
    print(f'between runs: {gaps.mean():.2f} s mean ({gaps.min():.2f}-{gaps.max():.2f}) over '
          f'{len(gaps)} gaps; start-up (command to the first go) {startup:.1f} s, shutdown '
          f'(last run end to exit) {shutdown:.1f} s')
    trials = full.trials()
    rate = full.values['rate_hz']
    proj = startup + shutdown + (len(trials) - 1) * gaps.mean()
    for t in trials:
        v = kinds.get(t.kind) or kinds['test']
        proj += t.n_ticks(rate) / rate / (sum(v['sim']) / sum(v['wall']))
    sim_full = sum(t.n_ticks(rate) for t in trials) / rate
    print(f'full session ({sum(t.kind == "calibration" for t in trials)} holds + '
          f'{sum(t.kind == "test" for t in trials)} tests, {sim_full:.0f} s simulated): '
          f'projected {proj:.0f} s wall ({proj / 60:.1f} min, {sim_full / proj:.2f}x real '
          f'time), of it {(len(trials) - 1) * gaps.mean():.0f} s between runs')
    ref, ref_sim = reference_test_s(sets)
    w_test = np.mean(kinds['test']['wall'])
    print(f'in-process reference of one test ({ref_sim:.2f} s simulated): {ref:.2f} s, '
          f'{ref_sim / ref:.1f}x real time; the graph takes {w_test / ref:.1f}x as long')


if __name__ == '__main__':
    main()
