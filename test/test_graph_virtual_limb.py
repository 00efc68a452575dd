"""Study B in the node graph: the virtual-limb cores against the science's own session
simulation, bit for bit; the lock-step graph against its reference; bad input (a
degenerate calibration, an aborted session); bags as the analysis' sessions; ``nms study``
over processes and over a local Dask cluster."""

import json
import subprocess
import sys

import numpy as np
import pytest

from nms_msgs_py import GRAPHS, LIMB_TASK_STATE
from nms_nodes import bag as B
from nms_nodes import config as C
from nms_nodes.analysis.limb_bags import session_from_bag, session_from_records
from nms_nodes.analysis.virtual_limb import SAMPLE_COLUMNS, SessionData, TRIAL_COLUMNS
from nms_nodes.graph import virtual_limb as V
from nms_nodes.node_params import limb_setup, limb_subject
from nms_nodes.science.limb import simulate as SIM
from nms_nodes.science.limb import subject as S

VL_FILE = C.config_dir() / 'experiments' / 'virtual_limb.yaml'
TI = LIMB_TASK_STATE.index


def nms(*args, timeout=600):
    return subprocess.run([sys.executable, '-m', 'nms_nodes.cli', *args], capture_output=True,
                          text=True, timeout=timeout)


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        return False
    return bool(np.array_equal(a, b, equal_nan=True) if a.dtype.kind == 'f'
                else np.array_equal(a, b))


@pytest.mark.parametrize('group, seed', [('muscle', 3), ('force_generator', 5)])
def test_cores_are_the_sciences_session_bit_for_bit(group, seed):
    """The graph's cores, wired in process, give exactly the science's session simulation
    (frame by frame EMG): every sample, every trial, the subject's own record of its
    corrections, and the calibration; the session includes switch trials both ways."""
    setup = V.LimbSetup(group, seed, n_trials=30)
    g = V.simulate_session_graph(setup, S.SubjectParams())
    ref = SIM.simulate_session(group, S.SubjectParams(), seed, n_trials=30, emg_chunk=1)
    a = session_from_records(g, group=group, subject='x', n_trials=30)
    b = SessionData.from_session(ref, 'x', n_scheduled=30)
    for c in SAMPLE_COLUMNS:
        assert _same(a.samples[c], b.samples[c]), c
    for c in TRIAL_COLUMNS:
        assert _same(a.trials[c], b.trials[c]), c
    assert (a.femg_rest, a.femg_mvc) == (ref.calibration.femg_rest, ref.calibration.femg_mvc)
    assert g['end_reason'] == ''
    assert 'switch' in set(a.trials['kind'])
    # the frame loop's records: a task record per frame plus the end, the EMG's per frame
    n = len(g[V.TASK_T]) - 1
    assert len(g[V.SUBJ_T]) == len(g[V.ADC_T]) == n and len(g[V.RAW_T]) == 20 * n
    assert g[V.TASK_T][-1, TI['phase']] == V.PHASE_CODE['end']


def test_a_degenerate_calibration_stops_the_session_with_one_line():
    """The EMG shows no contraction in the MVCs (an electrode off the muscle: only the
    amplifier's noise): the task's calibration fails with the reason (MVC not above the
    threshold), before any trial."""
    setup = V.LimbSetup('muscle', 1, n_trials=2)
    with pytest.raises(V.CalibrationFailed, match='MVC') as err:
        V.simulate_session_graph(setup, S.SubjectParams(emg_gain_v=0.0))
    assert '\n' not in str(err.value)


def test_a_stopped_session_voids_its_trial_and_holds_the_limb():
    """Stopped from outside mid-trial (an EMG stream lost, an abort), the task records the
    trial as voided with the reason and the limb held, then ends."""
    setup = V.LimbSetup('muscle', 2, n_trials=3)
    run = V.rt.RunSpec(setup.max_frames(), 1 / 75, 2)
    task = V.LimbTaskCore(setup, run)
    sub = V.LimbSubjectCore(setup, S.SubjectParams(), run)
    emg = V.LimbEmgCore(setup, run, subject=S.SubjectParams())
    queue = list(task.start())
    while queue and task.k < setup.n_calibration + 100:
        topic, rec = queue.pop(0)
        for core in {V.TASK_T: [sub, emg], V.SUBJ_T: [emg], V.ADC_T: [task]}.get(topic, ()):
            queue += core.offer(topic, rec)
    (topic, last), = task.stop('EMG stream lost')
    assert task.done and task.end_reason == 'EMG stream lost'
    assert last[TI['result']] == 1 and last[TI['voided']] == 1 and last[TI['hold']] == 1
    assert V.VOID_REASONS[int(last[TI['void_reason']])] == 'stopped from outside'
    assert last[TI['phase']] == V.PHASE_CODE['end']


def test_session_configuration():
    exp = C.load_experiment(VL_FILE, ['domain_id=0', 'group=force_generator', 'trials=7'])
    params = C.node_parameters(exp)
    assert set(params) == set(GRAPHS['virtual_limb'].node_names)
    setup = exp.limb_setup()
    assert setup.group == 'force_generator' and len(setup.trials()) == 7
    assert exp.run_ticks() == [setup.max_frames()]
    assert params['emg_acquisition']['raw_rate_hz'] == 1500.0
    full = C.load_experiment(VL_FILE, ['domain_id=0']).limb_setup()
    assert len(full.trials()) == 276
    for sets, words in ((['group=arm'], 'group'), (['offsets_n=[1]'],
                                                   'applies to hardware_perturbation only'),
                        (['limb_subject=nobody'], 'nobody')):
        with pytest.raises(C.ConfigError, match=words):
            C.load_experiment(VL_FILE, ['domain_id=0', *sets])


def test_a_limb_subject_file_with_a_wrong_key_is_one_line(tmp_path):
    f = tmp_path / 's.yaml'
    f.write_text('gain_prior: 60\nlearning_rate: 3\n')
    with pytest.raises(C.ConfigError, match="unknown key 'learning_rate'"):
        C.load_experiment(VL_FILE, ['domain_id=0', f'limb_subject={f}'])


@pytest.fixture(scope='module')
def session(tmp_path_factory):
    out = tmp_path_factory.mktemp('vl')
    res = nms('experiment', str(VL_FILE), '--out', str(out), '--set',
              f'domain_id={60 + id(out) % 20}', '--set', 'trials=8')
    assert res.returncode == 0, res.stderr
    return out / 'run01'


@pytest.mark.ros
def test_the_session_graph_reproduces_its_reference(session):
    """Every record of every topic of the lock-step session is the in-process reference's;
    the manifest counts the frames the session took, nothing lost."""
    m = B.manifest(session)
    npar = m['config']['node_parameters']
    ref = V.simulate_session_graph(limb_setup(npar['virtual_limb_task'], m['seed']),
                                   limb_subject(npar['nms_controller']))
    got = B.read_records(session)
    assert set(got) == {tp.name for tp in GRAPHS['virtual_limb'].topics}
    for topic in got:
        np.testing.assert_array_equal(got[topic], ref[topic], err_msg=topic)
        assert m['topics'][topic]['expected'] == len(ref[topic]), topic
    assert m['records_lost'] == 0 and m['n_ticks'] == len(ref[V.TASK_T]) - 1


@pytest.mark.ros
def test_a_session_bag_is_the_analysis_session_and_exports(session, tmp_path):
    data = session_from_bag(session)
    assert len(data.trials['index']) >= 8 and data.femg_mvc > data.femg_rest > 0
    # the muscle starts at 1.27 L0 (SPEC B3)
    from nms_nodes.science.limb.params import MuscleParams
    assert data.samples['l_ce'][0] / MuscleParams().l0 == pytest.approx(1.27, abs=1e-9)
    res = nms('bag', 'export', str(session), '--out', str(tmp_path / 's.csv'))
    assert res.returncode == 0, res.stderr
    head = (tmp_path / 's.csv').read_text().splitlines()[:2]
    assert head[0].split(',') == list(SAMPLE_COLUMNS) and not head[1].startswith('#')
    import json
    units = json.loads((tmp_path / 's.units.json').read_text())
    assert list(units) == list(SAMPLE_COLUMNS) and units['theta'] == 'rad'
    assert list(json.loads((tmp_path / 's_trials.units.json').read_text()))[0] == 'index'
    assert (tmp_path / 's_trials.csv').read_text().startswith('index,block,trial')
    res = nms('bag', 'export', str(session), '--out', str(tmp_path / 's.npz'))
    assert res.returncode == 0, res.stderr
    again = SessionData.load_npz(tmp_path / 's.npz')
    for c in SAMPLE_COLUMNS:
        assert _same(again.samples[c], data.samples[c]), c


def _study_checks(out, n):
    summary = json.loads((out / 'study.json').read_text())
    assert len(summary['sessions']) == n
    res = json.loads((out / 'results.json').read_text())
    assert res and (out / 'report').is_dir()
    for s in summary['sessions']:
        assert B.manifest(s['bag'])['experiment'] == 'virtual_limb'
    return summary


def test_a_study_runs_sessions_in_parallel_and_analyses_them(tmp_path):
    out = tmp_path / 'study'
    res = nms('study', 'virtual-limb', '--subjects', '2', '--trials', '6', '--out', str(out),
              '--progress', 'lines', '--jobs', '2')
    assert res.returncode == 0, res.stderr
    summary = _study_checks(out, 4)
    assert summary['ran_on'] == '2 process(es)' and 'session 4/4 done' in res.stdout
    seeds = sorted(s['seed'] for s in summary['sessions'])
    assert len(set(seeds)) == 4
    again = nms('study', 'virtual-limb', '--subjects', '1', '--out', str(out))
    assert again.returncode == 2 and 'already holds sessions' in again.stderr


@pytest.mark.slow
def test_a_study_runs_on_a_dask_cluster(tmp_path):
    """--scheduler sends the sessions to a Dask distributed scheduler (here a local cluster
    of two worker processes): the same sessions as on processes."""
    from distributed import LocalCluster
    from nms_nodes.study import run_study
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        summary = run_study(tmp_path / 'dask', groups=['muscle'], subjects=2, trials=4,
                            scheduler=cluster.scheduler_address, progress='none',
                            echo=lambda *a: None)
    assert summary['ran_on'].startswith('Dask scheduler tcp://')
    _study_checks(tmp_path / 'dask', 2)
    local = run_study(tmp_path / 'proc', groups=['muscle'], subjects=2, trials=4, jobs=1,
                      progress='none', echo=lambda *a: None)
    for a, b in zip(summary['sessions'], local['sessions']):
        ra, rb = B.read_records(a['bag']), B.read_records(b['bag'])
        for topic in ra:
            np.testing.assert_array_equal(ra[topic], rb[topic])


def test_a_study_with_no_scheduler_there_is_one_line(tmp_path):
    res = nms('study', 'virtual-limb', '--subjects', '1', '--trials', '2', '--out',
              str(tmp_path / 's'), '--scheduler', 'tcp://127.0.0.1:9', '--no-analysis')
    assert res.returncode == 2, res.stderr
    assert res.stderr.count('\n') == 1 and 'tcp://127.0.0.1:9' in res.stderr


def test_a_study_can_fit_the_learning_model_to_each_session(tmp_path):
    """--fit-learning: the study's analysis fits SPEC B6's model to every session (here 14
    trials each: the estimates are poor, the fit runs and says what it cannot determine)."""
    out = tmp_path / 'study'
    res = nms('study', 'virtual-limb', '--subjects', '1', '--trials', '14', '--out', str(out),
              '--progress', 'none', '--fit-learning')
    assert res.returncode == 0, res.stderr
    assert 'fitting the learning model 2/2' in res.stdout
    lm = json.loads((out / 'results.json').read_text())['learning_model']
    assert len(lm['sessions']) == 2
    for r in lm['sessions']:
        assert 'two_rate' in r or 'need at least 12' in r.get('two_rate_problem', ''), r
    pngs = sorted(p.name for p in (out / 'report').glob('learning_model_*.png'))
    assert len(pngs) == 2 and pngs[0].startswith('learning_model_force_generator_') \
        and pngs[1].startswith('learning_model_muscle_'), pngs


def test_a_study_of_each_hypothesis_and_the_test_between_them(tmp_path):
    """--hypothesis sets the model subjects' internal model (recorded with the study and in
    each session's parameters); nms analyze --reference-h0/--reference-h1 says which
    hypothesis each group's sessions support, calibrated on those two studies."""
    studies = {}
    for h in ('h0', 'h1'):
        out = tmp_path / h
        res = nms('study', 'virtual-limb', '--group', 'muscle', '--subjects', '2', '--trials',
                  '40', '--out', str(out), '--progress', 'none', '--no-analysis',
                  '--hypothesis', h)
        assert res.returncode == 0, res.stderr
        assert json.loads((out / 'study.json').read_text())['hypothesis'] == h
        config = B.manifest(out / 'muscle_s01' / 'run01')['config']
        assert config['experiment']['hypothesis'] == h
        assert config['node_parameters']['nms_controller']['limb_internal_model'] == (
            'naive' if h == 'h0' else 'muscle')
        studies[h] = out
    res = nms('analyze', 'virtual-limb', str(studies['h1']), '--out', str(tmp_path / 'r.json'),
              '--reference-h0', str(studies['h0']), '--reference-h1', str(studies['h1']))
    assert res.returncode == 0, res.stderr
    assert 'hypothesis likelihoods 2/2: h1 reference' in res.stdout
    hyp = json.loads((tmp_path / 'r.json').read_text())['hypotheses']
    assert [r.get('problem') for r in hyp['sessions']] == [None, None], hyp['sessions']
    g = hyp['groups']['muscle']
    assert g['sessions'] == 2 and g['reference']['h1']['mean'] == pytest.approx(
        g['mean_log_lr_h1_h0'])
    # the sessions are H1's reference itself: named H1
    assert g['verdict'] == 'h1', g
    assert 'hypotheses, muscle group (2 sessions)' in res.stdout and '-> H1' in res.stdout
    one = nms('analyze', 'virtual-limb', str(studies['h1']), '--out', str(tmp_path / 'x.json'),
              '--reference-h0', str(studies['h0']))
    assert one.returncode == 2 and one.stderr.count('\n') == 1 and '--reference-h1' in \
        one.stderr, one.stderr
