"""The model subject of Study B (SPEC B6): internal model, two-rate learning, vigor, noise,
corrections, against closed forms and the believed limb's ODE."""

from dataclasses import replace
import math

import numpy as np
from numpy.testing import assert_allclose
import pytest
from scipy.integrate import solve_ivp

from nms_nodes.science.limb import subject as S
from nms_nodes.science.limb import task as T
from nms_nodes.science.limb.params import MUSCLE
from nms_nodes.science.limb.protocol import STANDARD, TrialSpec

P = S.SubjectParams()
SPEC = TrialSpec(0, 1, 1, STANDARD, math.radians(60.0), MUSCLE)
DT = 1.0 / 75.0


def _believed_limb(gain, amp, dur):
    """The internal model's limb integrated numerically: rest angle (rad)."""
    def rhs(t, x):
        drive = gain * amp if t < dur else 0.0
        w = x[1]
        net = drive - P.model_coulomb - P.model_damping * w
        if w <= 0.0 and net <= 0.0:
            return [0.0, 0.0]   # at rest, friction holds
        return [w, net / P.model_inertia]
    sol = solve_ivp(rhs, (0.0, 5.0), [0.0, 0.0], max_step=1e-3, rtol=1e-10, atol=1e-12)
    return sol.y[0, -1]


@pytest.mark.parametrize('gain,amp,dur', [(40.0, 0.2, 0.25), (30.0, 0.1, 0.5),
                                          (50.0, 0.05, 0.8)])
def test_internal_model_end_angle_is_the_believed_limb_closed_form(gain, amp, dur):
    assert S.model_end_angle(gain, amp, dur, P) == pytest.approx(
        _believed_limb(gain, amp, dur), abs=2e-5)


def test_no_motion_below_coulomb_and_coast_closed_form():
    assert S.model_end_angle(1.0, 0.4, 1.0, P) == 0.0     # 0.4 Nm < T_C
    w0 = 2.0
    tau, vc = 0.5 / 1.5, 0.4659 / 1.5
    assert S.coast(w0, P) == pytest.approx(tau * w0 - vc * tau * math.log1p(w0 / vc))


def test_plan_and_observed_gain_invert_the_model():
    d = S.plan_duration(40.0, 0.15, math.radians(60.0), P)
    assert S.model_end_angle(40.0, 0.15, d, P) == pytest.approx(math.radians(60.0),
                                                                abs=1e-9)
    assert S.observed_gain(0.15, d, math.radians(60.0), P) == pytest.approx(40.0, rel=1e-9)
    assert S.observed_gain(0.15, d, 0.0, P) == pytest.approx(P.model_coulomb / 0.15)
    # with more vigor the same target needs a shorter burst
    assert S.plan_duration(40.0, 0.2, math.radians(60.0), P) < d


def _result(theta_end, voided=False, t_left=1.0):
    return T.TrialResult(SPEC, 1.0, t_left, 2.0, 2.3, 1.0, theta_end, theta_end,
                         theta_end - SPEC.target, False, False, math.nan, voided, '')


def _planned(state, amp, dur, gain):
    plan = S.Plan(SPEC.target, gain, amp, dur, S.Burst(1.3, amp, dur))
    return replace(state, plan=plan)


def test_two_rate_update_closed_form():
    st = S.SubjectState(x_fast=0.1, x_slow=-0.05, practice=7)
    g = S.gain(st, P)
    st = _planned(st, 0.15, 0.3, g)
    theta = math.radians(50.0)
    new, rec = S.learn(st, _result(theta), P)
    e = math.log(S.observed_gain(0.15, 0.3, theta, P)) - math.log(g)
    assert new.x_fast == pytest.approx(0.59 * 0.1 + 0.21 * e)
    assert new.x_slow == pytest.approx(0.998 * -0.05 + 0.05 * e)
    assert new.practice == 8 and rec.theta_observed == theta
    assert rec.gain_after == pytest.approx(S.gain(new, P))


def test_learning_a_constant_gain_converges_to_the_two_rate_fixed_point():
    g_true = 35.0
    st = S.SubjectState()
    for _ in range(600):
        g = S.gain(st, P)
        amp = S.vigor(st.practice, P)
        dur = S.plan_duration(g, amp, SPEC.target, P)
        st = _planned(st, amp, dur, g)
        st, _ = S.learn(st, _result(float(S.model_end_angle(g_true, amp, dur, P))), P)
    # fixed point of x_f = a_f x_f + b_f e, x_s = a_s x_s + b_s e, e = ln(g_true/prior) - z
    k = P.b_fast / (1 - P.a_fast) + P.b_slow / (1 - P.a_slow)
    z = math.log(g_true / P.gain_prior) * k / (1 + k)
    assert math.log(S.gain(st, P) / P.gain_prior) == pytest.approx(z, rel=1e-6)


def test_voided_trials_teach_only_when_no_movement():
    st = _planned(S.SubjectState(), 0.1, 0.3, P.gain_prior)
    late, rec = S.learn(st, _result(math.nan, voided=True, t_left=1.0), P)
    assert late == st and math.isnan(rec.gain_observed)
    none, rec = S.learn(st, _result(math.nan, voided=True, t_left=math.nan), P)
    assert rec.gain_observed == pytest.approx(P.model_coulomb / 0.1)
    assert S.gain(none, P) < P.gain_prior and none.practice == 0


def test_vigor_law():
    assert S.vigor(0, P) == pytest.approx(0.08)
    assert S.vigor(60, P) == pytest.approx(0.2 + (0.08 - 0.2) * math.exp(-1.0))
    assert S.vigor(10000, P) == pytest.approx(0.2)


def _display(t, theta, phase=T.ACTIVE, trial=0):
    circles = (T.Circle('start', 0.0, 0.07, T.YELLOW),
               T.Circle('target', SPEC.target, 0.07, T.YELLOW))
    return T.DisplayState(t, trial, phase, theta, 0.5, 0.435, T.MAGENTA, circles, (), ())


def test_motor_noise_is_signal_dependent():
    rng = np.random.default_rng(1)
    for practice in (0, 400):
        st = S.SubjectState(practice=practice)
        amps = [S.perceive(st, _display(1.0, 0.0), rng, P).plan.burst.amplitude
                for _ in range(1500)]
        planned = S.vigor(practice, P)
        assert np.mean(amps) == pytest.approx(planned, rel=0.01)
        assert np.std(amps) / planned == pytest.approx(P.amp_cv, rel=0.08)


def test_plan_is_seeded_and_onset_in_range():
    a = S.perceive(S.SubjectState(), _display(1.0, 0.0), np.random.default_rng(9), P)
    b = S.perceive(S.SubjectState(), _display(1.0, 0.0), np.random.default_rng(9), P)
    assert a.plan == b.plan and a.bursts == (a.plan.burst,)
    assert 1.0 + P.onset_min <= a.plan.burst.onset <= 1.0 + P.onset_max
    t = np.array([a.plan.burst.onset - 1e-3, a.plan.burst.onset + 1e-3])
    assert_allclose(S.excitation(a, t, P), [0.0, a.plan.burst.amplitude])


def _coast_frames(w_peak, theta0, rng, st, t0, p=P):
    """Feed frames of a limb decelerating like the believed one from w_peak at theta0."""
    tau, vc = 0.5 / 1.5, 0.4659 / 1.5
    k = 0
    while True:
        t = k * DT
        w = (w_peak + vc) * math.exp(-t / tau) - vc
        if w <= 0.0:
            return st
        th = theta0 + tau * (w_peak + vc) * (1 - math.exp(-t / tau)) - vc * t
        st = S.perceive(st, _display(t0 + t, th, T.MOVING), rng, p)
        k += 1


def test_correction_when_predicted_short_not_when_on_target():
    rng = np.random.default_rng(2)
    st = S.perceive(S.SubjectState(), _display(0.0, 0.0), rng, P)
    b = st.plan.burst
    t0 = b.onset + b.duration + 0.05
    # short: from 20 deg at 1 rad/s the limb coasts about 12 deg, to 32 deg < 56 deg
    short = _coast_frames(1.0, math.radians(20.0), rng, st, t0)
    c = short.correction
    assert c is not None
    assert c.theta_predicted == pytest.approx(math.radians(32.0), abs=math.radians(1.5))
    assert P.delay_min <= c.burst.onset - c.t_decision <= P.delay_max
    assert short.bursts[-1] == c.burst and c.burst.amplitude > 0.0
    # on target: coasting from 48 deg at 1 rad/s ends near 60 deg: no correction
    on = _coast_frames(1.0, math.radians(48.0), rng, st, t0)
    assert on.correction is None
    off = _coast_frames(1.0, math.radians(20.0), rng, st, t0)
    p_no = replace(P, correct=False)
    no = _coast_frames(1.0, math.radians(20.0), rng,
                       S.perceive(S.SubjectState(), _display(0.0, 0.0), rng, p_no), t0, p_no)
    assert off.correction is not None and no.correction is None


def test_corrected_trial_learns_from_the_predicted_stop():
    rng = np.random.default_rng(2)
    st = S.perceive(S.SubjectState(), _display(0.0, 0.0), rng, P)
    b = st.plan.burst
    st = _coast_frames(1.0, math.radians(20.0), rng, st, b.onset + b.duration + 0.05)
    _, rec = S.learn(st, _result(math.radians(59.0)), P)
    assert rec.theta_observed == st.correction.theta_predicted
