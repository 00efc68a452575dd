"""Property-based tests (hypothesis): whatever the input, the config loader, the bag reader
and the converters either work or fail with their own one-line error -- never a traceback."""

from pathlib import Path
import tempfile

from hypothesis import given, HealthCheck, settings, strategies as st
import numpy as np
import pytest
import yaml

from nms_msgs_py import ARM_STATE, from_data, LAYOUTS, to_data
from nms_msgs_py.cdr import CdrError, multiarray_data
from nms_nodes import bag as B
from nms_nodes import config as C
from nms_nodes.science import params as P

KEYS = list(P.SUBJECT_KEYS) + list(P.REMNANT_KEYS)
scalars = st.one_of(st.none(), st.booleans(), st.integers(-10 ** 6, 10 ** 6),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8))
values = st.one_of(scalars, st.lists(scalars, max_size=3),
                   st.dictionaries(st.text(max_size=5), scalars, max_size=3))
SETTINGS = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


def _write(tmp: Path, text: str) -> Path:
    path = tmp / 'subject.yaml'
    path.write_text(text)
    return path


def _one_line(exc):
    msg = str(exc)
    assert msg and '\n' not in msg, msg
    return msg


@SETTINGS
@given(st.dictionaries(st.sampled_from(KEYS + ['bogus', 'hardware']), values, max_size=25))
def test_subject_loader_never_crashes(mapping):
    with tempfile.TemporaryDirectory() as d:
        path = _write(Path(d), yaml.safe_dump(mapping))
        try:
            subj, vals, _ = C.load_subject(str(path), 1)
        except C.ConfigError as exc:
            _one_line(exc)
        else:  # accepted: then it is complete, in range and usable
            assert set(P.SUBJECT_KEYS) <= set(vals)
            assert subj.arm.I_a >= P.SUBJECT_KEYS['I_a'][0]


@SETTINGS
@given(st.text(max_size=200))
def test_subject_loader_on_arbitrary_text(text):
    with tempfile.TemporaryDirectory() as d:
        with pytest.raises(C.ConfigError) as info:
            C.load_subject(str(_write(Path(d), text)), 1)
        _one_line(info.value)


@SETTINGS
@given(st.lists(st.tuples(st.sampled_from(list(C.EXPERIMENT_KEYS) + ['x', 'nodes.arm_plant.I_a',
                                                                      'nodes.foo.bar']),
                          values), max_size=6))
def test_experiment_overrides_never_crash(pairs):
    try:
        exp = C.load_experiment(None, pairs)
    except C.ConfigError as exc:
        _one_line(exc)
    else:
        assert exp.n_ticks > 0 and 1 <= exp.values['stick'] <= 3


@SETTINGS
@given(st.sampled_from(sorted(LAYOUTS)), st.data())
def test_converters_round_trip(label, data):
    lay = LAYOUTS[label]
    rec = np.array(data.draw(st.lists(st.floats(allow_nan=False), min_size=lay.size,
                                      max_size=lay.size)))
    np.testing.assert_array_equal(from_data(lay, to_data(rec)), rec)


@SETTINGS
@given(st.lists(st.floats(allow_nan=False), max_size=30))
def test_converter_rejects_wrong_size(values_):
    if len(values_) == ARM_STATE.size:
        return
    with pytest.raises(ValueError, match='expected'):
        from_data(ARM_STATE, to_data(np.array(values_, dtype=float)))


@SETTINGS
@given(st.binary(max_size=300))
def test_cdr_reader_on_arbitrary_bytes(raw):
    try:
        label, data = multiarray_data(raw)
    except CdrError:
        return
    assert isinstance(label, str) and data.dtype == np.float64


@SETTINGS
@given(st.binary(max_size=400), st.text(max_size=200))
def test_bag_reader_on_corrupt_bags(mcap_bytes, metadata):
    with tempfile.TemporaryDirectory() as d:
        bag = Path(d) / 'bag'
        bag.mkdir()
        (bag / 'metadata.yaml').write_text(metadata)
        (bag / 'bag.mcap').write_bytes(b'\x89MCAP0\r\n' + mcap_bytes)
        for fn in (B.read_records, B.info, B.signals):
            with pytest.raises(B.BagError) as info:
                fn(bag)
            _one_line(info.value)


def _write_bag(bag: Path, messages, storage: str, compression: str):
    """A bag of raw Float64MultiArray messages [(topic, raw)] written by rosbags."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
    from rosbags.typesys import get_typestore, Stores
    w = Writer(bag, version=9, storage_plugin=getattr(StoragePlugin, storage))
    if compression != 'none':
        w.set_compression(getattr(CompressionMode, compression), CompressionFormat.ZSTD)
    ts = get_typestore(Stores.ROS2_JAZZY)
    with w:
        conns = {}
        for i, (topic, raw) in enumerate(messages):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, B.MULTIARRAY, typestore=ts)
            w.write(conns[topic], 1000 + i, raw)


def _chunk_compressed(bag: Path):
    """Rewrite the bag's MCAP file with zstd-compressed chunks (as other recorders do)."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer
    file = next(bag.glob('*.mcap'))
    with open(file, 'rb') as f:
        r = make_reader(f)
        summary = r.get_summary()
        msgs = [(c.id, m.log_time, m.data) for _, c, m in r.iter_messages(log_time_order=False)]
    with open(file, 'wb') as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile='ros2')
        for s in summary.schemas.values():
            w.register_schema(s.name, s.encoding, s.data)
        ids = {c.id: w.register_channel(c.topic, c.message_encoding, c.schema_id, c.metadata)
               for c in summary.channels.values()}
        for cid, t, data in msgs:
            w.add_message(ids[cid], t, data, t)
        w.finish()


TOPICS = ['/nms/a', '/nms/b']


@settings(max_examples=40, deadline=None)
@given(st.data(), st.sampled_from(['MCAP', 'SQLITE3']),
       st.sampled_from(['none', 'FILE', 'MESSAGE', 'chunks']))
def test_bag_reader_gets_every_record(data, storage, compression):
    """Whatever the storage, compression, block sizes and header bytes, read_records returns
    exactly the records written (the recorder's bags take the fast MCAP scan, the others
    rosbags; messages of one length with other header bytes are parsed one by one)."""
    from nms_msgs_py.cdr import MultiArrayEncoder
    if compression == 'chunks' and storage != 'MCAP':
        compression = 'none'
    draw = data.draw
    labels = {t: draw(st.sampled_from(sorted(LAYOUTS))) for t in TOPICS}
    expected, messages = {}, []
    for topic, label in labels.items():
        size = LAYOUTS[label].size
        n = draw(st.integers(1, 40))
        recs = np.array(draw(st.lists(st.floats(allow_nan=False, width=64), min_size=n * size,
                                      max_size=n * size))).reshape(n, size)
        recs[:, 0] = np.arange(n)  # ticks, unique per topic as in a run
        expected[topic] = recs
        enc = MultiArrayEncoder(label, size)
        k = 0
        while k < n:
            m = draw(st.integers(1, 3))
            raw = bytearray(enc(recs[k] if m == 1 else recs[k:k + m]))
            if draw(st.booleans()):  # other header bytes, same meaning (dim 0's stride)
                at = 12 + 4 * ((len(label) + 4) // 4) + 4
                raw[at] ^= 0x5A
            messages.append((topic, bytes(raw)))
            k += m
    order = draw(st.permutations(range(len(messages))))
    with tempfile.TemporaryDirectory() as d:
        bag = Path(d) / 'bag'
        _write_bag(bag, [messages[i] for i in order], storage,
                   'none' if compression == 'chunks' else compression)
        if compression == 'chunks':
            _chunk_compressed(bag)
        got = B.read_records(bag)
        assert sorted(got) == sorted(expected)
        for topic, recs in expected.items():
            np.testing.assert_array_equal(got[topic], recs)
        one = B.read_records(bag, {TOPICS[1]})
        assert list(one) == [TOPICS[1]]
