"""End-to-end tests of the roll-tracking node graph: separate processes, real DDS, bags."""

import html
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from nms_msgs_py import EXPORT_COLUMNS, PILOT_COMMAND, topic_by_name, TOPICS
from nms_nodes import bag as B
from nms_nodes.graph import reference_simulation
from nms_nodes.science.closed_form import H_e_H_x
from nms_nodes.science.describing import estimate
from nms_nodes.science.multisine import spec_i1, spec_i2

pytestmark = pytest.mark.ros
CMD = '/nms/pilot/command'


def nms(*args, timeout=600):
    """Run the CLI as a user would; returns the CompletedProcess."""
    return subprocess.run([sys.executable, '-m', 'nms_nodes.cli', *args], capture_output=True,
                          text=True, timeout=timeout)


def experiment(out, domain_id, *sets, timeout=600):
    args = ['experiment', '--out', str(out), '--set', f'domain_id={domain_id}']
    for s in sets:
        args += ['--set', s]
    res = nms(*args, timeout=timeout)
    assert res.returncode == 0, res.stderr + res.stdout
    return res


SHORT = ('runs=2', 'run_in_s=1.0', 'measure_s=2.0')


@pytest.fixture(scope='module')
def short_runs(tmp_path_factory):
    """Two short lock-step runs (seeds 1 and 2), remnant on."""
    out = tmp_path_factory.mktemp('short')
    res = experiment(out, 90 + (id(out) % 5), *SHORT)
    return out, res


def test_runs_are_bags_with_manifest(short_runs):
    out, res = short_runs
    assert 'run 2/2' in res.stdout and 'run02' in res.stdout
    for name in ('run01', 'run02'):
        bag = out / name
        assert (bag / 'metadata.yaml').is_file()
        m = json.loads((bag / 'manifest.json').read_text())
        assert m['clock'] == 'lockstep' and m['n_ticks'] == 1500
        assert m['lost_messages'] == 0
        assert set(m['nodes']) == {'stick_servo', 'arm_plant', 'nms_controller',
                                   'pilot_display', 'recorder'}
        # every process exited cleanly: no orphans, no crash
        assert all(n['exit_code'] == 0 for n in m['nodes'].values()), m['nodes']
        assert m['topics']['/nms/stick/state']['count'] == 1501
        assert m['topics']['/nms/arm/state']['count'] == 1500
        # a topic's rate: its records per simulated second
        assert m['topics']['/nms/arm/state']['rate_hz'] == pytest.approx(500.0, rel=1e-12)
        assert m['config']['experiment']['subject'] == 'subject3'
        assert m['config']['subject']['K_p'] == 0.52
        assert m['software']['nms']
        # lock-step: the loop's nodes in the stick's process (process_layout: loop), on one
        # CPU, the recorder and the orchestrator on the others
        pid = m['nodes']['stick_servo']['pid']
        for n in ('arm_plant', 'nms_controller', 'pilot_display'):
            assert m['nodes'][n]['pid'] == pid
            assert m['nodes'][n]['stats']['scheduling'] == 'in the stick_servo process'
        assert m['nodes']['recorder']['pid'] != pid
        cpus = m['cpus']
        if len(os.sched_getaffinity(0)) > 1:
            assert cpus['layout'] == 'loop_core' and len(cpus['stick_servo']) == 1
            assert set(cpus) == {'layout', 'stick_servo', 'recorder', 'orchestrator'}, cpus
            for n in ('recorder', 'orchestrator'):
                assert not set(cpus[n]) & set(cpus['stick_servo']), cpus
        end = m['nodes']['stick_servo']['stats']['end_state']  # each run ends safe, at rest
        assert end['safe'] and abs(end['xd_s']) < 1e-3
    # every state transition of every node is in its log (its process's: the loop's
    # nodes share the stick's), in order
    for node in ('stick_servo', 'arm_plant', 'nms_controller', 'pilot_display'):
        log = '\n'.join(ln for ln in (out / 'logs' / 'stick_servo.log').read_text()
                        .splitlines() if f'[{node}]:' in ln)
        steps = ['connecting -> ready', 'ready -> armed (run 1)', 'armed -> running (run 1)',
                 'running -> done (run 1)', 'done -> armed (run 2)', 'running -> done (run 2)']
        at = [log.find(f'state {t}') for t in steps]
        assert -1 not in at and at == sorted(at), (node, log)


def test_bag_readable_by_anyreader_and_mcap(short_runs):
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import get_typestore, Stores
    bag = short_runs[0] / 'run01'
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        conns = [c for c in reader.connections if c.topic == '/nms/arm/state']
        msgs = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(conns)]
    assert len(msgs) == 1500
    assert msgs[0].layout.dim[0].label == 'nms/arm_state/1'
    assert msgs[10].data[0] == 10.0
    with open(next(bag.glob('*.mcap')), 'rb') as f:
        summary = make_reader(f).get_summary()
    topics = {ch.topic for ch in summary.channels.values()}
    assert {'/nms/stick/state', '/nms/display/state', '/nms/control'} <= topics


def test_graph_reproduces_reference(short_runs):
    """Lock-step graph == in-process reference (the same cores from the manifest's node
    parameters and seed, records in the run's blocks) bit for bit, every record of every
    topic."""
    for name in ('run01', 'run02'):
        bag = short_runs[0] / name
        m = B.manifest(bag)
        ref = reference_simulation(m['config']['node_parameters'], m['n_ticks'], m['seed'],
                                   m['config']['experiment']['block_ticks'])
        got = B.read_records(bag)
        assert set(ref) == set(got) == {tp.name for tp in TOPICS}
        for topic, r in ref.items():
            assert r.shape == (topic_by_name(topic).records_per_run(m['n_ticks']),
                               topic_by_name(topic).layout.size), topic
            np.testing.assert_array_equal(got[topic], r, err_msg=f'{name} {topic}')


def test_recorder_bags_take_the_fast_reader(short_runs, monkeypatch):
    """The recorder's bags are read by the MCAP scan, to the same records as rosbags."""
    bag = short_runs[0] / 'run01'
    reader = B._reader(bag)
    try:
        slow, _ = B._read_generic(bag, reader, reader.connections)
    finally:
        reader.close()

    def fail(*args):
        raise AssertionError('rosbags path taken')
    monkeypatch.setattr(B, '_read_generic', fail)
    got, slow = B.read_records(bag), B.by_tick(slow)
    assert set(got) == set(slow)
    for topic, recs in slow.items():
        np.testing.assert_array_equal(got[topic], recs)


def test_seed_changes_remnant_only(short_runs):
    """Runs 1 and 2 differ in their seed: both disturbances are the same to the bit, the
    remnant r differs (motor noise is off), and through it the pilot's x_t."""
    runs = [short_runs[0] / name for name in ('run01', 'run02')]
    assert [B.manifest(r)['seed'] for r in runs] == [1, 2]
    assert B.manifest(runs[0])['config']['node_parameters']['nms_controller'][
        'motor_noise_std'] == 0.0
    s1, s2 = (B.signals(r) for r in runs)
    np.testing.assert_array_equal(s1['i_1'], s2['i_1'])
    np.testing.assert_array_equal(s1['i_2'], s2['i_2'])
    r1, r2 = (B.read_records(r, {CMD})[CMD][:, PILOT_COMMAND.index['r']] for r in runs)
    assert np.std(r1) > 1e-3 and np.max(np.abs(r1 - r2)) > 1e-3
    assert np.max(np.abs(s1['x_t'] - s2['x_t'])) > 1e-4


def test_lockstep_is_deterministic(short_runs, tmp_path, domain_id):
    """A second experiment with the same seed gives bit-identical data."""
    experiment(tmp_path / 'again', domain_id, 'runs=1', 'run_in_s=1.0', 'measure_s=2.0')
    a = B.read_records(short_runs[0] / 'run01')
    b = B.read_records(tmp_path / 'again' / 'run01')
    assert set(a) == set(b) == {tp.name for tp in TOPICS}
    for topic in a:
        np.testing.assert_array_equal(a[topic], b[topic])


def test_export_npz_and_csv(short_runs, tmp_path):
    """nms bag export writes every export column, one row per tick, as .npz (with the
    columns' units) and as .csv; both hold exactly the bag's signals."""
    bag = short_runs[0] / 'run01'
    res = nms('bag', 'export', str(bag), '--out', str(tmp_path / 's.npz'))
    assert res.returncode == 0, res.stderr
    z = np.load(tmp_path / 's.npz')
    names = [c for c, _, _ in EXPORT_COLUMNS]
    assert sorted(z.files) == sorted(names + ['units'])
    assert [c for c, _ in z['units']] == names
    assert all(z[n].shape == (1500,) for n in names)
    np.testing.assert_allclose(np.diff(z['t']), 0.002, atol=1e-12)
    res = nms('bag', 'export', str(bag), '--out', str(tmp_path / 's.csv'))
    assert res.returncode == 0, res.stderr
    csv = np.genfromtxt(tmp_path / 's.csv', delimiter=',', names=True)
    assert list(csv.dtype.names) == names and len(csv) == 1500
    sig = B.signals(bag)
    for n in names:  # %.17g: the csv's text gives back the doubles
        np.testing.assert_array_equal(z[n], sig[n], err_msg=n)
        np.testing.assert_array_equal(csv[n], sig[n], err_msg=n)


def test_bag_info(short_runs):
    """nms bag info on a run: ran to its end, every planned record of every topic recorded,
    none lost."""
    res = nms('bag', 'info', str(short_runs[0] / 'run01'))
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    for line in ('Status:            ran to its end',
                 'Records:           7502 records recorded of 7502 planned (5 data topics)'):
        assert line in lines, res.stdout
    assert any(ln.startswith('Lost:              0 records') for ln in lines), res.stdout
    for tp in TOPICS:
        n = tp.records_per_run(1500)
        row = [ln for ln in lines if f'Topic: {tp.name} |' in ln]
        assert len(row) == 1, res.stdout
        assert row[0].endswith(f'Records: {n} recorded, {n} planned, 0 lost, 0 not produced')


def test_realtime_holds_rate(tmp_path, domain_id):
    """Real time with the shipped guards and layout: the model subject's nodes run in the
    stick's process and close the loop in its tick, its data go out from a thread of
    their own; paced by the wall clock."""
    experiment(tmp_path, domain_id, 'runs=1', 'clock=realtime', 'run_in_s=0.5',
               'measure_s=3.0')
    m = B.manifest(tmp_path / 'run01')
    assert m['lost_messages'] == 0
    lt = m['loop_timing']
    assert lt['nominal_ms'] == pytest.approx(2.0)
    assert lt['p50_ms'] == pytest.approx(2.0, abs=0.05)
    # every missed cycle is given with its times, for bench/probe.py to attribute
    assert len(lt['missed_at']) == min(lt['missed_cycles'], 1000)
    for miss in lt['missed_at']:
        assert miss['end_s'] - miss['start_s'] > 1.5 * 0.002, miss
        assert isinstance(miss['moment_late'], bool), miss
    # paced by the wall clock: 3.5 s of experiment take about 3.5 s (and the stick's brake
    # to rest on the wire); realtime_factor is lock-step's figure only
    assert m['realtime_factor'] is None
    assert 0.8 < m['n_ticks'] / m['rate_hz'] / m['wall_s'] < 1.05
    # auto layout in real time: the OS places the processes (loop_core trips the rate guard
    # at 1 kHz: the arm cannot run while the stick polls for its tick)
    assert m['cpus']['layout'] == 'free'
    # the loop closes in the stick's process: no moment was ever late, and every record
    # and status of the process went out from the publish thread
    assert lt['late_ticks'] == 0, lt
    nodes = m['nodes']
    assert nodes['stick_servo']['stats']['scheduling'].startswith(('SCHED_FIFO', 'SCHED_OTHER'))
    for n in ('arm_plant', 'nms_controller', 'pilot_display'):
        assert nodes[n]['pid'] == nodes['stick_servo']['pid'], n
        assert nodes[n]['stats']['scheduling'] == 'in the stick_servo process', n
    assert nodes['recorder']['pid'] != nodes['stick_servo']['pid']
    pt = nodes['stick_servo']['stats']['publish_thread']
    # (one message per stick state, the others' blocks and the statuses besides)
    assert pt['errors'] == 0
    assert pt['sent'] > nodes['stick_servo']['stats']['published']['/nms/stick/state']


def test_bad_experiment_is_one_line_exit_2(tmp_path):
    res = nms('experiment', '--out', str(tmp_path / 'o'), '--set', 'stick=4')
    assert res.returncode == 2
    assert res.stderr.strip().count('\n') == 0 and 'stick=4' in res.stderr
    assert not (tmp_path / 'o').exists()


@pytest.mark.slow
def test_noise_free_describing_functions_match_closed_form(tmp_path, domain_id):
    """Full-length default run through the graph, remnant off: H_e and H_x from the exported
    signals within 1 % and 1 deg of SPEC A2-A4 closed form above 1 rad/s."""
    experiment(tmp_path, domain_id, 'runs=1', 'remnant=false', timeout=900)
    m = B.manifest(tmp_path / 'run01')
    assert m['lost_messages'] == 0 and m['n_ticks'] == 48460
    sig = B.signals(tmp_path / 'run01')
    n0 = int(round(m['measurement']['start_s'] * m['rate_hz']))
    win = {k: v[n0:n0 + 40960] for k, v in sig.items()}
    stick_p = m['config']['node_parameters']['stick_servo']
    i1, i2 = spec_i1(stick_p['lever_m']), spec_i2()
    df = estimate([win], i1.k, i2.k)
    from nms_nodes.config import load_experiment
    exp = load_experiment(None, [('remnant', False)])
    s = exp.subject
    for w, He, Hx in ((df.w1, df.H_e1, df.H_x1), (df.w2, df.H_e2, df.H_x2)):
        he, hx = H_e_H_x(w, s.arm, s.controller, s.pilot, exp.stick)
        sel = w > 1.0
        for est, true in ((He, he), (Hx, hx)):
            ratio = est[sel] / true[sel]
            assert np.max(np.abs(np.abs(ratio) - 1)) < 0.01
            assert np.max(np.abs(np.degrees(np.angle(ratio)))) < 1.0


def test_identify_rejects_what_it_cannot_identify(short_runs, tmp_path):
    """Too short, not a bag, no bags: one-line message, exit 2, nothing written."""
    out = tmp_path / 'r.json'
    empty = tmp_path / 'empty'
    empty.mkdir()
    fake = tmp_path / 'fake'
    fake.mkdir()
    (fake / 'metadata.yaml').write_text('not: a bag\n')
    for path, words in ((short_runs[0], 'too short'), (empty, 'no bags'), (fake, str(fake))):
        res = nms('identify', 'roll-tracking', str(path), '--out', str(out))
        assert res.returncode == 2, (path, res.stderr)
        assert res.stdout == '' and res.stderr.startswith('nms: error: '), res.stderr
        assert res.stderr.strip().count('\n') == 0 and words in res.stderr, res.stderr
        assert not out.exists()


def test_identification_node_reports_errors(short_runs, tmp_path, domain_id):
    """The rclpy identification node runs the same analysis; on bad input (runs too short)
    it logs the one-line reason as an error, writes nothing and exits 2."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    res = subprocess.run(
        [sys.executable, '-m', 'nms_nodes.nodes.identification', '--ros-args', '-p',
         f"bags:=['{short_runs[0]}']", '-p', f'out:={tmp_path / "r.json"}'],
        capture_output=True, text=True, timeout=120, env=env)
    assert res.returncode == 2, res.stderr
    errors = [ln for ln in res.stderr.splitlines() if ln.startswith('[ERROR]')]
    assert len(errors) == 1 and 'identification failed' in errors[0], res.stderr
    assert 'too short' in errors[0]
    assert not (tmp_path / 'r.json').exists()


@pytest.mark.slow
def test_identify_end_to_end_both_criteria(tmp_path, domain_id):
    """Two full-length runs through the graph, then ``nms identify`` as a user runs it: SPEC's
    J with report and table, and the ML criterion. results.json holds what the issue lists
    (frequencies, H_e/H_x with variance, values with sd, J, stability) plus the true values
    and the Cramer-Rao sd of a model subject; the ML sd is close to that bound. SPEC's J,
    which counts 60 correlated estimates as independent, can report an sd below the bound:
    it then says so in a warning."""
    experiment(tmp_path / 'runs', domain_id, 'runs=2', timeout=900)
    for crit in ('spec', 'ml'):
        out = tmp_path / f'{crit}.json'
        res = nms('identify', 'roll-tracking', str(tmp_path / 'runs'), '--out', str(out),
                  '--criterion', crit, '--report', str(tmp_path / f'rep_{crit}'),
                  '--table', str(tmp_path / f'{crit}.csv'))
        assert res.returncode == 0, res.stderr
        assert f'criterion {crit}' in res.stdout and 'CR sd' in res.stdout
        r = json.loads(out.read_text())
        assert r['n_runs'] == 2 and r['method']['criterion'] == crit
        assert len(r['frequencies_rad_s']['i_1']) == len(r['frequencies_rad_s']['i_2']) == 15
        for h in ('H_e', 'H_x'):
            assert all(p['var'] > 0 for k in ('i_1', 'i_2') for p in r[h][k])
        assert set(r['parameters']) == {'K_p', 'dt_p', 'K_n', 'tau_nI', 'K_f'}
        for n, p in r['parameters'].items():
            assert p['sd'] > 0 and p['cramer_rao_sd'] > 0
            if crit == 'ml':  # an efficient estimator reports about the bound
                assert abs(p['value'] - p['true']) < 4 * p['sd'], (n, p)
                assert 0.5 < p['sd'] / p['cramer_rao_sd'] < 2.0, (n, p)
            below = p['sd'] < 0.9 * p['cramer_rao_sd_at_estimate']
            assert below == any(w.startswith(f'{n}: the reported sd') for w in r['warnings'])
        assert r['stability']['stable'] is True and r['J'] > 0
        assert ('stick_responses' in r) == (crit == 'ml')
        rows = (tmp_path / f'{crit}.csv').read_text().splitlines()
        assert rows[0].startswith('param,') and len(rows) == 1 + 5 + 2
        rep = tmp_path / f'rep_{crit}'
        assert (rep / 'bode.png').stat().st_size > 10000
        assert 'Cramer-Rao sd' in (rep / 'summary.md').read_text()
        # the page setup.sh points to says what the terminal and summary.md say
        page = (rep / 'summary.html').read_text()
        assert 'Fixed (hardware) values' in page and f'criterion {crit}' in page
        for text in r['warnings'] + r['notes']:
            assert html.escape(text) in page, text
