"""Trial logic and display state of Study B (SPEC B4), as a 75 Hz step function.

A trial runs through phases:

- ``ready``: the limb is put at rest at the start (``reset``) and held for ``ready_s``;
- ``active``: the limb is free; the trial waits for it to leave the start circle;
- ``moving``: it has left; the trial waits for it to stop (|omega| < stop_speed for
  stop_window; the stop time is the start of that still window);
- ``feedback``: the limb is held where it stopped; ding or buzz, the movement time and the
  best successful time so far, applause for a new best; after ``feedback_s`` the trial is
  ``done``;
- ``void``: the trial was voided (timeout, or :func:`void` from outside, e.g. lost EMG): the
  limb is held (the safe state) and the reason shown for ``void_s``, then ``done``.

Everything is plain data: :class:`TaskState` in, :class:`TaskOutput` (new state, display
state, plant commands, the result when it becomes known) out. Times in s, angles in rad.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
import math

from nms_nodes.science.limb.params import LimbParams, TaskParams
from nms_nodes.science.limb.protocol import TrialSpec

__all__ = ['ACTIVE', 'APPLAUSE', 'BUZZ', 'Circle', 'DING', 'display', 'DisplayState', 'DONE',
           'FEEDBACK', 'GREEN', 'HELD', 'MAGENTA', 'MOVING', 'new_trial', 'NO_MOVEMENT', 'NO_STOP',
           'READY', 'start', 'step', 'target_colour', 'TaskOutput', 'TaskState', 'TrialResult',
           'VOID', 'void', 'WHITE', 'YELLOW']

READY, ACTIVE, MOVING, FEEDBACK, VOID, DONE = ('ready', 'active', 'moving', 'feedback',
                                               'void', 'done')
#: Phases in which the plant holds the limb.
HELD = (READY, FEEDBACK, VOID, DONE)

DING, BUZZ, APPLAUSE = 'ding', 'buzz', 'applause'
YELLOW, GREEN, MAGENTA, WHITE = 'yellow', 'green', 'magenta', 'white'

#: Void reasons of the trial logic itself.
NO_MOVEMENT = 'no movement: the limb did not leave the start circle'
NO_STOP = 'no stop: the limb did not come to rest'

_EPS = 1e-9   # s: frame times are sums of 1/75 s


@dataclass(frozen=True)
class TrialResult:
    """The outcome of one trial.

    t_free : when the limb was freed (s); t_left : when it left the start circle; t_stop :
    start of the still window; t_detect : when the stop was detected (end of the window);
    movement_time = t_stop - t_left; theta_end : limb angle at t_stop; theta_detect : at
    t_detect; error = theta_end - target (rad, signed); success : |error| <= target_tol;
    new_best : a successful time better than every earlier one (the first success too).
    A voided trial has NaN times and angles, success False, and its reason.
    """

    spec: TrialSpec
    t_free: float
    t_left: float
    t_stop: float
    t_detect: float
    movement_time: float
    theta_end: float
    theta_detect: float
    error: float
    success: bool
    new_best: bool
    best_time: float
    voided: bool = False
    reason: str = ''


@dataclass(frozen=True)
class TaskState:
    """The trial logic's explicit state.

    best_time : best successful movement time of the session before this trial (NaN: none).
    still_since, theta_still : start of the current still window and the angle there.
    """

    spec: TrialSpec
    phase: str
    t_phase: float
    best_time: float = math.nan
    t_free: float = math.nan
    t_left: float = math.nan
    still_since: float = math.nan
    theta_still: float = math.nan
    result: TrialResult | None = None


@dataclass(frozen=True)
class Circle:
    """A circle on the limb's arc: at limb angle ``angle`` (rad), angular ``radius`` (rad)."""

    name: str
    angle: float
    radius: float
    colour: str


@dataclass(frozen=True)
class DisplayState:
    """What the screen shows at a frame, and the sounds to start at it.

    limb_angle : theta (rad); the limb points ``limb_angle - start_direction`` clockwise
    from vertical-up; limb_length (m, the drawing scale); reference : colour of the
    horizontal reference line through the axis; texts : lines of text; sounds : events
    started at this frame.
    """

    t: float
    trial: int
    phase: str
    limb_angle: float
    start_direction: float
    limb_length: float
    reference: str
    circles: tuple
    texts: tuple
    sounds: tuple


@dataclass(frozen=True)
class TaskOutput:
    """One step's output. hold : the plant holds the limb over the next frame; reset : put
    the limb at rest at the start before it; result : set on the step the trial's result
    becomes known (stop or void); finished : the trial is over (start the next)."""

    state: TaskState
    display: DisplayState
    hold: bool
    reset: bool
    result: TrialResult | None
    finished: bool


def new_trial(spec: TrialSpec, t: float, best_time: float = math.nan) -> TaskState:
    """A trial starting at t (s) in the ready phase."""
    return TaskState(spec, READY, float(t), best_time)


def void(state: TaskState, t: float, reason: str) -> TaskState:
    """Void the trial at t with a one-line reason: the limb is held from now on; the
    returned state carries the voided :class:`TrialResult` (a finished trial is kept)."""
    if state.phase in (FEEDBACK, VOID, DONE):
        return state        # the limb is held already; a stopped trial keeps its result
    res = TrialResult(state.spec, state.t_free, state.t_left, math.nan, math.nan, math.nan,
                      math.nan, math.nan, math.nan, False, False, state.best_time, True,
                      reason)
    return replace(state, phase=VOID, t_phase=float(t), result=res)


def step(state: TaskState, t: float, theta: float, omega: float,
         params: TaskParams = TaskParams(), limb: LimbParams = LimbParams()) -> TaskOutput:
    """Advance the trial logic to the frame at t (s), with the limb at theta (rad) moving at
    omega (rad/s); returns the new state, the display state and the plant commands."""
    s = state
    sounds = ()
    result = None
    ph = s.phase
    if ph == READY and t - s.t_phase >= params.ready_s - _EPS:
        s = replace(s, phase=ACTIVE, t_phase=t, t_free=t)
    elif ph == ACTIVE:
        if abs(theta) > params.start_radius:
            s = replace(s, phase=MOVING, t_phase=t, t_left=t)
        elif t - s.t_phase >= params.leave_timeout_s - _EPS:
            s = void(s, t, NO_MOVEMENT)
            result = s.result
    elif ph == MOVING:
        if abs(omega) < params.stop_speed:
            if math.isnan(s.still_since):
                s = replace(s, still_since=t, theta_still=theta)
            if t - s.still_since >= params.stop_window - _EPS:
                s, sounds = _stopped(s, t, theta, params)
                result = s.result
        else:
            s = replace(s, still_since=math.nan, theta_still=math.nan)
        if s.phase == MOVING and t - s.t_phase >= params.stop_timeout_s - _EPS:
            s = void(s, t, NO_STOP)
            result = s.result
    elif ph == FEEDBACK and t - s.t_phase >= params.feedback_s - _EPS:
        s = replace(s, phase=DONE, t_phase=t)
    elif ph == VOID and t - s.t_phase >= params.void_s - _EPS:
        s = replace(s, phase=DONE, t_phase=t)
    if s.phase == VOID and ph != VOID:
        result = s.result
    return TaskOutput(s, display(s, t, theta, sounds, params, limb), s.phase in HELD, False,
                      result, s.phase == DONE)


def start(state: TaskState, theta: float = 0.0, params: TaskParams = TaskParams(),
          limb: LimbParams = LimbParams()) -> TaskOutput:
    """The output at a new trial's first frame: reset the limb and hold it."""
    return TaskOutput(state, display(state, state.t_phase, theta, (), params, limb), True,
                      True, None, False)


def _stopped(s: TaskState, t: float, theta: float, params: TaskParams):
    err = s.theta_still - s.spec.target
    ok = abs(err) <= params.target_tol + 1e-12
    mt = s.still_since - s.t_left
    new_best = ok and (math.isnan(s.best_time) or mt < s.best_time)
    best = mt if new_best else s.best_time
    res = TrialResult(s.spec, s.t_free, s.t_left, s.still_since, t, mt, s.theta_still, theta,
                      err, ok, new_best, best)
    sounds = (DING, APPLAUSE) if new_best else ((DING,) if ok else (BUZZ,))
    return replace(s, phase=FEEDBACK, t_phase=t, best_time=best, result=res), sounds


def target_colour(theta: float, target: float, params: TaskParams = TaskParams()) -> str:
    """Green while the angular error is within the tolerance, yellow otherwise."""
    return GREEN if abs(theta - target) <= params.target_tol + 1e-12 else YELLOW


def display(s: TaskState, t: float, theta: float, sounds=(), params: TaskParams = TaskParams(),
            limb: LimbParams = LimbParams()) -> DisplayState:
    """The display state of the trial at t with the limb at theta."""
    circles = (Circle('start', 0.0, params.start_radius, YELLOW),
               Circle('target', s.spec.target, params.target_tol,
                      target_colour(theta, s.spec.target, params)))
    texts: tuple[str, ...] = ()
    r = s.result
    if s.phase in (FEEDBACK, DONE) and r is not None and not r.voided:
        best = 'best: -' if math.isnan(r.best_time) else f'best: {r.best_time:.2f} s'
        texts = (f'movement time: {r.movement_time:.2f} s', best)
    elif s.phase in (VOID, DONE) and r is not None and r.voided:
        texts = (f'trial voided: {r.reason}',)
    return DisplayState(float(t), s.spec.index, s.phase, float(theta), limb.start_direction,
                        limb.length, MAGENTA, circles, texts, tuple(sounds))
