"""Study B's analysis (SPEC B5, ``nms analyze virtual-limb``) on simulated sessions: the
measures and fits against closed forms, the detector against the model subjects' own record,
over- and undershoot of dynamics switches, learning, the group statistics, bad input, CLI.

Sessions: one full force-generator session (276 trials, ~3 s) and a short two-group study
(3 subjects per group, 2 blocks x 30 trials, switches at trials 5, 15, 25; ~12 s of CPU),
each simulated once per module."""

from dataclasses import replace
import json
import math

import numpy as np
from numpy.testing import assert_allclose, assert_array_equal
import pytest
from scipy import stats
from scipy.integrate import solve_ivp

from nms_nodes.analysis import virtual_limb as V
from nms_nodes.cli import main
from nms_nodes.science.limb.params import (FORCE_GENERATOR, LimbParams, MUSCLE, PlantParams,
                                           ProtocolParams)
from nms_nodes.science.limb.plant import friction_torque, passive_torque, PlantState
from nms_nodes.science.limb.simulate import simulate_session

SHORT = ProtocolParams(blocks=2, trials_per_block=30, switch_trials=(5, 15, 25))
DEG = math.pi / 180.0


@pytest.fixture(scope='module')
def full_fg():
    """A full force-generator session and its analysis."""
    sd = V.SessionData.from_session(simulate_session(FORCE_GENERATOR, seed=1), 'fg1')
    return sd, V.analyze([sd])


@pytest.fixture(scope='module')
def study():
    """Three model subjects per group over the short protocol, and their analysis."""
    sessions = [V.SessionData.from_session(
        simulate_session(g, seed=100 + k, protocol=SHORT), f's{k}', protocol=SHORT)
        for g in (MUSCLE, FORCE_GENERATOR) for k in range(3)]
    return sessions, V.analyze(sessions)


# -- closed forms ------------------------------------------------------------------------------

def test_performance_scaling_and_normalisation():
    # 13 deg and 2.3 s are the ends of the scales: distance sqrt(2); 0 deg and 0.8 s: 0
    assert_allclose(V.performance([13 * DEG, 0.0, 6.5 * DEG], [2.3, 0.8, 1.55]),
                    [-math.sqrt(2.0), 0.0, -math.sqrt(0.5)])
    assert V.performance(0.0, 0.5) == 0.0          # faster than 0.8 s: scaled value 0
    assert V.performance(26 * DEG, 0.8) == pytest.approx(-2.0)   # not capped above


def test_learning_bins_are_13_for_240_standard_trials():
    bins = V.learning_bins(240)
    assert len(bins) == 13
    assert bins[0] == (0, 5) and bins[1] == (0, 20) and bins[-1] == (220, 240)
    assert all(b[1] - b[0] == 20 and b[0] == a[1] for a, b in zip(bins[1:], bins[2:]))
    assert len(V.learning_bins(59)) == 3          # a partial last bin is left out


def test_exponential_fit_recovers_a_known_time_constant():
    n = np.arange(1, 241, dtype=float)
    y = 1.2 - 1.5 * np.exp(-(n - 1.0) / 37.0)
    f = V.fit_exponential(n, y)
    assert f['ok'] and f['tau'] == pytest.approx(37.0, rel=1e-6)
    assert f['asymptote'] == pytest.approx(1.2, rel=1e-6)
    assert f['amplitude'] == pytest.approx(-1.5, rel=1e-6)
    rng = np.random.default_rng(3)
    f = V.fit_exponential(n, y + 0.1 * rng.standard_normal(n.size))
    assert f['ok'] and abs(f['tau'] - 37.0) < 3.0 * f['tau_se'] and f['tau_se'] < 8.0
    # no learning: no time constant within the bounds; the failure says why
    for _ in range(5):
        flat = V.fit_exponential(n, 0.3 + 0.1 * rng.standard_normal(n.size))
        assert not flat['ok']
        assert flat['reason'].startswith(('tau not determined', 'tau at its bound'))
    assert V.fit_exponential([1, 2, 3], [0, 1, 2])['reason'].startswith('too few')


def test_welch_t_test_wrapper_matches_closed_form_and_scipy():
    rng = np.random.default_rng(0)
    a, b = rng.normal(0.0, 1.0, 9), rng.normal(0.8, 2.0, 13)
    r = V.ttest_ind(a, b, ('A', 'B'))
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    t = (a.mean() - b.mean()) / math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va ** 2 / (a.size - 1) + vb ** 2 / (b.size - 1))
    assert r['statistic'] == pytest.approx(t, rel=1e-12)
    assert r['df'] == pytest.approx(df, rel=1e-12)
    assert r['p'] == pytest.approx(2.0 * stats.t.sf(abs(t), df), rel=1e-10)
    ref = stats.ttest_ind(a, b, equal_var=False)
    assert r['p'] == pytest.approx(ref.pvalue, rel=1e-12)
    assert 'Welch' in r['test'] and r['n'] == [9, 13]
    assert V.ttest_ind([1.0], b)['problem']
    one = V.ttest_1samp(a, 0.0)
    assert one['df'] == a.size - 1
    assert one['statistic'] == pytest.approx(a.mean() / (a.std(ddof=1) / 3.0), rel=1e-12)


def test_velocity_peaks_need_150_ms_and_10_deg_s():
    rate = 75.0
    t = np.arange(150) / rate

    def bump(t0, h, w=0.08):
        return h * np.exp(-0.5 * ((t - t0) / w) ** 2)
    two = bump(0.5, 60 * DEG) + bump(1.0, 30 * DEG)
    assert len(V.velocity_peaks(two, rate)) == 2
    # 10 deg/s above the trough between them, not less
    shallow = bump(0.5, 60 * DEG, 0.2) + bump(0.85, 8 * DEG, 0.05)
    assert len(V.velocity_peaks(shallow, rate)) == 1
    # 150 ms apart: two sharp peaks 8 frames (107 ms) apart count once
    close = np.zeros(150)
    close[[40, 48]] = 60 * DEG
    assert len(V.velocity_peaks(close, rate)) == 1
    close[:] = 0.0
    close[[40, 52]] = 60 * DEG        # 12 frames: 160 ms
    assert len(V.velocity_peaks(close, rate)) == 2


def test_activation_minimum_walks_back_over_ripples():
    a = np.array([0.0, 0.2, 0.3, 0.2, 0.05, 0.05, 0.1, 0.39, 0.4, 0.385, 0.4, 0.3, 0.1])
    # from a point after the second peak: its peak (index 10), back over the 4 % ripple at
    # 9 and the peak at 8, to the last sample of the flat minimum (5)
    assert V.activation_minimum(a, 12, 0) == (10, 5)
    # no minimum 5 % below the peak after the first velocity peak
    assert V.activation_minimum(a, 12, 7) == (10, None)


def test_resimulated_stop_matches_an_independent_integration():
    """From a moving limb with activation held at 0 (force generator: no force), the stop is
    where friction and passive torque bring the limb below the stop speed (solve_ivp)."""
    pp = PlantParams(actuator=FORCE_GENERATOR)
    lb = LimbParams()
    th0, om0 = 20 * DEG, 60 * DEG
    theta, dt = V.resimulate_stop(PlantState(th0, om0, 0.0, math.nan, math.nan), 0.0, pp)

    def rhs(t, x):
        return [x[1], float(friction_torque(x[1], lb) + passive_torque(x[0], lb)) / 0.5]
    ev = lambda t, x: x[1] - 4 * DEG   # noqa: E731
    ev.terminal = True
    sol = solve_ivp(rhs, (0, 5), [th0, om0], events=ev, rtol=1e-10, atol=1e-12,
                    max_step=1e-3)
    t_ev, th_ev = sol.t_events[0][0], sol.y_events[0][0][0]
    # the stop is the first frame below the stop speed: at most one frame after the event
    assert 0.0 <= dt - t_ev <= 1.0 / 75.0 + 1e-9
    assert theta == pytest.approx(th_ev, abs=4 * DEG / 75.0 + 1e-5)
    # a limb at rest stays where it is
    assert V.resimulate_stop(PlantState(th0, 0.0, 0.0, math.nan, math.nan), 0.0, pp) == (
        pytest.approx(th0), 0.0)


# -- the session form ---------------------------------------------------------------------------

def test_npz_round_trip_and_documented_columns(full_fg, tmp_path):
    sd, _ = full_fg
    assert set(sd.samples) == set(V.SAMPLE_COLUMNS) and set(sd.trials) == set(V.TRIAL_COLUMNS)
    assert set(V.SAMPLE_UNITS) == set(V.SAMPLE_COLUMNS)
    assert set(V.TRIAL_UNITS) == set(V.TRIAL_COLUMNS)
    fg = sd.samples['actuator'] == FORCE_GENERATOR
    assert np.isnan(sd.samples['l_ce'][fg]).all() and np.isfinite(sd.samples['l_ce'][~fg]).all()
    back = V.SessionData.load_npz(sd.save_npz(tmp_path / 'a.npz'))
    for c in V.SAMPLE_COLUMNS:
        assert_array_equal(back.samples[c], sd.samples[c])
    for c in V.TRIAL_COLUMNS:
        assert_array_equal(back.trials[c], sd.trials[c])
    assert (back.group, back.subject, back.n_scheduled) == (FORCE_GENERATOR, 'fg1', 276)
    assert back.femg_mvc == sd.femg_mvc and back.plant_params() == PlantParams()
    assert back.problem() is None


# -- SPEC B5 on the model subjects --------------------------------------------------------------

def test_detector_against_the_model_subjects_record(full_fg, study):
    """Hits, misses and false alarms of the detector, the model subjects' own record as the
    truth. Achieved (seeded): force generator -> muscle switches 12/12 (full session) and
    18/18 (study), no false alarm; over every trial: full session 114 hits, 7 misses, 0
    false alarms of 276 trials, study 260 hits, 25 misses, 0 false alarms of 360; of the
    corrections begun before the stop 0.95 and 0.98 found (the misses are corrections of
    1.5-3 deg that merge with the primary movement's velocity peak)."""
    for res in (full_fg[1], study[1]):
        c = res['detection']['against_record']
        sw = c['switch_fg_to_muscle']
        assert sw['hits'] >= sw['trials'] - 1 and sw['false_alarms'] == 0
        allt = c['all_trials']
        print(f'\nall trials: {allt["hits"]} hits, {allt["misses"]} misses, '
              f'{allt["false_alarms"]} false alarms of {allt["trials"]}; '
              f'in movement: hit rate {allt["in_movement"]["hit_rate"]:.2f}')
        assert allt['hits'] + allt['misses'] >= 100       # there were corrections to find
        assert allt['in_movement']['hit_rate'] >= 0.85
        assert allt['false_alarm_rate'] <= 0.05


def test_force_generator_to_muscle_undershoots_before_correction(full_fg, study):
    sd, res = full_fg
    rows = [r for r in res['detection']['trials'] if r['fg_to_muscle']]
    assert len(rows) == 12
    for r in rows:
        row = np.nonzero((sd.trials['index'] == r['n'] - 1) & ~sd.trials['voided'])[0][-1]
        # the re-simulated stop is where the subject itself predicted its primary movement
        # to end (its record), and short of where the corrected movement ended
        assert r['theta_resim'] == pytest.approx(sd.trials['theta_primary'][row], abs=1 * DEG)
        assert r['theta_resim'] < r['theta_end'] - 5 * DEG
    for out in (res, study[1]):
        g = out['switches']['groups'][FORCE_GENERATOR]
        assert g['expected'] == 'undershoot' and g['mean'] < -10 * DEG


def test_muscle_to_force_generator_overshoots(study):
    g = study[1]['switches']['groups'][MUSCLE]
    assert g['direction'] == 'muscle -> force generator'
    assert g['mean'] > 10 * DEG and g['test']['p'] < 0.05 and g['test']['df'] == 2
    per = study[1]['switches']['subjects']
    assert all(c['error_before_correction'][2] > 8 * DEG for c in per if c['group'] == MUSCLE)


def test_learning_curves_improve_and_time_constants_are_reported(full_fg, study):
    res = full_fg[1]
    curve = res['learning']['subjects'][0]
    assert len(curve['bins']) == 13
    perf = [b['performance'] for b in curve['bins']]
    assert np.mean(perf[-4:]) > perf[0] + 0.5
    f = curve['fits']['performance']
    assert f['ok'] and 2.0 < f['tau'] < 100.0
    # the zero of performance: the mean of the first five trials
    assert curve['bins'][0]['performance'] == pytest.approx(0.0, abs=1e-12)
    for g, gd in study[1]['learning']['groups'].items():
        assert gd['n_subjects'] == 3 and len(gd['bins']) == 3
        assert gd['bins'][-1]['performance']['mean'] > gd['bins'][0]['performance']['mean']
        assert gd['bins'][-1]['abs_error']['mean'] < gd['bins'][0]['abs_error']['mean']
        assert gd['tau']['performance']['n'] == 3
        assert math.isfinite(gd['tau']['performance']['se'])


def test_generalisation_is_relative_to_the_same_blocks_standard_trials(study):
    sessions, res = study
    sd = sessions[0]
    tr = res['trials']
    sel = np.array(tr['subject']) == sd.subject
    sel &= np.array(tr['group']) == sd.group
    kind, block = np.array(tr['kind'])[sel], np.array(tr['block'])[sel]
    perf = np.array(tr['performance'])[sel]
    for b in (1, 2):
        want = perf[(kind == 'near') & (block == b)].mean() - \
            perf[(kind == 'standard') & (block == b)].mean()
        got = res['relative']['near']['subjects'][0]['performance'][b]
        assert got == pytest.approx(want, rel=1e-12)


def test_group_statistics_run_and_name_their_methods(study):
    st = study[1]['statistics']
    mm = st['mixed_models'][0]
    assert 'MixedLM' in mm['test'] and 'random intercept per subject' in mm['test']
    assert mm['n_subjects'] == 6 and mm['n_obs'] == 12 and not mm['problem']
    terms = {f['term']: f for f in mm['fixed_effects']}
    prac = terms['practice: per unit ln(trial)']
    assert prac['estimate'] > 0.0 and prac['p'] < 0.01 and prac['test'] == 'Wald z-test'
    assert 'group: force generator - muscle' in terms
    assert len(st['block_t_tests']) == 2 * 5
    for t in st['block_t_tests'] + [st['time_constant_t_test']]:
        assert 'Welch' in t['test'] and t['n'] == [3, 3]
        assert math.isfinite(t['df']) and math.isfinite(t['statistic']) and 0 <= t['p'] <= 1


def test_speeds_are_reported_next_to_specs(study):
    sp = study[1]['speeds']
    assert sp['spec_deg_s'] == {'mean': 36.0, 'peak': 52.0}
    for g in (MUSCLE, FORCE_GENERATOR):
        s = sp['groups'][g]
        assert 20.0 < s['mean_deg_s']['mean'] < s['peak_deg_s']['mean'] < 300.0


# -- bad input ---------------------------------------------------------------------------------

def test_bad_sessions_and_voided_trials_are_skipped_with_reasons(study):
    sessions = study[0]
    good = sessions[0]
    no_cal = replace(good, subject='nocal', femg_mvc=math.nan)
    flat = replace(good, subject='flat', femg_mvc=good.femg_rest * 1.2)
    keep = good.trials['index'] < 50
    short = replace(good, subject='short', trials={c: v[keep] for c, v in good.trials.items()})
    broken = replace(good, subject='broken', samples={**good.samples,
                                                      'theta': good.samples['theta'][:-5]})
    # an EMG dropout mid-trial: the task voided trial 7 and ran it again
    tr = {c: np.insert(v.astype(object) if c == 'reason' else v, 6, v[6])
          for c, v in sessions[1].trials.items()}
    tr['voided'][6], tr['reason'][6] = True, 'EMG dropout: no samples for 0.5 s'
    tr['movement_time'][6] = tr['theta_end'][6] = math.nan
    voided = replace(sessions[1], trials=tr)
    res = V.analyze([good, no_cal, flat, short, broken, voided, sessions[3], sessions[4]])
    why = {s['subject']: s['reason'] for s in res['skipped']}
    assert why['nocal'].startswith('calibration missing')
    assert why['flat'].startswith('calibration degenerate: FEMG_MVC')
    assert why['short'] == 'cut short: 50 of 60 scheduled trials completed'
    assert why['broken'] == 'sample columns of unequal length'
    assert all('\n' not in r for r in why.values())
    assert res['voided_trials'] == [{'subject': 's1', 'group': MUSCLE, 'trial': 7,
                                     'reason': 'EMG dropout: no samples for 0.5 s'}]
    assert res['n_sessions'] == {MUSCLE: 2, FORCE_GENERATOR: 2}
    used = [s for s in res['sessions'] if s['subject'] == 's1'][0]
    assert used['completed_trials'] == 60 and used['voided_attempts'] == 1
    # nothing usable: a result that says so, not an exception
    assert V.analyze([no_cal])['problem'] == 'no session could be analysed'


def test_files_that_are_not_sessions_are_skipped(tmp_path, study):
    study[0][0].save_npz(tmp_path / 'ok.npz')
    np.savez(tmp_path / 'other.npz', t=np.arange(3.0))
    (tmp_path / 'junk.npz').write_bytes(b'not a zip')
    sessions, skipped = V.load_sessions([tmp_path])
    assert len(sessions) == 1
    reasons = {s['source'].rsplit('/', 1)[-1]: s['reason'] for s in skipped}
    assert reasons['other.npz'].startswith('not a virtual-limb session file')
    assert reasons['junk.npz'].startswith('not a readable .npz file')


# -- the command --------------------------------------------------------------------------------

def test_cli_writes_results_figures_and_summaries(tmp_path, study, capsys):
    for sd in study[0]:
        sd.save_npz(tmp_path / 'in' / sd.group / f'{sd.subject}.npz')
    out, rep = tmp_path / 'results.json', tmp_path / 'report'
    assert main(['analyze', 'virtual-limb', str(tmp_path / 'in'), '--out', str(out),
                 '--report', str(rep)]) == 0
    assert 'learning time constant' in capsys.readouterr().out
    res = json.loads(out.read_text())
    for key in ('sessions', 'skipped', 'voided_trials', 'trials', 'learning', 'relative',
                'detection', 'switches', 'speeds', 'statistics', 'performance_shift'):
        assert key in res, key
    assert res['n_sessions'] == {MUSCLE: 3, FORCE_GENERATOR: 3}
    for name in ('learning_curves.png', 'generalisation_switch.png'):
        data = (rep / name).read_bytes()
        assert data[:8] == b'\x89PNG\r\n\x1a\n' and len(data) > 20000
    page = (rep / 'summary.html').read_text()
    assert '<table' in page and 'learning_curves.png' in page and 'Welch' in page
    md = (rep / 'summary.md').read_text()
    assert '| subject | group | tau |' in md and 'MixedLM' in md


@pytest.mark.parametrize('case,msg', [
    ('missing', 'no such file or directory'),
    ('empty', 'no session (.npz file or virtual-limb bag)'),
    ('all bad', 'no session could be analysed: 1 skipped'),
])
def test_cli_errors_are_one_line_exit_2(tmp_path, capsys, study, case, msg):
    args = [str(tmp_path / 'nonexistent')] if case == 'missing' else [str(tmp_path)]
    if case == 'all bad':
        replace(study[0][0], femg_mvc=math.nan).save_npz(tmp_path / 'nocal.npz')
    out = tmp_path / 'r.json'
    assert main(['analyze', 'virtual-limb', *args, '--out', str(out)]) == 2
    cap = capsys.readouterr()
    assert cap.err.startswith('nms: error: ') and msg in cap.err and cap.err.count('\n') == 1
    assert not out.exists()
    if case == 'all bad':
        assert 'calibration missing' in cap.out   # the reason, before the error


def _learning_rows(per_group, bins, seed=1):
    rng = np.random.default_rng(seed)
    rows = []
    for s, g in enumerate([MUSCLE] * per_group + [FORCE_GENERATOR] * per_group):
        for n in (5, 20, 50, 100, 200)[:bins]:
            rows.append({'subject': f's{s}', 'group': g, 'practice': n,
                         'performance': 0.1 * math.log(n) + 0.01 * rng.standard_normal()})
    return rows


def test_a_mixed_model_that_cannot_fit_says_why_and_what_would_let_it():
    """One subject per group, two bins each (a small study): MixedLM's matrix is singular.
    The result names the failure and what would let it fit, and the fallback's failure
    too (no degrees of freedom), instead of an empty table with no reason."""
    from nms_nodes.analysis.virtual_limb import mixed_model
    mm = mixed_model(_learning_rows(1, 2), 'performance')
    assert mm['problem'].startswith('the mixed model failed (Singular matrix)')
    assert 'more subjects (10 or more per group) would let it fit' in mm['problem']
    assert 'the fallback failed too' in mm['problem'] and mm['fixed_effects'] == []


def test_a_mixed_model_that_fails_falls_back_to_clustered_ols(monkeypatch):
    """Where MixedLM fails but the data hold enough observations, the simpler structure is
    fitted and named: OLS of the same fixed effects, standard errors clustered by subject."""
    import statsmodels.formula.api as smf
    from nms_nodes.analysis.virtual_limb import mixed_model

    def singular(*a, **k):
        raise np.linalg.LinAlgError('Singular matrix')
    monkeypatch.setattr(smf, 'mixedlm', singular)
    mm = mixed_model(_learning_rows(3, 5), 'performance')
    assert mm['problem'].startswith('the mixed model failed (Singular matrix)')
    assert mm['fallback'].startswith('ordinary least squares')
    terms = {f['term']: f for f in mm['fixed_effects']}
    assert terms['practice: per unit ln(trial)']['estimate'] == pytest.approx(0.1, abs=0.01)
    assert all(f['test'] == 'Wald z-test (clustered OLS)' for f in mm['fixed_effects'])


def test_cli_fits_the_learning_model_without_the_subject_s_record(tmp_path, full_fg, capsys):
    """--fit-learning on a session in a person's form (no model-subject record): the same
    estimates as with the record (the fit reads the samples and the task's trials only),
    written to results.json, printed, and drawn."""
    sd = full_fg[0]
    person = replace(sd, trials={**sd.trials}, subject='p1')
    n = len(person.trials['index'])
    person.trials.update(has_record=np.zeros(n, bool), corrected=np.zeros(n, bool),
                         t_correction=np.full(n, np.nan), theta_primary=np.full(n, np.nan))
    sd.save_npz(tmp_path / 'in' / 'model.npz')
    person.save_npz(tmp_path / 'in' / 'person.npz')
    out, rep = tmp_path / 'results.json', tmp_path / 'report'
    assert main(['analyze', 'virtual-limb', str(tmp_path / 'in'), '--out', str(out),
                 '--report', str(rep), '--fit-learning']) == 0
    text = capsys.readouterr().out
    assert 'fitting the learning model 2/2' in text
    assert text.count('learning model, ') == 2 and 'tau_s (trials)' in text
    res = json.loads(out.read_text())['learning_model']
    assert 'profile likelihood' in res['intervals']
    fits = {r['subject']: r for r in res['sessions']}
    assert fits['p1']['two_rate']['values'] == fits['fg1']['two_rate']['values']
    assert fits['p1']['vigor']['values'] == fits['fg1']['vigor']['values']
    f = fits['p1']['two_rate']
    assert f['trials_used'] >= 270 and set(f['interval_95']) >= {'gain_prior', 'tau_slow'}
    png = (rep / 'learning_model_force_generator_p1.png').read_bytes()
    assert png[:8] == b'\x89PNG\r\n\x1a\n' and len(png) > 20000
    assert 'Learning model (SPEC B6) per session' in (rep / 'summary.md').read_text()
