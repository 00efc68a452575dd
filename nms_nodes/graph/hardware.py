"""Stick-perturbation experiment (SPEC A5) as data-driven cores, one per node, and the
in-process reference simulation that the node graph reproduces bit for bit.

A session is a list of :class:`Trial` runs: the isometric calibration holds (the stick
held in position mode at neutral, the subject holding a known moment), then the tests of
:func:`~nms_nodes.science.perturbation.protocol` (run-in and run-out on the simulated stick
with the servo adding the negative offset moment, the test signal in position mode in
between). Each run is one bag. The cores:

* :class:`PerturbationStickCore` (stick_servo): the roll-tracking stick core with the mode
  switched by the timeline, and the protocol state with the force sensor's reading;
* :class:`HwArmCore` (arm_plant): the arm hardware, fed the subject's activation, started
  at the equilibrium of the held moment;
* :class:`HoldSubjectCore` (nms_controller): the model subject of SPEC A5, holding the
  activation the moment needs, with the coloured activation noise (part of it seen by the
  EMG, part not); it needs no feedback, so it runs ``LEAD`` ticks ahead of the stick;
* :class:`EmgCore` (emg_acquisition): raw EMG from a source (:mod:`nms_nodes.emg_sources`)
  per servo tick, the online envelope and the subject's error bar.

The same science as :func:`~nms_nodes.science.perturbation.simulate_test`, and exact too:
the stick and arm exchange stage values as in roll tracking, but each step is integrated
exactly (:class:`~nms_nodes.science.linear.ExactMap`, inputs quadratic through their stage
values), not by RK4: the 50 Hz position servo (h lambda = -0.63) made RK4's mid-step stick
states feed the arm a skin velocity that biased SPEC A5's B_c by +0.6 to +0.8 % and I_a by
up to +0.26 % (issue 23; test_graph_hardware.py checks the cores against the exact mechanics).
"""

from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass

import numpy as np
from scipy import linalg, signal

from nms_msgs_py import ARM_STATE, EMG_SLOTS, GRAPHS, SUBJECT_STATE
from nms_nodes.graph import roll_tracking as rt
from nms_nodes.science import emg
from nms_nodes.science import perturbation as pt
from nms_nodes.science.linear import ExactMap
from nms_nodes.science.models import ADMITTANCE, POSITION, ServoModel
from nms_nodes.science.params import ArmParams, StickParams

__all__ = ['EmgCore', 'EMG_ENV_T', 'EMG_RAW_T', 'HwArmCore', 'HoldSubjectCore', 'LEAD',
           'PERT_T', 'PerturbationStickCore', 'PHASE', 'session_trials', 'simulate_graph',
           'SUBJ_T', 'Trial']

STICK_T, ARM_T = rt.STICK_T, rt.ARM_T
SUBJ_T, PERT_T = '/nms/subject/state', '/nms/perturbation/state'
EMG_RAW_T, EMG_ENV_T = '/nms/emg/raw', '/nms/emg/envelope'
#: PERTURBATION_STATE phase codes.
PHASE = {'run_in': 0, 'test': 1, 'run_out': 2, 'calibration': 3}
#: Ticks the model subject runs ahead of the stick (it needs no feedback; the lead lets its
#: records go out in blocks without holding up the stick-arm loop).
LEAD = 32


@dataclass(frozen=True)
class Trial:
    """One run of a session: an isometric calibration hold or a test (SPEC A5).

    kind : 'calibration' | 'test'.
    index : the hold's or the test's place in the session (0-based, per kind).
    offset_force : N at the grip (+ pushes left); a hold's is its moment over the lever.
    signal : +1 the test signal, -1 its mirror image, 0 a hold.
    repetition : of this force and signal (0-based).
    lever : m, elbow to grip.
    run_in_s, run_out_s : test timeline (s); hold_s : length of a hold (s).
    """

    kind: str
    index: int
    offset_force: float
    signal: int = 0
    repetition: int = 0
    lever: float = 0.35
    run_in_s: float = pt.RUN_IN_S
    run_out_s: float = pt.RUN_OUT_S
    hold_s: float = 4.0

    @property
    def target_moment(self) -> float:
        """Moment about the elbow the subject holds (Nm)."""
        return self.offset_force * self.lever

    def timeline(self, rate_hz: float) -> pt.Timeline:
        if self.kind == 'calibration':
            return pt.Timeline(run_in=0.0, test=self.hold_s, run_out=0.0, rate_hz=rate_hz)
        return pt.Timeline(run_in=self.run_in_s, run_out=self.run_out_s, rate_hz=rate_hz)

    def n_ticks(self, rate_hz: float) -> int:
        return self.timeline(rate_hz).n

    def phases(self, rate_hz: float) -> np.ndarray:
        """(n,) PERTURBATION_STATE phase per tick."""
        tl = self.timeline(rate_hz)
        if self.kind == 'calibration':
            return np.full(tl.n, PHASE['calibration'])
        ph = np.full(tl.n, PHASE['run_in'])
        ph[tl.start:tl.stop] = PHASE['test']
        ph[tl.stop:] = PHASE['run_out']
        return ph

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def of(cls, d: dict) -> 'Trial':
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


def session_trials(seed: int, *, calibration_moments, hold_s: float, forces, signals,
                   repetitions: int, lever: float, run_in_s: float,
                   run_out_s: float) -> list[Trial]:
    """A session's runs: the calibration holds in the given order, then the tests of
    SPEC A5's protocol in its seeded random order."""
    holds = [Trial('calibration', i, float(m) / lever, lever=lever, hold_s=hold_s)
             for i, m in enumerate(calibration_moments)]
    tests = [Trial('test', s.index, s.offset_force, s.signal, s.repetition, lever, run_in_s,
                   run_out_s, hold_s)
             for s in pt.protocol(seed, forces=forces, signals=signals,
                                  repetitions=repetitions)]
    return holds + tests


def arm_equilibrium(arm: ArmParams, moment: float) -> np.ndarray:
    """[x_m, x_l, xd_l] at rest with the stick at x_s = 0 and the subject's moment on it
    (the statics of :func:`~nms_nodes.science.perturbation.simulate_test`)."""
    x_l = moment / arm.K_c
    return np.array([x_l + (arm.K_pec * x_l + moment) / arm.K_e, x_l, 0.0])


class PerturbationStickCore(rt.StickCore):
    """The stick servo of SPEC A5: admittance (the simulated stick) with the servo adding
    -M in run-in and run-out, position mode on ``x_s(start) + test signal`` in the test,
    a position hold at neutral in a calibration hold. After each step it also gives the
    protocol state of the tick with the force sensor's reading (m_s + white noise v)."""

    stepper = ExactMap   # the arm plant's too (HwArmCore)

    def __init__(self, stick: StickParams, run: rt.RunSpec, trial: Trial,
                 sensor_noise: float):
        self.trial = trial
        self.phase = trial.phases(1.0 / run.h)
        tl = trial.timeline(1.0 / run.h)
        self.start_tick, self.stop_tick = tl.start, tl.stop
        hold = trial.kind == 'calibration'
        super().__init__(stick, run, POSITION if hold else ADMITTANCE,
                         x_cmd=(lambda t: np.zeros_like(t)) if hold else None)
        M = trial.target_moment
        if not hold:
            self.u = rt.StageSignal(lambda t: np.full_like(t, -M), run.h)
            self.admittance = (self.servo, self.step_map, self.u)
            self.position = ServoModel.of(stick, POSITION)
            self.position_map = self.stepper(rt.stick_ss(self.position), run.h)
        self.sign = trial.signal
        self.v = sensor_noise * run.rng(3).standard_normal(run.n_ticks + 1)
        self.x_cmd = np.full(run.n_ticks + 1, np.nan)
        if hold:
            self.x_cmd[:] = 0.0
        self.test_signal = pt.spec_test_signal(self.sign if self.sign else 1)

    def _switch(self) -> bool:
        """At a switch tick k (the test signal's first and last): the servo of step k, which
        record k advertises (the arm integrates step k with it). Returns whether it
        switched."""
        if self.trial.kind == 'calibration' or self.safe_state:
            return False
        k, h = self.k, self.run.h
        if k == self.start_tick:
            x0, t0, sig = float(self.x[0]), k * h, self.test_signal
            self.servo, self.step_map, self.mode = self.position, self.position_map, POSITION
            self.u = rt.StageSignal(lambda t: x0 + sig.x(t - t0), h)
            span = np.arange(self.start_tick, self.stop_tick + 1)
            self.x_cmd[span] = x0 + sig.x((span - self.start_tick) * h)
        elif k == self.stop_tick:
            self.servo, self.step_map, self.u = self.admittance
            self.mode = ADMITTANCE
        else:
            return False
        return True

    def start(self):
        self._switch()
        return super().start()

    def offer(self, topic: str, rec: np.ndarray):
        k = self.k
        out = super().offer(topic, rec)
        if self._switch():  # record k + 1 goes out with the servo of its step
            out = [(STICK_T, self._record())]
        t = self.trial
        pstate = np.array([k, k * self.run.h, self.phase[k],
                           self.x_cmd[k] if self.phase[k] in (1, 3) else np.nan,
                           rec[ARM_STATE.index['m_s']] + self.v[k], t.index, t.offset_force,
                           t.signal, t.repetition, t.target_moment])
        # the stick's record (the next tick) first: it is the loop's, the other feeds none
        return out + [(PERT_T, pstate)]


class HwArmCore(rt.ArmCore):
    """The arm hardware (SPEC A2) driven by the subject's activation, from the equilibrium
    of the moment it holds."""

    inputs = (STICK_T, SUBJ_T)
    qm_slice = SUBJECT_STATE.slice('qm')
    stepper = ExactMap   # the stick servo's too (PerturbationStickCore)

    def __init__(self, arm: ArmParams, run: rt.RunSpec, trial: Trial):
        super().__init__(arm, run)
        self.x = arm_equilibrium(arm, trial.target_moment)
        self.ctrl_topic = SUBJ_T


def coloured_samples(n: int, sd: float, h: float, rng: np.random.Generator,
                     omega: float, zeta: float) -> np.ndarray:
    """(n,) exact samples, stationary from the first, of SPEC A5's 2nd-order coloured noise
    with output sd ``sd``."""
    A, G = pt.coloured_ss(omega, zeta)
    q = sd * sd / pt.coloured_variance(1.0, omega, zeta)
    Phi = linalg.expm(A * h)
    Q = pt.van_loan(A, G, q, h)
    L = pt.psd_sqrt(Q)
    x = pt.psd_sqrt(linalg.solve_discrete_lyapunov(Phi, Q)) @ rng.standard_normal(2)
    e = rng.standard_normal((n, 2)) @ L.T
    out = np.empty(n)
    for k in range(n):
        out[k] = x[0]
        x = Phi @ x + e[k]
    return out


class HoldSubjectCore:
    """SPEC A5's model subject (nms_controller): it holds the activation that the moment
    needs with the stick at neutral (from its internal model of its arm), plus the coloured
    fluctuation of its activation. q_c = K_q / (1 + tau_q s) of the activation's envelope is
    what the EMG sees; q_w, coloured with sd ``qw_sd`` (Nm) / m_max, is not; q_m = q_c + q_w
    drives the arm. Stage values are linear between samples (first-order hold)."""

    inputs = (STICK_T,)

    def __init__(self, subject: pt.ModelSubject, run: rt.RunSpec, trial: Trial,
                 lead: int = LEAD):
        self.run, self.lead = run, lead
        n, h = run.n_ticks + 1, run.h
        arm, nz = subject.arm, subject.noise
        rng = run.rng(4)
        a0 = trial.target_moment / pt.isometric_gain(arm) / subject.K_q
        self.a = a0 + coloured_samples(n, subject.activation_sd, h, rng, nz.omega_w,
                                       nz.zeta_w)
        sos = signal.butter(emg.SRE_ORDER, emg.SRE_CUTOFF_HZ, fs=1.0 / h, output='sos')
        q_ideal = signal.sosfilt(sos, self.a, zi=signal.sosfilt_zi(sos) * self.a[0])[0]
        Pc, G0c, G1c = pt.foh(np.array([[-1.0 / subject.tau_q]]),
                              np.array([[subject.K_q / subject.tau_q]]), h)
        self.q_c = np.empty(n)
        z = subject.K_q * q_ideal[0]
        for k in range(n):
            self.q_c[k] = z
            if k + 1 < n:
                z = Pc[0, 0] * z + G0c[0, 0] * q_ideal[k] + G1c[0, 0] * q_ideal[k + 1]
        self.q_w = coloured_samples(n, nz.qw_sd / arm.m_max, h, rng, nz.omega_w, nz.zeta_w)
        self.q_m = self.q_c + self.q_w
        self.k = 0
        self._seen = 0

    @property
    def done(self) -> bool:
        return self.k >= self.run.n_ticks

    def _records(self, upto: int):
        out = []
        qm, h = self.q_m, self.run.h
        while self.k < min(upto, self.run.n_ticks):
            k = self.k
            mid = 0.5 * (qm[k] + qm[k + 1])
            out.append((SUBJ_T, np.array([k, k * h, qm[k], self.q_c[k], self.q_w[k],
                                          self.a[k], qm[k], mid, mid, qm[k + 1]])))
            self.k += 1
        return out

    def start(self):
        return self._records(self.lead)

    def offer(self, topic: str, rec: np.ndarray):
        rt._expect(topic, rec, self._seen)
        self._seen += 1
        return self._records(int(rec[0]) + 1 + self.lead)


class EmgCore:
    """emg_acquisition's core: per servo tick k, the source's ``ratio`` raw samples of that
    tick's interval (activation held over it), the online envelope (SRE of the raw EMG, no
    cardiac removal) sampled at t_k, and SPEC A5's error bar from the test signal's start
    (base level: the last second of the run-in). Fed the subject's state (model source: its
    activation) or the stick's state (a person: the amplifier's stream, paced by the tick).
    """

    def __init__(self, source, ratio: int, run: rt.RunSpec, trial: Trial, *,
                 slice_s: float = emg.SCORE_SLICE_S, tau_s: float = emg.SCORE_TAU_S,
                 full_v: float = emg.SCORE_FULL_V):
        self.source, self.ratio, self.run, self.trial = source, ratio, run, trial
        self.inputs = (SUBJ_T,) if source.kind == 'model' else (STICK_T,)
        rate = 1.0 / run.h
        self.used = len(source.channels)
        self.env = emg.EnvelopeFilter(emg.SRE_ORDER, emg.SRE_CUTOFF_HZ, rate * ratio,
                                      self.used)
        names = list(source.channels)
        self.score_idx = [names.index(c) for c in emg.SCORE_CHANNELS if c in names]
        tl = trial.timeline(rate)
        self.score_from = tl.start if trial.kind == 'test' else None
        self.base_from = max(0, tl.start - int(round(rate)))
        self.base_rows: list = []
        self.score: emg.ErrorScore | None = None
        self.score_kw = dict(slice_s=slice_s, tau_s=tau_s, full_v=full_v)
        source.start_run(run.n_ticks * ratio, run.seed)
        self.k = 0

    @property
    def done(self) -> bool:
        return self.k >= self.run.n_ticks

    def offer(self, topic: str, rec: np.ndarray):
        k = rt._expect(topic, rec, self.k)
        if self.done:
            return []
        a = rec[SUBJECT_STATE.index['a']] if topic == SUBJ_T else None
        raw = self.source.read(self.ratio, None if a is None else np.full(self.ratio, a))
        h_raw = self.run.h / self.ratio
        j = k * self.ratio + np.arange(self.ratio)
        rows = np.column_stack((j, j * h_raw, raw))
        out = [(EMG_RAW_T, row) for row in rows]
        sre = self.env.step(raw[:, :self.used])[0]
        bar = 0.0
        if self.score_from is not None and self.score_idx:
            if self.base_from <= k < self.score_from:
                self.base_rows.append(sre[self.score_idx])
            elif k >= self.score_from:
                if self.score is None:
                    self.score = emg.ErrorScore(np.mean(self.base_rows, axis=0),
                                                1.0 / self.run.h, **self.score_kw)
                bar = float(self.score.step(sre[None, self.score_idx])[0])
        row = np.full(EMG_SLOTS, np.nan)
        row[:self.used] = sre
        out.append((EMG_ENV_T, np.concatenate(([k, k * self.run.h], row, [bar]))))
        self.k += 1
        return out


def planned_records(n_ticks: int, ratio: int) -> dict[str, int]:
    """Records per topic of one run (the raw EMG has ``ratio`` per tick)."""
    return {tp.name: tp.records_per_run(n_ticks, ratio if tp.name == EMG_RAW_T else 1)
            for tp in GRAPHS['hardware_perturbation'].topics}


def block_sizes(max_block: int, ratio: int) -> dict[str, int]:
    """Records per message: the stick-arm loop one per tick; the subject, which leads by
    ``LEAD`` ticks, at most half its lead; the rest feed no cycle."""
    return {STICK_T: 1, ARM_T: 1, SUBJ_T: max(1, min(max_block, LEAD // 2)),
            PERT_T: max_block, EMG_RAW_T: max_block * ratio, EMG_ENV_T: max_block}


def simulate_graph(cores: dict, blocks: dict[str, int], planned: dict[str, int],
                   experiment: str = 'hardware_perturbation') -> dict[str, np.ndarray]:
    """In-process reference: deliver records between the cores (by node name) of
    ``experiment``'s graph, in the graph's message blocks, until all are done. Returns
    {topic: (n_records, layout size) array} in publication order."""
    graph = GRAPHS[experiment]
    consumers: dict[str, list] = {}
    for name in graph.core_nodes:
        for tp in cores[name].inputs:
            consumers.setdefault(tp, []).append(cores[name])
    blocker = rt.Blocker(blocks, 0, planned)
    queue: deque = deque()

    def emit(out):
        for topic, rec in out:
            queue.extend((topic, r) for r in blocker.add(topic, rec))

    for name in graph.core_nodes:
        if hasattr(cores[name], 'start'):
            emit(cores[name].start())
    recs: dict[str, list] = {}
    while queue:
        topic, rec = queue.popleft()
        recs.setdefault(topic, []).append(rec)
        for core in consumers.get(topic, ()):
            emit(core.offer(topic, rec))
    stalled = [n for n in graph.core_nodes if not cores[n].done]
    if stalled:
        raise RuntimeError(f'reference simulation stalled ({", ".join(stalled)})')
    return {tp: np.array(v) for tp, v in recs.items()}
