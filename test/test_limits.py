"""Stick servo limits (ROS-free): every limit holds whatever the pilot moment does."""

import math

from hypothesis import given, settings, strategies as st
import numpy as np
from numpy.testing import assert_array_equal
import pytest

from nms_msgs_py import ARM_STATE, STICK_STATE
from nms_nodes.graph import roll_tracking as rt
from nms_nodes.science import params as P

H = 1.0 / 500


def drive(stick, moments):
    """Feed a sequence of pilot moments (Nm, one per tick) to a StickCore."""
    core = rt.StickCore(stick, rt.RunSpec(len(moments)))
    core.start()
    recs = []
    for k, m in enumerate(moments):
        rec = np.zeros(ARM_STATE.size)
        rec[0], rec[ARM_STATE.slice('ms')] = k, m
        recs.append(core.offer('/nms/arm/state', rec)[0][1])
    return core, np.array(recs)


def test_acceleration_limit():
    """A 40 Nm step on a stick limited to 50 rad/s^2: the acceleration flag is set and
    |dv/dt| <= 50 rad/s^2 every step (braking onto an end stop included); position and
    velocity stay inside their limits."""
    stick = P.StickParams.from_table(1, acceleration_limit=50.0)
    core, recs = drive(stick, [0.0] * 5 + [40.0] * 200)   # a 40 Nm step: violent
    status = recs[:, STICK_STATE.index['status']].astype(int)
    assert np.any(status & rt.ACCEL_LIMIT)
    assert core.limit_events == np.count_nonzero(status)
    v = recs[:, STICK_STATE.index['xd_s']]
    acc = np.abs(np.diff(np.concatenate(([0.0], v)))) / H
    assert acc.max() <= 50.0 * (1 + 1e-9)
    assert acc.max() > 49.0   # the limit, not the model, set the pace
    assert np.abs(recs[:, STICK_STATE.index['x_s']]).max() <= stick.position_limit
    assert np.abs(v).max() <= stick.velocity_limit


def test_moment_rate_limit():
    """A 40 Nm step on a stick limited to 50 Nm/s: the moment the stick accepts ramps at
    exactly 50 Nm/s (0.1 Nm per step at 500 Hz), flag 16 on every step of the ramp; the
    stick moves exactly as one without the rate limit pushed with that ramp."""
    stick = P.StickParams.from_table(1, moment_rate_limit=50.0)
    n_ramp = 200   # 20 Nm at the end, below the step and the moment limit
    core, recs = drive(stick, [0.0] * 5 + [40.0] * n_ramp)
    status = recs[:, STICK_STATE.index['status']].astype(int)
    assert_array_equal(status[:5], 0)
    assert_array_equal(status[5:], rt.MOMENT_RATE_LIMIT)
    assert core.limit_events == n_ramp
    ramp, m = [], 0.0
    for _ in range(n_ramp):   # the core's own sums: m_last + rate h
        m = m + 50.0 * H
        ramp.append(m)
    assert ramp[-1] == pytest.approx(20.0) and ramp[-1] < stick.moment_limit
    free_core, free = drive(P.StickParams.from_table(1), [0.0] * 5 + ramp)
    assert free_core.limit_events == 0
    S = STICK_STATE.index
    assert_array_equal(recs[:, [S['x_s'], S['xd_s']]], free[:, [S['x_s'], S['xd_s']]])


def test_all_limits_hold_under_random_abuse():
    """Random moments up to +-200 Nm on the springless stick 2 for 6 s: the end stops are
    reached, and position, velocity and acceleration stay inside their limits."""
    stick = P.StickParams.from_table(2)   # no spring: the easiest to throw around
    rng = np.random.default_rng(0)
    core, recs = drive(stick, rng.uniform(-200.0, 200.0, 3000))
    x, v = recs[:, STICK_STATE.index['x_s']], recs[:, STICK_STATE.index['xd_s']]
    assert np.abs(x).max() <= math.radians(22.0) + 1e-12
    assert np.abs(v).max() <= stick.velocity_limit + 1e-12
    acc = np.abs(np.diff(v)) / H
    # the acceleration limit holds everywhere, braking onto the end stops included
    status = recs[1:, STICK_STATE.index['status']].astype(int)
    assert np.any(status & rt.POSITION_LIMIT)   # the stops were reached
    assert acc.max() <= stick.acceleration_limit * (1 + 1e-9)


def test_safe_state_brakes_to_rest():
    """The safe state brakes a moving stick to rest within 0.5 s, inside the acceleration
    limit."""
    stick = P.StickParams.from_table(2)
    core, recs = drive(stick, [5.0] * 100)
    assert abs(core.x[1]) > 0.1   # moving
    core.safe()
    v = [core.x[1]] + [core.hold_step()[1] for _ in range(250)]
    assert abs(core.x[1]) < 1e-6 and core.safe_state
    assert (np.abs(np.diff(v)) * 500.0).max() <= stick.acceleration_limit * (1 + 1e-9)


@settings(max_examples=60, deadline=None)
@given(stick_no=st.sampled_from([1, 2, 3]),
       accel=st.floats(20.0, 5000.0), vmax_deg=st.floats(20.0, 600.0),
       xmax_deg=st.floats(1.0, 22.0), amp=st.floats(1.0, 300.0),
       seed=st.integers(0, 2 ** 16), hold=st.integers(1, 50))
def test_envelope_holds_for_any_moment_sequence(stick_no, accel, vmax_deg, xmax_deg, amp,
                                                seed, hold):
    """Property: for any limits and any pilot moment sequence (random levels held for
    ``hold`` ticks), the published states never leave the envelope: |x| <= x_max,
    |v| <= v_max, |dv/dt| <= a_max, the end stops included."""
    stick = P.StickParams.from_table(stick_no, acceleration_limit=accel,
                                     velocity_limit=math.radians(vmax_deg),
                                     position_limit=math.radians(xmax_deg))
    levels = np.random.default_rng(seed).uniform(-amp, amp, 1 + 600 // hold)
    _, recs = drive(stick, np.repeat(levels, hold)[:600])
    x, v = recs[:, STICK_STATE.index['x_s']], recs[:, STICK_STATE.index['xd_s']]
    assert np.abs(x).max() <= stick.position_limit * (1 + 1e-12)
    assert np.abs(v).max() <= stick.velocity_limit * (1 + 1e-12)
    assert (np.abs(np.diff(v)) * 500.0).max() <= accel * (1 + 1e-9)
