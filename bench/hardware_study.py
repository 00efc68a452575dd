"""Issue 12's accuracy claims on full SPEC A5 sessions simulated through the graph's cores.

For each subject (SPEC A2's four and ``unlike``, a subject whose values differ from all
four: bench/hardware_id_mc.py's UNLIKE, K_q 0.8, tau_q 0.1, given as a subject file made
here), the session of config/experiments/hardware_perturbation.yaml -- 9 isometric
calibration holds, then 13 offset forces x 2 signals x 5 repetitions = 130 tests in the
protocol's seeded order -- is simulated run by run with the in-process reference of the
node graph (``nms_nodes.graph.reference_simulation``: the nodes' own cores and parameters,
the records the lock-step graph reproduces bit for bit; run r's seed is seed + r - 1, as
the orchestrator's), on ``--jobs`` processes, and written as one bag per run with a
manifest of the orchestrator's fields (test/helpers_hw_bags.write_bag). The session is
then identified by the real path, ``nms identify hardware DIR --out r.json --jobs N``
(raw EMG -> cardiac removal -> SRE -> the session's isometric calibration -> q_e; the
filter-error ML fit per test), and per subject and parameter this prints the truth, the
Table-2 mean, its relative error, its error in standard errors of the mean (sigma /
sqrt(n)), the spread sigma_(n-1) over the tests, the root-mean-square Cramer-Rao sd and
their ratio (1 if the reported sd is right; the 95 % band of the ratio for n tests if it
is, from the chi-square law of a sample variance).

Targets (issue 12, "Done when"): the means of B_m, I_a, K_pec, B_c within 10 % of the
truth; sigma / CR sd within a factor 1.5; 130 recordings identified in under 2 minutes.
K_q's truth is what the isometric calibration makes of it (hardware_id.expected_K_q:
1 + K_pec / K_c, whatever the subject's own K_q), tau_q's the subject's.

Usage: python bench/hardware_study.py [1 2 3 4 unlike] [--jobs 2] [--seed 1]
       [--tests 130] [--keep DIR]
"""

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')   # small matrices: threads only cost

import argparse  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import uuid  # noqa: E402

import numpy as np  # noqa: E402
from scipy.stats import chi2  # noqa: E402
import yaml  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'test'))

from helpers_hw_bags import write_bag  # noqa: E402
from nms_nodes import config as C  # noqa: E402
from nms_nodes.graph import reference_simulation  # noqa: E402
from nms_nodes.science import hardware_id as hi  # noqa: E402
from nms_nodes.science import params as P  # noqa: E402

HW_FILE = C.config_dir() / 'experiments' / 'hardware_perturbation.yaml'
#: bench/hardware_id_mc.py's subject unlike SPEC A2's four, with its own K_q and tau_q.
UNLIKE = dict(B_m=1.2, K_pec=3.0, B_c=4.0, I_a=0.12, K_e=30.0, K_c=300.0)
UNLIKE_SOFTWARE = dict(K_q=0.8, tau_q=0.1)
#: The accuracy target applies to these (issue 12).
TARGET = ('B_m', 'I_a', 'K_pec', 'B_c')
REL_TARGET, RATIO_TARGET, TIME_TARGET_S = 0.10, 1.5, 120.0


def unlike_subject_file(where: Path) -> Path:
    """subject3.yaml with UNLIKE's hardware, as ``unlike.yaml`` in ``where``."""
    data = yaml.safe_load((C.config_dir() / 'subjects' / 'subject3.yaml').read_text())
    data['name'] = 'unlike'
    data['hardware'] = dict(UNLIKE)
    path = Path(where) / 'unlike.yaml'
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def experiment(key: str, seed: int, tests: int, where: Path):
    """The session's Experiment: the configured one for subject ``key``, seed ``seed``."""
    sets = ['domain_id=0', f'seed={seed}']
    if key == 'unlike':
        sets.append(f'subject={unlike_subject_file(where)}')
        sets += [f'nodes.nms_controller.{k}={v}' for k, v in UNLIKE_SOFTWARE.items()]
    else:
        sets.append(f'subject=subject{key}')
    exp = C.load_experiment(HW_FILE, sets)
    trials = exp.trials()
    holds = [t for t in trials if t.kind == 'calibration']
    return exp, holds + [t for t in trials if t.kind == 'test'][:tests]


def manifest(exp, params: dict, trial, run: int, runs: int, seed: int, n_ticks: int,
             wall: float) -> dict:
    """The orchestrator's manifest fields that a recording's readers use."""
    v = exp.values
    return {
        'format': 'nms-run-manifest/2', 'experiment': v['experiment'],
        'description': v['description'], 'run': run, 'run_name': f'run{run:02d}',
        'runs': runs, 'seed': seed, 'run_id': uuid.uuid4().hex, 'started_at': time.time(),
        'clock': 'lockstep', 'n_ticks': n_ticks, 'rate_hz': v['rate_hz'],
        'trial': trial.as_dict(), 'wall_s': wall, 'records_lost': 0, 'aborted': None,
        'safe_state': None, 'estop': None,
        'note': 'simulated by bench/hardware_study.py: reference_simulation, not the graph',
        'config': {'experiment': v, 'subject': exp.subject_values,
                   'subject_file': str(exp.subject_path), 'experiment_file': str(HW_FILE),
                   'node_parameters': params},
    }


def _simulate(job) -> tuple[float, float]:
    """Worker: one run through the reference, written as a bag. (simulation s, write s)."""
    exp, params, trial, run, runs, seed, bag = job
    n = trial.n_ticks(exp.values['rate_hz'])
    t0 = time.perf_counter()
    recs = reference_simulation(params, n, seed, exp.values['block_ticks'], trial.as_dict())
    t1 = time.perf_counter()
    write_bag(bag, recs, json.loads(json.dumps(
        manifest(exp, params, trial, run, runs, seed, n, t1 - t0), default=str)),
        block=exp.values['block_ticks'])
    return t1 - t0, time.perf_counter() - t1


def simulate_session(exp, trials, out: Path, jobs: int) -> dict:
    params = C.node_parameters(exp)
    seed = exp.values['seed']
    work = [(exp, params, t, r, len(trials), seed + r - 1, out / f'run{r:02d}')
            for r, t in enumerate(trials, 1)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(jobs) as ex:
        times = list(ex.map(_simulate, work))
    sim_s = sum(t[0] for t in times)
    return {'wall_s': time.perf_counter() - t0, 'sim_cpu_s': sim_s,
            'write_s': sum(t[1] for t in times),
            'simulated_s': sum(t.n_ticks(exp.values['rate_hz']) for t in trials)
            / exp.values['rate_hz']}


def identify(out: Path, jobs: int) -> tuple[dict, float]:
    """``nms identify hardware`` on the session, as a user runs it: (results, wall s)."""
    res = out.parent / f'{out.name}.json'
    t0 = time.perf_counter()
    p = subprocess.run([str(ROOT / '.venv' / 'bin' / 'nms'), 'identify', 'hardware',
                        str(out), '--out', str(res), '--jobs', str(jobs),
                        '--table', str(out.parent / f'{out.name}.csv')],
                       capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f'nms identify hardware failed ({p.returncode}): {p.stderr}')
    return json.loads(res.read_text()), wall


def truth(exp) -> dict:
    s = exp.subject_values
    arm = P.ArmParams(**{k: s[k] for k in ('I_a', 'B_m', 'K_pec', 'B_c', 'K_e', 'K_c')})
    tau_q = C.node_parameters(exp)['nms_controller']['tau_q']
    return hi.truth_values(arm, hi.expected_K_q(arm), tau_q)


def table(key: str, exp, res: dict, sim: dict, wall_id: float) -> tuple[list[str], dict]:
    sub, = res['subjects'].values()
    tv = truth(exp)
    n = sub['n_accepted']
    lo, hi_ = (np.sqrt(chi2.ppf(q, n - 1) / (n - 1)) for q in (0.025, 0.975))
    lines = [f'subject {key}: {sub["n_recordings"]} tests, {n} accepted, '
             f'{sub["n_rejected"]} rejected, {sub["n_skipped"]} skipped; simulated '
             f'{sim["simulated_s"]:.0f} s in {sim["wall_s"]:.0f} s wall '
             f'({sim["sim_cpu_s"]:.0f} s in the reference, {sim["write_s"]:.0f} s writing '
             f'bags); nms identify hardware {wall_id:.1f} s wall '
             f'({res["wall_s"]:.1f} s inside, {res["cpu_s"]:.0f} s CPU in the fits, '
             f'{res["jobs"]} jobs)',
             '| param | truth | mean | rel. err | err/se | sigma | CR sd (rms) | ratio |'
             ' ratio 95 % if CR right |', '|---|---|---|---|---|---|---|---|---|']
    verdict = {}
    for p in hi.FREE:
        t = sub['table2'][p]
        rel = (t['mean'] - tv[p]) / tv[p]
        se = t['sigma'] / np.sqrt(t['n'])
        ratio = t['sigma'] / t['cr_sd']
        lines.append(f'| {p} | {tv[p]:.4g} | {t["mean"]:.4g} | {100 * rel:+.1f} % | '
                     f'{(t["mean"] - tv[p]) / se:+.1f} | {t["sigma"]:.3g} | '
                     f'{t["cr_sd"]:.3g} | {ratio:.2f} | {lo:.2f}-{hi_:.2f} |')
        verdict[p] = {'rel': rel, 'ratio': ratio, 'truth': tv[p], 'mean': t['mean'],
                      'sigma': t['sigma'], 'cr_sd': t['cr_sd'], 'n': t['n']}
    lines += per_recording(res, tv)
    return lines, verdict


def per_recording(res: dict, tv: dict, names=('K_q', 'tau_q')) -> list[str]:
    """What one recording says of K_q and tau_q: the median estimate and the median of
    each recording's own Cramer-Rao sd against the truth (a bound near or above the value:
    the parameter is not determined by one recording, the estimates are heavy-tailed and
    their mean and sigma say nothing)."""
    acc = [r for r in res['recordings'] if r['status'] == 'accepted']
    out = []
    for p in names:
        v = np.array([r['estimates'][p]['value'] for r in acc])
        sd = np.array([r['estimates'][p]['cramer_rao_sd'] for r in acc])
        q1, q3 = np.percentile(v, [25, 75])
        out.append(f'{p} per recording: median {np.median(v):.3g} (truth {tv[p]:.3g}, '
                   f'quartiles {q1:.3g}-{q3:.3g}); its own CR sd: median {np.median(sd):.3g} '
                   f'= {np.median(sd) / tv[p]:.2g} x the truth, above half the truth in '
                   f'{np.mean(sd > 0.5 * tv[p]):.0%} of the recordings')
    return out


def tabulate(base: Path, keys) -> None:
    """The per-recording lines again from a kept run's results (``--keep DIR``)."""
    for i, key in enumerate(keys):
        res = base / f'session_{key}.json'
        if not res.exists():
            continue
        exp, _ = experiment(key, 1, 0, base)
        print(f'subject {key}:')
        print('\n'.join(per_recording(json.loads(res.read_text()), truth(exp))))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('subjects', nargs='*', default=['1', '2', '3', '4', 'unlike'])
    ap.add_argument('--jobs', type=int, default=2)
    ap.add_argument('--seed', type=int, default=1,
                    help="subject i's session (0-based) has seed SEED + 1000 i")
    ap.add_argument('--tests', type=int, default=130)
    ap.add_argument('--keep', help='write the sessions here (kept) instead of a temporary '
                    'directory')
    ap.add_argument('--tabulate', metavar='DIR', help="no simulation: the per-recording "
                    "K_q and tau_q lines from a kept run's results in DIR")
    a = ap.parse_args()
    if a.tabulate:
        tabulate(Path(a.tabulate), a.subjects)
        return
    print(f'{time.strftime("%Y-%m-%d %H:%M")}, load average '
          f'{" ".join(f"{x:.2f}" for x in os.getloadavg())}, {os.cpu_count()} cores')
    misses = []
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(a.keep) if a.keep else Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        id_walls = []
        for i, key in enumerate(a.subjects):
            exp, trials = experiment(key, a.seed + 1000 * i, a.tests, base)
            out = base / f'session_{key}'
            sim = simulate_session(exp, trials, out, a.jobs)
            res, wall_id = identify(out, a.jobs)
            id_walls.append(wall_id)
            lines, verdict = table(key, exp, res, sim, wall_id)
            print('\n'.join(lines), flush=True)
            for p, v in verdict.items():
                if p in TARGET and abs(v['rel']) > REL_TARGET:
                    misses.append(f'{key} {p}: mean {100 * v["rel"]:+.1f} % from the truth')
                if not 1 / RATIO_TARGET <= v['ratio'] <= RATIO_TARGET:
                    misses.append(f'{key} {p}: sigma / CR sd {v["ratio"]:.2f}')
            print()
    print(f'nms identify hardware on {a.tests} recordings: '
          + ', '.join(f'{w:.0f}' for w in id_walls) + f' s (target < {TIME_TARGET_S:.0f} s)')
    print('misses: ' + ('; '.join(misses) if misses else 'none'))


if __name__ == '__main__':
    main()
