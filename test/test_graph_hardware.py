"""The stick-perturbation experiment (SPEC A5) in the node graph: its cores against the
exact in-process simulation, the session's protocol, the configuration's errors, and the
lock-step graph against its reference, bit for bit."""

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy import signal

from nms_msgs_py import GRAPHS, PERTURBATION_STATE, STICK_STATE, SUBJECT_STATE
from nms_nodes import bag as B
from nms_nodes import config as C
from nms_nodes.graph import hardware as hw
from nms_nodes.graph import reference_simulation
from nms_nodes.graph import roll_tracking as rt
from nms_nodes.science import emg
from nms_nodes.science import params as P
from nms_nodes.science import perturbation as pt
from nms_nodes.science.models import ADMITTANCE, arm_stick_ss, POSITION, ServoModel

HW_FILE = C.config_dir() / 'experiments' / 'hardware_perturbation.yaml'
#: A short session: two calibration holds and two tests (one of each signal).
SHORT = ['repetitions=1', 'signals=[1, -1]', 'offsets_n=[4.5]',
         'calibration_moments_nm=[-4.0, 4.0]', 'calibration_hold_s=2.0']
#: A subject unlike SPEC A2's four (heavier, stiffer muscle damping, softer skin damping).
UNLIKE = dict(B_m=1.2, K_pec=3.0, B_c=4.0, I_a=0.12, K_e=30.0, K_c=300.0)
PS = PERTURBATION_STATE.index


def nms(*args, timeout=600):
    return subprocess.run([sys.executable, '-m', 'nms_nodes.cli', *args], capture_output=True,
                          text=True, timeout=timeout)


class _Silent:
    """An EMG source that gives zeros (the mechanics tests need none)."""

    kind, channels, rate_hz = 'model', emg.CHANNELS, 1000.0

    def start_run(self, n, seed):
        pass

    def read(self, n, activation=None):
        return np.zeros((n, 8))


def _run_cores(arm, trial, *, stick=P.StickParams.from_table(1), noise_free=True, seed=7):
    nz = pt.NoiseModel(qw_sd=0.0, v_sd=0.0) if noise_free else pt.NoiseModel()
    sub = pt.ModelSubject(arm, activation_sd=0.0 if noise_free else 0.02, noise=nz)
    n = trial.n_ticks(500.0)
    run = rt.RunSpec(n, 1 / 500, seed)
    cores = {'stick_servo': hw.PerturbationStickCore(stick, run, trial, nz.v_sd),
             'arm_plant': hw.HwArmCore(arm, run, trial),
             'nms_controller': hw.HoldSubjectCore(sub, run, trial),
             'emg_acquisition': hw.EmgCore(_Silent(), 2, run, trial)}
    return sub, hw.simulate_graph(cores, hw.block_sizes(8, 2), hw.planned_records(n, 2)), cores


@pytest.mark.parametrize('which', [1, 2, 3, 4, 'unlike'])
def test_cores_agree_with_the_exact_simulation(which):
    """Noise-free, the cores follow SPEC A5's exactly discretised test (simulate_test) to a
    small fraction of the signal: x_s within 2e-4 rad of a 0.28 rad signal, the measured
    moment within 1 % of its range (the force sensor's noise v is 0.1 Nm). What differs is
    the command between ticks (simulate_test holds it linear; the cores' stick follows it
    at the stage times); the mechanics itself is checked below."""
    arm = P.ArmParams(**(UNLIKE if which == 'unlike' else P.HARDWARE[which]))
    for force, sign in ((4.5, 1), (-12.0, -1)):
        trial = hw.Trial('test', 0, force, sign, 0)
        sub, out, _ = _run_cores(arm, trial)
        ref = pt.simulate_test(sub, pt.TestSpec(0, force, sign, 0), np.random.default_rng(1),
                               ideal_q_e=True, cardiac=False)
        n = trial.n_ticks(500.0)
        x_s = out['/nms/stick/state'][:n, STICK_STATE.index['x_s']]
        m_s = out['/nms/perturbation/state'][:, PS['m_meas']]
        assert np.max(np.abs(x_s - ref.x_s)) < 2e-4
        assert np.max(np.abs(m_s - ref.m_s)) < 0.01 * np.ptp(ref.m_s)
        # in the test the stick is its position loop's response to the command, whatever
        # the arm pushes (SPEC A1: 50 Hz, critically damped)
        ph = out['/nms/perturbation/state'][:, PS['phase']]
        x_cmd = out['/nms/perturbation/state'][:, PS['x_cmd']]
        test = ph == hw.PHASE['test']
        assert np.isnan(x_cmd[~test]).all() and test.sum() == int(pt.TEST_S * 500)
        w = P.StickParams().servo_bandwidth
        loop = signal.lti([w * w], [1.0, 2 * w, w * w])
        i0 = int(np.argmax(test))
        t = np.arange(test.sum()) / 500.0
        x0 = x_s[i0]
        _, y, _ = signal.lsim(loop, x_cmd[test] - x0, t, X0=[0.0, 0.0], interp=True)
        assert np.max(np.abs(x_s[test] - x0 - y)) < 1e-3 * pt.X_MAX
        assert not out['/nms/stick/state'][:, STICK_STATE.index['status']].any()


def _exact_mechanics(arm, trial, q_m, x0, sub=32):
    """(x_s, m_s) at the ticks with the stick and arm integrated exactly (matrix exponential
    on ``sub`` first-order-hold sub-steps per tick; q_m linear between ticks, the command
    x0 + the test signal continuous), from the equilibrium the cores start at."""
    n, h = len(q_m), 1 / 500
    tl, M = trial.timeline(500.0), trial.target_moment
    frac = np.arange(sub + 1) / sub
    maps = {}
    for mode in (ADMITTANCE, POSITION):
        ss = arm_stick_ss(arm, ServoModel.of(P.StickParams.from_table(1), mode))
        Phi, G0, G1 = pt.foh(ss.A, ss.B[:, [0, 2]], h / sub)
        W, Pj = np.zeros((5, sub + 1, 2)), np.eye(5)
        for j in reversed(range(sub)):   # one tick as a map of x_k and the sub-step inputs
            W[:, j] += Pj @ G0
            W[:, j + 1] += Pj @ G1
            Pj = Pj @ Phi
        maps[mode] = (Pj, W.reshape(5, -1))
    t = (np.arange(n - 1)[:, None] + frac) * h
    u = np.full_like(t, -M)
    u[tl.start:tl.stop] = x0 + pt.spec_test_signal(trial.signal).x(
        t[tl.start:tl.stop] - tl.start * h)
    U = np.stack((q_m[:-1, None] + np.diff(q_m)[:, None] * frac, u), axis=-1).reshape(n - 1, -1)
    x = np.concatenate((hw.arm_equilibrium(arm, M), [0.0, 0.0]))
    X = np.empty((n, 5))
    for k, mode in enumerate(tl.mode()):
        X[k] = x
        if k + 1 < n:
            Pk, Wk = maps[mode]
            x = Pk @ x + Wk @ U[k]
    return X[:, 3], X @ arm_stick_ss(arm, ServoModel.of(P.StickParams(), ADMITTANCE)).C[0]


@pytest.mark.parametrize('which', [1, 2, 3, 4, 'unlike'])
def test_cores_give_the_exact_mechanics(which):
    """Issue 23: with the subject's noise on, the stick's x_s and the measured moment are the
    exact solution for the same inputs (q_m, the command, v) to 1e-7 rad and 5e-4 Nm over
    the whole test (the graph's RK4 exchange was 3e-6 rad and 3e-3 to 1.6e-2 Nm off,
    B_c-like: +0.6 to +0.8 % in SPEC A5's estimate). The rest is the command held quadratic
    within a tick by the stage values, not the mechanics."""
    arm = P.ArmParams(**(UNLIKE if which == 'unlike' else P.HARDWARE[which]))
    trial = hw.Trial('test', 0, -7.5, -1, 0)
    _, out, cores = _run_cores(arm, trial, noise_free=False)
    n, i0 = trial.n_ticks(500.0), trial.timeline(500.0).start
    x_s = out['/nms/stick/state'][:n, STICK_STATE.index['x_s']]
    m_s = out['/nms/perturbation/state'][:, PS['m_meas']] - cores['stick_servo'].v[:n]
    x_ref, m_ref = _exact_mechanics(arm, trial, cores['nms_controller'].q_m[:n], x_s[i0])
    assert np.max(np.abs(x_s - x_ref)) < 1e-7
    assert np.max(np.abs(m_s - m_ref)) < 5e-4


def test_hardware_estimates_from_the_cores_are_the_exact_mechanics():
    """Issue 23: SPEC A5's estimates from the cores' recordings are those of the same
    recordings with the mechanics exact (same inputs and noise, so paired): B_c within
    0.05 % and I_a within 0.03 % on each of two tests of subject 3 (they are 0.003 % and
    0.005 % apart; with the graph's RK4 exchange +0.8 % and +0.25 %, bench/results.md)."""
    from nms_nodes.science import hardware_id as hi
    arm = P.ArmParams(**P.HARDWARE[3])
    sos = signal.butter(emg.SRE_ORDER, emg.SRE_CUTOFF_HZ, fs=500.0, output='sos')
    for seed, (force, sign) in ((12, (-12.0, -1)), (13, (13.0, 1))):
        trial = hw.Trial('test', 0, force, sign, 0)
        sub, out, cores = _run_cores(arm, trial, noise_free=False, seed=seed)
        n, tl = trial.n_ticks(500.0), trial.timeline(500.0)
        x_s = out['/nms/stick/state'][:n, STICK_STATE.index['x_s']]
        m_s = out['/nms/perturbation/state'][:, PS['m_meas']]
        subj = cores['nms_controller']
        x_ref, m_ref = _exact_mechanics(arm, trial, subj.q_m[:n], x_s[tl.start])
        a = subj.a[:n]
        q_e = (signal.sosfilt(sos, a, zi=signal.sosfilt_zi(sos) * a[0])[0]
               * sub.K_q * pt.isometric_gain(arm) / arm.m_max)
        got, ref = (hi.identify(hi.data_window(x, m, q_e, 500.0, tl.start, tl.stop))
                    for x, m in ((x_s, m_s), (x_ref, m_ref + cores['stick_servo'].v[:n])))
        assert got.accepted and ref.accepted
        assert abs(got.value('B_c') / ref.value('B_c') - 1) < 5e-4
        assert abs(got.value('I_a') / ref.value('I_a') - 1) < 3e-4


def test_a_calibration_hold_is_isometric_at_the_target_moment():
    """Noise-free, a hold keeps the stick at neutral (position mode) and the measured moment
    at the target from the first sample (the arm starts at its equilibrium)."""
    arm = P.ArmParams(**P.HARDWARE[2])
    trial = hw.Trial('calibration', 0, 6.0 / 0.35, hold_s=1.0)
    _, out, _ = _run_cores(arm, trial)
    st, ps = out['/nms/stick/state'], out['/nms/perturbation/state']
    assert (st[:, STICK_STATE.index['mode']] == 1).all()
    assert np.max(np.abs(st[:, STICK_STATE.index['x_s']])) < 1e-12
    np.testing.assert_allclose(ps[:, PS['m_meas']], 6.0, atol=1e-9)
    assert (ps[:, PS['phase']] == hw.PHASE['calibration']).all()
    np.testing.assert_allclose(ps[:, PS['target_moment']], 6.0)


def test_the_model_subject_holds_the_offset_with_spec_noise():
    """The subject's activation: the mean that holds the offset moment, q_w with the sd of
    SPEC A5's w (2 Nm / m_max), q_m = q_c + q_w, stage values linear between samples."""
    arm = P.ArmParams(**P.HARDWARE[3])
    sub = pt.ModelSubject(arm)
    trial = hw.Trial('test', 0, 9.0, 1, 0, run_in_s=60.0, run_out_s=0.0)
    run = rt.RunSpec(trial.n_ticks(500.0), 1 / 500, 3)
    core = hw.HoldSubjectCore(sub, run, trial)
    recs = np.array([r for _, r in core._records(run.n_ticks)])
    S = SUBJECT_STATE.index
    q0 = trial.target_moment / pt.isometric_gain(arm)
    assert abs(np.mean(recs[:, S['q_c']]) - q0) < 0.2 * sub.activation_sd
    assert np.std(recs[:, S['q_w']]) == pytest.approx(2.0 / arm.m_max, rel=0.3)
    np.testing.assert_allclose(recs[:, S['q_m']], recs[:, S['q_c']] + recs[:, S['q_w']])
    qm = recs[:, SUBJECT_STATE.slice('qm')]
    np.testing.assert_allclose(qm[:-1, 3], qm[1:, 0])
    np.testing.assert_allclose(qm[:, 1], 0.5 * (qm[:, 0] + qm[:, 3]))


def test_the_emg_core_is_the_offline_pipeline_block_by_block():
    """The online envelope at each tick is the SRE of the whole raw record (one filter from
    rest) sampled at the tick, and the error bar is SPEC A5's score from the test's start
    (base level: the last second of the run-in), 0 before it."""
    from nms_nodes.emg_sources import ModelEmgSource
    arm = P.ArmParams(**P.HARDWARE[3])
    trial = hw.Trial('test', 0, 6.0, 1, 0, run_in_s=2.0, run_out_s=0.5)
    src = ModelEmgSource(pt.ModelSubject(arm), 1000.0)
    src.open()
    n = trial.n_ticks(500.0)
    run = rt.RunSpec(n, 1 / 500, 5)
    core = hw.EmgCore(src, 2, run, trial)
    sub = hw.HoldSubjectCore(pt.ModelSubject(arm), run, trial)
    subj = [r for _, r in sub._records(n)]
    out = [o for r in subj for o in core.offer('/nms/subject/state', r)]
    raw = np.array([r for t, r in out if t == hw.EMG_RAW_T])
    env = np.array([r for t, r in out if t == hw.EMG_ENV_T])
    assert raw.shape == (2 * n, 10) and env.shape == (n, 10)
    np.testing.assert_array_equal(raw[:, 0], np.arange(2 * n))
    sre = emg.smoothed_rectified(raw[:, 2:9], 1000.0)[::2]
    np.testing.assert_allclose(env[:, 2:9], sre, rtol=1e-12, atol=1e-18)
    i0 = trial.timeline(500.0).start
    assert (env[:i0, 9] == 0).all()
    idx = [emg.CHANNELS.index(c) for c in emg.SCORE_CHANNELS]
    score = emg.ErrorScore(sre[i0 - 500:i0][:, idx].mean(axis=0), 500.0).step(sre[i0:, idx])
    np.testing.assert_allclose(env[i0:, 9], score, rtol=1e-12, atol=1e-15)


def test_a_session_is_the_calibration_then_the_protocol():
    exp = C.load_experiment(HW_FILE, ['domain_id=0'])
    trials = exp.trials()
    kinds = [t.kind for t in trials]
    assert kinds == ['calibration'] * 9 + ['test'] * 130
    tests = trials[9:]
    cells = {(t.offset_force, t.signal, t.repetition) for t in tests}
    assert len(cells) == 130 and {t.index for t in tests} == set(range(130))
    assert [(t.offset_force, t.signal) for t in tests] == [
        (s.offset_force, s.signal) for s in pt.protocol(exp.values['seed'])]
    assert exp.run_ticks()[0] == 2000 and exp.run_ticks()[-1] == 4950
    assert set(C.node_parameters(exp)) == set(GRAPHS['hardware_perturbation'].node_names)


@pytest.mark.parametrize('sets, words', [
    (['offsets_n=[3, 70]'], 'offsets_n=70'),
    (['signals=[1, 1]'], 'signals'),
    (['signals=[0]'], 'signals'),
    (['offsets_n=[]'], 'offsets_n must not be empty'),
    (['nodes.emg_acquisition.raw_rate_hz=1200'], 'raw_rate_hz=1200'),
    (['nodes.emg_acquisition.channels=[biceps_brachii, ulna]'], "'ulna'"),
    (['nodes.pilot_display.K_p=2'], 'unknown node'),
    (['measure_s=10'], 'applies to roll_tracking only'),
])
def test_bad_session_configuration_is_one_line(sets, words):
    with pytest.raises(C.ConfigError) as err:
        C.load_experiment(HW_FILE, ['domain_id=0', *sets])
    text = str(err.value)
    assert words in text and '\n' not in text


def test_an_amplifier_needs_the_wall_clock():
    with pytest.raises(C.ConfigError, match='source=lsl needs clock=realtime'):
        C.load_experiment(HW_FILE, ['domain_id=0', 'nodes.emg_acquisition.source=lsl'])


def test_roll_tracking_refuses_the_sessions_keys():
    with pytest.raises(C.ConfigError, match='repetitions=2 applies to hardware_perturbation'):
        C.load_experiment(None, ['domain_id=0', 'repetitions=2'])


def test_a_missing_lsl_stream_stops_the_session_before_it_starts(tmp_path, domain_id):
    res = nms('experiment', str(HW_FILE), '--out', str(tmp_path / 'o'), '--set',
              f'domain_id={domain_id}', '--set', 'nodes.emg_acquisition.source=lsl',
              '--set', 'clock=realtime',
              '--set', 'nodes.emg_acquisition.lsl_name=no_such_amplifier', '--set',
              'nodes.emg_acquisition.lsl_resolve_s=0.3', *[a for s in SHORT for a in ('--set', s)],
              timeout=120)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and 'no_such_amplifier' in lines[0], res.stderr
    assert not list((tmp_path / 'o').glob('run*'))


@pytest.fixture(scope='module')
def session(tmp_path_factory):
    out = tmp_path_factory.mktemp('hw')
    res = nms('experiment', str(HW_FILE), '--out', str(out), '--set',
              f'domain_id={40 + id(out) % 20}', *[a for s in SHORT for a in ('--set', s)])
    assert res.returncode == 0, res.stderr
    return out, res


@pytest.mark.ros
def test_the_session_graph_reproduces_its_reference(session):
    """Every record of every topic of every run (holds and tests) is the in-process
    reference's, bit for bit; the manifest says which hold or test each run is."""
    out, res = session
    runs = sorted(out.glob('run*'))
    assert [r.name for r in runs] == ['run01', 'run02', 'run03', 'run04']
    assert 'calibration hold 1' in res.stdout and 'test 2' in res.stdout
    kinds = []
    for bag in runs:
        m = B.manifest(bag)
        kinds.append(m['trial']['kind'])
        assert m['records_lost'] == 0 and m['aborted'] is None
        ref = reference_simulation(m['config']['node_parameters'], m['n_ticks'], m['seed'],
                                   m['config']['experiment']['block_ticks'], m['trial'])
        got = B.read_records(bag)
        assert set(got) == set(ref) == {tp.name for tp in GRAPHS['hardware_perturbation'].topics}
        for topic, r in ref.items():
            assert m['topics'][topic]['expected'] == len(r), topic
            np.testing.assert_array_equal(got[topic], r, err_msg=f'{bag.name} {topic}')
        ps = got['/nms/perturbation/state']
        assert (ps[:, PS['test']] == m['trial']['index']).all()
        assert (ps[:, PS['offset_force']] == m['trial']['offset_force']).all()
    assert kinds == ['calibration', 'calibration', 'test', 'test']
    info = B.info(runs[2])
    assert 'hardware_perturbation' in info and '/nms/emg/raw' in info
    assert json.loads((runs[3] / 'manifest.json').read_text())['runs'] == 4
