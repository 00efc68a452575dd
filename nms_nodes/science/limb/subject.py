"""A model subject for Study B (SPEC B6): plans bursts, has motor noise, learns.

The subject's internal forward model maps a rectangular excitation burst (amplitude A,
duration D) to an end angle: by default (``internal_model: naive``) a torque ``G A`` on the
limb it believes in (inertia, viscous and Coulomb friction, no Stribeck term) for D, then
coasting to rest (closed form, :func:`naive_end_angle`); or a muscle on that limb
(``muscle``, :mod:`.internal`). Only the actuator gain G (Nm per unit excitation) is learned: its
log is ``ln(gain_prior) + x_fast + x_slow``, the two states of Smith et al. (2006)'s
two-rate model, updated after each trial from the error between the log gain that would
have produced the observed end angle and the believed one:

    x_fast <- a_fast x_fast + b_fast e,   x_slow <- a_slow x_slow + b_slow e.

Because the gain is of the actuator practised with, a silent switch of actuator over- or
undershoots. A use-dependent gain in vigor raises the planned amplitude with practice
(exponential law), and the duration is then chosen by the internal model to reach the
target: bursts get shorter and stronger, movement times fall. Motor noise is
signal-dependent (amplitude sd proportional to the amplitude) plus timing noise on the
duration. When the limb, slowing down after the burst, is predicted (by the same internal
limb model) to stop short of the target window, a corrective burst follows after a reaction
delay; it is recorded as ground truth, and the primary movement's predicted stop, not the
corrected end, is what the subject learns from.

The subject perceives the display's limb angle each frame (speed by frame differences).
All random draws come from the numpy Generator the caller passes (seeded).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
import math

import numpy as np

from nms_nodes.science.emg import BASELINE_V, GAIN_V
from nms_nodes.science.limb import task as T
from nms_nodes.science.limb.internal import INTERNAL_MODELS, MUSCLE_MODEL, muscle_end_angle

__all__ = ['Burst', 'calibration_excitation', 'coast', 'Correction', 'earliest_new_onset',
           'excitation', 'gain', 'learn', 'model_end_angle', 'naive_end_angle', 'observed_gain',
           'perceive', 'Plan',
           'plan_duration', 'Record', 'SubjectParams', 'SubjectState', 'vigor']


@dataclass(frozen=True)
class SubjectParams:
    """Parameters of a model subject (SPEC B6) [choice values, documented defaults].

    The shipped subject (``config/limb_subjects/limb_subject1.yaml``, what ``nms
    experiment`` and ``nms study`` run) differs from these defaults where issue 24
    calibrated it to the study's practised speeds: weaker, longer bursts (amplitude 3.2 to
    4.6 %, up to 2.5 s), a prior gain of 65, corrections decided at 70 % of the peak speed
    with a burst as strong as the primary one. The defaults are the faster subject the
    estimators' tests and the recovery benchmark were built on.

    internal_model : the family of its internal forward model (:mod:`.internal`):
        ``naive`` (a force generator; hypothesis H0) or ``muscle`` (a prior representation
        of muscle dynamics, H1).
    model_inertia, model_damping, model_coulomb : the limb the subject believes in
        (kg m^2, Nm s/rad, Nm; defaults SPEC B1's).
    gain_prior : believed actuator gain before practice (Nm per unit excitation).
    a_fast, b_fast : fast state retention and learning rate (Smith et al. 2006: 0.59, 0.21).
    a_slow, b_slow : slow state (Smith et al. 2006: 0.992, 0.02; here 0.998 and 0.05, so
        that a session's learning is not mostly forgotten between trials and its time
        constant is tens of trials).
    amp_start, amp_final, amp_trials : planned amplitude (vigor) after n practice trials,
        amp_final + (amp_start - amp_final) exp(-n / amp_trials).
    dur_min, dur_max : planned durations are kept in this range (s).
    amp_cv : signal-dependent noise, sd of the executed amplitude over the planned one.
    dur_cv : sd of the executed duration over the planned one.
    onset_min, onset_max : the burst starts this long after the limb is freed (uniform, s).
    correct : whether the subject corrects movements that stop short.
    correction_fraction : the stop prediction is made once the speed has fallen below this
        fraction of the movement's peak (the limb is coasting).
    correction_margin : corrects when the predicted stop is more than this short of the
        target centre (rad; default the target window's half-width).
    delay_min, delay_max : reaction delay from the decision to the corrective burst (s).
    correction_amp : amplitude of a corrective burst over the current planned amplitude.
    mvc_level : excitation of a maximal voluntary contraction.
    emg_gain_v, emg_baseline_v : this subject's EMG sd at full excitation and at rest (V).
    """

    internal_model: str = 'naive'
    model_inertia: float = 0.5
    model_damping: float = 1.5
    model_coulomb: float = 0.4659
    gain_prior: float = 70.0
    a_fast: float = 0.59
    b_fast: float = 0.21
    a_slow: float = 0.998
    b_slow: float = 0.05
    amp_start: float = 0.08
    amp_final: float = 0.20
    amp_trials: float = 60.0
    dur_min: float = 0.02
    dur_max: float = 1.5
    amp_cv: float = 0.05
    dur_cv: float = 0.05
    onset_min: float = 0.3
    onset_max: float = 0.6
    correct: bool = True
    correction_fraction: float = 0.3
    correction_margin: float = math.radians(4.0)
    delay_min: float = 0.15
    delay_max: float = 0.25
    correction_amp: float = 0.5
    mvc_level: float = 1.0
    emg_gain_v: float = GAIN_V
    emg_baseline_v: float = BASELINE_V

    def __post_init__(self):
        if self.internal_model not in INTERNAL_MODELS:
            raise ValueError(f'internal_model={self.internal_model!r}: must be one of '
                             f'{", ".join(INTERNAL_MODELS)}')
        for name in ('model_inertia', 'model_damping', 'model_coulomb', 'gain_prior',
                     'amp_trials', 'dur_min', 'amp_start', 'amp_final', 'mvc_level'):
            if not getattr(self, name) > 0.0:
                raise ValueError(f'SubjectParams.{name} must be > 0, got '
                                 f'{getattr(self, name)}')
        if not (0.0 <= self.onset_min <= self.onset_max and
                0.0 <= self.delay_min <= self.delay_max and self.dur_min < self.dur_max):
            raise ValueError('SubjectParams: need onset_min <= onset_max, '
                             'delay_min <= delay_max, dur_min < dur_max')


@dataclass(frozen=True)
class Burst:
    """A rectangular excitation burst: onset (s), amplitude (1), duration (s)."""

    onset: float
    amplitude: float
    duration: float


@dataclass(frozen=True)
class Plan:
    """A trial's primary movement as planned and as executed (ground truth).

    target (rad); gain : believed gain (Nm); amplitude, duration : planned; burst : executed.
    """

    target: float
    gain: float
    amplitude: float
    duration: float
    burst: Burst


@dataclass(frozen=True)
class Correction:
    """A corrective submovement (ground truth): decided at t_decision (s) when the primary
    movement was predicted to stop at theta_predicted (rad); its burst."""

    t_decision: float
    theta_predicted: float
    burst: Burst


@dataclass(frozen=True)
class Record:
    """What the subject did and learned on one trial (ground truth)."""

    index: int
    plan: Plan | None
    correction: Correction | None
    theta_observed: float
    gain_observed: float
    gain_after: float


@dataclass(frozen=True)
class SubjectState:
    """Explicit state: learning states, practice count, the current trial's plan and what
    was perceived of it, and the bursts under way or to come (kept across trials until
    they end)."""

    x_fast: float = 0.0
    x_slow: float = 0.0
    practice: int = 0
    trial: int = -1
    plan: Plan | None = None
    correction: Correction | None = None
    bursts: tuple = ()
    theta_prev: float = math.nan
    t_prev: float = math.nan
    peak_speed: float = 0.0
    done: bool = False


# -- the internal forward model --------------------------------------------------------------

def model_end_angle(gain, amplitude, duration, p: SubjectParams = SubjectParams()):
    """End angle (rad) the subject's internal model (``p.internal_model``, see
    :mod:`.internal`) predicts for a burst from rest."""
    if p.internal_model == MUSCLE_MODEL:
        return muscle_end_angle(gain, amplitude, duration, p.model_inertia, p.model_damping,
                                p.model_coulomb)
    return naive_end_angle(gain, amplitude, duration, p)


def naive_end_angle(gain, amplitude, duration, p: SubjectParams = SubjectParams()):
    """End angle (rad) the naive internal model predicts for a burst from rest.

    I w' = G A - T_C - f w during the burst (if G A > T_C; else no motion), then
    I w' = -T_C - f w until rest: both closed form.
    """
    tau = p.model_inertia / p.model_damping
    vc = p.model_coulomb / p.model_damping
    x = np.maximum(np.asarray(gain, float) * amplitude / p.model_damping - vc, 0.0)
    dec = -np.expm1(-np.asarray(duration, float) / tau)
    theta_b = x * (duration - tau * dec)
    return theta_b + coast(x * dec, p)


def coast(omega, p: SubjectParams = SubjectParams()):
    """Distance (rad) the believed limb coasts from speed omega (rad/s, >= 0) to rest."""
    tau = p.model_inertia / p.model_damping
    vc = p.model_coulomb / p.model_damping
    w = np.maximum(np.asarray(omega, float), 0.0)
    return tau * w - vc * tau * np.log1p(w / vc)


def _bisect(fn, lo, hi, n=60):
    """Root of an increasing fn on [lo, hi] (clipped to the ends)."""
    if fn(lo) >= 0.0:
        return lo
    if fn(hi) <= 0.0:
        return hi
    for _ in range(n):
        mid = 0.5 * (lo + hi)
        if fn(mid) > 0.0:
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


def plan_duration(gain, amplitude, distance, p: SubjectParams = SubjectParams()) -> float:
    """Burst duration (s) the internal model says reaches ``distance`` (rad)."""
    return _bisect(lambda d: float(model_end_angle(gain, amplitude, d, p)) - distance,
                   p.dur_min, p.dur_max)


def observed_gain(amplitude, duration, theta, p: SubjectParams = SubjectParams()) -> float:
    """The gain (Nm) with which the internal model ends at theta for this burst; a movement
    that did not happen gives the gain at which motion starts."""
    g0 = p.model_coulomb / amplitude
    if theta <= 0.0:
        return g0
    lg = _bisect(lambda lg: float(model_end_angle(math.exp(lg), amplitude, duration, p))
                 - theta, math.log(g0), math.log(g0) + 12.0)
    return math.exp(lg)


def gain(state: SubjectState, p: SubjectParams = SubjectParams()) -> float:
    """Believed actuator gain (Nm per unit excitation)."""
    return p.gain_prior * math.exp(state.x_fast + state.x_slow)


def vigor(practice: int, p: SubjectParams = SubjectParams()) -> float:
    """Planned amplitude after ``practice`` trials (use-dependent)."""
    return p.amp_final + (p.amp_start - p.amp_final) * math.exp(-practice / p.amp_trials)


# -- behaviour ---------------------------------------------------------------------------------

def perceive(state: SubjectState, display: T.DisplayState, rng: np.random.Generator,
             p: SubjectParams = SubjectParams()) -> SubjectState:
    """Update the subject from one frame of the display: plan when the limb is freed,
    decide on a correction while it coasts."""
    s = state
    t, th = display.t, display.limb_angle
    if display.trial != s.trial:
        s = replace(s, trial=display.trial, plan=None, correction=None, peak_speed=0.0,
                    done=False)
    if display.phase in (T.ACTIVE, T.MOVING):
        if s.plan is None:
            plan = _plan(s, _target(display), t, rng, p)
            s = replace(s, plan=plan, bursts=_add(s.bursts, plan.burst, t))
        w = (th - s.theta_prev) / (t - s.t_prev) if t > s.t_prev else 0.0
        assert s.plan is not None  # planned just above
        b, b_target = s.plan.burst, s.plan.target
        if t >= b.onset:
            s = replace(s, peak_speed=max(s.peak_speed, w))
        if (p.correct and s.correction is None and t > b.onset + b.duration and w > 0.0
                and w < p.correction_fraction * s.peak_speed):
            pred = th + float(coast(w, p))
            if pred < b_target - p.correction_margin:
                corr = _correction(s, t, pred, rng, p)
                s = replace(s, correction=corr, bursts=_add(s.bursts, corr.burst, t))
    return replace(s, theta_prev=th, t_prev=t)


def _add(bursts: tuple, burst: Burst, t: float) -> tuple:
    """The bursts still under way at t, and the new one (which starts at t or later)."""
    return tuple(b for b in bursts if b.onset + b.duration > t) + (burst,)


def _target(display: T.DisplayState) -> float:
    return next(c.angle for c in display.circles if c.name == 'target')


def _plan(s: SubjectState, target: float, t: float, rng, p: SubjectParams) -> Plan:
    g = gain(s, p)
    amp = vigor(s.practice, p)
    dur = plan_duration(g, amp, target, p)
    a_x = amp * max(0.0, 1.0 + p.amp_cv * rng.standard_normal())
    d_x = dur * max(0.1, 1.0 + p.dur_cv * rng.standard_normal())
    onset = t + rng.uniform(p.onset_min, p.onset_max)
    return Plan(target, g, amp, dur, Burst(onset, min(a_x, 1.0), d_x))


def _correction(s: SubjectState, t: float, pred: float, rng, p: SubjectParams):
    amp = p.correction_amp * vigor(s.practice, p)
    assert s.plan is not None  # a correction follows a planned burst
    dur = plan_duration(gain(s, p), amp, s.plan.target - pred, p)
    a_x = amp * max(0.0, 1.0 + p.amp_cv * rng.standard_normal())
    d_x = dur * max(0.1, 1.0 + p.dur_cv * rng.standard_normal())
    onset = t + rng.uniform(p.delay_min, p.delay_max)
    return Correction(t, pred, Burst(onset, min(a_x, 1.0), d_x))


def learn(state: SubjectState, result: T.TrialResult, p: SubjectParams = SubjectParams()
          ) -> tuple[SubjectState, Record]:
    """Update the internal model from a trial's outcome (two-rate rule) and count practice.

    The observed end of the primary movement is the predicted stop when it was corrected,
    else the trial's end angle; a trial voided before the limb left the start circle counts
    as no movement; one voided later teaches nothing.
    """
    s = state
    plan = s.plan
    if plan is None or (result.voided and not math.isnan(result.t_left)):
        return s, Record(result.spec.index, plan, s.correction, math.nan, math.nan,
                         gain(s, p))
    if s.correction is not None:
        th = s.correction.theta_predicted
    elif result.voided:
        th = 0.0
    else:
        th = result.theta_end
    g_obs = observed_gain(plan.amplitude, plan.duration, th, p)
    e = math.log(g_obs) - math.log(gain(s, p))
    s = replace(s, x_fast=p.a_fast * s.x_fast + p.b_fast * e,
                x_slow=p.a_slow * s.x_slow + p.b_slow * e,
                practice=s.practice + (0 if result.voided else 1), done=True)
    return s, Record(result.spec.index, plan, s.correction, th, g_obs, gain(s, p))


def excitation(state: SubjectState, times, p: SubjectParams = SubjectParams()) -> np.ndarray:
    """The subject's excitation (1) at the given times (s): its bursts, zero between."""
    t = np.asarray(times, float)
    u = np.zeros_like(t)
    for b in state.bursts:
        on = (t >= b.onset) & (t < b.onset + b.duration)
        u = np.where(on, np.maximum(u, b.amplitude), u)
    return u


def earliest_new_onset(p: SubjectParams = SubjectParams()) -> float:
    """A burst decided at t starts at t + this or later (s): the excitation is known this far
    ahead, which lets a simulation process the EMG in blocks."""
    return min(p.onset_min, p.delay_min)


def calibration_excitation(times, schedule, ramp_s: float, p: SubjectParams = SubjectParams()
                           ) -> np.ndarray:
    """Excitation during the B2 calibration: relaxed, except in the MVC segments, where it
    ramps to ``mvc_level`` over ``ramp_s`` and holds."""
    t = np.asarray(times, float)
    u = np.zeros_like(t)
    for seg in schedule:
        if seg.kind != 'mvc':
            continue
        on = (t >= seg.start) & (t < seg.start + seg.duration)
        ramp = np.clip((t - seg.start) / ramp_s, 0.0, 1.0) if ramp_s > 0 else 1.0
        u = np.where(on, p.mvc_level * ramp, u)
    return u
