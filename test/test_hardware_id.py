"""SPEC A5 hardware identification: the Kalman-filter likelihood against the dense Gaussian,
the discretisation against integration, recovery of known hardware, the bound, rejection."""

import numpy as np
from numpy.testing import assert_allclose
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import solve_discrete_lyapunov

from nms_nodes.errors import IdentificationError
from nms_nodes.science import hardware_id as hi
from nms_nodes.science import params as P
from nms_nodes.science import perturbation as pt

FS = 500.0
S3 = hi.truth_values(P.ArmParams(**P.HARDWARE[3]), 1.03, 0.05)
UNLIKE = dict(B_m=1.2, K_pec=3.0, B_c=4.0, I_a=0.12, K_e=30.0, K_c=300.0)
#: SPEC A2: subject 3's run-to-run sigma.
S3_SIGMA = {'B_m': 0.241, 'K_pec': 5.39, 'B_c': 1.14, 'I_a': 0.0059}


def random_window(n, rng):
    """A short window of smooth random inputs and an arbitrary m_s (the likelihood is a
    function of any data)."""
    t = np.arange(n) / FS
    x = 0.05 * np.sin(7 * t) + 0.01 * np.sin(90 * t + 1)
    q = 0.02 * np.sin(3 * t + 0.5)
    return hi.Window(x, hi.derivative(x, FS), 0.3 * rng.standard_normal(n), q, FS)


def dense_nll(m: hi.Discrete, win: hi.Window, offset: bool) -> float:
    """-log L of y = m_s as one Gaussian vector: mean and covariance from the state-space
    model by brute force (no filter), the offset by generalised least squares."""
    N = len(win)
    U = np.column_stack([win.x_s, win.v_s, win.q_e])
    p = hi.hold_values(win)
    mu = np.empty(N)
    x = m.X0 @ U[0]
    Pk = m.P0.copy()
    cols = np.zeros((N, m.Phi.shape[0]))     # Phi^(k-l) P_l C^T for l <= k
    Sig = np.zeros((N, N))
    c = m.C[0]
    for k in range(N):
        mu[k] = c @ x + m.D[0] @ U[k]
        cols[:k] = cols[:k] @ m.Phi.T
        cols[k] = Pk @ c
        Sig[k, :k + 1] = cols[:k + 1] @ c
        if k + 1 < N:
            x = m.Phi @ x + m.Gamma @ p[k]
            Pk = m.Phi @ Pk @ m.Phi.T + m.Q
    Sig = np.tril(Sig) + np.tril(Sig, -1).T + m.R * np.eye(N)
    r = win.m_s - mu
    Si = np.linalg.inv(Sig)
    if offset:
        one = np.ones(N)
        r = r - one * (one @ Si @ r) / (one @ Si @ one)
    _, logdet = np.linalg.slogdet(2 * np.pi * Sig)
    return 0.5 * (logdet + r @ Si @ r)


@pytest.mark.parametrize('method', ['exact', 'recursive'])
@pytest.mark.parametrize('n', [60, 700])
@pytest.mark.parametrize('offset', [False, True])
def test_innovations_likelihood_equals_dense_gaussian(n, offset, method):
    """The Kalman filter's -log L equals the dense Gaussian's, for a record shorter than
    the covariance's settling (all time-varying) and one longer (the steady, modal part);
    with the offset profiled out on both sides; the loop-free filter and the recursion."""
    rng = np.random.default_rng(1)
    win = random_window(n, rng)
    m = hi.discretize(S3, pt.NoiseModel(), FS)
    e, S = hi.innovations([m], win, offset=offset, method=method)
    assert_allclose(hi.neg_log_likelihood(e[0], S[0]), dense_nll(m, win, offset),
                    rtol=1e-9)


@pytest.mark.parametrize('offset', [False, True])
def test_loop_free_filter_equals_the_recursion(offset):
    """The loop-free filter (steady-state filter, FFT, least squares on the initial state)
    gives the recursion's innovations and variances to 1e-9 on a window shorter than the
    covariance's settling (where the recursion is exact), for a batch of models from a fast
    to a slow EMG lag and a light to a heavy muscle damping."""
    rng = np.random.default_rng(4)
    win = random_window(300, rng)
    ms = [hi.discretize(dict(S3, B_m=b, tau_q=t), pt.NoiseModel(), FS)
          for b, t in [(0.15, 0.02), (0.54, 0.05), (1.2, 0.4), (0.3, 2.0)]]
    e1, S1 = hi.innovations(ms, win, offset=offset, method='recursive', tol=0.0)
    e2, S2 = hi.innovations(ms, win, offset=offset, method='exact')
    assert e2.shape == e1.shape == S2.shape == (4, 300)
    assert_allclose(e2, e1, rtol=0, atol=1e-9 * np.abs(e1).max())
    assert_allclose(S2, S1, rtol=1e-9)
    # 1e-9 is far from the filter's own scale: the two differ where the prior matters
    assert np.ptp(S1[:, :50], axis=1).min() > 1e3 * 1e-9 * S1.max()


@pytest.mark.parametrize('offset', [False, True])
def test_likelihoods_from_final_sums_equal_the_innovations(offset):
    rng = np.random.default_rng(6)
    win = random_window(500, rng)
    ms = [hi.discretize(dict(S3, B_m=b, tau_q=t), pt.NoiseModel(), FS)
          for b, t in [(0.15, 0.02), (0.54, 0.05), (1.2, 0.4)] * 7]     # 21: two batches
    nll = hi.likelihoods(ms, win, offset=offset)
    ref = hi.neg_log_likelihood(*hi.innovations(ms, win, offset=offset, method='recursive'))
    assert nll.shape == (21,)
    assert_allclose(nll, ref, rtol=1e-12, atol=1e-8)


@pytest.mark.parametrize('tau_q', [0.005, 0.05, 1e3, 1e8])
def test_prior_is_the_stationary_covariance_plus_the_prior_sd(tau_q):
    """The doubling sum for P0 against scipy's Lyapunov solver, down to a nearly
    integrating EMG lag (tau_q = 1e8 s: Phi's largest eigenvalue 1 - 2e-11)."""
    m = hi.discretize(dict(S3, tau_q=tau_q), pt.NoiseModel(), FS)
    ref = solve_discrete_lyapunov(m.Phi, m.Q) + np.diag(np.square(hi.PRIOR_SD))
    assert_allclose(m.P0, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_innovations_rejects_an_unknown_method():
    win = random_window(20, np.random.default_rng(5))
    with pytest.raises(ValueError, match='exact or recursive'):
        hi.innovations([hi.discretize(S3, pt.NoiseModel(), FS)], win, method='fast')


def test_batched_models_equal_single_ones():
    rng = np.random.default_rng(2)
    win = random_window(900, rng)
    ms = [hi.discretize(dict(S3, B_m=b), pt.NoiseModel(), FS) for b in (0.3, 0.5, 0.9)]
    e, S = hi.innovations(ms, win)
    for i, m in enumerate(ms):
        e1, S1 = hi.innovations([m], win)
        assert_allclose(e[i], e1[0], rtol=1e-8, atol=1e-9)
        assert_allclose(S[i], S1[0], rtol=1e-9)


def test_discretisation_is_exact_for_cubic_stick_and_linear_activation():
    """Over ten steps with x_s a cubic (so its Hermite interpolant is exact) and q_e linear,
    Phi x + Gamma p equals the continuous model integrated to 1e-11."""
    m = hi.discretize(S3, pt.NoiseModel(), FS)
    A, B, *_ = hi.continuous_model(dict(S3, omega_w=pt.OMEGA_W, zeta_w=pt.ZETA_W))
    xs = lambda t: 0.1 + 0.5 * t - 30 * t ** 2 + 900 * t ** 3         # noqa: E731
    vs = lambda t: 0.5 - 60 * t + 2700 * t ** 2                          # noqa: E731
    qe = lambda t: 0.02 - 0.4 * t                                        # noqa: E731
    t = np.arange(11) / FS
    win = hi.Window(xs(t), vs(t), np.zeros(11), qe(t), FS)
    x = np.array([0.01, 0.02, -0.1, 0.03, 0.001, -0.002])
    ref = solve_ivp(lambda s, z: A @ z + B @ [xs(s), vs(s), qe(s)], (0, t[-1]), x,
                    rtol=1e-12, atol=1e-14, method='DOP853').y[:, -1]
    for p in hi.hold_values(win):
        x = m.Phi @ x + m.Gamma @ p
    assert_allclose(x, ref, rtol=1e-9, atol=1e-11)


def test_derivative_is_exact_for_quartics_and_close_for_150_rad_s():
    t = np.arange(200) / FS
    x = 3 * t ** 4 - t ** 3 + 2 * t
    assert_allclose(hi.derivative(x, FS)[2:-2], 12 * t[2:-2] ** 3 - 3 * t[2:-2] ** 2 + 2,
                    rtol=1e-9, atol=1e-9)
    s = np.sin(150 * t)
    err = hi.derivative(s, FS)[2:-2] / 150 - np.cos(150 * t[2:-2])
    assert np.max(np.abs(err)) < (150 / FS) ** 4 / 30 * 1.01


def test_data_window_cuts_and_subtracts_the_first_mean():
    """0.2 s before the test signal to 0.1 s after it; each signal less its mean over the
    window's first 0.2 s; the derivative from the whole record."""
    n, start, stop = 1000, 300, 700
    t = np.arange(n) / FS
    x, m, q = 2 + t, 5 + t ** 2, -1 + 0 * t
    w = hi.data_window(x, m, q, FS, start, stop)
    assert len(w) == (stop + 50) - (start - 100)
    a = start - 100
    assert_allclose(w.x_s, x[a:stop + 50] - x[a:a + 100].mean())
    assert_allclose(w.m_s, m[a:stop + 50] - m[a:a + 100].mean())
    assert_allclose(w.q_e, 0.0, atol=1e-15)
    assert_allclose(w.v_s, 1.0, rtol=1e-9)
    with pytest.raises(IdentificationError, match='does not fit'):
        hi.data_window(x, m, q, FS, 50, stop)


def test_rejection_rule():
    """SPEC A5: rejected if any of B_m, I_a, K_pec, B_c, tau_q is negative; K_q may be
    negative; zero is not negative."""
    ok = dict(S3)
    assert hi.rejection(ok) is None
    assert hi.rejection(dict(ok, K_q=-0.5, K_pec=0.0)) is None
    for k in hi.MUST_BE_POSITIVE:
        why = hi.rejection(dict(ok, **{k: -1e-3}))
        assert why is not None and k in why
    assert 'B_m' in hi.rejection(dict(ok, B_m=-1, tau_q=-1)) and 'tau_q' in \
        hi.rejection(dict(ok, B_m=-1, tau_q=-1))
    est = hi.Estimate(hi.FREE, np.array([0.5, 0.04, 9.0, 7.0, 1.0, -0.01]), np.ones(6),
                      np.eye(6), 0.0, 1.0, 3, True)
    assert not est.accepted and 'tau_q' in est.rejected_because


def simulated_window(arm_values, K_q, tau_q, noise, seed, force=4.5, signal=1):
    sub = pt.ModelSubject(P.ArmParams(**arm_values), K_q=K_q, tau_q=tau_q, noise=noise)
    rec = pt.simulate_test(sub, pt.TestSpec(0, force, signal, 0),
                           np.random.default_rng(seed), ideal_q_e=True, cardiac=False)
    tl = rec.timeline
    win = hi.data_window(rec.x_s, rec.m_s, rec.q_e, FS, tl.start, tl.stop)
    return win, hi.truth_values(sub.arm, hi.expected_K_q(sub.arm), tau_q)


QUIET = pt.NoiseModel(qw_sd=0.2, v_sd=0.02)


@pytest.mark.parametrize('key', [1, 2, 3, 4, 'unlike'])
def test_identify_recovers_known_hardware(key):
    """From the generic start, a simulated recording (noise a tenth of SPEC's, so the
    check is tight) gives every parameter within 4 Cramer-Rao sds of the truth, and the
    four hardware parameters' sds are below 8 % of their values (so within 32 %); the
    estimate is accepted and its innovations are white noise of the model's variance."""
    arm = UNLIKE if key == 'unlike' else P.HARDWARE[key]
    K_q, tau_q = (0.8, 0.1) if key == 'unlike' else (1.0, 0.05)
    force, signal = {1: (-12.0, 1), 2: (15.0, -1), 3: (0.75, 1), 4: (6.0, -1),
                     'unlike': (-3.0, 1)}[key]
    win, truth = simulated_window(arm, K_q, tau_q, QUIET, 10, force, signal)
    fixed = {'K_e': truth['K_e'], 'K_c': truth['K_c']}      # SPEC A2: K_c 3000 for S2
    est = hi.identify(win, hi.Config(noise=QUIET, fixed=fixed))
    assert est.converged and est.accepted
    for n in hi.FREE:
        assert abs(est.value(n) - truth[n]) < 4 * est.sd_of(n), (n, est.value(n), truth[n])
    for n in ('B_m', 'I_a', 'K_pec', 'B_c'):
        assert est.sd_of(n) < 0.08 * truth[n], (n, est.sd_of(n), truth[n])
    assert 0.8 < est.nis < 1.2


def test_identify_at_spec_noise_finds_the_same_optimum_from_two_starts():
    """At SPEC's noise the hardware estimates lie within 4 sds of the truth (the EMG path,
    K_q and tau_q, is barely determined by one recording: its bound is about tau_q's value,
    and the likelihood is far from quadratic in it), and the generic start
    and the truth as start end at the same maximum (0.05 sd: the fit stops when it can
    gain less than 1e-4 in log L, 0.014 sd)."""
    win, truth = simulated_window(P.HARDWARE[3], 1.0, 0.05, pt.NoiseModel(), 11)
    a = hi.identify(win)
    b = hi.identify(win, hi.Config(start=dict(truth)))
    assert a.converged and b.converged
    assert np.all(np.abs(a.values - b.values) < 0.05 * a.sd)
    for n in ('B_m', 'I_a', 'K_pec', 'B_c'):
        assert abs(a.value(n) - truth[n]) < 4 * a.sd_of(n), (n, a.value(n), truth[n])


def test_identify_rejects_an_impossible_start_unless_the_grid_rescues_it():
    """A start with I_a < 0 has no likelihood: alone it is an IdentificationError; with
    the grid's starts the fit still finds the truth."""
    win, truth = simulated_window(P.HARDWARE[3], 1.0, 0.05, QUIET, 12)
    bad = dict(hi.START, I_a=-0.05)
    with pytest.raises(IdentificationError, match='no likelihood'):
        hi.identify(win, hi.Config(noise=QUIET, start=bad, n_starts=1))
    est = hi.identify(win, hi.Config(noise=QUIET, start=bad))
    assert abs(est.value('I_a') - truth['I_a']) < 4 * est.sd_of('I_a')


@pytest.fixture(scope='module')
def s3_windows():
    return [simulated_window(P.HARDWARE[3], 1.0, 0.05, pt.NoiseModel(), 20 + i)[0]
            for i in range(2)]


def test_bound_is_plausible_against_subject_3s_run_to_run_sigma(s3_windows):
    """SPEC A5's noise as chosen (m_max q_w 2 Nm sd, v 0.1 Nm per 500 Hz sample): one
    recording's bound is below subject 3's run-to-run sigma (SPEC A2) for B_m, K_pec, B_c,
    I_a, and a sizeable part of it for B_m and K_pec (> 15 %), whose spread also holds the
    change with the offset force."""
    b = hi.design_bound(s3_windows, S3, hi.Config(), hi.FREE)
    ratio = {k: b.sd[b.names.index(k)] / v for k, v in S3_SIGMA.items()}
    assert all(r < 1.0 for r in ratio.values()), ratio
    assert ratio['B_m'] > 0.15 and ratio['K_pec'] > 0.15, ratio
    other = hi.design_bound(s3_windows, S3, hi.Config(noise=pt.NoiseModel.per_sample(2.0)),
                            hi.FREE)
    assert all(other.sd[other.names.index(k)] / v < 0.1 for k, v in S3_SIGMA.items())


def test_freeing_K_e_and_K_c_costs_the_other_parameters(s3_windows):
    """With K_e and K_c free the six others' sds grow -- I_a's over two-fold, B_c's over
    1.5-fold for subject 3: what fixing them (SPEC A5) buys."""
    six = hi.design_bound(s3_windows, S3, hi.Config(), hi.FREE)
    eight = hi.design_bound(s3_windows, S3, hi.Config(), hi.ALL)
    assert np.all(eight.sd[:6] >= six.sd * (1 - 1e-6))
    assert eight.sd[eight.names.index('I_a')] > 2 * six.sd[six.names.index('I_a')]
    assert eight.sd[eight.names.index('B_c')] > 1.5 * six.sd[six.names.index('B_c')]


@pytest.mark.parametrize('key', [1, 4])
def test_subjects_1_and_4_cannot_tell_K_e_and_K_c_from_I_a(key):
    """Subjects 1 and 4 (SPEC A2), K_e and K_c free: K_e's sd exceeds a quarter of its
    value and I_a and K_c are correlated beyond 0.9 at the bound: the test signal does
    not separate them (SPEC A5). (For subjects 2 and 3 it would: hardware_id's
    design_bound.)"""
    arm = P.ArmParams(**P.HARDWARE[key])
    wins = [simulated_window(P.HARDWARE[key], 1.0, 0.05, pt.NoiseModel(), 30 + i)[0]
            for i in range(2)]
    b = hi.design_bound(wins, hi.truth_values(arm, hi.expected_K_q(arm), 0.05),
                        hi.Config(), hi.ALL)
    i, e, c = (b.names.index(k) for k in ('I_a', 'K_e', 'K_c'))
    assert b.sd[e] > 0.25 * 30.0
    assert abs(b.corr[i, c]) > 0.9


def test_summaries_follow_spec_a5s_report():
    """Mean, sigma_(n-1), rms Cramer-Rao sd and n over accepted recordings only; per
    offset force the same."""
    def est(v, sd):
        return hi.Estimate(hi.FREE, np.array(v, float), np.full(6, sd), np.eye(6), 0.0,
                           1.0, 1, True)
    good = [est([0.5, 0.04, 9, 7, 1, 0.05], 1.0), est([0.7, 0.06, 11, 9, 1, 0.07], 3.0)]
    bad = est([0.5, 0.04, 9, 7, 1, -0.05], 1.0)
    s = hi.summarize(good + [bad])
    assert s['B_m']['n'] == 2
    assert_allclose(s['B_m']['mean'], 0.6)
    assert_allclose(s['K_pec']['sigma'], np.std([9, 11], ddof=1))
    assert_allclose(s['B_c']['cr_sd'], np.sqrt(5.0))
    per = hi.by_offset(good + [bad], [-12.0, 3.0, 3.0])
    assert per[-12.0]['I_a']['n'] == 1 and per[3.0]['I_a']['n'] == 1
    assert np.isnan(per[3.0]['I_a']['sigma'])
    assert hi.summarize([bad]) == {}
