"""Identification: stability check, Pade delays, the fit on data with known parameters,
its subject-free starts, and the describing functions of noise-free runs."""

import numpy as np
from numpy.testing import assert_allclose
import pytest

from nms_msgs_py.convert import signals_from_records
from nms_nodes.graph.roll_tracking import make_cores, RunSpec, simulate
from nms_nodes.science import params as P
from nms_nodes.science.closed_form import responses
from nms_nodes.science.describing import (_excited_mask, _noise_bins, DescribingFunctions,
                                          estimate, psd_sqrt, StickResponses)
from nms_nodes.science.identification import (check_free, FREE_DEFAULT, fit, fit_responses,
                                              fit_warnings, IdentificationError, model_df,
                                              N_LHS, population_means, START,
                                              start_points)
from nms_nodes.science.multisine import spec_i1, spec_i2
from nms_nodes.science.stability import closed_loop, pade


def subject(key, **kw):
    return P.subject_from_values(f'S{key[0]} st{key[1]}',
                                 dict(P.HARDWARE[key[0]], **P.SOFTWARE[key], **kw))


@pytest.mark.parametrize('key', sorted(P.SOFTWARE))
def test_spec_a4_stability_verdicts(key):
    """SPEC A4: seven columns stable; S2 st3 and S3 st2 unstable through the internal-model
    loop (1 + H_f G_q has right-half-plane roots)."""
    st = closed_loop(subject(key), P.StickParams.from_table(key[1]))
    unstable = key in P.UNSTABLE_COLUMNS
    assert st.stable is not unstable
    assert st.internal_model_stable is not unstable
    # the verdict does not hinge on the Pade order
    assert closed_loop(subject(key), P.StickParams.from_table(key[1]), order=12).stable \
        is st.stable


def test_smaller_lever_destabilises_more_columns():
    """SPEC A4: 'smaller levers destabilise more columns'."""
    def n_unstable(lever):
        return sum(not closed_loop(subject(k), P.StickParams.from_table(k[1], lever=lever)
                                   ).stable for k in P.SOFTWARE)
    assert n_unstable(0.35) == 2
    assert n_unstable(0.20) > 2


def test_pade_matches_delay():
    ss = pade(0.25, 8)
    w = np.linspace(0.1, 20.0, 50)
    h = ss.freqresp(w)
    assert_allclose(h[:, 0, 0], np.exp(-1j * w * 0.25), atol=1e-6)
    # the derivative output, driven by v and v' = s v, is s times the delayed signal
    assert_allclose(h[:, 1, 0] + 1j * w * h[:, 1, 1], 1j * w * np.exp(-1j * w * 0.25),
                    atol=1e-5)


def _df_from_model(subj, stick, rel_sd=0.01):
    i1, i2 = spec_i1(stick.lever), spec_i2()
    he1, hx1, he2, hx2 = model_df(subj, stick, i1.w, i2.w)
    var = [(rel_sd * np.abs(h)) ** 2 for h in (he1, hx1, he2, hx2)]
    return DescribingFunctions(i1.w, i2.w, he1, hx1, he2, hx2, *var)


STABLE = [k for k in sorted(P.SOFTWARE) if k not in P.UNSTABLE_COLUMNS]
#: Made-up subjects: hardware unlike any of SPEC's, and software values outside the range
#: of SPEC A4's table (above its largest or below its smallest), stable on every stick.
MADE_UP_HW, MADE_UP = P.UNLIKE_HW, P.UNLIKE


@pytest.mark.parametrize('key', STABLE, ids=[f'S{s}st{st}' for s, st in STABLE])
def test_fit_recovers_parameters_from_exact_data(key):
    """Every stable column, fed its own closed-form describing functions: from the
    subject-free starts the fit finds the true values, and says how many starts got there."""
    subj, stick = subject(key), P.StickParams.from_table(key[1])
    res = fit(_df_from_model(subj, stick), subj, stick)
    true = [P.SOFTWARE[key][n] for n in FREE_DEFAULT]
    assert_allclose(res.values, true, rtol=1e-6)
    assert res.J < 1e-6 and res.stability.stable
    assert np.all(res.sd > 0) and np.all(np.isfinite(res.corr))
    assert_allclose(np.diag(res.corr), 1.0)
    assert len(res.starts) == N_LHS + 1 and 1 <= res.n_best <= N_LHS + 1
    for s0, s1, J, best in res.starts:
        if best:  # a start counted as reaching the minimum did
            assert_allclose(s1, true, rtol=1e-3)
            assert J < 1e-3
        elif s1 is not None:
            assert J > res.J + 1e-6 or not np.allclose(s1, true, rtol=1e-3)


def test_starts_are_the_population_means_not_a_subject():
    """The fit starts from SPEC A4's means over its seven stable columns (no column's own
    values; was within 4 % of subject 3's K_p and K_f), then a Latin hypercube around them:
    the same every time, inside the search box, never the truth of any column."""
    cols = [P.SOFTWARE[k] for k in STABLE]
    assert len(cols) == 7
    means = population_means()
    for n in FREE_DEFAULT:
        assert START[n] == pytest.approx(sum(c[n] for c in cols) / 7, rel=1e-12)
        assert START[n] == means[n]
    assert START['K_p'] == pytest.approx(4.376 / 7) and START['K_f'] == pytest.approx(26.8 / 7)
    pts = start_points(FREE_DEFAULT)
    assert pts.shape == (N_LHS + 1, 5)
    assert_allclose(pts[0], [START[n] for n in FREE_DEFAULT])
    assert_allclose(start_points(FREE_DEFAULT), pts)  # deterministic
    ratio = pts[1:] / pts[0]
    assert np.all((ratio > 1 / 3.0) & (ratio < 3.0))
    for key in STABLE:  # no start is any column's truth (each at least 5 % away somewhere)
        true = np.array([P.SOFTWARE[key][n] for n in FREE_DEFAULT])
        assert np.all(np.max(np.abs(pts / true - 1), axis=1) > 0.05), key
    # a given start moves the centre only
    moved = start_points(('K_p', 'K_f'), {'K_p': 1.0})
    assert_allclose(moved[0], [1.0, START['K_f']])


@pytest.mark.parametrize('name', sorted(MADE_UP))
@pytest.mark.parametrize('stick_no', [1, 2, 3])
def test_fit_finds_a_made_up_subject_outside_the_table(name, stick_no):
    """A subject unlike any of SPEC's (K_p, dt_p, K_n, tau_nI and K_f all outside the
    table's range): both criteria find it from the same starts."""
    values = MADE_UP[name]
    subj = P.subject_from_values('made-up', dict(MADE_UP_HW, **values))
    stick = P.StickParams.from_table(stick_no)
    assert closed_loop(subj, stick).stable
    lo = {n: min(P.SOFTWARE[k][n] for k in STABLE) for n in FREE_DEFAULT}
    hi = {n: max(P.SOFTWARE[k][n] for k in STABLE) for n in FREE_DEFAULT}
    assert all(values[n] < lo[n] or values[n] > hi[n] for n in FREE_DEFAULT)
    true = [values[n] for n in FREE_DEFAULT]
    res = fit(_df_from_model(subj, stick), subj, stick)
    assert_allclose(res.values, true, rtol=1e-6)
    assert res.n_best >= 1
    i1, i2 = spec_i1(stick.lever), spec_i2()
    r1, r2 = responses(i1.w, subj, stick), responses(i2.w, subj, stick)
    sr = StickResponses(i1.w, i2.w, r1.xs_i1, r2.xs_i2, (0.01 * np.abs(r1.xs_i1)) ** 2,
                        (0.01 * np.abs(r2.xs_i2)) ** 2)
    assert_allclose(fit_responses(sr, subj, stick).values, true, rtol=1e-6)


def test_free_parameters_are_checked():
    assert check_free(['K_p', 'K_f']) == ('K_p', 'K_f')
    for bad, why in ((('K_p', 'K_p'), 'given twice: K_p'), (('I_a',), 'cannot fit'),
                     ((), 'cannot fit')):
        with pytest.raises(IdentificationError, match=why):
            check_free(bad)


def test_fit_sd_scales_with_noise():
    """Fisher-information sd is proportional to the data's sd."""
    subj, stick = subject((3, 1)), P.StickParams.from_table(1)
    a = fit(_df_from_model(subj, stick, 0.01), subj, stick)
    b = fit(_df_from_model(subj, stick, 0.02), subj, stick)
    assert_allclose(b.sd / a.sd, 2.0, rtol=1e-3)


def test_fit_warnings_say_what_the_data_do_not_determine():
    """Clean data: no warning. A value on its search bound, an inseparable pair and a
    parameter with a large relative sd each get a warning naming it (a real S2 st1 data set
    gave K_p = 100 at the bound with K_f = 0.002, the global minimum of J)."""
    from dataclasses import replace
    subj, stick = subject((3, 1)), P.StickParams.from_table(1)
    res = fit(_df_from_model(subj, stick, 0.01), subj, stick)
    assert fit_warnings(res) == []
    corr = res.corr.copy()
    corr[0, 4] = corr[4, 0] = -0.995
    bad = replace(res, values=np.array([100.0, 0.2, 1.0, 0.4, 0.002]),
                  sd=np.array([1.0, 0.01, 0.01, 0.01, 0.005]), corr=corr)
    w = fit_warnings(bad)
    assert any(x.startswith('K_p = 100 is at its search bound') for x in w), w
    assert any('K_p and K_f are nearly interchangeable' in x and '-0.995' in x for x in w), w
    assert any(x.startswith('K_f: sd is 250 %') for x in w), w
    assert len(w) == 3


def test_fit_configurable_free_set():
    subj, stick = subject((3, 1)), P.StickParams.from_table(1)
    res = fit(_df_from_model(subj, stick), subj, stick, free=('K_p', 'K_n'))
    assert res.names == ('K_p', 'K_n')
    assert_allclose(res.values, [0.52, 3.187], rtol=1e-5)
    with pytest.raises(IdentificationError, match='cannot fit'):
        fit(_df_from_model(subj, stick), subj, stick, free=('I_a',))


def test_fit_needs_variance():
    subj, stick = subject((3, 1)), P.StickParams.from_table(1)
    df = _df_from_model(subj, stick)
    nan = DescribingFunctions(df.w1, df.w2, df.H_e1, df.H_x1, df.H_e2, df.H_x2,
                              *(np.full(15, np.nan),) * 4)
    with pytest.raises(IdentificationError, match='variance'):
        fit(nan, subj, stick)


@pytest.fixture(scope='module')
def noise_free_run():
    """S3 st1 in the time domain (15 s run-in, one 81.92 s window), remnant off: the
    estimates from it and the subject."""
    key = (3, 1)
    subj, stick = subject(key, remnant=False), P.StickParams.from_table(1)
    i1, i2 = spec_i1(stick.lever), spec_i2()
    n0, n = 7500, 40960
    out = simulate(make_cores(subj, stick, RunSpec(n0 + n, i_1=i1, i_2=i2)))
    s = signals_from_records(out)
    return key, subj, stick, {k: s[k][n0:n0 + n] for k in ('e', 'x_s', 'm_s', 'i_1', 'i_2')}


def test_fit_on_simulated_noise_free_run_and_the_bias_the_correction_removes(noise_free_run):
    """Time-domain data, remnant off. The two-input estimator's interpolation biases the
    lowest frequency pairs (SPEC A6): at i_2's lowest bin the estimates are 20-60 % off the
    closed form, and at most 0.1 % off the closed form passed through the same estimator
    (the bias correction), everywhere. So the corrected fit returns the true values to
    1e-4, and without the correction the bias moves K_n, tau_nI and K_p by 0.3-1 %, at least
    10 times the corrected fit's error."""
    key, subj, stick, run = noise_free_run
    i1, i2 = spec_i1(stick.lever), spec_i2()
    df = estimate([run], i1.k, i2.k, variance='noise')
    est = (df.H_e1, df.H_x1, df.H_e2, df.H_x2)
    raw = model_df(subj, stick, i1.w, i2.w, bias_correction=False)
    seen = model_df(subj, stick, i1.w, i2.w, bias_correction=True)
    bias = [np.abs(e / r - 1) for e, r in zip(est, raw)]
    assert bias[2][0] > 0.2 and bias[3][0] > 0.4     # H_e2, H_x2 at the lowest pair
    assert bias[2][0] > 10 * bias[2][5]               # the lowest pairs, not all of them
    for e, m in zip(est, seen):
        assert np.max(np.abs(e / m - 1)) < 1e-3
    var = [(0.01 * np.abs(h)) ** 2 for h in est]
    weighted = DescribingFunctions(df.w1, df.w2, *est, *var)
    true = np.array([P.SOFTWARE[key][n] for n in FREE_DEFAULT])
    err = np.abs(fit(weighted, subj, stick).values / true - 1)
    err_raw = np.abs(fit(weighted, subj, stick, bias_correction=False).values / true - 1)
    assert np.all(err < 1e-4), err
    assert np.max(err_raw) > 3e-3 and np.max(err_raw) > 10 * np.max(err), err_raw
    # with the estimate's own variances (the transient's remains at the non-excited bins,
    # now that their covariance's square root is taken: the Cholesky failed on it)
    own = fit(df, subj, stick)
    assert_allclose(own.values, true, rtol=1e-4)
    assert np.all(np.isfinite(own.sd)) and np.all(own.sd > 0)


def test_noise_free_variance_is_finite(noise_free_run):
    """'noise' and 'pooled' variances of noise-free runs: small, finite and positive (were
    a LinAlgError: the noise of e, x_s and m_s has one source, a singular covariance)."""
    key, subj, stick, run = noise_free_run
    i1, i2 = spec_i1(stick.lever), spec_i2()
    for variance, runs in (('noise', [run]), ('pooled', [run, run])):
        df = estimate(runs, i1.k, i2.k, variance=variance)
        for h, v in ((df.H_e1, df.var_e1), (df.H_x1, df.var_x1), (df.H_e2, df.var_e2),
                     (df.H_x2, df.var_x2)):
            assert np.all(np.isfinite(v)) and np.all(v > 0)
            assert np.all(np.sqrt(v) < 0.05 * np.abs(h))


def test_psd_square_root_takes_a_singular_covariance():
    """The noise covariance of one source is rank one: Cholesky refuses it, the eigen square
    root gives L L^H = c (and clips rounding's negative eigenvalues)."""
    rng = np.random.default_rng(3)
    v = rng.standard_normal(3) + 1j * rng.standard_normal(3)
    c = np.outer(v, v.conj())
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.cholesky(c + 1e-30 * np.eye(3))
    L = psd_sqrt(c)
    assert_allclose(L @ L.conj().T, c, atol=1e-12)
    full = c + np.diag([1.0, 2.0, 3.0])
    L = psd_sqrt(full)
    assert_allclose(L @ L.conj().T, full, atol=1e-12)


def test_noise_bins_when_the_neighbours_are_all_excited():
    """Sines packed at the low end of a short window leave no free bin within the
    half-width: the nearest free bins are taken instead (at least two)."""
    excited = _excited_mask(64, np.array([1, 3, 5]), np.array([2, 4, 6]))
    assert _noise_bins(3, 2, excited) == [7, 8]
    assert _noise_bins(20, 2, excited) == [18, 19, 20, 21, 22]
    with pytest.raises(IdentificationError, match='not excited'):
        _noise_bins(1, 2, _excited_mask(4, np.array([1]), np.array([2, 3])))


def test_multi_start_sets_aside_ends_with_an_unstable_closed_loop():
    """A criterion whose lowest minimum lies where the closed loop is unstable (K_f = 20
    for subject 3 on stick 1; the recorded loop ran stable, so that end cannot have made
    the data) and a higher one where it is stable (K_f = 3): the fit takes the stable one
    and counts the unstable ends it set aside. (Seen on the default 8 runs with the ML
    criterion: a lower minimum at K_f = 59, dt_p = 0.42.)"""
    from nms_nodes.science.identification import _minimise, with_values
    from nms_nodes.science.stability import closed_loop
    subj = P.subject_from_values('s3', dict(P.HARDWARE[3], **P.SOFTWARE[(3, 1)]))
    stick = P.StickParams.from_table(1)
    a, b = np.log(20.0), np.log(3.0)
    assert not closed_loop(with_values(subj, {'K_f': 20.0}), stick).stable
    assert closed_loop(with_values(subj, {'K_f': 3.0}), stick).stable

    def model(theta):  # J = ((x - a)(x - b))^2 + 0.01 (x - a)^2: 0 at a, 0.01 (a-b)^2 at b
        x = np.log(theta[0])
        return np.array([(x - a) * (x - b), 0.1 * (x - a)], dtype=complex)
    res = _minimise(np.zeros(2, complex), np.ones(2), model, 1, ('K_f',), None, 400,
                    subj, stick, P.RollParams())
    assert res.values[0] == pytest.approx(3.0, rel=0.05)
    assert res.stability.stable
    assert res.unstable_ends >= 1  # some starts did reach the unstable, lower minimum
    ends = [s[1][0] for s in res.starts if s[1] is not None]
    assert any(abs(np.log(e) - a) < 0.05 for e in ends)
