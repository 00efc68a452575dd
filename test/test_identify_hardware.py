"""``nms identify hardware`` (SPEC A5) end to end on stick-perturbation bags, ``nms design
hardware``, and the chain into ``nms identify roll-tracking --hardware``.

Sessions are written by helpers_hw_bags (simulate_test's records in the contract's layouts,
EMG at twice the servo rate with heartbeat cross-feed, 9 calibration holds) and, once, by
the node graph's own reference simulation (its records and the orchestrator's manifest).
"""

import json
from pathlib import Path
import shutil

import numpy as np
import pytest

import helpers_bags as RB
import helpers_hw_bags as H
from nms_nodes import identify_hardware as IH
from nms_nodes.cli import main
from nms_nodes.design_hardware import IDENTIFIABLE_SD
from nms_nodes.science import hardware_id as hi
from nms_nodes.science import params as P

HW = ('B_m', 'I_a', 'K_pec', 'B_c')


def nms(capsys, *args) -> tuple[int, str, str]:
    code = main(list(map(str, args)))
    out = capsys.readouterr()
    return code, out.out, out.err


def truth(key) -> dict:
    return H.UNLIKE if key == 'unlike' else P.HARDWARE[key]


KEYS = (1, 2, 3, 4, 'unlike')


@pytest.mark.slow
def test_mean_hardware_estimates_of_each_subject_are_near_the_truth(tmp_path):
    """A session of 8 tests (8 offset forces) of each SPEC A2 subject and of one unlike them,
    identified in one call from bags through the EMG pipeline (cardiac removal, SRE, each
    session's calibration): every recording accepted, one Table-2 row per subject, and the
    mean of each of B_m, I_a, K_pec, B_c within 10 % of the truth where 8 recordings can
    show that (the Cramer-Rao sd of the mean below 4 % of the value: I_a and B_c), else
    within 2.5 of those sds (B_m, 5 %, and K_pec, 7-17 %, per mean of 8;
    bench/hardware_id_batch.py checks 10 % on 130 tests)."""
    dirs = []
    for i, key in enumerate(KEYS):
        H.write_session(tmp_path / f's{key}', key, H.spread_tests(8, seed=i + 1), seed=7)
        dirs.append(tmp_path / f's{key}')
    res = IH.identify_sessions(dirs, jobs=2, progress='none')
    names = {1: 'subject1', 2: 'subject2', 3: 'subject3', 4: 'subject4', 'unlike': 'unlike'}
    assert set(res['subjects']) == set(names.values())
    for key in KEYS:
        sub = res['subjects'][names[key]]
        assert sub['n_recordings'] == 8 and sub['n_accepted'] == 8, (key, res['recordings'])
        t2 = sub['table2']
        for p in HW:
            true = truth(key)[p]
            se = t2[p]['cr_sd'] / np.sqrt(t2[p]['n'])
            tol = 0.10 * true if se < 0.04 * true else 2.5 * se
            assert abs(t2[p]['mean'] - true) < tol, (key, p, t2[p], true)
            assert t2[p]['n'] == 8 and t2[p]['sigma'] > 0
        assert sub['fixed'] == {'K_e': truth(key)['K_e'], 'K_c': truth(key)['K_c'],
                                'm_max': 40.0}
        # K_q and tau_q: not determined per recording (no per-test mean printed), pooled
        # over the session (their accuracy: test_hardware_pooled; through the EMG the
        # pooled fit meets the errors-in-variables bias of docs/methods.md)
        assert set(sub['undetermined']) == {'K_q', 'tau_q'}, sub['undetermined']
        (pe,) = sub['pooled']
        assert pe['n_tests'] == 8 and pe['converged'] and pe['session'] == sub['sessions'][0]
        for p in ('K_q', 'tau_q'):
            e = pe['estimates'][p]
            assert e['value'] > 0 and 0 < e['cramer_rao_sd'] < t2[p]['cr_sd'], (key, p, e)
    text = IH.summary_text(IH._clean(res))
    assert not any(ln.split()[:1] in (['K_q'], ['tau_q']) for ln in text.splitlines()
                   if ln.startswith('  K_q ') or ln.startswith('  tau_q ')), text
    assert text.count('K_q: no per-test mean: one recording does not determine K_q') == 5
    assert text.count('pooled over the 8 accepted tests') == 10, text
    assert text.count(IH.POOLED_CAVEAT) == 5 and ' 1 (Cramer-Rao' not in text, text


def _break(i, recs, man):
    """Run i of the session below: 9, 10 are fine; 11 clipped; 12 without EMG; 13 cut
    short inside its test signal; 14 with another graph's topics only."""
    if i == 11:
        st = recs[H.STICK_T]
        st[2700:2710, -1] = 1 + 8          # position and acceleration limit in the test
    elif i == 12:
        del recs[H.EMG_RAW_T]
    elif i == 13:
        for t in list(recs):
            recs[t] = recs[t][:len(recs[t]) * 3000 // len(recs[H.PERT_T])]
    elif i == 14:
        for t in (H.STICK_T, H.PERT_T, H.EMG_RAW_T):
            del recs[t]


@pytest.fixture(scope='module')
def broken(tmp_path_factory):
    root = tmp_path_factory.mktemp('hw')
    bags = H.write_session(root / 'session', 3, H.spread_tests(6), seed=3, edit=_break)
    return root / 'session', bags


def test_clipped_missing_emg_cut_short_and_wrong_topics_are_reported_and_skipped(
        broken, tmp_path, capsys):
    """Each unusable run has its one-line reason in results.json and the printout; the two
    good tests are identified; the command ends normally (exit 0) with its files."""
    session, bags = broken
    out, table, report = tmp_path / 'r.json', tmp_path / 't2.csv', tmp_path / 'rep'
    code, stdout, stderr = nms(capsys, 'identify', 'hardware', session, '--out', out,
                               '--table', table, '--report', report, '--jobs', 2)
    assert code == 0, stderr
    r = json.loads(out.read_text())
    by_bag = {Path(x['bag']).name: x for x in r['recordings']}
    assert by_bag['run10']['status'] == 'accepted' and by_bag['run11']['status'] == 'accepted'
    assert by_bag['run12']['status'] == 'skipped'
    assert by_bag['run12']['reason'].startswith('clipped: the stick was at its limits '
                                                '(position, acceleration) in 10 of')
    skipped = {Path(x['bag']).name: x['reason'] for x in r['skipped']}
    assert set(skipped) == {'run13', 'run14', 'run15'}
    assert 'no /nms/emg/raw in this bag (no EMG)' in skipped['run13']
    assert 'recording ends inside the test signal' in skipped['run14']
    assert 'not a stick-perturbation run' in skipped['run15']
    for why in [by_bag['run12']['reason'], *skipped.values()]:
        assert '\n' not in why and why in stdout
    sub = r['subjects']['subject3']
    assert (sub['n_recordings'], sub['n_accepted'], sub['n_skipped']) == (3, 2, 1)
    assert sub['table2']['B_m']['n'] == 2
    est = by_bag['run10']['estimates']
    assert set(est) == set(hi.FREE) and all(v['cramer_rao_sd'] > 0 for v in est.values())
    rows = table.read_text().splitlines()
    assert rows[0].startswith('subject,B_m mean') and rows[1].startswith('subject3,')
    assert (report / 'by_offset.png').stat().st_size > 10000
    md = (report / 'summary.md').read_text()
    assert 'clipped' in md and "{'" not in md  # no Python dict printed
    assert 'fixed K_e 30 Nm/rad, K_c 300 Nm/rad' in md
    assert r['calibrations'][0]['holds'] == 9


def test_a_test_run_without_its_sessions_holds_is_skipped(broken, tmp_path):
    """A test run given alone has no calibration: skipped, saying to give the session."""
    session, bags = broken
    res = IH.identify_sessions([bags[9]], jobs=1, progress='none')
    (rec,) = res['recordings']
    assert rec['status'] == 'skipped' and 'no calibration hold' in rec['reason']


def test_a_run_given_twice_counts_once(broken, tmp_path):
    session, bags = broken
    copy = tmp_path / 'copy'
    shutil.copytree(bags[9], copy)
    res = IH.identify_sessions([bags[9], copy], jobs=1, progress='none')
    assert [Path(s['bag']).name for s in res['skipped']] == ['copy']
    assert 'the same run as' in res['skipped'][0]['reason']


def test_cli_errors_are_one_line_and_exit_2(broken, tmp_path, capsys):
    session, _ = broken
    cases = [
        (['identify', 'hardware', tmp_path / 'nope', '--out', tmp_path / 'r.json'],
         'no recording to identify: '),
        (['identify', 'hardware', session, '--out', tmp_path], 'is a directory'),
        (['identify', 'hardware', session, '--out', tmp_path / 'r.json', '--jobs', 0],
         '--jobs 0: must be 1 or more'),
        (['identify', 'roll-tracking', session / 'run10', '--out', tmp_path / 'r.json',
          '--hardware', tmp_path / 'missing.json'], 'no such file (--hardware)'),
    ]
    for args, what in cases:
        code, _, err = nms(capsys, *args)
        assert code == 2, (args, err)
        assert err.startswith('nms: error: ') and what in err and err.count('\n') == 1, err


@pytest.mark.parametrize('subject', ['subject2', 'subject4'])
def test_design_hardware_reports_what_the_bound_says_about_K_e_and_K_c(subject, capsys):
    """The sds of the six per recording, and K_e, K_c judged by the bound itself: for
    subject 4 it agrees with SPEC A5 (K_e not identifiable), for subject 2 it does not
    (K_c = 3000 and K_e are pinned by the test signal) -- printed as such."""
    code, out, err = nms(capsys, 'design', 'hardware', '--set', f'subject={subject}')
    assert code == 0, err
    for p in hi.FREE:
        assert f'\n  {p:6s} ' in out
    lines = {p: next(ln for ln in out.splitlines() if ln.strip().startswith(f'{p}: sd'))
             for p in ('K_e', 'K_c')}
    rel = {p: float(lines[p].split('(')[1].split(' %')[0]) / 100 for p in lines}
    for p, ln in lines.items():
        assert ('IDENTIFIABLE' in ln) == (rel[p] < IDENTIFIABLE_SD), ln
    verdict = out.splitlines()[-1]
    if subject == 'subject2':
        assert 'DISAGREES' in verdict and rel['K_e'] < 0.25 and rel['K_c'] < 0.25
    else:
        assert rel['K_e'] > 0.25 and 'K_e: sd' in out


def test_design_hardware_refuses_a_bad_key_in_one_line(capsys):
    code, _, err = nms(capsys, 'design', 'hardware', '--set', 'offsets_n=3')
    assert code == 2 and 'offsets_n=3 must be a list of forces' in err


def test_hardware_for_names_what_is_missing(tmp_path):
    good = {'format': 'nms-hardware-identification/1', 'subjects': {'subject3': {
        'table2': {p: {'mean': v, 'n': 5} for p, v in P.HARDWARE[3].items()},
        'fixed': {'K_e': 30.0, 'K_c': 300.0}, 'n_accepted': 5}}}
    f = tmp_path / 'hw.json'
    f.write_text(json.dumps(good))
    values, text = IH.hardware_for(f, 'subject3')
    assert values == {k: P.HARDWARE[3][k] for k in ('B_m', 'I_a', 'K_pec', 'B_c', 'K_e',
                                                    'K_c')}
    assert 'means of 5 accepted recordings' in text
    with pytest.raises(IH.IdentificationError, match=r"no hardware for subject 'subject4' "
                                                     r'\(has: subject3\)'):
        IH.hardware_for(f, 'subject4')
    good['subjects']['subject3']['table2'] = {}
    f.write_text(json.dumps(good))
    with pytest.raises(IH.IdentificationError, match='no accepted estimate of B_m'):
        IH.hardware_for(f, 'subject3')
    f.write_text('{')
    with pytest.raises(IH.IdentificationError, match='not JSON'):
        IH.hardware_for(f, 'subject3')


@pytest.mark.slow
def test_roll_tracking_identified_on_the_estimated_hardware(broken, tmp_path, capsys):
    """The chain: the hardware identified from a subject-3 session is what the roll-tracking
    fit of a subject-3 run holds fixed (K_e, K_c as fixed there), and its results say so;
    a subject the hardware results lack is one line, exit 2."""
    session, _ = broken
    hw = tmp_path / 'hw.json'
    assert nms(capsys, 'identify', 'hardware', session, '--out', hw, '--jobs', 2)[0] == 0
    t2 = json.loads(hw.read_text())['subjects']['subject3']['table2']
    runs = RB.write_runs(tmp_path / 'rt', ['subject=subject3', 'remnant=false', 'runs=1',
                                           'measure_s=20.48', *RB.quarter_window()])
    out = tmp_path / 'rt.json'
    code, stdout, err = nms(capsys, 'identify', 'roll-tracking', runs[0].parent, '--out', out,
                            '--hardware', hw)
    assert code == 0, err
    r = json.loads(out.read_text())
    src = r['configuration']['hardware_source']
    assert src.startswith(f'hardware results {hw} (subject subject3, means of 2 accepted')
    assert src in stdout
    fixed = r['configuration']['fixed']
    for p in HW:
        assert fixed[p] == t2[p]['mean']
    assert (fixed['K_e'], fixed['K_c']) == (30.0, 300.0)
    for p, v in r['parameters'].items():    # the hardware is off by its estimation error
        assert abs(v['value'] - v['true']) < 0.3 * abs(v['true']), (p, v)
    other = json.loads(hw.read_text())
    other['subjects'] = {'subject4': other['subjects']['subject3']}
    hw4 = tmp_path / 'hw4.json'
    hw4.write_text(json.dumps(other))
    code, _, err = nms(capsys, 'identify', 'roll-tracking', runs[0].parent, '--out', out,
                       '--hardware', hw4)
    assert code == 2 and "no hardware for subject 'subject3' (has: subject4)" in err
    assert err.count('\n') == 1


@pytest.mark.slow
def test_a_session_of_the_node_graphs_reference_simulation_is_identified(tmp_path):
    """Bags of the graph's own records (nms_nodes.graph.reference_simulation, which the node
    graph reproduces bit for bit) with the orchestrator's manifests: 9 holds and the two
    signals at one offset force; both tests accepted, B_c and I_a within 10 % (their bound
    per recording is 1-2 %)."""
    from nms_nodes import config as C
    from nms_nodes import graph as G
    exp = C.load_experiment(C.config_dir() / 'experiments' / 'hardware_perturbation.yaml',
                            ['domain_id=0', 'repetitions=1', 'offsets_n=[6.0]'])
    params = C.node_parameters(exp)
    out = tmp_path / 'session'
    for r, tr in enumerate(exp.trials(), start=1):
        n = tr.n_ticks(exp.values['rate_hz'])
        recs = G.reference_simulation(params, n, exp.values['seed'] + r - 1,
                                      exp.values['block_ticks'], tr.as_dict())
        bag = out / f'run{r:02d}'
        H.write_bag(bag, recs, None)
        _graph_manifest(bag, exp, params, r, n, tr.as_dict())
    res = IH.identify_sessions([out], jobs=2, progress='none')
    sub = res['subjects']['subject3']
    assert (sub['n_recordings'], sub['n_accepted']) == (2, 2), res['recordings']
    for p in ('I_a', 'B_c'):
        assert abs(sub['table2'][p]['mean'] - P.HARDWARE[3][p]) < 0.1 * P.HARDWARE[3][p]


def _graph_manifest(bag, exp, params, r, n, trial):
    from types import SimpleNamespace
    import uuid
    from nms_nodes.orchestrator.manifest import write_manifest

    def proc(report):
        return SimpleNamespace(popen=SimpleNamespace(pid=None, poll=lambda: 0),
                               report=report, fault={}, safe={}, status={})
    procs = {k: proc({'run': r, 'stats': None}) for k in params}
    procs['recorder'] = proc({'run': r, 'topics': {}})
    write_manifest(bag, exp=exp, params=params, procs=procs, run=r,
                   seed=exp.values['seed'] + r - 1, wall=1.0, cpus={'layout': 'free'},
                   run_id=uuid.uuid4().hex, started_at=0.0, n_ticks=n, trial=trial)
