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
