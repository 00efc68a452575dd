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
