"""``nms identify hardware``: stick-perturbation bags -> per-recording ML estimates -> Table 2.

SPEC A5. A session is the runs of one orchestrator output directory (one bag per run):
first the isometric calibration holds (PERTURBATION_STATE phase 3), then the tests. Per
session the EMG calibration is fitted from the holds -- per hold the mean SRE of the
cleaned raw EMG over its last 3/4 and the mean measured moment ``m_meas`` (not the target),
then :func:`~nms_nodes.science.emg.calibrate`. Per test: the raw EMG (at its own rate, an
integer multiple of the servo's) has the heartbeat removed
(:func:`~nms_nodes.science.emg.remove_cardiac`), is rectified and smoothed at the raw rate,
sampled at the servo ticks, and mapped by the session's calibration to q_e; with the
stick's x_s and the force sensor's m_meas as m_s it gives SPEC A5's data window, and
:func:`~nms_nodes.science.hardware_id.identify` estimates B_m, I_a, K_pec, B_c, K_q, tau_q
with K_e, K_c fixed at the values the subject file gave the arm (the manifest's arm_plant
parameters; m_max too). The online envelope on ``/nms/emg/envelope`` (no cardiac removal)
and the model subject's ``/nms/subject/state`` (ground truth) are not used.

A recording that cannot be identified -- not a bag, another experiment, a missing topic
or EMG, a bag cut short, the stick at a limit (or in its safe state) inside the data
window, a session without calibration holds -- is reported with a one-line reason and
skipped; the batch goes on. Estimates with a negative B_m, I_a, K_pec, B_c or tau_q are
rejected (SPEC A5) and counted. The tests are identified in parallel processes (``jobs``).

Why the filter is hand-written (:mod:`nms_nodes.science.hardware_id`) and not statsmodels'
state-space models (statsmodels is a dependency already, for Study B): statsmodels'
``MLEModel`` would serve the Kalman filter and the likelihood -- its representation takes
time-varying matrices and a state intercept (known inputs enter as one), a known initial
state, a tolerance after which the filter runs with the steady gain, and Harvey's
information matrix from numerical derivatives of the innovations. The stick's mode switch
is no obstacle either: the estimation model takes the measured x_s as its input, so the
servo's mode never enters it. What it does not give is the rest of the estimator: the model
is continuous (SPEC A2) and must be discretised exactly with the stick's cubic-Hermite and
the EMG's linear hold, per parameter set, which stays ours; the constant offset of m_s that
the mean subtraction leaves would be one more parameter (here it is profiled out in
closed form); and ``MLEModel.fit`` hands the likelihood to scipy's optimisers (L-BFGS by
default, or Newton with a numerical Hessian), not to Fisher scoring with Levenberg-
Marquardt step control, the hardware-first stage and the grid of starts that keep these
fits out of their local maxima. The filter itself is 80 lines, batched over the 13
parameter sets of each central-difference gradient in one pass, and tested against the
dense Gaussian likelihood (test_hardware_id.py); a statsmodels version would wrap the
same discretisation and optimiser around a different filter, for no gain we could show.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
import json
import math
import os
from pathlib import Path
import sys
import time

import numpy as np

from nms_nodes import __version__
from nms_nodes.errors import BagError, IdentificationError, NmsError

__all__ = ['EXPERIMENT', 'hardware_for', 'identify_sessions', 'load_run', 'REQUIRED_TOPICS',
           'run_identify', 'Session', 'subject_name', 'summary_text', 'TABLE_PARAMS',
           'write_report', 'write_table']

EXPERIMENT = 'hardware_perturbation'
STICK_T, PERT_T, EMG_RAW_T = '/nms/stick/state', '/nms/perturbation/state', '/nms/emg/raw'
#: Topics the identification reads (the online envelope and the subject's truth are not).
REQUIRED_TOPICS = (STICK_T, PERT_T, EMG_RAW_T)
#: Table 2's parameters (SPEC A5), in its order.
TABLE_PARAMS = ('B_m', 'I_a', 'K_pec', 'B_c', 'K_q', 'tau_q')
#: PERTURBATION_STATE phases.
RUN_IN, TEST, RUN_OUT, HOLD = 0, 1, 2, 3
_STATUS_BITS = ((1, 'position'), (2, 'velocity'), (4, 'moment'), (8, 'acceleration'),
                (16, 'moment rate'), (32, 'safe state'))
#: A calibration hold's mean is taken over its last 3/4 (SPEC A5's isometric calibration).
HOLD_USED = 0.75


def _first(exc) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]


def subject_name(m: dict) -> str:
    """A run's subject: its subject file's name without a ``_stickN`` suffix (as
    ``nms identify roll-tracking`` labels it), else the experiment's ``subject`` key."""
    cfg = m.get('config') if isinstance(m.get('config'), dict) else {}
    exp = cfg.get('experiment') if isinstance(cfg.get('experiment'), dict) else {}
    if exp.get('person'):  # a person: their identifier, not the model's subject file
        return str(exp.get('participant') or 'person')
    sf = cfg.get('subject_file')
    if isinstance(sf, str) and sf:
        return Path(sf).stem.split('_stick')[0]
    sub = (cfg.get('experiment') or {}).get('subject') if isinstance(
        cfg.get('experiment'), dict) else None
    if isinstance(sub, str) and sub:
        return Path(sub).stem.split('_stick')[0]
    return 'unknown'


def _param(bag, m: dict, node: str, key: str, default=None) -> float:
    try:
        v = m['config']['node_parameters'][node][key]
    except (KeyError, TypeError):
        if default is not None:
            return default
        raise BagError(f'{bag}: manifest.json has no config.node_parameters.{node}.{key}')
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise BagError(f'{bag}: manifest.json: config.node_parameters.{node}.{key}={v!r} '
                       f'is not a number')
    return float(v)


def _consecutive(bag, topic: str, ticks: np.ndarray, n: int) -> None:
    """Records of ticks 0..n-1 each once: a gap or a short topic is a damaged bag."""
    if len(ticks) < n or not np.array_equal(ticks[:n], np.arange(n)):
        have = len(ticks)
        gap = np.flatnonzero(ticks[:min(have, n)] != np.arange(min(have, n)))
        where = f'from tick {int(gap[0])}' if len(gap) else f'after {have} of {n} ticks'
        raise BagError(f'{bag}: {topic}: records missing {where} (a bag cut short?)')


def load_run(bag: Path) -> dict:
    """One run's bag, read and its EMG cleaned: a dict with ``kind`` 'calibration' (its
    holds' mean SRE and moment) or 'test' (x_s, m_s, SRE at the ticks, status, the window's
    ticks and the test's protocol fields). BagError/IdentificationError, one line, for a
    run that cannot be used."""
    from nms_msgs_py import EMG_RAW, EMG_SLOTS, PERTURBATION_STATE, STICK_STATE
    from nms_nodes.bag import manifest, read_records
    from nms_nodes.science import emg
    bag = Path(bag)
    m = manifest(bag)
    if m is None:
        raise BagError(f'{bag}: no manifest.json (not recorded by nms?)')
    if m.get('experiment') != EXPERIMENT:
        raise IdentificationError(f'{bag}: experiment {m.get("experiment")!r} is not '
                                  f'{EXPERIMENT}')
    if m.get('aborted'):
        raise IdentificationError(f'{bag}: run was aborted ({_first(m["aborted"])})')
    rate = m.get('rate_hz')
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not rate > 0:
        raise BagError(f'{bag}: manifest.json: rate_hz={rate!r} is not a rate')
    rate = float(rate)
    K_e, K_c = _param(bag, m, 'arm_plant', 'K_e'), _param(bag, m, 'arm_plant', 'K_c')
    m_max = _param(bag, m, 'arm_plant', 'm_max')
    recs = read_records(bag, REQUIRED_TOPICS)
    missing = [t for t in REQUIRED_TOPICS if t not in recs or not len(recs[t])]
    if missing:
        what = 'no EMG' if missing == [EMG_RAW_T] else 'not a stick-perturbation run'
        raise BagError(f'{bag}: no {", ".join(missing)} in this bag ({what})')
    pe, st, raw = recs[PERT_T], recs[STICK_T], recs[EMG_RAW_T]
    n = len(pe)
    _consecutive(bag, PERT_T, pe[:, 0], n)
    _consecutive(bag, STICK_T, st[:, 0], n)
    P = PERTURBATION_STATE.index
    phase = pe[:, P['phase']]
    slots = raw[:, 2:2 + EMG_SLOTS]
    used = np.flatnonzero(~np.all(np.isnan(slots), axis=0))
    if not len(used):
        raise IdentificationError(f'{bag}: {EMG_RAW_T}: every EMG channel is NaN (no EMG '
                                  f'recorded)')
    names = m.get('config', {}).get('node_parameters', {}).get('emg_acquisition', {}) \
        .get('channels') if isinstance(m.get('config'), dict) else None
    if not isinstance(names, list) or len(names) < used[-1] + 1:
        names = list(emg.CHANNELS)
    channels = [names[i] for i in used]
    unknown = [c for c in channels if c not in emg.ROTATION_SIGN]
    if unknown:
        raise IdentificationError(f'{bag}: EMG channel {unknown[0]!r} has no rotation sign '
                                  f'(known: {", ".join(emg.CHANNELS)})')
    j, t = raw[:, 0], raw[:, 1]
    k = np.flatnonzero(t > 0)
    raw_rate = float(np.median(j[k] / t[k])) if len(k) else 0.0
    ratio = int(round(raw_rate / rate))
    if ratio < 1 or abs(raw_rate - ratio * rate) > 1e-6 * raw_rate:
        raise BagError(f'{bag}: {EMG_RAW_T}: raw rate {raw_rate:g} Hz is not an integer '
                       f'multiple of the servo rate {rate:g} Hz')
    _consecutive(bag, EMG_RAW_T, j, (n - 1) * ratio + 1)
    x = slots[:(n - 1) * ratio + 1][:, used]
    if not np.all(np.isfinite(x)):
        raise IdentificationError(f'{bag}: {EMG_RAW_T}: EMG not finite in a used channel')
    card = raw[:len(x), EMG_RAW.index['cardiac']]
    if np.all(np.isfinite(card)) and np.any(card != 0):
        x = emg.remove_cardiac(x, card, raw_rate)
    sre = emg.smoothed_rectified(x, raw_rate)[::ratio]                 # at the ticks
    m_s = pe[:, P['m_meas']]
    base = {'bag': str(bag), 'session': str(bag.resolve().parent), 'subject': subject_name(m),
            'rate_hz': rate, 'K_e': K_e, 'K_c': K_c, 'm_max': m_max, 'channels': channels,
            'run': m.get('run'),
            # the truth of a model subject (a person's is unknown)
            'subject_file_values': None if m.get('person') else {
                key: m['config']['node_parameters']['arm_plant'].get(key)
                for key in ('B_m', 'I_a', 'K_pec', 'B_c', 'K_e', 'K_c')}}
    if np.all(phase == HOLD):
        holds = []
        for h in np.unique(pe[:, P['test']]):
            idx = np.flatnonzero(pe[:, P['test']] == h)
            idx = idx[int(round(len(idx) * (1 - HOLD_USED))):]
            holds.append((sre[idx].mean(axis=0), float(m_s[idx].mean()),
                          float(pe[idx[0], P['target_moment']])))
        return {**base, 'kind': 'calibration', 'holds': holds}
    inside = np.flatnonzero(phase == TEST)
    if not len(inside):
        raise IdentificationError(f'{bag}: no test signal (phase 1) and no calibration hold '
                                  f'(phase 3) in {n} ticks (a run cut short?)')
    start, stop = int(inside[0]), int(inside[-1]) + 1
    if stop - start != len(inside):
        raise IdentificationError(f'{bag}: the test signal is not one stretch of ticks')
    if stop >= n:
        raise BagError(f'{bag}: the recording ends inside the test signal (tick {n}: cut '
                       f'short?)')
    row = pe[start]
    return {**base, 'kind': 'test', 'x_s': st[:n, STICK_STATE.index['x_s']],
            'm_s': m_s, 'sre': sre[:n], 'status': st[:n, STICK_STATE.index['status']],
            'start': start, 'stop': stop, 'test': int(row[P['test']]),
            'offset_force': float(row[P['offset_force']]), 'signal': int(row[P['signal']]),
            'repetition': int(row[P['repetition']])}


@dataclass
class Session:
    """The runs of one orchestrator output directory: its calibration and its tests."""

    path: str
    subject: str
    holds: list = field(default_factory=list)
    tests: list = field(default_factory=list)
    calibration: object = None
    channels: list | None = None
    why_not: str | None = None     # the calibration could not be made: the tests are skipped


def _calibrate(s: Session) -> None:
    from nms_nodes.science import emg
    if not s.holds:
        s.why_not = (f'session {s.path}: no calibration hold among the runs given (give the '
                     f'session directory, whose first runs are the holds)')
        return
    levels = np.array([h[0] for h in s.holds])
    moments = np.array([h[1] for h in s.holds])
    try:
        s.calibration = emg.calibrate(levels, moments, s.tests[0]['m_max'] if s.tests
                                      else 40.0, signs=emg.signs_of(s.channels))
    except ValueError as exc:
        s.why_not = f'session {s.path}: EMG calibration failed: {_first(exc)}'


def _limits(t: dict, a: int, b: int) -> str | None:
    """Why a test is clipped: the stick's status flags inside the data window."""
    st = t['status'][a:b]
    hit = st != 0
    if not np.any(hit):
        return None
    flags = int(np.bitwise_or.reduce(st[hit].astype(np.int64)))
    which = ', '.join(w for bit, w in _STATUS_BITS if flags & bit) or f'status {flags}'
    return (f'clipped: the stick was at its limits ({which}) in {int(hit.sum())} of '
            f'{len(st)} samples of the data window')


def _identify_one(item: dict) -> dict:
    """Worker: one test's window and estimate (or why it cannot be made)."""
    from nms_nodes.science import hardware_id as hi
    from nms_nodes.science import perturbation as pt
    t0 = time.process_time()
    try:
        q_e = item['calibration'].apply(item['sre'])
        win = hi.data_window(item['x_s'], item['m_s'], q_e, item['rate_hz'], item['start'],
                             item['stop'])
        cfg = hi.Config(fixed={'K_e': item['K_e'], 'K_c': item['K_c']}, m_max=item['m_max'],
                        noise=pt.NoiseModel(rate_hz=item['rate_hz']))
        est = hi.identify(win, cfg)
    except NmsError as exc:
        return {'error': _first(exc), 'cpu_s': time.process_time() - t0}
    except (ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
        return {'error': f'no estimate: {type(exc).__name__}: {_first(exc)}',
                'cpu_s': time.process_time() - t0}
    # the window and its settings go back for the session's pooled fit
    return {'estimate': est, 'window': win, 'cfg': cfg, 'cpu_s': time.process_time() - t0}


def _pool_one(item: dict) -> dict:
    """Worker: one session's K_q and tau_q pooled over its accepted tests."""
    from nms_nodes.science import hardware_pooled as hp
    t0 = time.process_time()
    try:
        pe = hp.identify_pooled(item['windows'], item['cfgs'], item['starts'])
    except NmsError as exc:
        return {'session': item['session'], 'error': _first(exc),
                'cpu_s': time.process_time() - t0}
    except (ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
        return {'session': item['session'],
                'error': f'no pooled estimate: {type(exc).__name__}: {_first(exc)}',
                'cpu_s': time.process_time() - t0}
    return {'session': item['session'], 'n_tests': pe.n,
            'estimates': {n: {'value': float(v), 'cramer_rao_sd': float(sd)}
                          for n, v, sd in zip(pe.names, pe.values, pe.sd)},
            'correlation': float(pe.corr[0, 1]), 'nll': pe.nll,
            'iterations': pe.iterations, 'converged': pe.converged,
            'cpu_s': time.process_time() - t0}


def _safe_load(bag) -> dict:
    """Worker: :func:`load_run`, errors as a reason (a bad run never ends the batch)."""
    try:
        return load_run(bag)
    except NmsError as exc:
        return {'bag': str(bag), 'error': _first(exc)}
    except (OSError, ValueError, KeyError, TypeError) as exc:  # a foreign or damaged file
        return {'bag': str(bag), 'error': f'{bag}: cannot be read: {type(exc).__name__}: '
                                          f'{_first(exc)}'}


def _init_worker() -> None:
    os.environ['OPENBLAS_NUM_THREADS'] = '1'


class _Progress:
    """A tqdm bar on a terminal (the project's style: orchestrator.progress), plain lines
    every 10 s otherwise, or nothing."""

    def __init__(self, mode: str, total: int, label: str, stream=None):
        self.stream = stream or sys.stderr
        if mode == 'auto':
            mode = 'bar' if getattr(self.stream, 'isatty', lambda: False)() else 'none'
        self.mode, self.total, self.label = mode, total, label
        self.n, self.t0, self.last = 0, time.monotonic(), time.monotonic()
        self.bar = None
        if mode == 'bar':
            from tqdm import tqdm
            self.bar = tqdm(total=total, desc=label, unit='rec', file=self.stream,
                            leave=False)

    def step(self) -> None:
        self.n += 1
        if self.bar is not None:
            self.bar.update(1)
        elif self.mode == 'lines' and (time.monotonic() - self.last >= 10.0
                                       or self.n == self.total):
            self.last = time.monotonic()
            print(f'{self.label}: {self.n} / {self.total}', file=self.stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _expand(paths) -> tuple[list[Path], list[dict]]:
    """Bags from the arguments (bags, run directories, session directories), and the
    arguments or runs that are none, each with its reason; a run given twice counts once
    (the second is skipped, naming the first)."""
    from nms_nodes import bag as B
    bags, skipped = [], []
    for p in map(Path, paths):
        try:
            if B._is_experiment_dir(p):
                for q in B._runs_in(p):
                    try:
                        bags.append(B._run_bag(q))
                    except BagError as exc:
                        skipped.append({'bag': str(q), 'reason': _first(exc)})
            else:
                bags += B.find_bags([p])
        except BagError as exc:
            skipped.append({'bag': str(p), 'reason': _first(exc)})
    out, seen = [], {}
    for b in bags:
        try:
            ident = B.run_identity(b) or ('path', str(b.resolve()))
        except BagError as exc:
            skipped.append({'bag': str(b), 'reason': _first(exc)})
            continue
        key = ('path', str(b.resolve()))
        first = seen.get(key) or seen.get(ident)
        if first is not None:
            skipped.append({'bag': str(b), 'reason': f'{b}: the same run as {first}, given '
                                                     f'twice'})
            continue
        seen[key] = seen[ident] = b
        out.append(b)
    return out, skipped


def _pool(jobs: int):
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    # forking a process with threads (an rclpy node's) can deadlock the child; the fork
    # server starts clean workers, which take OPENBLAS_NUM_THREADS from the environment
    # (small matrices: threads only cost)
    ctx = multiprocessing.get_context('forkserver')
    return ProcessPoolExecutor(jobs, mp_context=ctx, initializer=_init_worker)


def _map(fn, items, jobs: int, progress: _Progress, pool):
    if pool is None:
        out = []
        for it in items:
            out.append(fn(it))
            progress.step()
        return out
    futs = [pool.submit(fn, it) for it in items]
    out = []
    for f in futs:
        out.append(f.result())
        progress.step()
    return out


def identify_sessions(paths, *, jobs: int | None = None, progress: str = 'auto') -> dict:
    """Every recording among ``paths``: the results dictionary (JSON-ready but for
    numpy floats, see :func:`run_identify`)."""
    from nms_nodes.science import hardware_id as hi
    from nms_nodes.science import hardware_pooled as hp
    t_start = time.monotonic()
    jobs = (os.cpu_count() or 1) if jobs is None else int(jobs)
    if jobs < 1:
        raise IdentificationError(f'--jobs {jobs}: must be 1 or more')
    bags, skipped = _expand(paths)
    if not bags:
        why = skipped[0]['reason'] if skipped else 'no bag given'
        raise IdentificationError(f'no recording to identify: {why}')
    old = os.environ.get('OPENBLAS_NUM_THREADS')
    os.environ['OPENBLAS_NUM_THREADS'] = '1'
    pool = _pool(min(jobs, len(bags))) if jobs > 1 and len(bags) > 1 else None
    try:
        bar = _Progress(progress, len(bags), 'reading')
        runs = _map(_safe_load, bags, jobs, bar, pool)
        bar.close()
        sessions: dict[str, Session] = {}
        for r in runs:
            if 'error' in r:
                skipped.append({'bag': r['bag'], 'reason': r['error']})
                continue
            s = sessions.setdefault(r['session'], Session(r['session'], r['subject']))
            if r['kind'] == 'calibration':
                s.holds += r['holds']
                if s.channels is None:
                    s.channels = r['channels']
            else:
                s.tests.append(r)
        recordings, work = [], []
        for s in sessions.values():
            if s.channels is None and s.tests:
                s.channels = s.tests[0]['channels']
            _calibrate(s)
            for t in sorted(s.tests, key=lambda t: t['test']):
                rec = {'bag': t['bag'], 'session': s.path, 'subject': s.subject,
                       'test': t['test'], 'offset_force_n': t['offset_force'],
                       'signal': t['signal'], 'repetition': t['repetition']}
                a = t['start'] - int(round(hi.BEFORE_S * t['rate_hz']))
                b = t['stop'] + int(round(hi.AFTER_S * t['rate_hz']))
                why = s.why_not or (t['channels'] != s.channels and
                                    f'EMG channels {t["channels"]} differ from the '
                                    f"calibration's {s.channels}") or _limits(t, max(a, 0), b)
                if why:
                    recordings.append({**rec, 'status': 'skipped', 'reason': why})
                    continue
                recordings.append(rec)
                work.append((rec, {**t, 'calibration': s.calibration}))
        bar = _Progress(progress, len(work), 'identifying')
        outs = _map(_identify_one, [w[1] for w in work], jobs, bar, pool)
        bar.close()
        # K_q and tau_q once per session, over its accepted tests (one recording does
        # not determine them: hardware_pooled)
        by_session: dict[str, dict] = {}
        for (rec, _), out in zip(work, outs):
            e = out.get('estimate')
            if e is None or not e.accepted:
                continue
            b = by_session.setdefault(rec['session'], {'session': rec['session'],
                                                       'windows': [], 'cfgs': [],
                                                       'starts': []})
            b['windows'].append(out.pop('window'))
            b['cfgs'].append(out.pop('cfg'))
            b['starts'].append(dict(zip(e.names, e.values)))
        bar = _Progress(progress, len(by_session), 'pooling')
        pooled = _map(_pool_one, list(by_session.values()), jobs, bar, pool)
        bar.close()
    finally:
        if pool is not None:
            pool.shutdown()
        if old is None:
            os.environ.pop('OPENBLAS_NUM_THREADS', None)
        else:
            os.environ['OPENBLAS_NUM_THREADS'] = old
    cpu = sum(p['cpu_s'] for p in pooled)
    pooled_of = {p['session']: p for p in pooled}
    ests: dict[str, list] = {}
    for (rec, t), out in zip(work, outs):
        cpu += out['cpu_s']
        if 'error' in out:
            rec.update(status='skipped', reason=out['error'])
            continue
        e = out['estimate']
        why = e.rejected_because
        rec.update(status='accepted' if why is None else 'rejected', reason=why,
                   estimates={n: {'value': float(v), 'cramer_rao_sd': float(sd)}
                              for n, v, sd in zip(e.names, e.values, e.sd)},
                   nll=float(e.nll), nis=float(e.nis), iterations=int(e.iterations),
                   converged=bool(e.converged))
        ests.setdefault(rec['subject'], []).append((e, rec['offset_force_n']))
    subjects = {}
    for s in sessions.values():
        subjects.setdefault(s.subject, {'sessions': [], 'fixed': None})['sessions'].append(
            s.path)
    for name, sub in subjects.items():
        recs = [r for r in recordings if r['subject'] == name]
        got = ests.get(name, [])
        tests = [t for s in sessions.values() if s.subject == name for t in s.tests]
        sub.update({
            'n_recordings': len(recs),
            'n_accepted': sum(r['status'] == 'accepted' for r in recs),
            'n_rejected': sum(r['status'] == 'rejected' for r in recs),
            'n_skipped': sum(r['status'] == 'skipped' for r in recs),
            'fixed': ({'K_e': tests[0]['K_e'], 'K_c': tests[0]['K_c'],
                       'm_max': tests[0]['m_max']} if tests else None),
            'subject_file_values': tests[0]['subject_file_values'] if tests else None,
            'table2': hi.summarize([e for e, _ in got]),
            'undetermined': hp.undetermined([e for e, _ in got if e.accepted]),
            'pooled': [pooled_of[p] for p in sub['sessions'] if p in pooled_of],
            'by_offset_n': {f'{f:g}': v for f, v in
                            hi.by_offset([e for e, _ in got], [o for _, o in got]).items()},
        })
    calibrations = [{'session': s.path, 'subject': s.subject, 'holds': len(s.holds),
                     'channels': s.channels,
                     'weights_per_V': None if s.calibration is None
                     else s.calibration.weights.tolist(),
                     'offset': None if s.calibration is None else s.calibration.offset,
                     'moments_Nm': [h[1] for h in s.holds],
                     'target_moments_Nm': [h[2] for h in s.holds],
                     'why_not': s.why_not} for s in sessions.values()]
    n_test = sum(1 for _ in work)
    return {
        'format': 'nms-hardware-identification/1', 'software': __version__,
        'analysis': 'hardware', 'experiment': EXPERIMENT,
        'method': {
            'free': list(hi.FREE), 'fixed': ['K_e', 'K_c'],
            'window_s': {'before': hi.BEFORE_S, 'after': hi.AFTER_S, 'mean': hi.MEAN_S},
            'noise': 'SPEC A5 [choice]: m_max q_w 2 Nm sd (coloured, omega_w 2 pi rad/s, '
                     'zeta_w 0.75), v 0.1 Nm per sample',
            'estimator': 'filter-error ML: Kalman-filter innovations, Fisher scoring with '
                         'Levenberg-Marquardt steps (nms_nodes.science.hardware_id)',
            'cramer_rao_sd': "each recording's from the inverse Fisher information at its "
                             'estimate; table2.cr_sd is their root mean square',
            'pooled': 'K_q and tau_q once per session: ML over its accepted tests, the '
                      'hardware per test (nms_nodes.science.hardware_pooled); their sd the '
                      'inverse Schur complement of the information; "undetermined" names '
                      'what one recording does not determine (median CR sd > '
                      f'{100 * hp.UNDETERMINED_REL_SD:.0f} % of the value); '
                      + POOLED_CAVEAT,
            'emg': 'raw EMG: cardiac template removed, SRE at the raw rate, sampled at the '
                   'ticks, q_e by the session calibration (holds: last 3/4, measured '
                   'moment)'},
        'recordings': recordings,
        'skipped': skipped,
        'calibrations': calibrations,
        'subjects': subjects,
        'jobs': jobs, 'n_tests_identified': n_test, 'cpu_s': cpu,
        'wall_s': time.monotonic() - t_start,
    }


def _clean(obj):
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    return obj


def write_table(result: dict, path: Path) -> None:
    """SPEC A5's Table 2 as CSV: one row per subject, per parameter its mean, sigma_(n-1)
    and Cramer-Rao sd (rms over the recordings; no mean or sigma where one recording does
    not determine the parameter), the pooled K_q and tau_q with their sds, then the
    counts."""
    from nms_nodes.science.hardware_id import UNITS
    from nms_nodes.science.hardware_pooled import POOLED
    with open(path, 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(['subject'] + [f'{p} {k} ({UNITS[p]})' for p in TABLE_PARAMS
                                  for k in ('mean', 'sigma', 'cr_sd')]
                   + [f'{p} pooled {k} ({UNITS[p]})' for p in POOLED for k in ('value', 'sd')]
                   + ['n_accepted', 'n_rejected', 'n_skipped'])
        for name, s in result['subjects'].items():
            t2, und = s['table2'], s.get('undetermined') or {}
            # one session's pooled values (a subject with several gets them in the JSON)
            pe = [p for p in s.get('pooled') or [] if 'error' not in p]
            pe = pe[0] if len(pe) == 1 else None
            w.writerow([name] + [f'{t2[p][k]:.5g}' if t2 and t2[p][k] is not None
                                 and not (p in und and k != 'cr_sd') else ''
                                 for p in TABLE_PARAMS for k in ('mean', 'sigma', 'cr_sd')]
                       + [f'{pe["estimates"][p][k]:.5g}' if pe and pe['estimates'][p][k]
                          is not None else '' for p in POOLED
                          for k in ('value', 'cramer_rao_sd')]
                       + [s['n_accepted'], s['n_rejected'], s['n_skipped']])


def write_report(result: dict, out: Path) -> list[Path]:
    """The per-offset-force averages with +-1 sigma bars per parameter (PNG) and a
    Markdown summary."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    from nms_nodes.science.hardware_id import UNITS
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(2, 3, figsize=(12, 7), sharex=True)
    for ax, p in zip(axes.flat, TABLE_PARAMS):
        for name, s in result['subjects'].items():
            rows = [(float(f), v[p]) for f, v in s['by_offset_n'].items() if v and p in v]
            if not rows:
                continue
            rows.sort()
            f = np.array([r[0] for r in rows])
            mu = np.array([r[1]['mean'] for r in rows])
            sg = np.array([r[1]['sigma'] if r[1]['sigma'] is not None else np.nan
                           for r in rows], float)
            # discrete offsets: markers, no joining line; a bar only where sigma exists
            # (two or more recordings at that offset)
            (line,) = ax.plot(f, mu, 'o', ms=4, label=name)
            has = np.isfinite(sg)
            if has.any():
                ax.errorbar(f[has], mu[has], yerr=sg[has], fmt='none', capsize=3,
                            color=line.get_color())
            truth = (s.get('subject_file_values') or {}).get(p)
            if truth is not None:
                ax.axhline(truth, ls=':', lw=0.8, color=ax.lines[-1].get_color())
        ax.set_title(f'{p} ({UNITS[p]})')
        ax.grid(True, alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel('offset force (N)')
    axes[0, 0].legend(fontsize=8)
    fig.suptitle('Hardware per offset force: mean over accepted recordings, +- 1 sigma '
                 'where 2 or more (dotted: the subject file)')
    fig.tight_layout()
    png = out / 'by_offset.png'
    fig.savefig(png, dpi=110)
    plt.close(fig)
    md = ['# Hardware identification (SPEC A5)', '',
          f'{sum(s["n_recordings"] for s in result["subjects"].values())} test recordings, '
          f'{len(result["skipped"])} other runs or paths skipped; estimator: '
          f'{result["method"]["estimator"]}; K_e, K_c fixed.', '']
    for name, s in result['subjects'].items():
        md += [f'## {name}', '',
               f'{s["n_accepted"]} accepted, {s["n_rejected"]} rejected (a negative '
               f'physical value), {s["n_skipped"]} skipped; fixed {_fixed_text(s)}.', '',
               '| parameter | mean | sigma (n-1) | Cramer-Rao sd (rms) | n | subject file |',
               '|---|---|---|---|---|---|']
        und = s.get('undetermined') or {}
        for p in TABLE_PARAMS:
            t = (s['table2'] or {}).get(p)
            ref = (s.get('subject_file_values') or {}).get(p)
            if t and p not in und:
                md.append(f'| {p} ({UNITS[p]}) | {t["mean"]:.4g} | '
                          f'{_g(t["sigma"])} | {t["cr_sd"]:.3g} | {t["n"]} | '
                          f'{"" if ref is None else f"{ref:.4g}"} |')
        md.append('')
        md += [f'- {ln.strip()}' for ln in _pooled_lines(s)]
        md.append('')
    why = [r for r in result['recordings'] if r['status'] != 'accepted']
    if why or result['skipped']:
        md += ['## Not used', '']
        md += [f'- {Path(r["bag"]).name}: {r["status"]}: {r["reason"]}' for r in why]
        md += [f'- {r["bag"]}: skipped: {r["reason"]}' for r in result['skipped']]
        md.append('')
    md += ['![per offset force](by_offset.png)', '']
    (out / 'summary.md').write_text('\n'.join(md))
    return [png, out / 'summary.md']


def _fixed_text(s: dict) -> str:
    """The fixed values of a subject, as a person reads them (K_e 30 Nm/rad, ...)."""
    from nms_nodes.science.hardware_id import UNITS
    fixed = s.get('fixed') or {}
    if not fixed:
        return 'none known'
    return ', '.join(f'{k} {v:g}' + (f' {UNITS[k]}' if k in UNITS else '')
                     for k, v in fixed.items())


def _g(x) -> str:
    return 'n/a' if x is None or (isinstance(x, float) and not math.isfinite(x)) \
        else f'{x:.3g}'


def summary_text(result: dict) -> str:
    """What the console shows: Table 2 per subject, then what was not used."""
    lines = []
    for name, s in result['subjects'].items():
        lines.append(f'{name}: {s["n_recordings"]} tests, {s["n_accepted"]} accepted, '
                     f'{s["n_rejected"]} rejected (negative value), {s["n_skipped"]} skipped; '
                     f'K_e {s["fixed"]["K_e"] if s["fixed"] else "?"} and K_c '
                     f'{s["fixed"]["K_c"] if s["fixed"] else "?"} fixed')
        und = s.get('undetermined') or {}
        if s['table2']:
            lines.append(f'  {"param":6s} {"mean":>10s} {"sigma":>10s} {"CR sd":>10s} '
                         f'{"n":>4s}')
            for p in TABLE_PARAMS:
                if p in und:
                    continue
                t = s['table2'][p]
                lines.append(f'  {p:6s} {t["mean"]:10.4g} {_g(t["sigma"]):>10s} '
                             f'{t["cr_sd"]:10.3g} {t["n"]:4d}')
            lines += [f'  {ln}' for ln in _pooled_lines(s)]
    for r in result['recordings']:
        if r['status'] != 'accepted':
            lines.append(f'  {r["status"]}: {Path(r["bag"]).name}: {r["reason"]}')
    for r in result['skipped']:
        why = r['reason'] if r['bag'] in r['reason'] else f'{r["bag"]}: {r["reason"]}'
        lines.append(f'  skipped: {why}')
    lines.append(f'{result["n_tests_identified"]} tests identified in {result["wall_s"]:.1f} '
                 f's on {result["jobs"]} job(s) ({result["cpu_s"]:.1f} s CPU in the fits)')
    return '\n'.join(lines)


def _pooled_lines(s: dict) -> list[str]:
    """Per undetermined parameter: why no per-test mean is given, and the session's pooled
    estimate instead."""
    from nms_nodes.science.hardware_id import UNITS
    lines = []
    for p, why in (s.get('undetermined') or {}).items():
        lines.append(f'{p}: no per-test mean: {why}')
        for pe in s.get('pooled') or []:
            if 'error' in pe:
                lines.append(f'  pooled over session {pe["session"]}: {pe["error"]}')
                continue
            e = pe['estimates'][p]
            unit = '' if UNITS[p] == '1' else f' {UNITS[p]}'
            lines.append(f'  pooled over the {pe["n_tests"]} accepted tests of '
                         f'{Path(pe["session"]).name}: {e["value"]:.4g}{unit} '
                         f'(Cramer-Rao sd {_g(e["cramer_rao_sd"])}, '
                         f'{_pct(e["cramer_rao_sd"], e["value"])})')
    if lines:
        lines.append(POOLED_CAVEAT)
    return lines


#: What the pooled values through the EMG are not yet corrected for (docs/methods.md).
POOLED_CAVEAT = ("caveat: q_e from the EMG carries the EMG's own noise, which the model "
                 'takes as input: the pooled K_q comes out low and tau_q high (an '
                 'errors-in-variables bias, docs/methods.md)')


def _pct(sd, v) -> str:
    return 'n/a' if sd is None or not v else f'{100 * abs(sd / v):.0f} %'


def _writable(path: Path | None, what: str) -> Path | None:
    if path is None:
        return None
    path = Path(path)
    if path.is_dir():
        raise IdentificationError(f'{path}: is a directory; {what} must be a file name')
    if path.parent.exists() and not path.parent.is_dir():
        raise IdentificationError(f'{path.parent}: is not a directory ({what})')
    return path


def run_identify(paths, out: Path, *, report: Path | None = None, table: Path | None = None,
                 jobs: int | None = None, progress: str = 'auto', echo=print) -> dict:
    """``nms identify hardware``: identify, print the summary, write results.json (and the
    table and the report)."""
    out = _writable(out, '--out')
    table = _writable(table, '--table')
    if report and Path(report).exists() and not Path(report).is_dir():
        raise IdentificationError(f'{report}: exists and is not a directory (--report)')
    result = _clean(identify_sessions(paths, jobs=jobs, progress=progress))
    if not result['recordings']:
        raise IdentificationError('no test recording among the runs given: '
                                  + (result['skipped'][0]['reason'] if result['skipped']
                                     else 'only calibration holds'))
    echo(summary_text(result))
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        with open(out, 'w') as f:
            json.dump(result, f, indent=1)
        if table:
            table.parent.mkdir(parents=True, exist_ok=True)
            write_table(result, table)
        if report:
            write_report(result, Path(report))
    except OSError as exc:
        raise IdentificationError(f'{exc.filename or out}: cannot write: '
                                  f'{exc.strerror or exc}')
    return result


def hardware_for(path: Path, subject: str) -> tuple[dict, str]:
    """The hardware identified for ``subject`` in results.json of ``nms identify hardware``:
    ({B_m, I_a, K_pec, B_c: the Table-2 means; K_e, K_c: the values fixed there}, a line
    saying where they come from). IdentificationError (one line) if the file is not such
    results or lacks the subject."""
    from nms_nodes.science.params import SUBJECT_KEYS
    path = Path(path)
    try:
        res = json.loads(path.read_text())
    except OSError as exc:
        raise IdentificationError(f'{path}: cannot read --hardware: {exc.strerror or exc}')
    except ValueError as exc:
        raise IdentificationError(f'{path}: not JSON (--hardware): {_first(exc)}')
    if not isinstance(res, dict) or res.get('format') != 'nms-hardware-identification/1':
        raise IdentificationError(f'{path}: not the results of nms identify hardware '
                                  f'(--hardware)')
    subs = res.get('subjects') if isinstance(res.get('subjects'), dict) else {}
    if subject not in subs:
        raise IdentificationError(f'{path}: no hardware for subject {subject!r} (has: '
                                  f'{", ".join(sorted(subs)) or "none"})')
    s = subs[subject]
    t2, fixed = s.get('table2') or {}, s.get('fixed') or {}
    values = {}
    for k in ('B_m', 'I_a', 'K_pec', 'B_c'):
        v = (t2.get(k) or {}).get('mean')
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            raise IdentificationError(f'{path}: subject {subject!r} has no accepted estimate '
                                      f'of {k} ({s.get("n_accepted", 0)} accepted)')
        values[k] = float(v)
    for k in ('K_e', 'K_c'):
        v = fixed.get(k)
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            raise IdentificationError(f'{path}: subject {subject!r} has no fixed {k}')
        values[k] = float(v)
    for k, v in values.items():
        lo, hi, unit = SUBJECT_KEYS[k]
        if not lo <= v <= hi:
            raise IdentificationError(f'{path}: subject {subject!r}: {k}={v:.4g} {unit} is '
                                      f'outside [{lo:g}, {hi:g}]')
    n = (t2.get('B_m') or {}).get('n')
    text = (f'hardware results {path} (subject {subject}, means of {n} accepted recordings: '
            + ', '.join(f'{k} {values[k]:.4g}' for k in ('B_m', 'I_a', 'K_pec', 'B_c'))
            + f'; K_e {values["K_e"]:g}, K_c {values["K_c"]:g} as fixed there)')
    return values, text
