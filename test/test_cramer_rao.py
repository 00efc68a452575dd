"""Cramer-Rao bound and the maximum-likelihood criterion against simulation and theory."""

import numpy as np
from numpy.testing import assert_allclose
import pytest

from nms_msgs_py.convert import signals_from_records
from nms_nodes.science import params as P
from nms_nodes.science.closed_form import responses
from nms_nodes.science.cramer_rao import (bound, remnant_psd, remnant_to_signals,
                                          remnant_variance_of_xt, synthetic_responses)
from nms_nodes.science.describing import stick_responses
from nms_nodes.science.identification import FREE_DEFAULT, fit_responses
from nms_nodes.science.multisine import spec_i1, spec_i2
from nms_nodes.graph.roll_tracking import make_cores, RunSpec, simulate

N0, N = 7500, 40960  # 15 s run-in, the 81.92 s window at 500 Hz


def subject(key, **kw):
    return P.subject_from_values('s', dict(P.HARDWARE[key[0]], **P.SOFTWARE[key], **kw))


@pytest.fixture(scope='module')
def remnant_only():
    """S3 st1 driven by its remnant alone (disturbances off): the noise the bound assumes."""
    subj, stick = subject((3, 1)), P.StickParams.from_table(1)
    out = simulate(make_cores(subj, stick, RunSpec(N0 + N, seed=11)))
    s = signals_from_records(out)
    return subj, stick, {k: s[k][N0:N0 + N] for k in ('x_t', 'x_s', 'e', 'm_s')}


def test_remnant_spectrum_through_the_loop_matches_simulation(remnant_only):
    """The closed-loop noise spectra of x_s and m_s, averaged over bands of bins, agree with
    the simulation (each band holds 200 bins: scatter ~10 %); so does var(x_t).
    A Hann window keeps the strong low-frequency noise from leaking into the weak
    high-frequency bins (unwindowed, it dominates above ~30 rad/s)."""
    subj, stick, sig = remnant_only
    h = 1.0 / 500.0
    k = np.arange(4, 1000)  # up to 77 rad/s (the excited frequencies end at 42)
    w = 2 * np.pi * k / (N * h)
    T = remnant_to_signals(w, subj, stick)
    hann = np.hanning(N)
    for name in ('x_s', 'm_s'):
        X = np.abs(np.fft.rfft(hann * sig[name])[k]) ** 2
        expect = np.sum(hann ** 2) * (2 * np.pi / h) * remnant_psd(w, subj) \
            * np.abs(T[name]) ** 2
        bands = np.array_split(np.arange(len(k)), 5)
        ratio = [np.mean(X[b] / expect[b]) for b in bands]  # each bin ~ chi2_2 / 2
        assert_allclose(ratio, 1.0, atol=0.25), (name, ratio)
    lin, rem = remnant_variance_of_xt(subj, stick, spec_i1(stick.lever), spec_i2())
    assert_allclose(np.var(sig['x_t']), rem, rtol=0.15)


def test_default_remnant_is_a_quarter_of_xt_in_the_default_run():
    """README's calibration: 0.025 rad makes the remnant ~25 % of var(x_t) for S3 st1."""
    subj, stick = subject((3, 1)), P.StickParams.from_table(1)
    lin, rem = remnant_variance_of_xt(subj, stick, spec_i1(stick.lever), spec_i2())
    assert 0.22 < rem / (lin + rem) < 0.28


def test_bound_scales_and_the_spec_fit_never_beats_it():
    """sd ~ remnant_std / sqrt(runs); SPEC's J (any unbiased estimator) is at or above the
    bound: cov_fit - cov_CR is positive semi-definite in sd terms on every diagonal."""
    key = (2, 2)
    subj, stick = subject(key), P.StickParams.from_table(2)
    i1, i2 = spec_i1(stick.lever), spec_i2()
    b8 = bound(subj, stick, i1, i2, 8)
    b2 = bound(subj, stick, i1, i2, 2)
    bh = bound(subject(key, remnant_std=0.0125), stick, i1, i2, 8)
    assert_allclose(b2.cr / b8.cr, 2.0, rtol=1e-6)
    assert_allclose(bh.cr / b8.cr, 0.5, rtol=1e-6)
    assert np.all(b8.fit >= b8.cr * (1 - 1e-9))
    assert_allclose(b8.values, [P.SOFTWARE[key][n] for n in FREE_DEFAULT])
    with pytest.raises(ValueError, match='no remnant'):
        bound(subject(key, remnant=False), stick, i1, i2, 8)


def test_ml_fit_reaches_the_bound_on_data_with_the_bound_s_noise():
    """Stick responses from the closed form plus circular noise of the bound's variance:
    the ML fit's spread over 40 data sets is the Cramer-Rao sd (within the scatter of 40
    draws, +-25 %), and its reported sd is that sd. 64 runs' worth of noise keeps every
    parameter in the linear regime (with 8, K_f's sd is 19 % of its value)."""
    key, runs = (4, 1), 64
    subj, stick = subject(key), P.StickParams.from_table(1)
    i1, i2 = spec_i1(stick.lever), spec_i2()
    b = bound(subj, stick, i1, i2, runs)
    rng = np.random.default_rng(5)
    est, sd = [], []
    for _ in range(40):
        res = fit_responses(synthetic_responses(subj, stick, i1, i2, runs, rng), subj, stick)
        est.append(res.values)
        sd.append(res.sd)
    spread = np.std(est, axis=0, ddof=1)
    assert_allclose(spread / b.cr, 1.0, atol=0.3)
    assert_allclose(np.mean(sd, axis=0) / b.cr, 1.0, atol=0.1)


def test_stick_responses_from_simulated_runs():
    """Noise-free runs: the responses are the closed form's (the 500 Hz simulation is
    sample-accurate); their variance is then only the window's numerical floor."""
    key = (3, 1)
    subj, stick = subject(key, remnant=False), P.StickParams.from_table(1)
    i1, i2 = spec_i1(stick.lever), spec_i2()
    out = simulate(make_cores(subj, stick, RunSpec(N0 + N, i_1=i1, i_2=i2)))
    s = signals_from_records(out)
    run = {k: s[k][N0:N0 + N] for k in ('e', 'x_s', 'm_s', 'i_1', 'i_2')}
    sr = stick_responses([run, run], i1.k, i2.k)
    r1, r2 = responses(i1.w, subj, stick), responses(i2.w, subj, stick)
    assert_allclose(sr.y1, r1.xs_i1, rtol=0.01)
    assert_allclose(sr.y2, r2.xs_i2, rtol=0.015)  # the run-in leaves ~1 % at the top bin
    assert np.all(sr.var1 < 1e-4 * np.abs(sr.y1) ** 2)


def _nms(*args):
    import subprocess
    import sys
    return subprocess.run([sys.executable, '-m', 'nms_nodes.cli', *args], capture_output=True,
                          text=True, timeout=120)


def test_nms_design_prints_the_bound_and_the_runs_needed():
    """``nms design`` on the default experiment: the bound of each free parameter, and the
    runs needed scale as 1/sd^2 (16 runs need the same total as 8); bad input: one line,
    exit 2."""
    res = _nms('design', 'roll-tracking')
    assert res.returncode == 0, res.stderr
    lines = {ln.split()[0]: ln.split() for ln in res.stdout.splitlines()[3:8]}
    assert list(lines) == list(FREE_DEFAULT)
    subj, stick = subject((3, 1)), P.StickParams.from_table(1)
    b = bound(subj, stick, spec_i1(stick.lever), spec_i2(), 8)
    assert_allclose([float(lines[n][2]) for n in FREE_DEFAULT], b.cr, rtol=1e-3)
    res16 = _nms('design', 'roll-tracking', '--set', 'runs=16')
    need8 = [int(ln.split()[-1]) for ln in res.stdout.splitlines()[3:8]]
    need16 = [int(ln.split()[-1]) for ln in res16.stdout.splitlines()[3:8]]
    assert np.all(np.abs(np.array(need8) - need16) <= 1)
    for bad, why in ((('--set', 'remnant=false'), 'remnant is off'),
                     (('--set', 'subject=subject2', '--set', 'stick=3'), 'unstable'),
                     (('--free', 'K_p,I_a'), 'I_a')):
        res = _nms('design', 'roll-tracking', *bad)
        assert res.returncode == 2 and why in res.stderr, res.stderr
        assert res.stderr.strip().count('\n') == 0


def test_remnant_held_over_the_step_is_shaped_by_sinc_squared():
    """White noise held over each step of h has the spectrum h sinc^2(w h / 2): the bound's
    remnant spectrum carries that factor for the run's rate (none when h is not given), and
    the bound moves with it (slightly: at 100 Hz the top excited frequency keeps 98.5 %)."""
    subj, stick = subject((4, 1)), P.StickParams.from_table(1)
    w = np.linspace(0.1, 60.0, 50)
    for h in (0.002, 0.01):
        assert_allclose(remnant_psd(w, subj, h) / remnant_psd(w, subj),
                        (np.sin(w * h / 2) / (w * h / 2)) ** 2, rtol=1e-12)
    i1, i2 = spec_i1(stick.lever), spec_i2()
    b0, b500, b100 = (bound(subj, stick, i1, i2, 8, h=h).cr for h in (None, 0.002, 0.01))
    assert np.all(b100 < b500) and np.all(b500 < b0) and np.all(b100 > 0.99 * b0)


def test_design_with_one_free_parameter_or_a_zero_value():
    """One free parameter has no correlation to report, and a parameter whose value is 0
    has no relative precision: both print (were an argmax of nothing, a division by 0)."""
    res = _nms('design', 'roll-tracking', '--free', 'K_p')
    assert res.returncode == 0, res.stderr
    two_input = res.stdout.split('criterion whittle')[0]  # the all-bin table has the remnant's
    assert 'strongest correlation' not in two_input and 'K_p' in two_input
    res = _nms('design', 'roll-tracking', '--free', 'tau_pL,K_p', '--set', 'subject=subject4')
    assert res.returncode == 0, res.stderr
    row = [ln for ln in res.stdout.splitlines() if ln.split()[:1] == ['tau_pL']][0]
    assert row.split()[1] == '0.0000' and row.split()[3:] == ['n/a', 'n/a', 'n/a']
