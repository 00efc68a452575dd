"""A virtual-limb session's bag (Study B) as the analysis reads it.

The recorder's bag of one session holds the task's frames (``/nms/limb/task``: the
calibration, then the trials, then an ``end`` record), the model subject's frames
(``/nms/limb/subject``, absent with a person) and the EMG (``/nms/emg/raw``,
``/nms/emg/adc``). :func:`session_from_bag` makes the :class:`SessionData` of it: the
per-frame samples of the trials, one row per attempt from the task's results, the model
subject's own record of its corrections where there is one, and the calibration
re-computed from the ADC samples of the calibration frames (what the task computed).
``nms bag export`` of such a bag writes this session as NPZ (the analysis' format) or CSV.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from nms_msgs_py import (LIMB_ACTUATORS, LIMB_KINDS, LIMB_PHASES, LIMB_SUBJECT_STATE,
                         LIMB_TASK_STATE)
from nms_nodes.analysis.virtual_limb import (SAMPLE_COLUMNS, SessionData, TRIAL_COLUMNS)
from nms_nodes.errors import AnalysisError, BagError, ConfigError

__all__ = ['export_session', 'is_limb_bag', 'session_from_bag', 'session_from_records']

TASK_T, SUBJ_T, ADC_T = '/nms/limb/task', '/nms/limb/subject', '/nms/emg/adc'
TI, SI = LIMB_TASK_STATE.index, LIMB_SUBJECT_STATE.index
END = LIMB_PHASES.index('end')


def is_limb_bag(path: Path) -> bool:
    """A run directory recorded by the virtual-limb graph."""
    from nms_nodes import bag as B
    m = B.manifest(Path(path)) if (Path(path) / 'metadata.yaml').is_file() else None
    return m is not None and m.get('experiment') == 'virtual_limb'


def session_from_bag(path) -> SessionData:
    """The session recorded in bag ``path`` (AnalysisError, one line, if it is not one)."""
    from nms_nodes import bag as B
    path = Path(path)
    try:
        m = B.manifest(path) or {}
        recs = B.read_records(path, {TASK_T, SUBJ_T, ADC_T})
    except BagError as exc:
        raise AnalysisError(str(exc))
    if TASK_T not in recs:
        raise AnalysisError(f'{path}: no {TASK_T} records (not a virtual-limb session)')
    params = (m.get('config') or {}).get('node_parameters') or {}
    task = params.get('virtual_limb_task') or {}
    exp = (m.get('config') or {}).get('experiment', {})
    subject = str(exp.get('participant') or 'person') if exp.get('person') else \
        str(exp.get('limb_subject', 'person'))
    meta = {'bag': str(path), 'run_id': m.get('run_id'), 'aborted': m.get('aborted'),
            'seed': m.get('seed'), 'source': 'bag'}
    return session_from_records(recs, group=task.get('group'), subject=f'{subject}-'
                                f'{m.get("seed")}' if m.get('seed') is not None else subject,
                                n_trials=task.get('n_trials') or None, meta=meta,
                                source=str(path))


def session_from_records(recs: dict, *, group: str | None, subject: str,
                         n_trials: int | None = None, meta: dict | None = None,
                         source: str = '') -> SessionData:
    """The session of a virtual-limb run's records ({topic: (n, size) by tick})."""
    from nms_nodes.graph.virtual_limb import LimbSetup, VOID_REASONS
    from nms_nodes.science.limb.excitation import calibrate, trial_windows
    task = np.asarray(recs[TASK_T])
    sub = recs.get(SUBJ_T)
    frames = task[task[:, TI['phase']] != END]
    cal = frames[:, TI['trial']] < 0
    n_cal = int(cal.sum())
    if group is None:
        std = frames[~cal & (frames[:, TI['kind']] == 0), TI['actuator']]
        group = LIMB_ACTUATORS[int(std[0])] if len(std) else 'muscle'
    setup = LimbSetup(group, 0, n_trials=n_trials)
    femg_rest = femg_mvc = math.nan
    adc = recs.get(ADC_T)
    if adc is not None and n_cal == setup.n_calibration and len(adc) >= n_cal:
        rest, mvc = trial_windows(np.asarray(adc)[:n_cal, 2], setup.segments, setup.excitation)
        try:
            c = calibrate(rest, mvc, setup.excitation)
            femg_rest, femg_mvc = c.femg_rest, c.femg_mvc
        except ConfigError:
            pass  # degenerate: the analysis skips the session and says why
    tr = frames[~cal]
    samples = {
        't': tr[:, TI['ts']], 'trial': tr[:, TI['trial']].astype(int),
        'target': tr[:, TI['target']],
        'actuator': np.array([LIMB_ACTUATORS[int(a)] for a in tr[:, TI['actuator']]]),
        **{c: tr[:, TI[c]] for c in ('excitation', 'activation', 'force', 'l_ce', 'v_ce',
                                      'theta', 'omega')}}
    rows = task[task[:, TI['result']] == 1]
    by_tick = {int(r[0]): r for r in sub} if sub is not None and len(sub) else {}
    trials: dict[str, list] = {c: [] for c in TRIAL_COLUMNS}
    per_block = setup.protocol.trials_per_block
    for r in rows:
        i = int(r[TI['trial']])
        voided = bool(r[TI['voided']])
        s: Any = by_tick.get(int(r[0]))
        corrected = bool(s is not None and s[SI['corrected']])
        if s is None:
            primary = math.nan
        elif corrected:
            primary = float(s[SI['theta_predicted']])
        elif voided:
            primary = 0.0 if math.isnan(r[TI['t_left']]) else math.nan
        else:
            primary = float(r[TI['theta_end']])
        kind = LIMB_KINDS[int(r[TI['kind']])]
        row: dict = {'index': i, 'block': int(r[TI['block']]), 'trial': i % per_block + 1,
               'kind': kind, 'target': float(r[TI['target']]),
               'actuator': LIMB_ACTUATORS[int(r[TI['actuator']])], 'switch': kind == 'switch',
               'voided': voided,
               'reason': VOID_REASONS[int(r[TI['void_reason']])] if voided else '',
               **{c: float(r[TI[c]]) for c in ('t_free', 't_left', 't_stop', 'movement_time',
                                                'theta_end')},
               'has_record': s is not None, 'corrected': corrected,
               't_correction': float(s[SI['correction_onset']]) if corrected else math.nan,
               'theta_primary': primary}
        for col in TRIAL_COLUMNS:
            trials[col].append(row[col])
    out = {c: np.asarray(v) for c, v in trials.items()}
    if not len(rows):
        out = {c: np.zeros(0) for c in TRIAL_COLUMNS}
    from dataclasses import asdict
    m = {'plant': asdict(setup.plant), 'protocol': asdict(setup.protocol), **(meta or {})}
    data = SessionData({c: samples[c] for c in SAMPLE_COLUMNS}, out, group, subject,
                       femg_rest, femg_mvc, setup.excitation.thresh_factor,
                       len(setup.trials()), m, source)
    return data


def export_session(path, out: Path) -> Path:
    """``nms bag export`` of a virtual-limb bag: ``.npz`` -> the session file the analysis
    reads (:class:`SessionData`); ``.csv`` -> the per-frame samples at ``out`` and the
    per-attempt table beside it (``<name>_trials.csv``), a header row, then the rows; the
    units of each in ``<name>.units.json`` (``nms_nodes.bag.units_sidecar``). SI units
    (rad, rad/s, N, m, m/s, s)."""
    from nms_nodes.analysis.virtual_limb import SAMPLE_UNITS, TRIAL_UNITS
    from nms_nodes.bag import units_sidecar
    out = Path(out)
    data = session_from_bag(path)
    if out.suffix.lower() == '.npz':
        return data.save_npz(out)
    for cols, units, table, dest in (
            (SAMPLE_COLUMNS, SAMPLE_UNITS, data.samples, out),
            (TRIAL_COLUMNS, TRIAL_UNITS, data.trials, out.with_name(f'{out.stem}_trials.csv'))):
        with open(dest, 'w') as f:
            f.write(','.join(cols) + '\n')
            n = len(table[cols[0]])
            for i in range(n):
                f.write(','.join(_cell(table[c][i]) for c in cols) + '\n')
        units_sidecar(dest, {c: units[c] for c in cols})
    return out


def _cell(x) -> str:
    if isinstance(x, (str, np.str_)):
        return '"' + str(x).replace('"', "'") + '"' if ',' in str(x) else str(x)
    if isinstance(x, (bool, np.bool_)):
        return str(int(x))
    return f'{float(x):.17g}'
