"""In-process reference simulation of a Study B session at 75 Hz (SPEC B2-B6).

A model subject (:mod:`.subject`) is calibrated (SPEC B2: its EMG synthesised by
:func:`nms_nodes.science.emg.synthesize_emg` at the raw rate and enveloped by
:class:`.excitation.AdcEnvelope`), then runs the 276 trials of :func:`.protocol.schedule`:
each frame, the subject perceives the display, its excitation for the coming frame becomes
raw EMG, the envelope is sampled at the frame's end by the ADC and normalised (that
excitation drives the plant over the next frame: one frame from muscle to ADC to plant, as
in the lab's loop), the plant (:class:`.plant.Plant`, the trial's actuator) advances one
frame, and the trial logic (:mod:`.task`) steps.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
import math
import time

import numpy as np

from nms_nodes.science.emg import synthesize_emg
from nms_nodes.science.limb import subject as S
from nms_nodes.science.limb import task as T
from nms_nodes.science.limb.excitation import (AdcEnvelope, Calibration, calibrate,
                                               calibration_schedule, trial_windows)
from nms_nodes.science.limb.params import (ACTUATORS, ExcitationParams, PlantParams,
                                           ProtocolParams, TaskParams)
from nms_nodes.science.limb.plant import Plant
from nms_nodes.science.limb.protocol import schedule

__all__ = ['calibrate_subject', 'SAMPLE_COLUMNS', 'Session', 'simulate_session']

#: Per-sample columns (SI): sample k is the instant t = k / 75 s.
SAMPLE_COLUMNS = ('t', 'trial', 'target', 'actuator', 'phase', 'command', 'femg',
                  'excitation', 'activation', 'force', 'l_ce', 'v_ce', 'theta', 'omega')


@dataclass(frozen=True)
class Session:
    """A simulated session.

    samples : dict of per-sample arrays (SAMPLE_COLUMNS): trial (index into the schedule),
        target (rad), actuator and phase (str), command (the subject's excitation at t),
        femg (envelope at the ADC, V), excitation (normalised, driving the plant from t to
        the next frame), activation, force (N), l_ce (m; NaN for the force generator),
        v_ce (m/s; NaN likewise), theta (rad), omega (rad/s).
    trials : dict of per-trial columns, one row per attempt (a voided trial is repeated).
    results, records : the task's :class:`.task.TrialResult` and the subject's
        :class:`.subject.Record` per attempt.
    calibration : the B2 calibration of this subject.
    elapsed_s, cpu_s : wall and process CPU time of the simulation (s).
    """

    samples: dict
    trials: dict
    results: list
    records: list
    calibration: Calibration
    elapsed_s: float
    cpu_s: float


def calibrate_subject(subject: S.SubjectParams, rng: np.random.Generator,
                      params: ExcitationParams = ExcitationParams()) -> Calibration:
    """Run the B2 calibration with a model subject: its EMG through the ADC envelope."""
    sched = calibration_schedule(params)
    total = sched[-1].start + sched[-1].duration
    n = int(round(total * params.adc_rate_hz)) * params.decimation
    t_raw = np.arange(n) / params.raw_rate_hz
    u = S.calibration_excitation(t_raw, sched, params.mvc_ramp_s, subject)
    emg = synthesize_emg(u, params.raw_rate_hz, rng, gain_v=subject.emg_gain_v,
                         baseline_v=subject.emg_baseline_v)
    femg = AdcEnvelope(params).step(emg[:, 0])
    rest, mvc = trial_windows(femg, sched, params)
    return calibrate(rest, mvc, params)


def simulate_session(group: str, subject: S.SubjectParams = S.SubjectParams(), seed: int = 0,
                     *, plant: PlantParams = PlantParams(),
                     excitation: ExcitationParams = ExcitationParams(),
                     task: TaskParams = TaskParams(),
                     protocol: ProtocolParams = ProtocolParams(),
                     n_trials: int | None = None, emg_chunk: int | None = None) -> Session:
    """Simulate one subject of ``group`` (the actuator practised with) over the protocol.

    seed : seeds three independent streams (calibration EMG, session EMG, the subject).
    n_trials : only the first n scheduled trials (tests); default all (276).
    emg_chunk : frames of EMG processed per block (default: as many as the subject's
        earliest new burst onset allows, 11; 1 is frame by frame; the result is the same).
    """
    t0, c0 = time.perf_counter(), time.process_time()
    # separate streams: the EMG's noise does not depend on how it is blocked
    rng_cal, rng_emg, rng_sub = (np.random.default_rng(s)
                                 for s in np.random.SeedSequence(seed).spawn(3))
    calib = calibrate_subject(subject, rng_cal, excitation)
    if abs(plant.rate_hz - excitation.adc_rate_hz) > 1e-9:
        raise ValueError('the plant rate must be the ADC rate (SPEC B2/B4: both 75 Hz)')
    plants = {a: Plant(replace(plant, actuator=a)) for a in ACTUATORS}
    dt = 1.0 / plant.rate_hz
    dec = excitation.decimation
    safe = max(1, int(S.earliest_new_onset(subject) / dt + 1e-9))
    chunk = safe if emg_chunk is None else int(emg_chunk)
    if not 1 <= chunk <= safe:
        raise ValueError(f'emg_chunk must be in [1, {safe}], got {emg_chunk}')
    raw_offsets = np.arange(chunk * dec) / excitation.raw_rate_hz
    adc = AdcEnvelope(excitation)
    thresh, span = calib.thresh, calib.femg_mvc - calib.thresh
    cols: dict[str, list] = {c: [] for c in SAMPLE_COLUMNS}
    results, records = [], []
    queue = schedule(group, protocol)[:n_trials]
    sstate = S.SubjectState()
    best = math.nan
    k = 0
    u = femg = 0.0
    i = 0
    c_end = 0   # the EMG is processed for frames up to c_end (exclusive)
    c_cmd = c_femg = None
    while i < len(queue):
        spec = queue[i]
        pl = plants[spec.actuator]
        t = k / plant.rate_hz
        out = T.start(T.new_trial(spec, t, best), 0.0, task, plant.limb)
        ps = pl.rest_state()
        po = pl.output(ps)
        result = None
        while True:
            sstate = S.perceive(sstate, out.display, rng_sub, subject)
            if k >= c_end:
                # the excitation of the next `chunk` frames is known now (no burst decided
                # within them can start before they end): EMG, envelope, ADC in one block
                c_cmd = S.excitation(sstate, t + raw_offsets, subject)
                emg = synthesize_emg(c_cmd, excitation.raw_rate_hz, rng_emg,
                                     gain_v=subject.emg_gain_v,
                                     baseline_v=subject.emg_baseline_v)
                c_femg = adc.step(emg[:, 0])
                c_end = k + chunk
            assert c_cmd is not None and c_femg is not None  # the first frame made them
            j = chunk - (c_end - k)
            cols['t'].append(t)
            cols['trial'].append(spec.index)
            cols['target'].append(spec.target)
            cols['actuator'].append(spec.actuator)
            cols['phase'].append(out.state.phase)
            cols['command'].append(c_cmd[j * dec])
            cols['femg'].append(femg)
            cols['excitation'].append(u)
            cols['activation'].append(ps.activation)
            cols['force'].append(po.force)
            cols['l_ce'].append(ps.l_ce)
            cols['v_ce'].append(ps.v_ce)
            cols['theta'].append(ps.theta)
            cols['omega'].append(ps.omega)
            ps, po = pl.hold_step(ps, u) if out.hold else pl.step(ps, u)
            femg = float(c_femg[j])   # the ADC sample at the end of this frame
            u = min(max((max(femg, thresh) - thresh) / span, 0.0), 1.0)
            k += 1
            t = k / plant.rate_hz
            out = T.step(out.state, t, ps.theta, ps.omega, task, plant.limb)
            if out.result is not None:
                result = out.result
                sstate, rec = S.learn(sstate, result, subject)
                results.append(result)
                records.append(rec)
                if not result.voided:
                    best = result.best_time
            if out.finished:
                break
        if result is None or not (result.voided and task.repeat_voided):
            i += 1
    samples = {c: np.asarray(v) for c, v in cols.items()}
    trials = _trial_table(results, records, samples)
    return Session(samples, trials, results, records, calib, time.perf_counter() - t0,
                   time.process_time() - c0)


def _trial_table(results, records, samples) -> dict:
    """Per-attempt columns: the task's measures, the subject's ground truth, peaks."""
    rows = []
    idx = samples['trial']
    for r, rec in zip(results, records):
        sel = idx == r.spec.index
        tt = samples['t'][sel]
        moving = (tt >= r.t_free) & (tt <= (r.t_detect if not r.voided else np.inf))
        om = samples['omega'][sel][moving]
        ex = samples['excitation'][sel][moving]
        plan, corr = rec.plan, rec.correction
        rows.append({
            'index': r.spec.index, 'block': r.spec.block, 'trial': r.spec.trial,
            'kind': r.spec.kind, 'target': r.spec.target, 'actuator': r.spec.actuator,
            'voided': r.voided, 'reason': r.reason, 't_free': r.t_free, 't_left': r.t_left,
            't_stop': r.t_stop, 'movement_time': r.movement_time, 'theta_end': r.theta_end,
            'error': r.error, 'abs_error': abs(r.error), 'success': r.success,
            'new_best': r.new_best, 'best_time': r.best_time,
            'peak_speed': float(om.max()) if om.size else math.nan,
            'mean_speed': (abs(r.theta_end) / r.movement_time if r.movement_time > 0
                           else math.nan),
            'peak_excitation': float(ex.max()) if ex.size else math.nan,
            'planned_amplitude': plan.amplitude if plan else math.nan,
            'planned_duration': plan.duration if plan else math.nan,
            'amplitude': plan.burst.amplitude if plan else math.nan,
            'duration': plan.burst.duration if plan else math.nan,
            'onset': plan.burst.onset if plan else math.nan,
            'gain_belief': plan.gain if plan else math.nan,
            'gain_observed': rec.gain_observed, 'gain_after': rec.gain_after,
            'theta_primary': rec.theta_observed,
            'corrected': corr is not None,
            't_correction': corr.burst.onset if corr else math.nan,
            'correction_amplitude': corr.burst.amplitude if corr else math.nan,
            'correction_duration': corr.burst.duration if corr else math.nan,
        })
    return {key: np.asarray([row[key] for row in rows]) for key in rows[0]} if rows else {}
