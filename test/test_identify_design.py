"""``nms design roll-tracking`` honours every setting it is given, ``--target`` as a
fraction or a percentage, and ``identifiability_problems`` lists what stands in the way."""

import contextlib
import io

from hypothesis import given, settings, strategies as st
import numpy as np
from numpy.testing import assert_allclose
import pytest

from nms_nodes.cli import main
from nms_nodes.config import config_dir, load_experiment, node_parameters
from nms_nodes.design import (design_roll_tracking, identifiability_problems, parse_target,
                              whole_periods)
from nms_nodes.errors import ConfigError
from nms_nodes.identify import model_of
from nms_nodes.science import params as P
from nms_nodes.science.cramer_rao import bound
from nms_nodes.science.identification import FITTABLE
from nms_nodes.science import whittle as wh
from nms_nodes.science.multisine import spec_i1, spec_i2

EXPERIMENT = config_dir() / 'experiments' / 'roll_tracking.yaml'


def cr_sd(text: str, table: int = 0) -> np.ndarray:
    """The CR sd column of design's table (0: the two-input bound, 1: the all-bin one), in
    its order."""
    part = text.split('Cramer-Rao bound for')[table + 1]
    return np.array([float(ln.split()[2]) for ln in part.splitlines()
                     if ln.split() and ln.split()[0] in FITTABLE + wh.FAMILIES['lowpass']])


def assert_printed(text: str, exact) -> None:
    """The table's CR sd are ``exact`` as printed (4 decimals)."""
    assert_allclose(cr_sd(text), exact, rtol=0, atol=5.01e-5)


def bound_of(sets, repetitions=None, h=1 / 500.0):
    """The closed-form bound of the experiment the overrides describe."""
    exp = load_experiment(EXPERIMENT, sets)
    m = model_of(node_parameters(exp))
    n = repetitions or exp.values['runs']
    return bound(m.subject, m.stick, m.i_1, m.i_2, n, roll=m.roll, h=h).cr


def nms(*args) -> tuple[int, str, str]:
    so, se = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se):
        code = main(list(args))
    return code, so.getvalue(), se.getvalue()


def test_measure_s_counts_whole_periods():
    """Two periods are worth two runs: the bound of 8 runs of 163.84 s is that of 16 runs
    of 81.92 s, 1/sqrt(2) of 8 (was the same as 81.92 s); a measurement of 100 s holds one
    whole period and says so."""
    one = design_roll_tracking(overrides=['measure_s=81.92'])
    two = design_roll_tracking(overrides=['measure_s=163.84'])
    sixteen = design_roll_tracking(overrides=['runs=16'])
    assert '8 runs x 2 periods of 81.92 s' in two.splitlines()[0]
    assert 'for 8 runs of 2 periods each' in two
    assert_allclose(cr_sd(two), cr_sd(sixteen))
    b8, b16 = bound_of([], 8), bound_of([], 16)
    assert_allclose(b8 / b16, np.sqrt(2), rtol=1e-9)
    assert_printed(two, b16)
    assert_printed(one, b8)
    odd = design_roll_tracking(overrides=['measure_s=100'])
    assert_allclose(cr_sd(odd), cr_sd(one))
    assert odd.splitlines()[-1] == ('measure_s=100 s is not a whole number of 81.92 s '
                                    'periods: 1 whole period used, the last 18.08 s not')
    assert whole_periods(load_experiment(EXPERIMENT, ['measure_s=250'])) == \
        (3, 81.92, pytest.approx(250 - 3 * 81.92))


@pytest.mark.parametrize('sets', [
    ['runs=3'], ['subject=subject4'], ['subject=subject4', 'stick=2'],
    ['subject=subject4', 'stick=3'], ['subject=subject2', 'stick=2'],
    ['lever_m=0.30'], ['nodes.pilot_display.remnant_std=0.05'],
    ['nodes.stick_servo.i1_amp_N=' + str([0.5] * 15)],
], ids=lambda s: ','.join(x.split('=')[0] for x in s))
def test_design_is_the_bound_of_the_experiment_as_it_would_run(sets):
    """Runs, stick, subject, lever and node overrides (remnant intensity, disturbance
    amplitudes): design prints the closed-form bound of the node parameters it builds,
    and each setting changes it."""
    text = design_roll_tracking(overrides=sets)
    assert_printed(text, bound_of(sets))
    assert not np.allclose(bound_of(sets), bound_of([]), rtol=1e-2)


def test_rate_hz_enters_through_the_remnant_s_hold():
    """At 100 Hz the remnant's white noise is held over 10 ms, which takes power off the
    excited frequencies (sinc^2): the bound is the closed form's with that hold, slightly
    below the 500 Hz one."""
    b100 = bound_of(['rate_hz=100'], h=0.01)
    b500 = bound_of([], h=0.002)
    assert_printed(design_roll_tracking(overrides=['rate_hz=100']), b100)
    assert np.all(b100 < b500) and np.all(b100 > 0.99 * b500)
    assert_printed(design_roll_tracking(), b500)


@pytest.mark.parametrize('sets, words', [
    (['remnant=false'], 'remnant is off'),
    (['measure_s=40'], 'shorter than one period'),
    (['disturbance_i1=false'], 'i_1 is off'),
    (['disturbance_i2=false'], 'i_2 is off'),
    (['subject=subject3', 'stick=2'], 'closed-loop unstable'),
    (['nodes.nms_controller.im_I_a=0.05'], 'internal model differs'),
    (['nodes.pilot_display.i2_k=' + str([6, 14] + [int(r) for r in spec_i2().k[2:]])],
     'both excite k = [6, 14]'),
])
def test_what_cannot_be_identified_is_refused_in_one_line(sets, words):
    """identifiability_problems names it; nms design refuses with the same line, exit 2."""
    exp = load_experiment(EXPERIMENT, sets)
    probs = identifiability_problems(exp)
    assert any(words in p for p in probs), probs
    assert all('\n' not in p for p in probs)
    code, out, err = nms('design', 'roll-tracking', *sum((['--set', s] for s in sets), []))
    assert code == 2 and out == '' and err.count('\n') == 1, err
    assert err.startswith('nms: error: design: ') and words in err, err


def test_identifiability_problems_of_good_and_thin_plans():
    """The default plan has none; one run of one period gets the one caveat (it still
    designs); one run of two periods has run-to-run scatter again."""
    assert identifiability_problems(load_experiment(EXPERIMENT)) == []
    thin = identifiability_problems(load_experiment(EXPERIMENT, ['runs=1']))
    assert len(thin) == 1 and thin[0].startswith('runs=1 with one period')
    assert design_roll_tracking(overrides=['runs=1']).startswith('subject3_stick1')
    assert identifiability_problems(load_experiment(EXPERIMENT, ['runs=1',
                                                                 'measure_s=163.84'])) == []


@pytest.mark.parametrize('text, value', [('0.15', 0.15), ('15%', 0.15), ('15 %', 0.15),
                                         (' 7.5% ', 0.075), ('1', 1.0), ('100%', 1.0),
                                         (0.2, 0.2)])
def test_target_as_fraction_or_percentage(text, value):
    assert parse_target(text) == pytest.approx(value)


@pytest.mark.parametrize('text, words', [('15', 'write 15% for a percentage or 0.15'),
                                         ('abc', 'expected a percentage'),
                                         ('', 'expected a percentage'),
                                         ('0', 'above 0'), ('-5%', 'above 0'),
                                         ('150%', 'at most 100 %'), ('nan', 'expected'),
                                         ('15%%', 'expected')])
def test_target_refused_in_one_line(text, words):
    with pytest.raises(ConfigError, match=words):
        parse_target(text)
    code, out, err = nms('design', 'roll-tracking', f'--target={text}')
    assert code == 2 and err.count('\n') == 1 and words in err, err


def test_target_reaches_the_table():
    """10% and 0.1 give the same table, with P(within 10 %) (was a TypeError traceback
    for the CLI's string)."""
    code, pct, err = nms('design', 'roll-tracking', '--target', '10%')
    assert code == 0, err
    assert nms('design', 'roll-tracking', '--target', '0.1')[1] == pct
    assert 'P(within 10 %)' in pct
    default = nms('design', 'roll-tracking')[1]
    assert 'P(within 15 %)' in default


BAD = {'measure_s=40.96': ('--set', 'measure_s=40.96'), 'remnant=false':
       ('--set', 'remnant=false'), 'i_1 off': ('--set', 'disturbance_i1=false'),
       'i_2 off': ('--set', 'disturbance_i2=false'), 'target 15': ('--target=15',),
       'target x': ('--target=x',), 'free twice': ('--free', 'K_p,K_p'),
       'free I_a': ('--free', 'I_a'), 'rate 333': ('--set', 'rate_hz=333'),
       'subject nobody': ('--set', 'subject=nobody'), 'runs 0': ('--set', 'runs=0')}


@settings(max_examples=50, deadline=None, derandomize=True)
@given(runs=st.integers(1, 20), measure=st.sampled_from([81.92, 100.0, 163.84, 300.0]),
       subject=st.integers(1, 4), stick=st.integers(1, 3),
       rate=st.sampled_from([100.0, 250.0, 500.0, 1000.0]),
       lever=st.sampled_from([0.05, 0.2, 0.35, 1.0]),
       target=st.sampled_from(['15%', '0.15', '5 %', '0.5']),
       free=st.sampled_from([None, 'K_p,K_f', 'tau_pL,K_p,dt_p', 'K_n,tau_nI,tau_nL',
                             'K_p']),
       bad=st.sampled_from([None] * 6 + sorted(BAD)))
def test_design_never_ends_in_a_traceback(runs, measure, subject, stick, rate, lever, target,
                                          free, bad):
    """Any settings, with at most one bad input: the bound, or exit 2 with one line; a bad
    input is always refused, a good plan only for being unstable."""
    args = ['design', 'roll-tracking', '--set', f'runs={runs}', '--set', f'measure_s={measure}',
            '--set', f'subject=subject{subject}', '--set', f'stick={stick}', '--set',
            f'rate_hz={rate}', '--set', f'lever_m={lever}', f'--target={target}']
    if free:
        args += ['--free', free]
    if bad:
        args += list(BAD[bad])
    code, out, err = nms(*args)
    if code == 0:
        assert bad is None, out
        assert 'Cramer-Rao bound for' in out and err == ''
        assert np.all(np.isfinite(cr_sd(out)))
    else:
        assert code == 2 and out == '' and err.startswith('nms: error: ')
        assert err.count('\n') == 1, err
        assert bad is not None or 'unstable' in err, err


def test_design_bound_is_spec_s_default():
    """The default design is the bound of SPEC's default run (S3 st1, 8 runs)."""
    subj = P.subject_from_values('s', dict(P.HARDWARE[3], **P.SOFTWARE[(3, 1)]))
    stick = P.StickParams.from_table(1)
    b = bound(subj, stick, spec_i1(stick.lever), spec_i2(), 8, h=1 / 500.0)
    assert_printed(design_roll_tracking(), b.cr)


def test_design_prints_the_all_bin_bound_beside_the_two_input_one():
    """The second table is the all-bin bound (criterion whittle) of the same experiment:
    the loop's parameters and the remnant family's, as whittle.bound gives them for
    runs x periods, at the bandwidth and family asked for."""
    exp = load_experiment(EXPERIMENT, [])
    m = model_of(node_parameters(exp))
    for family, bw in (('lowpass', 20.0), ('first-order', 10.0)):
        text = design_roll_tracking(EXPERIMENT, [], bandwidth=bw, remnant_family=family)
        b = wh.bound(m.subject, m.stick, m.i_1, m.i_2, 8, roll=m.roll, bandwidth=bw,
                     family=family)
        assert f'{b.n_bins} bins to {bw:g} rad/s, the {family} remnant' in text
        assert_allclose(cr_sd(text, 1), b.cr, rtol=0, atol=5.01e-5)
        assert np.all(cr_sd(text, 1)[:5] <= cr_sd(text, 0) + 1e-4)
    with pytest.raises(ConfigError, match='--remnant-family'):
        design_roll_tracking(EXPERIMENT, [], remnant_family='pink')
    with pytest.raises(ConfigError, match='--bandwidth'):
        design_roll_tracking(EXPERIMENT, [], bandwidth=0.0)
