"""Identification: stability check, Pade delays, the fit on data with known parameters."""

import numpy as np
from numpy.testing import assert_allclose
import pytest

from nms_nodes.science import params as P
from nms_nodes.science.describing import DescribingFunctions, estimate
from nms_nodes.science.identification import (FREE_DEFAULT, fit, fit_warnings,
                                              IdentificationError, model_df)
from nms_nodes.science.multisine import spec_i1, spec_i2
from nms_nodes.graph.roll_tracking import make_cores, RunSpec, simulate
from nms_nodes.science.stability import closed_loop, pade
from nms_msgs_py.convert import signals_from_records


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


@pytest.mark.parametrize('key', [(3, 1), (4, 1), (2, 2)])
def test_fit_recovers_parameters_from_exact_data(key):
    """From the generic start (not the truth) the fit finds the true values."""
    subj, stick = subject(key), P.StickParams.from_table(key[1])
    res = fit(_df_from_model(subj, stick), subj, stick)
    true = [P.SOFTWARE[key][n] for n in FREE_DEFAULT]
    assert_allclose(res.values, true, rtol=1e-4)
    assert res.J < 1e-6 and res.stability.stable
    assert np.all(res.sd > 0) and np.all(np.isfinite(res.corr))
    assert_allclose(np.diag(res.corr), 1.0)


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


def test_fit_on_simulated_noise_free_run():
    """Time-domain simulation (15 s run-in, one window), remnant off: the bias-corrected fit
    returns the true values; without the correction the interpolation bias shows."""
    key = (3, 1)
    subj, stick = subject(key, remnant=False), P.StickParams.from_table(1)
    i1, i2 = spec_i1(stick.lever), spec_i2()
    n0, n = 7500, 40960
    out = simulate(make_cores(subj, stick, RunSpec(n0 + n, i_1=i1, i_2=i2)))
    s = signals_from_records(out)
    run = {k: s[k][n0:n0 + n] for k in ('e', 'x_s', 'm_s', 'i_1', 'i_2')}
    df = estimate([run], i1.k, i2.k)
    var = [(0.01 * np.abs(h)) ** 2 for h in (df.H_e1, df.H_x1, df.H_e2, df.H_x2)]
    df = DescribingFunctions(df.w1, df.w2, df.H_e1, df.H_x1, df.H_e2, df.H_x2, *var)
    res = fit(df, subj, stick)
    true = np.array([P.SOFTWARE[key][n] for n in FREE_DEFAULT])
    assert_allclose(res.values, true, rtol=0.01)
