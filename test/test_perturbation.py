"""SPEC A5's test signal, timeline, protocol and reference simulation against closed form."""

import numpy as np
from numpy.testing import assert_allclose
import pytest
from scipy import signal

from nms_nodes.science import params as P
from nms_nodes.science import perturbation as pt
from nms_nodes.science.models import ADMITTANCE, POSITION

FS = 500.0


def test_peaks_of_a_sine_match_closed_form():
    """The limit check's numerical derivatives: A, A w, A w^2 for an untapered sine."""
    class Sine(pt.TestSignal):
        def x(self, t):
            return 0.1 * np.sin(20.0 * np.asarray(t) + 0.3)
    px, pv, pa = Sine().peaks()
    assert_allclose((px, pv, pa), (0.1, 2.0, 40.0), rtol=1e-6)


def test_test_signal_meets_and_reaches_the_limits():
    """SPEC A5: |x_s| <= 0.279 rad and |x_s''| <= 60 rad/s^2, both reached; |x_s'| <= 6 rad/s,
    which no signal from and to rest can reach with the other two (Landau-Kolmogorov:
    sqrt(2 0.279 60) = 5.79); the mirror image has the same peaks."""
    s = pt.spec_test_signal()
    px, pv, pa = s.peaks()
    assert_allclose(px, pt.X_MAX, rtol=1e-8)
    assert_allclose(pa, pt.A_MAX, rtol=1e-8)
    assert pv <= np.sqrt(2 * pt.X_MAX * pt.A_MAX) < pt.V_MAX
    assert pv > 0.5 * pt.V_MAX
    m = pt.spec_test_signal(-1)
    t = np.linspace(0, pt.TEST_S, 1001)
    assert_allclose(m.x(t), -s.x(t), rtol=0, atol=0)
    assert_allclose(m.peaks(), (px, pv, pa), rtol=1e-12)


def test_the_shipped_test_signal_is_the_design():
    """The constants spec_test_signal uses are what design_test_signal solves for."""
    d = pt.design_test_signal()
    assert_allclose((d.c1, d.c2), pt.SPEC_C, rtol=1e-9)


def test_test_signal_starts_and_ends_at_rest():
    """Zero, with zero slope, at both ends (raised-cosine tapers), zero outside."""
    s = pt.spec_test_signal()
    dt = 1e-5
    for t0 in (0.0, pt.TEST_S):
        x = s.x(np.array([t0 - dt, t0, t0 + dt]))
        assert np.max(np.abs(x)) < 1e-9
    assert np.all(s.x(np.array([-1.0, -0.01, 3.0, 5.0])) == 0.0)


def test_sweeps_are_exponential_between_the_spec_frequencies():
    """The phase's derivative is the frequency w0 (w1/w0)^(t/T): 0.5 -> 18 and 150 -> 15."""
    for w0, w1 in pt.SWEEPS:
        t = np.linspace(0.0, pt.TEST_S, 2001)
        ph, w = pt.sweep_phase(t, w0, w1, pt.TEST_S)
        assert_allclose(w[[0, -1]], (w0, w1), rtol=1e-12)
        assert_allclose(np.gradient(ph, t, edge_order=2), w, rtol=1e-4)
        assert_allclose(w, w0 * (w1 / w0) ** (t / pt.TEST_S), rtol=1e-12)
        assert ph[0] == 0.0


def test_timeline_and_modes():
    """5 s run-in, 2.9 s test, 2 s run-out at 500 Hz; position mode only in the test."""
    tl = pt.Timeline()
    assert (tl.start, tl.stop, tl.n) == (2500, 3950, 4950)
    m = tl.mode()
    assert np.all(m[:2500] == ADMITTANCE) and np.all(m[3950:] == ADMITTANCE)
    assert np.all(m[2500:3950] == POSITION)


def test_protocol_is_130_distinct_tests_in_seeded_random_order():
    p = pt.protocol(3)
    assert len(p) == 130
    cells = {(t.offset_force, t.signal, t.repetition) for t in p}
    assert len(cells) == 130
    assert_allclose(sorted({t.offset_force for t in p}), np.arange(-12.0, 15.01, 2.25))
    assert {t.signal for t in p} == {1, -1} and {t.repetition for t in p} == set(range(5))
    assert [t.index for t in p] == list(range(130))
    assert p == pt.protocol(3)
    assert [t.offset_force for t in p] != [t.offset_force for t in pt.protocol(4)]
    assert_allclose(p[0].offset_moment(0.35), p[0].offset_force * 0.35)


def test_coloured_noise_spectrum_and_variance_match_closed_form():
    """SPEC A5's q_w filter (omega_w = 2 pi, zeta_w = 0.75): the variance formula equals
    the integral of the spectrum, and simulated samples have that variance and spectrum
    (Welch, in bands where the 500 Hz sampling is negligible)."""
    w = np.linspace(-2000.0, 2000.0, 400001)
    assert_allclose(np.trapezoid(pt.coloured_psd(w, 1.0), w), pt.coloured_variance(1.0),
                    rtol=1e-3)
    rng = np.random.default_rng(1)
    x = pt._coloured_sequence(400_000, 0.5, FS, rng)
    assert_allclose(x.var(), 0.25, rtol=0.05)
    f, pxx = signal.welch(x, fs=FS, nperseg=2048)            # one-sided, per Hz
    band = (f > 0.4) & (f < 5.0)
    model = 2 * 2 * np.pi * pt.coloured_psd(2 * np.pi * f[band], 0.25 / pt.coloured_variance(1.0))
    assert_allclose(pxx[band], model, rtol=0.15)


def test_van_loan_and_holds_against_closed_form():
    """Scalar x' = -a x + u: the first-order hold and the noise covariance in closed form."""
    a, h = 3.0, 0.01
    Phi, G0, G1 = pt.foh(np.array([[-a]]), np.array([[1.0]]), h)
    e = np.exp(-a * h)
    g1 = (a * h - 1 + e) / (a * a * h)                   # int e^{-a(h-t)} t/h dt
    assert_allclose(Phi[0, 0], e, rtol=1e-12)
    assert_allclose(G0[0, 0] + G1[0, 0], (1 - e) / a, rtol=1e-12)
    assert_allclose(G1[0, 0], g1, rtol=1e-10)
    Q = pt.van_loan(np.array([[-a]]), np.array([[1.0]]), 2.0, h)
    assert_allclose(Q[0, 0], 2.0 * (1 - np.exp(-2 * a * h)) / (2 * a), rtol=1e-12)


@pytest.fixture(scope='module')
def quiet():
    """Subject 3, no noise at all, offset +6 N: the deterministic response."""
    nz = pt.NoiseModel(qw_sd=0.0, v_sd=0.0)
    sub = pt.ModelSubject(P.ArmParams(**P.HARDWARE[3]), activation_sd=0.0, noise=nz)
    rec = pt.simulate_test(sub, pt.TestSpec(0, 6.0, 1, 0), np.random.default_rng(2),
                           cardiac=False)
    return sub, rec


def test_run_in_holds_the_offset_at_neutral(quiet):
    """Without noise the subject's static activation holds x_s = 0 against the servo's
    -offset: m_s = F r throughout the run-in, q_m = F r (1 + K_pec / K_c) / m_max."""
    sub, rec = quiet
    M = 6.0 * P.LEVER_M
    i0 = rec.timeline.start
    assert_allclose(rec.x_s[:i0], 0.0, atol=1e-12)
    assert_allclose(rec.m_s[:i0], M, rtol=1e-9)
    assert_allclose(rec.q_m[:i0], M / pt.isometric_gain(sub.arm), rtol=1e-9)


def test_position_mode_stick_is_the_servo_response_to_the_command(quiet):
    """In the test the stick follows x_cmd through the critically damped 50 Hz loop,
    w^2 / (s + w)^2, whatever the pilot pushes (closed-form filter of the same
    first-order-hold command); the command is x_s(start) + the test signal."""
    sub, rec = quiet
    tl = rec.timeline
    i0, i1 = tl.start, tl.stop
    w = 2 * np.pi * 50.0
    cmd = rec.x_cmd[i0:i1]
    assert_allclose(cmd, pt.spec_test_signal().x(np.arange(i1 - i0) / FS), atol=1e-15)
    sysd = signal.cont2discrete(([w * w], [1.0, 2 * w, w * w]), 1.0 / FS, method='foh')
    ref = signal.dlsim((np.squeeze(sysd[0]), sysd[1], sysd[2]), np.r_[cmd, 0.0])[1][:, 0]
    assert_allclose(rec.x_s[i0:i1], ref[:-1], atol=1e-9)


def test_emg_pipeline_estimates_the_static_activation():
    """Through EMG (with heartbeat cross-feed and its removal), SRE and the simulated
    isometric calibration, q_e in the run-in's last second is the offset moment / m_max
    (the calibration's definition), within 10 %."""
    sub = pt.ModelSubject(P.ArmParams(**P.HARDWARE[1]), activation_sd=0.0)
    for force in (-12.0, 15.0):
        rec = pt.simulate_test(sub, pt.TestSpec(0, force, 1, 0), np.random.default_rng(5))
        i0 = rec.timeline.start
        assert_allclose(rec.q_e[i0 - 500:i0].mean(), force * P.LEVER_M / 40.0, rtol=0.1)
        # the subject holds the activation: the error bar stays well inside full scale
        assert np.max(np.abs(rec.score)) < 0.5
