"""K_q and tau_q pooled over a session (nms_nodes.science.hardware_pooled): the block step
against the dense one, recovery from the generic start, the bound, and what one recording
does not determine."""

import numpy as np
import pytest

from nms_nodes.errors import IdentificationError
from nms_nodes.science import hardware_id as hi
from nms_nodes.science import hardware_pooled as hp
from nms_nodes.science import params as P
from nms_nodes.science import perturbation as pt

FS = 500.0
QUIET = pt.NoiseModel(qw_sd=0.5, v_sd=0.05)
UNLIKE = dict(B_m=1.2, K_pec=3.0, B_c=4.0, I_a=0.12, K_e=30.0, K_c=300.0)


def session(arm, K_q, tau_q, n, noise, seed):
    sub = pt.ModelSubject(P.ArmParams(**arm), K_q=K_q, tau_q=tau_q, noise=noise)
    wins = []
    for i in range(n):
        force = pt.OFFSET_FORCES_N[(3 * i) % 13]
        rec = pt.simulate_test(sub, pt.TestSpec(i, force, pt.SIGNALS[i % 2], 0),
                               np.random.default_rng([seed, i]), ideal_q_e=True,
                               cardiac=False)
        tl = rec.timeline
        wins.append(hi.data_window(rec.x_s, rec.m_s, rec.q_e, FS, tl.start, tl.stop))
    truth = hi.truth_values(sub.arm, hi.expected_K_q(sub.arm), tau_q)
    cfg = hi.Config(fixed={'K_e': arm['K_e'], 'K_c': arm['K_c']}, noise=noise)
    return wins, truth, cfg


def test_the_block_step_is_the_dense_joint_step():
    """The Schur-complement step equals the dense solve of the whole (4 n + 2) system."""
    rng = np.random.default_rng(3)
    n, k = 4, len(hp.PER_TEST)
    F = np.zeros((n, 6, 6))
    for i in range(n):
        M = rng.standard_normal((6, 6))
        F[i] = M @ M.T + 0.5 * np.eye(6)
    G = rng.standard_normal((n, 6))
    lam = 0.3
    dTH, dph = hp._Session([None] * n).step(G, F, lam)
    N = k * n + 2
    J, g = np.zeros((N, N)), np.zeros(N)
    for i in range(n):
        s = slice(k * i, k * i + k)
        J[s, s] += F[i, :k, :k]
        J[s, -2:] += F[i, :k, k:]
        J[-2:, s] += F[i, k:, :k]
        J[-2:, -2:] += F[i, k:, k:]
        g[s] = G[i, :k]
        g[-2:] += G[i, k:]
    J += lam * np.diag(np.diag(J))
    d = -np.linalg.solve(J, g)
    np.testing.assert_allclose(np.concatenate([dTH.ravel(), dph]), d, rtol=1e-10,
                               atol=1e-12)


@pytest.mark.parametrize('key', [3, 'unlike'])
def test_pooled_fit_from_the_generic_start_finds_k_q_and_tau_q(key):
    """Four recordings (noise a quarter of SPEC's), every test's hardware started at START
    (no subject's values): the pooled K_q and tau_q within 3 of their sds of the truth,
    the sds within 30 % of the bound's for those recordings, and far below one
    recording's; each test's hardware within 4 of its sds."""
    arm, K_q, tau_q = ((UNLIKE, 0.8, 0.1) if key == 'unlike'
                       else (P.HARDWARE[key], 1.0, 0.05))
    wins, truth, cfg = session(arm, K_q, tau_q, 4, QUIET, 7)
    pe = hp.identify_pooled(wins, cfg)
    assert pe.converged and pe.n == 4
    bound, one = hp.pooled_bound(wins, truth, cfg, len(wins))
    for j, n in enumerate(hp.POOLED):
        assert abs(pe.value(n) - truth[n]) < 3 * pe.sd_of(n), (n, pe.value(n), truth[n])
        assert 0.7 < pe.sd_of(n) / bound[j] < 1.3, (n, pe.sd_of(n), bound[j])
        assert bound[j] < 0.6 * one[j]
    for j, n in enumerate(hp.PER_TEST):
        err = np.abs(pe.per_test[:, j] - truth[n]) / pe.per_test_sd[:, j]
        assert np.all(err < 4), (n, err)


def test_pooled_bound_of_one_window_is_the_recordings_own():
    wins, truth, cfg = session(P.HARDWARE[3], 1.0, 0.05, 1, pt.NoiseModel(), 2)
    sd, one = hp.pooled_bound(wins, truth, cfg, 1)
    np.testing.assert_allclose(sd, one, rtol=1e-8)
    sd130, _ = hp.pooled_bound(wins, truth, cfg, 130)
    np.testing.assert_allclose(sd130, sd / np.sqrt(130), rtol=1e-12)


def test_no_window_and_mismatched_settings_are_refused():
    with pytest.raises(IdentificationError, match='no test'):
        hp.identify_pooled([])
    wins, _, cfg = session(P.HARDWARE[3], 1.0, 0.05, 1, QUIET, 1)
    with pytest.raises(IdentificationError, match='1 windows but 2'):
        hp.identify_pooled(wins, [cfg, cfg])


def test_undetermined_names_what_one_recording_cannot_give():
    def est(values, sds):
        return hi.Estimate(hi.FREE, np.array(values, float), np.array(sds, float),
                           np.eye(6), 0.0, 1.0, 3, True)
    ests = [est([0.5, 0.04, 9.0, 7.0, 1.0, 0.05], [0.06, 3e-4, 2.0, 0.08, 0.7, 0.06]),
            est([0.6, 0.04, 8.0, 7.1, 0.5, 0.2], [0.06, 3e-4, 2.0, 0.08, 0.4, 0.05]),
            est([0.5, 0.04, 9.5, 6.9, 1.2, 0.03], [0.06, 3e-4, 2.0, 0.08, 0.5, 0.01])]
    und = hp.undetermined(ests)
    # K_q: median sd 0.5 of median value 1.0 is not above half; tau_q: 0.05 of 0.05 is
    assert set(und) == {'tau_q'} and '100 % of its value' in und['tau_q']
    assert set(hp.undetermined(ests, rel_sd=0.4)) == {'K_q', 'tau_q'}
    assert hp.undetermined([]) == {}
