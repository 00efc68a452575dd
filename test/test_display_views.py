"""What the subject display is sent: records to samples (nms_nodes.web.views), their stamps,
and the frame records of the bag."""

import math

import numpy as np
import pytest

from nms_msgs_py import (DISPLAY_FRAMES, EMG_ENVELOPE, LIMB_PHASES, LIMB_TASK_STATE,
                         PERTURBATION_STATE)
from nms_nodes.web.frames import FRAME_FIELDS, from_records, to_records
from nms_nodes.web.views import SampleMapper, SOURCES, StampClock, VIEWS


def _pace(n, rate, slip_at=None, slip=0.0, seed=1):
    """A pace-maker's records: (t, arrival, true publication), transport 0.3 ms + jitter,
    every record from ``slip_at`` on ``slip`` s late (missed cycles)."""
    rng = np.random.default_rng(seed)
    for k in range(n):
        t = k / rate
        true = 1_800_000_000.0 + t + (slip if slip_at is not None and t >= slip_at else 0.0)
        yield t, true + 3e-4 + abs(rng.normal(0.0, 5e-4)), true


def test_a_stamp_is_the_records_due_time_within_the_transport_delay():
    c = StampClock(window_s=1.0)
    err = [c.stamp(t, a) - true for t, a, true in _pace(2000, 500.0)]
    assert 0.0 < min(err) and max(err) < 1e-3  # never later than the arrival's least delay


def test_the_stamp_follows_a_pace_maker_that_slips():
    """Missed cycles put every later record behind the wall clock: within the window the
    stamp follows (a fixed epoch would grow the latency by every slip of the run)."""
    c = StampClock(window_s=1.0)
    err = np.array([c.stamp(t, a) - true
                    for t, a, true in _pace(5000, 500.0, slip_at=4.0, slip=0.05)])
    after = err[int(5.2 * 500):]  # a window after the slip
    assert after.max() < 1e-3 and after.min() > 0.0
    assert err[2000:2400].min() < -0.04  # in the window the old epoch is still the least


def test_lock_step_stamps_are_arrivals_and_a_new_run_starts_afresh():
    c = StampClock()
    c.reset(realtime=False)
    assert c.stamp(12.5, 1234.0) == 1234.0
    c.reset(realtime=True)
    assert c.stamp(0.0, 100.0) == 100.0 and c.epoch == 100.0
    assert c.stamp(math.nan, 101.0) == 101.0


def test_each_experiment_has_its_view_and_sources():
    assert VIEWS == {'roll_tracking': 'pilot', 'hardware_perturbation': 'error_bar',
                     'virtual_limb': 'limb'}
    assert set(SOURCES) == set(VIEWS)


def test_pilot_samples_carry_the_roll_and_the_error():
    m = SampleMapper('roll_tracking')
    assert m.sample('/nms/display/state', np.array([3, 0.006, 0.1, 0.2, -0.1, 0.0])) == \
        {'phi': 0.1, 'e': -0.1}


def test_error_bar_samples_carry_the_score_with_the_latest_perturbation_state():
    m = SampleMapper('hardware_perturbation')
    env = np.zeros(EMG_ENVELOPE.size)
    env[EMG_ENVELOPE.index['score']] = 0.4
    assert m.sample('/nms/emg/envelope', env)['moment'] is None  # no protocol state yet
    P = PERTURBATION_STATE.index
    ps = np.full(PERTURBATION_STATE.size, np.nan)
    ps[P['phase']], ps[P['m_meas']], ps[P['target_moment']] = 1, 1.5, 1.6
    assert m.sample('/nms/perturbation/state', ps) is None
    assert m.sample('/nms/emg/envelope', env) == {'score': 0.4, 'phase': 'test',
                                                  'moment': 1.5, 'target_moment': 1.6}


def test_limb_samples_carry_the_angles_and_keep_the_last_movement_time():
    m = SampleMapper('virtual_limb')
    L = LIMB_TASK_STATE.index
    rec = np.zeros(LIMB_TASK_STATE.size)
    rec[L['theta']], rec[L['target']] = 0.5, 1.0
    rec[L['phase']] = LIMB_PHASES.index('feedback')
    rec[L['result']], rec[L['movement_time']], rec[L['best_time']] = 1, 1.25, 1.25
    rec[L['sounds']], rec[L['new_best']] = 1 | 4, 1
    s = m.sample('/nms/limb/task', rec)
    assert (s['theta'], s['target'], s['start']) == (0.5, 1.0, 0.0)
    assert (s['movement_time'], s['best_time'], s['sounds'], s['new_best']) == \
        (1.25, 1.25, 5, True)
    rec[L['result']], rec[L['phase']] = 0, LIMB_PHASES.index('pause')
    s = m.sample('/nms/limb/task', rec)
    assert s['movement_time'] == 1.25 and s['message'] == 'pause' and not s['new_best']


def test_a_page_frame_report_becomes_a_frame_record_and_back():
    row = [7, 100.05, 100.033, 0.0167, 0, 0.0167, 42, 100.02, 0.03, 0.034, 3, 0]
    assert len(row) == len(FRAME_FIELDS)
    (rec,) = to_records([row], 5, epoch=100.0)
    assert rec.size == DISPLAY_FRAMES.size
    F = DISPLAY_FRAMES.index
    assert rec[F['tick']] == 5 and rec[F['t']] == pytest.approx(0.05)
    assert (rec[F['sample_tick']], rec[F['n_new']], rec[F['latency']]) == (42, 3, 0.03)
    assert (rec[F['t_present']], rec[F['t_draw']], rec[F['period']]) == (100.05, 100.033, 0.0167)
    assert math.isnan(to_records([row[:7] + [None] + row[8:]], 0, 0.0)[0, F['stamp']])
    # back: the page's row, numbered in the run
    assert from_records(rec).tolist() == [[5] + row[1:]]
    two = to_records([row, row], 9, 100.0)
    assert two[:, F['tick']].tolist() == [9, 10] and from_records(two).shape == (2, 12)
    assert from_records([]).shape == (0, 12)
