"""Stick servo limits (ROS-free): every limit holds whatever the pilot moment does."""

import math

import numpy as np
import pytest

from nms_msgs_py import ARM_STATE, STICK_STATE
from nms_nodes.science import params as P
from nms_nodes.science import roll_tracking as rt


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


@pytest.mark.parametrize('limit, flag, field', [
    ('acceleration_limit', rt.ACCEL_LIMIT, 'xd_s'),
    ('moment_rate_limit', rt.MOMENT_RATE_LIMIT, None),
])
def test_rate_limits(limit, flag, field):
    stick = P.StickParams.from_table(1, **{limit: 50.0})
    core, recs = drive(stick, [0.0] * 5 + [40.0] * 200)   # a 40 Nm step: violent
    status = recs[:, STICK_STATE.index['status']].astype(int)
    assert np.any(status & flag) and core.limit_events > 0
    h = 1.0 / 500
    if field:
        acc = np.abs(np.diff(recs[:, STICK_STATE.index[field]])) / h
        braking = status[1:] & rt.POSITION_LIMIT > 0   # braking onto an end stop
        assert acc[~braking].max() <= 50.0 * (1 + 1e-9)
        assert acc.max() <= 2.0 * 50.0
    # every limit still holds
    assert np.abs(recs[:, STICK_STATE.index['x_s']]).max() <= stick.position_limit + 1e-12


def test_all_limits_hold_under_random_abuse():
    stick = P.StickParams.from_table(2)   # no spring: the easiest to throw around
    rng = np.random.default_rng(0)
    core, recs = drive(stick, rng.uniform(-200.0, 200.0, 3000))
    x, v = recs[:, STICK_STATE.index['x_s']], recs[:, STICK_STATE.index['xd_s']]
    h = 1.0 / 500
    assert np.abs(x).max() <= math.radians(22.0) + 1e-12
    assert np.abs(v).max() <= stick.velocity_limit + 1e-12
    acc = np.abs(np.diff(v)) / h
    # away from the end stops the acceleration limit holds exactly; braking onto a stop the
    # position limit takes precedence and the sampled braking curve may exceed it (< 2x)
    braking = recs[1:, STICK_STATE.index['status']].astype(int) & rt.POSITION_LIMIT > 0
    assert acc[~braking].max() <= stick.acceleration_limit * (1 + 1e-9)
    assert acc.max() <= 2.0 * stick.acceleration_limit


def test_safe_state_brakes_to_rest():
    stick = P.StickParams.from_table(2)
    core, recs = drive(stick, [5.0] * 100)
    assert abs(core.x[1]) > 0.1   # moving
    core.safe()
    for _ in range(250):
        core.hold_step()
    assert abs(core.x[1]) < 1e-6 and core.safe_state
