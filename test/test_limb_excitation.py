"""EMG to excitation (SPEC B2): ADC envelope, calibration and normalisation, degenerate input."""

import numpy as np
from numpy.testing import assert_allclose, assert_array_equal
import pytest
from scipy import signal

from nms_nodes.errors import ConfigError
from nms_nodes.science.emg import BASELINE_V, GAIN_V, RECTIFIED_MEAN, synthesize_emg
from nms_nodes.science.limb.excitation import (AdcEnvelope, calibrate, Calibration,
                                               calibration_schedule, MVC, REST,
                                               trial_windows)
from nms_nodes.science.limb.params import ExcitationParams
from nms_nodes.science.limb.simulate import calibrate_subject
from nms_nodes.science.limb.subject import calibration_excitation, SubjectParams

EX = ExcitationParams()


def test_adc_envelope_is_the_raw_rate_filter_sampled_at_75_hz_in_any_blocks():
    rng = np.random.default_rng(3)
    raw = rng.standard_normal(EX.decimation * 150) * 1e-4
    ref = signal.sosfilt(signal.butter(5, 4.0, fs=1500.0, output='sos'), np.abs(raw))
    want = ref[EX.decimation - 1::EX.decimation]
    adc = AdcEnvelope(EX)
    got = np.concatenate([adc.step(raw[a:b]) for a, b in
                          ((0, 7), (7, 20), (20, 333), (333, 1000), (1000, len(raw)))])
    assert_allclose(got, want, rtol=1e-12, atol=1e-18)
    assert len(got) == 150
    adc.reset()
    assert_allclose(adc.step(raw), want, rtol=1e-12, atol=1e-18)


def test_envelope_of_steady_excitation_estimates_its_sd():
    rng = np.random.default_rng(4)
    n = EX.decimation * 75 * 6
    emg = synthesize_emg(np.full(n, 0.5), EX.raw_rate_hz, rng)
    env = AdcEnvelope(EX).step(emg[:, 0])[75 * 2:]   # after the filter settled
    assert np.mean(env) == pytest.approx(RECTIFIED_MEAN * (BASELINE_V + 0.5 * GAIN_V),
                                         rel=0.02)


def test_normalisation_closed_form():
    cal = Calibration(femg_rest=4e-6, femg_mvc=2e-4)
    assert cal.thresh == pytest.approx(1.35 * 4e-6)
    f = np.array([0.0, 4e-6, cal.thresh, 1e-4, 2e-4, 5e-4])
    u = (np.maximum(f, cal.thresh) - cal.thresh) / (2e-4 - cal.thresh)
    assert_allclose(cal.excitation(f), np.clip(u, 0.0, 1.0))
    assert cal.excitation(1e-4) == pytest.approx((1e-4 - 5.4e-6) / (2e-4 - 5.4e-6))
    assert cal.excitation(1.0) == 1.0 and cal.excitation(0.0) == 0.0


def test_calibrate_mean_of_rest_and_max_of_mvc():
    rest = [np.array([1.0, 2.0, 3.0]) * 1e-6, np.array([4.0]) * 1e-6]
    mvc = [np.array([1.0, 9.0]) * 1e-4, np.array([3.0]) * 1e-4, np.array([2.0]) * 1e-4]
    cal = calibrate(rest, mvc)
    assert cal.femg_rest == pytest.approx(2.5e-6)
    assert cal.femg_mvc == pytest.approx(9e-4)


@pytest.mark.parametrize('rest,mvc,what', [
    (2e-6, 2.6e-6, 'not above FEMG_THRESH'),     # MVC between rest and threshold
    (2e-6, 1e-6, 'not above FEMG_THRESH'),       # MVC below rest
    (0.0, 1e-4, 'not positive'),
    (float('nan'), 1e-4, 'non-finite'),
])
def test_degenerate_calibration_raises_one_line_config_error(rest, mvc, what):
    with pytest.raises(ConfigError) as exc:
        calibrate([np.full(10, rest)] * 2, [np.full(10, mvc)] * 3)
    assert what in str(exc.value) and '\n' not in str(exc.value)


def test_calibration_needs_its_trials():
    with pytest.raises(ConfigError, match='need 2 rest and 3 MVC'):
        calibrate([np.ones(3)], [np.ones(3)] * 3)
    with pytest.raises(ConfigError, match='no samples'):
        calibrate([np.ones(3), np.ones(0)], [np.ones(3)] * 3)


def test_schedule_has_the_spec_trials_and_rests():
    sched = calibration_schedule(EX)
    rest = [s for s in sched if s.kind == REST]
    mvc = [s for s in sched if s.kind == MVC]
    assert [s.duration for s in rest] == [2.0, 2.0]
    assert [s.duration for s in mvc] == [3.0, 3.0, 3.0]
    gaps = [b.start - (a.start + a.duration) for a, b in zip(mvc, mvc[1:])]
    assert_allclose(gaps, [30.0, 30.0])
    env = np.arange(int((sched[-1].start + sched[-1].duration) * 75))
    r, m = trial_windows(env, sched, EX)
    assert [len(x) for x in r] == [150, 150] and [len(x) for x in m] == [225] * 3


def test_model_subject_calibration_spans_rest_to_mvc():
    cal = calibrate_subject(SubjectParams(), np.random.default_rng(5), EX)
    assert cal.femg_rest == pytest.approx(RECTIFIED_MEAN * BASELINE_V, rel=0.05)
    # the max of a noisy envelope over 9 s lies above its mean at full excitation
    mvc_mean = RECTIFIED_MEAN * (BASELINE_V + GAIN_V)
    assert mvc_mean < cal.femg_mvc < 1.4 * mvc_mean
    # a subject without EMG (electrodes off: no modulation) cannot be calibrated
    flat = SubjectParams(emg_gain_v=0.0)
    with pytest.raises(ConfigError, match='MVC'):
        calibrate_subject(flat, np.random.default_rng(5), EX)


def test_calibration_excitation_ramps_in_mvc_only():
    sched = calibration_schedule(EX)
    t = np.arange(0.0, sched[-1].start + sched[-1].duration, 0.01)
    u = calibration_excitation(t, sched, 0.5)
    mvc = sched[-1]
    inside = (t >= mvc.start + 0.5) & (t < mvc.start + mvc.duration)
    assert_array_equal(u[inside], 1.0)
    assert u[(t >= mvc.start) & (t < mvc.start + 0.25)].max() < 0.51
    rest = sched[1]
    assert not u[(t >= rest.start) & (t < rest.start + rest.duration)].any()
