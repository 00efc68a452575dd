"""``nms identify roll-tracking``: bags -> describing functions -> model fit -> results.

Reads the runs of one configuration (or several, grouped by configuration), takes the
measurement window from each run's manifest, estimates H_e and H_x (SPEC A6 step 2), fits
the model (step 3), checks closed-loop stability and writes ``results.json``; optionally a
Table-5-style CSV and a report (Bode plots as PNG, summary as Markdown and HTML).
"""

from __future__ import annotations

import csv
import hashlib
from dataclasses import dataclass, replace
import html
import json
import math
import os
from pathlib import Path
import time

import numpy as np

from nms_msgs_py import CORE_NODES
from nms_nodes import __version__
from nms_nodes.bag import find_bags, manifest
from nms_nodes.errors import BagError, IdentificationError
from nms_nodes.science import params as P
from nms_nodes.science.closed_form import H_e_H_x
from nms_nodes.science.cramer_rao import bound, bound_error
from nms_nodes.science.describing import estimate, stick_responses
from nms_nodes.science.identification import (check_free, FREE_DEFAULT, fit, fit_responses,
                                              fit_warnings, SAME_J, SAME_VALUE,
                                              START_SPREAD)
from nms_nodes.science import whittle as wh
from nms_nodes.science.stability import closed_loop

__all__ = ['clean_json', 'CRITERIA', 'excitation_problems', 'identify', 'label', 'LIMIT_FRACTION',
           'load_runs', 'Model', 'model_of', 'model_problems', 'run_identify', 'SIGNALS',
           'summary_text', 'write_report', 'write_table']

SIGNALS = ('e', 'x_s', 'm_s', 'i_1', 'i_2')
CRITERIA = {
    'spec': 'SPEC A6 J over the describing functions (each weighted by its variance)',
    'ml': 'maximum likelihood: the x_s responses to i_1 and i_2, each weighted by its '
          'variance (run scatter pooled with the neighbouring non-excited bins)',
    'whittle': 'all-bin maximum likelihood: the exact Gaussian likelihood of x_s over every '
               'bin of the band, the excited ones and those that hold the remnant alone, '
               'with the remnant spectrum (std, corner) fitted beside the loop',
}
#: Largest fraction of the measurement in which the stick may be at a limit (or in its
#: safe state): beyond it the loop was not the linear one the analysis fits.
LIMIT_FRACTION = 0.01
_STATUS_BITS = ((1, 'position'), (2, 'velocity'), (4, 'moment'), (8, 'acceleration'),
                (16, 'moment rate'), (32, 'safe state'))


def _get(bag, m: dict, *keys):
    """A manifest field; BagError naming the missing key (an edited or foreign manifest)."""
    cur = m
    for i, k in enumerate(keys):
        if not isinstance(cur, dict) or k not in cur:
            raise BagError(f'{bag}: manifest.json has no {".".join(keys[:i + 1])} (not '
                           f'written by nms, or edited)')
        cur = cur[k]
    return cur


def _number(bag, m: dict, *keys) -> float:
    v = _get(bag, m, *keys)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise BagError(f'{bag}: manifest.json: {".".join(keys)}={v!r} is not a number')
    return float(v)


def _config_key(bag, m: dict) -> str:
    c = _get(bag, m, 'config')
    return json.dumps({'subject_file': _get(bag, m, 'config', 'subject_file'),
                       'stick': _get(bag, m, 'config', 'experiment', 'stick'),
                       'nodes': {n: _get(bag, m, 'config', 'node_parameters', n)
                                 for n in CORE_NODES},
                       'subject': c.get('subject'),
                       # two people on the same subject file are two configurations
                       'participant': (c.get('experiment') or {}).get('participant')},
                      sort_keys=True, default=str)


@dataclass(frozen=True)
class Model:
    """What a run simulated, from its node parameters: the closed loop and disturbances."""

    subject: P.Subject
    stick: P.StickParams
    roll: P.RollParams
    i_1: object  # Multisine or None
    i_2: object
    values: dict  # flat subject values (SPEC keys and remnant keys)
    rate_hz: float
    noise_free: bool


def model_of(npar: dict, where: str = 'node parameters', error=BagError) -> Model:
    """The model a run's node parameters describe (the truth for a model subject); ``error``
    (one line, naming ``where``) if they are incomplete."""
    from nms_nodes import node_params as NP
    try:
        sp, ap, cp, pp = (npar[n] for n in CORE_NODES)
        arm, ctrl, pil = NP.arm_params(ap), NP.controller_params(cp), NP.pilot_params(pp)
        pil = replace(pil, motor_noise_std=float(cp['motor_noise_std']))
        values = {**{k: ap[k] for k in ('I_a', 'B_m', 'K_pec', 'B_c', 'K_e', 'K_c')},
                  **{k: cp[k] for k in ('K_f', 'tau_fL', 'tau_fI', 'K_n', 'tau_nL', 'tau_nI',
                                        'dt_n')},
                  **{k: pp[k] for k in ('K_p', 'tau_pL', 'tau_pI', 'dt_p', 'remnant',
                                        'remnant_std', 'remnant_corner')},
                  'motor_noise_std': cp['motor_noise_std']}
        model = Model(P.Subject('recorded', arm, ctrl, pil), NP.stick_params(sp),
                      NP.roll_params(pp), NP.i1_signal(sp), NP.i2_signal(pp), values,
                      float(sp['rate_hz']),
                      (not pil.remnant or pil.remnant_std == 0.0) and pil.motor_noise == 0.0)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise error(f'{where}: incomplete or invalid node parameters '
                    f'({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ""})')
    return model


def model_problems(npar: dict) -> list[str]:
    """Where the node parameters leave the closed-form model (SPEC A3: the internal model is
    an exact copy of the arm and the stick)."""
    try:
        im = {**{f'im_{k}': npar['arm_plant'][k] for k in ('I_a', 'B_m', 'K_pec', 'B_c', 'K_e',
                                                           'K_c', 'm_max')},
              **{f'im_{k}': npar['stick_servo'][k] for k in ('mass_kg', 'spring_N_m',
                                                             'damping_Ns_m', 'lever_m')}}
        bad = [k for k, v in im.items() if npar['nms_controller'][k] != v]
    except KeyError as exc:
        return [f'node parameters lack {exc}']
    if bad:
        return [f'the internal model differs from the arm or stick ({", ".join(bad)}): the '
                f'analysis assumes an exact copy (SPEC A3)']
    return []


def excitation_problems(model: Model) -> list[str]:
    """Why the disturbances of a run cannot give the describing functions, as lines."""
    out = []
    for name, sine in (('i_1', model.i_1), ('i_2', model.i_2)):
        if sine is None:
            out.append(f'{name} is off: both disturbances must be on (no excitation)')
    if out:
        return out
    w1, w2 = model.i_1.window, model.i_2.window
    if w1 != w2:
        return [f'i_1 and i_2 have different windows ({w1:g} s and {w2:g} s)']
    n = w1 * model.rate_hz
    if abs(n - round(n)) > 1e-6:
        return [f'the multisine window {w1:g} s is not a whole number of samples at '
                f'{model.rate_hz:g} Hz']
    for name, sine in (('i_1', model.i_1), ('i_2', model.i_2)):
        k = np.asarray(sine.k)
        if len(k) < 2:
            out.append(f'{name} has {len(k)} sine(s): the two-input estimate needs 2 or more')
        elif np.any(np.diff(k) <= 0):
            out.append(f'{name}: the periods per window k must increase, got {k.tolist()}')
        if np.any(k >= round(n) / 2):
            out.append(f'{name}: k up to {int(k.max())} is above the Nyquist frequency of '
                       f'{round(n)} samples per window')
        if np.any(np.asarray(sine.amp) == 0):
            out.append(f'{name} has sines of zero amplitude (k = '
                       f'{np.asarray(sine.k)[np.asarray(sine.amp) == 0].tolist()})')
    both = sorted(set(np.asarray(model.i_1.k).tolist()) & set(np.asarray(model.i_2.k).tolist()))
    if both:
        out.append(f'i_1 and i_2 both excite k = {both}: their responses cannot be told apart')
    return out


def load_runs(bags: list[Path], skipped: list | None = None
              ) -> dict[str, list[tuple[Path, dict, dict]]]:
    """Group runs by configuration: {key: [(bag, manifest, window)]}, window the signals of
    each whole period of the measurement (``_window``). An aborted run (an e-stop, a
    fault) is left out with its reason in ``skipped`` ({bag, reason}) when that list is
    given, as ``nms identify hardware`` does; else it is refused.

    Manifests are checked first (a bad run fails before any bag is read); the bags are then
    read in parallel processes: reading is Python-bound and dominates the analysis time.
    """
    mans, kept = [], []
    for bag in bags:
        m = manifest(bag)
        if m is None:
            raise BagError(f'{bag}: no manifest.json (not recorded by nms?)')
        if not isinstance(m, dict):
            raise BagError(f'{bag}: manifest.json is not a mapping')
        if m.get('experiment') != 'roll_tracking':
            raise IdentificationError(f'{bag}: experiment {m.get("experiment")!r} is not '
                                      f'roll_tracking')
        if m.get('aborted'):
            why = f'{bag}: run was aborted ({str(m["aborted"]).splitlines()[0]})'
            if skipped is None:
                raise IdentificationError(why)
            skipped.append({'bag': str(bag), 'reason': why})
            continue
        _plan(bag, m)  # every check that needs no signals
        mans.append(m)
        kept.append(bag)
    bags = kept
    if len(bags) > 1:
        from concurrent.futures import ProcessPoolExecutor
        import multiprocessing
        # forking a process with threads (the rclpy node's DDS threads) can deadlock the
        # child: there, a fork server starts the workers
        ctx = multiprocessing.get_context('fork' if _single_threaded() else 'forkserver')
        with ProcessPoolExecutor(min(len(bags), os.cpu_count() or 1), mp_context=ctx) as ex:
            windows = list(ex.map(_window, bags, mans))
    else:
        windows = [_window(bags[0], mans[0])] if bags else []
    groups: dict[str, list] = {}
    for bag, m, win in zip(bags, mans, windows):
        groups.setdefault(_config_key(bag, m), []).append((bag, m, win))
    for runs in groups.values():
        _refuse_identical(runs)
    return groups


def _refuse_identical(runs) -> None:
    """Two runs with noise whose data are the same to the bit (the same seed and
    configuration, e.g. two experiments with seed=1) would count one realisation of the
    remnant twice and understate the run-to-run variance: refused, naming both."""
    if all(model_of(r[1]['config']['node_parameters']).noise_free for r in runs):
        return  # noise-free runs are all alike; their variance is taken from noise bins
    seen: dict = {}
    for bag, m, win in runs:
        key = hashlib.sha1(np.ascontiguousarray(win['x_s']).tobytes()).hexdigest()
        if key in seen:
            raise IdentificationError(
                f'{seen[key]} and {bag} hold the same data (the same seed {m.get("seed")} '
                f'and configuration): the remnant would count twice; use runs recorded with '
                f'different seeds')
        seen[key] = bag


def _single_threaded() -> bool:
    """This process has one thread (native ones counted: /proc/self/task)."""
    try:
        return len(os.listdir('/proc/self/task')) == 1
    except OSError:
        return False


def _plan(bag, m: dict) -> dict:
    """What to read from a run: its model, first sample, samples per period and whole
    periods (checked: excitation, a measurement of one period or more)."""
    npar = _get(bag, m, 'config', 'node_parameters')
    model = model_of(npar, f'{bag}: manifest.json')
    why = excitation_problems(model)
    if why:
        raise IdentificationError(f'{bag}: {why[0]}')
    rate = _number(bag, m, 'rate_hz')
    if rate != model.rate_hz:
        raise BagError(f"{bag}: manifest.json: rate_hz {rate:g} differs from the nodes' "
                       f'{model.rate_hz:g}')
    win = model.i_1.window
    start, dur = (_number(bag, m, 'measurement', k) for k in ('start_s', 'duration_s'))
    periods = int(np.floor(dur / win + 1e-9))
    if periods < 1:
        raise IdentificationError(
            f'{bag}: measurement of {dur:g} s is too short: one period of the disturbances '
            f'is {win:g} s')
    return {'model': model, 'n0': int(round(start * rate)), 'n': int(round(win * rate)),
            'periods': periods, 'period_s': win, 'duration_s': dur}


def _window(bag: Path, m: dict) -> dict:
    """The measurement's whole periods: {signal: (periods, samples per period)}, with
    'periods', 'unused_s' (of the measurement, s) and 'notes'."""
    from nms_msgs_py import EXPORT_COLUMNS, STICK_STATE
    from nms_msgs_py.convert import signals_from_records
    from nms_nodes.bag import read_records
    from nms_nodes.errors import RecordsError
    plan = _plan(bag, m)
    n0, n, periods = plan['n0'], plan['n'], plan['periods']
    stick_topic = '/nms/stick/state'
    topics = {tp for c, tp, _ in EXPORT_COLUMNS if c in SIGNALS + ('t',)} | {stick_topic}
    recs = read_records(bag, topics)
    if not recs:
        raise BagError(f'{bag}: no nms data topics in this bag')
    try:
        sig = signals_from_records(recs, SIGNALS + ('t',))
    except RecordsError as exc:
        raise BagError(f'{bag}: {exc}')
    notes = []
    have = (len(sig['t']) - n0) // n
    if have < 1:
        raise IdentificationError(f'{bag}: recording ends before the measurement window '
                                  f'({len(sig["t"])} samples, the window ends at sample '
                                  f'{n0 + n})')
    if have < periods:
        notes.append(f'{bag.name}: the recording ends {periods - have} period(s) early '
                     f'(a repaired bag?): {have} used')
        periods = have
    unused = plan['duration_s'] - periods * plan['period_s']
    end = n0 + periods * n
    out = {k: sig[k][n0:end].reshape(periods, n) for k in SIGNALS}
    for k in SIGNALS:
        if not np.all(np.isfinite(out[k])):
            raise IdentificationError(f'{bag}: {k} is not finite in the measurement window')
    for name in ('i_1', 'i_2'):
        if not np.any(out[name]):
            raise IdentificationError(f'{bag}: {name} is zero (no excitation)')
    status = recs[stick_topic][:, STICK_STATE.index['status']]
    status = status[(recs[stick_topic][:, 0] >= n0) & (recs[stick_topic][:, 0] < end)]
    hit = status != 0
    if np.any(hit):
        flags = int(np.bitwise_or.reduce(status.astype(np.int64)))
        which = ', '.join(w for b, w in _STATUS_BITS if flags & b) or f'status {flags}'
        what = (f'the stick was at its limits ({which}) in {int(hit.sum())} of {hit.size} '
                f'samples of the measurement')
        if hit.mean() > LIMIT_FRACTION:
            st = closed_loop(plan['model'].subject, plan['model'].stick, plan['model'].roll)
            why = (f'the closed loop recorded is unstable (largest real part '
                   f'{st.max_real:+.3f} 1/s)' if not st.stable
                   else 'the limits are too tight for this run')
            raise IdentificationError(f'{bag}: {what}: the loop left its linear range and '
                                      f'the linear analysis does not apply ({why})')
        notes.append(f'{bag.name}: {what}')
    return {**out, 'periods': periods, 'unused_s': unused, 'notes': notes}


def _subject_for(model: Model, subject_file: str | None, stick: int, hardware=None,
                 subject: str | None = None) -> tuple[P.Subject, dict, str]:
    """Fixed values: a given subject file, else the subject the runs were made with; with
    ``hardware`` (results of ``nms identify hardware``) its arm values for ``subject``
    replace theirs; and where they came from (``configuration.hardware_source``)."""
    from nms_nodes.config import load_subject
    if subject_file:
        subj, values, path = load_subject(subject_file, stick)
        source = f'subject file {path}'
    else:
        subj, values, source = model.subject, model.values, 'recorded subject'
    if hardware is None:
        return subj, values, source
    from nms_nodes.identify_hardware import hardware_for
    hw, text = hardware_for(hardware, subject or 'unknown')
    values = {**values, **hw}
    arm = replace(subj.arm, **hw)
    return P.Subject(subj.name, arm, subj.controller, subj.pilot), values, \
        f'{text}; the rest from the {source}'


def _segments(runs: list) -> list[dict]:
    """Every whole period of every run, each a repetition of the same disturbances."""
    return [{k: r[2][k][p] for k in SIGNALS} for r in runs for p in range(r[2]['periods'])]


def identify(runs: list, *, free=FREE_DEFAULT, subject_file: str | None = None,
             bias_correction: bool = True, variance: str = 'auto', detrend: int = 3,
             criterion: str = 'spec', hardware: Path | None = None,
             bandwidth: float = wh.BANDWIDTH, remnant_family: str = wh.FAMILY) -> dict:
    """Identify one configuration; returns the results dictionary (JSON-ready).

    runs: one group of :func:`load_runs`. Each whole period of the measurement of each run
    is one repetition: they are averaged (SPEC A6 step 1) and their scatter is the
    run-to-run variance. criterion: 'spec' (SPEC A6's J over the describing functions) or
    'ml' (the likelihood of the stick responses, which reaches the Cramer-Rao bound; see
    ``fit_responses``) or 'whittle' (every bin up to ``bandwidth`` rad/s, the remnant's
    ``remnant_family`` fitted too; started from the ml fit, and checked against it:
    :func:`nms_nodes.science.whittle.check`).
    The describing functions are estimated and reported either way.
    """
    if criterion not in CRITERIA:
        raise IdentificationError(f'criterion must be one of {", ".join(CRITERIA)}, got '
                                  f'{criterion!r}')
    if variance not in ('auto', 'runs', 'noise', 'pooled'):
        raise IdentificationError(f'variance must be auto, runs, noise or pooled, got '
                                  f'{variance!r}')
    free = check_free(free)
    wh.family_names(remnant_family)
    if not (math.isfinite(bandwidth) and bandwidth > 0):
        raise IdentificationError(f'bandwidth must be a positive number of rad/s, got '
                                  f'{bandwidth!r}')
    t0 = time.monotonic()
    bag0, m0 = runs[0][0], runs[0][1]
    model = model_of(_get(bag0, m0, 'config', 'node_parameters'), f'{bag0}: manifest.json')
    i1, i2, stick, roll = model.i_1, model.i_2, model.stick, model.roll
    window = i1.window
    segs = _segments(runs)
    n_seg = len(segs)
    noise_free = all(model_of(r[1]['config']['node_parameters']).noise_free for r in runs)
    asked = variance
    if variance == 'auto':
        # run scatter needs enough repetitions to be a usable weight; below that pool it
        # with the remnant seen at the non-excited bins. Noise-free runs are all alike:
        # only the non-excited bins (start-up transient, numerical error) say anything
        variance = 'noise' if noise_free else 'runs' if n_seg >= 6 else 'pooled'
    if variance == 'runs' and n_seg < 2:
        raise IdentificationError('need at least 2 runs or periods for run-to-run variance '
                                  '(or use --variance noise)')
    if variance == 'runs' and noise_free:
        raise IdentificationError('the runs are noise-free (remnant off): their run-to-run '
                                  'scatter is zero; use --variance noise (or auto)')
    if criterion == 'whittle' and noise_free:
        raise IdentificationError("criterion whittle fits the remnant's spectrum: these runs "
                                  'are noise-free (remnant off); use --criterion ml or spec')
    df = estimate(segs, i1.k, i2.k, window, variance=variance, detrend=detrend)
    stick_no = _get(bag0, m0, 'config', 'experiment', 'stick')
    from nms_nodes.identify_hardware import subject_name
    subject, fixed, source = _subject_for(model, subject_file, stick_no, hardware,
                                          subject_name(m0))
    sr = sp = ml = None
    if criterion in ('ml', 'whittle'):
        sr = stick_responses(segs, i1.k, i2.k, window, detrend=detrend)
        res = ml = fit_responses(sr, subject, stick, free=free, roll=roll)
    if criterion == 'whittle':
        sp = wh.spectra_from_runs(segs, i1.k, i2.k, window, bandwidth=bandwidth,
                                  detrend=detrend)
        res = wh.fit(sp, subject, stick, free=free, start=dict(zip(ml.names, ml.values)),
                     roll=roll, family=remnant_family)
    elif criterion == 'spec':
        res = fit(df, subject, stick, free=free, bias_correction=bias_correction, roll=roll)
    if not res.converged:
        raise IdentificationError(f'fit did not converge: {res.message}')
    if not np.all(np.isfinite(res.values)) or not np.all(np.isfinite(res.sd)):
        raise IdentificationError('fit is not identifiable (infinite standard deviation)')
    # a model subject's runs were made with the truth; a person's is unknown
    truth = model.values if subject_file is None and not m0.get('person') else None
    true_stab, cr, cr_fit = None, None, None
    if truth is not None:
        true_stab = closed_loop(model.subject, stick, roll).as_dict()
        if bound_error(model.subject) is None and true_stab['stable']:
            h = 1.0 / model.rate_hz

            def cr_at(sub):
                if criterion == 'whittle':
                    return wh.bound(sub, stick, i1, i2, n_seg, free=free, roll=roll,
                                    bandwidth=bandwidth, family=remnant_family).cr
                return bound(sub, stick, i1, i2, n_seg, free=res.names, roll=roll, h=h).cr
            cr = cr_at(model.subject)
            if res.stability.stable:  # the Fisher sd is taken there: compare like with like
                cr_fit = cr_at(wh.subject_at(model.subject, res.names, res.values))

    def cplx(h, v):
        return [{'re': float(a.real), 'im': float(a.imag), 'var': float(b)}
                for a, b in zip(h, v)]
    params = {}
    for i, name in enumerate(res.names):
        params[name] = {'value': float(res.values[i]), 'sd': float(res.sd[i])}
        if truth is not None:  # a model subject's remnant is SPEC A4's first-order one
            params[name]['true'] = float(truth.get(name, wh.true_value(model.subject, name)))
        if cr is not None:  # what any unbiased estimator could do with these runs
            params[name]['cramer_rao_sd'] = float(cr[i])
        if cr_fit is not None:  # the same at the estimate, where the reported sd is taken
            params[name]['cramer_rao_sd_at_estimate'] = float(cr_fit[i])
    extra = {}
    if sp is not None:
        J_at = wh.two_input_J(sr, subject, stick, res.names, res.values, roll)
        extra['whittle'] = whittle_summary(sp, res, ml, J_at)
    if sr is not None and ml is res:
        extra['stick_responses'] = {
            'i_1': cplx(sr.y1, sr.var1), 'i_2': cplx(sr.y2, sr.var2),
            'model': {'i_1': cplx(res.model[0], np.zeros(len(sr.y1))),
                      'i_2': cplx(res.model[1], np.zeros(len(sr.y2)))}}
    periods = [r[2]['periods'] for r in runs]
    notes = [n for r in runs for n in r[2]['notes']]
    unused = max(r[2]['unused_s'] for r in runs)
    if unused > 1e-6:
        notes.append(f'the measurement holds {min(periods)} whole period(s) of {window:g} s; '
                     f'up to {unused:.6g} s of it is not used')
    if noise_free:
        notes.append('noise-free runs (no remnant, no motor noise): the sd are what is left '
                     'of the start-up transient and the numerical error in the window, not a '
                     'noise level; there is no Cramer-Rao bound')
    notes += model_problems(m0['config']['node_parameters'])
    how = (f"SPEC A4's population means (its seven stable columns) and "
           f'{len(res.starts) - 1} Latin-hypercube points within a factor {START_SPREAD:g} of '
           f'them')
    if criterion == 'whittle':
        how = ("the two-input ml estimate (itself from SPEC A4's population means and a Latin "
               'hypercube around them) and the population means, the remnant from a grid of '
               f'corners {", ".join(f"{c:g}" for c in wh.CORNER_GRID)} rad/s, its std '
               'profiled')
    return {
        'format': 'nms-identification/1', 'software': __version__,
        'analysis': 'roll_tracking', 'bags': [str(r[0]) for r in runs], 'n_runs': len(runs),
        'configuration': {'subject_file': m0['config']['subject_file'],
                          # a person's session: who it was (the subject file is the model
                          # that gave the fixed values, not them)
                          'participant': subject_name(m0) if m0.get('person') else None,
                          'stick': stick_no,
                          'hardware_source': source,
                          'fixed': {k: v for k, v in fixed.items() if k not in res.names}},
        'measurement': {'period_s': window, 'periods_per_run': periods,
                        'repetitions': n_seg, 'unused_s': unused},
        'noise_free': noise_free,
        'method': {'free': list(res.names), 'bias_correction': bias_correction,
                   'variance': variance, 'variance_asked': asked, 'detrend_order': detrend,
                   'criterion': criterion, 'criterion_text': CRITERIA[criterion],
                   **({'bandwidth_rad_s': bandwidth, 'remnant_family': remnant_family}
                      if criterion == 'whittle' else {}),
                   'starts': {
                       'n': len(res.starts), 'reached_best': res.n_best,
                       'unstable_ends_set_aside': res.unstable_ends,
                       'how': how,
                       'tolerance': {'J': f'{SAME_J:g} (1 + J_best)',
                                     'values_relative': SAME_VALUE},
                       'values': [{'start': dict(zip(res.names, s0)),
                                   'end': None if s1 is None else dict(zip(res.names, s1)),
                                   'J': j, 'reached_best': ok}
                                  for s0, s1, j, ok in res.starts]}},
        'frequencies_rad_s': {'i_1': df.w1.tolist(), 'i_2': df.w2.tolist()},
        'H_e': {'i_1': cplx(df.H_e1, df.var_e1), 'i_2': cplx(df.H_e2, df.var_e2)},
        'H_x': {'i_1': cplx(df.H_x1, df.var_x1), 'i_2': cplx(df.H_x2, df.var_x2)},
        'parameters': params,
        'correlation': {'names': list(res.names), 'matrix': res.corr.tolist()},
        'warnings': (fit_warnings(res) + _below_bound(res, cr_fit, criterion)
                     + (extra['whittle']['check']['warnings'] + wh.rivals(res)
                        if sp is not None else [])),
        'notes': notes,
        'J': res.J, 'n_residuals': res.n_residuals, 'iterations': res.iterations,
        'stability': res.stability.as_dict(),
        'true_stability': true_stab,
        **extra,
        'wall_s': time.monotonic() - t0,
    }


def whittle_summary(sp: 'wh.Spectra', res, ml, J_ml_at_res: float) -> dict:
    """What the all-bin fit used and found beside the loop's values: the band, x_s's
    spectrum (the mean over repetitions of |Z - mu|^2 at each bin) against the fitted one,
    the two-input ML estimate it started from, and :func:`~nms_nodes.science.whittle.check`."""
    mu, S = res.model
    per = np.mean(np.abs(sp.Z - mu) ** 2, axis=0)
    return {'bandwidth_rad_s': float(sp.band.w[~sp.band.excited].max()),
            'n_bins': int(len(sp.band.w)), 'n_excited': int(sp.band.excited.sum()),
            'lowest_bin_rad_s': float(sp.band.w.min()),
            'w_rad_s': sp.band.w.tolist(), 'excited': sp.band.excited.tolist(),
            'periodogram': per.tolist(), 'spectrum_fit': S.tolist(),
            'two_input_ml': {n: {'value': float(v), 'sd': float(d)}
                             for n, v, d in zip(ml.names, ml.values, ml.sd)},
            'check': wh.check(ml, res, J_ml_at_res)}


def _below_bound(res, cr, criterion) -> list:
    """A reported sd under the Cramer-Rao bound at the fitted values (known for model
    subjects: the remnant's intensity is recorded) is wrong."""
    if cr is None:
        return []
    why = ("SPEC's J counts 60 correlated estimates as independent; --criterion ml gives an "
           'sd that holds' if criterion == 'spec' else 'the variance estimate is low')
    return [f'{n}: the reported sd {sd:.3g} is below the Cramer-Rao bound {c:.3g} at the '
            f'fitted values for these runs, so it is too small ({why})'
            for n, sd, c in zip(res.names, res.sd, cr) if sd < 0.9 * c]


def label(result: dict) -> str:
    """'subject4 st1': the subject file's name and the stick; a person's participant
    ('P07 st1'); ``label`` if set."""
    if result.get('label'):
        return result['label']
    name = result['configuration'].get('participant') or \
        Path(result['configuration']['subject_file']).stem.split('_stick')[0]
    return f'{name} st{result["configuration"]["stick"]}'


def _z(value, true, sd, fmt: str) -> str:
    return fmt.format((value - true) / sd) if sd and math.isfinite(sd) else 'n/a'


def write_table(results: list[dict], path: Path) -> None:
    """Table-5-style CSV: rows are parameters, columns subject x stick ('value (sd)')."""
    names = []
    for r in results:
        names += [n for n in r['parameters'] if n not in names]
    with open(path, 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(['param'] + [label(r) for r in results])
        for n in names:
            w.writerow([n] + [f'{r["parameters"][n]["value"]:.4g} ({r["parameters"][n]["sd"]:.2g})'
                              if n in r['parameters'] else '' for r in results])
        w.writerow(['J'] + [f'{r["J"]:.1f}' for r in results])
        w.writerow(['stable'] + [str(r['stability']['stable']).lower() for r in results])


def write_report(result: dict, out: Path) -> list[Path]:
    """Bode plots of H_e and H_x (estimates +-1 sd, fitted model) and a summary."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    out.mkdir(parents=True, exist_ok=True)
    # rebuild the fitted model on a dense grid: the fixed values the fit used, and its own
    bag = Path(result['bags'][0])
    m = manifest(bag) or {}
    model = model_of(_get(bag, m, 'config', 'node_parameters'), f'{bag}: manifest.json')
    stick = model.stick
    fixed = {**model.values, **result['configuration']['fixed']}
    fitted = P.subject_from_values('fitted', {
        **fixed, **{k: v['value'] for k, v in result['parameters'].items()}})
    wd = np.logspace(np.log10(0.3), np.log10(60.0), 300)
    he, hx = H_e_H_x(wd, fitted.arm, fitted.controller, fitted.pilot, stick)
    true = None
    if all('true' in p for p in result['parameters'].values()):
        ts = model.subject  # the truth: what the runs simulated
        true = H_e_H_x(wd, ts.arm, ts.controller, ts.pilot, stick)
    fig, ax = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    for col, (name, model) in enumerate((('H_e', he), ('H_x', hx))):
        ax[0, col].loglog(wd, np.abs(model), 'k-', lw=1.2, label='fitted model')
        ax[1, col].semilogx(wd, np.degrees(np.unwrap(np.angle(model))), 'k-', lw=1.2)
        if true is not None:
            ax[0, col].loglog(wd, np.abs(true[col]), 'g--', lw=1.0, label='true (model subject)')
            ax[1, col].semilogx(wd, np.degrees(np.unwrap(np.angle(true[col]))), 'g--', lw=1.0)
        for key, mk, lab in (('i_1', 'o', 'via i_1 (stick)'), ('i_2', 's', 'via i_2 (roll)')):
            w = np.array(result['frequencies_rad_s'][key])
            h = np.array([p['re'] + 1j * p['im'] for p in result[name][key]])
            sd = np.sqrt([p['var'] for p in result[name][key]])
            ax[0, col].errorbar(w, np.abs(h), yerr=sd, fmt=mk, ms=4, mfc='none', capsize=2,
                                label=lab)
            ph = np.degrees(np.angle(h))
            ref = np.degrees(np.unwrap(np.angle(np.interp(w, wd, model.real)
                                                + 1j * np.interp(w, wd, model.imag))))
            ph = ph + 360.0 * np.round((ref - ph) / 360.0)
            ax[1, col].errorbar(w, ph, yerr=np.degrees(sd / np.maximum(np.abs(h), 1e-12)),
                                fmt=mk, ms=4, mfc='none', capsize=2)
        unit = 'Nm/rad'
        ax[0, col].set_title(f'{name}  (m_s = H_e e + H_x x_s)')
        ax[0, col].set_ylabel(f'|{name}| ({unit})')
        ax[1, col].set_ylabel('phase (deg)')
        ax[1, col].set_xlabel('frequency (rad/s)')
        for a in ax[:, col]:
            a.grid(True, which='both', alpha=0.3)
    ax[0, 0].legend(fontsize=8)
    fig.suptitle(f'{label(result)}: {result["n_runs"]} runs, criterion '
                 f'{result["method"]["criterion"]}, J = {result["J"]:.1f}')
    fig.tight_layout()
    png = out / 'bode.png'
    fig.savefig(png, dpi=120)
    plt.close(fig)
    pngs = [png]
    wt = result.get('whittle')
    if wt:  # what the all-bin fit saw: x_s's spectrum bin by bin against the fitted one
        w, ex = np.array(wt['w_rad_s']), np.array(wt['excited'])
        per, S = np.array(wt['periodogram']), np.array(wt['spectrum_fit'])
        fig, ax = plt.subplots(figsize=(8, 4.5))
        ax.loglog(w[~ex], per[~ex], '.', ms=3, color='0.55', label='remnant-only bins')
        ax.loglog(w[ex], per[ex], 'o', ms=4, mfc='none', label='excited bins (about the '
                  'model response)')
        inband = w <= wt['bandwidth_rad_s'] + 1e-9
        ax.loglog(w[inband], S[inband], 'k-', lw=1.2, label='fitted S_x = |T_x|^2 S_r')
        ax.loglog(w[~inband], S[~inband], 'k:', lw=1.0,
                  label="above the band: the data's spread (the mean alone is fitted)")
        ax.set_xlabel('frequency (rad/s)')
        ax.set_ylabel('x_s spectrum (rad^2 per rad/s, two-sided)')
        reps = result['measurement']['repetitions']
        ck = wt['check']
        ax.set_title(f'{label(result)}: x_s spectrum, mean of {reps} repetitions\n'
                     f'check: the two-input data {"accept" if ck["agree"] else "REJECT"} the '
                     f'all-bin estimate (p = {ck["p"]:.2g})', fontsize=9)
        ax.grid(True, which='both', alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        pngs.append(out / 'spectrum.png')
        fig.savefig(pngs[-1], dpi=120)
        plt.close(fig)
    rows = []
    for n, p in result['parameters'].items():
        true = p.get('true')
        rows.append((n, f'{p["value"]:.4g}', f'{p["sd"]:.2g}',
                     '' if true is None else f'{true:.4g}',
                     '' if true is None else _z(p['value'], true, p['sd'], '{:+.2f}'),
                     f'{p["cramer_rao_sd"]:.2g}' if 'cramer_rao_sd' in p else ''))
    st = result['stability']
    verdict = 'stable' if st['stable'] else 'UNSTABLE'
    head = (f'{result["n_runs"]} runs; free parameters {", ".join(result["method"]["free"])}; '
            f'criterion {result["method"]["criterion"]} ({result["method"]["criterion_text"]}); '
            f'J = {result["J"]:.1f} over {result["n_residuals"]} residuals.')
    loop = (f'Closed loop with the fitted values: {verdict} (largest real part of the roots '
            f'{st["max_real_part"]:.3f} 1/s).')
    # one list for both pages: what the terminal says, the html says too
    items = ([('Fixed (hardware) values', _hardware_text(result)),
              ('Fit', _starts_text(result))]
             + ([('Cramer-Rao sd', 'the bound at the true values for these runs (the least '
                  'sd any unbiased estimator can have)')]
                if any('cramer_rao_sd' in q for q in result['parameters'].values()) else [])
             + [('Note', n) for n in result.get('notes', [])]
             + [('Warning', w) for w in result.get('warnings', [])]
             + [('Skipped', k['reason']) for k in result.get('skipped', [])])
    md = [f'# Roll-tracking identification: {label(result)}', '', head, '',
          '| parameter | estimate | sd | true | (est - true)/sd | Cramer-Rao sd |',
          '|---|---|---|---|---|---|']
    md += [f'| {" | ".join(r)} |' for r in rows]
    md += ['', loop.replace(verdict, f'**{verdict}**', 1), '']
    md += [f'- {k}: {v}' for k, v in items]
    md += ['', '![Bode plots](bode.png)', '']
    if wt:
        md += ['![x_s spectrum](spectrum.png)', '']
    (out / 'summary.md').write_text('\n'.join(md))
    tr = ''.join('<tr>' + ''.join(f'<td>{html.escape(c)}</td>' for c in r) + '</tr>'
                 for r in rows)
    li = ''.join(f'<li><b>{html.escape(k)}:</b> {html.escape(v)}</li>' for k, v in items)
    (out / 'summary.html').write_text(
        f'<!doctype html><meta charset="utf-8"><title>{html.escape(label(result))}</title>'
        f'<h1>Roll-tracking identification: {html.escape(label(result))}</h1>'
        f'<p>{html.escape(head)}</p><table border="1" cellpadding="4">'
        f'<tr><th>parameter</th><th>estimate</th><th>sd</th><th>true</th>'
        f'<th>(est-true)/sd</th><th>Cramer-Rao sd</th></tr>{tr}</table>'
        f'<p>{html.escape(loop)}</p><ul>{li}</ul>'
        f'<p><img src="bode.png" width="900"></p>'
        + ('<p><img src="spectrum.png" width="800"></p>' if wt else ''))
    return [*pngs, out / 'summary.md', out / 'summary.html']


def _writable(path: Path, what: str) -> Path:
    """``path`` as a file this command may write (checked before any analysis runs)."""
    path = Path(path)
    if path.is_dir():
        raise IdentificationError(f'{path}: is a directory; {what} must be a file name')
    if path.parent.exists() and not path.parent.is_dir():
        raise IdentificationError(f'{path.parent}: is not a directory')
    return path


def clean_json(obj):
    """JSON-ready: NaN and infinities (an undefined correlation) become null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: clean_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean_json(v) for v in obj]
    return obj


def run_identify(paths, out: Path, *, report: Path | None = None, table: Path | None = None,
                 free=FREE_DEFAULT, subject_file=None, bias_correction=True,
                 variance='auto', criterion='spec', echo=print,
                 hardware: Path | None = None, bandwidth: float = wh.BANDWIDTH,
                 remnant_family: str = wh.FAMILY) -> list[dict]:
    """``nms identify roll-tracking``: every configuration among ``paths``, each printed
    with :func:`summary_text`; results.json holds one result (or a list of them)."""
    out = _writable(out, '--out')
    table = _writable(table, '--table') if table else None
    if report and Path(report).exists() and not Path(report).is_dir():
        raise IdentificationError(f'{report}: exists and is not a directory (--report)')
    free = check_free(free)
    if hardware is not None and not Path(hardware).is_file():
        raise IdentificationError(f'{hardware}: no such file (--hardware)')
    skipped: list = []
    groups = load_runs(find_bags(paths), skipped)
    if not groups:
        raise IdentificationError('no run to identify: ' + (
            skipped[0]['reason'] + (f' (and {len(skipped) - 1} more)' if len(skipped) > 1
                                    else '') if skipped else 'no bag given'))
    results = []
    for runs in groups.values():
        res = identify(runs, free=free, subject_file=subject_file,
                       bias_correction=bias_correction, variance=variance,
                       criterion=criterion, hardware=hardware, bandwidth=bandwidth,
                       remnant_family=remnant_family)
        res['skipped'] = skipped  # left out of every configuration, with the reason
        results.append(res)
    for sk in skipped:
        echo(f'skipped: {sk["reason"]}')
    labels = [label(r) for r in results]
    for r, lab in zip(results, labels):
        if labels.count(lab) > 1:  # same subject and stick, other settings (lever, rate...)
            r['label'] = f'{lab} #{labels[:results.index(r) + 1].count(lab)}'
    for r in results:
        echo(summary_text(r))
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        with open(out, 'w') as f:
            json.dump(clean_json(results[0] if len(results) == 1 else results), f, indent=1)
        if table:
            table.parent.mkdir(parents=True, exist_ok=True)
            write_table(results, table)
        if report:
            for res in results:
                sub = Path(report)
                if len(results) > 1:
                    sub = sub / label(res).replace(' ', '_').replace('#', '')
                write_report(res, sub)
    except OSError as exc:
        raise IdentificationError(f'{exc.filename or out}: cannot write: '
                                  f'{exc.strerror or exc}')
    return results


def _hardware_text(res: dict) -> str:
    src = res['configuration'].get('hardware_source', 'recorded subject')
    if src == 'recorded subject':
        return (f'recorded subject: the values of {res["configuration"]["subject_file"]} the '
                f'runs were made with (for a model subject, the truth)')
    return src


def _starts_text(res: dict) -> str:
    st = res['method'].get('starts')
    if not st:
        return 'fit: one start'
    aside = st.get('unstable_ends_set_aside', 0)
    return (f'fit: {st["reached_best"]} of {st["n"]} starts reached the best minimum '
            f'({st["how"]})' + (f'; {aside} ended where the closed loop is unstable and were '
                                f'set aside' if aside else ''))


def summary_text(res: dict) -> str:
    crit = res.get('method', {}).get('criterion', 'spec')
    ms = res.get('measurement', {})
    per = ms.get('periods_per_run', [1])
    per_text = (f'{per[0]} period' + 's' * (per[0] > 1) if len(set(per)) == 1
                else f'{min(per)}-{max(per)} periods')
    lines = [f'{label(res)}: {res["n_runs"]} runs x {per_text} of {ms.get("period_s", 0):g} s '
             f'averaged, criterion {crit}, J = {res["J"]:.1f}, closed loop '
             f'{"stable" if res["stability"]["stable"] else "UNSTABLE"}',
             f'  fixed (hardware) values: {_hardware_text(res)}',
             f'  {_starts_text(res)}']
    has_cr = any('cramer_rao_sd' in p for p in res['parameters'].values())
    nw = max(8, *(len(n) for n in res['parameters']))
    lines.append(f'  {"param":{nw}s} {"estimate":>10s} {"sd":>9s} {"true":>9s} {"z":>6s}'
                 + (f' {"CR sd":>9s}' if has_cr else ''))
    for n, p in res['parameters'].items():
        t = p.get('true')
        lines.append(f'  {n:{nw}s} {p["value"]:10.4f} {p["sd"]:9.3g} '
                     + (f'{t:9.4f} {_z(p["value"], t, p["sd"], "{:+6.2f}"):>6s}'
                        if t is not None else '')
                     + (f' {p["cramer_rao_sd"]:9.4f}' if 'cramer_rao_sd' in p else ''))
    if has_cr:
        lines.append('  CR sd: the Cramer-Rao bound at the true values for these runs (the '
                     'least sd any unbiased estimator can have)')
    wt = res.get('whittle')
    if wt:
        lines.append(f'  band: {wt["n_bins"]} bins of x_s from {wt["lowest_bin_rad_s"]:.2f} to '
                     f'{wt["bandwidth_rad_s"]:.2f} rad/s ({wt["n_excited"]} excited, the rest '
                     f'the remnant alone)')
        lines.append('  two-input ml (the start): ' + ', '.join(
            f'{n} {p["value"]:.4g} ({p["sd"]:.2g})' for n, p in wt['two_input_ml'].items()))
        if wt['check']['agree']:  # a disagreement is a warning, printed below
            lines.append(f'  check: {wt["check"]["verdict"]}')
    lines += [f'  note: {n}' for n in res.get('notes', [])]
    lines += [f'  warning: {w}' for w in res.get('warnings', [])]
    return '\n'.join(lines)
