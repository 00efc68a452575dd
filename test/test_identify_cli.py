"""``nms identify roll-tracking`` end to end on bags of the in-process reference simulation
(helpers_bags: the recorder's format and the orchestrator's manifest, no node graph).

Noise-free runs of every shipped subject and stick identify to the truth; the unstable
columns are refused in one line; several configurations in one call, the --table CSV,
every whole period of a longer measurement, the hardware source and the fit's starts.

Window: these runs use a multisine window of 40.96 s (half of SPEC's 81.92 s), with SPEC's
bins halved (i_1 rounded up, i_2 down: the same 0.07-6.7 Hz, the sets kept apart), after
SPEC's 15 s run-in: noise-free estimates are exact only once the start-up transient has died
out (slowest stable pole -0.38 1/s, S2 st1: 0.3 % left after 15 s, 3 % after 10 s), so the
window is shortened rather than the run-in. 12 runs of 56 s simulate in ~40 s.
"""

import csv
import json
import time

import numpy as np
from numpy.testing import assert_allclose
import pytest

import helpers_bags as H
from nms_nodes.cli import main
from nms_nodes.science.identification import FREE_DEFAULT, start_points
from nms_nodes.science.multisine import SPEC_A6
from nms_nodes.science.params import UNSTABLE_COLUMNS
from nms_nodes.science.stability import closed_loop

HALF_K1 = [-(-int(r[0]) // 2) for r in SPEC_A6]
HALF_K2 = [int(r[3]) // 2 for r in SPEC_A6]
HALF = ['nodes.stick_servo.i1_window_s=40.96', f'nodes.stick_servo.i1_k={HALF_K1}',
        'nodes.pilot_display.i2_window_s=40.96', f'nodes.pilot_display.i2_k={HALF_K2}']
CONFIGS = [(s, st) for s in (1, 2, 3, 4) for st in (1, 2, 3)]


def nms(capsys, *args) -> tuple[int, str, str]:
    """The CLI in this process (a traceback fails the test); (exit code, stdout, stderr)."""
    code = main(list(map(str, args)))
    out = capsys.readouterr()
    return code, out.out, out.err


def noise_free(s: int, st: int, *extra) -> list[str]:
    return [f'subject=subject{s}', f'stick={st}', 'remnant=false', 'runs=1',
            'measure_s=40.96', *HALF, *extra]


@pytest.fixture(scope='module')
def noise_free_runs(tmp_path_factory):
    """One noise-free run of every subject and stick (40.96 s window), written once."""
    root = tmp_path_factory.mktemp('noise_free')
    t0 = time.monotonic()
    runs = {key: H.write_runs(root / f's{key[0]}_st{key[1]}', noise_free(*key))[0].parent
            for key in CONFIGS}
    print(f'\nnoise-free runs of {len(CONFIGS)} configurations written in '
          f'{time.monotonic() - t0:.1f} s')
    return runs


def _stable(key) -> bool:
    exp = H.load(noise_free(*key))
    return closed_loop(exp.subject, exp.stick).stable


def test_the_unstable_columns_are_spec_s():
    """SPEC A4's two unstable columns are among the shipped configurations' unstable ones
    (subject 1 has subject 3's software values, so its stick 2 is unstable too)."""
    unstable = {k for k in CONFIGS if not _stable(k)}
    assert set(UNSTABLE_COLUMNS) <= unstable and unstable == {(1, 2), (2, 3), (3, 2)}


@pytest.mark.slow
@pytest.mark.parametrize('key', CONFIGS, ids=[f'S{s}st{st}' for s, st in CONFIGS])
def test_noise_free_runs_identify_to_the_truth(key, noise_free_runs, tmp_path, capsys):
    """A stable column: exit 0, every estimate the true value (to 0.1 %: the simulation's
    numerical error and the transient's remains), finite sd that say what is left, the
    noise-free note, the hardware source and the starts in results.json and the printout.
    An unstable one: exit 2 and one line saying why, nothing written (was: a LinAlgError
    traceback from the noise covariance's Cholesky factorisation)."""
    out = tmp_path / 'r.json'
    code, stdout, stderr = nms(capsys, 'identify', 'roll-tracking', noise_free_runs[key],
                               '--out', out)
    if not _stable(key):
        assert code == 2 and stdout == '' and not out.exists()
        assert stderr.startswith('nms: error: ') and stderr.count('\n') == 1, stderr
        assert 'limits' in stderr and 'unstable' in stderr, stderr
        return
    assert code == 0, stderr
    r = json.loads(out.read_text())
    assert r['noise_free'] is True and r['method']['variance'] == 'noise'
    for n, p in r['parameters'].items():
        assert_allclose(p['value'], p['true'], rtol=1e-3, err_msg=n)
        assert 0 < p['sd'] < 1e-2 * abs(p['true']), (n, p)
        assert 'cramer_rao_sd' not in p
    assert r['configuration']['hardware_source'] == 'recorded subject'
    st = r['method']['starts']
    assert st['n'] == 9 and 1 <= st['reached_best'] <= 9
    assert_allclose([list(s['start'].values()) for s in st['values']],
                    start_points(FREE_DEFAULT))
    assert sum(s['reached_best'] for s in st['values']) == st['reached_best']
    assert r['measurement']['periods_per_run'] == [1] and r['stability']['stable']
    assert 'note: noise-free runs' in stdout
    assert 'fixed (hardware) values: recorded subject' in stdout
    assert f'fit: {st["reached_best"]} of 9 starts reached the best minimum' in stdout


@pytest.mark.slow
def test_several_configurations_in_one_call_and_the_table(noise_free_runs, tmp_path, capsys):
    """Two subjects and sticks in one call: results.json is a list of both, each printed;
    the --table CSV has a column per configuration whose cells are the results' values
    (and sd), the truth to 0.1 %, with J and the stability verdict."""
    keys = [(4, 1), (2, 2)]
    out, table = tmp_path / 'r.json', tmp_path / 't5.csv'
    code, stdout, stderr = nms(capsys, 'identify', 'roll-tracking',
                               *(noise_free_runs[k] for k in keys), '--out', out,
                               '--table', table)
    assert code == 0, stderr
    res = json.loads(out.read_text())
    assert isinstance(res, list) and len(res) == 2
    labels = ['subject4 st1', 'subject2 st2']
    assert [f'{r["configuration"]["subject_file"]}' for r in res] == [
        str(H.load(noise_free(*k)).subject_path) for k in keys]
    for lab in labels:
        assert f'{lab}: 1 runs' in stdout
    rows = list(csv.reader(table.open()))
    assert rows[0] == ['param'] + labels
    body = {row[0]: row[1:] for row in rows[1:]}
    assert list(body) == list(FREE_DEFAULT) + ['J', 'stable']
    for j, r in enumerate(res):
        for n in FREE_DEFAULT:
            p = r['parameters'][n]
            assert body[n][j] == f'{p["value"]:.4g} ({p["sd"]:.2g})'
            value = float(body[n][j].split(' ')[0])
            assert_allclose(value, p['true'], rtol=1e-3)
        assert body['J'][j] == f'{r["J"]:.1f}' and body['stable'][j] == 'true'


@pytest.mark.slow
def test_subject_file_is_the_hardware_source(noise_free_runs, tmp_path, capsys):
    """--subject: the fixed values come from that file, and results and printout say so
    (no true values then: the file need not be what the runs were made with)."""
    exp = H.load(noise_free(4, 1))
    out = tmp_path / 'r.json'
    code, stdout, stderr = nms(capsys, 'identify', 'roll-tracking', noise_free_runs[(4, 1)],
                               '--out', out, '--subject', exp.subject_path)
    assert code == 0, stderr
    r = json.loads(out.read_text())
    assert r['configuration']['hardware_source'] == f'subject file {exp.subject_path}'
    assert f'fixed (hardware) values: subject file {exp.subject_path}' in stdout
    assert all('true' not in p for p in r['parameters'].values())
    assert r['configuration']['fixed']['I_a'] == exp.subject_values['I_a']


def _remnant_runs(root, measure_s):
    return H.write_runs(root, ['subject=subject4', 'runs=1', 'seed=4', f'measure_s={measure_s}',
                               *HALF], at_least=int((15 + 81.92) * 500))[0].parent


@pytest.mark.slow
def test_every_whole_period_is_used(tmp_path, capsys):
    """A measurement of two periods (remnant on, one run): both are averaged and their
    scatter is the run-to-run variance, so the bound is that of two runs; the describing
    functions are those of the two periods' average. 1.5 periods: one is used, and the
    printout says how much is left over."""
    from nms_nodes.identify import load_runs, _segments
    from nms_nodes.science.describing import estimate
    res = {}
    for name, measure in (('one', 40.96), ('two', 81.92), ('one_and_half', 61.44)):
        d = _remnant_runs(tmp_path / name, measure)
        out = tmp_path / f'{name}.json'
        code, stdout, stderr = nms(capsys, 'identify', 'roll-tracking', d, '--out', out,
                                   '--variance', 'pooled')
        assert code == 0, stderr
        res[name] = (json.loads(out.read_text()), stdout, d)
    one, two, half = (res[k][0] for k in ('one', 'two', 'one_and_half'))
    assert two['measurement']['periods_per_run'] == [2]
    assert two['measurement']['repetitions'] == 2
    assert '1 runs x 2 periods of 40.96 s averaged' in res['two'][1]
    for n in FREE_DEFAULT:  # information grows with the periods averaged
        assert_allclose(one['parameters'][n]['cramer_rao_sd']
                        / two['parameters'][n]['cramer_rao_sd'], np.sqrt(2), rtol=1e-9)
    runs = list(load_runs([res['two'][2] / 'run01']).values())[0]
    segs = _segments(runs)
    assert len(segs) == 2
    df = estimate(segs, HALF_K1, HALF_K2, 40.96, variance='pooled')
    got = np.array([p['re'] + 1j * p['im'] for p in two['H_x']['i_1']])
    assert_allclose(got, df.H_x1, rtol=1e-12)
    assert half['measurement']['periods_per_run'] == [1]
    assert_allclose(half['measurement']['unused_s'], 20.48)
    assert 'up to 20.48 s of it is not used' in res['one_and_half'][1]
    # the first period of the two-period run is the one-period run (same seed, a prefix)
    assert_allclose(segs[0]['x_s'], load_runs([res['one'][2] / 'run01'])
                    .popitem()[1][0][2]['x_s'][0])


@pytest.mark.slow
def test_a_made_up_subject_identifies_in_the_time_domain(tmp_path, capsys):
    """A subject unlike SPEC's (its software values outside the table's range, see
    test_identification.MADE_UP), simulated noise-free in the time domain: from the
    population means the fit returns its values."""
    import yaml
    from test_identification import MADE_UP, MADE_UP_HW
    values = dict(MADE_UP_HW, **MADE_UP['high gains'], remnant=False, remnant_std=0.025,
                  remnant_corner=10.0, motor_noise_std=0.0)
    path = tmp_path / 'made_up.yaml'
    path.write_text(yaml.safe_dump(values))
    runs = H.write_runs(tmp_path / 'runs', [f'subject={path}', 'stick=1', 'remnant=false',
                                            'runs=1', 'measure_s=40.96', *HALF])[0].parent
    out = tmp_path / 'r.json'
    code, stdout, stderr = nms(capsys, 'identify', 'roll-tracking', runs, '--out', out)
    assert code == 0, stderr
    r = json.loads(out.read_text())
    for n in FREE_DEFAULT:
        assert_allclose(r['parameters'][n]['value'], values[n], rtol=1e-3, err_msg=n)
    assert r['method']['starts']['reached_best'] >= 1


# ------------------------------------------------------------------ inputs that fail
@pytest.fixture(scope='module')
def tiny_run(tmp_path_factory):
    """One short remnant-on run (quarter-length window, 1 s run-in)."""
    root = tmp_path_factory.mktemp('tiny')
    return H.write_runs(root / 'runs', ['subject=subject4', 'runs=1', 'run_in_s=1.0',
                                        f'measure_s={H.QUARTER_WINDOW_S!r}',
                                        *H.quarter_window()])[0]


def _edited(tmp_path, bag, edit):
    import shutil
    copy = tmp_path / 'edited' / 'run01'
    shutil.copytree(bag, copy)
    m = json.loads((copy / 'manifest.json').read_text())
    edit(m)
    (copy / 'manifest.json').write_text(json.dumps(m))
    return copy


def _drop(*keys):
    def edit(m):
        for k in keys[:-1]:
            m = m[k]
        del m[keys[-1]]
    return edit


def _set(value, *keys):
    def edit(m):
        for k in keys[:-1]:
            m = m[k]
        m[keys[-1]] = value
    return edit


def test_the_tiny_run_identifies(tiny_run, tmp_path, capsys):
    """The run the failure cases below are made from is itself identified; where its
    recording ends before the manifest's measurement does (a repaired bag), the whole
    periods that are there are used, and the printout says so."""
    code, stdout, stderr = nms(capsys, 'identify', 'roll-tracking', tiny_run, '--out',
                               tmp_path / 'r.json')
    assert code == 0, stderr
    cut = _edited(tmp_path, tiny_run, _set(4 * H.QUARTER_WINDOW_S, 'measurement',
                                           'duration_s'))
    code, stdout, stderr = nms(capsys, 'identify', 'roll-tracking', cut, '--out',
                               tmp_path / 'cut.json')
    assert code == 0, stderr
    assert 'note: run01: the recording ends 3 period(s) early (a repaired bag?): 1 used' \
        in stdout
    assert json.loads((tmp_path / 'cut.json').read_text())['measurement'][
        'periods_per_run'] == [1]


def test_an_aborted_run_is_skipped_with_its_reason(tiny_run, tmp_path, capsys):
    """An experiment directory with one e-stopped run: the others are identified, the
    aborted one is named with its reason and counted (as nms identify hardware does)."""
    import shutil
    exp = tmp_path / 'exp'
    shutil.copytree(tiny_run, exp / 'run01')
    def stopped_run(m):  # another recording (its own run_id), e-stopped
        m.update(aborted='emergency stop: experimenter', run_id='another recording', run=2)
    stopped = _edited(tmp_path, tiny_run, stopped_run)
    shutil.copytree(stopped, exp / 'run02')
    code, stdout, stderr = nms(capsys, 'identify', 'roll-tracking', exp, '--out',
                               tmp_path / 'r.json')
    assert code == 0, stderr
    assert f'skipped: {exp / "run02"}: run was aborted (emergency stop: experimenter)' \
        in stdout
    res = json.loads((tmp_path / 'r.json').read_text())
    assert res['n_runs'] == 1 and res['bags'] == [str(exp / 'run01')]
    assert res['skipped'] == [{'bag': str(exp / 'run02'), 'reason': f'{exp / "run02"}: run '
                               'was aborted (emergency stop: experimenter)'}]


@pytest.mark.parametrize('edit, args, words', [
    (_drop('config'), (), 'manifest.json has no config'),
    (_drop('config', 'node_parameters', 'stick_servo', 'i1_k'), (), 'i1_k'),
    (_set('long', 'measurement', 'duration_s'), (), "duration_s='long' is not a number"),
    (_set(5.0, 'measurement', 'start_s'), (), 'recording ends before'),
    (_set('killed', 'aborted'), (), 'run was aborted (killed)'),
    (_set(False, 'config', 'node_parameters', 'pilot_display', 'i2_enabled'), (),
     'i_2 is off'),
    (_set(H.QUARTER_K1, 'config', 'node_parameters', 'pilot_display', 'i2_k'), (),
     'i_1 and i_2 both excite'),
    (_set(10.0, 'config', 'node_parameters', 'pilot_display', 'i2_window_s'), (),
     'different windows'),
    (None, ('--free', 'K_p,K_p'), 'given twice'),
    (None, ('--free', 'I_a'), 'cannot fit'),
    (None, ('--subject', 'nobody.yaml'), 'no such file'),
    (None, ('--variance', 'runs'), 'need at least 2 runs or periods'),
    (None, ('--out', '.'), 'is a directory'),
    (None, ('--table', '.'), 'is a directory'),
], ids=lambda v: v if isinstance(v, str) else '')
def test_what_cannot_be_identified_is_one_line(tiny_run, tmp_path, capsys, edit, args,
                                               words):
    """Edited manifests and bad options: exit 2, one line naming the problem, nothing
    written -- never a traceback."""
    bag = _edited(tmp_path, tiny_run, edit) if edit else tiny_run
    out = tmp_path / 'r.json'
    if '--out' in args:
        cmd = ['identify', 'roll-tracking', bag, *args]
    else:
        cmd = ['identify', 'roll-tracking', bag, '--out', out, *args]
    code, stdout, stderr = nms(capsys, *cmd)
    assert code == 2 and stdout == '', (stdout, stderr)
    assert stderr.startswith('nms: error: ') and stderr.count('\n') == 1, stderr
    assert words in stderr, stderr
    assert not out.exists()
