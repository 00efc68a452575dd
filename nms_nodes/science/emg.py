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

from dataclasses import dataclass

import numpy as np
from scipy import signal

__all__ = ['base_level', 'BASELINE_V', 'beat_times', 'BEAT_WINDOW_S', 'calibrate', 'Calibration',
           'cardiac_signal', 'CARDIAC_V', 'CHANNELS', 'EnvelopeFilter', 'ErrorScore', 'GAIN_V',
           'HEART_BPM', 'qrs_pulse', 'r_peaks', 'RECTIFIED_MEAN', 'remove_cardiac',
           'ROTATION_SIGN', 'RR_VARIABILITY', 'SCORE_CHANNELS', 'SCORE_FULL_V', 'SCORE_SLICE_S',
           'SCORE_TAU_S', 'signs_of', 'smoothed_rectified', 'SRE_CUTOFF_HZ', 'SRE_ORDER',
           'synthesize_emg']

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


# --- cardiac cross-feed removal -----------------------------------------------------------

#: Window around each R peak that a heartbeat template covers (s): the QRS complex and the
#: T wave [choice, covers :func:`qrs_pulse`].
BEAT_WINDOW_S = (-0.08, 0.55)


def r_peaks(cardiac, rate_hz: float, *, min_rr_s: float = 0.3) -> np.ndarray:
    """Sample indices of the R peaks in a cardiac channel (n,): local maxima above half the
    channel's 99.9th percentile, at least ``min_rr_s`` apart (heart rate below 200/min)."""
    x = np.asarray(cardiac, float)
    if x.ndim != 1:
        raise ValueError(f'cardiac must be (n,), got shape {x.shape}')
    top = np.percentile(x, 99.9)
    if top <= 0.0:
        return np.zeros(0, dtype=int)
    peaks, _ = signal.find_peaks(x, height=0.5 * top, distance=max(1, int(min_rr_s * rate_hz)))
    return peaks


def remove_cardiac(raw, cardiac, rate_hz: float, *,
                   window_s: tuple[float, float] = BEAT_WINDOW_S) -> np.ndarray:
    """Raw EMG (n, c) with the heartbeat cross-feed subtracted (V).

    Template subtraction: the cardiac channel's R peaks time the beats; per EMG channel the
    heartbeat template is the ensemble mean of the raw EMG over the beats (the EMG, zero-mean
    noise, averages out; the cross-feed, the same at every beat, stays), and is subtracted
    at every beat. Each channel's cross-feed may have its own waveform (a different lead
    than the cardiac channel's). The template keeps 1/n_beats of the EMG's variance in the
    window; beats too close to the record's ends for a full window are cleaned with the
    template's part that fits.
    """
    x = _as_2d(raw, 'raw')
    peaks = r_peaks(cardiac, rate_hz)
    if len(cardiac) != len(x):
        raise ValueError(f'cardiac has {len(cardiac)} samples, raw EMG {len(x)}')
    lo, hi = int(round(window_s[0] * rate_hz)), int(round(window_s[1] * rate_hz))
    full = peaks[(peaks + lo >= 0) & (peaks + hi <= len(x))]
    if len(full) < 2:
        return x.copy()
    idx = full[:, None] + np.arange(lo, hi)[None, :]
    template = x[idx].mean(axis=0)                      # (window, c)
    out = x.copy()
    for p in peaks:
        a, b = max(0, p + lo), min(len(x), p + hi)
        out[a:b] -= template[a - (p + lo):b - (p + lo)]
    return out


# --- smoothed rectified EMG, calibration, error score ---------------------------------------

#: EMG channels of SPEC A5 (7 plus a cardiac channel). The five that SPEC names for the
#: error score first; the last two are [choice] (the source names only five).
CHANNELS = ('pectoralis_major_sternal', 'pectoralis_major_clavicular', 'deltoid_posterior',
            'trapezius_transversalis', 'infraspinatus', 'deltoid_anterior', 'biceps_brachii')
#: Rotators of the forearm's roll (SPEC A5): +1 medial (agonist of a positive moment:
#: pushing left, +offset force), -1 lateral (antagonist); 0 not used for q_e.
ROTATION_SIGN = {'pectoralis_major_sternal': 1, 'pectoralis_major_clavicular': 1,
                 'deltoid_posterior': -1, 'trapezius_transversalis': -1, 'infraspinatus': -1,
                 'deltoid_anterior': 0, 'biceps_brachii': 0}
#: Channels of SPEC A5's error score (medial + lateral rotators).
SCORE_CHANNELS = CHANNELS[:5]
#: SRE low-pass [choice]: 2nd-order Butterworth at 5 Hz (SPEC A5 gives no corner).
SRE_ORDER, SRE_CUTOFF_HZ = 2, 5.0


def smoothed_rectified(raw, rate_hz: float, *, order: int = SRE_ORDER,
                       cutoff_hz: float = SRE_CUTOFF_HZ) -> np.ndarray:
    """SRE (V) of a whole record (n, c): :class:`EnvelopeFilter` from rest."""
    x = _as_2d(raw, 'raw')
    return EnvelopeFilter(order, cutoff_hz, rate_hz, x.shape[1]).step(x)


def signs_of(channels=CHANNELS) -> np.ndarray:
    """(c,) rotation signs (+1 medial, -1 lateral, 0 unused) of named channels."""
    return np.array([ROTATION_SIGN[c] for c in channels], dtype=float)


@dataclass(frozen=True)
class Calibration:
    """Isometric EMG calibration (SPEC A5): q_e = weights . SRE + offset (dimensionless,
    moment / m_max). ``weights`` (c,) in 1/V carry the rotation signs (>= 0 medial,
    <= 0 lateral, 0 unused); ``offset`` is the q_e of silent channels' baseline."""

    weights: np.ndarray
    offset: float

    def apply(self, sre) -> np.ndarray:
        """q_e (n,) from SRE (n, c) (V)."""
        return _as_2d(sre, 'sre') @ self.weights + self.offset


def calibrate(sre_levels, moments, m_max: float, *, signs=None) -> Calibration:
    """Least-squares channel weights mapping SRE to q_e = moment / m_max (SPEC A5).

    Parameters
    ----------
    sre_levels : (k, c) mean SRE (V) of each of k isometric contractions.
    moments : (k,) the known moments (Nm) held in them (+ medial, - lateral).
    m_max : moment (Nm) of full activation (SPEC A2: 40).
    signs : (c,) +1 / -1 / 0 per channel (default: :data:`CHANNELS`' rotation signs).

    The weights are constrained to their channel's sign (non-negative least squares on the
    signed columns) so that collinear agonists cannot trade against each other into a
    physiologically wrong sign; the offset is free.
    """
    from scipy.optimize import nnls
    S = _as_2d(sre_levels, 'sre_levels')
    m = np.asarray(moments, float)
    sg = signs_of() if signs is None else np.asarray(signs, float)
    if S.shape[0] != m.shape[0] or S.shape[1] != sg.shape[0]:
        raise ValueError(f'sre_levels {S.shape}, moments {m.shape} and signs {sg.shape} '
                         'do not match')
    used = np.flatnonzero(sg)
    if S.shape[0] < len(used) + 1:
        raise ValueError(f'{S.shape[0]} contractions cannot determine {len(used)} weights '
                         'and an offset')
    M = np.column_stack([S[:, used] * sg[used], np.ones(len(m)), -np.ones(len(m))])
    sol, _ = nnls(M, m / m_max)
    w = np.zeros(S.shape[1])
    w[used] = sol[:len(used)] * sg[used]
    return Calibration(w, float(sol[-2] - sol[-1]))


def base_level(sre, rate_hz: float, *, last_s: float = 1.0) -> np.ndarray:
    """(c,) base-level SRE (V): the mean of the last ``last_s`` of the run-in (SPEC A5)."""
    x = _as_2d(sre, 'sre')
    k = int(round(last_s * rate_hz))
    if not 0 < k <= len(x):
        raise ValueError(f'run-in SRE has {len(x)} samples, base level needs {k}')
    return x[-k:].mean(axis=0)


#: SPEC A5 error score: slices (s), low-pass time constant (s), full deflection (V).
SCORE_SLICE_S, SCORE_TAU_S, SCORE_FULL_V = 0.1, 1.0, 53e-6


class ErrorScore:
    """SPEC A5's activation error bar, block-wise with explicit state.

    The SRE of the score channels is averaged over consecutive slices of ``slice_s``; each
    slice's mean minus the base level, summed over the channels (V, signed: co-contraction
    raises it, relaxing lowers it), drives a first-order low-pass of time constant ``tau_s``,
    updated at each slice's end (exact for an input held over the slice:
    y <- y + (1 - exp(-slice/tau)) (u - y)). ``step`` returns the bar per sample as a
    fraction of full deflection ``full_v`` (not clipped; the display clips), held between
    slice ends.

    Parameters
    ----------
    base : (c,) base-level SRE (V) of the score channels (:func:`base_level`).
    rate_hz : sample rate (Hz); a slice is ``round(slice_s * rate_hz)`` samples.
    """

    def __init__(self, base, rate_hz: float, *, slice_s: float = SCORE_SLICE_S,
                 tau_s: float = SCORE_TAU_S, full_v: float = SCORE_FULL_V):
        self.base = np.asarray(base, float).ravel()
        self.n_slice = int(round(slice_s * rate_hz))
        if self.n_slice < 1 or tau_s <= 0 or full_v <= 0:
            raise ValueError(f'slice_s, tau_s and full_v must be > 0 (slice {self.n_slice} '
                             f'samples, tau {tau_s}, full {full_v})')
        self.alpha = 1.0 - np.exp(-self.n_slice / rate_hz / tau_s)
        self.full_v = full_v
        self.reset()

    def reset(self) -> None:
        """Bar at zero, no partial slice."""
        self.y = 0.0
        self._acc = np.zeros_like(self.base)
        self._count = 0

    def step(self, sre) -> np.ndarray:
        """Bar (n,) (fraction of full deflection) for a block of score-channel SRE (n, c) (V)."""
        x = _as_2d(sre, 'sre')
        if x.shape[1] != self.base.shape[0]:
            raise ValueError(f'sre has {x.shape[1]} channels, base level {len(self.base)}')
        out = np.empty(len(x))
        for i, row in enumerate(x):   # a slice's end may fall anywhere in a block
            self._acc += row
            self._count += 1
            if self._count == self.n_slice:
                u = float(np.sum(self._acc / self.n_slice - self.base))
                self.y += self.alpha * (u - self.y)
                self._acc[:] = 0.0
                self._count = 0
            out[i] = self.y / self.full_v
        return out
