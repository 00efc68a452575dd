"""Trial logic, display state and protocol of Study B (SPEC B4).

The trial logic is driven with scripted limb trajectories whose leave, stop and end times
are known, so movement time, stop detection, success, sounds and the best time are checked
exactly; the protocol's totals and positions are counted.
"""

import math

import pytest

from nms_nodes.science.limb import task as T
from nms_nodes.science.limb.params import FORCE_GENERATOR, MUSCLE, ProtocolParams, TaskParams
from nms_nodes.science.limb.protocol import (FAR, NEAR, schedule, STANDARD, SWITCH,
                                             totals, trial_kind, TrialSpec)

DT = 1.0 / 75.0
P = TaskParams()
SPEC = TrialSpec(0, 1, 1, STANDARD, math.radians(60.0), MUSCLE)


def _ramp(t, t0, t1, end):
    """Limb angle moving at constant speed from 0 at t0 to ``end`` at t1, then still."""
    if t <= t0:
        return 0.0, 0.0
    if t >= t1:
        return end, 0.0
    w = end / (t1 - t0)
    return w * (t - t0), w


def _run(trajectory, spec=SPEC, best=math.nan, t_start=0.0, frames=2000, params=P):
    """Drive one trial frame by frame; returns the outputs."""
    st = T.new_trial(spec, t_start, best)
    outs = [T.start(st, 0.0, params)]
    for k in range(1, frames):
        t = t_start + k * DT
        th, om = trajectory(t)
        outs.append(T.step(outs[-1].state, t, th, om, params))
        if outs[-1].finished:
            break
    return outs


def _frame_time(x):
    """The first frame time at or after x (frames are k/75 s)."""
    return math.ceil(x / DT - 1e-9) * DT


def test_a_successful_trial_times_and_sounds():
    # freed at 1.0 s; moves 0 -> 58 deg over [1.4, 2.4] s, then still
    end = math.radians(58.0)
    outs = _run(lambda t: _ramp(t, 1.4, 2.4, end))
    assert outs[0].reset and outs[0].hold and outs[0].state.phase == T.READY
    free = next(o for o in outs if o.state.phase == T.ACTIVE)
    assert free.display.t == pytest.approx(1.0) and not free.hold
    res = [o.result for o in outs if o.result is not None]
    assert len(res) == 1
    r = res[0]
    # leaves the 4 deg circle when 58 t' > 4: t = 1.4 + 4/58 s
    assert r.t_left == pytest.approx(_frame_time(1.4 + 4.0 / 58.0))
    # still from the first frame after 2.4 s; detected 0.3 s later; stop time = window start
    assert r.t_stop == pytest.approx(_frame_time(2.4))
    assert r.t_detect == pytest.approx(_frame_time(2.4 + 0.3), abs=DT)
    assert r.movement_time == pytest.approx(r.t_stop - r.t_left)
    assert r.theta_end == pytest.approx(end) and r.error == pytest.approx(math.radians(-2.0))
    assert r.success and r.new_best and r.best_time == pytest.approx(r.movement_time)
    stop = next(o for o in outs if o.result is not None)
    assert stop.display.sounds == (T.DING, T.APPLAUSE) and stop.hold
    assert stop.display.texts == (f'movement time: {r.movement_time:.2f} s',
                                  f'best: {r.movement_time:.2f} s')
    # feedback lasts feedback_s, then the trial is finished
    assert outs[-1].finished
    assert outs[-1].display.t - stop.display.t == pytest.approx(P.feedback_s, abs=DT)


def test_a_miss_buzzes_and_a_slower_success_is_not_applauded():
    miss = _run(lambda t: _ramp(t, 1.4, 2.4, math.radians(50.0)))
    r = next(o.result for o in miss if o.result is not None)
    assert not r.success and not r.new_best and math.isnan(r.best_time)
    assert next(o for o in miss if o.result).display.sounds == (T.BUZZ,)
    assert next(o for o in miss if o.result).display.texts[1] == 'best: -'
    slow = _run(lambda t: _ramp(t, 1.4, 2.4, math.radians(61.0)), best=0.5)
    r = next(o.result for o in slow if o.result is not None)
    assert r.success and not r.new_best and r.best_time == 0.5
    assert next(o for o in slow if o.result).display.sounds == (T.DING,)
    fast = _run(lambda t: _ramp(t, 1.4, 2.4, math.radians(61.0)), best=5.0)
    r = next(o.result for o in fast if o.result is not None)
    assert r.new_best and r.best_time == pytest.approx(r.movement_time)


def test_success_window_edges():
    for deg, ok in ((56.1, True), (63.9, True), (55.9, False), (64.1, False)):
        outs = _run(lambda t: _ramp(t, 1.4, 2.4, math.radians(deg)))
        assert next(o.result for o in outs if o.result).success is ok, deg


def test_a_pause_shorter_than_the_window_is_not_a_stop():
    # moves to 30 deg, rests 0.2 s (< 0.3 s), then on to 60 deg
    def traj(t):
        if t < 2.0:
            return _ramp(t, 1.4, 2.0, math.radians(30.0))
        if t < 2.2:
            return math.radians(30.0), 0.0
        th, om = _ramp(t, 2.2, 2.8, math.radians(30.0))
        return math.radians(30.0) + th, om
    r = next(o.result for o in _run(traj) if o.result)
    assert r.t_stop == pytest.approx(_frame_time(2.8))
    assert r.theta_end == pytest.approx(math.radians(60.0)) and r.success


def test_target_turns_green_within_the_window():
    assert T.target_colour(math.radians(57.0), math.radians(60.0)) == T.GREEN
    assert T.target_colour(math.radians(55.0), math.radians(60.0)) == T.YELLOW
    outs = _run(lambda t: _ramp(t, 1.4, 2.4, math.radians(58.0)))
    colours = [next(c.colour for c in o.display.circles if c.name == 'target') for o in outs]
    angles = [o.display.limb_angle for o in outs]
    for c, a in zip(colours, angles):
        assert (c == T.GREEN) == (abs(a - math.radians(60.0)) <= math.radians(4.0))
    assert T.GREEN in colours and T.YELLOW in colours
    d = outs[0].display
    assert d.reference == T.MAGENTA and d.limb_length == 0.435
    assert [c.name for c in d.circles] == ['start', 'target']
    assert d.circles[0].colour == T.YELLOW and d.circles[0].radius == math.radians(4.0)


def test_timeouts_void_the_trial_and_hold_the_limb():
    outs = _run(lambda t: (0.0, 0.0))
    r = next(o.result for o in outs if o.result)
    assert r.voided and r.reason == T.NO_MOVEMENT and not r.success
    voided = next(o for o in outs if o.result)
    assert voided.display.t == pytest.approx(P.ready_s + P.leave_timeout_s, abs=DT)
    assert voided.hold and voided.display.texts == (f'trial voided: {T.NO_MOVEMENT}',)
    assert outs[-1].finished

    def creeping(t):   # leaves, never stops (8 deg/s)
        w = math.radians(8.0)
        return (max(0.0, t - 1.2) * w, w if t > 1.2 else 0.0)
    r = next(o.result for o in _run(creeping) if o.result)
    assert r.voided and r.reason == T.NO_STOP and not math.isnan(r.t_left)


def test_void_from_outside_keeps_a_stopped_trial():
    st = T.new_trial(SPEC, 0.0)
    out = T.step(st, 1.0, 0.0, 0.0)
    v = T.void(out.state, 1.1, 'EMG lost')
    assert v.phase == T.VOID and v.result.voided and v.result.reason == 'EMG lost'
    nxt = T.step(v, 1.1 + DT, 0.3, 1.0)
    assert nxt.hold and not nxt.finished and nxt.display.texts == ('trial voided: EMG lost',)
    outs = _run(lambda t: _ramp(t, 1.4, 2.4, math.radians(60.0)))
    stopped = next(o.state for o in outs if o.result)
    assert T.void(stopped, 3.0, 'late') is stopped


def test_protocol_totals_and_positions():
    for group in (MUSCLE, FORCE_GENERATOR):
        s = schedule(group)
        assert len(s) == 276
        assert totals(s) == {STANDARD: 240, NEAR: 12, FAR: 12, SWITCH: 12}
        for tr in s:
            if tr.kind == SWITCH:
                assert tr.trial in (25, 45, 65) and tr.actuator != group
                assert tr.target == pytest.approx(math.radians(60.0))
            else:
                assert tr.actuator == group
        block1 = [tr for tr in s if tr.block == 1]
        assert [(tr.trial, tr.kind) for tr in block1 if tr.kind in (NEAR, FAR)] == [
            (10, NEAR), (20, FAR), (30, NEAR), (40, FAR), (50, NEAR), (60, FAR)]
        assert {tr.target for tr in s if tr.kind == NEAR} == {math.radians(45.0)}
        assert {tr.target for tr in s if tr.kind == FAR} == {math.radians(75.0)}
        assert [tr.index for tr in s] == list(range(276))
    assert trial_kind(69) == STANDARD and trial_kind(1) == STANDARD


def test_protocol_rejects_switch_on_probe():
    with pytest.raises(ValueError, match='probe'):
        schedule(MUSCLE, ProtocolParams(switch_trials=(20,)))
