"""The virtual-limb study (Study B, SPEC B1-B6) as data-driven cores, one per node, at the
75 Hz frame rate, and the in-process reference simulation the node graph reproduces.

One run is one session: the EMG calibration of SPEC B2 (pause, rest and MVC segments),
then the 276 trials of the protocol (B4). Per frame k the loop is
``task -> subject -> EMG -> task``:

* :class:`LimbTaskCore` (virtual_limb_task) publishes frame k's display state and plant
  state; when frame k's ADC sample arrives it steps the plant over the frame with the
  excitation of the previous sample (one frame from muscle to ADC to plant), turns the new
  sample into the next excitation with the calibration, and steps the trial logic;
* :class:`LimbSubjectCore` (nms_controller) learns from a trial's result, perceives the
  frame's display and gives its excitation at the frame's raw samples, with its own record
  of what it planned and corrected;
* :class:`LimbEmgCore` (emg_acquisition) makes the frame's raw EMG (a model subject's from
  its excitation; a person's from the amplifier) and the ADC envelope sample.

A session's length is not known in advance (trials end when the limb stops; a voided trial
is repeated): the task ends it with an ``end`` record, and the other cores end on it.

With ``emg_chunk=1`` the science's own session simulation
(:func:`nms_nodes.science.limb.simulate.simulate_session`) computes exactly these numbers:
test_graph_virtual_limb.py checks it bit for bit.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field, replace
import math
from typing import Any

import numpy as np

from nms_msgs_py import (LIMB_ACTUATORS, LIMB_DECIMATION, LIMB_EMG_ADC, LIMB_KINDS,
                         LIMB_PHASES, LIMB_SUBJECT_STATE, LIMB_TASK_STATE)
from nms_nodes.errors import ConfigError
from nms_nodes.graph import roll_tracking as rt
from nms_nodes.science.emg import synthesize_emg
from nms_nodes.science.limb import subject as S
from nms_nodes.science.limb import task as T
from nms_nodes.science.limb.excitation import (AdcEnvelope, calibrate, calibration_schedule,
                                               trial_windows)
from nms_nodes.science.limb.params import (ExcitationParams, PlantParams, ProtocolParams,
                                           TaskParams)
from nms_nodes.science.limb.plant import Plant
from nms_nodes.science.limb.protocol import schedule, TrialSpec

__all__ = ['ADC_T', 'CalibrationFailed', 'LimbEmgCore', 'LimbSetup', 'LimbSubjectCore',
           'LimbTaskCore', 'RAW_T', 'simulate_session_graph', 'SUBJ_T', 'TASK_T',
           'VOID_REASONS']

TASK_T, SUBJ_T = '/nms/limb/task', '/nms/limb/subject'
RAW_T, ADC_T = '/nms/emg/raw', '/nms/emg/adc'
TI, SI = LIMB_TASK_STATE.index, LIMB_SUBJECT_STATE.index
U = slice(SI['u1'], SI[f'u{LIMB_DECIMATION}'] + 1)  # the frame's raw-sample excitations
PHASE_CODE = {p: i for i, p in enumerate(LIMB_PHASES)}
#: ``void_reason`` codes.
VOID_REASONS = ('', T.NO_MOVEMENT, T.NO_STOP, 'stopped from outside')
SOUND_BITS = {T.DING: 1, T.BUZZ: 2, T.APPLAUSE: 4}


class CalibrationFailed(ConfigError):
    """The session's EMG calibration is missing or degenerate (SPEC B2)."""


@dataclass(frozen=True)
class LimbSetup:
    """What every core of a session shares: the group (the actuator practised), the
    parameters of the science, and the seed (three streams: calibration EMG, session EMG,
    the subject, as the science's session simulation)."""

    group: str
    seed: int
    plant: PlantParams = PlantParams()
    excitation: ExcitationParams = ExcitationParams()
    task: TaskParams = TaskParams()
    protocol: ProtocolParams = ProtocolParams()
    n_trials: int | None = None
    max_voided: int = 50
    segments: list = field(default_factory=list, compare=False)

    def __post_init__(self):
        if self.excitation.decimation != LIMB_DECIMATION:
            raise ConfigError(f'the raw EMG rate must be {LIMB_DECIMATION} x the frame rate '
                              f'({LIMB_DECIMATION * self.excitation.adc_rate_hz:g} Hz), got '
                              f'{self.excitation.raw_rate_hz:g} Hz')
        if abs(self.plant.rate_hz - self.excitation.adc_rate_hz) > 1e-9:
            raise ConfigError('the plant rate must be the ADC rate (SPEC B2/B4: both 75 Hz)')
        self.segments.extend(calibration_schedule(self.excitation))

    @property
    def rate_hz(self) -> float:
        return self.plant.rate_hz

    @property
    def n_calibration(self) -> int:
        """Frames of the calibration (before the first trial)."""
        last = self.segments[-1]
        return int(round((last.start + last.duration) * self.excitation.adc_rate_hz))

    def trials(self) -> list[TrialSpec]:
        return schedule(self.group, self.protocol)[:self.n_trials]

    def rngs(self):
        """(calibration EMG, session EMG, subject) generators."""
        return tuple(np.random.default_rng(s) for s in np.random.SeedSequence(self.seed).spawn(3))

    def max_frames(self) -> int:
        """Most frames a session can take (every trial to its timeouts, the allowed voided
        trials repeated): the run's tick budget."""
        tp = self.task
        per = (tp.ready_s + tp.leave_timeout_s + tp.stop_timeout_s
               + max(tp.feedback_s, tp.void_s)) * self.rate_hz + 2
        return self.n_calibration + int(math.ceil(per)) * (len(self.trials()) + self.max_voided)

    def segment_at(self, k: int):
        """The calibration segment of frame k (k < n_calibration)."""
        t = (k + 0.5) / self.rate_hz
        return next((s for s in self.segments if s.start <= t < s.start + s.duration),
                    self.segments[-1])


def _code(seq, value) -> int:
    return seq.index(value)


class LimbTaskCore:
    """virtual_limb_task: calibration, trial logic (B4), the plants of both actuators (B1,
    B3; swapped per trial), the excitation from the ADC sample (B2)."""

    inputs = (ADC_T,)

    def __init__(self, setup: LimbSetup, run: rt.RunSpec):
        self.s, self.run = setup, run
        self.plants = {a: Plant(replace(setup.plant, actuator=a)) for a in LIMB_ACTUATORS}
        self.queue = setup.trials()
        self.n_cal = setup.n_calibration
        self.cal_femg: list[float] = []
        self.calibration: Any = None
        self.k = 0
        self.i = 0
        self.voided = 0
        self.best = math.nan
        self.u = self.femg = 0.0
        # the trial's output and plant state: None until the calibration is done
        self.out: Any = None
        self.result: Any = None
        self.ps: Any = None
        self.po: Any = None
        self.ended = False
        self.end_reason = ''
        self.paused = False  # the experimenter's pause: the next trial waits at the start

    @property
    def done(self) -> bool:
        return self.ended

    def pause(self, on: bool):
        """The experimenter's pause (on) or resume: a trial still at the start (ready) waits
        there, the limb held, and its ready time starts again on resume; a trial under way
        runs to its end first."""
        self.paused = bool(on)

    def ts(self, k: int) -> float:
        """Session time of frame k (the science's clock: 0 at the first trial)."""
        return (k - self.n_cal) / self.run_rate

    @property
    def run_rate(self) -> float:
        return self.s.rate_hz

    def start(self):
        if self.n_cal == 0:
            self._calibrated()
        return [(TASK_T, self._record())]

    def offer(self, topic: str, rec: np.ndarray):
        k = rt._expect(topic, rec, self.k)
        femg = float(rec[LIMB_EMG_ADC.index['femg']])
        if k < self.n_cal:
            self.cal_femg.append(femg)
            self.k += 1
            if self.k == self.n_cal:
                self._calibrated()
            return [(TASK_T, self._record())]
        # the reference's frame: the plant over the frame with the excitation of the last
        # sample, then this frame's sample becomes the next excitation, then the logic
        pl = self.plants[self.out.state.spec.actuator]
        self.ps, self.po = pl.hold_step(self.ps, self.u) if self.out.hold \
            else pl.step(self.ps, self.u)
        self.femg = femg
        self.u = self.calibration.excitation(femg)
        self.k += 1
        ts = self.ts(self.k)
        if self.paused and self.out.state.phase == T.READY:
            self.out = replace(self.out, state=replace(self.out.state, t_phase=ts))
        self.out = T.step(self.out.state, ts, self.ps.theta, self.ps.omega, self.s.task,
                          self.s.plant.limb)
        self.result = self.out.result
        if self.result is not None and not self.result.voided:
            self.best = self.result.best_time
        if self.out.finished:
            r = self.out.state.result
            if r is not None and r.voided and self.s.task.repeat_voided:
                self.voided += 1
                if self.voided > self.s.max_voided:
                    return self._end(f'more than {self.s.max_voided} voided trials')
            else:
                self.i += 1
            if self.i >= len(self.queue):
                return self._end('')
            self._new_trial(ts)
        return [(TASK_T, self._record())]

    def stop(self, reason: str):
        """From outside (the EMG lost, an abort): the trial is voided and the limb held (the
        safe state); returns the record that says so."""
        if self.out is not None and not self.ended:
            st = T.void(self.out.state, self.ts(self.k), reason)
            self.out = T.TaskOutput(st, T.display(st, self.ts(self.k), self.ps.theta),
                                    True, False, st.result, False)
            self.result = st.result
        return self._end(reason)

    def _end(self, reason: str):
        self.ended, self.end_reason = True, reason
        return [(TASK_T, self._record(end=True))]

    def _calibrated(self):
        rest, mvc = trial_windows(np.asarray(self.cal_femg), self.s.segments, self.s.excitation)
        try:
            self.calibration = calibrate(rest, mvc, self.s.excitation)
        except ConfigError as exc:
            raise CalibrationFailed(str(exc)) from None
        self._new_trial(0.0)

    def _new_trial(self, ts: float):
        spec = self.queue[self.i]
        self.out = T.start(T.new_trial(spec, ts, self.best), 0.0, self.s.task, self.s.plant.limb)
        self.result = None
        pl = self.plants[spec.actuator]
        self.ps = pl.rest_state()
        self.po = pl.output(self.ps)

    def _record(self, end: bool = False) -> np.ndarray:
        rec = np.full(LIMB_TASK_STATE.size, np.nan)
        k = self.k
        rec[:3] = (k, k / self.run_rate, self.ts(k))
        rec[TI['excitation']], rec[TI['femg']] = self.u, self.femg
        rec[TI['hold']] = 1.0
        rec[TI['result']] = rec[TI['voided']] = rec[TI['void_reason']] = 0.0
        rec[TI['sounds']] = rec[TI['target_green']] = 0.0
        if self.out is None:  # the calibration
            seg = self.s.segment_at(k)
            rec[TI['trial']], rec[TI['block']], rec[TI['kind']] = -1, 0, -1
            rec[TI['phase']] = PHASE_CODE['end'] if end else PHASE_CODE[seg.kind]
            rec[TI['theta']] = rec[TI['omega']] = 0.0
            rec[TI['best_time']] = math.nan
            return rec
        st, disp, ps = self.out.state, self.out.display, self.ps
        spec = st.spec
        rec[TI['trial']], rec[TI['block']] = spec.index, spec.block
        rec[TI['kind']] = _code(LIMB_KINDS, spec.kind)
        rec[TI['target']] = spec.target
        rec[TI['actuator']] = _code(LIMB_ACTUATORS, spec.actuator)
        rec[TI['phase']] = PHASE_CODE['end'] if end else PHASE_CODE[
            'pause' if self.paused and st.phase == T.READY else st.phase]
        rec[TI['theta']], rec[TI['omega']] = ps.theta, ps.omega
        rec[TI['activation']], rec[TI['force']] = ps.activation, self.po.force
        rec[TI['l_ce']], rec[TI['v_ce']] = ps.l_ce, ps.v_ce
        rec[TI['hold']] = 1.0 if (self.out.hold or end) else 0.0
        rec[TI['target_green']] = float(disp.circles[1].colour == T.GREEN)
        rec[TI['sounds']] = sum(SOUND_BITS[x] for x in disp.sounds)
        rec[TI['best_time']] = st.best_time
        r = self.result
        if r is not None:
            rec[TI['result']], rec[TI['voided']] = 1.0, float(r.voided)
            rec[TI['void_reason']] = (VOID_REASONS.index(r.reason) if r.reason in VOID_REASONS
                                      else 3) if r.voided else 0
            for f in ('t_free', 't_left', 't_stop', 't_detect', 'movement_time', 'theta_end',
                      'theta_detect', 'error'):
                rec[TI[f]] = getattr(r, f)
            rec[TI['success']], rec[TI['new_best']] = float(r.success), float(r.new_best)
        return rec


def spec_of(rec: np.ndarray, protocol: ProtocolParams = ProtocolParams()) -> TrialSpec:
    """The scheduled trial a task record belongs to."""
    i = int(rec[TI['trial']])
    return TrialSpec(i, int(rec[TI['block']]), i % protocol.trials_per_block + 1,
                     LIMB_KINDS[int(rec[TI['kind']])], float(rec[TI['target']]),
                     LIMB_ACTUATORS[int(rec[TI['actuator']])])


def result_of(rec: np.ndarray, protocol: ProtocolParams = ProtocolParams()) -> T.TrialResult:
    """The trial result a task record carries (``result`` = 1)."""
    voided = bool(rec[TI['voided']])

    def f(name: str) -> float:
        return float(rec[TI[name]])
    return T.TrialResult(spec_of(rec, protocol), f('t_free'), f('t_left'), f('t_stop'),
                         f('t_detect'), f('movement_time'), f('theta_end'), f('theta_detect'),
                         f('error'), bool(rec[TI['success']]), bool(rec[TI['new_best']]),
                         f('best_time'), voided,
                         VOID_REASONS[int(rec[TI['void_reason']])] if voided else '')


def display_of(rec: np.ndarray, task: TaskParams = TaskParams()) -> T.DisplayState:
    """What the subject sees at a frame (the parts a model subject uses)."""
    target = float(rec[TI['target']])
    circles = (T.Circle('start', 0.0, task.start_radius, T.YELLOW),
               T.Circle('target', target, task.target_tol,
                        T.GREEN if rec[TI['target_green']] else T.YELLOW))
    return T.DisplayState(float(rec[TI['ts']]), int(rec[TI['trial']]),
                          LIMB_PHASES[int(rec[TI['phase']])], float(rec[TI['theta']]), 0.0,
                          0.0, T.MAGENTA, circles, (), ())


class LimbSubjectCore:
    """nms_controller in the virtual-limb study: SPEC B6's model subject."""

    inputs = (TASK_T,)

    def __init__(self, setup: LimbSetup, subject: S.SubjectParams, run: rt.RunSpec):
        self.s, self.p, self.run = setup, subject, run
        self.rng = setup.rngs()[2]
        self.state = S.SubjectState()
        self.records: list = []
        dec, raw = setup.excitation.decimation, setup.excitation.raw_rate_hz
        self.offsets = np.arange(dec) / raw
        self.k = 0
        self.ended = False

    @property
    def done(self) -> bool:
        return self.ended

    def offer(self, topic: str, rec: np.ndarray):
        k = rt._expect(topic, rec, self.k)
        self.k += 1
        if rec[TI['phase']] == PHASE_CODE['end']:
            self.ended = True
            return []
        out = np.full(LIMB_SUBJECT_STATE.size, np.nan)
        out[:2] = rec[:2]
        ex = self.s.excitation
        if rec[TI['trial']] < 0:      # the calibration: rest, or an MVC when asked
            t_raw = (k * ex.decimation + np.arange(ex.decimation)) / ex.raw_rate_hz
            u = S.calibration_excitation(t_raw, self.s.segments, ex.mvc_ramp_s, self.p)
            out[SI['planned']] = out[SI['corrected']] = 0.0
        else:
            if rec[TI['result']]:
                self.state, r = S.learn(self.state, result_of(rec, self.s.protocol), self.p)
                self.records.append(r)
            self.state = S.perceive(self.state, display_of(rec, self.s.task), self.rng,
                                    self.p)
            u = S.excitation(self.state, float(rec[TI['ts']]) + self.offsets, self.p)
            plan, corr = self.state.plan, self.state.correction
            out[SI['planned']] = float(plan is not None)
            if plan is not None:
                out[SI['gain_belief']], out[SI['onset']] = plan.gain, plan.burst.onset
                out[SI['amplitude']], out[SI['duration']] = (plan.burst.amplitude,
                                                             plan.burst.duration)
            out[SI['corrected']] = float(corr is not None)
            if corr is not None:
                out[SI['t_decision']], out[SI['theta_predicted']] = (corr.t_decision,
                                                                     corr.theta_predicted)
                out[SI['correction_onset']] = corr.burst.onset
        out[U] = u
        return [(SUBJ_T, out)]


class LimbEmgCore:
    """emg_acquisition in the virtual-limb study: the frame's raw EMG of the muscle (slot 1)
    and the ADC envelope sample at the frame's end (SPEC B2). A model subject's EMG is
    synthesised from its excitation (the calibration's and the session's from their own
    streams, the envelope from rest at the first trial, as the science's simulation); a
    source (an amplifier, a replay) gives a person's, paced by the task's frames."""

    def __init__(self, setup: LimbSetup, run: rt.RunSpec, *, subject: S.SubjectParams | None,
                 source=None):
        self.s, self.run, self.source = setup, run, source
        self.p: Any = subject
        # a model subject's EMG follows its excitation; the task's frames end the session
        # (and pace a person's amplifier)
        self.model = source is None or source.kind == 'model'
        self.inputs = (SUBJ_T, TASK_T) if self.model else (TASK_T,)
        self.n_task = 0
        self.rng_cal, self.rng_emg, _ = setup.rngs()
        self.adc = AdcEnvelope(setup.excitation)
        self.dec = setup.excitation.decimation
        if self.inputs == (TASK_T,):
            source.start_run(run.n_ticks * self.dec, run.seed)
        self.k = 0
        self.ended = False

    @property
    def done(self) -> bool:
        return self.ended

    def offer(self, topic: str, rec: np.ndarray):
        if topic == TASK_T:
            rt._expect(topic, rec, self.n_task)
            self.n_task += 1
            if rec[TI['phase']] == PHASE_CODE['end']:
                self.ended = True
                return []
            if self.model:
                return []
        k = rt._expect(topic, rec, self.k)
        self.k += 1
        n_cal = self.s.n_calibration
        if k == n_cal:
            self.adc = AdcEnvelope(self.s.excitation)  # the session's envelope from rest
        if topic == SUBJ_T:
            u = rec[U]
            raw = synthesize_emg(u, self.s.excitation.raw_rate_hz,
                                 self.rng_cal if k < n_cal else self.rng_emg,
                                 gain_v=self.p.emg_gain_v, baseline_v=self.p.emg_baseline_v)
            block = np.full((self.dec, 8), np.nan)
            block[:, 0] = raw[:, 0]
        else:
            block = self.source.read(self.dec)
        femg = float(self.adc.step(block[:, 0])[0])
        j = k * self.dec + np.arange(self.dec)
        rows = np.column_stack((j, j / self.s.excitation.raw_rate_hz, block))
        out = [(RAW_T, row) for row in rows]
        out.append((ADC_T, np.array([k, k / self.s.rate_hz, femg])))
        return out


def planned_records(n_ticks: int) -> dict[str, int]:
    """Most records per topic of a session of at most ``n_ticks`` frames (the raw EMG has
    LIMB_DECIMATION per frame); the session's end says how many there were."""
    from nms_msgs_py import GRAPHS
    return {tp.name: tp.records_per_run(n_ticks, LIMB_DECIMATION if tp.name == RAW_T else 1)
            for tp in GRAPHS['virtual_limb'].topics}


def block_sizes(max_block: int) -> dict[str, int]:
    """One record per message in the frame loop; the raw EMG of a frame in one message."""
    return {TASK_T: 1, SUBJ_T: 1, ADC_T: 1, RAW_T: LIMB_DECIMATION}


def simulate_session_graph(setup: LimbSetup, subject: S.SubjectParams,
                           n_ticks: int | None = None) -> dict:
    """In-process reference of a session through the graph's cores; returns {topic:
    records} and, under 'subject_records', the model subject's own per-trial records."""
    n = n_ticks or setup.max_frames()
    run = rt.RunSpec(n, 1.0 / setup.rate_hz, setup.seed)
    task, sub = LimbTaskCore(setup, run), LimbSubjectCore(setup, subject, run)
    emg = LimbEmgCore(setup, run, subject=subject)
    consumers: dict = {TASK_T: [sub, emg], SUBJ_T: [emg], ADC_T: [task]}
    queue: deque = deque(task.start())
    recs: dict[str, list] = {}
    while queue:
        topic, rec = queue.popleft()
        recs.setdefault(topic, []).append(rec)
        for core in consumers.get(topic, ()):
            queue.extend(core.offer(topic, rec))
    out: dict[str, Any] = {tp: np.array(v) for tp, v in recs.items()}
    out['subject_records'] = sub.records
    out['end_reason'] = task.end_reason
    return out
