"""EMG synthesis, envelope, cardiac removal, calibration and error score (SPEC A5, B2)."""

import numpy as np
from numpy.testing import assert_allclose
import pytest
from scipy import signal

from nms_nodes.science import emg

FS = 500.0


def test_synthesized_emg_sd_is_baseline_plus_gain_times_excitation():
    """Per channel, the sample sd is baseline + gain * excitation and the mean is zero;
    the rectified mean is sqrt(2/pi) sd (Gaussian)."""
    rng = np.random.default_rng(1)
    n = 200_000
    e = np.column_stack([np.zeros(n), np.full(n, 0.25), np.full(n, 1.0)])
    x = emg.synthesize_emg(e, FS, rng, gain_v=np.array([1e-4, 2e-4, 3e-4]), baseline_v=1e-5)
    sd = np.array([1e-5, 1e-5 + 0.25 * 2e-4, 1e-5 + 3e-4])
    assert x.shape == (n, 3)
    assert_allclose(x.std(axis=0), sd, rtol=0.01)
    assert np.all(np.abs(x.mean(axis=0)) < 5 * sd / np.sqrt(n))
    assert_allclose(np.abs(x).mean(axis=0), emg.RECTIFIED_MEAN * sd, rtol=0.01)


def test_synthesized_emg_follows_time_varying_excitation_and_adds_crossfeed():
    """A 1-D excitation gives one channel; a cardiac signal enters with its gain exactly
    (same seed with and without it)."""
    n = 100_000
    e = np.linspace(0.0, 1.0, n)
    card = emg.cardiac_signal(n, FS, np.random.default_rng(3))
    a = emg.synthesize_emg(e, FS, np.random.default_rng(2))
    b = emg.synthesize_emg(e, FS, np.random.default_rng(2), cardiac=card,
                           crossfeed=0.05)
    assert a.shape == (n, 1)
    assert_allclose(b - a, 0.05 * card[:, None], atol=1e-15)
    # the second half (higher excitation) is louder, by the ratio of its rms sd
    lo = a[: n // 2].std()
    hi = a[n // 2:].std()
    sd_lo = emg.BASELINE_V + emg.GAIN_V * 0.25
    sd_hi = emg.BASELINE_V + emg.GAIN_V * 0.75
    # E[sd^2] over a half: its mean sd squared plus the ramp's variance g^2 0.5^2 / 12
    ratio = np.sqrt((sd_hi ** 2 + emg.GAIN_V ** 2 / 48) / (sd_lo ** 2 + emg.GAIN_V ** 2 / 48))
    assert_allclose(hi / lo, ratio, rtol=0.01)
    with pytest.raises(ValueError, match='crossfeed'):
        emg.synthesize_emg(e, FS, np.random.default_rng(2), cardiac=card)


def test_cardiac_signal_beats_at_the_heart_rate():
    """R peaks (the largest samples) come at 60/bpm s apart, with the set variability, and
    reach the set amplitude (less the 2 ms sampling of a narrow peak: at most 1.4 %)."""
    n = int(120 * FS)
    x = emg.cardiac_signal(n, FS, np.random.default_rng(4), bpm=72.0, amplitude_v=1e-3,
                           variability=0.03)
    peaks, _ = signal.find_peaks(x, height=0.5e-3)
    rr = np.diff(peaks) / FS
    assert_allclose(rr.mean(), 60.0 / 72.0, rtol=0.01)
    assert 0.02 < rr.std() / rr.mean() < 0.04
    assert 0.986e-3 < x[peaks].mean() < 1e-3


def test_envelope_blockwise_equals_whole_signal():
    """Blocks of uneven length through step() give exactly what one sosfilt of the
    rectified whole signal gives; reset() starts over."""
    rng = np.random.default_rng(5)
    x = rng.standard_normal((1003, 3))
    f = emg.EnvelopeFilter(order=4, cutoff_hz=3.0, rate_hz=FS, channels=3)
    whole = signal.sosfilt(signal.butter(4, 3.0, fs=FS, output='sos'), np.abs(x), axis=0)
    cuts = [0, 1, 7, 250, 251, 600, 1003]
    blocks = np.vstack([f.step(x[a:b]) for a, b in zip(cuts[:-1], cuts[1:])])
    assert_allclose(blocks, whole, rtol=1e-12, atol=1e-15)
    f.reset()
    assert_allclose(f.step(x), whole, rtol=1e-12, atol=1e-15)


def test_envelope_of_constant_excitation_settles_at_rectified_mean():
    """Unit DC gain: the envelope of modulated noise settles at sqrt(2/pi) sd."""
    rng = np.random.default_rng(6)
    n = int(60 * FS)
    x = emg.synthesize_emg(np.full(n, 0.5), FS, rng, gain_v=2e-4, baseline_v=0.0)
    f = emg.EnvelopeFilter(order=2, cutoff_hz=2.0, rate_hz=FS, channels=1)
    y = f.step(x)
    assert_allclose(y[int(5 * FS):].mean(), emg.RECTIFIED_MEAN * 1e-4, rtol=0.01)


def test_envelope_rejects_bad_shapes_and_corners():
    f = emg.EnvelopeFilter(channels=2)
    with pytest.raises(ValueError, match='channels'):
        f.step(np.zeros((4, 3)))
    with pytest.raises(ValueError, match='cutoff_hz'):
        emg.EnvelopeFilter(cutoff_hz=300.0, rate_hz=500.0)


def test_cardiac_removal_removes_heartbeat_and_keeps_emg_power():
    """Cross-feed of 100 uV R peaks (of a waveform that differs per channel: one channel
    sees it inverted and delayed by 10 ms) into EMG of 20 uV sd: what removal leaves or adds
    (cleaned - clean) has < 4 % of the cross-feed's power, mostly the template's own EMG noise
    (its window's share of the EMG's power, 1 %), and the EMG's power is kept within 2 %."""
    rng = np.random.default_rng(7)
    n = int(60 * FS)
    card = emg.cardiac_signal(n, FS, rng, amplitude_v=1e-3)
    clean = emg.synthesize_emg(np.full((n, 2), 0.05), FS, rng, gain_v=300e-6,
                               baseline_v=5e-6)
    feed = np.column_stack([0.1 * card, -0.08 * np.roll(card, 5)])
    cleaned = emg.remove_cardiac(clean + feed, card, FS)
    resid = cleaned - clean
    assert np.all(np.sum(resid ** 2, axis=0) < 0.04 * np.sum(feed ** 2, axis=0))
    assert np.all(np.sum(resid ** 2, axis=0) < 0.015 * np.sum(clean ** 2, axis=0))
    assert_allclose(np.var(cleaned, axis=0), np.var(clean, axis=0), rtol=0.02)
    # the heartbeat shows in the envelope before, not after: beat-locked SRE ripple
    peaks = emg.r_peaks(card, FS)
    sre_before = emg.smoothed_rectified(clean + feed, FS)
    sre_after = emg.smoothed_rectified(cleaned, FS)
    sre_clean = emg.smoothed_rectified(clean, FS)
    at = peaks[(peaks > 50) & (peaks < n - 50)] + 10       # just after each R peak
    assert np.all(sre_before[at].mean(axis=0) > 1.3 * sre_clean[at].mean(axis=0))
    assert_allclose(sre_after[at].mean(axis=0), sre_clean[at].mean(axis=0), rtol=0.05)


def test_r_peaks_find_every_beat():
    rng = np.random.default_rng(8)
    n = int(30 * FS)
    card = emg.cardiac_signal(n, FS, rng, bpm=90.0)
    peaks = emg.r_peaks(card, FS)
    assert_allclose(len(peaks), 30 * 90 / 60, atol=2)
    assert np.all(np.diff(peaks) > 0.5 * FS * 60 / 90)


def test_calibration_recovers_signed_weights_from_isometric_contractions():
    """Noise-free SRE levels from known weights (medial > 0, lateral < 0) and an offset: the
    fit returns them exactly, and q_e of a new contraction is its moment / m_max."""
    rng = np.random.default_rng(9)
    signs = emg.signs_of()
    c = len(signs)
    w_true = signs * rng.uniform(200.0, 800.0, c)           # 1/V
    offset = -0.01
    k = 12
    S = rng.uniform(5e-6, 150e-6, (k, c))
    moments = 40.0 * (S @ w_true + offset)
    cal = emg.calibrate(S, moments, 40.0)
    assert_allclose(cal.weights, w_true, rtol=1e-8)
    assert_allclose(cal.offset, offset, atol=1e-10)
    s_new = rng.uniform(5e-6, 150e-6, (1, c))
    assert_allclose(cal.apply(s_new), (s_new @ w_true + offset), rtol=1e-8)
    with pytest.raises(ValueError, match='cannot determine'):
        emg.calibrate(S[:4], moments[:4], 40.0)


def test_calibration_keeps_signs_when_least_squares_would_flip_them():
    """Two medial channels that are the same signal (collinear): the unconstrained fit is
    free to give one a negative weight; the constrained fit keeps both >= 0 and fits."""
    S = np.array([[1.0, 1.0, 0.2], [2.0, 2.0, 0.2], [0.5, 0.5, 1.0], [0.5, 0.5, 2.0],
                  [1.5, 1.5, 1.5]]) * 1e-5
    m = 40.0 * (S @ np.array([3e3, 1e3, -2e3]))
    cal = emg.calibrate(S, m, 40.0, signs=np.array([1, 1, -1]))
    assert cal.weights[0] >= 0 and cal.weights[1] >= 0 and cal.weights[2] <= 0
    assert_allclose(cal.apply(S), m / 40.0, rtol=1e-8, atol=1e-12)


def test_error_score_step_response_is_first_order_over_slices():
    """A step of the summed SRE by 53 uV (spread over the channels) gives, after k slices,
    1 - exp(-k 0.1 / 1.0) of full deflection, held between slice ends; blocks of any size
    give the same."""
    base = np.array([10e-6, 20e-6, 5e-6, 8e-6, 12e-6])
    step = np.array([20e-6, 10e-6, 10e-6, 8e-6, 5e-6])      # sums to 53 uV
    n = 1000                                                # 2 s: 20 slices of 50 samples
    sre = np.tile(base + step, (n, 1))
    score = emg.ErrorScore(base, FS)
    y = score.step(sre)
    k = np.arange(1, 21)
    assert_allclose(y[k * 50 - 1], 1.0 - np.exp(-0.1 * k), rtol=1e-12)
    assert_allclose(y[:49], 0.0)
    assert_allclose(y[50:99], y[49])
    score.reset()
    blocks = np.concatenate([score.step(sre[a:b]) for a, b in ((0, 7), (7, 333), (333, n))])
    assert_allclose(blocks, y, rtol=1e-14)


def test_error_score_uses_slice_means_and_base_level():
    """Within a slice only the mean counts (an alternating SRE equals its mean), and the
    base level is the mean of the run-in's last second."""
    runin = np.vstack([np.full((500, 5), 1e-3), np.full((500, 5), 10e-6)])
    base = emg.base_level(runin, FS)
    assert_allclose(base, 10e-6)
    alt = np.tile(np.array([[0.0], [20e-6]]) * np.ones((1, 5)), (25, 1))   # mean 10 uV
    assert_allclose(emg.ErrorScore(base, FS).step(alt), 0.0, atol=1e-12)
    up = emg.ErrorScore(base, FS).step(alt + 1e-6)[-1]
    assert_allclose(up, (1.0 - np.exp(-0.1)) * 5e-6 / 53e-6, rtol=1e-10)
