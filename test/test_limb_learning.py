"""The learning-model fit (nms_nodes.science.limb.learning, issue 24): each step against a
closed form or data simulated with known parameters, then a whole session of model subjects
unlike the shipped one, fitted from its samples and trial table alone."""

from dataclasses import replace
import math

import numpy as np
import pytest

from nms_nodes.science.limb import learning as L
from nms_nodes.science.limb import subject as S
from nms_nodes.science.limb.params import ExcitationParams
from nms_nodes.science.limb.protocol import schedule


def test_the_equivalent_burst_of_a_filtered_rectangle_is_that_rectangle():
    t = np.arange(0, 2.0, 1 / 75.0)
    rng = np.random.default_rng(3)
    for onset, amp, dur in ((0.4, 0.17, 0.12), (0.55, 0.08, 0.45), (0.3, 0.3, 0.05)):
        y = L.burst_response(t, onset, amp, dur)
        b = L.equivalent_burst(t, y)
        assert b['amplitude'] == pytest.approx(amp, rel=1e-3)
        assert b['duration'] == pytest.approx(dur, rel=1e-3)
        assert b['onset'] == pytest.approx(onset, abs=1e-3)
        # with envelope noise of 5 % of the amplitude: the impulse within 5 % (within 10 %
        # for a burst shorter than four frames)
        b = L.equivalent_burst(t, np.maximum(y + 0.05 * amp * rng.standard_normal(t.size), 0))
        assert b['amplitude'] * b['duration'] == pytest.approx(
            amp * dur, rel=0.05 if dur >= 0.1 else 0.1)
    # the normalisation's clipping below the threshold, modelled: exact again
    y = np.maximum(L.burst_response(t, 0.4, 0.15, 0.2) - 0.008, 0.0)
    b = L.equivalent_burst(t, y, offset=-0.008)
    assert (b['amplitude'], b['duration']) == (pytest.approx(0.15, rel=1e-3),
                                               pytest.approx(0.2, rel=1e-3))
    assert math.isnan(L.equivalent_burst(t, np.zeros_like(t))['amplitude'])


def test_the_step_response_is_the_b2_filter_s():
    ts, s = L.step_response(ExcitationParams())
    assert s[0] < 1e-6 and s[-1] == pytest.approx(1.0, abs=1e-6)
    # a 5th-order Butterworth overshoots its step by 12.8 %
    assert s.max() == pytest.approx(1.128, abs=0.003)


def test_log_gains_invert_the_internal_model():
    p = S.SubjectParams()
    for g, a, d in ((70.0, 0.1, 0.3), (120.0, 0.2, 0.1), (40.0, 0.15, 0.6)):
        th = float(S.model_end_angle(g, a, d, p))
        y, z = L.log_gains([a], [d], [th], [0.5 * th], p)
        assert y[0] == pytest.approx(math.log(g), abs=1e-8)
        assert z[0] < y[0]
    y, z = L.log_gains([0.1], [0.3], [-0.1], [float('nan')], p)
    assert math.isnan(y[0]) and math.isnan(z[0])


def test_the_predicted_stop_of_a_coasting_limb_is_the_internal_model_s():
    # the internal model's own limb, coasting from 2 rad/s: I w' = -T_C - f w
    p = S.SubjectParams()
    dt = 1e-3
    t = np.arange(0, 1.5, dt)
    w, th = 2.0, 0.3
    ths = []
    for _ in t:
        ths.append(th)
        th += w * dt
        w = max(w - dt * (p.model_coulomb + p.model_damping * w) / p.model_inertia, 0.0)
    ths = np.array(ths)
    pred = L.predicted_stop(t, ths, 0.0, p)
    assert pred == pytest.approx(ths[-1], abs=2e-3)


def _learner(params: dict, noise: float, rng, n_trials=276, one_state=False):
    """The two-rate model itself over the protocol's trials: beliefs seen with motor noise
    that also moves the outcome (as a subject's does)."""
    sw = np.array([s.kind == 'switch' for s in schedule('force_generator')])[:n_trials]
    G = np.where(sw, math.log(40.0), math.log(85.0))
    xf = xs = 0.0
    y, e = np.zeros(sw.size), np.zeros(sw.size)
    for k in range(sw.size):
        lg = math.log(params['gain_prior']) + xf + xs
        eta = noise * rng.standard_normal()
        y[k], e[k] = lg + eta, G[k] - lg - eta
        xf = params['a_fast'] * xf + params['b_fast'] * e[k]
        if not one_state:
            xs = params['a_slow'] * xs + params['b_slow'] * e[k]
    return y, e


def test_two_rate_fit_is_exact_without_noise_and_covers_the_truth_with_it():
    truth = {'gain_prior': 70.0, 'a_fast': 0.59, 'b_fast': 0.21, 'a_slow': 0.995,
             'b_slow': 0.04}
    y, e = _learner(truth, 0.0, np.random.default_rng(0))
    f = L.fit_two_rate(y, e)
    for k, v in truth.items():
        assert f.values[k] == pytest.approx(v, rel=1e-5), k
    # 40 noisy sessions: each parameter's 95 % interval holds the truth about 95 % of the time
    rng = np.random.default_rng(1)
    inside = {k: 0 for k in truth}
    for _ in range(40):
        f = L.fit_two_rate(*_learner(truth, 0.07, rng))
        for k, v in truth.items():
            lo, hi = f.interval[k]
            inside[k] += lo <= v <= hi
    assert all(n >= 34 for n in inside.values()), inside   # 34/40: 5 % below 95 % coverage


def test_a_one_state_learner_is_told_apart():
    truth = {'gain_prior': 60.0, 'a_fast': 0.97, 'b_fast': 0.08}
    f = L.fit_two_rate(*_learner(truth, 0.07, np.random.default_rng(2), one_state=True))
    assert 'two_states' in f.undetermined


def test_a_learner_that_unlearns_is_fitted_at_the_bound_and_flagged():
    """Beliefs that move against the errors (every pair's least squares wants a negative
    rate): the constrained estimate has its rates at 0, with the gain still estimated, and
    says so instead of failing."""
    rng = np.random.default_rng(4)
    e = 0.3 * rng.standard_normal(40)
    y = math.log(50.0) - 0.3 * L.retention_regressor(e, 0.9) + 0.02 * rng.standard_normal(40)
    f = L.fit_two_rate(y, e)
    assert f.values['b_fast'] < 0.05 and f.values['b_slow'] < 0.05
    assert f.values['gain_prior'] == pytest.approx(50.0, rel=0.1)
    assert 'learning' in f.undetermined and 'b_slow' in f.undetermined
    lo, hi = f.interval['gain_prior']
    assert lo < f.values['gain_prior'] < hi


def test_two_rate_fit_refuses_too_few_trials():
    with pytest.raises(ValueError, match='need at least 12'):
        L.fit_two_rate(np.full(20, np.nan), np.zeros(20))


def test_vigor_fit_recovers_an_exponential_law():
    rng = np.random.default_rng(4)
    n = np.arange(276)
    a = 0.17 + (0.07 - 0.17) * np.exp(-n / 45.0)
    v = L.fit_vigor(n, a * np.exp(0.05 * rng.standard_normal(n.size)))
    for k, want in (('amp_start', 0.07), ('amp_final', 0.17), ('amp_trials', 45.0)):
        assert abs(v['values'][k] - want) < 3 * v['se'][k], (k, v['values'][k], v['se'][k])
    assert v['values']['amp_cv'] == pytest.approx(0.05, rel=0.15)
    assert not v['undetermined']


def test_observable_truth_is_the_pipeline_s_scale_and_offset():
    """A model subject's B2 calibration: the held MVCs' mean envelope, as an excitation, is
    c + d (u = 1) and the rest's mean is d's sqrt(2/pi) baseline, as observable_truth says."""
    from nms_nodes.science.emg import synthesize_emg
    from nms_nodes.science.limb.excitation import (AdcEnvelope, calibrate,
                                                   calibration_schedule, trial_windows)
    p = S.SubjectParams()
    ep = ExcitationParams()
    sched = calibration_schedule(ep)
    n = int(round((sched[-1].start + sched[-1].duration) * ep.adc_rate_hz)) * ep.decimation
    t = np.arange(n) / ep.raw_rate_hz
    u = S.calibration_excitation(t, sched, ep.mvc_ramp_s, p)
    emg = synthesize_emg(u, ep.raw_rate_hz, np.random.default_rng(8), gain_v=p.emg_gain_v,
                         baseline_v=p.emg_baseline_v)
    rest, mvc = trial_windows(AdcEnvelope(ep).step(emg[:, 0]), sched, ep)
    cal = calibrate(rest, mvc, ep)
    tr = L.observable_truth(p, cal.femg_rest, cal.femg_mvc, cal.thresh_factor)
    assert 0.75 < tr['excitation_scale'] < 0.95 and -0.02 < tr['excitation_offset'] < 0
    held = np.concatenate([m[len(m) // 2:] for m in mvc])  # past the ramp and the filter
    # (the envelope's own noise: its mean over 4.5 s is good to about 1 %)
    assert float(np.mean(cal.excitation(held))) == pytest.approx(
        tr['excitation_scale'] + tr['excitation_offset'], abs=0.02)
    assert cal.femg_rest == pytest.approx(math.sqrt(2 / math.pi) * p.emg_baseline_v, rel=0.03)


UNLIKE = {  # two subjects unlike the shipped one (SubjectParams())
    'fast_learner': dict(gain_prior=45.0, a_fast=0.75, b_fast=0.3, a_slow=0.993,
                         b_slow=0.07, amp_start=0.11, amp_final=0.26, amp_trials=30.0),
    'slow_learner': dict(gain_prior=105.0, a_fast=0.45, b_fast=0.12, a_slow=0.999,
                         b_slow=0.025, amp_start=0.06, amp_final=0.16, amp_trials=100.0),
}


@pytest.fixture(scope='module')
def unlike_fits():
    """Each UNLIKE subject's whole session (276 trials) simulated and fitted from its
    recording alone; with the truth in the session's units."""
    from nms_nodes.analysis.limb_learning import fit_session
    from nms_nodes.analysis.virtual_limb import SessionData
    from nms_nodes.science.limb.simulate import simulate_session
    out = {}
    for (name, values), group in zip(UNLIKE.items(), ('force_generator', 'muscle')):
        p = replace(S.SubjectParams(), **values)
        sd = SessionData.from_session(simulate_session(group, p, seed=7), name)
        # the fit reads the session with the subject's own believed limb and rule
        out[name] = (fit_session(sd, model=S.SubjectParams()),
                     L.observable_truth(p, sd.femg_rest, sd.femg_mvc, sd.thresh_factor))
    return out


def test_whole_sessions_of_unlike_subjects_are_fitted_from_their_recording_alone(unlike_fits):
    """Every two-rate parameter the fit calls determined holds the truth within its 95 %
    interval, at most one of them (of 10) outside it (95 % coverage: bench/
    learning_recovery.py measures it over 20 subjects) and then by less than the interval's
    own half-width; the vigor law within a few per cent."""
    outside, determined = [], 0
    for name, (r, truth) in unlike_fits.items():
        f = r['two_rate']
        for k in ('gain_prior', 'b_fast', 'b_slow', 'tau_fast', 'tau_slow'):
            if k in f.undetermined:
                continue
            determined += 1
            lo, hi = f.interval[k]
            if not lo <= truth[k] <= hi:
                outside.append((name, k, truth[k], (lo, hi)))
                half = (hi - lo) / 2
                assert lo - half <= truth[k] <= hi + half, outside[-1]
        v = r['vigor']
        assert v['values']['amp_trials'] == pytest.approx(truth['amp_trials'], rel=0.15)
        assert v['values']['amp_final'] == pytest.approx(truth['amp_final'], rel=0.03)
        assert v['values']['amp_start'] == pytest.approx(truth['amp_start'], rel=0.1)
    assert determined >= 4 and len(outside) <= 1, (determined, outside)  # (4 determined)


def test_an_undetermined_parameter_is_flagged_with_its_interval(unlike_fits):
    """The fast learner corrects its prior within a few trials: its slow state's rate is
    not determined by one session, and the fit says so with the interval that shows it."""
    f = unlike_fits['fast_learner'][0]['two_rate']
    assert 'tau_slow' in f.undetermined and '95 % interval' in f.undetermined['tau_slow']
    lo, hi = f.interval['tau_slow']
    assert hi / lo > 3.0
