"""Unit tests of the configuration: shipped subject and experiment files, validation errors,
overrides, node parameters, the in-process reference simulation and the CLI error path."""

import dataclasses
from pathlib import Path

import numpy as np
from numpy.testing import assert_array_equal
import pytest
import yaml

from nms_msgs_py import CONTROLLER_STATE, PILOT_COMMAND
from nms_nodes import cli
from nms_nodes import config as C
from nms_nodes import graph as G
from nms_nodes import node_params as NP
from nms_nodes import orchestrator
from nms_nodes.graph import roll_tracking as rt
from nms_nodes.science import params as P
from nms_nodes.science.multisine import SPEC_A6, spec_i1, spec_i2

CONFIG = Path(__file__).resolve().parent.parent / 'config'
EXPERIMENT = CONFIG / 'experiments' / 'roll_tracking.yaml'
SUBJECT_FILES = sorted((CONFIG / 'subjects').glob('*.yaml'))


def _expected(path: Path, stick: int) -> dict:
    """SPEC values a shipped subject file must hold for a stick (from params.py tables).

    subjectN.yaml: hardware N, software (N, stick), except subject 1, which uses subject 3's
    software (SPEC gives none for subject 1; documented [choice]). subjectN_stickM.yaml:
    hardware N, software (N, M) whatever stick is asked for.
    """
    stem = path.stem
    if '_stick' in stem:
        n, m = int(stem[len('subject')]), int(stem[-1])
    else:
        n, m = int(stem[len('subject'):]), stick
    return dict(P.HARDWARE[n], **P.SOFTWARE[(3 if n == 1 else n, m)])


def _flat_values(**change):
    values = dict(P.HARDWARE[3], **P.SOFTWARE[(3, 1)])
    values.update(change)
    return values


def _write(tmp_path, name, data) -> Path:
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return path


# --------------------------------------------------------------------------- subjects
def test_shipped_subject_files_are_there():
    """Subjects 1-4 in the rich form and flat per-stick files for subjects 2-4 ship."""
    names = {p.stem for p in SUBJECT_FILES}
    assert {f'subject{n}' for n in (1, 2, 3, 4)} <= names
    assert {f'subject{n}_stick{m}' for n in (2, 3, 4) for m in (1, 2, 3)} <= names


@pytest.mark.parametrize('stick', [1, 2, 3])
@pytest.mark.parametrize('path', SUBJECT_FILES, ids=lambda p: p.stem)
def test_shipped_subject_loads_with_spec_values(path, stick):
    """Every shipped subject file loads for every stick it is made for (a per-stick file for
    its own stick only, issue 16), and its SPEC keys equal the SPEC A2 hardware and A4
    software tables transcribed in params.py."""
    if '_stick' in path.stem and int(path.stem[-1]) != stick:
        with pytest.raises(C.ConfigError, match=f'this subject file is for stick '
                           f'{path.stem[-1]}, the experiment uses stick={stick}'):
            C.load_subject(str(path), stick)
        return
    subj, values, got_path = C.load_subject(str(path), stick)
    assert got_path == path
    assert set(P.SUBJECT_KEYS) <= set(values)
    assert {k: values[k] for k in P.SUBJECT_KEYS} == _expected(path, stick)
    want = _expected(path, stick)
    assert subj.arm == P.ArmParams(**P.HARDWARE[int(path.stem[7])])
    assert subj.controller == P.ControllerParams(
        **{f.name: want[f.name] for f in dataclasses.fields(P.ControllerParams)})
    pilot = subj.pilot
    assert (pilot.K_p, pilot.dt_p, pilot.tau_pL, pilot.tau_pI) == tuple(
        want[k] for k in ('K_p', 'dt_p', 'tau_pL', 'tau_pI'))
    assert pilot.remnant is True


def test_subject1_uses_subject3_software():
    """Subject 1: own hardware, subject 3's software for each stick (documented choice)."""
    for stick in (1, 2, 3):
        _, v1, _ = C.load_subject('subject1', stick)
        _, v3, _ = C.load_subject('subject3', stick)
        for key in P.SUBJECT_KEYS:
            if key in P.HARDWARE[1]:
                assert v1[key] == P.HARDWARE[1][key]
            else:
                assert v1[key] == v3[key] == P.SOFTWARE[(3, stick)][key], key
    assert 'subject 3' in (CONFIG / 'subjects' / 'subject1.yaml').read_text()


@pytest.mark.parametrize('name, stick, expected', [
    ('subject3', 2, 'subject3_stick2.yaml'), ('subject1', 2, 'subject1.yaml'),
    ('subject4', 3, 'subject4_stick3.yaml')])
def test_subject_name_resolution(name, stick, expected):
    """A name prefers the flat per-stick file, else the rich file; unknown names list the
    available subjects."""
    assert C.resolve_subject_path(name, stick) == CONFIG / 'subjects' / expected
    with pytest.raises(C.ConfigError, match="subject 'nobody'.*subject3_stick1"):
        C.resolve_subject_path('nobody', 1)


def test_flat_spec_mapping_is_a_subject(tmp_path):
    """A flat mapping of exactly the SPEC keys, given as a path, is a complete subject (remnant
    defaults from PilotParams)."""
    values = _flat_values(K_p=0.61)
    assert set(values) == set(P.SUBJECT_KEYS)
    path = _write(tmp_path, 'mine.yaml', values)
    subj, got, got_path = C.load_subject(str(path), 2)
    assert got_path == path and subj.name == 'mine'
    assert got == values
    assert subj.arm == P.ArmParams(**P.HARDWARE[3])
    assert subj.controller == P.ControllerParams(**{k: values[k] for k in (
        'K_f', 'tau_fL', 'tau_fI', 'K_n', 'tau_nL', 'tau_nI', 'dt_n')})
    assert subj.pilot == P.PilotParams(K_p=0.61, dt_p=0.27)


@pytest.mark.parametrize('change, drop, words', [
    ({'K_x': 1.0}, None, ("unknown key 'K_x'",)),
    ({}, 'B_c', ('missing key', 'B_c')),
    ({'K_p': 'big'}, None, ('K_p', "'big'", 'number')),
    ({'K_n': True}, None, ('K_n', 'True', 'number')),
    ({'I_a': 5.0}, None, ('I_a=5.0', 'out of range')),
    ({'dt_n': 0.001}, None, ('dt_n=0.001', 'out of range')),
    ({'K_f': float('nan')}, None, ('K_f', 'nan')),
    ({'remnant': 1}, None, ('remnant', '1', 'true or false')),
    ({'tau_fL': 0.1, 'tau_fI': 0.0}, None, ('tau_fL=0.1', 'tau_fI')),
])
def test_bad_subject_values(tmp_path, change, drop, words):
    """Unknown, missing, mistyped (string, bool for a number), out-of-range and improper values
    give a one-line ConfigError naming the file, the key and the value."""
    values = _flat_values(**change)
    if drop:
        del values[drop]
    path = _write(tmp_path, 'bad.yaml', values)
    with pytest.raises(C.ConfigError) as exc:
        C.load_subject(str(path), 1)
    msg = str(exc.value)
    assert '\n' not in msg and msg.startswith(str(path))
    for word in words:
        assert word in msg


@pytest.mark.parametrize('text, words', [
    ('I_a: [1, 2\nB_m: 3\n', ('not valid YAML', 'line 2')),
    ('- 1\n- 2\n', ('expected a mapping', 'list')),
    ('hardware: {}\nsoftware: {}\nextra: 1\n', ("unknown key 'extra'",)),
    ('hardware: {}\nsoftware:\n  stick1: {}\n', ('no software values for stick 2',)),
])
def test_bad_subject_files(tmp_path, text, words):
    """Invalid YAML, a non-mapping and malformed rich files give a one-line ConfigError
    naming the file."""
    path = _write(tmp_path, 'broken.yaml', text)
    with pytest.raises(C.ConfigError) as exc:
        C.load_subject(str(path), 2)
    msg = str(exc.value)
    assert '\n' not in msg and msg.startswith(str(path))
    for word in words:
        assert word in msg
    with pytest.raises(C.ConfigError, match='no such file'):
        C.load_subject(str(tmp_path / 'absent.yaml'), 1)


# ------------------------------------------------------------------------ experiments
def test_shipped_experiment_defaults():
    """The shipped experiment is SPEC A6: subject 3, stick 1, 8 runs, 15 s + 81.92 s at
    500 Hz (48460 ticks), remnant on; its node parameters are the built-in defaults."""
    exp = C.load_experiment(EXPERIMENT)
    v = exp.values
    assert (v['subject'], v['stick'], v['runs'], v['clock']) == ('subject3', 1, 8, 'lockstep')
    assert (v['run_in_s'], v['measure_s'], v['rate_hz']) == (15.0, 81.92, 500.0)
    assert v['remnant'] is True and v['lever_m'] == 0.35
    assert exp.n_ticks == 48460 and exp.h == 1.0 / 500.0
    assert 1 <= v['domain_id'] <= 101
    assert exp.stick == P.StickParams.from_table(1)
    assert {k: exp.subject_values[k] for k in P.SUBJECT_KEYS} == _flat_values()
    defaults = C.default_node_parameters()  # also the other experiments' nodes
    assert C.node_parameters(exp) == {n: defaults[n] for n in exp.graph.node_names}


def test_experiment_overrides(tmp_path):
    """--set overrides of runs, stick, subject (name), clock, run_in_s, measure_s, remnant
    and seed reach the resolved experiment."""
    exp = C.load_experiment(EXPERIMENT, [
        'runs=2', 'stick=3', 'subject=subject4', 'clock=realtime', 'run_in_s=1.0',
        'measure_s=2.0', 'remnant=false', 'seed=7'])
    v = exp.values
    assert (v['runs'], v['stick'], v['subject'], v['clock']) == (2, 3, 'subject4', 'realtime')
    assert (v['run_in_s'], v['measure_s'], v['remnant'], v['seed']) == (1.0, 2.0, False, 7)
    assert isinstance(v['runs'], int) and isinstance(v['run_in_s'], float)
    assert exp.n_ticks == 1500
    assert exp.stick == P.StickParams.from_table(3)
    assert exp.subject_path == CONFIG / 'subjects' / 'subject4_stick3.yaml'
    assert {k: exp.subject_values[k] for k in P.SUBJECT_KEYS} == dict(
        P.HARDWARE[4], **P.SOFTWARE[(4, 3)])
    assert exp.subject.pilot.remnant is False  # remnant=false switches the subject's off


def test_experiment_subject_by_path(tmp_path):
    """subject=<path> loads a subject file from anywhere; the (key, value) tuple form of an
    override works too."""
    path = _write(tmp_path, 'pilot7.yaml', _flat_values(K_p=0.9))
    exp = C.load_experiment(EXPERIMENT, [f'subject={path}', ('runs', 3)])
    assert exp.subject_path == path and exp.subject.name == 'pilot7'
    assert exp.subject.pilot.K_p == 0.9 and exp.values['runs'] == 3
    exp = C.load_experiment(None, [f'subject={path}'])
    assert exp.source is None and exp.subject.pilot.K_p == 0.9


@pytest.mark.parametrize('override, words', [
    ('bogus=1', ("unknown key 'bogus'",)),
    ('runs', ('expected KEY=VALUE',)),
    ('runs=0', ('runs=0', 'out of range')),
    ('runs=2.5', ('runs', '2.5', 'integer')),
    ('stick=4', ('stick=4', 'out of range')),
    ('clock=fast', ("clock='fast'", 'lockstep')),
    ('remnant=maybe', ('remnant', 'maybe')),
    ('subject=nobody', ("'nobody'", 'not found')),
    ('measure_s=1.0001', ('measure_s=1.0001', 'whole number')),
    ('run_in_s=0.0031', ('run_in_s=0.0031', 'whole number')),
    ('nodes.stick_servo=1', ('nodes.<node>.<parameter>',)),
    ('nodes.joystick.gain=1', ("unknown node 'joystick'",)),
    ('runs.x=1', ('nodes.<node>.<parameter>',)),
])
def test_bad_experiment_overrides(override, words):
    """Each bad --set gives a one-line ConfigError naming the key and the value."""
    with pytest.raises(C.ConfigError) as exc:
        C.load_experiment(EXPERIMENT, [override])
    msg = str(exc.value)
    assert '\n' not in msg
    for word in words:
        assert word in msg


def test_delay_shorter_than_a_sample(tmp_path):
    """A delay shorter than the graph can run is rejected: dt_n under two samples (dt_n =
    0.005 s is valid at 500 Hz, not at 250 Hz), dt_p under one."""
    path = _write(tmp_path, 'quick.yaml', _flat_values(dt_n=0.005))
    C.load_experiment(EXPERIMENT, [f'subject={path}'])
    with pytest.raises(C.ConfigError, match=r'dt_n=0\.005 is shorter than 2 samples'):
        C.load_experiment(EXPERIMENT, [f'subject={path}', 'rate_hz=250'])
    path = _write(tmp_path, 'quick2.yaml', _flat_values(dt_p=0.005))
    C.load_experiment(EXPERIMENT, [f'subject={path}'])
    with pytest.raises(C.ConfigError, match=r'dt_p=0\.005 is shorter than 1 sample'):
        C.load_experiment(EXPERIMENT, [f'subject={path}', 'rate_hz=100'])


def test_bad_node_parameter_override_is_rejected():
    """nodes.stick_servo.position_limit_deg=30 is outside the SPEC range 1..22: a ConfigError
    naming the node, key and value before any node starts (node_parameters)."""
    with pytest.raises(C.ConfigError, match=r'stick_servo: position_limit_deg=30 is out of'):
        C.load_experiment(EXPERIMENT, ['nodes.stick_servo.position_limit_deg=30'])
    with pytest.raises(C.ConfigError, match="nodes.arm_plant: unknown parameter 'bogus'"):
        C.load_experiment(EXPERIMENT, ['nodes.arm_plant.bogus=1'])
    exp = C.load_experiment(EXPERIMENT, ['nodes.stick_servo.position_limit_deg=20'])
    assert C.node_parameters(exp)['stick_servo']['position_limit_deg'] == 20.0


@pytest.mark.parametrize('override, words', [
    ('nodes.arm_plant.m_max=0.5', ('arm_plant: m_max=0.5 is out of range [1.0, 1000.0]',)),
    ('nodes.nms_controller.motor_noise_std=2',
     ('nms_controller: motor_noise_std=2 is out of range [0.0, 1.0]',)),
    ('nodes.pilot_display.K_a=0.001', ('pilot_display: K_a=0.001 is out of range',)),
    ('nodes.pilot_display.i2_k=[1, 2]', ('pilot_display: i2_k', 'same length')),
    ('nodes.recorder.storage=sqlite3', ("recorder: storage='sqlite3' must be one of mcap",)),
])
def test_load_experiment_validates_every_nodes_parameters(override, words):
    """load_experiment rejects a bad override of any node's parameter (range, choice, cross
    check) with a one-line ConfigError naming the node, the key and the value."""
    with pytest.raises(C.ConfigError) as exc:
        C.load_experiment(EXPERIMENT, [override])
    msg = str(exc.value)
    assert '\n' not in msg
    for word in words:
        assert word in msg


@pytest.mark.parametrize('text, expected', [
    ('runs=2', ('runs', 2)), ('remnant=false', ('remnant', False)),
    (' seed = 5', ('seed', 5)), ('description=a=b', ('description', 'a=b')),
    ('description=', ('description', '')), ('subject=[x', ('subject', '[x')),
    ('nodes.recorder.storage=mcap', ('nodes.recorder.storage', 'mcap'))])
def test_parse_override(text, expected):
    """KEY=VALUE with VALUE parsed as YAML (raw text when it is not valid YAML)."""
    assert C.parse_override(text) == expected


# ---------------------------------------------------------- node parameters, reference
def test_node_parameters_validate_for_every_node():
    """node_parameters() gives every node exactly its SPECS keys, and validate() accepts them
    unchanged; the SPEC A6 multisines and the subject reach the nodes."""
    exp = C.load_experiment(EXPERIMENT, ['stick=3', 'subject=subject2'])
    params = C.node_parameters(exp)
    assert set(params) == set(exp.graph.node_names) == set(NP.SPECS) - {
        'emg_acquisition', 'virtual_limb_task', 'joystick', 'display'}
    hw_exp = C.load_experiment(C.config_dir() / 'experiments' / 'hardware_perturbation.yaml',
                               ['domain_id=0'])
    vl_exp = C.load_experiment(C.config_dir() / 'experiments' / 'virtual_limb.yaml',
                               ['domain_id=0'])
    both = {**params, **C.node_parameters(hw_exp)}
    for node, values in list(both.items()) + list(C.node_parameters(vl_exp).items()):
        assert set(values) == set(NP.SPECS[node]), node
        assert NP.validate(node, dict(values)) == values, node
    stick, hw, sw = P.StickParams.from_table(3), P.HARDWARE[2], P.SOFTWARE[(2, 3)]
    assert params['stick_servo']['mass_kg'] == stick.mass == 4.0
    for prefix, node in (('', 'stick_servo'), ('im_', 'nms_controller')):
        assert [params[node][prefix + k] for k in ('mass_kg', 'spring_N_m', 'damping_Ns_m')] \
            == [stick.mass, stick.spring, stick.damping], node
    for key, value in hw.items():
        assert params['arm_plant'][key] == params['nms_controller'][f'im_{key}'] == value, key
    for key, value in sw.items():
        node = 'pilot_display' if key in ('K_p', 'dt_p', 'tau_pL', 'tau_pI') \
            else 'nms_controller'
        assert params[node][key] == value, key
    # the SPEC A6 table (k, phase, amplitude of i_1 in N, of i_2 in deg), row for row
    tab = np.array(SPEC_A6)
    for node, name, amp, cols in (('stick_servo', 'i1', 'amp_N', (0, 1, 2)),
                                  ('pilot_display', 'i2', 'amp_deg', (3, 4, 5))):
        v = params[node]
        assert v[f'{name}_enabled'] is True and v[f'{name}_window_s'] == 81.92
        assert v[f'{name}_k'] == [int(k) for k in tab[:, cols[0]]]
        assert_array_equal(v[f'{name}_phase_rad'], tab[:, cols[1]])
        assert_array_equal(v[f'{name}_{amp}'], tab[:, cols[2]])
    assert params['stick_servo']['i1_k'][0] == 6 and params['pilot_display']['i2_k'][-1] == 546


@pytest.mark.parametrize('node, key, value, words', [
    ('stick_servo', 'mode', 'torque', ('mode', 'torque', 'admittance')),
    ('stick_servo', 'i1_k', [1, 2], ('same length',)),
    ('pilot_display', 'remnant', 'yes', ('remnant', "'yes'")),
    ('nms_controller', 'dt_n', 0.001, ('dt_n', 'out of range')),
    ('arm_plant', 'K_c', True, ('K_c=True',)),
    ('display', 'experimenter_token', 'a b&c=d', ('experimenter_token', "'a b&c=d'", '8-64')),
    ('display', 'experimenter_token', 'short', ('experimenter_token', "'short'")),
])
def test_validate_rejects(node, key, value, words):
    """validate() raises a ParamError naming the node, key and value."""
    values = dict(C.default_node_parameters()[node])
    values[key] = value
    with pytest.raises(NP.ParamError) as exc:
        NP.validate(node, values)
    msg = str(exc.value)
    assert msg.startswith(node) and '\n' not in msg
    for word in words:
        assert word in msg
    del values[key]
    with pytest.raises(NP.ParamError, match=f'missing parameter {key!r}'):
        NP.validate(node, values)


def _x_t(params, seed, n=200):
    out = G.reference_simulation(params, n_ticks=n, seed=seed)
    return out, out[rt.CMD_T][:, PILOT_COMMAND.index['x_t']]


def test_reference_simulation_determinism():
    """reference_simulation is deterministic; another seed changes x_t only when the remnant
    is on."""
    on = C.node_parameters(C.load_experiment(EXPERIMENT))
    off = C.node_parameters(C.load_experiment(EXPERIMENT, ['remnant=false']))
    out1, x1 = _x_t(on, 3)
    out2, x2 = _x_t(on, 3)
    assert set(out1) == set(out2)
    for topic in out1:
        assert_array_equal(out1[topic], out2[topic])
    assert len(x1) == 200
    assert np.max(np.abs(_x_t(on, 4)[1] - x1)) > 1e-4
    assert_array_equal(_x_t(off, 3)[1], _x_t(off, 4)[1])
    assert np.max(np.abs(_x_t(off, 3)[1])) < np.max(np.abs(x1))


def _in_process(exp, n, seed):
    run = rt.RunSpec(n, exp.h, seed, i_1=spec_i1(exp.values['lever_m']), i_2=spec_i2())
    return rt.simulate(rt.make_cores(exp.subject, exp.stick, run))


@pytest.mark.parametrize('overrides', [[], ['stick=2', 'subject=subject4', 'seed=9']])
def test_node_parameters_reproduce_in_process_cores(overrides):
    """The nodes' cores built from node parameters compute exactly what make_cores() does
    from the experiment (one model, two entry points)."""
    exp = C.load_experiment(EXPERIMENT, overrides)
    ref = G.reference_simulation(C.node_parameters(exp), n_ticks=150, seed=5)
    direct = _in_process(exp, 150, 5)
    for topic in ref:
        assert_array_equal(ref[topic], direct[topic], err_msg=topic)


@pytest.mark.parametrize('remnant', [False, True])
def test_motor_noise_switch_agrees(tmp_path, remnant):
    """A subject file with motor noise 0.1: the remnant switch turns the motor noise off
    (remnant: false) or leaves it on, for the nodes (motor_noise_std) and for make_cores
    alike, and both compute the same records; with it on, another seed changes q_m."""
    path = _write(tmp_path, 'quiet.yaml', _flat_values(remnant=remnant, motor_noise_std=0.1))
    exp = C.load_experiment(EXPERIMENT, [f'subject={path}'])
    params = C.node_parameters(exp)
    assert params['nms_controller']['motor_noise_std'] == (0.1 if remnant else 0.0)
    assert exp.subject.pilot.motor_noise == (0.1 if remnant else 0.0)
    ref = G.reference_simulation(params, n_ticks=150, seed=5)
    direct = _in_process(exp, 150, 5)
    assert set(ref) == set(direct)
    for topic in ref:
        assert_array_equal(ref[topic], direct[topic], err_msg=topic)
    q = CONTROLLER_STATE.index['q_m']
    other = G.reference_simulation(params, n_ticks=150, seed=6)[rt.CTRL_T][:, q]
    assert np.array_equal(other, ref[rt.CTRL_T][:, q]) is not remnant


# ------------------------------------------------------------------------------ CLI
@pytest.fixture
def no_graph(monkeypatch):
    """Make sure a CLI test can never start the node graph."""
    def refuse(self):
        raise AssertionError('the orchestrator must not start in this test')
    monkeypatch.setattr(orchestrator.Orchestrator, 'run', refuse)


def _one_error_line(capsys):
    out, err = capsys.readouterr()
    lines = err.splitlines()
    assert out == ''
    assert len(lines) == 1, err
    assert lines[0].startswith('nms: error: ')
    return lines[0]


def test_cli_missing_experiment_file(tmp_path, monkeypatch, capsys, no_graph):
    """nms experiment missing.yaml: exit 2, one error line naming the file, nothing created."""
    monkeypatch.chdir(tmp_path)
    out = tmp_path / 'o'
    assert cli.main(['experiment', 'missing.yaml', '--out', str(out)]) == 2
    assert 'missing.yaml' in _one_error_line(capsys)
    assert not out.exists()


@pytest.mark.parametrize('bad', ['runs=0', 'bogus=1', 'stick', 'subject=nobody',
                                 'nodes.stick_servo.position_limit_deg=30'])
def test_cli_bad_set(tmp_path, capsys, no_graph, bad):
    """nms experiment --set <bad>: exit 2, one error line, nothing created in --out."""
    out = tmp_path / 'o'
    assert cli.main(['experiment', str(EXPERIMENT), '--out', str(out), '--set', 'runs=1',
                     '--set', bad]) == 2
    line = _one_error_line(capsys)
    assert bad.split('=')[0].split('.')[-1] in line
    assert not out.exists()


@pytest.mark.parametrize('args', [['bag', 'info', '{tmp}'], ['bag', 'info', '{tmp}/nope'],
                                  ['bag', 'export', '{tmp}', '--out', '{tmp}/x.npz']])
def test_cli_bag_on_a_non_bag(tmp_path, capsys, args):
    """nms bag info/export on a directory that is not a bag: exit 2 with one error line."""
    argv = [a.format(tmp=tmp_path) for a in args]
    assert cli.main(argv) == 2
    assert str(tmp_path) in _one_error_line(capsys)
    assert not (tmp_path / 'x.npz').exists()


def test_cli_bag_info_corrupt_metadata(tmp_path, capsys):
    """nms bag info on a directory whose metadata.yaml is not YAML: exit 2, one line."""
    (tmp_path / 'metadata.yaml').write_text('rosbag2_bagfile_information: [\n')
    assert cli.main(['bag', 'info', str(tmp_path)]) == 2
    assert str(tmp_path) in _one_error_line(capsys)


def test_a_key_in_two_sections_of_a_subject_file_is_refused(tmp_path):
    """I_a under hardware and again under remnant: the later used to win silently."""
    text = (C.config_dir() / 'subjects' / 'subject3.yaml').read_text()
    path = tmp_path / 's.yaml'
    path.write_text(text.replace('remnant:\n', 'remnant:\n  I_a: 0.05\n', 1))
    with pytest.raises(C.ConfigError, match="'I_a' is given in both hardware and remnant"):
        C.load_subject(str(path), 1)


def test_the_configuration_page_names_every_key_and_node():
    """docs/configuration.md names every experiment key and every node that `nodes:` can
    configure (it once lacked `participant` and `replay`, and five of the nine nodes)."""
    from pathlib import Path
    from nms_msgs_py import ALL_NODE_NAMES
    from nms_nodes.config import EXPERIMENT_KEYS
    doc = (Path(__file__).parents[1] / 'docs' / 'configuration.md').read_text()
    assert [k for k in EXPERIMENT_KEYS if f'`{k}`' not in doc] == []
    para = doc[doc.index('- `nodes:` is'):]
    para = para[:para.index('\n\n')]
    assert [n for n in ALL_NODE_NAMES if f'`{n}`' not in para] == []


def test_the_experimenters_page_example_plots_a_persons_graph(tmp_path):
    """docs/experimenter.md's plot_signals example validates on the person's roll-tracking
    file it names (it once plotted /nms/controller/state, which a person's graph lacks)."""
    from pathlib import Path
    import yaml
    root = Path(__file__).parents[1]
    doc = (root / 'docs' / 'experimenter.md').read_text()
    block = doc[doc.index('```yaml', doc.index('## Choosing the plotted signals')) + 7:]
    block = yaml.safe_load(block[:block.index('```')])
    data = yaml.safe_load((root / 'config' / 'experiments' / 'roll_tracking_person.yaml')
                          .read_text())
    data['nodes']['display']['ros__parameters']['plot_signals'] = \
        block['nodes']['display']['plot_signals']
    path = tmp_path / 'person.yaml'
    path.write_text(yaml.safe_dump(data))
    exp = C.load_experiment(path)
    params = C.node_parameters(exp)
    assert params['display']['plot_signals'] == block['nodes']['display']['plot_signals']
