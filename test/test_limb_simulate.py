"""The in-process Study B session (SPEC B2-B6): its records are consistent with the plant,
the pipeline and the task; it is seeded; a model subject learns, and dynamics switches over-
and undershoot."""

import math
import time

import numpy as np
from numpy.testing import assert_array_equal
import pytest

from nms_nodes.science.limb import task as T
from nms_nodes.science.limb.params import FORCE_GENERATOR, MUSCLE, PlantParams
from nms_nodes.science.limb.plant import Plant
from nms_nodes.science.limb.protocol import STANDARD, SWITCH
from nms_nodes.science.limb.simulate import SAMPLE_COLUMNS, simulate_session


@pytest.fixture(scope='module')
def short_fg():
    """The force-generator group's first 26 trials (trial 25 is a switch to the muscle)."""
    return simulate_session(FORCE_GENERATOR, seed=11, n_trials=26)


def test_samples_are_frames_and_columns_are_consistent(short_fg):
    s = short_fg.samples
    n = len(s['t'])
    assert set(s) == set(SAMPLE_COLUMNS) and all(len(v) == n for v in s.values())
    assert_array_equal(s['t'], np.arange(n) / 75.0)
    fg = s['actuator'] == FORCE_GENERATOR
    assert fg.any() and (~fg).any()
    assert np.isnan(s['l_ce'][fg]).all() and np.isnan(s['v_ce'][fg]).all()
    assert np.isfinite(s['l_ce'][~fg]).all() and np.isfinite(s['v_ce'][~fg]).all()
    assert np.allclose(s['force'][fg], 1400.0 * s['activation'][fg])
    # the excitation driving the plant is the calibrated envelope sample
    cal = short_fg.calibration
    assert_array_equal(s['excitation'], cal.excitation(s['femg']))
    assert s['excitation'].max() > 0.05 and s['excitation'].min() == 0.0
    # held phases do not move the limb
    held = np.isin(s['phase'][:-1], T.HELD) & (s['trial'][1:] == s['trial'][:-1])
    assert_array_equal(s['theta'][1:][held], s['theta'][:-1][held])


def test_the_recorded_plant_is_reproduced_from_the_recorded_excitation(short_fg):
    s = short_fg.samples
    for index in (3, 24):   # a force-generator trial and the switch trial to the muscle
        sel = np.nonzero(s['trial'] == index)[0]
        pl = Plant(PlantParams(actuator=str(s['actuator'][sel[0]])))
        st = pl.rest_state()
        th = [st.theta]
        for k in sel[:-1]:
            st, _ = (pl.hold_step(st, s['excitation'][k]) if s['phase'][k] in T.HELD
                     else pl.step(st, s['excitation'][k]))
            th.append(st.theta)
        assert_array_equal(th, s['theta'][sel])


def test_trial_table_matches_results_and_schedule(short_fg):
    tr = short_fg.trials
    assert len(tr['index']) == len(short_fg.results) >= 26
    done = ~tr['voided']
    assert_array_equal(tr['movement_time'][done],
                       [r.movement_time for r in short_fg.results if not r.voided])
    assert tr['kind'][tr['index'] == 24][0] == SWITCH
    assert tr['actuator'][tr['index'] == 24][0] == MUSCLE
    assert (tr['peak_speed'][done] > 0.0).all()


def test_session_is_seeded_and_emg_blocking_does_not_change_it():
    a = simulate_session(MUSCLE, seed=5, n_trials=3)
    b = simulate_session(MUSCLE, seed=5, n_trials=3, emg_chunk=1)
    c = simulate_session(MUSCLE, seed=6, n_trials=3)
    for col in ('theta', 'femg', 'l_ce', 'command'):
        assert_array_equal(a.samples[col], b.samples[col])
    assert not np.array_equal(a.samples['femg'][:100], c.samples['femg'][:100])
    with pytest.raises(ValueError, match='emg_chunk'):
        simulate_session(MUSCLE, seed=5, n_trials=1, emg_chunk=50)


def test_switch_to_the_muscle_undershoots_then_corrects(short_fg):
    tr = short_fg.trials
    sw = tr['index'] == 24
    std = (tr['kind'] == STANDARD) & (tr['index'] >= 15) & (tr['index'] < 24)
    # the primary movement falls well short, a corrective burst follows
    assert tr['theta_primary'][sw][0] < tr['target'][sw][0] - math.radians(8.0)
    assert tr['corrected'][sw][0]
    assert tr['theta_primary'][sw][0] < np.mean(tr['theta_primary'][std]) - math.radians(8.0)
    # and early practice already lowers the error
    assert np.mean(tr['abs_error'][:5]) > np.mean(tr['abs_error'][std])


@pytest.mark.slow
def test_full_sessions_learn_and_switches_over_and_undershoot():
    times = {}
    for group in (MUSCLE, FORCE_GENERATOR):
        t0 = time.perf_counter()
        ses = simulate_session(group, seed=1)
        times[group] = time.perf_counter() - t0
        tr = ses.trials
        done = ~tr['voided']
        kinds = tr['kind'][done]
        assert {k: int(np.sum(kinds == k)) for k in ('standard', 'near', 'far', 'switch')} \
            == {'standard': 240, 'near': 12, 'far': 12, 'switch': 12}
        std = np.nonzero(done & (tr['kind'] == STANDARD))[0]
        first, last = std[:10], std[-60:]
        # it learns: error and movement time fall
        assert np.mean(tr['abs_error'][first]) > 1.5 * np.mean(tr['abs_error'][last])
        assert np.mean(tr['movement_time'][first]) > 1.2 * np.mean(tr['movement_time'][last])
        sw = np.nonzero(done & (tr['kind'] == SWITCH))[0][1:]   # after the first block's first
        late_std = std[std > 40]
        over = tr['theta_primary'][sw] - tr['target'][sw]
        ref = tr['theta_primary'][late_std] - tr['target'][late_std]
        if group == MUSCLE:      # muscle -> force generator: overshoot
            assert np.mean(over) > np.mean(ref) + math.radians(8.0)
            assert np.mean(tr['error'][sw] > math.radians(4.0)) > 0.7
        else:                    # force generator -> muscle: undershoot, then correction
            assert np.mean(over) < np.mean(ref) - math.radians(8.0)
            assert np.mean(tr['corrected'][sw]) > 0.7
    print(f'\nsession wall time: muscle group {times[MUSCLE]:.1f} s, '
          f'force-generator group {times[FORCE_GENERATOR]:.1f} s')
