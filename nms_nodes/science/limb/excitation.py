"""EMG to excitation (SPEC B2): envelope at the 75 Hz ADC, calibration, normalisation.

The lab rectifies and low-passes the EMG with an analog filter ahead of a 75 Hz ADC. That is
modelled by :class:`AdcEnvelope`: the raw EMG at ``raw_rate_hz`` (a whole multiple of 75 Hz)
goes through :class:`nms_nodes.science.emg.EnvelopeFilter` (rectification, 5th-order
Butterworth, 4 Hz) at the raw rate, and the envelope is read at each ADC instant (the last
raw sample of every ``decimation`` samples).
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

from nms_nodes.errors import ConfigError
from nms_nodes.science.emg import EnvelopeFilter
from nms_nodes.science.limb.params import ExcitationParams

__all__ = ['AdcEnvelope', 'calibrate', 'Calibration', 'calibration_schedule', 'MVC', 'PAUSE',
           'REST', 'Segment', 'trial_windows']

#: Calibration segment kinds.
REST, MVC, PAUSE = 'rest', 'mvc', 'pause'


class AdcEnvelope:
    """Envelope filter at the raw rate, sampled at the ADC rate; state carried across blocks.

    ``step(raw)`` accepts any block length and returns the ADC samples that fall inside it
    (an ADC sample is taken after every ``decimation``-th raw sample), so the blocks need not
    be aligned with the ADC instants.
    """

    def __init__(self, params: ExcitationParams = ExcitationParams()):
        self.params = params
        self.filter = EnvelopeFilter(order=params.order, cutoff_hz=params.cutoff_hz,
                                     rate_hz=params.raw_rate_hz, channels=1)
        self.decimation = params.decimation
        self.reset()

    def reset(self) -> None:
        """Filter at rest (zero), ADC phase at the start."""
        self.filter.reset()
        self.phase = 0   # raw samples since the last ADC sample

    def step(self, raw) -> np.ndarray:
        """Raw EMG block (n,) (V) -> envelope at the ADC instants inside it, (m,) (V)."""
        x = np.asarray(raw, float).reshape(-1, 1)
        env = self.filter.step(x)[:, 0]
        first = self.decimation - 1 - self.phase
        out = env[first::self.decimation]
        self.phase = (self.phase + len(x)) % self.decimation
        return out


@dataclass(frozen=True)
class Calibration:
    """FEMG_REST and FEMG_MVC (V) and the threshold factor; maps envelope to excitation."""

    femg_rest: float
    femg_mvc: float
    thresh_factor: float = 1.35

    def __post_init__(self):
        if not (math.isfinite(self.femg_rest) and math.isfinite(self.femg_mvc)):
            raise ConfigError(f'EMG calibration: non-finite FEMG_REST={self.femg_rest!r} or '
                              f'FEMG_MVC={self.femg_mvc!r}')
        if not self.femg_rest > 0.0:
            raise ConfigError(f'EMG calibration: FEMG_REST={self.femg_rest:.4g} V is not '
                              'positive (no EMG at rest: electrode or amplifier off?)')
        if not self.femg_mvc > self.thresh:
            raise ConfigError(f'EMG calibration: FEMG_MVC={self.femg_mvc:.4g} V is not above '
                              f'FEMG_THRESH={self.thresh:.4g} V ({self.thresh_factor} x '
                              'FEMG_REST): the MVC trials show no contraction')

    @property
    def thresh(self) -> float:
        """FEMG_THRESH = thresh_factor FEMG_REST (V)."""
        return self.thresh_factor * self.femg_rest

    def excitation(self, femg):
        """u = (max(FEMG, THRESH) - THRESH)/(MVC - THRESH), clipped to [0, 1] (SPEC B2)."""
        f = np.maximum(np.asarray(femg, float), self.thresh)
        u = np.clip((f - self.thresh) / (self.femg_mvc - self.thresh), 0.0, 1.0)
        return float(u) if u.ndim == 0 else u


def calibrate(rest_trials, mvc_trials, params: ExcitationParams = ExcitationParams()
              ) -> Calibration:
    """Calibration from the ADC envelope samples of each trial (SPEC B2).

    Parameters
    ----------
    rest_trials : sequence of (n_i,) envelopes (V) of the rest trials; FEMG_REST is the mean
        of all their samples.
    mvc_trials : sequence of (m_i,) envelopes (V) of the MVC trials; FEMG_MVC is the
        largest sample.

    Raises
    ------
    ConfigError : a trial is missing or empty, or the calibration is degenerate (no rest
        EMG, or MVC not above the threshold).
    """
    rest = [np.asarray(r, float).ravel() for r in rest_trials]
    mvc = [np.asarray(m, float).ravel() for m in mvc_trials]
    if len(rest) != params.rest_trials or len(mvc) != params.mvc_trials:
        raise ConfigError(f'EMG calibration: need {params.rest_trials} rest and '
                          f'{params.mvc_trials} MVC trials, got {len(rest)} and {len(mvc)}')
    if any(r.size == 0 for r in rest + mvc):
        raise ConfigError('EMG calibration: a calibration trial has no samples')
    return Calibration(float(np.mean(np.concatenate(rest))),
                       float(np.max(np.concatenate(mvc))), params.thresh_factor)


@dataclass(frozen=True)
class Segment:
    """One calibration segment: kind (rest, mvc, pause), index among its kind, start and
    duration (s)."""

    kind: str
    index: int
    start: float
    duration: float


def calibration_schedule(params: ExcitationParams = ExcitationParams()) -> list[Segment]:
    """The calibration session as segments (SPEC B2 with the [choice] pauses of params).

    settle pause, rest trials separated by ``gap_s``, a ``gap_s`` pause, then the MVCs with
    ``mvc_rest_s`` between them.
    """
    segs, t = [], 0.0

    def add(kind, index, dur):
        nonlocal t
        segs.append(Segment(kind, index, t, dur))
        t += dur
    add(PAUSE, 0, params.settle_s)
    for i in range(params.rest_trials):
        if i:
            add(PAUSE, len(segs), params.gap_s)
        add(REST, i, params.rest_s)
    add(PAUSE, len(segs), params.gap_s)
    for i in range(params.mvc_trials):
        if i:
            add(PAUSE, len(segs), params.mvc_rest_s)
        add(MVC, i, params.mvc_s)
    return segs


def trial_windows(envelope, schedule, params: ExcitationParams = ExcitationParams()):
    """Split a whole calibration session's ADC envelope (V, sample k at t = (k+1)/adc rate,
    i.e. after k+1 frames) into (rest_trials, mvc_trials) lists by the schedule."""
    env = np.asarray(envelope, float)
    t = (np.arange(len(env)) + 1) / params.adc_rate_hz
    rest, mvc = [], []
    for s in schedule:
        sel = env[(t > s.start + 1e-9) & (t <= s.start + s.duration + 1e-9)]
        if s.kind == REST:
            rest.append(sel)
        elif s.kind == MVC:
            mvc.append(sel)
    return rest, mvc
