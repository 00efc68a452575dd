"""Surface EMG: synthesis, envelope, cardiac cross-feed removal, calibration (SPEC A5, B2).

Volts inside the code (SPEC A5's 53 uV full deflection is 53e-6 V). Shapes: one row per
sample, one column per channel, ``(n, c)``.

Synthesis follows the activation-modulated noise model of surface EMG: the raw signal is
zero-mean Gaussian noise whose standard deviation grows with the excitation,
``sd = baseline + gain * excitation`` (Hogan & Mann 1980; Clancy & Hogan 1999), so the
rectified signal's mean is ``sqrt(2/pi) sd`` and a low-pass of the rectified signal (the
envelope, SRE) estimates the excitation. Trunk muscles (pectoralis, trapezius) pick up the
heartbeat; SPEC A5 records a cardiac channel to remove it.
"""

from __future__ import annotations

import numpy as np
from scipy import signal

#: sd (V) of the raw EMG at full excitation [choice: surface EMG at MVC, 0.1-1 mV RMS].
GAIN_V = 300e-6
#: sd (V) at rest: amplifier and electrode noise [choice].
BASELINE_V = 5e-6
#: Resting heart rate (beats/min) and R-peak amplitude (V) of the cardiac channel [choice].
HEART_BPM = 70.0
CARDIAC_V = 1e-3
#: Beat-to-beat variability: sd of the RR interval relative to its mean [choice].
RR_VARIABILITY = 0.04
#: E[|x|] / sd of a zero-mean Gaussian: what rectification makes of the modulated noise.
RECTIFIED_MEAN = float(np.sqrt(2.0 / np.pi))


def _as_2d(a, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2:
        raise ValueError(f'{name} must be (n,) or (n, c), got shape {a.shape}')
    return a


def synthesize_emg(excitation, rate_hz: float, rng: np.random.Generator, *,
                   gain_v=GAIN_V, baseline_v=BASELINE_V, cardiac=None,
                   crossfeed=None) -> np.ndarray:
    """Raw surface EMG (V) from excitation: activation-modulated Gaussian noise.

    Parameters
    ----------
    excitation : (n,) or (n, c) in [0, 1] (values outside are clipped).
    rate_hz : sample rate (Hz). The noise is white at this rate (band-limited to Nyquist);
        it does not change the per-sample sd, only where the power lies.
    rng : numpy Generator (seeded by the caller).
    gain_v, baseline_v : scalar or (c,): sd (V) is ``baseline_v + gain_v * excitation``.
    cardiac : optional (n,) cardiac signal (V), e.g. from :func:`cardiac_signal`.
    crossfeed : scalar or (c,) gain of ``cardiac`` into each channel (V/V); required with
        ``cardiac``.

    Returns
    -------
    (n, c) raw EMG (V).
    """
    if rate_hz <= 0:
        raise ValueError(f'rate_hz must be > 0, got {rate_hz}')
    e = np.clip(_as_2d(excitation, 'excitation'), 0.0, 1.0)
    n, c = e.shape
    sd = np.broadcast_to(np.asarray(baseline_v, float), (c,)) \
        + np.broadcast_to(np.asarray(gain_v, float), (c,)) * e
    out = sd * rng.standard_normal((n, c))
    if cardiac is not None:
        if crossfeed is None:
            raise ValueError('cardiac needs crossfeed (gain per channel)')
        card = np.asarray(cardiac, float)
        if card.shape != (n,):
            raise ValueError(f'cardiac must have shape ({n},), got {card.shape}')
        out += card[:, None] * np.broadcast_to(np.asarray(crossfeed, float), (c,))
    return out


def _pqrst(t) -> np.ndarray:
    g = lambda mu, sd: np.exp(-0.5 * ((t - mu) / sd) ** 2)  # noqa: E731
    return (-0.12 * g(-0.025, 0.010) + g(0.0, 0.006) - 0.25 * g(0.025, 0.010)
            + 0.2 * g(0.30, 0.045))


_R_PEAK = float(_pqrst(0.0))  # the Q and S tails lower the R peak a little


def qrs_pulse(t) -> np.ndarray:
    """One QRS-like complex of unit R amplitude at t = 0 (t in s): small negative Q and S
    waves around a narrow R peak (Gaussians of 10 ms and 6 ms sd), plus a broad T wave
    300 ms later. Zero (below 1e-6) outside about [-0.07, 0.5] s."""
    return _pqrst(np.asarray(t, float)) / _R_PEAK


def beat_times(duration_s: float, rng: np.random.Generator, *, bpm: float = HEART_BPM,
               variability: float = RR_VARIABILITY) -> np.ndarray:
    """R-peak times (s) in [0, duration_s): RR intervals 60/bpm with relative sd
    ``variability`` (Gaussian, clipped at +-3 sd), the first beat at a random phase."""
    rr = 60.0 / bpm
    n = int(np.ceil(duration_s / rr)) + 2
    d = rr * (1.0 + variability * np.clip(rng.standard_normal(n), -3.0, 3.0))
    t = rng.uniform(0.0, rr) + np.concatenate([[0.0], np.cumsum(d[:-1])])
    return t[t < duration_s]


def cardiac_signal(n: int, rate_hz: float, rng: np.random.Generator, *,
                   bpm: float = HEART_BPM, amplitude_v: float = CARDIAC_V,
                   variability: float = RR_VARIABILITY) -> np.ndarray:
    """Synthetic ECG-like cardiac channel (V), shape (n,): :func:`qrs_pulse` at the beats of
    :func:`beat_times`, R peaks of ``amplitude_v``."""
    t = np.arange(n) / rate_hz
    out = np.zeros(n)
    for tb in beat_times(n / rate_hz + 0.1, rng, bpm=bpm, variability=variability):
        lo, hi = np.searchsorted(t, (tb - 0.08, tb + 0.55))
        out[lo:hi] += qrs_pulse(t[lo:hi] - tb)
    # a beat just before t = 0 still has its T wave in the record
    tb = -rng.uniform(0.0, 0.3)
    hi = np.searchsorted(t, tb + 0.55)
    out[:hi] += qrs_pulse(t[:hi] - tb)
    return amplitude_v * out


class EnvelopeFilter:
    """Full-wave rectification then a low-pass Butterworth, per channel, with explicit state.

    ``step`` on consecutive blocks gives what one ``sosfilt`` over the whole signal gives
    (the state is carried between blocks; it starts at rest, zero).

    Parameters
    ----------
    order : Butterworth order.
    cutoff_hz : -3 dB corner (Hz).
    rate_hz : sample rate (Hz).
    channels : number of channels c.
    """

    def __init__(self, order: int = 2, cutoff_hz: float = 5.0, rate_hz: float = 500.0,
                 channels: int = 1):
        if order < 1 or channels < 1:
            raise ValueError(f'order and channels must be >= 1, got {order}, {channels}')
        if not 0.0 < cutoff_hz < rate_hz / 2.0:
            raise ValueError(f'cutoff_hz must be in (0, {rate_hz / 2}), got {cutoff_hz}')
        self.order, self.cutoff_hz, self.rate_hz, self.channels = (order, cutoff_hz, rate_hz,
                                                                   channels)
        self.sos = signal.butter(order, cutoff_hz, fs=rate_hz, output='sos')
        self.reset()

    def reset(self) -> None:
        """Back to rest: zero filter state."""
        self.zi = np.zeros((self.sos.shape[0], 2, self.channels))

    def step(self, block) -> np.ndarray:
        """Envelope of a block of raw EMG (n, c) (V) -> (n, c) (V); advances the state."""
        x = _as_2d(block, 'block')
        if x.shape[1] != self.channels:
            raise ValueError(f'block has {x.shape[1]} channels, filter has {self.channels}')
        y, self.zi = signal.sosfilt(self.sos, np.abs(x), axis=0, zi=self.zi)
        return y
