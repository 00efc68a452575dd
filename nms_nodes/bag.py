"""Reading nms bags: records per topic, aligned signals, export and summary (no ROS import)."""

from __future__ import annotations

import json
from pathlib import Path
import struct

import numpy as np

from nms_msgs_py import EXPORT_COLUMNS, LAYOUTS
from nms_msgs_py.cdr import multiarray_data, multiarray_header
from nms_msgs_py.convert import signals_from_records
from nms_nodes.errors import BagError, CdrError, RecordsError


def _reader(path: Path):
    from rosbags.rosbag2 import Reader
    from rosbags.rosbag2.errors import ReaderError
    path = Path(path)
    if not path.exists():
        raise BagError(f'{path}: no such bag')
    if not (path / 'metadata.yaml').is_file():
        raise BagError(f'{path}: no metadata.yaml (not a rosbag2 bag, or its recorder died: '
                       f'try nms bag repair {path})')
    try:
        reader = Reader(path)
        reader.open()
    except (ReaderError, OSError, KeyError, ValueError) as exc:
        raise BagError(f'{path}: cannot open bag: ' + (str(exc).strip().splitlines() or ['?'])[0])
    return reader


MULTIARRAY = 'std_msgs/msg/Float64MultiArray'
_MAGIC = b'\x89MCAP0\r\n'
_U16, _U32, _U64 = (struct.Struct(f).unpack_from for f in ('<H', '<I', '<Q'))


def read_records(path: Path, topics=None) -> dict[str, np.ndarray]:
    """{topic: (n, layout size) records sorted by tick} for every nms data topic in the bag
    (or only ``topics``).

    Uncompressed MCAP files (what the recorder writes) are scanned here and their records
    gathered with numpy, a few us per message; anything else (another storage, compressed
    chunks) is read through rosbags, which parses each message in Python (~20 us): a 97 s
    run at 500 Hz has ~100 000 messages.
    """
    reader = _reader(path)
    try:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        wanted = {c.topic for c in conns if c.msgtype == MULTIARRAY}
        # the storage files (decompressed ones where the bag is compressed per file); with
        # compressed messages, only rosbags knows how to get their bytes
        files = [getattr(st, 'path', None) for st in getattr(reader.storage, 'storages', [])]
        rows = None
        if (files and reader.compression_mode != 'message'
                and all(f is not None and Path(f).suffix == '.mcap' for f in files)):
            try:
                rows = _read_mcap(path, files, wanted)
            except OSError as exc:
                raise BagError(f'{path}: cannot read: {exc.strerror or exc}')
        if rows is None:
            rows = _read_generic(path, reader, conns)
    finally:
        reader.close()
    return by_tick(rows)


def by_tick(rows: dict[str, list]) -> dict[str, np.ndarray]:
    """{topic: blocks of records} -> {topic: (n, size) records sorted by tick}."""
    out = {}
    for topic, recs in rows.items():
        arr = np.concatenate(recs)
        out[topic] = arr[np.argsort(arr[:, 0], kind='stable')]
    return out


def _records(path, topic: str, label: str, data: np.ndarray) -> np.ndarray:
    """(n, size) records from the doubles of messages with this label (one or a block)."""
    size = LAYOUTS[label].size if label in LAYOUTS else 0
    if not size or not data.size or data.size % size:
        raise BagError(f'{path}: {topic}: not an nms record ({label!r})')
    return data.reshape(-1, size)


def _message_records(path, topic: str, raw) -> np.ndarray:
    """The records of one serialised message, parsed on its own."""
    try:
        label, data = multiarray_data(raw)
    except CdrError as exc:
        raise BagError(f'{path}: {topic}: corrupt message: {exc}')
    return _records(path, topic, label, data)


def _read_generic(path, reader, conns) -> dict[str, list]:
    rows: dict[str, list] = {}
    try:
        for conn, _, raw in reader.messages(connections=conns):
            if conn.msgtype != MULTIARRAY:
                continue
            rows.setdefault(conn.topic, []).append(_message_records(path, conn.topic, raw))
    except BagError:
        raise
    except Exception as exc:  # storage-level corruption surfaces as various errors
        raise BagError(f'{path}: cannot read messages: '
                       + (str(exc).strip().splitlines() or ['?'])[0])
    return rows


def _read_mcap(path, files, wanted: set[str]) -> dict[str, list] | None:
    """Records of the ``wanted`` topics from uncompressed MCAP files, or None where a file
    is not one (then rosbags reads the bag)."""
    rows: dict[str, list] = {}
    for file in files:
        buf = Path(file).read_bytes()
        scan = _scan_mcap(buf)
        if scan is None:
            return None
        u8 = np.frombuffer(buf, np.uint8)
        for topic, (offs, lens) in scan.items():
            if topic in wanted:
                rows.setdefault(topic, []).extend(_gather(path, topic, buf, u8, offs, lens))
    return rows


def _scan_mcap(buf: bytes) -> dict[str, tuple[np.ndarray, np.ndarray]] | None:
    """{topic: (payload offsets, payload lengths)} of the CDR messages of an MCAP file
    (https://mcap.dev/spec) on Float64MultiArray channels; None if the file has compressed
    chunks or is not well formed to its data end."""
    if buf[:8] != _MAGIC:
        return None
    schemas: dict[int, str] = {}
    topic_of: dict[int, str] = {}
    msgs: dict[int, tuple[list, list]] = {}

    def string(pos):
        (n,) = _U32(buf, pos)
        return buf[pos + 4:pos + 4 + n].decode('utf-8', 'replace'), pos + 4 + n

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
                (cid,) = _U16(buf, c)
                lst = msgs.get(cid) or msgs.setdefault(cid, ([], []))
                lst[0].append(c + 22)
                lst[1].append(n - 22)
            elif op == 0x06 and top:  # chunk: times, size, crc, compression, records
                comp, r = string(c + 28)
                if comp:
                    return False
                (rn,) = _U64(buf, r)
                if not scan(r + 8, r + 8 + rn, False):
                    return False
            elif op == 0x04:  # channel: id, schema id, topic, encoding, metadata
                (cid, sid) = struct.unpack_from('<HH', buf, c)
                topic, r = string(c + 4)
                enc, _ = string(r)
                if enc == 'cdr' and schemas.get(sid) == MULTIARRAY:
                    topic_of[cid] = topic
            elif op == 0x03:  # schema: id, name, ...
                schemas[_U16(buf, c)[0]] = string(c + 2)[0]
            elif op == 0x0F and top:  # data end: the summary section follows
                return True
        return not top

    try:
        if not scan(8, len(buf), True):
            return None
    except (struct.error, IndexError):
        return None
    return {topic_of[cid]: (np.array(o, np.int64), np.array(n, np.int64))
            for cid, (o, n) in msgs.items() if cid in topic_of}


def _gather(path, topic, buf, u8, offs, lens) -> list[np.ndarray]:
    """Records of one topic: messages of one length whose CDR headers are the same bytes
    (the recorder's messages of one layout) have their doubles at one offset and are
    gathered at once; any other message is parsed on its own."""
    out = []
    for n in np.unique(lens):
        sel = offs[lens == n]
        if np.any(sel + n > len(buf)) or n < 12:
            raise BagError(f'{path}: {topic}: corrupt message')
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
    topics = {tp for c, tp, _ in EXPORT_COLUMNS if columns is None or c in columns}
    recs = read_records(path, topics)
    if not recs:
        raise BagError(f'{path}: no nms data topics in this bag')
    try:
        return signals_from_records(recs, columns)
    except RecordsError as exc:
        raise BagError(f'{path}: {exc}')


def export(path: Path, out: Path) -> Path:
    """Write the signals as .npz (arrays by name) or .csv (header row)."""
    sig = signals(path)
    out = Path(out)
    if out.suffix == '.npz':
        np.savez(out, **sig)
    elif out.suffix == '.csv':
        names = [c for c, _, _ in EXPORT_COLUMNS]
        np.savetxt(out, np.column_stack([sig[c] for c in names]), delimiter=',',
                   header=','.join(names), comments='', fmt='%.17g')
    else:
        raise BagError(f'{out}: output must end in .npz or .csv')
    return out


def manifest(path: Path) -> dict | None:
    mf = Path(path) / 'manifest.json'
    if not mf.is_file():
        return None
    try:
        return json.loads(mf.read_text())
    except ValueError as exc:
        raise BagError(f'{mf}: not valid JSON: {exc}')


def info(path: Path) -> str:
    """Human-readable summary: topics, counts, time span, and the manifest's key facts."""
    reader = _reader(path)
    try:
        lines = [f'bag:      {path}',
                 f'duration: {reader.duration * 1e-9:.3f} s (wall clock of recording)',
                 f'messages: {reader.message_count}', 'topics:']
        for conn in sorted(reader.connections, key=lambda c: c.topic):
            lines.append(f'  {conn.topic:28s} {conn.msgtype:34s} {conn.msgcount:8d}')
    finally:
        reader.close()
    m = manifest(path)
    if m:
        lines += [f'run:      {m["run_name"]} (seed {m["seed"]}, clock {m["clock"]}, '
                  f'{m["n_ticks"]} ticks at {m["rate_hz"]:g} Hz)',
                  f'subject:  {m["config"]["subject_file"]}, '
                  f'stick {m["config"]["experiment"]["stick"]}',
                  f'lost:     {m["lost_messages"]} records',
                  f'speed:    {m["realtime_factor"]:.2f}x real time' if m.get('realtime_factor')
                  else 'speed:    n/a']
        if m.get('loop_timing'):
            lt = m['loop_timing']
            lines.append(f'timing:   period jitter p50 {lt["jitter_p50_ms"]:.3f} ms, '
                         f'p99 {lt["jitter_p99_ms"]:.3f} ms, max {lt["jitter_max_ms"]:.3f} ms, '
                         f'{lt["missed_cycles"]} missed cycles')
        if m.get('aborted'):
            lines.append(f'ABORTED:  {m["aborted"]}')
    return '\n'.join(lines)


def repair(path: Path, out: Path | None = None) -> tuple[Path, int, str]:
    """Rewrite a bag whose recorder died from its complete MCAP chunks.

    A killed recorder leaves no metadata.yaml and no MCAP footer; the mcap StreamReader
    still reads every complete record, which are written into a new, valid bag (the
    incomplete last chunk, at most ~0.25 s of data, is lost). The manifest is copied with a
    ``repaired`` note. Returns (new bag, messages recovered, note).
    """
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import get_typestore, Stores
    path = Path(path)
    files = sorted(path.glob('*.mcap'))
    if not files:
        raise BagError(f'{path}: no .mcap file to repair')
    out = Path(out) if out else path.with_name(path.name + '-repaired')
    if out.exists():
        raise BagError(f'{out}: exists already; choose another --out')
    schemas, channels, msgs = {}, {}, []
    stopped = 'read to the end'
    with open(files[0], 'rb') as f:
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    msgs.append((rec.channel_id, rec.log_time, rec.data))
        except Exception as exc:  # the truncated tail: stop at the last complete record
            stopped = f'stopped at a damaged record ({type(exc).__name__})'
    if not channels:
        raise BagError(f'{files[0]}: no readable channels (not an MCAP bag, or empty)')
    ts = get_typestore(Stores.ROS2_JAZZY)
    with Writer(out, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}
        for cid, ch in channels.items():
            msgtype = schemas[ch.schema_id].name if ch.schema_id in schemas else None
            if msgtype not in ts.types:
                raise BagError(f'{files[0]}: unknown message type {msgtype!r} on {ch.topic}')
            conns[cid] = w.add_connection(ch.topic, msgtype, typestore=ts)
        for cid, t, data in sorted(msgs, key=lambda m: m[1]):
            w.write(conns[cid], t, data)
    note = f'{stopped}; {len(msgs)} messages'
    m = manifest(path) if (path / 'manifest.json').is_file() else None
    if m is not None:
        m['repaired'] = {'from': str(path), 'note': note}
        (out / 'manifest.json').write_text(json.dumps(m, indent=1))
    return out, len(msgs), note


def find_bags(paths) -> list[Path]:
    """Bag directories from arguments that are bags or directories holding bags."""
    bags = []
    for p in map(Path, paths):
        if (p / 'metadata.yaml').is_file():
            bags.append(p)
        elif p.is_dir():
            found = sorted(q.parent for q in p.glob('*/metadata.yaml'))
            if not found:
                raise BagError(f'{p}: no bags in this directory')
            bags += found
        else:
            raise BagError(f'{p}: no such bag or directory')
    return bags
