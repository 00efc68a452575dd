"""Property-based tests (hypothesis): whatever the input, the config loader, the CDR and bag
readers and the converters either work or fail with their own one-line error -- never a
traceback.

The fuzzers start from valid inputs (a subject YAML, a CDR Float64MultiArray message, an
MCAP bag as the recorder writes it, a run manifest) and mutate them (flip, insert or delete
bytes, truncate, change a length field; change, drop or add keys and values). Random bytes
would be rejected at the first check and never reach the parsers under test: each fuzzer
counts how many of its cases got past the first check and asserts that most did.
"""

from collections import Counter
import copy
import json
from pathlib import Path
import re
import shutil
import struct
import tempfile

from hypothesis import given, HealthCheck, settings, strategies as st
import numpy as np
import pytest
import yaml

from nms_msgs_py import ARM_STATE, from_data, LAYOUTS, to_data
from nms_msgs_py.cdr import CdrError, MultiArrayEncoder, multiarray_data, records
from nms_nodes import bag as B
from nms_nodes import config as C
from nms_nodes.science import params as P
from test_bag import BLOCKS, make_records, messages, write_bag, write_manifest

SETTINGS = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])


def _one_line(exc):
    msg = str(exc)
    assert msg and '\n' not in msg, msg
    return msg


# ------------------------------------------------------------------------- mutations
def mutations(buf_len: int, fields=(), where=(), kinds=('flip', 'insert', 'delete',
                                                           'truncate', 'field')):
    """1-3 byte-level mutations of a buffer of ``buf_len`` bytes: ('flip', pos, mask),
    ('insert', pos, bytes), ('delete', pos, n), ('truncate', pos) and ('field', pos, size,
    value): a length field (``fields``: [(pos, size)]) set to another value; ``kinds``
    says which (a kind named twice is drawn twice as often). Positions are anywhere, or
    two times in three in the ranges ``where`` ([(start, end)]), if any (hypothesis
    favours small numbers: the first bytes, which are checked first)."""
    pos = st.integers(0, max(buf_len - 1, 0))
    if where:
        inside = st.sampled_from(where).flatmap(lambda r: st.integers(r[0], r[1] - 1))
        pos = st.one_of(inside, inside, pos)
    make = {'flip': st.tuples(st.just('flip'), pos, st.integers(1, 255)),
            'insert': st.tuples(st.just('insert'), pos, st.binary(min_size=1, max_size=12)),
            'delete': st.tuples(st.just('delete'), pos, st.integers(1, 12)),
            'truncate': st.tuples(st.just('truncate'), pos)}
    if fields:
        def field(f):
            at, size = f
            top = 2 ** (8 * size) - 1
            return st.tuples(st.just('field'), st.just(at), st.just(size), st.one_of(
                st.sampled_from([0, 1, 2, 3, 7, 8, 9, 21, 22, 23, top, top // 2]),
                st.integers(0, 4 * buf_len), st.integers(0, top)))
        make['field'] = st.sampled_from(list(fields)).flatmap(field)
    return st.lists(st.one_of([make[k] for k in kinds if k in make]), min_size=1,
                    max_size=3)


def apply(buf: bytes, muts) -> bytes:
    out = bytearray(buf)
    for m in muts:
        kind, at = m[0], min(m[1], len(out))
        if kind == 'flip' and at < len(out):
            out[at] ^= m[2]
        elif kind == 'insert':
            out[at:at] = m[2]
        elif kind == 'delete':
            del out[at:at + m[2]]
        elif kind == 'truncate':
            del out[at:]
        elif kind == 'field' and at + m[2] <= len(out):
            out[at:at + m[2]] = m[3].to_bytes(m[2], 'little')
    return bytes(out)


def touched(muts) -> tuple[int, int]:
    """The byte range [a, b) of the original buffer that a single mutation changes (an
    insertion: the two bytes around it; a truncation: everything after it)."""
    (m,) = muts
    kind, at = m[0], m[1]
    if kind == 'flip':
        return at, at + 1
    if kind == 'insert':
        return at - 1, at + 1
    if kind in ('delete', 'field'):
        return at, at + m[2]
    return at, 2 ** 62  # truncate


# ----------------------------------------------------------------------- subject YAML
SUBJECTS = C.config_dir() / 'subjects'
BASES = {'flat': yaml.safe_load((SUBJECTS / 'subject3_stick1.yaml').read_text()),
         'rich': yaml.safe_load((SUBJECTS / 'subject3.yaml').read_text())}
RANGES = {**P.SUBJECT_KEYS, **P.REMNANT_KEYS}
KEYS = list(RANGES)
DEEP_SUBJECT = ('must be a number', 'must be an integer', 'must be finite', 'out of range',
                'must be true or false', 'needs')  # errors of the value checks


def _leaves(data: dict, stick: int) -> dict[tuple, object]:
    """{path: value} of the subject values the loader reads for ``stick``."""
    if 'hardware' not in data and 'software' not in data:
        return {(k,): v for k, v in data.items()}
    out = {('hardware', k): v for k, v in (data.get('hardware') or {}).items()}
    sw = data.get('software') or {}
    out.update({('software', f'stick{stick}', k): v
                for k, v in (sw.get(f'stick{stick}') or {}).items()})
    out.update({('remnant', k): v for k, v in (data.get('remnant') or {}).items()})
    return out


def _value(key):
    lo, hi, _ = RANGES.get(key, (0.0, 1.0, ''))
    if key == 'remnant':
        valid = st.booleans()
    else:
        valid = st.floats(lo, hi)
    wrong = st.one_of(st.none(), st.text(max_size=6), st.lists(st.floats(), max_size=2),
                      st.sampled_from([float('nan'), float('inf'), -float('inf')]),
                      st.floats(-1e6, 1e6), st.integers(-10, 10 ** 6), st.booleans())
    return st.one_of(valid, valid, wrong)  # valid values twice as often


@st.composite
def subject_cases(draw):
    """(YAML text, stick, {path: value} written, whether only values were changed)."""
    form = draw(st.sampled_from(sorted(BASES)))
    data = copy.deepcopy(BASES[form])
    stick = 1 if form == 'flat' else draw(st.sampled_from([1, 3]))
    leaves = _leaves(data, stick)
    values_only = True
    for _ in range(draw(st.integers(1, 2))):
        path = draw(st.sampled_from(sorted(leaves)))
        op = draw(st.sampled_from(['value'] * 8 + ['drop', 'add']))
        parent = data
        for p in path[:-1]:
            parent = parent[p]
        if op == 'value':
            parent[path[-1]] = draw(_value(path[-1]))
        elif op == 'drop':
            parent.pop(path[-1], None)
            values_only = False
        else:
            parent[draw(st.sampled_from(['bogus', 'I_A', 'K_p ', *KEYS]))] = 1.0
            values_only = False
    text = yaml.safe_dump(data)
    edited = draw(st.integers(0, 4)) == 0
    if edited:
        text = draw(text_edits(text))
    return text, stick, _leaves(data, stick), values_only and not edited


@st.composite
def text_edits(draw, text: str) -> str:
    """1-2 edits of YAML text (replace, insert or delete characters, truncate), in the
    values two times in three (else anywhere), with characters YAML can hold."""
    values = [m.start() + i for m in re.finditer(r'(?<=: )\S+', text)
              for i in range(len(m.group()))]
    chars = st.text(alphabet='0123456789.-+eE x:#[]{},\'"\n', min_size=1, max_size=4)
    for _ in range(draw(st.integers(1, 2))):
        anywhere = st.integers(0, max(len(text) - 1, 0))
        at = draw(st.one_of(st.sampled_from(values), st.sampled_from(values), anywhere)
                  if values else anywhere)
        op = draw(st.sampled_from(['replace', 'insert', 'delete', 'truncate']))
        if op == 'replace':
            text = text[:at] + draw(chars) + text[at + 1:]
        elif op == 'insert':
            text = text[:at] + draw(chars) + text[at:]
        elif op == 'delete':
            text = text[:at] + text[at + draw(st.integers(1, 4)):]
        else:
            text = text[:at]
    return text


def test_subject_loader_on_mutated_subjects():
    """Accepted: complete, in range, and exactly the values written; else a ConfigError of
    one line. A subject whose only change is valid values is accepted."""
    stats = Counter()

    @SETTINGS
    @given(subject_cases())
    def run(case):
        text, stick, leaves, values_only = case
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / 'subject.yaml'
            path.write_text(text)
            stats['cases'] += 1
            try:
                subj, vals, _ = C.load_subject(str(path), stick)
            except C.ConfigError as exc:
                msg = _one_line(exc)
                stats['deep'] += any(s in msg for s in DEEP_SUBJECT)
                valid = all(_valid(p[-1], v) for p, v in leaves.items())
                lead_lag = any(_num(leaves, lag) == 0.0 and _num(leaves, lead) != 0.0
                               for lead, lag in (('tau_fL', 'tau_fI'), ('tau_nL', 'tau_nI')))
                assert not (values_only and valid and not lead_lag), msg
                return
        stats['deep'] += 1
        stats['accepted'] += 1
        assert set(P.SUBJECT_KEYS) <= set(vals)
        for key, v in vals.items():
            lo, hi, _ = RANGES[key]
            assert key == 'remnant' or lo <= v <= hi
        # the values written; a key in two sections takes the later one's value (hardware,
        # software, remnant: the loader's merge order)
        flat = {p[-1]: v for p, v in _leaves(yaml.safe_load(text), stick).items()}
        assert vals == flat
        assert subj.arm.I_a == vals['I_a']

    run()
    print(stats)  # with pytest -s: how far the cases got
    assert stats['deep'] >= 0.5 * stats['cases'], stats
    # accepted cases are drawn, not designed: their share varies (13-20 of 150 seen)
    assert stats['accepted'] >= 0.05 * stats['cases'], stats


def _remnant_not_a_mapping(text: str) -> bool:
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError:
        return False
    return isinstance(data, dict) and ('hardware' in data or 'software' in data) \
        and bool(data.get('remnant')) and not isinstance(data['remnant'], dict)


def test_subject_remnant_section_not_a_mapping(tmp_path):
    """Found by the fuzzer above: a remnant: section that is not a mapping was merged into
    the values (a TypeError traceback for nms experiment)."""
    path = tmp_path / 'subject.yaml'
    text = (SUBJECTS / 'subject3.yaml').read_text()
    path.write_text(text + '\nremnant: m\n' if 'remnant:' not in text else
                    re.sub(r'(?ms)^remnant:.*?(?=^\S|\Z)', 'remnant: m\n', text))
    assert _remnant_not_a_mapping(path.read_text())
    with pytest.raises(C.ConfigError) as exc:
        C.load_subject(str(path), 1)
    _one_line(exc.value)


def _num(leaves, key):
    return next((v for p, v in leaves.items() if p[-1] == key), None)


def _valid(key, v) -> bool:
    if key not in RANGES:
        return False
    if key == 'remnant':
        return isinstance(v, bool)
    lo, hi, _ = RANGES[key]
    return (isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)
            and lo <= v <= hi)


# -------------------------------------------------------------- experiment overrides
def _override_value(key):
    typ, default, rng, _ = C.EXPERIMENT_KEYS[key]
    if typ is bool:
        valid = st.booleans()
    elif isinstance(rng, tuple) and typ is str:
        valid = st.sampled_from(rng)
    elif isinstance(rng, tuple) and typ is int:
        valid = st.integers(*rng)
    elif isinstance(rng, tuple) and typ is float:
        valid = st.floats(*rng)
    else:
        valid = st.just(default)
    wrong = st.one_of(st.none(), st.text(max_size=6), st.floats(allow_nan=True),
                      st.integers(-10 ** 6, 10 ** 6), st.lists(st.integers(), max_size=2))
    return st.one_of(valid, valid, valid, wrong)


OVERRIDABLE = [k for k in C.EXPERIMENT_KEYS if k not in ('subject', 'nodes')]


def test_experiment_overrides_on_mutated_values():
    """Overrides of the defaults: accepted with exactly the values given, or a ConfigError
    of one line; most reach the value checks (not an unknown key)."""
    stats = Counter()

    @settings(max_examples=120, deadline=None)
    @given(st.lists(st.sampled_from(OVERRIDABLE + ['bogus']).flatmap(
        lambda k: st.tuples(st.just(k), _override_value(k) if k != 'bogus' else st.just(1))),
        min_size=1, max_size=3))
    def run(pairs):
        stats['cases'] += 1
        try:
            exp = C.load_experiment(None, pairs)
        except C.ConfigError as exc:
            stats['deep'] += 'unknown key' not in _one_line(exc)
            return
        stats['deep'] += 1
        for key, value in dict(pairs).items():
            if key != 'domain_id' or value >= 0:
                assert exp.values[key] == value, key
        assert exp.n_ticks > 0 and 1 <= exp.values['stick'] <= 3

    run()
    print(stats)  # with pytest -s: how far the cases got
    assert stats['deep'] >= 0.7 * stats['cases'], stats


# ------------------------------------------------------------------------ converters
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


# ------------------------------------------------------------------------------- CDR
def _cdr_fields(raw: bytes, ndim: int) -> list[tuple[int, int]]:
    """(offset, 4) of the u32 length fields of a CDR Float64MultiArray: the number of
    dimensions, each label's length, size and stride, data_offset and the data count."""
    out, pos = [(4, 4)], 8
    for _ in range(ndim):
        (n,) = struct.unpack_from('<I', raw, pos)
        out.append((pos, 4))
        pos += 4 + n
        pos += (-(pos - 4)) % 4
        out += [(pos, 4), (pos + 4, 4)]
        pos += 8
    out += [(pos, 4), (pos + 4, 4)]
    return out


@st.composite
def cdr_cases(draw):
    """(label, size, records, message) of a valid message, one record or a block."""
    if draw(st.booleans()):
        label = draw(st.sampled_from(sorted(LAYOUTS)))
        size = LAYOUTS[label].size
    else:
        label = draw(st.text(max_size=10).filter(lambda s: '\0' not in s))
        size = draw(st.integers(1, 12))
    n = draw(st.integers(0, 4))  # 0: one record
    recs = np.array(draw(st.lists(st.floats(width=64), min_size=max(n, 1) * size,
                                  max_size=max(n, 1) * size)), dtype='<f8')
    recs = recs.reshape(size) if n == 0 else recs.reshape(n, size)
    return label, size, recs, MultiArrayEncoder(label, size)(recs)


def test_cdr_reader_on_mutated_messages():
    """A valid message reads back exactly; a mutated one reads as a label and doubles
    (exactly the original ones where only doubles were flipped) or is a CdrError of one
    line, never another exception."""
    stats = Counter()

    @SETTINGS
    @given(cdr_cases(), st.data())
    def run(case, data):
        label, size, recs, raw = case
        ndim = 1 if recs.ndim == 1 else 2
        muts = data.draw(st.one_of(st.just([]), mutations(len(raw), _cdr_fields(raw, ndim))))
        bad = apply(raw, muts)
        head = len(raw) - recs.nbytes
        stats['cases'] += 1
        try:
            got_label, got = multiarray_data(bad)
        except CdrError as exc:
            stats['deep'] += 'little-endian' not in _one_line(exc)
            assert muts, exc
            return
        stats['deep'] += 1
        stats['parsed'] += 1
        assert isinstance(got_label, str) and got.dtype == np.float64 and got.ndim == 1
        if not muts:
            assert got_label == label and got.tobytes() == recs.tobytes()
        elif all(m[0] == 'flip' and m[1] >= head for m in muts):
            assert got_label == label and got.size == recs.size
            flipped = {(m[1] - head) // 8 for m in muts}
            diff = {i for i in range(got.size)
                    if got[i:i + 1].tobytes() != recs.reshape(-1)[i:i + 1].tobytes()}
            assert diff <= flipped
        try:
            rows = records(bad, label, size)
        except CdrError as exc:
            _one_line(exc)
        else:
            assert rows.shape[1] == size and rows.size == got.size

    run()
    print(stats)  # with pytest -s: how far the cases got
    assert stats['deep'] >= 0.75 * stats['cases'], stats
    assert 0.2 * stats['cases'] <= stats['parsed'] < stats['cases'], stats


# ------------------------------------------------------------------------------ bags
def _mcap_layout(buf: bytes):
    """([(pos, size)] of the length fields: every record's, a chunk's sizes, schema and
    channel strings; [(start, end, topic)] of the messages; [(start, end)] of the chunks)
    of an MCAP file, the contents of uncompressed chunks included."""
    fields, msgs, topics, chunks = [], [], {}, []

    def walk(pos, end, top):
        while pos + 9 <= end:
            op = buf[pos]
            (n,) = struct.unpack_from('<Q', buf, pos + 1)
            fields.append((pos + 1, 8))
            c = pos + 9
            if op == 0x05:
                msgs.append((pos, c + n, struct.unpack_from('<H', buf, c)[0]))
            elif op == 0x04:
                (cid,) = struct.unpack_from('<H', buf, c)
                (tl,) = struct.unpack_from('<I', buf, c + 4)
                topics[cid] = buf[c + 8:c + 8 + tl].decode()
                fields.append((c + 4, 4))
            elif op == 0x03:
                fields.append((c + 2, 4))
            elif op == 0x06 and top:
                chunks.append((pos, c + n))
                (sl,) = struct.unpack_from('<I', buf, c + 28)
                if sl == 0:
                    fields.extend([(c + 16, 8), (c + 32, 8)])
                    walk(c + 40, c + n, False)
            pos = c + n
    walk(8, len(buf), True)
    return fields, [(a, b, topics[cid]) for a, b, cid in msgs], chunks


def _rewrite(file: Path, **writer_kw):
    """The MCAP file rewritten by the mcap library (unchunked, or zstd chunks)."""
    from mcap.reader import make_reader
    from mcap.writer import Writer
    with open(file, 'rb') as f:
        r = make_reader(f)
        summary = r.get_summary()
        msgs = [(c.id, m.log_time, m.data) for _, c, m in r.iter_messages(log_time_order=False)]
    with open(file, 'wb') as f:
        w = Writer(f, **writer_kw)
        w.start(profile='ros2')
        for s in summary.schemas.values():
            w.register_schema(s.name, s.encoding, s.data)
        ids = {c.id: w.register_channel(c.topic, c.message_encoding, c.schema_id, c.metadata)
               for c in summary.channels.values()}
        for cid, t, data in msgs:
            w.add_message(ids[cid], t, data, t)
        w.finish()


VARIANTS = ('recorder', 'chunk_per_message', 'unchunked', 'zstd_chunks')


def _variant_bag(bag: Path, msgs, variant: str):
    """A bag of ``msgs`` as the recorder writes it (chunks of 10 messages, or one each), or
    rewritten by the mcap library unchunked or with zstd chunks (the rosbags path)."""
    from mcap.writer import CompressionType
    write_bag(bag, msgs, chunk_every=1 if variant == 'chunk_per_message' else 10)
    file = next(bag.glob('*.mcap'))
    if variant == 'unchunked':
        _rewrite(file, use_chunking=False)
    elif variant == 'zstd_chunks':
        _rewrite(file, compression=CompressionType.ZSTD, chunk_size=2048)
    return file


@pytest.fixture(scope='module')
def bag_variants(tmp_path_factory):
    """(messages, {variant: (bag directory, its .mcap bytes, records)}) of one run."""
    root = tmp_path_factory.mktemp('variants')
    recs = make_records(16)
    msgs = messages(recs)
    out = {}
    for v in VARIANTS:
        file = _variant_bag(root / v, msgs, v)
        write_manifest(root / v, 16, recs)
        out[v] = (root / v, file.read_bytes(), B.read_records(root / v))
    return msgs, out


def _rows(recs: dict) -> Counter:
    return Counter((t, r.tobytes()) for t, a in recs.items() for r in a)


def _message_rows(raw: bytes, topic: str) -> Counter:
    try:
        rows = B._message_records('x', topic, raw)
    except B.BagError:
        return Counter()
    return Counter((topic, r.tobytes()) for r in rows)


@pytest.fixture
def reached(monkeypatch):
    """Counts the reads that got past rosbags' opening of the bag: a fast MCAP scan that
    parsed a file to its data end ('scanned'), or rosbags' reading of messages."""
    stats = Counter()
    scan, generic = B._scan_mcap, B._read_generic

    def counting_scan(buf, where):
        out = scan(buf, where)
        stats['scanned'] += out is not None
        return out

    def counting_generic(*args):
        stats['rosbags'] += 1
        return generic(*args)
    monkeypatch.setattr(B, '_scan_mcap', counting_scan)
    monkeypatch.setattr(B, '_read_generic', counting_generic)
    return stats


def _read_or_error(bag: Path, stats: Counter):
    """read_records, or None after a one-line BagError; counts a read that got deep."""
    before = stats['scanned'] + stats['rosbags']
    try:
        got = B.read_records(bag)
    except B.BagError as exc:
        _one_line(exc)
        got = None
    stats['deep'] += stats['scanned'] + stats['rosbags'] > before
    stats['read'] += got is not None
    for topic, recs in (got or {}).items():
        assert recs.ndim == 2 and recs.shape[1] == B._CONTRACT[topic].layout.size
    return got


def _other_tools(bag: Path, stats: Counter) -> bool:
    """signals, info, and repair of the bag without its metadata.yaml: each returns or
    raises a BagError of one line; a repaired copy reads or raises one. Whether repair
    recovered a bag."""
    for fn in (B.signals, B.info):
        try:
            fn(bag)
        except B.BagError as exc:
            _one_line(exc)
    (bag / 'metadata.yaml').unlink()
    try:
        out, n, note = B.repair(bag)
    except B.BagError as exc:
        _one_line(exc)
        return False
    stats['repaired'] += 1
    try:
        B.read_records(out)
    except B.BagError as exc:
        _one_line(exc)
    return True


def test_bag_reader_on_mutated_mcap_files(bag_variants, reached):
    """Bags as the recorder writes them (and rewritten unchunked or with compressed chunks)
    with bytes of their MCAP file changed: read_records, signals, info and repair return or
    raise a BagError of one line. What read_records returns is the bag's records, except
    those of the one message a mutation changed: records of a message it did not touch are
    never lost, and none are made up.

    Bytes inserted, deleted or cut move or remove the summary and footer that rosbags opens
    the file with: those bags are refused at opening, and it is repair that reads them
    (from the start, to the damage). Bytes changed in place (most cases, in the messages
    two times in three) leave the file open to the readers."""
    stats = reached
    _, variants = bag_variants

    @settings(max_examples=120, deadline=None)
    @given(st.sampled_from(VARIANTS), st.data())
    def run(variant, data):
        src, buf, want = variants[variant]
        fields, msgs, chunks = _mcap_layout(buf)
        end = buf.find(b'\x0f\x04\x00\x00\x00\x00\x00\x00\x00')  # the data end record
        fields = [f for f in fields if f[0] < end]  # in the summary: rosbags' first check
        where = [(a, b) for a, b, _ in msgs] or chunks  # compressed: the chunks
        kinds = ('flip', 'flip', 'field', 'field', 'insert', 'delete', 'truncate')
        muts = data.draw(mutations(len(buf), fields, where, kinds).map(lambda m: m[:1]))
        in_place = muts[0][0] in ('flip', 'field')
        stats['cases'] += 1
        stats['in place'] += in_place
        with tempfile.TemporaryDirectory() as d:
            bag = Path(d) / 'run01'
            bag.mkdir()
            for name in ('metadata.yaml', 'manifest.json'):
                shutil.copy(src / name, bag / name)
            (bag / f'{src.name}.mcap').write_bytes(apply(buf, muts))
            deep = stats['deep']
            got = _read_or_error(bag, stats)
            if got is not None:
                a, b = touched(muts)
                hit = Counter()  # the records of the messages the mutation touched
                for start, end, topic in msgs:
                    if start < b and a < end and topic in B._CONTRACT:
                        hit += _message_rows(buf[start + 9 + 22:end], topic)
                have, orig = _rows(got), _rows(want)
                assert not (orig - hit) - have, 'records of untouched messages lost'
                assert sum((have - orig).values()) <= sum(hit.values()), 'records made up'
                if variant == 'zstd_chunks' or not hit:
                    assert have == orig, 'records changed by a mutation outside messages'
            stats['in place, deep'] += in_place and stats['deep'] > deep
            stats['moved, repaired'] += _other_tools(bag, stats) and not in_place

    run()
    print(stats)  # with pytest -s: how far the cases got
    assert stats['in place, deep'] >= 0.7 * stats['in place'], stats
    assert stats['moved, repaired'] >= 0.5 * (stats['cases'] - stats['in place']), stats
    assert stats['read'] >= 0.05 * stats['cases'], stats


def _expected(ts, bad: bytes, raw: bytes, ndim: int, muts, lay):
    """The records of a mutated message as rosbags' deserialiser reads it, if it carries
    the topic's layout; else None. nms reads the first dimension's label only: where bytes
    were flipped in place and rosbags refuses another label (not UTF-8), that label is
    overwritten with valid bytes first (the data nms reads is unchanged by it)."""
    def read(b):
        msg = ts.deserialize_cdr(b, B.MULTIARRAY)
        if msg.layout.dim and msg.layout.dim[0].label == lay.label and msg.data.size \
                and msg.data.size % lay.size == 0:
            return np.asarray(msg.data, '<f8').reshape(-1, lay.size)
        return None
    try:
        return read(bad)
    except Exception as exc:  # rosbags cannot read it
        if 'utf-8' not in str(exc) or any(m[0] != 'flip' for m in muts):
            return None
    fixed = bytearray(bad)
    for at, _ in _cdr_fields(raw, ndim)[4:1 + 3 * ndim:3]:  # each label after the first
        (n,) = struct.unpack_from('<I', raw, at)
        fixed[at + 4:at + 3 + n] = b'x' * (n - 1)
    try:
        return read(bytes(fixed))
    except Exception:
        return None


def test_bag_reader_on_mutated_messages(bag_variants, reached):
    """Valid bags (as the recorder writes them, or rewritten) in which one message's CDR is
    mutated (bytes flipped, inserted, deleted, cut, a length field changed): read_records
    returns every other message's records exactly and the mutated one's as rosbags'
    own deserialiser reads it (where it carries its topic's layout), or raises a BagError
    of one line; so do signals, info and repair."""
    from rosbags.typesys import get_typestore, Stores
    ts = get_typestore(Stores.ROS2_JAZZY)
    stats = reached
    msgs, variants = bag_variants
    data_msgs = [i for i, m in enumerate(msgs) if m[1] in B._CONTRACT]

    @settings(max_examples=60, deadline=None)
    @given(st.sampled_from(VARIANTS), st.sampled_from(data_msgs), st.data())
    def run(variant, i, data):
        t, topic, raw, recs = msgs[i]
        ndim = 1 if BLOCKS[topic] == 1 else 2  # one record, or a block
        doubles = [(len(raw) - recs.nbytes, len(raw))]
        muts = data.draw(mutations(len(raw), _cdr_fields(raw, ndim), doubles))
        bad = apply(raw, muts)
        stats['cases'] += 1
        expect = _expected(ts, bad, raw, ndim, muts, B._CONTRACT[topic].layout)
        with tempfile.TemporaryDirectory() as d:
            bag = Path(d) / 'run01'
            _variant_bag(bag, msgs[:i] + [(t, topic, bad, None)] + msgs[i + 1:], variant)
            shutil.copy(variants[variant][0] / 'manifest.json', bag)
            got = _read_or_error(bag, stats)
            if got is not None:
                assert expect is not None, 'a message rosbags cannot read was read'
                want = _rows(variants[variant][2])
                want -= Counter((topic, r.tobytes()) for r in recs)
                want += Counter((topic, r.tobytes()) for r in expect)
                assert _rows(got) == want
            _other_tools(bag, stats)

    run()
    print(stats)  # with pytest -s: how far the cases got
    assert stats['deep'] >= 0.8 * stats['cases'], stats
    assert 0.05 * stats['cases'] <= stats['read'] < stats['cases'], stats


def test_bag_info_on_mutated_manifests(tmp_path):
    """A manifest with keys dropped or of another type: info still reports (or fails with a
    BagError of one line)."""
    bag = tmp_path / 'run01'
    recs = make_records(16)
    write_bag(bag, messages(recs))
    good = write_manifest(bag, 16, recs, clock='realtime',
                          loop_timing={'nominal_ms': 2.0, 'jitter_p99_ms': 0.2,
                                       'missed_cycles': 1})
    paths = []

    def walk(d, pre):
        for k, v in d.items():
            paths.append(pre + (k,))
            if isinstance(v, dict):
                walk(v, pre + (k,))
    walk(good, ())
    stats = Counter()

    @settings(max_examples=80, deadline=None)
    @given(st.lists(st.tuples(st.sampled_from(paths), st.one_of(
        st.just('drop'), st.none(), st.booleans(), st.integers(-5, 10 ** 6),
        st.floats(allow_nan=True), st.text(max_size=5), st.lists(st.integers(), max_size=2),
        st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))), min_size=1,
        max_size=4))
    def run(edits):
        m = copy.deepcopy(good)
        for path, value in edits:
            parent = m
            for p in path[:-1]:
                parent = parent.get(p) if isinstance(parent, dict) else None
            if not isinstance(parent, dict):
                continue
            if value == 'drop':
                parent.pop(path[-1], None)
            else:
                parent[path[-1]] = value
        (bag / 'manifest.json').write_text(json.dumps(m))
        stats['cases'] += 1
        try:
            text = B.info(bag)
        except B.BagError as exc:
            _one_line(exc)
            return
        stats['reported'] += 1
        assert text.startswith('Files:') and 'Topic information:' in text

    run()
    print(stats)  # with pytest -s: how far the cases got
    assert stats['reported'] >= 0.9 * stats['cases'], stats


# ------------------------------------------------------- storage, compression, blocks
def _write_bag(bag: Path, messages_, storage: str, compression: str):
    """A bag of raw Float64MultiArray messages [(topic, raw)] written by rosbags."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
    from rosbags.typesys import get_typestore, Stores
    w = Writer(bag, version=9, storage_plugin=getattr(StoragePlugin, storage))
    if compression != 'none':
        w.set_compression(getattr(CompressionMode, compression), CompressionFormat.ZSTD)
    ts = get_typestore(Stores.ROS2_JAZZY)
    with w:
        conns = {}
        for i, (topic, raw) in enumerate(messages_):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, B.MULTIARRAY, typestore=ts)
            w.write(conns[topic], 1000 + i, raw)


OTHER_TOPICS = ['/nms/a', '/nms/b']


@settings(max_examples=40, deadline=None)
@given(st.data(), st.sampled_from(['MCAP', 'SQLITE3']),
       st.sampled_from(['none', 'FILE', 'MESSAGE', 'chunks']))
def test_bag_reader_gets_every_record(data, storage, compression):
    """Whatever the storage, compression, block sizes and header bytes, read_records returns
    exactly the records written (the recorder's bags take the fast MCAP scan, the others
    rosbags; messages of one length with other header bytes are parsed one by one)."""
    if compression == 'chunks' and storage != 'MCAP':
        compression = 'none'
    draw = data.draw
    labels = {t: draw(st.sampled_from(sorted(LAYOUTS))) for t in OTHER_TOPICS}
    expected, msgs = {}, []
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
            msgs.append((topic, bytes(raw)))
            k += m
    order = draw(st.permutations(range(len(msgs))))
    with tempfile.TemporaryDirectory() as d:
        bag = Path(d) / 'bag'
        _write_bag(bag, [msgs[i] for i in order], storage,
                   'none' if compression == 'chunks' else compression)
        if compression == 'chunks':
            from mcap.writer import CompressionType
            _rewrite(next(bag.glob('*.mcap')), compression=CompressionType.ZSTD)
        got = B.read_records(bag)
        assert sorted(got) == sorted(expected)
        for topic, recs in expected.items():
            np.testing.assert_array_equal(got[topic], recs)
        one = B.read_records(bag, {OTHER_TOPICS[1]})
        assert list(one) == [OTHER_TOPICS[1]]
