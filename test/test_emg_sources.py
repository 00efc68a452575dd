"""The emg_acquisition node's EMG sources (nms_nodes/emg_sources.py): the model subject's
synthesis against its closed-form statistics and block-size independence, the LSL inlet
against a real LSL outlet on this machine, and the replay of a bag written here."""

from __future__ import annotations

import json
import threading
import time
import uuid

import numpy as np
import pylsl
import pytest

from nms_msgs_py.cdr import MultiArrayEncoder
from nms_msgs_py.contract import EMG_RAW
from nms_nodes import emg_sources as S
from nms_nodes.errors import ConfigError, ExperimentError
from nms_nodes.science import emg
from nms_nodes.science import params as P
from nms_nodes.science import perturbation as pt

RATE = 1000.0
SUBJECT = pt.ModelSubject(P.ArmParams(**P.HARDWARE[1]))


def one_line(exc) -> str:
    msg = str(exc.value)
    assert msg and '\n' not in msg, msg
    return msg


# ------------------------------------------------------------------------------- model
def model(**kw):
    src = S.make_source('model', subject=SUBJECT, rate_hz=RATE, **kw)
    src.open()
    return src


def activation(n, seed=5):
    """A signed activation that crosses zero (both drives) with a non-trivial shape."""
    t = np.arange(n) / RATE
    noise = np.random.default_rng(seed).standard_normal(n)
    return 0.3 * np.sin(2 * np.pi * 0.7 * t) + 0.05 * noise


def test_model_blocks_of_any_sizes_give_the_whole_run():
    n = 3000
    a = activation(n)
    src = model()
    src.start_run(n, seed=11)
    whole = src.read(n, a)
    rng = np.random.default_rng(0)
    for _ in range(3):
        src.start_run(n, seed=11)
        cuts = np.sort(rng.choice(np.arange(1, n), size=40, replace=False))
        edges = np.concatenate([[0], cuts, [n]])
        parts = [src.read(int(b - e), a[e:b]) for e, b in zip(edges[:-1], edges[1:])]
        parts.insert(5, src.read(0, a[:0]))          # an empty block changes nothing
        assert np.array_equal(np.concatenate(parts), whole, equal_nan=True)
    src.start_run(n, seed=12)
    assert not np.allclose(src.read(n, a)[:, :7], whole[:, :7])  # the seed matters
    other = model()                                   # so does nothing else
    other.start_run(n, seed=11)
    assert np.array_equal(other.read(n, a), whole, equal_nan=True)


def test_model_cardiac_channel_and_crossfeed():
    n = 20000
    src = model()
    src.start_run(n, seed=3)
    x = src.read(n, np.zeros(n))
    card = x[:, S.CARDIAC]
    # the cardiac channel is the module's ECG: R peaks of CARDIAC_V at 70/min
    peaks = emg.r_peaks(card, RATE)
    assert np.max(card) == pytest.approx(emg.CARDIAC_V, rel=0.02)
    assert len(peaks) == pytest.approx(n / RATE * emg.HEART_BPM / 60, abs=2)
    # what is left after the cross-feed is the resting EMG: sd baseline + gain * cocontraction
    rest = x[:, :7] - card[:, None] * np.asarray(SUBJECT.crossfeed)
    sd = SUBJECT.baseline_v + np.asarray(SUBJECT.emg_gain_v) * SUBJECT.cocontraction
    assert np.allclose(rest.std(axis=0) / sd, 1.0, atol=4 / np.sqrt(2 * n))
    # the heartbeat is in the channels with a cross-feed, in proportion
    fed = np.asarray(SUBJECT.crossfeed) > 0
    gain = (x[:, :7] * card[:, None]).sum(axis=0) / (card @ card)
    assert np.allclose(gain[fed], np.asarray(SUBJECT.crossfeed)[fed], rtol=0.1)


def test_model_channel_subset_in_slot_order_others_nan():
    n = 40000
    chans = ('infraspinatus', 'pectoralis_major_sternal')
    src = model(channels=chans, cardiac=False)
    assert src.channels == chans
    src.start_run(n, seed=1)
    a = np.full(n, -0.4)           # lateral: the infraspinatus is driven, the pectoralis not
    x = src.read(n, a)
    assert np.all(np.isnan(x[:, 2:]))                 # unused slots and no cardiac channel
    exc = pt.excitation_of(SUBJECT, a[:1])[0]
    cols = [emg.CHANNELS.index(c) for c in chans]
    sd = SUBJECT.baseline_v + np.asarray(SUBJECT.emg_gain_v)[cols] * exc[cols]
    assert np.allclose(x[:, :2].std(axis=0) / sd, 1.0, atol=4 / np.sqrt(2 * n))
    assert x[:, 0].std() > 5 * x[:, 1].std()
    assert src.info()['gain_v'] == list(np.asarray(SUBJECT.emg_gain_v)[cols])


def test_model_refuses_what_it_cannot_do():
    with pytest.raises(ConfigError) as e:
        model(channels=('pectoralis_major_sternal', 'gluteus_maximus'))
    assert 'gluteus_maximus' in one_line(e)
    with pytest.raises(ConfigError):
        model(channels=emg.CHANNELS + ('x',))        # 8 channels: 7 slots
    src = model()
    with pytest.raises(RuntimeError):
        src.read(2, np.zeros(2))                       # before start_run
    src.start_run(10, seed=0)
    with pytest.raises(ValueError):
        src.read(2)                                    # no activation
    with pytest.raises(ValueError):
        src.read(11, np.zeros(11))                     # past the run
    with pytest.raises(ConfigError) as e:
        S.make_source('amplifier')
    assert 'model, lsl, bag' in one_line(e)
    with pytest.raises(ConfigError) as e:
        S.make_source('model', subject=SUBJECT, rate_hz=RATE, gain=2)
    assert 'gain' in one_line(e)


# --------------------------------------------------------------------------------- LSL
CH = 4   # 3 EMG channels + the cardiac lead, in uV


class Outlet:
    """A real LSL outlet in a thread: sample i carries i * 10 + j (uV) on channel j, at
    ``rate`` Hz, pushed every ~5 ms and stamped as an amplifier with its own clock stamps
    it, ``t0 + i / rate`` on the LSL clock; stops after ``stop_after`` samples (None: when
    closed)."""

    def __init__(self, rate=1000.0, channels=CH, unit='microvolts', stype=None,
                 stop_after=None, name=None):
        self.name = name or f'nms-test-{uuid.uuid4().hex[:8]}'
        self.type = stype or f'EMG-{uuid.uuid4().hex[:8]}'
        info = pylsl.StreamInfo(self.name, self.type, channels, rate, 'float32',
                                f'src-{self.name}')
        info.set_channel_labels([f'c{j}' for j in range(channels)])
        info.set_channel_units([unit] * channels)
        self.outlet = pylsl.StreamOutlet(info, chunk_size=10)
        self.uid = self.outlet.get_info().uid()
        self.rate, self.channels, self.stop_after = rate, channels, stop_after
        self.sent = 0
        self.last_push = None      # time.monotonic() of the last chunk pushed
        self.done = threading.Event()
        self._stop = threading.Event()
        self.t0 = pylsl.local_clock()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        t0 = self.t0
        while not self._stop.is_set():
            due = int((pylsl.local_clock() - t0) * self.rate)
            if self.stop_after is not None:
                due = min(due, self.stop_after)
            if due > self.sent:
                i = np.arange(self.sent, due)
                chunk = (i[:, None] * 10 + np.arange(self.channels)).astype(np.float32)
                self.outlet.push_chunk(chunk, t0 + (due - 1) / self.rate)
                self.sent = due
                self.last_push = time.monotonic()
            if self.stop_after is not None and self.sent >= self.stop_after:
                self.done.set()
            self._stop.wait(0.005)

    def close(self):
        self._stop.set()
        self.thread.join(5.0)


@pytest.fixture
def outlets():
    made = []

    def make(**kw):
        made.append(Outlet(**kw))
        return made[-1]
    yield make
    for o in made:
        o.close()
    for o in made:
        if hasattr(o, 'outlet'):
            del o.outlet


def lsl(out, **kw):
    kw.setdefault('channels', ('a', 'b', 'c'))
    kw.setdefault('scale_to_v', 1e-6)
    kw.setdefault('resolve_timeout_s', 3.0)
    return S.make_source('lsl', name=out.name, **kw)


def test_lsl_values_arrive_intact_and_in_order(outlets):
    out = outlets()
    src = lsl(out, timeout_s=1.0, rate_hz=1000.0)
    src.open()
    try:
        assert src.rate_hz == 1000.0
        src.start_run(600, seed=0)
        blocks, stamps = [], []
        for _ in range(300):                           # the node's 2 raw samples per tick
            blocks.append(src.read(2))
            stamps.append(src.timestamps)
        x = np.concatenate(blocks)
        ts = np.concatenate(stamps)
        info = src.info()
    finally:
        src.close()
    i = np.round(x[:, 0] / 1e-5).astype(int)           # sample index sent
    assert np.array_equal(np.diff(i), np.ones(599, int))  # none lost, none reordered
    sent = i[:, None] * 10 + np.array([0, 1, 2, 3])
    assert np.allclose(x[:, :3] / 1e-6, sent[:, :3], rtol=0, atol=1e-3)  # scaled to V
    assert np.allclose(x[:, S.CARDIAC] / 1e-6, sent[:, 3], rtol=0, atol=1e-3)
    assert np.all(np.isnan(x[:, 3:7]))
    assert np.allclose(ts, out.t0 + i / out.rate, rtol=0, atol=1e-6)  # stamps kept
    st = info['stream']
    assert (st['name'], st['type'], st['uid']) == (out.name, out.type, out.uid)
    assert st['source_id'] == f'src-{out.name}' and st['nominal_srate_hz'] == 1000.0
    assert [c['label'] for c in st['channel_desc']] == ['c0', 'c1', 'c2', 'c3']
    assert info['samples_read'] == 600
    run = info['run_clock']
    assert run['first_timestamp_s'] == ts[0] and run['last_timestamp_s'] == ts[-1]
    assert run['effective_rate_hz'] == pytest.approx(1000.0, rel=1e-6)
    assert run['max_stamp_gap_s'] == pytest.approx(1e-3, rel=1e-6)


def test_lsl_clock_offset_recorded_at_open_and_per_run(outlets):
    out = outlets()
    src = lsl(out)
    src.open()
    try:
        opened = src.info()['clock_at_open']
        for run in (1, 2):
            src.start_run(50, seed=run)
            src.read(50)
            info = src.info()
            assert info['run'] == run
            rc = info['run_clock']
            # outlet and inlet share this machine's clock: the offset is ~0 (< 5 ms)
            assert abs(rc['time_correction_s']) < 5e-3
            assert rc['unix_s'] > opened['unix_s']
            # a stamp plus the offset is this machine's LSL clock when it was sent
            assert rc['first_timestamp_s'] + rc['time_correction_s'] <= pylsl.local_clock()
    finally:
        src.close()
    assert abs(opened['time_correction_s']) < 5e-3
    assert set(opened) >= {'local_clock_s', 'monotonic_s', 'unix_s'}
    json.dumps(info)                                    # the manifest can hold it


def test_lsl_stream_stopped_mid_run_raises_dropout_within_timeout(outlets):
    out = outlets(stop_after=None)
    src = lsl(out, timeout_s=0.3)
    src.open()
    try:
        src.start_run(100000, seed=0)
        last = src.read(20)[-1, 0]
        out.stop_after = out.sent + 100               # the amplifier stops
        with pytest.raises(S.EmgDropout) as e:
            while True:
                last = src.read(2)[-1, 0]
        raised = time.monotonic()
    finally:
        src.close()
    assert out.done.is_set()
    silent = raised - out.last_push
    assert 0.25 <= silent <= 0.3 + 0.5, silent
    msg = one_line(e)
    assert out.name in msg and 'silent for' in msg
    assert isinstance(e.value, ExperimentError) and e.value.exit_code == 1
    # every sample sent was read first (a block of 2 may have lost its half)
    assert round(last / 1e-5) >= out.stop_after - 2


def test_lsl_outlet_gone_mid_run_raises_dropout(outlets):
    out = outlets()
    src = lsl(out, timeout_s=0.3)
    src.open()
    try:
        src.start_run(100000, seed=0)
        src.read(20)
        out.close()
        gone = time.monotonic()
        del out.outlet                                 # the amplifier's LSL app quits
        with pytest.raises(S.EmgDropout) as e:
            while True:
                src.read(2)
        assert time.monotonic() - gone <= 0.3 + 0.5
    finally:
        src.close()
    assert out.name in one_line(e)


def test_lsl_missing_stream_is_one_line_config_error():
    name = f'nms-absent-{uuid.uuid4().hex[:8]}'
    src = S.make_source('lsl', name=name, resolve_timeout_s=0.3)
    t0 = time.monotonic()
    with pytest.raises(ConfigError) as e:
        src.open()
    assert time.monotonic() - t0 < 2.0
    assert name in one_line(e) and 'not found' in one_line(e)


def test_lsl_stream_that_does_not_fit_is_refused(outlets):
    out = outlets(channels=3)
    with pytest.raises(ConfigError) as e:
        lsl(out).open()                                # 3 EMG + cardiac need 4
    assert 'has 3 channels' in one_line(e) and 'needs 4' in one_line(e)
    ok = lsl(out, cardiac_index=-1)                    # no cardiac lead: fits
    ok.open()
    ok.close()
    with pytest.raises(ConfigError) as e:
        lsl(out, cardiac_index=-1, rate_hz=2000.0).open()
    assert '1000 Hz' in one_line(e) and '2000 Hz' in one_line(e)
    with pytest.raises(ConfigError) as e:
        lsl(out, cardiac_index=-1, scale_to_v=1.0).open()  # it says microvolts
    assert 'microvolts' in one_line(e) and '1e-06' in one_line(e)
    twin = outlets(channels=3, stype=out.type)
    with pytest.raises(ConfigError) as e:
        S.make_source('lsl', type=out.type, channels=('a', 'b'), resolve_timeout_s=3.0,
                      scale_to_v=1e-6).open()
    assert 'ambiguous' in one_line(e)
    one = S.make_source('lsl', type=out.type, source_id=f'src-{twin.name}',
                        channels=('a', 'b'), scale_to_v=1e-6, resolve_timeout_s=3.0)
    one.open()                                         # the source id picks one
    assert one.info()['stream']['name'] == twin.name
    one.close()


# --------------------------------------------------------------------------------- bag
def write_bag(path, n, *, rate=RATE, channels=3, block=4, topic='/nms/emg/raw',
              names=None, seed=0):
    """A run bag as the recorder writes it: raw EMG records in blocks (rosbags Writer,
    MCAP), with a manifest naming the node's channels; returns the (n, 8) EMG columns."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import get_typestore, Stores
    rng = np.random.default_rng(seed)
    recs = np.full((n, EMG_RAW.size), np.nan)
    recs[:, 0] = np.arange(n)
    recs[:, 1] = np.arange(n) / rate
    recs[:, 2:2 + channels] = 50e-6 * rng.standard_normal((n, channels))
    recs[:, -1] = 1e-3 * rng.standard_normal(n)
    enc = MultiArrayEncoder(EMG_RAW.label, EMG_RAW.size)
    ts = get_typestore(Stores.ROS2_JAZZY)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection(topic, 'std_msgs/msg/Float64MultiArray', typestore=ts)
        for i in range(0, n, block):
            w.write(conn, 1_000_000 * (i + 1), enc(recs[i:i + block]))
    if names is not None:
        (path / 'manifest.json').write_text(json.dumps(
            {'run_id': uuid.uuid4().hex,
             'config': {'node_parameters': {'emg_acquisition': {'channels': list(names)}}}}))
    return recs[:, 2:]


def test_bag_replays_runs_in_order(tmp_path):
    names = ('deltoid_posterior', 'infraspinatus', 'biceps_brachii')
    want = [write_bag(tmp_path / f'run{r:02d}', 1000 + 10 * r, names=names, seed=r)
            for r in (1, 2)]
    src = S.make_source('bag', bag=tmp_path, rate_hz=RATE)
    src.open()
    assert src.channels == names and src.rate_hz == RATE
    for r, w in enumerate(want, 1):
        src.start_run(len(w), seed=99)
        parts = [src.read(k) for k in (1, 2, 500, 0, len(w) - 503)]
        assert np.array_equal(np.concatenate(parts), w, equal_nan=True)
        assert src.info()['replayed'] == str(tmp_path / f'run{r:02d}')
    with pytest.raises(S.EmgDropout) as e:
        src.start_run(10, seed=0)                      # a third run was never recorded
    assert '2 run(s) recorded' in one_line(e)
    src.close()


def test_bag_ends_is_dropout_missing_is_config_error(tmp_path):
    w = write_bag(tmp_path / 'run', 300)
    src = S.make_source('bag', bag=tmp_path / 'run')
    src.open()
    assert src.channels == ('emg1', 'emg2', 'emg3') and src.rate_hz == RATE
    src.start_run(400, seed=0)
    assert np.array_equal(src.read(298), w[:298], equal_nan=True)
    with pytest.raises(S.EmgDropout) as e:
        src.read(4)
    assert 'ends at sample 300' in one_line(e) and str(tmp_path / 'run') in one_line(e)
    with pytest.raises(ConfigError) as e:
        S.make_source('bag', bag=tmp_path / 'nope').open()
    assert 'nope' in one_line(e)
    with pytest.raises(ConfigError) as e:
        S.make_source('bag', bag=tmp_path / 'run', topic='/nms/emg/other').open()
    assert '/nms/emg/other' in one_line(e)
    with pytest.raises(ConfigError) as e:
        S.make_source('bag', bag=tmp_path / 'run', rate_hz=2000.0).open()
    assert '1000 Hz' in one_line(e)
    with pytest.raises(ConfigError) as e:
        S.make_source('bag', bag=tmp_path / 'run', channels=('a', 'b')).open()
    assert '3 EMG channels recorded' in one_line(e)
