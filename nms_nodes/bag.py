"""Reading nms bags: records per topic, aligned signals, export, summary, repair, and the runs
of an experiment directory (no ROS import).

``nms experiment --out DIR`` writes one rosbag2 bag per run, ``DIR/run01``, ``DIR/run02``,
..., each with the run's ``manifest.json``. ``nms bag repair DIR/run01`` writes its copy to
``DIR/repaired/run01``, where :func:`find_bags` does not look for runs, except in place of a
run whose own bag was never closed (see :func:`repair` and :func:`find_bags`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
import re
import shutil
import struct
import tempfile
import time

import numpy as np

from nms_msgs_py import (ALL_DATA_TOPICS, DISPLAY_FRAMES_TOPIC, EXPORT_COLUMNS, export_columns,
                         LAYOUTS)
from nms_msgs_py.cdr import multiarray_header
from nms_msgs_py.contract import topic_by_name
from nms_msgs_py.convert import signals_from_records
from nms_nodes.errors import AnalysisError, BagError, CdrError, RecordsError

__all__ = ['BagError', 'by_tick', 'column_units', 'export', 'find_bags', 'info', 'manifest',
           'MULTIARRAY', 'read_records', 'repair', 'REPAIRED', 'run_identity', 'signals']

MULTIARRAY = 'std_msgs/msg/Float64MultiArray'
REPAIRED = 'repaired'  # the subdirectory of an experiment directory for repaired copies
_MAGIC = b'\x89MCAP0\r\n'
_U16, _U32, _U64 = (struct.Struct(f).unpack_from for f in ('<H', '<I', '<Q'))
_CONTRACT = {tp.name: tp for tp in ALL_DATA_TOPICS}
EMG_RAW_T = '/nms/emg/raw'


def _first_line(exc) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]


# ------------------------------------------------------------------ what a directory is
def _is_dead(path: Path) -> bool:
    """A bag directory whose recorder never closed it: MCAP files, no metadata.yaml."""
    return (path.is_dir() and not (path / 'metadata.yaml').is_file()
            and any(path.glob('*.mcap')))


def _runs_in(path: Path) -> list[Path]:
    """The run directories of an experiment directory: direct subdirectories holding a bag,
    a bag that was not closed, or a manifest (``repaired/``, ``params/``, ``logs/`` are
    not runs)."""
    if not path.is_dir():
        return []
    return sorted(q for q in path.iterdir() if q.is_dir() and q.name != REPAIRED and (
        (q / 'metadata.yaml').is_file() or (q / 'manifest.json').is_file() or _is_dead(q)))


def _is_experiment_dir(path: Path) -> bool:
    return (path.is_dir() and not (path / 'metadata.yaml').is_file() and not _is_dead(path)
            and bool(_runs_in(path)))


def _repaired_copy(bag: Path) -> Path:
    """Where ``nms bag repair BAG`` writes by default: ``<parent>/repaired/<name>``."""
    return bag.parent / REPAIRED / bag.name


def _not_a_bag(path: Path) -> BagError:
    """The one-line error for a path that is not a bag, saying what it is instead."""
    if not path.exists():
        return BagError(f'{path}: no such bag')
    if not path.is_dir():
        return BagError(f'{path}: not a bag (a bag is a directory with a metadata.yaml)')
    if _is_dead(path):
        return BagError(f'{path}: no metadata.yaml: the recorder did not close this bag '
                        f'(killed?); nms bag repair {path} recovers its complete records')
    runs = _runs_in(path)
    if runs and not (path / 'manifest.json').is_file():
        return BagError(f'{path}: an experiment directory ({len(runs)} runs: '
                        f'{", ".join(q.name for q in runs[:3])}{", ..." * (len(runs) > 3)}), '
                        f'not a bag: name one of its runs, e.g. {runs[0]}')
    if (path / 'manifest.json').is_file():
        try:
            why = _get(manifest(path), 'aborted')
        except BagError:
            why = None
        return BagError(f'{path}: a run with no bag: nothing was recorded'
                        + (f' (aborted: {why})' if why else ''))
    return BagError(f'{path}: not a bag (no metadata.yaml)')


def _reader(path: Path):
    from rosbags.rosbag2 import Reader
    path = Path(path)
    if not (path / 'metadata.yaml').is_file():
        raise _not_a_bag(path)
    try:
        reader = Reader(path)
        reader.open()
    except Exception as exc:  # rosbags and its storages fail in many ways on a damaged bag
        unclosed = any(not _footer_ok(f) for f in path.glob('*.mcap'))
        raise BagError(f'{path}: cannot open bag: {_first_line(exc)}'
                       + (f' (an MCAP file has no footer: nms bag repair {path} may recover '
                          f'it)' if unclosed else ''))
    return reader


def _storage_files(reader) -> list:
    return [getattr(st, 'path', None) for st in getattr(reader.storage, 'storages', [])]


# ----------------------------------------------------------------------------- reading
def read_records(path: Path, topics=None) -> dict[str, np.ndarray]:
    """{topic: (n, layout size) records sorted by tick} for every nms data topic in the bag
    (or only ``topics``).

    Uncompressed MCAP files (what the recorder writes) are scanned here and their records
    gathered with numpy, a few us per message; anything else (another storage, compressed
    chunks) is read through rosbags, which parses each message in Python (~20 us): a 97 s
    run at 500 Hz has ~100 000 messages. Either way the messages found per topic must be as
    many as metadata.yaml counts, and a topic of the contract must carry its own layout:
    a damaged bag is an error, never silently fewer or misplaced records.
    """
    return _read(Path(path), topics)[0]


def _read(path: Path, topics=None, reader=None):
    """(records as :func:`read_records`, {topic: [messages, bytes]} of the topics read);
    ``reader``: the bag opened already (it is closed here)."""
    reader = reader or _reader(path)
    try:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        wanted = {c.topic for c in conns if c.msgtype == MULTIARRAY}
        counted: dict[str, int] = {}
        for c in conns:
            counted[c.topic] = counted.get(c.topic, 0) + c.msgcount
        # the storage files (decompressed ones where the bag is compressed per file); with
        # compressed messages, only rosbags knows how to get their bytes
        files = _storage_files(reader)
        got = None
        if (files and reader.compression_mode != 'message'
                and all(f is not None and Path(f).suffix == '.mcap' for f in files)):
            try:
                got = _read_mcap(path, files, wanted)
            except OSError as exc:
                raise BagError(f'{path}: cannot read: {exc.strerror or exc}')
        if got is None:
            got = _read_generic(path, reader, conns)
    finally:
        reader.close()
    rows, stats = got
    for topic, want in counted.items():
        have = stats.get(topic, [0, 0])[0]
        if have != want:
            raise BagError(f'{path}: {topic}: {have} messages in the storage, metadata.yaml '
                           f'counts {want} (damaged bag?)')
    for topic, blocks in rows.items():
        if len({b.shape[1] for b in blocks}) > 1:
            raise BagError(f'{path}: {topic}: messages of different record layouts')
    return by_tick(rows), {t: s for t, s in stats.items() if t in counted}


def by_tick(rows: dict[str, list]) -> dict[str, np.ndarray]:
    """{topic: blocks of records} -> {topic: (n, size) records sorted by tick}."""
    out = {}
    for topic, recs in rows.items():
        arr = np.concatenate(recs)
        out[topic] = arr[np.argsort(arr[:, 0], kind='stable')]
    return out


def _records(path, topic: str, label: str, data: np.ndarray) -> np.ndarray:
    """(n, size) records from the doubles of messages with this label (one or a block)."""
    tp = _CONTRACT.get(topic)
    if tp is not None and label != tp.layout.label:
        raise BagError(f'{path}: {topic}: records of {label!r}, the topic carries '
                       f'{tp.layout.label!r}')
    size = LAYOUTS[label].size if label in LAYOUTS else 0
    if not size or not data.size or data.size % size:
        raise BagError(f'{path}: {topic}: not an nms record ({label!r})')
    return data.reshape(-1, size)


def _encapsulation(path, topic: str, raw):
    """The CDR encapsulation must be little-endian CDR, 0x0001 (nms_msgs_py.cdr checks
    its second byte only)."""
    if bytes(raw[:2]) != b'\x00\x01':
        raise BagError(f'{path}: {topic}: corrupt message: encapsulation '
                       f'{bytes(raw[:2]).hex()} is not little-endian CDR (0001)')


def _message_records(path, topic: str, raw) -> np.ndarray:
    """The records of one serialised message, parsed on its own; bytes after its doubles
    beyond CDR's padding (3) are corruption, as for rosbags' deserialiser."""
    _encapsulation(path, topic, raw)
    try:
        label, count, pos = multiarray_header(raw)
    except CdrError as exc:
        raise BagError(f'{path}: {topic}: corrupt message: {exc}')
    if len(raw) - (pos + 8 * count) > 3:
        raise BagError(f'{path}: {topic}: corrupt message: {len(raw) - pos - 8 * count} '
                       f'bytes after its data')
    return _records(path, topic, label, np.frombuffer(raw, '<f8', count, pos))


def _read_generic(path, reader, conns) -> tuple[dict[str, list], dict[str, list[int]]]:
    rows: dict[str, list] = {}
    stats: dict[str, list[int]] = {}
    try:
        for conn, _, raw in reader.messages(connections=conns):
            st = stats.setdefault(conn.topic, [0, 0])
            st[0] += 1
            st[1] += len(raw)
            if conn.msgtype == MULTIARRAY:
                rows.setdefault(conn.topic, []).append(
                    _message_records(path, conn.topic, raw))
    except BagError:
        raise
    except Exception as exc:  # storage-level corruption surfaces as various errors
        raise BagError(f'{path}: cannot read messages: {_first_line(exc)}')
    return rows, stats


def _read_mcap(path, files, wanted: set[str]):
    """(records of the ``wanted`` topics, {topic: [messages, bytes]} of every topic) from
    uncompressed MCAP files, or None where a file is not one (then rosbags reads the bag)."""
    rows: dict[str, list] = {}
    stats: dict[str, list[int]] = {}
    for file in files:
        buf = Path(file).read_bytes()
        scan = _scan_mcap(buf, file)
        if scan is None:
            return None
        u8 = np.frombuffer(buf, np.uint8)
        for topic, msgtype, offs, lens in scan:
            st = stats.setdefault(topic, [0, 0])
            st[0] += len(offs)
            st[1] += int(lens.sum())
            if topic not in wanted:
                continue
            if msgtype != MULTIARRAY:
                raise BagError(f'{file}: {topic}: channel of type {msgtype or "?"!r}, '
                               f'metadata.yaml says {MULTIARRAY} (damaged file)')
            if len(offs):
                rows.setdefault(topic, []).extend(_gather(path, topic, buf, u8, offs, lens))
    return rows, stats


def _scan_mcap(buf: bytes, where) -> list[tuple[str, str, np.ndarray, np.ndarray]] | None:
    """[(topic, message type, payload offsets, payload lengths)] of the channels of an MCAP
    file (https://mcap.dev/spec), the types of CDR channels only; None if the file has
    compressed chunks or is not well formed to its data end (then rosbags decides). A
    message on a channel the file never declared is an error."""
    if buf[:8] != _MAGIC:
        return None
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    msgs: dict[int, tuple[list, list]] = {}

    def string(pos, end):
        (n,) = _U32(buf, pos)
        if pos + 4 + n > end:
            raise IndexError('string past its record')
        return buf[pos + 4:pos + 4 + n].decode('utf-8'), pos + 4 + n

    def scan(pos, end, top):
        while pos < end:
            if pos + 9 > end:
                return False
            op = buf[pos]
            (n,) = _U64(buf, pos + 1)
            c, pos = pos + 9, pos + 9 + n
            if pos > end:
                return False
            if op == 0x05:  # message: channel u16, sequence u32, log and publish time u64
                if n < 22:
                    return False
                (cid,) = _U16(buf, c)
                lst = msgs.get(cid) or msgs.setdefault(cid, ([], []))
                lst[0].append(c + 22)
                lst[1].append(n - 22)
            elif op == 0x06 and top:  # chunk: times, size, crc, compression, records
                comp, r = string(c + 28, pos)
                if comp:
                    return False
                (rn,) = _U64(buf, r)
                if r + 8 + rn > pos or not scan(r + 8, r + 8 + rn, False):
                    return False
            elif op == 0x04:  # channel: id, schema id, topic, encoding, metadata
                (cid, sid) = struct.unpack_from('<HH', buf, c)
                topic, r = string(c + 4, pos)
                enc, _ = string(r, pos)
                channels[cid] = (topic, schemas.get(sid, '') if enc == 'cdr' else '')
            elif op == 0x03:  # schema: id, name, ...
                schemas[_U16(buf, c)[0]] = string(c + 2, pos)[0]
            elif op == 0x0F and top:  # data end: the summary section follows
                return True
        return not top

    try:
        if not scan(8, len(buf), True):
            return None
    except (struct.error, IndexError, UnicodeDecodeError):
        return None
    unknown = sorted(set(msgs) - set(channels))
    if unknown:
        raise BagError(f'{where}: messages on channel {unknown[0]}, which the file does not '
                       f'declare (damaged file)')
    return [(topic, msgtype, *(np.array(a, np.int64) for a in msgs.get(cid, ([], []))))
            for cid, (topic, msgtype) in channels.items()]


def _gather(path, topic, buf, u8, offs, lens) -> list[np.ndarray]:
    """Records of one topic: messages of one length whose CDR headers are the same bytes
    (the recorder's messages of one layout) have their doubles at one offset and are
    gathered at once; any other message is parsed on its own."""
    out = []
    for n in np.unique(lens):
        sel = offs[lens == n]
        if np.any(sel + n > len(buf)) or n < 12:
            raise BagError(f'{path}: {topic}: corrupt message')
        _encapsulation(path, topic, buf[sel[0]:sel[0] + 2])  # a group shares its header
        try:
            label, count, head = multiarray_header(memoryview(buf)[sel[0]:sel[0] + n])
        except CdrError as exc:
            raise BagError(f'{path}: {topic}: corrupt message: {exc}')
        heads = u8[sel[:, None] + np.arange(head)]
        if head + 8 * count == n and np.all(heads == heads[0]):
            start = sel + head
            for r in np.unique(start % 8):  # gathered as doubles: 8x fewer elements
                f8 = np.frombuffer(buf, '<f8', offset=int(r), count=(len(buf) - r) // 8)
                at = start[start % 8 == r]
                data = f8[((at - r) // 8)[:, None] + np.arange(count)]
                out.append(_records(path, topic, label, data.reshape(-1)))
            continue
        out += [_message_records(path, topic, buf[o:o + n]) for o in sel]
    return out


def signals(path: Path, columns=None) -> dict[str, np.ndarray]:
    """The export columns (SI units, or only ``columns``), one row per servo tick 0..N-1."""
    recs = read_records(path)
    if not recs:
        raise BagError(f'{path}: no nms data topics in this bag')
    try:
        return signals_from_records(recs, columns)
    except RecordsError as exc:
        raise BagError(f'{path}: {exc}')


def column_units(spec=EXPORT_COLUMNS) -> dict[str, str]:
    """{export column: SI unit} from the topic contract's fields."""
    return {col: topic_by_name(tp).layout.fields[topic_by_name(tp).layout.index[fld]].unit
            for col, tp, fld in spec}


# ------------------------------------------------------------------------------ export
def units_sidecar(csv: Path, units: dict) -> Path:
    """Write ``<csv stem>.units.json`` beside an exported CSV: {column: unit}, in column
    order (a CSV holds numbers only, which every table tool reads as numbers)."""
    side = Path(csv).with_suffix('.units.json')
    side.write_text(json.dumps(units, indent=1) + '\n')
    return side


def export(path: Path, out: Path) -> Path:
    """Write the signals of a bag to ``out`` (.npz or .csv): the export columns of the
    contract (``nms_msgs_py.EXPORT_COLUMNS``), one row per servo tick 0..N-1, SI units.

    CSV: a header row of the column names, then the rows (``%.17g``: the doubles exactly),
    numbers only, so that ``pandas.read_csv(f)``, MATLAB's ``readtable(f)``, Excel and
    ``numpy.loadtxt(f, delimiter=',', skiprows=1)`` read every column as numbers; the units
    go beside it, in ``<name>.units.json`` (``units_sidecar``: {column: unit} in column
    order)::

        t,x_s,xd_s,m_s,...
        0,0.0012,...

    NPZ: one float64 array per column, and ``units``, a (columns, 2) string array of
    (column, unit) rows in column order: ``dict(np.load(f)['units'])['x_s'] == 'rad'``
    (no pickle, so ``np.load`` needs no ``allow_pickle``).

    A stick-perturbation run (SPEC A5) has its own columns
    (``nms_msgs_py.HW_EXPORT_COLUMNS``: the protocol phase, command, measured moment,
    stick, arm, the model subject's activations where one took part, the EMG envelope and
    the error bar); its NPZ also holds the raw EMG at its own rate, ``emg_raw`` (samples,
    8: the seven EMG slots in V, NaN if unused, then the cardiac channel) and ``emg_raw_t``
    (s).

    The file is written whole or not at all (a temporary file beside it, then renamed); an
    existing file of that name is replaced. Errors, one line each (BagError): an extension
    other than .npz or .csv, an ``out`` that is a directory, a directory that does not
    exist, a path that cannot be written, and a bag that cannot be read.
    """
    path, out = Path(path), Path(out)
    kind = out.suffix.lower()
    if kind not in ('.npz', '.csv'):
        raise BagError(f'{out}: output must end in .npz or .csv')
    if out.is_dir():
        raise BagError(f'{out}: is a directory; give a file name ending in {kind}')
    parent = out.parent
    if not parent.is_dir():
        raise BagError(f'{out}: directory {parent} '
                       + ('is a file' if parent.exists() else 'does not exist'))
    from nms_nodes.analysis.limb_bags import export_session, is_limb_bag
    if is_limb_bag(path):  # a virtual-limb session: the analysis' session file
        try:
            return export_session(path, out)
        except AnalysisError as exc:
            raise BagError(str(exc))
    recs, spec, sig = export_table(path)
    names = [c for c, _, _ in spec]
    units = column_units(spec)
    extra = {}
    if EMG_RAW_T in recs:  # the raw EMG at its own rate: NPZ only (emg_raw, emg_raw_t)
        extra = {'emg_raw': recs[EMG_RAW_T][:, 2:], 'emg_raw_t': recs[EMG_RAW_T][:, 1]}
    try:
        fd, tmp = tempfile.mkstemp(prefix=f'.{out.name}.', dir=parent)
    except OSError as exc:
        raise BagError(f'{out}: cannot write: {exc.strerror or exc}')
    try:
        with os.fdopen(fd, 'wb') as f:
            if kind == '.npz':
                np.savez(f, **sig, **extra, units=np.array([[c, units[c]] for c in names]))
            else:
                np.savetxt(f, np.column_stack([sig[c] for c in names]), delimiter=',',
                           header=','.join(names), comments='', fmt='%.17g')
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, out)
        if kind == '.csv':
            units_sidecar(out, {c: units[c] for c in names})
    except OSError as exc:
        raise BagError(f'{out}: cannot write: {exc.strerror or exc}')
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out


def export_table(path: Path) -> tuple[dict, tuple, dict]:
    """(records by topic, export columns, {column: values}) of a bag: what ``nms bag
    export`` and the pandas loader write; BagError (one line) if it has none."""
    recs = read_records(Path(path))
    if not recs:
        raise BagError(f'{path}: no nms data topics in this bag')
    spec = export_columns(recs)
    try:
        return recs, spec, signals_from_records(recs)
    except RecordsError as exc:
        raise BagError(f'{path}: {exc}')


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# ---------------------------------------------------------------------------- manifest
def manifest(path: Path) -> dict | None:
    """The run's manifest.json (what the orchestrator wrote), or None if it has none."""
    mf = Path(path) / 'manifest.json'
    if not mf.is_file():
        return None
    try:
        m = json.loads(mf.read_text())
    except (ValueError, OSError) as exc:
        raise BagError(f'{mf}: not valid JSON: {_first_line(exc)}')
    if not isinstance(m, dict):
        raise BagError(f'{mf}: not a run manifest (a JSON object)')
    return m


def _get(m, *keys, default=None):
    for k in keys:
        if not isinstance(m, dict) or k not in m:
            return default
        m = m[k]
    return m


def _num(x) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) \
        and np.isfinite(x) else None


def _int(x) -> int | None:
    return int(x) if isinstance(x, int) and not isinstance(x, bool) else None


# -------------------------------------------------------------------------------- info
def _ticks(recs: np.ndarray) -> tuple[int, int, int, int]:
    """(distinct valid ticks, one past the last, duplicated, invalid) of a topic's records."""
    t = recs[:, 0]
    ok = np.isfinite(t) & (t >= 0) & (t < 2.0 ** 53) & (t == np.round(t))
    u = np.unique(t[ok])
    return len(u), int(u[-1]) + 1 if len(u) else 0, int(ok.sum()) - len(u), int((~ok).sum())


def _topic_records(recs, tp, m) -> dict:
    """Records of one data topic: recorded, planned (from the manifest), lost (gaps in the
    received ticks; also the missing tail of a run that was not aborted) and not produced
    (after the last tick received, when the run stopped early)."""
    n_ticks = _int(_get(m, 'n_ticks'))
    planned = _int(_get(m, 'topics', tp.name, 'expected')) if tp is not None else None
    if tp is not None and tp.name == DISPLAY_FRAMES_TOPIC.name:
        # one record per frame the page drew: no plan but the display's own count
        planned = _int(_get(m, 'display', 'frames')) if planned in (None, 0) else planned
    elif planned is None:  # the recorder's own count, else the contract's for the run
        planned = tp.records_per_run(n_ticks) if tp is not None and n_ticks is not None \
            else None
    distinct, span, dup, bad = _ticks(recs) if recs is not None else (0, 0, 0, 0)
    out = {'recorded': 0 if recs is None else len(recs), 'planned': planned,
           'lost': span - distinct, 'not_produced': 0, 'duplicated': dup, 'invalid': bad}
    if planned is not None and span < planned:
        if _get(m, 'aborted') or _get(m, 'repaired'):
            out['not_produced'] = planned - span
        else:
            out['lost'] += planned - span
    return out


def _bag_metadata(path: Path) -> dict:
    """metadata.yaml's ``rosbag2_bagfile_information`` (for the display; the reader has
    checked it), or {} where it cannot be had."""
    import yaml
    try:
        meta = yaml.safe_load((path / 'metadata.yaml').read_text())
        meta = meta['rosbag2_bagfile_information']
        return meta if isinstance(meta, dict) else {}
    except Exception:  # the reader opened it; this is only for the display
        return {}


def _summary(path: Path) -> dict:
    """What :func:`info` reports of one bag, as data."""
    reader = _reader(path)
    conns = [(c.topic, c.msgtype) for c in reader.connections]
    meta = {'start_ns': reader.start_time, 'end_ns': reader.end_time,
            'duration_ns': reader.duration, 'messages': reader.message_count}
    recs, stats = _read(path, reader=reader)
    bm = _bag_metadata(path)
    files = bm.get('relative_file_paths')
    m = manifest(path) or {}
    topics = []
    order = list(_CONTRACT)  # the contract's order, then the others by name
    for topic, msgtype in sorted(set(conns), key=lambda c: (
            order.index(c[0]) if c[0] in _CONTRACT else len(order), c)):
        row = {'topic': topic, 'type': msgtype, 'messages': stats.get(topic, [0, 0])[0],
               'bytes': stats.get(topic, [0, 0])[1], 'records': None}
        if msgtype == MULTIARRAY:
            row['records'] = _topic_records(recs.get(topic), _CONTRACT.get(topic), m)
        topics.append(row)
    data = [t['records'] for t in topics if t['records'] is not None]
    tot = {k: sum(d[k] for d in data) for k in ('recorded', 'lost', 'not_produced',
                                                'duplicated', 'invalid')}
    tot['planned'] = (sum(d['planned'] for d in data)
                      if data and all(d['planned'] is not None for d in data) else None)
    size = sum(f.stat().st_size for f in path.iterdir() if f.is_file()
               and f.name != 'manifest.json')
    return {'path': path, 'files': [str(f) for f in files] if isinstance(files, list) else [],
            'storage': str(bm.get('storage_identifier', '?')), 'size': size, **meta,
            'topics': topics, 'totals': tot, 'n_data_topics': len(data), 'manifest': m}


def _when(ns: int) -> str:
    """A time (ns since the epoch) as ros2 bag info gives it, to the ms."""
    sec, ms = divmod(int(ns) // 10 ** 6, 1000)
    return (time.strftime('%b %e %Y %H:%M:%S', time.localtime(sec))
            + f'.{ms:03d} ({sec}.{ms:03d} s since the epoch)')


def _size(n: int) -> str:
    for unit, k in (('GiB', 2 ** 30), ('MiB', 2 ** 20), ('KiB', 2 ** 10)):
        if n >= k:
            return f'{n} bytes ({n / k:.1f} {unit})'
    return f'{n} bytes'


def _records_text(r: dict) -> str:
    text = f'{r["recorded"]} recorded'
    text += f', {r["planned"]} planned' if r['planned'] is not None else ''
    text += f', {r["lost"]} lost'
    text += f', {r["not_produced"]} not produced' if r['planned'] is not None else ''
    text += f', {r["duplicated"]} duplicated' if r['duplicated'] else ''
    text += f', {r["invalid"]} with an invalid tick' if r['invalid'] else ''
    return text


def _clock_lines(m: dict) -> list[str]:
    """The run's clock and speed: a real-time run's loop quality, a lock-step run's speed-up."""
    clock, rate, n = _get(m, 'clock'), _num(_get(m, 'rate_hz')), _int(_get(m, 'n_ticks'))
    sim = n / rate if rate and n is not None else None
    wall = _num(_get(m, 'wall_s'))
    plan = (f', {n} ticks planned at {rate:g} Hz = {sim:.3f} s simulated'
            if sim is not None else '')
    if clock == 'realtime':
        lines = [f'Clock:             real time{plan}']
        lt = _get(m, 'loop_timing')
        steps = _int(_get(m, 'nodes', 'stick_servo', 'stats', 'steps'))
        if isinstance(lt, dict) and _int(lt.get('missed_cycles')) is not None:
            missed = lt['missed_cycles']
            of = f' of {steps} cycles ({100 * missed / steps:.2f} %)' if steps else ''
            jit = ', '.join(f'{k} {_num(lt.get(f"jitter_{k}_ms")):.3f} ms'
                            for k in ('p99', 'p50', 'max')
                            if _num(lt.get(f'jitter_{k}_ms')) is not None)
            nominal = _num(lt.get('nominal_ms'))
            lines.append(f'Loop quality:      {missed} missed cycles{of}'
                         + (f'; period jitter {jit}' if jit else '')
                         + (f'; nominal period {nominal:.3f} ms' if nominal else ''))
        else:
            lines.append('Loop quality:      not reported (the stick servo sent no timing '
                         'for this run)')
        return lines
    if clock == 'lockstep':
        lines = [f'Clock:             lock-step{plan}']
        if sim is not None and wall and not _get(m, 'aborted'):
            lines.append(f'Speed:             {sim / wall:.2f}x real time ({sim:.3f} s '
                         f'simulated in {wall:.3f} s wall clock)')
        elif wall:
            lines.append(f'Speed:             n/a (aborted after {wall:.3f} s wall clock)')
        return lines
    return [f'Clock:             {clock!r}{plan}'] if clock else []


def info(path: Path) -> str:
    """A summary in the style of ``ros2 bag info`` (files, size, storage, duration, start,
    end, messages, topic information), with the run's manifest: the run, its status, its
    clock (a real-time run's loop quality: missed cycles and period jitter; a lock-step
    run's speed-up) and, per data topic, its records: recorded, planned for the run, lost
    (ticks missing among those received, and the missing tail of a run that ran to its
    end) and not produced (the ticks after the last one received when the run stopped
    early). A message carries one record or a block of them; records are counted from
    the bag itself. Given an experiment directory, lists its runs, one line each."""
    path = Path(path)
    if _is_experiment_dir(path):
        return _experiment_info(path)
    s = _summary(path)
    m = s['manifest']
    lines = ['Files:             ' + ('\n' + ' ' * 19).join(s['files'] or ['(none)']),
             f'Bag size:          {_size(s["size"])}',
             f'Storage id:        {s["storage"]}']
    if s['messages']:
        # the recorder logs a lock-step run on its simulation time (custom_data says so)
        sim = (_bag_metadata(path).get('custom_data') or {}).get('nms.log_time') == 'simulation'
        axis = 'simulated time' if sim else 'wall clock'
        lines += [f'Duration:          {s["duration_ns"] * 1e-9:.3f} s ({axis}, first to '
                  f'last message)',
                  f'Start:             {_when(s["start_ns"])}',
                  f'End:               {_when(s["end_ns"])}']
    lines.append(f'Messages:          {s["messages"]} messages')
    if m:
        lines.append(f'Run:               {_get(m, "run_name", default=path.name)} (run '
                     f'index {_get(m, "run")}, seed {_get(m, "seed")}) of experiment '
                     f'{_get(m, "experiment")!r}')
        subj = _get(m, 'config', 'subject_file')
        if subj:
            lines.append(f'Subject:           {subj}, stick '
                         f'{_get(m, "config", "experiment", "stick")}')
        lines += _status_lines(m)
        lines += _clock_lines(m)
        lines += _display_lines(m)
    t = s['totals']
    if s['n_data_topics']:
        planned = f' of {t["planned"]} planned' if t['planned'] is not None else ''
        stopped = bool(_get(m, 'aborted') or _get(m, 'repaired'))
        lines += [f'Records:           {t["recorded"]} records recorded{planned} '
                  f'({s["n_data_topics"]} data topics)',
                  f'Lost:              {t["lost"]} records (gaps in the ticks received'
                  + (', and missing at the end)' if m and not stopped else ')')]
        if t['planned'] is not None:
            why = ('after the last tick received: the run stopped early, or the recorder '
                   'died' if _get(m, 'repaired') else 'after the last tick received: the '
                   'run stopped early' if stopped else 'the run ran to its end')
            lines.append(f'Not produced:      {t["not_produced"]} records ({why})')
        for k, what in (('duplicated', 'records with a tick received twice'),
                        ('invalid', 'records whose tick is not a count')):
            if t[k]:
                lines.append(f'{k.capitalize() + ":":19s}{t[k]} {what}')
    rows = []
    for tp in s['topics']:
        row = (f'Topic: {tp["topic"]} | Type: {tp["type"]} | Count: {tp["messages"]} '
               f'messages | Size: {tp["bytes"]} bytes')
        if tp['records'] is not None:
            row += f' | Records: {_records_text(tp["records"])}'
        rows.append(row)
    lines.append('Topic information: ' + ('\n' + ' ' * 19).join(rows or ['(none)']))
    return '\n'.join(lines)


def _display_lines(m: dict) -> list[str]:
    """The subject display's frame timing (the manifest's ``display``), if it had one."""
    d = _get(m, 'display')
    if not isinstance(d, dict):
        return []
    if d.get('error'):
        return [f'Display:           not summarised ({d["error"]})']
    if not d.get('frames'):
        return ['Display:           no frame reported by the page']

    def pct(x):
        return f'{100 * x:.1f} %' if isinstance(x, (int, float)) else 'n/a'
    hz = _num(d.get('refresh_hz'))
    lat = d.get('latency_ms') or {}
    line = (f'Display:           {d["frames"]} frames' + (f' at {hz:.2f} Hz' if hz else '')
            + f', {pct(d.get("dropped_fraction"))} dropped, {pct(d.get("on_time_fraction"))}'
            ' of samples on screen within 2 frame periods'
            + (f', latency p50 {lat["p50"]:.1f} / p95 {lat["p95"]:.1f} ms'
               if _num(lat.get('p50')) is not None and _num(lat.get('p95')) is not None
               else '')
            + ('; meets the target (95 %, < 1 % dropped)' if d.get('meets_target')
               else '; misses the target (95 %, < 1 % dropped)'))
    return [line]


def _status_lines(m: dict) -> list[str]:
    out = []
    if _get(m, 'aborted'):
        at = _num(_get(m, 'aborted_at'))
        when = f' at {_when(int(at * 1e9))}' if at else ''
        out.append(f'Status:            ABORTED{when}: {_get(m, "aborted")}')
    else:
        out.append('Status:            ran to its end')
    if _get(m, 'repaired'):
        out.append(f'Repaired:          from {_get(m, "repaired", "from")} '
                   f'({_get(m, "repaired", "note")})')
    return out


def _run_line(run: Path, width: int = 6) -> str:
    """One line of an experiment directory's listing: the run's records and status."""
    name = f'  {run.name:{width}s}  '
    try:
        bag = _run_bag(run)
    except BagError:
        if _is_dead(run):
            return f'{name}bag not closed (recorder died): nms bag repair {run}'
        try:
            m = manifest(run) or {}
        except BagError as exc:
            return f'{name}unreadable: {exc}'
        why = f'; ABORTED: {m["aborted"]}' if _get(m, 'aborted') else ''
        return f'{name}no bag (nothing recorded){why}'
    if bag != run:
        what = 'not closed (recorder died)' if _is_dead(run) else 'damaged'
        return f'{name}bag {what}; repaired copy {bag}: {_bag_line(bag)}'
    return name + _bag_line(run)


def _bag_line(bag: Path) -> str:
    try:
        s = _summary(bag)
    except BagError as exc:
        return f'unreadable: {exc}'
    t, m = s['totals'], s['manifest']
    planned = f' of {t["planned"]} planned' if t['planned'] is not None else ''
    text = f'{t["recorded"]}{planned} records, {t["lost"]} lost'
    if t['not_produced']:
        text += f', {t["not_produced"]} not produced'
    if _get(m, 'aborted'):
        text += f'; ABORTED: {_get(m, "aborted")}'
    elif m:
        text += '; ran to its end'
    return text


def _experiment_info(path: Path) -> str:
    """An experiment directory: its runs, one line each (records, status), and the repaired
    copies in DIR/repaired that no run is read from."""
    runs = _runs_in(path)
    rep = path / REPAIRED
    taken = set()
    for q in runs:
        try:
            taken.add(_run_bag(q))
        except BagError:
            pass
    spare = [q for q in sorted(rep.iterdir()) if (q / 'metadata.yaml').is_file()
             and q not in taken] if rep.is_dir() else []
    width = max(len(q.name) for q in runs + spare)
    lines = [f'Experiment directory: {path} ({len(runs)} runs; nms bag info {runs[0]} for '
             f'the details of one)']
    first: dict = {}
    for q in runs + spare:
        line = _run_line(q, width)
        try:
            ident = run_identity(q) if (q / 'metadata.yaml').is_file() else None
        except BagError:
            ident = None
        if ident is not None and ident in first:
            line += f' (the same run as {first[ident].name}: a copy)'
        if ident is not None:
            first.setdefault(ident, q)
        if spare and q == spare[0]:
            lines.append(f'Repaired copies in {rep} that no run is read from (their runs '
                         f'have healthy bags):')
        lines.append(line)
    return '\n'.join(lines)


# ------------------------------------------------------------------------------ repair
def _footer_ok(file: Path) -> bool:
    """The MCAP file ends in a footer record and the magic (a closed file)."""
    try:
        with open(file, 'rb') as f:
            f.seek(0, os.SEEK_END)
            if f.tell() < 8 + 9 + 20 + 8:
                return False
            f.seek(-(9 + 20 + 8), os.SEEK_END)
            tail = f.read()
    except OSError:
        return False
    return tail[-8:] == _MAGIC and tail[0] == 0x02 and _U64(tail, 1)[0] == 20


def _healthy(path: Path) -> bool:
    """metadata.yaml opens and every MCAP file it lists ends in a valid footer."""
    if not (path / 'metadata.yaml').is_file():
        return False
    try:
        reader = _reader(path)
    except BagError:
        return False
    try:
        files = [Path(f) for f in _storage_files(reader) if f is not None]
    finally:
        reader.close()
    return all(_footer_ok(f) for f in files if f.suffix == '.mcap')


def _split_index(file: Path) -> tuple:
    m = re.search(r'_(\d+)$', file.stem)
    return (int(m.group(1)) if m else -1, file.name)


def _mcap_files(path: Path) -> list[Path]:
    """The bag's MCAP files in order: metadata.yaml's where it can be read, else by the
    split index of rosbag2's names (NAME_0.mcap, NAME_1.mcap, ..., NAME_10.mcap)."""
    import yaml
    found = sorted(path.glob('*.mcap'), key=_split_index)
    try:
        meta = yaml.safe_load((path / 'metadata.yaml').read_text())
        listed = [path / Path(p).name for p in
                  meta['rosbag2_bagfile_information']['relative_file_paths']]
    except Exception:  # no metadata.yaml, or a damaged one: the names decide
        return found
    return [f for f in listed if f in found] + [f for f in found if f not in listed]


def repair(path: Path, out: Path | None = None) -> tuple[Path, int, str]:
    """Rewrite a bag whose recorder died from the complete records of its MCAP files.

    A killed recorder leaves no metadata.yaml and no MCAP footer; the mcap StreamReader
    still reads every complete record, which are written into a new, valid bag (the
    incomplete last chunk, at most ~0.25 s of data, is lost). Every MCAP file of a bag
    split into several is read (in metadata.yaml's order where it can be read, else by
    the split index of the names), its channels matched by topic and type.

    The copy goes to ``out``, by default ``<parent>/repaired/<name>`` (``DIR/repaired/
    run01`` for ``DIR/run01``): not beside the runs, where ``nms identify DIR`` would
    count it as one more. :func:`find_bags` takes it in place of the dead original only.
    Its manifest is the original's with a ``repaired`` entry (from, note), so it is the
    same run, and :func:`find_bags` refuses it next to another copy of that run.

    A healthy bag (metadata.yaml that opens and an MCAP footer in every file) is refused:
    a copy would only be a second bag of the same run. Returns (new bag, messages
    recovered, note).
    """
    from mcap.exceptions import EndOfFile
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import get_typestore, Stores
    path = Path(path)
    if not path.is_dir():
        raise _not_a_bag(path)
    if _is_experiment_dir(path):
        dead = [q.name for q in _runs_in(path) if _is_dead(q)]
        raise BagError(f'{path}: an experiment directory; repair one of its runs'
                       + (f' (not closed: {", ".join(dead)})' if dead else
                          ' (every run bag is closed)'))
    files = _mcap_files(path)
    if not files:
        raise BagError(f'{path}: no .mcap file to repair')
    if _healthy(path):
        raise BagError(f'{path}: the bag is healthy (metadata.yaml and MCAP footer intact): '
                       f'nothing to repair')
    out = Path(out) if out else _repaired_copy(path)
    if out.exists():
        raise BagError(f'{out}: exists already; choose another --out')
    if out.resolve().is_relative_to(path.resolve()):
        raise BagError(f'{out}: inside the bag being repaired; choose another --out')
    m = manifest(path)  # read first: a bad manifest fails before anything is written
    ts = get_typestore(Stores.ROS2_JAZZY)
    channels: dict[tuple[str, str], int] = {}  # (topic, type) -> index of the connection
    msgs, notes, skipped = [], [], 0
    for file in files:
        schemas, chans, n0 = {}, {}, len(msgs)
        stopped = 'read to the end'
        try:
            with open(file, 'rb') as f:
                for rec in StreamReader(f, skip_magic=False).records:
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec.name
                    elif isinstance(rec, Channel):
                        msgtype = schemas.get(rec.schema_id)
                        if msgtype is None and rec.topic in _CONTRACT:
                            msgtype = _CONTRACT[rec.topic].msg_type
                        chans[rec.id] = channels.setdefault((rec.topic, msgtype),
                                                            len(channels))
                    elif isinstance(rec, Message):
                        if rec.channel_id in chans:
                            msgs.append((rec.log_time, chans[rec.channel_id], rec.data))
                        else:
                            skipped += 1
        except OSError as exc:
            raise BagError(f'{file}: cannot read: {exc.strerror or exc}')
        except EndOfFile:  # what a killed recorder leaves: the complete records are read
            stopped = 'ends before its footer (the recorder died?)'
        except Exception as exc:  # damage inside: stop at the last complete record
            stopped = f'stopped at a damaged record ({type(exc).__name__})'
        notes.append(f'{file.name}: {stopped}, {len(msgs) - n0} messages')
    if not channels:
        raise BagError(f'{path}: no readable channels (not an MCAP bag, or empty)')
    for (topic, msgtype) in channels:
        if msgtype not in ts.types:
            raise BagError(f'{path}: unknown message type {msgtype!r} on {topic}')
    note = '; '.join(notes) + (f'; {skipped} messages on undeclared channels dropped'
                               if skipped else '')
    try:
        with Writer(out, version=9, storage_plugin=StoragePlugin.MCAP) as w:
            conns = [w.add_connection(topic, msgtype, typestore=ts)
                     for topic, msgtype in channels]
            for t, idx, data in sorted(msgs, key=lambda x: x[0]):
                w.write(conns[idx], t, data)
        if m is not None:
            m['repaired'] = {'from': str(path), 'note': note}
            (out / 'manifest.json').write_text(json.dumps(m, indent=1))
    except Exception as exc:
        if out.is_dir():
            shutil.rmtree(out, ignore_errors=True)
        raise BagError(f'{out}: cannot write the repaired bag: {_first_line(exc)}')
    return out, len(msgs), note


# ---------------------------------------------------------------------- finding the runs
def run_identity(bag: Path) -> tuple | None:
    """What makes a recording one run, however often its bag is copied: the manifest's
    ``run_id``; in a manifest without one (older runs), the experiment, run index, seed,
    clock, ticks and configuration with the processes' ids
    and the wall time measured for it (no two recordings share these); without a manifest,
    the bag's first message time (ns). None for an empty bag without a manifest."""
    m = manifest(bag)
    if m is not None and isinstance(_get(m, 'run_id'), str):
        return ('run', _get(m, 'run_id'))  # given by the orchestrator to each recording
    if m is not None:
        pids = _get(m, 'nodes')
        pids = sorted((str(k), _get(v, 'pid')) for k, v in pids.items()) \
            if isinstance(pids, dict) else None
        config = {k: _get(m, 'config', k) for k in ('subject', 'node_parameters')}
        return ('run', json.dumps([_get(m, k) for k in ('experiment', 'run', 'seed', 'clock',
                                                          'n_ticks', 'wall_s', 'aborted_at')]
                                  + [pids, config], sort_keys=True, default=str))
    import yaml
    try:
        info_ = yaml.safe_load((bag / 'metadata.yaml').read_text())
        info_ = info_['rosbag2_bagfile_information']
        if not info_['message_count']:
            return None
        return ('start', int(info_['starting_time']['nanoseconds_since_epoch']))
    except Exception:  # an unreadable metadata.yaml fails where the bag is read
        return None


def _describe(bag: Path) -> str:
    m = manifest(bag)
    if m is None:
        return 'the same first message time'
    return (f'run index {_get(m, "run")}, seed {_get(m, "seed")}, same processes and wall '
            f'time')


def _run_bag(run: Path) -> Path | None:
    """The bag that stands for a run of an experiment directory: the run's own, unless a
    repaired copy exists (``DIR/repaired/NAME``) and the run's own bag was never closed
    or cannot be opened. A run not closed and not repaired is refused (one line naming
    ``nms bag repair``), and so is a run with nothing recorded (its manifest only)."""
    fixed = _repaired_copy(run)
    has_fix = (fixed / 'metadata.yaml').is_file()
    if (run / 'metadata.yaml').is_file() and not (has_fix and not _healthy(run)):
        return run
    if has_fix:
        return fixed
    if _is_dead(run):
        raise BagError(f'{run}: the recorder did not close this bag: nms bag repair {run} '
                       f'writes {fixed}, which is then read in its place')
    raise _not_a_bag(run)


def find_bags(paths) -> list[Path]:
    """Bag directories from arguments that are bags or experiment directories.

    An experiment directory gives its runs: its direct subdirectories that are bags
    (metadata.yaml), in name order. Nothing under its ``repaired/`` is taken, except a
    repaired copy ``DIR/repaired/NAME`` in place of a run ``DIR/NAME`` whose bag was never
    closed (MCAP files, no metadata.yaml: its recorder died) or cannot be opened; such a
    run without a repaired copy is refused (one line naming ``nms bag repair``), and so is
    a run with nothing recorded: a run is never left out silently. A bag given itself is
    taken as it is; one never closed is refused.

    Two bags of one run (the same :func:`run_identity`: a copy, a repaired copy beside its
    original, one directory given twice) are refused with one line naming both: a copy
    counted as a run of its own would make the runs look more consistent than they are.
    """
    bags = []
    for p in map(Path, paths):
        if (p / 'metadata.yaml').is_file():
            bags.append(p)
        elif _is_dead(p):
            fixed = _repaired_copy(p)
            raise BagError(f'{p}: the recorder did not close this bag; '
                           + (f'its repaired copy is {fixed}: give that'
                              if (fixed / 'metadata.yaml').is_file()
                              else f'nms bag repair {p} recovers it'))
        elif p.is_dir():
            found = [_run_bag(q) for q in _runs_in(p)]
            if not found:
                raise _not_a_bag(p) if (p / 'manifest.json').is_file() else \
                    BagError(f'{p}: no bags in this directory')
            bags += found
        elif p.exists():
            raise BagError(f'{p}: not a bag (a bag is a directory with a metadata.yaml)')
        else:
            raise BagError(f'{p}: no such bag or directory')
    seen: dict = {}
    for bag in bags:
        key = ('path', bag.resolve())
        if key in seen:
            raise BagError(f'{seen[key]} and {bag} are the same bag, given twice')
        seen[key] = bag
        ident = run_identity(bag)
        if ident is None:
            continue
        if ident in seen:
            raise BagError(f'{seen[ident]} and {bag} hold the same run ({_describe(bag)}): '
                           f'one is a copy of the other; give only one')
        seen[ident] = bag
    return bags
