"""The EMG sources of the ``emg_acquisition`` node behind one interface (no ROS import).

A source gives the node raw EMG (V) in blocks of ``n`` samples at the raw rate, one row per
sample and :data:`WIDTH` columns: slots 0..6 the EMG channels in use (NaN in unused slots),
column 7 the cardiac channel (the layout of ``nms_msgs_py.contract.EMG_RAW`` after its
``tick`` and ``t``). Three sources, chosen by :func:`make_source`:

* ``model`` (:class:`ModelEmgSource`): a model subject's EMG synthesised from its muscle
  activation (activation-modulated noise, baseline noise, heartbeat cross-feed);
* ``lsl`` (:class:`LslEmgSource`): a Lab Streaming Layer inlet on an amplifier's stream;
* ``bag`` (:class:`BagEmgSource`): the raw EMG recorded in a bag, replayed run by run.

The life cycle: ``open()`` once (a missing device, stream, bag or topic raises
:class:`~nms_nodes.errors.ConfigError` with one line naming it, before any run), then per
run ``start_run(n_samples, seed)`` and ``read(n)`` until the run's ``n_samples`` are read,
``info()`` for the run's manifest, and ``close()``. A real-time source whose stream stops
delivering raises :class:`EmgDropout`. docs/emg.md describes the sources, their clocks and
their dropout behaviour.
"""

from __future__ import annotations

import inspect
import math
from pathlib import Path
import time
from typing import Any

import numpy as np

from nms_msgs_py.contract import EMG_RAW, EMG_SLOTS
from nms_nodes.errors import BagError, ConfigError, EmgDropout
from nms_nodes.science import emg
from nms_nodes.science.perturbation import excitation_of, ModelSubject

__all__ = ['BagEmgSource', 'CARDIAC', 'EmgDropout', 'EmgSource', 'KINDS', 'LslEmgSource',
           'make_source', 'ModelEmgSource', 'WIDTH']

#: Columns of a block: the EMG slots, then the cardiac channel at index CARDIAC.
WIDTH = EMG_SLOTS + 1
CARDIAC = EMG_SLOTS
KINDS = ('model', 'lsl', 'bag')
#: How long a resolved LSL stream is given to show a second stream matching the same query
#: (an ambiguous query is refused: which amplifier would be recorded is left to chance).
_UNIQUE_WAIT_S = 0.2
#: Seed tag of the model source's noise (so that it shares no stream with another core
#: seeded with the same run seed).
_MODEL_TAG = 0x454D47  # 'EMG'


def _channels(channels, limit: int = EMG_SLOTS) -> tuple[str, ...]:
    if isinstance(channels, str):
        channels = [c.strip() for c in channels.split(',')]
    chans = tuple(str(c) for c in channels)
    if not 1 <= len(chans) <= limit:
        raise ConfigError(f'emg channels: {len(chans)} given, 1 to {limit} allowed')
    if any(not c for c in chans) or len(set(chans)) != len(chans):
        raise ConfigError(f'emg channels: names must be non-empty and distinct, got '
                          f'{list(chans)}')
    return chans


def _rate(rate_hz, what: str) -> float:
    try:
        r = float(rate_hz)
    except (TypeError, ValueError):
        raise ConfigError(f'{what}: rate_hz {rate_hz!r} is not a number')
    if not math.isfinite(r) or r <= 0.0:
        raise ConfigError(f'{what}: rate_hz must be > 0, got {rate_hz!r}')
    return r


class EmgSource:
    """What every EMG source offers the node (see the module text for the life cycle).

    Attributes
    ----------
    kind : ``'model'``, ``'lsl'`` or ``'bag'``.
    channels : names of the EMG channels in use (at most 7), in slot order.
    rate_hz : raw rate (Hz).
    timestamps : (n,) LSL time stamps (s, the sender's clock) of the last block read, or
        None for a source without its own clock (model, bag).
    """

    kind: str = ''
    channels: tuple[str, ...] = ()
    rate_hz: float = 0.0
    timestamps: np.ndarray | None = None

    def __init__(self):
        self._opened = False
        self._n_run = -1                   # samples of the current run (-1: none started)
        self._pos = 0                      # samples of it read so far
        self._run = 0                      # runs started (1 = the first)
        self._seed = -1

    # -- the interface -------------------------------------------------------------------
    def open(self) -> None:
        """Connect to the device, stream or bag; ConfigError (one line) if it is missing."""
        self._opened = True

    def start_run(self, n_samples: int, seed: int) -> None:
        """Begin a run of ``n_samples`` raw samples (its seed: the model's noise)."""
        if not self._opened:
            raise RuntimeError(f'{self.kind} EMG source: start_run before open')
        n = int(n_samples)
        if n != n_samples or n < 0:
            raise ValueError(f'n_samples must be an integer >= 0, got {n_samples!r}')
        if int(seed) != seed or seed < 0:
            raise ValueError(f'seed must be an integer >= 0, got {seed!r}')
        self._n_run, self._pos, self._seed = n, 0, int(seed)
        self._run += 1
        self.timestamps = None

    def read(self, n: int, activation=None) -> np.ndarray:
        """The next ``n`` raw samples of the run, (n, 8) V: slots 0..6 the EMG (NaN where
        unused), 7 the cardiac channel. ``activation`` (n,): signed muscle activation per
        raw sample (the model source's input; the others ignore it)."""
        raise NotImplementedError

    def info(self) -> dict:
        """What the manifest records of this source (JSON-serialisable)."""
        return {'kind': self.kind, 'channels': list(self.channels), 'rate_hz': self.rate_hz,
                'run': self._run, 'seed': self._seed if self._run else None,
                'n_samples': self._n_run if self._run else None, 'samples_read': self._pos}

    def close(self) -> None:
        """Disconnect; the source may be opened again."""
        self._opened = False

    # -- shared helpers ------------------------------------------------------------------
    def _take(self, n) -> int:
        """Check a read of n samples against the run; returns n as int."""
        if self._n_run < 0:
            raise RuntimeError(f'{self.kind} EMG source: read before start_run')
        k = int(n)
        if k != n or k < 0:
            raise ValueError(f'n must be an integer >= 0, got {n!r}')
        if self._pos + k > self._n_run:
            raise ValueError(f'{self.kind} EMG source: read of {k} samples at sample '
                             f"{self._pos} passes the run's {self._n_run}")
        return k

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()


# ------------------------------------------------------------------------------- model
class ModelEmgSource(EmgSource):
    """A model subject's raw EMG, synthesised from its muscle activation.

    Per raw sample: the signed activation ``a`` -> channel excitations
    (:func:`perturbation.excitation_of`: co-contraction plus the medial or lateral drive)
    -> zero-mean Gaussian noise of sd ``baseline_v + gain_v * excitation``
    (:func:`emg.synthesize_emg` with the subject's ``emg_gain_v`` and ``baseline_v``),
    plus the subject's ``crossfeed`` times the cardiac signal (:func:`emg.cardiac_signal`),
    which is also the cardiac channel.

    Deterministic per seed and independent of the block sizes: the cardiac signal of the
    whole run is drawn in :meth:`start_run`, and the EMG noise comes from its own generator,
    which hands out its normal variates in order, so reading a run in blocks of any sizes
    gives exactly what one read of the whole run gives.

    Parameters
    ----------
    subject : the model subject (gains per channel of :data:`emg.CHANNELS`).
    rate_hz : raw rate (Hz).
    channels : the channels in use (names of :data:`emg.CHANNELS`), in slot order.
    cardiac : synthesise the heartbeat (cross-feed and cardiac channel); False: no
        cross-feed and the cardiac column is NaN (no cardiac channel).
    """

    kind = 'model'

    def __init__(self, subject: ModelSubject, rate_hz: float, channels=emg.CHANNELS,
                 cardiac: bool = True):
        super().__init__()
        self.subject = subject
        self.rate_hz = _rate(rate_hz, 'model EMG source')
        self.channels = _channels(channels)
        unknown = [c for c in self.channels if c not in emg.CHANNELS]
        if unknown:
            raise ConfigError(f'model EMG source: channel {unknown[0]!r} is not one the model '
                              f'subject has ({", ".join(emg.CHANNELS)})')
        self.cardiac = bool(cardiac)
        self._cols = np.array([emg.CHANNELS.index(c) for c in self.channels])
        self._gain = np.asarray(subject.emg_gain_v, float)[self._cols]
        self._crossfeed = np.asarray(subject.crossfeed, float)[self._cols]
        self._card: np.ndarray | None = None
        self._rng = np.random.default_rng(0)   # replaced per run in start_run

    def start_run(self, n_samples: int, seed: int) -> None:
        super().start_run(n_samples, seed)
        card_ss, noise_ss = np.random.SeedSequence([self._seed, _MODEL_TAG]).spawn(2)
        self._card = (emg.cardiac_signal(self._n_run, self.rate_hz,
                                         np.random.default_rng(card_ss))
                      if self.cardiac else None)
        self._rng = np.random.default_rng(noise_ss)

    def read(self, n: int, activation=None) -> np.ndarray:
        k = self._take(n)
        if activation is None:
            raise ValueError('model EMG source: read needs the activation (n,)')
        a = np.asarray(activation, float)
        if a.shape != (k,):
            raise ValueError(f'activation must have shape ({k},), got {a.shape}')
        if not np.all(np.isfinite(a)):
            raise ValueError('activation holds a non-finite value')
        lo, hi = self._pos, self._pos + k
        card = None if self._card is None else self._card[lo:hi]
        raw = emg.synthesize_emg(excitation_of(self.subject, a)[:, self._cols], self.rate_hz,
                                 self._rng, gain_v=self._gain,
                                 baseline_v=self.subject.baseline_v, cardiac=card,
                                 crossfeed=self._crossfeed if card is not None else None)
        out = np.full((k, WIDTH), np.nan)
        out[:, :len(self.channels)] = raw
        if card is not None:
            out[:, CARDIAC] = card
        self._pos = hi
        return out

    def info(self) -> dict:
        s = self.subject
        return {**super().info(), 'cardiac': self.cardiac,
                'gain_v': self._gain.tolist(), 'baseline_v': float(s.baseline_v),
                'crossfeed': self._crossfeed.tolist(), 'cocontraction': float(s.cocontraction),
                'drive': np.asarray(s.emg_drive, float)[self._cols].tolist()}


# --------------------------------------------------------------------------------- LSL
def _xpath_literal(key: str, value: str) -> str:
    if "'" in value:
        raise ConfigError(f'LSL stream {key} {value!r}: a quote cannot be matched')
    return f"{key}='{value}'"


#: Channel units an LSL stream may declare (XDF's meta-data convention) and their factor
#: to V: a declared unit that contradicts ``scale_to_v`` is refused at open.
_UNITS_V = {'v': 1.0, 'volts': 1.0, 'volt': 1.0, 'mv': 1e-3, 'millivolts': 1e-3,
            'uv': 1e-6, '\u00b5v': 1e-6, 'microvolts': 1e-6, 'nv': 1e-9, 'nanovolts': 1e-9}


def _channel_desc(info) -> list[dict]:
    """[{label, unit, type}] per channel of an LSL stream's description, [] without one."""
    try:
        cols = [info.get_channel_labels(), info.get_channel_units(), info.get_channel_types()]
    except Exception:   # a malformed description is not worth a failed open
        return []
    if all(c is None for c in cols):
        return []
    n = max(len(c) for c in cols if c is not None)
    cols = [c if c is not None else [None] * n for c in cols]
    return [{'label': a, 'unit': b, 'type': c} for a, b, c in zip(*cols)]


class LslEmgSource(EmgSource):
    """Raw EMG from a Lab Streaming Layer stream (an amplifier's LSL app), via pylsl.

    The stream is resolved by ``name`` (then ``type`` is not used) or else by ``type``, and
    ``source_id`` if given; no match within ``resolve_timeout_s``, or more than one, is a
    ConfigError naming the query. Its channels ``emg_indices`` (default 0..c-1 for c
    configured channels) are the EMG slots in order, channel ``cardiac_index`` (default: the
    one after the EMG channels; -1: none, the cardiac column is NaN) the cardiac channel;
    the stream must have these channels, a regular nominal rate equal to ``rate_hz`` (if
    given) and a numeric format. Values are multiplied by ``scale_to_v`` (1e-6 for a
    stream in uV).

    Each run starts on fresh samples (:meth:`start_run` flushes what the inlet buffered
    before it). :meth:`read` blocks until n samples are there; when none arrives for
    ``timeout_s`` it raises :class:`EmgDropout` (one line: the stream and how long it has
    been silent). The samples' LSL time stamps (the sender's clock) are kept
    (:attr:`timestamps` per block; their first and last per run in :meth:`info`), and the
    clock offset (pylsl ``time_correction``: add it to a stamp to get this machine's
    ``pylsl.local_clock``) is measured at open and at each run's start.

    Parameters
    ----------
    name, type, source_id : the stream's LSL name, content type, source id.
    timeout_s : longest silence of the stream within a run (s).
    channels : names of the EMG channels in use, in slot order (at most 7).
    rate_hz : the raw rate the node expects (Hz); None: the stream's nominal rate.
    emg_indices : stream channel index per EMG channel (0-based).
    cardiac_index : stream channel index of the cardiac lead; None: after the EMG ones;
        -1: no cardiac channel.
    scale_to_v : factor from the stream's unit to V (1.0 for V, 1e-6 for uV).
    resolve_timeout_s : how long to look for the stream at open (s).
    max_buflen_s : how much the inlet buffers while the node does not read (s).
    """

    kind = 'lsl'

    def __init__(self, name: str | None = None, type: str = 'EMG', timeout_s: float = 1.0,
                 *, channels=emg.CHANNELS, rate_hz: float | None = None,
                 source_id: str | None = None, emg_indices=None, cardiac_index=None,
                 scale_to_v: float = 1.0, resolve_timeout_s: float = 2.0,
                 max_buflen_s: int = 30):
        super().__init__()
        self.name = name or None
        self.type = type or None
        self.source_id = source_id or None
        if self.name is None and self.type is None:
            raise ConfigError('LSL EMG source: give the stream name or its type')
        self.channels = _channels(channels)
        if not (math.isfinite(float(timeout_s)) and float(timeout_s) > 0.0):
            raise ConfigError(f'LSL EMG source: timeout_s must be > 0, got {timeout_s!r}')
        if not (math.isfinite(float(resolve_timeout_s)) and float(resolve_timeout_s) > 0.0):
            raise ConfigError(f'LSL EMG source: resolve_timeout_s must be > 0, got '
                              f'{resolve_timeout_s!r}')
        self.timeout_s, self.resolve_timeout_s = float(timeout_s), float(resolve_timeout_s)
        self.scale_to_v = float(scale_to_v)
        if not math.isfinite(self.scale_to_v) or self.scale_to_v == 0.0:
            raise ConfigError(f'LSL EMG source: scale_to_v must be finite and non-zero, got '
                              f'{scale_to_v!r}')
        self.rate_hz = _rate(rate_hz, 'LSL EMG source') if rate_hz is not None else 0.0
        idx = list(range(len(self.channels))) if emg_indices is None else \
            [int(i) for i in emg_indices]
        if len(idx) != len(self.channels) or min(idx) < 0 or len(set(idx)) != len(idx):
            raise ConfigError(f'LSL EMG source: emg_indices {idx} must be {len(self.channels)} '
                              f'distinct channel indices >= 0, one per channel')
        card = len(idx) if cardiac_index is None else int(cardiac_index)
        if card < -1 or card in idx:
            raise ConfigError(f'LSL EMG source: cardiac_index {card} must be -1 (none) or a '
                              f'channel index >= 0 not among emg_indices {idx}')
        self.emg_indices, self.cardiac_index = tuple(idx), card
        self.max_buflen_s = int(max_buflen_s)
        self._inlet: Any = None               # the pylsl.StreamInlet while open
        self._ts_first: float | None = None   # LSL stamps of the run's first, last sample
        self._ts_last: float | None = None
        self._max_gap = 0.0
        self._stream: dict = {}
        self._clock: dict = {}
        self._run_clock: dict = {}
        self._last_arrival = 0.0

    def _query(self) -> str:
        terms = ([_xpath_literal('name', self.name)] if self.name
                 else [_xpath_literal('type', self.type or '')])
        if self.source_id:
            terms.append(_xpath_literal('source_id', self.source_id))
        return ' and '.join(terms)

    def _label(self) -> str:
        s = self._stream
        return (f"'{s.get('name')}' (source_id '{s.get('source_id')}', {s.get('hostname')})"
                if s else self._query())

    def open(self) -> None:
        import pylsl
        query = self._query()
        found = pylsl.resolve_bypred(query, 1, self.resolve_timeout_s)
        if not found:
            raise ConfigError(f'LSL stream {query} not found within '
                              f'{self.resolve_timeout_s:g} s (is the amplifier streaming on '
                              f'this network?)')
        more = pylsl.resolve_bypred(query, 2, _UNIQUE_WAIT_S)
        if len({s.uid() for s in found + more}) > 1:
            ids = sorted({f'{s.name()}/{s.source_id()}@{s.hostname()}' for s in found + more})
            raise ConfigError(f'LSL stream {query} is ambiguous: {len(ids)} streams match '
                              f'({", ".join(ids[:4])}); give its name and source_id')
        si = found[0]
        name = si.name()
        numeric = {pylsl.cf_float32, pylsl.cf_double64, pylsl.cf_int32, pylsl.cf_int16,
                   pylsl.cf_int8, pylsl.cf_int64}
        if si.channel_format() not in numeric:
            raise ConfigError(f"LSL stream '{name}': channel format {si.channel_format()} is "
                              'not numeric')
        need = max(self.emg_indices + (self.cardiac_index,)) + 1
        if si.channel_count() < need:
            raise ConfigError(
                f"LSL stream '{name}' has {si.channel_count()} channels; the configuration "
                f'needs {need} (EMG at {list(self.emg_indices)}, cardiac at '
                f'{self.cardiac_index if self.cardiac_index >= 0 else "none"})')
        nominal = si.nominal_srate()
        if nominal <= 0.0:
            raise ConfigError(f"LSL stream '{name}' has no regular rate (nominal rate "
                              f'{nominal:g}); the EMG needs one')
        if self.rate_hz and abs(nominal - self.rate_hz) > 1e-9 * self.rate_hz:
            raise ConfigError(f"LSL stream '{name}' streams at {nominal:g} Hz, the raw rate "
                              f'is {self.rate_hz:g} Hz')
        self.rate_hz = float(nominal)
        try:
            inlet = pylsl.StreamInlet(si, max_buflen=self.max_buflen_s, recover=True)
            inlet.open_stream(self.resolve_timeout_s)
            full = inlet.info(self.resolve_timeout_s)
            offset = inlet.time_correction(self.resolve_timeout_s)
        except (pylsl.util.TimeoutError, pylsl.util.LostError, RuntimeError) as exc:
            raise ConfigError(f"LSL stream '{name}' resolved but does not answer: "
                              f'{type(exc).__name__}: {exc}'.splitlines()[0])
        self._inlet = inlet
        self._dtype = np.dtype(inlet.np_dtype)
        self._count = si.channel_count()
        self._stream = {'name': name, 'type': si.type(), 'source_id': si.source_id(),
                        'uid': si.uid(), 'hostname': si.hostname(),
                        'session_id': si.session_id(), 'nominal_srate_hz': nominal,
                        'channel_count': self._count,
                        'channel_format': str(self._dtype),
                        'created_at': si.created_at(), 'version': si.version(),
                        'channel_desc': _channel_desc(full)}
        self._check_units(name)
        self._clock = self._clock_pair(offset)
        super().open()

    def _check_units(self, name: str) -> None:
        """A unit the stream declares for a channel in use must agree with scale_to_v."""
        desc = self._stream['channel_desc']
        used = self.emg_indices + ((self.cardiac_index,) if self.cardiac_index >= 0 else ())
        for i in used:
            unit = (desc[i].get('unit') or '') if i < len(desc) else ''
            factor = _UNITS_V.get(unit.strip().lower())
            if factor is not None and abs(factor / self.scale_to_v - 1.0) > 1e-9:
                raise ConfigError(f"LSL stream '{name}': channel {i} is in {unit}, "
                                  f'scale_to_v is {self.scale_to_v:g} (should be {factor:g})')

    @staticmethod
    def _clock_pair(offset: float) -> dict:
        """The offset with this machine's clocks read at the same moment (s): the LSL
        clock (``pylsl.local_clock``), ``time.monotonic`` and Unix time."""
        import pylsl
        return {'time_correction_s': float(offset), 'local_clock_s': pylsl.local_clock(),
                'monotonic_s': time.monotonic(), 'unix_s': time.time()}

    def start_run(self, n_samples: int, seed: int) -> None:
        import pylsl
        super().start_run(n_samples, seed)
        dropped = self._inlet.flush()
        try:
            offset = self._inlet.time_correction(self.timeout_s)
        except (pylsl.util.TimeoutError, pylsl.util.LostError) as exc:
            raise EmgDropout(f'LSL stream {self._label()}: no clock answer within '
                             f'{self.timeout_s:g} s at the start of run {self._run} '
                             f'({type(exc).__name__})')
        self._run_clock = {**self._clock_pair(offset), 'flushed_samples': int(dropped)}
        self._ts_first = self._ts_last = None
        self._max_gap = 0.0
        self._last_arrival = time.monotonic()

    def read(self, n: int, activation=None) -> np.ndarray:
        import pylsl
        k = self._take(n)
        buf = np.empty((k, self._count), self._dtype)
        ts = np.empty(k)
        have = 0
        # the stream is silent from its last sample on, but not before this read started
        since = max(self._last_arrival, time.monotonic())
        while have < k:
            wait = since + self.timeout_s - time.monotonic()
            if wait <= 0.0:
                raise EmgDropout(f'LSL stream {self._label()}: silent for '
                                 f'{time.monotonic() - since:.2f} s (run {self._run}, sample '
                                 f'{self._pos + have} of {self._n_run})')
            try:
                _, got = self._inlet.pull_chunk(wait, k - have, buf[have:], 1, True)
            except pylsl.util.LostError:
                raise EmgDropout(f'LSL stream {self._label()}: lost (run {self._run}, sample '
                                 f'{self._pos + have} of {self._n_run})')
            m = len(got)
            if m:
                ts[have:have + m] = got
                have += m
                since = self._last_arrival = time.monotonic()
        out = np.full((k, WIDTH), np.nan)
        c = len(self.channels)
        out[:, :c] = buf[:, list(self.emg_indices)] * self.scale_to_v
        if self.cardiac_index >= 0:
            out[:, CARDIAC] = buf[:, self.cardiac_index] * self.scale_to_v
        if k:
            prev = self._ts_last if self._ts_last is not None else ts[0]
            self._max_gap = max(self._max_gap, float(np.max(np.diff(ts, prepend=prev))))
            if self._ts_first is None:
                self._ts_first = float(ts[0])
            self._ts_last = float(ts[-1])
        self.timestamps = ts
        self._pos += k
        return out

    def info(self) -> dict:
        out = {**super().info(), 'stream': dict(self._stream),
               'emg_indices': list(self.emg_indices),
               'cardiac_index': self.cardiac_index if self.cardiac_index >= 0 else None,
               'scale_to_v': self.scale_to_v, 'timeout_s': self.timeout_s,
               'clock_at_open': dict(self._clock)}
        if self._run:
            first, last, n = self._ts_first, self._ts_last, self._pos
            run = {**self._run_clock, 'first_timestamp_s': first, 'last_timestamp_s': last,
                   'max_stamp_gap_s': self._max_gap,
                   'effective_rate_hz': ((n - 1) / (last - first)
                                         if n > 1 and first is not None
                                         and last is not None and last > first else None)}
            if self._inlet is not None:
                try:   # after the first estimate, time_correction answers at once
                    run['time_correction_now_s'] = float(self._inlet.time_correction(0.1))
                except Exception:
                    run['time_correction_now_s'] = None
            out['run_clock'] = run
        return out

    def close(self) -> None:
        if self._inlet is not None:
            try:
                self._inlet.close_stream()
            finally:
                self._inlet = None   # the inlet is destroyed before any outlet of ours
        super().close()


# --------------------------------------------------------------------------------- bag
class BagEmgSource(EmgSource):
    """Replay of the raw EMG recorded in bags, in order, run by run.

    ``bag`` is one run's bag or an experiment directory (its runs in name order, as
    :func:`nms_nodes.bag.find_bags` gives them); the k-th :meth:`start_run` replays the
    k-th run's ``topic``. The records must be ``nms/emg_raw/1`` at ticks 0, 1, ..., N-1
    (the raw rate follows from their ``t`` = tick / rate). The EMG channels are named by
    ``channels``, else by the recording's manifest (the emg_acquisition node's ``channels``
    parameter), else ``emg1``... for the slots that hold values. Replay ignores the seed
    and the activation; reading past the N recorded samples raises :class:`EmgDropout`.

    Parameters
    ----------
    bag : a run's bag directory or an experiment directory.
    topic : the raw EMG topic.
    channels : names of the recorded channels (their number must match the slots used).
    rate_hz : the raw rate the node expects (Hz); None: the recording's.
    """

    kind = 'bag'

    def __init__(self, bag, topic: str = '/nms/emg/raw', channels=None,
                 rate_hz: float | None = None):
        super().__init__()
        self.bag, self.topic = Path(bag), str(topic)
        self._want_channels = None if channels is None else _channels(channels)
        self.rate_hz = _rate(rate_hz, 'bag EMG source') if rate_hz is not None else 0.0
        self._runs: list[Path] = []
        self._recs = np.zeros((0, WIDTH))     # the replayed run's EMG columns
        self._run_bag: Path | None = None

    def _load(self, run: Path, error=ConfigError) -> np.ndarray:
        """The (N, 8) EMG columns of one run's records, checked (error: its class)."""
        from nms_nodes.bag import read_records
        try:
            recs = read_records(run, [self.topic]).get(self.topic)
        except BagError as exc:
            raise error(str(exc))
        if recs is None or not len(recs):
            raise error(f'{run}: no {self.topic} records in this bag')
        if recs.shape[1] != EMG_RAW.size:
            raise error(f'{run}: {self.topic}: records of {recs.shape[1]} values, raw EMG '
                        f'({EMG_RAW.label}) has {EMG_RAW.size}')
        ticks = recs[:, 0]
        bad = np.flatnonzero(ticks != np.arange(len(recs)))
        if bad.size:
            raise error(f'{run}: {self.topic}: tick {ticks[bad[0]]:.0f} where {bad[0]} '
                        'belongs (records missing or repeated)')
        rate = self._rate_of(run, recs, error)
        if self.rate_hz and abs(rate - self.rate_hz) > 1e-6 * self.rate_hz:
            raise error(f'{run}: {self.topic} was recorded at {rate:g} Hz, the raw rate is '
                        f'{self.rate_hz:g} Hz')
        self.rate_hz = self.rate_hz or rate
        used = [i for i in range(EMG_SLOTS) if not np.all(np.isnan(recs[:, 2 + i]))]
        if used != list(range(len(used))) or not used:
            raise error(f'{run}: {self.topic}: EMG slots {[u + 1 for u in used]} hold values; '
                        'a recording fills slots 1..c')
        want = self.channels or self._want_channels
        if want and len(want) != len(used):
            raise error(f'{run}: {self.topic}: {len(used)} EMG channels recorded, '
                        f'{len(want)} configured ({", ".join(want)})')
        if not self.channels:
            self.channels = want or self._named(run, len(used))
        return np.ascontiguousarray(recs[:, 2:2 + WIDTH])

    def _rate_of(self, run, recs, error) -> float:
        if len(recs) < 2 or recs[-1, 1] <= 0.0:
            raise error(f'{run}: {self.topic}: too few records to know the raw rate')
        rate = recs[-1, 0] / recs[-1, 1]
        if not np.allclose(recs[:, 1] * rate, recs[:, 0], rtol=0.0, atol=1e-6):
            raise error(f'{run}: {self.topic}: t is not tick / rate')
        return float(round(rate, 6))

    @staticmethod
    def _named(run: Path, c: int) -> tuple[str, ...]:
        from nms_nodes.bag import manifest
        try:
            m: Any = manifest(run)
            names = m['config']['node_parameters']['emg_acquisition']['channels']
            names = _channels(names)
            if len(names) == c:
                return names
        except Exception:  # no manifest or another layout: the slots name themselves
            pass
        return tuple(f'emg{i + 1}' for i in range(c))

    def open(self) -> None:
        from nms_nodes.bag import find_bags
        if not self.bag.exists():
            raise ConfigError(f'{self.bag}: no such bag or experiment directory')
        try:
            self._runs = find_bags([self.bag])
        except BagError as exc:
            raise ConfigError(str(exc))
        self.channels = ()
        self._recs = self._load(self._runs[0])   # topic, layout, rate and channels
        self._run_bag = self._runs[0]
        self._loaded = 1
        super().open()

    def start_run(self, n_samples: int, seed: int) -> None:
        super().start_run(n_samples, seed)
        if self._run > len(self._runs):
            raise EmgDropout(f'{self.bag}: {len(self._runs)} run(s) recorded; run '
                             f'{self._run} has no EMG to replay')
        if self._loaded != self._run:
            self._run_bag = self._runs[self._run - 1]
            self._recs = self._load(self._run_bag, ConfigError)
            self._loaded = self._run

    def read(self, n: int, activation=None) -> np.ndarray:
        k = self._take(n)
        end = self._pos + k
        if end > len(self._recs):
            raise EmgDropout(f'bag {self._run_bag}: {self.topic} ends at sample '
                             f'{len(self._recs)} (the run reads up to {end})')
        out = self._recs[self._pos:end].copy()
        self._pos = end
        return out

    def info(self) -> dict:
        return {**super().info(), 'bag': str(self.bag), 'topic': self.topic,
                'runs_recorded': len(self._runs),
                'replayed': None if self._run_bag is None else str(self._run_bag),
                'samples_recorded': len(self._recs) if self._run_bag is not None else None}

    def close(self) -> None:
        self._recs = np.zeros((0, WIDTH))
        super().close()


# ----------------------------------------------------------------------------- factory
_CLASSES = {'model': ModelEmgSource, 'lsl': LslEmgSource, 'bag': BagEmgSource}


def make_source(kind: str, **params) -> EmgSource:
    """The EMG source of ``kind`` ('model', 'lsl' or 'bag') made with ``params`` (the
    class's arguments); an unknown kind or parameter is a ConfigError (one line)."""
    cls = _CLASSES.get(kind)
    if cls is None:
        raise ConfigError(f'emg source {kind!r}: not one of {", ".join(KINDS)}')
    try:
        inspect.signature(cls).bind(**params)
    except TypeError as exc:
        raise ConfigError(f'emg source {kind!r}: {exc}')
    return cls(**params)
