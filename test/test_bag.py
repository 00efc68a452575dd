"""The bag tools (nms bag info|export|repair, find_bags) on tiny bags written here as the
recorder writes them: rosbags' Writer, MCAP, version 9, the topics of nms_msgs_py.TOPICS
plus control and status, raw CDR from MultiArrayEncoder in message blocks, chunks closed
as the recorder's flush closes them, and a manifest with the orchestrator's fields."""

import json
from pathlib import Path
import shutil

import numpy as np
import pytest

from nms_msgs_py import CONTROL_TOPIC, EXPORT_COLUMNS, STATUS_TOPIC, TOPICS
from nms_msgs_py.cdr import MultiArrayEncoder
from nms_nodes import bag as B
from nms_nodes import cli

RATE_HZ = 500.0
#: records per message, as the graph sends them (the stick and the arm one by one)
BLOCKS = {'/nms/stick/state': 1, '/nms/arm/state': 1, '/nms/controller/state': 4,
          '/nms/pilot/command': 8, '/nms/display/state': 8}
T0_NS = 1_700_000_000_000_000_000


def make_records(n_ticks: int, recorded: int | None = None, seed: int = 1) -> dict:
    """{topic: (n, size) records} of a run of ``n_ticks``: every record planned, or the
    first ``recorded`` ticks of each topic (a run stopped early)."""
    rng = np.random.default_rng(seed)
    out = {}
    for tp in TOPICS:
        n = tp.records_per_run(n_ticks)
        n = n if recorded is None else min(recorded, n)
        recs = rng.standard_normal((n, tp.layout.size))
        recs[:, 0] = np.arange(n)
        recs[:, 1] = np.arange(n) / RATE_HZ
        out[tp.name] = recs
    return out


def _typestore():
    from rosbags.typesys import get_typestore, Stores
    global _TS
    _TS = _TS or get_typestore(Stores.ROS2_JAZZY)
    return _TS


_TS = None


def _string(text: str) -> bytes:
    ts = _typestore()
    return bytes(ts.serialize_cdr(ts.types['std_msgs/msg/String'](data=text),
                                  'std_msgs/msg/String'))


def messages(recs: dict, drop=()) -> list[tuple[int, str, bytes, np.ndarray]]:
    """[(log time ns, topic, raw CDR, records)] in the order the recorder receives them
    (by tick; a block when its last record is ready), less the messages whose first tick
    is in ``drop`` (lost on the way)."""
    out = []
    for tp in TOPICS:
        enc = MultiArrayEncoder(tp.layout.label, tp.layout.size)
        r, m = recs[tp.name], BLOCKS[tp.name]
        for k in range(0, len(r), m):
            block = r[k] if m == 1 else r[k:k + m]
            if k in drop:
                continue
            last = k + (len(block) if m > 1 else 1) - 1
            out.append((T0_NS + 1_000 + last * 1_000_000 + TOPICS.index(tp), tp.name,
                        enc(block), block.reshape(-1, tp.layout.size)))
    return sorted(out, key=lambda x: x[0])


def write_bag(bag: Path, msgs, chunk_every: int = 10) -> list[int]:
    """Write ``msgs`` (see :func:`messages`) with the recorder's writer settings, closing an
    MCAP chunk every ``chunk_every`` messages as the recorder's flush does; returns the
    number of data messages written when each chunk closed (the last one too)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    ts = _typestore()
    closed = []
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {tp.name: w.add_connection(tp.name, tp.msg_type, typestore=ts)
                 for tp in TOPICS + (CONTROL_TOPIC, STATUS_TOPIC)}
        w.write(conns[CONTROL_TOPIC.name], T0_NS, _string('{"cmd": "go", "run": 0}'))
        for i, (t, topic, raw, _) in enumerate(msgs):
            w.write(conns[topic], t, raw)
            if i % 7 == 0:
                w.write(conns[STATUS_TOPIC.name], t, _string('{"node": "recorder"}'))
            if (i + 1) % chunk_every == 0:
                w.storage.close_chunk()
                closed.append(i + 1)
    if len(msgs) % chunk_every:
        closed.append(len(msgs))  # the writer closes the last chunk
    return closed


def write_manifest(bag: Path, n_ticks: int, recs: dict, *, run: int = 0, seed: int = 1,
                   clock: str = 'lockstep', aborted: str | None = None, wall_s: float = 0.0612,
                   pid0: int = 4000, loop_timing: dict | None = None):
    """manifest.json with the fields of the orchestrator's _write_manifest (the recorder's
    topic report counts records)."""
    sim_s = n_ticks / RATE_HZ
    topics = {}
    for tp in TOPICS:
        n = len(recs[tp.name])
        exp = tp.records_per_run(n_ticks)
        topics[tp.name] = {'count': n, 'expected': exp, 'lost': max(exp - n, 0), 'gaps': 0,
                           'reordered': 0, 'bytes': 0, 'wall_rate_hz': None,
                           'rate_hz': n / sim_s}
    names = ('stick_servo', 'arm_plant', 'nms_controller', 'pilot_display', 'recorder')
    nodes = {n: {'name': n, 'pid': pid0 + i, 'exit_code': 0,
                 'stats': {'steps': n_ticks} if n == 'stick_servo' else None}
             for i, n in enumerate(names)}
    if loop_timing is not None:
        nodes['stick_servo']['stats']['period'] = loop_timing
    m = {'format': 'nms-run-manifest/1', 'software': {'nms': '0.1.0'},
         'experiment': 'roll_tracking', 'run': run, 'run_name': bag.name, 'seed': seed,
         'clock': clock, 'n_ticks': n_ticks, 'rate_hz': RATE_HZ,
         'measurement': {'start_s': 0.0, 'duration_s': sim_s}, 'wall_s': wall_s,
         'realtime_factor': sim_s / wall_s, 'nodes': nodes, 'topics': topics,
         'lost_messages': sum(t['lost'] for t in topics.values()),
         'loop_timing': loop_timing, 'cpus': {'layout': 'free'}, 'aborted': aborted,
         'aborted_at': 1.7e9 + 1.5 if aborted else None, 'faults': {},
         'config': {'experiment': {'stick': 1}, 'subject': {},
                    'subject_file': 'config/subjects/subject3_stick1.yaml',
                    'experiment_file': None, 'node_parameters': {}}}
    (bag / 'manifest.json').write_text(json.dumps(m, indent=1))
    return m


def write_run(bag: Path, n_ticks: int = 40, recorded: int | None = None, drop=(),
              chunk_every: int = 10, **manifest_kw) -> dict:
    """A run's bag and manifest; returns {topic: records in the bag}."""
    recs = make_records(n_ticks, recorded, seed=manifest_kw.get('seed', 1))
    msgs = messages(recs, drop)
    write_bag(bag, msgs, chunk_every)
    got = records_of(msgs)
    write_manifest(bag, n_ticks, got, **manifest_kw)
    return got


def experiment_dir(root: Path, runs: int = 3, n_ticks: int = 40) -> Path:
    """DIR/run01 ... as nms experiment writes them (seeds 1, 2, ...; one process set)."""
    for r in range(runs):
        write_run(root / f'run{r + 1:02d}', n_ticks, run=r, seed=r + 1, wall_s=0.05 + r * 1e-3)
    return root


def top_level_records(file: Path) -> list[tuple[int, int, int]]:
    """[(opcode, start, end)] of the records of an MCAP file's top level."""
    buf = file.read_bytes()
    pos, out = 8, []
    while pos + 9 <= len(buf):
        n = int.from_bytes(buf[pos + 1:pos + 9], 'little')
        out.append((buf[pos], pos, pos + 9 + n))
        pos += 9 + n
    return out


def kill(bag: Path, file: Path | None = None):
    """What a SIGKILLed recorder leaves: no metadata.yaml, the MCAP file cut in the middle of
    its last chunk (no summary, no footer)."""
    (bag / 'metadata.yaml').unlink()
    file = file or next(bag.glob('*.mcap'))
    chunks = [(a, b) for op, a, b in top_level_records(file) if op == 0x06]
    a, b = chunks[-1]
    with open(file, 'r+b') as f:
        f.truncate((a + b) // 2)


def records_of(msgs) -> dict:
    """{topic: records sorted by tick} of messages (see :func:`messages`)."""
    return B.by_tick({t: [m[3] for m in msgs if m[1] == t] for t in {m[1] for m in msgs}})


def strings(n_data: int) -> int:
    """Control and status messages :func:`write_bag` writes with ``n_data`` messages."""
    return 1 + len(range(0, n_data, 7))


def one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith('nms: error: ') and '\n' not in err, err
    return err


def assert_records_equal(got: dict, want: dict):
    assert sorted(got) == sorted(want)
    for topic, recs in want.items():
        np.testing.assert_array_equal(got[topic], recs)


# ------------------------------------------------------------------- 1: copies of a run
def test_repair_refuses_a_healthy_bag(tmp_path, capsys):
    """A healthy bag's 'repair' was a second bag of the same run beside it, which nms
    identify DIR then counted (4 runs of 3)."""
    d = experiment_dir(tmp_path / 'exp')
    assert cli.main(['bag', 'repair', str(d / 'run01')]) == 2
    line = one_line(capsys)
    assert str(d / 'run01') in line and 'healthy' in line
    assert sorted(p.name for p in d.iterdir()) == ['run01', 'run02', 'run03']
    assert B.find_bags([d]) == [d / 'run01', d / 'run02', d / 'run03']


@pytest.mark.parametrize('copy', ['run01-repaired', 'repaired/run01', 'elsewhere/run01'])
def test_two_bags_of_one_run_are_refused(tmp_path, capsys, copy):
    """A copy of a run (beside it, in repaired/, anywhere) and the run itself: find_bags and
    nms identify refuse with one line naming both, before anything is read or written."""
    d = experiment_dir(tmp_path / 'exp')
    shutil.copytree(d / 'run01', tmp_path / 'exp' / copy if not copy.startswith('else')
                    else tmp_path / copy)
    other = (d / copy) if not copy.startswith('else') else tmp_path / copy
    args = [d] if copy == 'run01-repaired' else [d, other]
    with pytest.raises(B.BagError) as exc:
        B.find_bags(args)
    msg = str(exc.value)
    assert '\n' not in msg and str(d / 'run01') in msg and str(other) in msg
    out = tmp_path / 'results.json'
    assert cli.main(['identify', 'roll-tracking', *map(str, args), '--out', str(out)]) == 2
    line = one_line(capsys)
    assert str(d / 'run01') in line and str(other) in line and 'same run' in line
    assert not out.exists()


def test_runs_of_other_configurations_are_not_copies(tmp_path):
    """Recordings that share run index, seed, processes and wall time (as runs written by
    a test helper may) but not their configuration are different runs."""
    d = experiment_dir(tmp_path / 'exp', runs=1)
    other = tmp_path / 'other' / 'run01'
    shutil.copytree(d / 'run01', other)
    m = B.manifest(other)
    m['config']['subject'] = {'K_p': 0.3}
    (other / 'manifest.json').write_text(json.dumps(m))
    assert B.find_bags([d, other.parent]) == [d / 'run01', other]


def test_same_bag_given_twice_is_refused(tmp_path):
    d = experiment_dir(tmp_path / 'exp')
    with pytest.raises(B.BagError, match='given twice'):
        B.find_bags([d, d / 'run02'])


def test_runs_of_other_recordings_are_not_copies(tmp_path):
    """Another experiment with the same seeds is other recordings (other processes and wall
    times): both are taken."""
    a = experiment_dir(tmp_path / 'a')
    b = tmp_path / 'b'
    for r in range(3):
        write_run(b / f'run{r + 1:02d}', run=r, seed=r + 1, wall_s=0.05 + r * 1e-3, pid0=9000)
    assert len(B.find_bags([a, b])) == 6


def test_a_repaired_copy_takes_the_place_of_its_dead_run(tmp_path, capsys):
    d = experiment_dir(tmp_path / 'exp')
    run = d / 'run02'
    shutil.rmtree(run)
    recs = make_records(40, seed=2)
    msgs = messages(recs)
    closed = write_bag(run, msgs, chunk_every=10)
    m = write_manifest(run, 40, recs, run=1, seed=2, wall_s=0.051)
    kill(run)
    # a dead run is never left out silently
    with pytest.raises(B.BagError, match=r'nms bag repair .*run02'):
        B.find_bags([d])
    assert cli.main(['bag', 'repair', str(run)]) == 0
    fixed = d / 'repaired' / 'run02'
    assert str(fixed) in capsys.readouterr().out
    assert B.find_bags([d]) == [d / 'run01', fixed, d / 'run03']
    assert closed[-2] < len(msgs)  # the last chunk is the one cut
    assert_records_equal(B.read_records(fixed), records_of(msgs[:closed[-2]]))
    mf = B.manifest(fixed)
    assert mf['repaired']['from'] == str(run) and 'ends before its footer' in \
        mf['repaired']['note']
    assert {k: v for k, v in mf.items() if k != 'repaired'} == m  # the same run
    assert B.run_identity(fixed) == B.run_identity(run)
    # the copy given besides the directory it stands in for is the same bag twice
    with pytest.raises(B.BagError, match='given twice'):
        B.find_bags([d, fixed])
    # the dead bag itself is refused, pointing at its copy; repairing again is refused
    with pytest.raises(B.BagError, match=f'repaired copy is {fixed}'):
        B.find_bags([run])
    with pytest.raises(B.BagError, match='exists already'):
        B.repair(run)
    listing = B.info(d)
    assert f'run02  bag not closed (recorder died); repaired copy {fixed}: ' in listing


def test_a_run_that_cannot_be_opened_is_read_from_its_repaired_copy(tmp_path):
    """metadata.yaml written but the MCAP file cut (no footer): the bag does not open, and
    the error says repair may recover it; repaired, the copy is read in the run's place."""
    d = experiment_dir(tmp_path / 'exp', runs=2)
    file = d / 'run02' / 'run02.mcap'
    chunks = [(a, b) for op, a, b in top_level_records(file) if op == 0x06]
    with open(file, 'r+b') as f:
        f.truncate(chunks[-1][1])  # after the last chunk: no summary, no footer
    with pytest.raises(B.BagError, match=f'nms bag repair {d / "run02"} may recover it'):
        B.read_records(d / 'run02')
    out, n, note = B.repair(d / 'run02')
    assert note.startswith('run02.mcap: ends before its footer')
    # cut after its last chunk: every record is recovered
    assert_records_equal(B.read_records(out), records_of(messages(make_records(40, seed=2))))
    assert B.find_bags([d]) == [d / 'run01', out]
    assert 'run02  bag damaged; repaired copy' in B.info(d)


def test_a_repaired_copy_of_a_healthy_run_is_not_taken(tmp_path):
    """A copy in DIR/repaired of a run whose own bag is healthy (made with --out, or by
    hand) is not read in its place; the listing shows it as a copy."""
    d = experiment_dir(tmp_path / 'exp', runs=2)
    shutil.copytree(d / 'run01', d / 'repaired' / 'run01')
    assert B.find_bags([d]) == [d / 'run01', d / 'run02']
    lines = B.info(d).splitlines()
    assert lines[3].startswith(f'Repaired copies in {d / "repaired"} that no run is read')
    assert lines[4].startswith('  run01') and lines[4].endswith('(the same run as run01: '
                                                                 'a copy)')


def test_repair_out_elsewhere_and_not_inside_the_bag(tmp_path):
    run = tmp_path / 'run01'
    write_run(run)
    kill(run)
    with pytest.raises(B.BagError, match='inside the bag'):
        B.repair(run, run / 'fixed')
    out, n, note = B.repair(run, tmp_path / 'mine' / 'run01')
    assert out == tmp_path / 'mine' / 'run01' and n > 0 and (out / 'metadata.yaml').is_file()


# --------------------------------------------------------------------- 2: split bags
def split_bag(bag: Path, msgs, names=('run01_0.mcap', 'run01_1.mcap')) -> list[list[int]]:
    """A bag of two MCAP files (rosbags' writer does not split): the messages in halves,
    each written as a bag and moved in, metadata.yaml listing both files."""
    import yaml
    half = len(msgs) // 2
    closed, metas = [], []
    for i, part in enumerate((msgs[:half], msgs[half:])):
        tmp = bag.parent / f'.part{i}'
        closed.append(write_bag(tmp, part, chunk_every=10))
        metas.append(yaml.safe_load((tmp / 'metadata.yaml').read_text()))
        bag.mkdir(exist_ok=True)
        (tmp / f'{tmp.name}.mcap').rename(bag / names[i])
        shutil.rmtree(tmp)
    info = metas[0]['rosbag2_bagfile_information']
    second = metas[1]['rosbag2_bagfile_information']
    info['relative_file_paths'] = list(names)
    info['files'] = [{**f, 'path': n} for f, n in zip(info['files'] + second['files'],
                                                      names)]
    info['message_count'] += second['message_count']
    for a, b in zip(info['topics_with_message_count'], second['topics_with_message_count']):
        assert a['topic_metadata']['name'] == b['topic_metadata']['name']
        a['message_count'] += b['message_count']
    end = second['starting_time']['nanoseconds_since_epoch'] + second['duration']['nanoseconds']
    info['duration']['nanoseconds'] = end - info['starting_time']['nanoseconds_since_epoch']
    (bag / 'metadata.yaml').write_text(yaml.safe_dump(metas[0]))
    return closed


def test_split_bag_is_read_whole(tmp_path, monkeypatch):
    recs = make_records(40)
    bag = tmp_path / 'run01'
    split_bag(bag, messages(recs))
    write_manifest(bag, 40, recs)
    monkeypatch.setattr(B, '_read_generic', None)  # the fast reader, over both files
    assert_records_equal(B.read_records(bag), recs)
    assert 'Files:             run01_0.mcap\n                   run01_1.mcap' in B.info(bag)


def test_repair_reads_every_file_of_a_split_bag(tmp_path):
    """Repair read only the first file of a bag split in several: the other files' records
    were lost from the copy."""
    recs = make_records(40)
    msgs = messages(recs)
    bag = tmp_path / 'run01'
    # names whose text order is not their split order
    closed = split_bag(bag, msgs, names=('run01_9.mcap', 'run01_10.mcap'))
    write_manifest(bag, 40, recs)
    kill(bag, bag / 'run01_10.mcap')
    out, n, note = B.repair(bag)
    half = len(msgs) // 2
    kept = closed[1][-2]  # of the second file's messages
    assert_records_equal(B.read_records(out), records_of(msgs[:half + kept]))
    assert f'run01_9.mcap: read to the end, {half + strings(half)} messages' in note
    assert 'run01_10.mcap: ends before its footer' in note
    assert n == half + strings(half) + kept + strings(kept)


# ------------------------------------------------------------------ 3: export's paths
def _unwritable(tmp_path) -> Path:
    """A directory where no file can be created, even by root (sysfs)."""
    d = tmp_path / 'ro'
    d.mkdir()
    d.chmod(0o555)
    import tempfile
    for cand in (d, Path('/sys')):
        try:
            tempfile.TemporaryFile(dir=cand).close()
        except OSError:
            return cand
    pytest.skip('no unwritable directory on this machine')


@pytest.mark.parametrize('case', ['missing_dir', 'extension', 'directory', 'parent_is_file',
                                  'unwritable'])
def test_export_path_mistakes_are_one_line(tmp_path, capsys, case):
    bag = tmp_path / 'run01'
    write_run(bag)
    (tmp_path / 'file').write_text('')
    (tmp_path / 'adir.npz').mkdir()
    out = {'missing_dir': tmp_path / 'missing_dir' / 'a.npz',
           'extension': tmp_path / 'a.txt',
           'directory': tmp_path / 'adir.npz',
           'parent_is_file': tmp_path / 'file' / 'a.csv',
           'unwritable': _unwritable(tmp_path) / 'nms-export-test.csv'}[case]
    before = set(out.parent.iterdir()) if out.parent.is_dir() else None
    assert cli.main(['bag', 'export', str(bag), '--out', str(out)]) == 2
    assert str(out) in one_line(capsys)
    if before is not None:
        assert set(out.parent.iterdir()) == before  # nothing left behind


# ------------------------------------------------------------------------ 6: units
def test_exports_carry_units(tmp_path):
    bag = tmp_path / 'run01'
    recs = write_run(bag)
    names = [c for c, _, _ in EXPORT_COLUMNS]
    units = {'t': 's', 'x_s': 'rad', 'xd_s': 'rad/s', 'm_s': 'Nm', 'x_l': 'rad',
             'x_t': 'rad', 'x_li': 'rad', 'q_f': '1', 'q_n': '1', 'q_m': '1', 'phi': 'rad',
             'e': 'rad', 'i_1': 'Nm', 'i_2': 'rad'}
    assert B.column_units() == units
    csv = B.export(bag, tmp_path / 's.csv')
    lines = csv.read_text().splitlines()
    assert lines[0] == ','.join(names)
    # numbers only below the header: a plain table tool reads every column as numbers
    assert all(not ln.startswith('#') for ln in lines[1:])
    side = json.loads(csv.with_suffix('.units.json').read_text())
    assert side == units and list(side) == names
    sig = B.signals(bag)
    n = len(recs['/nms/arm/state'])  # the shortest topic
    a = np.loadtxt(csv, delimiter=',', skiprows=1)
    assert a.shape == (n, len(names))
    np.testing.assert_array_equal(a, np.column_stack([sig[c] for c in names]))
    g = np.genfromtxt(csv, delimiter=',', names=True)
    assert list(g.dtype.names) == names and len(g) == n
    import pandas as pd
    df = pd.read_csv(csv)  # the README's one line
    assert list(df.columns) == names and all(df[c].dtype.kind == 'f' or df[c].dtype.kind == 'i'
                                             for c in names)
    z = np.load(B.export(bag, tmp_path / 's.npz'))
    assert sorted(z.files) == sorted(names + ['units'])
    assert dict(z['units']) == units and [c for c, _ in z['units']] == names
    for c in names:
        np.testing.assert_array_equal(z[c], sig[c])
    np.testing.assert_array_equal(z['x_s'], recs['/nms/stick/state'][:n, 2])


# -------------------------------------------------------------------------- 4: info
def test_info_of_an_aborted_run_separates_lost_from_not_produced(tmp_path):
    """An aborted run reported every tick it never ran as lost ('lost: 21817 records')."""
    bag = tmp_path / 'run01'
    write_run(bag, n_ticks=100, recorded=30, aborted='stick_servo stopped responding')
    text = B.info(bag)
    assert 'Status:            ABORTED at ' in text and 'stick_servo stopped' in text
    planned = sum(tp.records_per_run(100) for tp in TOPICS)
    assert f'Records:           150 records recorded of {planned} planned' in text
    assert 'Lost:              0 records' in text
    assert f'Not produced:      {planned - 150} records (after the last tick received: ' \
        'the run stopped early)' in text
    assert ('Topic: /nms/stick/state | Type: std_msgs/msg/Float64MultiArray | Count: 30 '
            'messages | Size: ') in text
    assert 'Records: 30 recorded, 101 planned, 0 lost, 71 not produced' in text
    # the controller's blocks: 8 messages of 4 records (the last one of 2)
    assert ('/nms/controller/state | Type: std_msgs/msg/Float64MultiArray | Count: 8 '
            'messages') in text
    assert 'Records: 30 recorded, 100 planned, 0 lost, 70 not produced' in text
    assert 'Speed:             n/a (aborted' in text and 'x real time' not in text


def test_info_counts_gaps_as_lost(tmp_path):
    bag = tmp_path / 'run01'
    write_run(bag, n_ticks=40, drop=(8, 16))  # two blocks of 8 of the pilot and the display
    text = B.info(bag)
    assert 'Lost:              44 records' in text  # 2 + 2 records, 2 blocks of 4, 2 x 2 of 8
    assert 'Records: 39 recorded, 41 planned, 2 lost, 0 not produced' in text  # stick
    assert 'Records: 25 recorded, 41 planned, 16 lost, 0 not produced' in text  # display
    assert 'Not produced:      0 records' in text


def test_info_of_a_real_time_run_gives_loop_quality(tmp_path):
    lt = {'nominal_ms': 2.0, 'p50_ms': 2.0, 'jitter_p50_ms': 0.011, 'jitter_p99_ms': 0.234,
          'jitter_max_ms': 3.5, 'missed_cycles': 2, 'missed_at': []}
    bag = tmp_path / 'run01'
    write_run(bag, n_ticks=40, clock='realtime', loop_timing=lt)
    text = B.info(bag)
    assert 'Clock:             real time, 40 ticks planned at 500 Hz = 0.080 s' in text
    assert ('Loop quality:      2 missed cycles of 40 cycles (5.00 %); period jitter p99 '
            '0.234 ms, p50 0.011 ms, max 3.500 ms; nominal period 2.000 ms') in text
    assert 'Speed' not in text and 'real time (' not in text


def test_info_of_a_lockstep_run_gives_its_speed(tmp_path):
    bag = tmp_path / 'run01'
    write_run(bag, n_ticks=40, wall_s=0.04)
    text = B.info(bag)
    assert 'Speed:             2.00x real time (0.080 s simulated in 0.040 s wall clock)' \
        in text
    assert 'Loop quality' not in text
    assert 'Not produced:      0 records (the run ran to its end)' in text
    for label, unit in (('Bag size', 'bytes'), ('Duration', ' s '), ('Messages', 'messages'),
                        ('Records', 'records'), ('Lost', 'records'),
                        ('Not produced', 'records')):
        line = next(ln for ln in text.splitlines() if ln.startswith(label + ':'))
        assert unit in line, line
    assert 'Status:            ran to its end' in text


# ------------------------------------------------------------- 5: experiment directory
def test_info_on_an_experiment_directory_lists_its_runs(tmp_path):
    d = tmp_path / 'exp'
    write_run(d / 'run01', n_ticks=40)
    write_run(d / 'run02', n_ticks=40, recorded=10, run=1, seed=2, aborted='e-stop')
    write_run(d / 'run03', n_ticks=40, run=2, seed=3)
    kill(d / 'run03')
    (d / 'run04').mkdir()  # aborted before anything was recorded: its manifest only
    write_manifest(d / 'run04', 40, make_records(40, 0), run=3, seed=4, aborted='timed out')
    for sub in ('params', 'logs'):
        (d / sub).mkdir()
    text = B.info(d)
    lines = text.splitlines()
    assert lines[0].startswith(f'Experiment directory: {d} (4 runs')
    assert 'repair' not in lines[0]
    assert lines[1].startswith('  run01') and '202 of 202 planned records, 0 lost; ran to ' \
        'its end' in lines[1]
    assert lines[2].startswith('  run02') and '50 of 202 planned records, 0 lost, 152 not ' \
        'produced; ABORTED: e-stop' in lines[2]
    assert lines[3].startswith('  run03') and f'nms bag repair {d / "run03"}' in lines[3]
    assert lines[4] == '  run04  no bag (nothing recorded); ABORTED: timed out'
    assert len(lines) == 5
    with pytest.raises(B.BagError, match='run04: a run with no bag: nothing was recorded '
                       r'\(aborted: timed out\)'):
        B.find_bags([d / 'run01', d / 'run02', d / 'run04'])
    # a bag command that needs one bag says what the directory is
    with pytest.raises(B.BagError, match='an experiment directory') as exc:
        B.signals(d)
    assert 'repair' not in str(exc.value)


# ------------------------------------------------------------------ reader integrity
def test_a_topic_with_another_topics_records_is_an_error(tmp_path):
    """Records of the stick's layout on the arm's topic were taken as arm records (or made
    numpy fail on the mixed widths)."""
    recs = make_records(20)
    msgs = messages(recs)
    enc = MultiArrayEncoder(TOPICS[0].layout.label, TOPICS[0].layout.size)
    i = next(k for k, m in enumerate(msgs) if m[1] == '/nms/arm/state')
    msgs[i] = (msgs[i][0], '/nms/arm/state', enc(recs['/nms/stick/state'][0]), None)
    write_bag(tmp_path / 'bag', msgs)
    with pytest.raises(B.BagError, match='/nms/arm/state: records of .nms/stick_state/1.'):
        B.read_records(tmp_path / 'bag')


def test_messages_missing_from_the_storage_are_an_error(tmp_path):
    """metadata.yaml counts the messages of each topic; a storage file with fewer (here, a
    channel record damaged so its messages belong to no topic) was read as if complete."""
    bag = tmp_path / 'bag'
    write_bag(bag, messages(make_records(20)))
    file = next(bag.glob('*.mcap'))
    buf = bytearray(file.read_bytes())
    at = buf.index(b'/nms/display/state')
    buf[at + 1:at + 4] = b'xxx'
    file.write_bytes(bytes(buf))
    with pytest.raises(B.BagError, match='/nms/display/state: 0 messages in the storage, '
                       'metadata.yaml counts 3'):
        B.read_records(bag)
