"""All-bin maximum likelihood (criterion whittle): its structure, its bound, its recovery of
known subjects from subject-independent starts, and its check against the two-input fit."""

import numpy as np
from numpy.testing import assert_allclose
import pytest

from nms_msgs_py.convert import signals_from_records
from nms_nodes.errors import IdentificationError
from nms_nodes.graph.roll_tracking import make_cores, RunSpec, simulate
from nms_nodes.science import params as P
from nms_nodes.science import whittle as wh
from nms_nodes.science.closed_form import stick_impedance
from nms_nodes.science.cramer_rao import bound, remnant_to_signals
from nms_nodes.science.identification import fit_responses, FREE_DEFAULT, START
from nms_nodes.science.multisine import spec_i1, spec_i2


N0, N = 7500, 40960


def subject(key, **kw):
    if key in P.UNLIKE:
        return P.subject_from_values(key, dict(P.UNLIKE_HW, **P.UNLIKE[key], **kw))
    return P.subject_from_values('s', dict(P.HARDWARE[key[0]], **P.SOFTWARE[key], **kw))


def setup(key, stick_no):
    subj, stick = subject(key), P.StickParams.from_table(stick_no)
    return subj, stick, spec_i1(stick.lever), spec_i2()


def test_the_remnant_only_bins_hold_x_s_power_and_nothing_of_the_reflex_loop():
    """SPEC A4's remnant enters upstream of every recorded signal: at a bin no disturbance
    excites m_s = Z_s x_s and e = -H_c x_s exactly, and the internal model being a copy of
    the arm and stick, x_s's remnant response does not depend on the reflex loop (K_n,
    tau_nL, tau_nI, dt_n), while it does on K_p, dt_p and K_f."""
    subj, stick, i1, i2 = setup((3, 1), 1)
    w = np.linspace(0.3, 20.0, 50)
    T = remnant_to_signals(w, subj, stick)
    assert_allclose(T['m_s'], stick_impedance(1j * w, stick) * T['x_s'], rtol=1e-12)
    names = ('K_n', 'tau_nL', 'tau_nI', 'dt_n', 'K_p', 'dt_p', 'K_f')
    p = np.array([getattr(subj.pilot if hasattr(subj.pilot, n) else subj.controller, n)
                  for n in names])
    band = wh.Band(w, np.zeros(len(w), complex), np.zeros(len(w), complex))
    _, _, g, _ = wh._log_derivs(subj, names, np.log(p), band, stick, P.RollParams())
    assert np.max(np.abs(g[:, :4])) < 1e-6          # d log S / d log(reflex parameter)
    assert np.all(np.max(np.abs(g[:, 4:]), axis=0) > 0.3)


def test_the_coefficients_of_a_simulated_run_are_those_of_the_design():
    """The band's disturbance coefficients taken from a run's recorded i_1, i_2 equal the
    design's (scale and phase of :func:`whittle._design_band`), so the bound and the fit
    speak of the same numbers; the bins are the excited ones and 4..20 rad/s."""
    subj, stick, i1, i2 = setup((3, 1), 1)
    out = simulate(make_cores(subj, stick, RunSpec(N0 + N, seed=3, i_1=i1, i_2=i2)))
    s = signals_from_records(out)
    seg = {k: s[k][N0:N0 + N] for k in ('x_s', 'i_1', 'i_2')}
    sp = wh.spectra_from_runs([seg], i1.k, i2.k, i1.window)
    design = wh._design_band(i1, i2, wh.BANDWIDTH, wh.K_LO)
    assert_allclose(sp.band.w, design.w)
    shift = np.exp(1j * design.w * N0 / 500.0)
    assert_allclose(sp.band.u1, design.u1 * shift, rtol=1e-6, atol=1e-12)
    assert_allclose(sp.band.u2, design.u2 * shift, rtol=1e-6, atol=1e-12)
    assert sp.band.excited.sum() == 30
    assert sp.band.w[~sp.band.excited].min() == pytest.approx(2 * np.pi * 4 / i1.window)
    assert sp.band.w[~sp.band.excited].max() <= wh.BANDWIDTH
    with pytest.raises(IdentificationError, match='Nyquist'):
        wh.spectra_from_runs([{k: v[::10] for k, v in seg.items()}], i1.k, i2.k, i1.window,
                             bandwidth=200.0)


@pytest.mark.parametrize('key, stick_no', [((3, 1), 1), ((4, 2), 2), ('high gains', 1),
                                           ('low gains', 1)])
def test_the_all_bin_bound_adds_to_the_two_input_bound_where_the_remnant_carries(key,
                                                                                 stick_no):
    """Information only adds: no parameter's all-bin bound exceeds its two-input bound, K_n
    and tau_nI gain (almost) nothing (the remnant bins hold nothing of them: the excited
    bins' spread adds under 1 %), and K_f's bound is halved or better where the
    internal-model loop H_f G_q is not small in the band (shipped subject 3 stick 1:
    38 % -> 6 %). Where it is small ('high gains', |H_f G_q| < 1 up to 20 rad/s) K_f acts
    on the remnant's response as a gain and trades with the remnant's std (correlation
    -0.99): docs/methods.md."""
    subj, stick, i1, i2 = setup(key, stick_no)
    two = bound(subj, stick, i1, i2, 8).cr
    b = wh.bound(subj, stick, i1, i2, 8)
    assert b.names == FREE_DEFAULT + wh.FAMILIES['first-order'] == FREE_DEFAULT + wh.REMNANT
    assert np.all(b.cr[:5] <= two * (1 + 1e-6))
    for n in ('K_n', 'tau_nI'):
        i = FREE_DEFAULT.index(n)
        assert b.cr[i] == pytest.approx(two[i], rel=0.01)
    i = FREE_DEFAULT.index('K_f')
    if key == 'high gains':
        assert 0.5 * two[i] < b.cr[i] < 0.95 * two[i]
        b1 = wh.bound(subj, stick, i1, i2, 8, family='first-order')
        assert b1.corr[i, b1.names.index('remnant_std')] < -0.98
    else:
        assert b.cr[i] < 0.5 * two[i]


@pytest.mark.parametrize('key, stick_no', [((3, 1), 1), ((2, 2), 2), ('high gains', 1),
                                           ('low gains', 1)])
def test_the_fit_recovers_a_subject_from_starts_that_are_no_subject_s(key, stick_no):
    """Data as the likelihood sees them (8 runs, fixed seed), fitted from SPEC A4's
    population means (no start from the truth) with the remnant from the corner grid: every
    parameter within 3.5 sd of the bound (28 values at the bound's law: all within 3.5 sd
    with probability 0.99), the reported sd near the bound at the estimate."""
    subj, stick, i1, i2 = setup(key, stick_no)
    b = wh.bound(subj, stick, i1, i2, 8)
    sp = wh.synthetic_spectra(subj, stick, i1, i2, 8, np.random.default_rng(7))
    res = wh.fit(sp, subj, stick)
    assert res.converged and res.stability.stable
    assert res.starts[0][0][:5] == tuple(START[n] for n in FREE_DEFAULT)
    z = (res.values - b.values) / b.cr
    assert np.all(np.abs(z) < 3.5), dict(zip(res.names, z.round(2)))
    # the bound there (its excited bins above the band with the estimate's own spread, the
    # data's with the truth's: within 25 %)
    at_fit = wh.bound(res.subject, stick, i1, i2, 8)
    assert_allclose(res.sd[:5], at_fit.cr[:5], rtol=0.25)
    mu, S = res.model
    assert mu.shape == S.shape == (b.n_bins,)


@pytest.mark.parametrize('key, stick_no', [((2, 1), 1), ((3, 1), 1)])
def test_a_second_order_remnant_is_held_by_the_lowpass_family_and_misread_by_the_first(
        key, stick_no):
    """Data whose remnant is a second-order low-pass of the same variance and corner: with
    the order fitted (family lowpass, the default) every loop parameter lands within 3 sd
    and the order near 2; with the order held at 1 (first-order, SPEC A4's model) the shape
    is read as loop dynamics: subject 2 stick 1's K_p some 10 sd off (subject 3 stick 1's
    loop only 1-2 sd: its remnant corner takes the shape, docs/methods.md)."""
    subj, stick, i1, i2 = setup(key, stick_no)
    wc, sd = subj.pilot.remnant_corner, subj.pilot.remnant_std
    sp = wh.synthetic_spectra(subj, stick, i1, i2, 8, np.random.default_rng(3),
                              psd=lambda w: wh.remnant_psd(w, sd, wc, 2.0))
    for family in ('lowpass', 'first-order'):
        b = wh.bound(subj, stick, i1, i2, 8, family=family)
        res = wh.fit(sp, subj, stick, family=family)
        z = (res.values[:5] - b.values[:5]) / b.cr[:5]
        if family == 'lowpass':
            assert np.all(np.abs(z) < 3), z
            i = res.names.index('remnant_order')
            assert abs(res.values[i] - 2.0) < 3 * res.sd[i]
        elif key == (2, 1):
            assert np.max(np.abs(z)) > 3, z


def test_the_check_asks_the_two_input_data_about_the_all_bin_estimate():
    """The check is a likelihood ratio on the two-input criterion: the two-input data
    accept the all-bin estimate of data the model holds, and reject it where the remnant
    is outside the family (here a resonance at 2 rad/s, damping 0.1, with half the
    remnant's variance beside the first-order part: K_p some 5 sd off), with the advice to
    trust the two-input fit; the share of each parameter's information from the
    remnant-only bins is reported (K_f nearly all of it, K_n none)."""
    subj, stick, i1, i2 = setup((2, 2), 2)
    wc, sd = subj.pilot.remnant_corner, subj.pilot.remnant_std
    wp, zeta = 2.0, 0.1

    def resonant(w):
        peak = (2 * zeta * wp ** 3 / np.pi) / np.abs(wp ** 2 - w ** 2 + 2j * zeta * wp * w) ** 2
        return wh.remnant_psd(w, sd, wc) + peak * sd ** 2 / 2
    out = {}
    for name, psd, seed in (('model', None, 5), ('resonant', resonant, 1)):
        sp = wh.synthetic_spectra(subj, stick, i1, i2, 8, np.random.default_rng(seed), psd=psd)
        sr = wh.stick_responses_of(sp)
        ml = fit_responses(sr, subj, stick)
        res = wh.fit(sp, subj, stick, start=dict(zip(ml.names, ml.values)))
        out[name] = wh.check(ml, res, wh.two_input_J(sr, subj, stick, res.names, res.values))
    assert out['model']['agree'] and not out['model']['warnings'], out['model']
    assert not out['resonant']['agree'] and out['resonant']['p'] < 1e-3, out['resonant']
    assert 'trust the two-input (ml) estimate' in out['resonant']['warnings'][0]
    share = out['model']['family_share']
    assert share['K_f'] > 0.8 and share['K_n'] < 0.05


def test_the_bound_refuses_noise_it_does_not_cover():
    subj, stick, i1, i2 = setup((3, 1), 1)
    for kw, why in (({'remnant': False}, 'remnant is off'),
                    ({'motor_noise_std': 0.01}, 'motor_noise')):
        with pytest.raises(ValueError, match=why):
            wh.bound(subject((3, 1), **kw), stick, i1, i2, 8)


@pytest.mark.slow
def test_nms_identify_whittle_on_bags_of_a_model_subject_and_of_a_person(tmp_path, capsys):
    """``nms identify roll-tracking --criterion whittle`` end to end: four runs of the
    shipped experiment (subject 3, stick 1) written as bags; every parameter within 3 of
    its Cramer-Rao sd of the truth (with the lowpass family, the remnant's order against
    SPEC A4's 1 too), the band,
    the spectra, the two-input start and the check in results.json and the printout, the
    spectrum in the report. The same bags as a person's session (their manifest says so):
    the same estimates, labelled by participant, with no truth."""
    import json
    import shutil
    import helpers_bags as H
    from nms_nodes.cli import main
    runs = H.write_runs(tmp_path / 'runs', ['runs=4'])
    out, rep = tmp_path / 'r.json', tmp_path / 'report'
    code = main(['identify', 'roll-tracking', str(tmp_path / 'runs'), '--out', str(out),
                 '--criterion', 'whittle', '--report', str(rep)])
    printed = capsys.readouterr()
    assert code == 0, printed.err
    r = json.loads(out.read_text())
    assert r['method']['criterion'] == 'whittle'
    assert r['method']['remnant_family'] == 'first-order'
    assert list(r['parameters']) == list(FREE_DEFAULT + wh.FAMILIES['first-order'])
    for n, p in r['parameters'].items():
        assert abs(p['value'] - p['true']) < 3 * p['cramer_rao_sd'], (n, p)
    # the lowpass family: the roll-off order too, its truth SPEC A4's 1
    lp = tmp_path / 'lp.json'
    assert main(['identify', 'roll-tracking', str(tmp_path / 'runs'), '--out', str(lp),
                 '--criterion', 'whittle', '--remnant-family', 'lowpass']) == 0
    order = json.loads(lp.read_text())['parameters']['remnant_order']
    assert order['true'] == 1.0 and abs(order['value'] - 1.0) < 3 * order['cramer_rao_sd']
    capsys.readouterr()
    wt = r['whittle']
    assert wt['n_bins'] == 267 and wt['n_excited'] == 30
    assert len(wt['periodogram']) == len(wt['spectrum_fit']) == len(wt['w_rad_s']) == 267
    assert set(wt['two_input_ml']) == set(FREE_DEFAULT) and wt['check']['agree']
    assert 'band: 267 bins of x_s from 0.31 to 19.94 rad/s' in printed.out
    assert 'check: the two-input data accept the all-bin estimate' in printed.out
    assert (rep / 'spectrum.png').stat().st_size > 10000
    assert 'spectrum.png' in (rep / 'summary.md').read_text()
    # the same runs as a person's session
    person = tmp_path / 'person'
    for bag in runs:
        shutil.copytree(bag, person / bag.name)
        mp = person / bag.name / 'manifest.json'
        m = json.loads(mp.read_text())
        m['person'] = {'participant': 'P07', 'role': 'pilot', 'not_started': [],
                       'truth_known': False}
        m['config']['experiment'].update(person=True, participant='P07')
        mp.write_text(json.dumps(m))
    out2 = tmp_path / 'p.json'
    assert main(['identify', 'roll-tracking', str(person), '--out', str(out2),
                 '--criterion', 'whittle']) == 0
    p = json.loads(out2.read_text())
    assert p['configuration']['participant'] == 'P07' and 'P07' in capsys.readouterr().out
    for n, q in p['parameters'].items():
        assert 'true' not in q and 'cramer_rao_sd' not in q
        assert q['value'] == pytest.approx(r['parameters'][n]['value'], rel=1e-9)


def test_a_rival_minimum_nearly_as_likely_is_reported():
    """S2 st1 leaves K_p at 51 % in the two-input fit, and the all-bin likelihood has a
    second basin there (a remnant corner of some 85 rad/s with a higher K_p): in this data
    set the start from the two-input estimate ends there, 0.95 below the end near the
    truth (K_f 0.30 there, 1.53 near the truth's 1.55: 10 sd apart), and the result says
    that the data do not decide between the two; a data set with one basin says nothing."""
    subj, stick, i1, i2 = setup((2, 1), 1)
    rng = np.random.default_rng(1)
    sets = [wh.synthetic_spectra(subj, stick, i1, i2, 8, rng) for _ in range(3)]
    found = []
    for sp in sets[1:]:
        ml = fit_responses(wh.stick_responses_of(sp), subj, stick)
        res = wh.fit(sp, subj, stick, start=dict(zip(ml.names, ml.values)))
        found.append(wh.rivals(res))
    assert found[0] == []
    assert len(found[1]) == 1 and 'the data do not decide between them' in found[1][0]
    assert 'only 0.95 above the best (K_f' in found[1][0]
