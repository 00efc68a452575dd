"""Unit tests of the signals: SPEC A6 multisines, the describing-function estimator, and the
nms_msgs_py record contract and CDR reader."""

import array
import math

import numpy as np
from numpy.testing import assert_allclose, assert_array_equal
import pytest

import nms_msgs_py as M
from nms_msgs_py import cdr
from nms_nodes.science import closed_form as cf
from nms_nodes.science import describing as D
from nms_nodes.science import params as P
from nms_nodes.graph import roll_tracking as rt
from nms_nodes.science.multisine import Multisine, SPEC_A6, spec_i1, spec_i2, WINDOW_S

RATE = 500.0
N = 40960  # 81.92 s at 500 Hz

# SPEC A6 table, transcribed independently of the code:
# k1, f1 Hz, phase1 rad, amp1 N, k2, f2 Hz, phase2 rad, amp2 deg
SPEC_TABLE = np.array([
    (6, 0.0732, 1.3758, 0.6995, 5, 0.0610, 2.6231, 1.5245),
    (14, 0.1709, 0.2956, 0.6975, 13, 0.1587, 4.3151, 1.6538),
    (23, 0.2808, 4.2654, 0.6932, 22, 0.2686, 3.7006, 1.8813),
    (38, 0.4639, 4.2681, 0.6819, 37, 0.4517, 5.8461, 2.2539),
    (53, 0.6470, 5.8728, 0.6660, 51, 0.6226, 5.3166, 2.4156),
    (73, 0.8911, 2.4096, 0.6394, 71, 0.8667, 3.3108, 2.3154),
    (103, 1.2573, 3.2636, 0.5926, 101, 1.2329, 0.5778, 1.9152),
    (139, 1.6968, 5.2211, 0.5338, 137, 1.6723, 4.1087, 1.5026),
    (194, 2.3682, 0.2172, 0.4517, 193, 2.3560, 2.6138, 1.0991),
    (227, 2.7710, 0.3359, 0.4097, 226, 2.7588, 4.4057, 0.9453),
    (263, 3.2104, 3.3282, 0.3701, 262, 3.1982, 5.7197, 0.8192),
    (313, 3.8208, 4.2170, 0.3246, 311, 3.7964, 4.7890, 0.6926),
    (383, 4.6753, 0.0484, 0.2753, 382, 4.6631, 1.6490, 0.5655),
    (458, 5.5908, 2.4091, 0.2358, 457, 5.5786, 0.2982, 0.4735),
    (547, 6.6772, 0.4200, 0.2009, 546, 6.6650, 4.6249, 0.3967),
])


# ------------------------------------------------------------------------ multisine
def test_spec_a6_transcription():
    """SPEC_A6 in the code is the SPEC table (k, phase, amplitude of both disturbances)."""
    code = np.array(SPEC_A6)
    assert_array_equal(code[:, 0], SPEC_TABLE[:, 0])
    assert_array_equal(code[:, 1:3], SPEC_TABLE[:, 2:4])
    assert_array_equal(code[:, 3], SPEC_TABLE[:, 4])
    assert_array_equal(code[:, 4:6], SPEC_TABLE[:, 6:8])


@pytest.mark.parametrize('which', ['i1', 'i2'])
def test_multisine_frequencies_match_spec(which):
    """Frequencies k/81.92 Hz agree with the SPEC f columns to the 4 decimals given (SPEC
    rounds, except f2 = 1.6723 for k2 = 137 = 1.67236 Hz, truncated: within 1e-4)."""
    sig = spec_i1(P.LEVER_M) if which == 'i1' else spec_i2()
    f_spec = SPEC_TABLE[:, 1] if which == 'i1' else SPEC_TABLE[:, 5]
    assert sig.window == WINDOW_S == 81.92
    assert_allclose(sig.w / (2 * math.pi), sig.k / 81.92, rtol=1e-15)
    assert np.max(np.abs(sig.w / (2 * math.pi) - f_spec)) <= 1e-4 + 1e-12
    rounded_off = sig.k[np.abs(np.round(sig.k / 81.92, 4) - f_spec) > 1e-9]
    assert list(rounded_off) == ([] if which == 'i1' else [137])


@pytest.mark.parametrize('which', ['i1', 'i2'])
def test_multisine_spectrum(which):
    """One 81.92 s window at 500 Hz: energy only at the 15 bins k (elsewhere < 1e-9 of the
    peak); amplitudes are amp1 N x lever 0.35 m (Nm) or amp2 deg in rad; phases as SPEC."""
    if which == 'i1':
        sig, cols, unit = spec_i1(0.35), (0, 2, 3), 0.35  # N at the grip x lever (m)
    else:
        sig, cols, unit = spec_i2(), (4, 6, 7), math.pi / 180.0  # deg -> rad
    tab = SPEC_TABLE[:, list(cols)]
    k, phase, amp = tab[:, 0].astype(int), tab[:, 1], tab[:, 2] * unit
    x = sig(np.arange(N) / RATE)
    assert x.shape == (N,)
    X = np.fft.rfft(x)
    off = np.ones(X.size, bool)
    off[k] = False
    assert np.abs(X[off]).max() < 1e-9 * np.abs(X).max()
    assert_allclose(2 * np.abs(X[k]) / N, amp, rtol=1e-9)
    # sin(w t + p) = Im e^{i(w t + p)}: the rfft coefficient is N/2 e^{i(p - pi/2)}
    dphi = np.angle(X[k] * np.exp(0.5j * np.pi - 1j * phase))
    assert_allclose(dphi, 0.0, atol=1e-9)
    assert_allclose(sig(np.arange(N) / RATE + WINDOW_S), x, atol=1e-9)  # periodic


def test_multisine_scaled_and_time_shapes():
    """Multisine accepts any array of times (the cores use (n, 4) stage times); scaled()
    multiplies the signal."""
    sig = spec_i2()
    t = np.arange(12).reshape(3, 4) * 0.37
    assert sig(t).shape == (3, 4)
    assert_allclose(sig(t)[1, 2], sig(t[1, 2]), rtol=1e-14)
    assert_allclose(sig.scaled(-2.5)(t), -2.5 * sig(t), rtol=1e-14)
    one = Multisine(np.array([3]), np.array([2.0]), np.array([0.5]), window=10.0)
    assert_allclose(one(1.7), 2.0 * math.sin(2 * math.pi * 3 / 10.0 * 1.7 + 0.5), rtol=1e-14)


# ------------------------------------------------------------- describing functions
def _subject(remnant):
    values = dict(P.HARDWARE[3], **P.SOFTWARE[(3, 1)], remnant=remnant)
    return P.subject_from_values('subject3', values)


def _window_signals(subject, seed, run_in_s=15.0):
    """SPEC A6 run of subject 3, stick 1: the 81.92 s window after run_in_s, at 50 Hz."""
    stick = P.StickParams.from_table(1)
    n0 = int(round(run_in_s * RATE))
    run = rt.RunSpec(n0 + N, seed=seed, i_1=spec_i1(P.LEVER_M), i_2=spec_i2())
    out = rt.simulate(rt.make_cores(subject, stick, run))
    win = slice(n0, n0 + N, 10)
    st, ar, di = out[rt.STICK_T][win], out[rt.ARM_T][win], out[rt.DISP_T][win]
    S, A, Dp = M.STICK_STATE.index, M.ARM_STATE.index, M.DISPLAY_STATE.index
    sig = dict(x_s=st[:, S['x_s']], m_s=ar[:, A['m_s']], e=di[:, Dp['e']],
               i_1=st[:, S['i_1']], i_2=di[:, Dp['i_2']])
    assert all(v.shape == (4096,) for v in sig.values())
    return sig


@pytest.fixture(scope='module')
def noise_free():
    """One noise-free run (remnant off) with the standard 15 s run-in."""
    return _window_signals(_subject(False), seed=0)


def _k():
    tab = np.array(SPEC_A6)
    return tab[:, 0].astype(int), tab[:, 3].astype(int)


def test_describing_functions_noise_free(noise_free):
    """estimate() on a noise-free run matches closed_form.H_e_H_x within 1 % in magnitude
    and 1 deg in phase at the excited frequencies above 1 rad/s (lower pairs are biased,
    SPEC A6); one run gives NaN variances."""
    subj, stick = _subject(False), P.StickParams.from_table(1)
    k1, k2 = _k()
    df = D.estimate([noise_free], k1, k2)
    assert_allclose(df.w1, 2 * np.pi * k1 / 81.92, rtol=1e-15)
    assert_allclose(df.w2, 2 * np.pi * k2 / 81.92, rtol=1e-15)
    for w, He, Hx in ((df.w1, df.H_e1, df.H_x1), (df.w2, df.H_e2, df.H_x2)):
        He_m, Hx_m = cf.H_e_H_x(w, subj.arm, subj.controller, subj.pilot, stick)
        sel = w > 1.0
        assert np.count_nonzero(sel) >= 13
        for est, model in ((He, He_m), (Hx, Hx_m)):
            assert_allclose(np.abs(est[sel]), np.abs(model[sel]), rtol=0.01)
            assert_allclose(np.degrees(np.angle(est[sel] / model[sel])), 0.0, atol=1.0)
    for var in (df.var_e1, df.var_x1, df.var_e2, df.var_x2):
        assert var.shape == (15,) and np.all(np.isnan(var))


def _noisy_copies(sig, scale, n, seed=5):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        run = dict(sig)
        for name, level in (('m_s', 5e-4), ('x_s', 1e-6), ('e', 1e-6)):
            run[name] = sig[name] + scale * level * rng.standard_normal(sig[name].size)
        out.append(run)
    return out


def test_describing_function_variance_from_runs(noise_free):
    """Identical runs give zero variance and the single-run estimate; runs with independent
    measurement noise give finite positive variances growing as the noise squared."""
    k1, k2 = _k()
    one = D.estimate([noise_free], k1, k2)
    same = D.estimate([noise_free] * 2, k1, k2)
    for name in ('H_e1', 'H_x1', 'H_e2', 'H_x2'):
        # to rounding: the FFT's SIMD path depends on the array's alignment (a 6e-13 relative
        # difference seen on one CPU)
        assert_allclose(getattr(same, name), getattr(one, name), rtol=1e-11, atol=0.0,
                        err_msg=name)
    for name in ('e1', 'x1', 'e2', 'x2'):  # zero to rounding, relative to |H|^2
        var, H = getattr(same, 'var_' + name), getattr(same, 'H_' + name)
        assert np.all((var >= 0.0) & (var <= (1e-11 * np.abs(H)) ** 2)), name
    small = D.estimate(_noisy_copies(noise_free, 1.0, 2), k1, k2)
    large = D.estimate(_noisy_copies(noise_free, 2.0, 2), k1, k2)
    for name in ('var_e1', 'var_x1', 'var_e2', 'var_x2'):
        v1, v2 = getattr(small, name), getattr(large, name)
        assert np.all(np.isfinite(v1)) and np.all(v1 > 0.0), name
        assert_allclose(v2 / v1, 4.0, rtol=0.1, err_msg=name)


def test_describing_function_variance_with_remnant():
    """Two runs with the remnant on (different seeds, same disturbances, SPEC A6): the run
    signals differ and every variance is finite and positive."""
    subj = _subject(True)
    runs = [_window_signals(subj, seed) for seed in (1, 2)]
    assert_array_equal(runs[0]['i_1'], runs[1]['i_1'])
    assert not np.array_equal(runs[0]['m_s'], runs[1]['m_s'])
    k1, k2 = _k()
    df = D.estimate(runs, k1, k2)
    for name in ('var_e1', 'var_x1', 'var_e2', 'var_x2'):
        var = getattr(df, name)
        assert var.shape == (15,)
        assert np.all(np.isfinite(var)) and np.all(var > 0.0), name
    for H in (df.H_e1, df.H_x1, df.H_e2, df.H_x2):
        assert np.all(np.isfinite(H))


# -------------------------------------------------------------------- nms_msgs_py
def test_layouts_start_with_tick_and_t():
    """Every record layout starts with tick, t; labels are versioned and unique; a layout
    without the head or with duplicate names is rejected."""
    assert set(M.LAYOUTS) == {lay.label for lay in (
        M.STICK_STATE, M.ARM_STATE, M.CONTROLLER_STATE, M.PILOT_COMMAND, M.DISPLAY_STATE,
        M.SUBJECT_STATE, M.PERTURBATION_STATE, M.EMG_RAW, M.EMG_ENVELOPE,
        M.LIMB_TASK_STATE, M.LIMB_SUBJECT_STATE, M.LIMB_EMG_ADC, M.PERSON_INPUT,
        M.DISPLAY_FRAMES)}
    for label, lay in M.LAYOUTS.items():
        assert lay.names[:2] == ('tick', 't'), label
        assert label.startswith('nms/') and label.rsplit('/', 1)[1].isdigit()
        assert lay.size == len(lay.fields) == len(set(lay.names))
        assert [lay.index[n] for n in lay.names] == list(range(lay.size))
    f = M.Field('x', 'rad', 'x')
    with pytest.raises(ValueError, match='tick, t'):
        M.Layout('nms/bad/1', (f,))
    head = (M.Field('tick', '1', ''), M.Field('t', 's', ''))
    with pytest.raises(ValueError, match='duplicate'):
        M.Layout('nms/bad/1', head + (f, f))


def test_layout_slice():
    """Layout.slice gives the four RK4 stage fields of a prefix (not the plain field of the
    same name); an unknown prefix is a KeyError."""
    assert M.ARM_STATE.slice('ms') == slice(6, 10)
    assert [M.ARM_STATE.names[i] for i in range(10)[M.ARM_STATE.slice('ms')]] == \
        ['ms1', 'ms2', 'ms3', 'ms4']
    s_u, s_xs = M.STICK_STATE.slice('u'), M.STICK_STATE.slice('xs')
    assert M.STICK_STATE.names[s_u] == ('u1', 'u2', 'u3', 'u4')
    assert M.STICK_STATE.names[s_xs] == ('xs1', 'xs2', 'xs3', 'xs4')
    assert M.STICK_STATE.index['x_s'] not in range(s_xs.start, s_xs.stop)
    assert M.CONTROLLER_STATE.names[M.CONTROLLER_STATE.slice('qm')][0] == 'qm1'
    assert M.PILOT_COMMAND.names[M.PILOT_COMMAND.slice('xt')][-1] == 'xt4'
    for bad in ('x_s', 'nope', 'm'):
        with pytest.raises(KeyError):
            M.STICK_STATE.slice(bad)
    assert M.ARM_STATE.slice('ms') is M.ARM_STATE.slice('ms')  # cached


def test_to_data_from_data_round_trip():
    """to_data gives array('d') with the record's doubles; from_data returns them; wrong
    sizes raise ValueError naming the layout."""
    lay = M.STICK_STATE
    rec = np.arange(lay.size, dtype=float) * 0.5 - 3.25
    data = M.to_data(rec)
    assert isinstance(data, array.array) and data.typecode == 'd'
    assert list(data) == list(rec)
    assert_array_equal(M.from_data(lay, data), rec)
    assert_array_equal(M.from_data(lay, list(rec)), rec)
    assert_array_equal(M.to_data(rec[::-1].copy()[::-1]), rec)  # non-contiguous input
    with pytest.raises(ValueError, match=lay.label):
        M.from_data(lay, M.to_data(rec[:-1]))
    with pytest.raises(ValueError, match=f'expected {lay.size}'):
        M.from_data(lay, list(rec) + [1.0])
    arrs = M.records_to_arrays(lay, np.stack([rec, rec + 1]))
    assert set(arrs) == set(lay.names)
    assert_array_equal(arrs['x_s'], [rec[2], rec[2] + 1])


def _serialized(label, values, extra_dims=0):
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension
    msg = Float64MultiArray()
    if label is not None:
        msg.layout.dim = [MultiArrayDimension(label=label, size=len(values), stride=1)] + [
            MultiArrayDimension(label=f'd{i}' * (i + 1), size=i, stride=7)
            for i in range(extra_dims)]
    msg.layout.data_offset = 3
    msg.data = M.to_data(np.asarray(values, dtype=float))
    return serialize_message(msg)


@pytest.mark.parametrize('label, n, extra', [('nms/stick_state/1', 19, 0), ('abc', 5, 2),
                                             ('', 3, 1), (None, 4, 0), ('nms/x/1', 0, 0)])
def test_cdr_multiarray_data(label, n, extra):
    """multiarray_data reads dim[0].label and the doubles of a serialised Float64MultiArray
    (alignment with labels of any length, extra dims, empty data)."""
    values = np.linspace(-1.0, 2.0, n) * math.pi
    raw = _serialized(label, values, extra)
    got_label, data = cdr.multiarray_data(bytes(raw))
    assert got_label == (label or '')
    assert data.dtype == np.float64
    assert_array_equal(data, values)


def test_cdr_rejects_garbage():
    """Bytes that are not a little-endian CDR Float64MultiArray raise CdrError."""
    good = bytes(_serialized('nms/arm_state/1', np.ones(10)))
    bad = [b'', b'\x00\x01\x00', b'\x00\x00\x00\x00' + good[4:],  # big-endian header
           good[:len(good) - 8],                                   # truncated data
           b'\x00\x01\x00\x00' + b'\xff' * 16,                     # absurd counts
           b'\x00\x01\x00\x00\x01\x00\x00\x00\x05\x00\x00\x00\xff\xfe\xfd\xfc\x00' + b'\0' * 16]
    for raw in bad:
        with pytest.raises(cdr.CdrError):
            cdr.multiarray_data(raw)
    assert issubclass(cdr.CdrError, ValueError)


def test_topics_contract():
    """Every data topic carries Float64MultiArray with a layout; stick and display publish
    the final state too; topic_by_name finds them all and rejects unknown names."""
    for tp in M.TOPICS:
        assert tp.msg_type == 'std_msgs/msg/Float64MultiArray' and tp.layout is not None
        assert M.topic_by_name(tp.name) is tp
        assert tp.records_per_run(100) == (101 if tp.final_record else 100)
    finals = {tp.name for tp in M.TOPICS if tp.final_record}
    assert finals == {rt.STICK_T, rt.DISP_T}
    assert {tp.name for tp in M.TOPICS} == {rt.STICK_T, rt.ARM_T, rt.CTRL_T, rt.CMD_T,
                                            rt.DISP_T}
    with pytest.raises(KeyError):
        M.topic_by_name('/nms/nope')
    for col, topic, field in M.EXPORT_COLUMNS:
        assert field in M.topic_by_name(topic).layout.index, col


@pytest.mark.parametrize('shape', [(14,), (1, 14), (5, 14)])
def test_cdr_encoder_matches_rclpy(shape):
    """MultiArrayEncoder writes what rclpy deserialises to the same dims and doubles (one
    record: one dim; a block: two, row-major), as many bytes as rclpy writes;
    records() returns the (n, size) block and rejects a foreign label or a ragged size."""
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import Float64MultiArray
    rec = np.random.default_rng(3).standard_normal(shape)
    raw = cdr.MultiArrayEncoder('nms/arm_state/1', 14)(rec)
    msg = deserialize_message(raw, Float64MultiArray)
    dims = [(d.label, d.size, d.stride) for d in msg.layout.dim]
    if len(shape) == 1:
        assert dims == [('nms/arm_state/1', 14, 14)]
    else:
        assert dims == [('nms/arm_state/1', shape[0], 14 * shape[0]), ('field', 14, 14)]
    assert_array_equal(np.asarray(msg.data), rec.ravel())
    # rclpy's own bytes can differ only in padding (it leaves it uninitialised)
    assert len(serialize_message(msg)) == len(raw)
    assert_array_equal(cdr.records(raw, 'nms/arm_state/1', 14), rec.reshape(-1, 14))
    with pytest.raises(cdr.CdrError):
        cdr.records(raw, 'nms/stick_state/1', 14)
    with pytest.raises(cdr.CdrError):
        cdr.records(raw, 'nms/arm_state/1', 13)
    with pytest.raises(ValueError):
        cdr.MultiArrayEncoder('nms/arm_state/1', 14)(np.zeros(13))


def test_remove_drift_takes_the_polynomial_and_keeps_the_excited_bins():
    """A cubic drift on top of sines at the excited bins is removed exactly, the sines stay;
    rows of a 2-D input come out as each row on its own (one factorisation for all)."""
    n, k = 4096, np.array([3, 7, 11, 30, 61])
    rng = np.random.default_rng(4)
    tt = np.linspace(-1.0, 1.0, n)
    ph = 2 * np.pi * np.outer(np.arange(n) / n, k)
    rows = []
    for _ in range(3):
        sines = np.sin(ph) @ rng.normal(size=len(k)) + np.cos(ph) @ rng.normal(size=len(k))
        drift = np.polynomial.legendre.legval(tt, rng.normal(size=4))
        got = D.remove_drift(sines + drift, k, 3)
        assert_allclose(got, sines, atol=1e-10)
        rows.append(sines + drift + 0.1 * rng.normal(size=n))  # noise elsewhere too
    X = np.array(rows)
    assert_allclose(D.remove_drift(X, k, 3), [D.remove_drift(r, k, 3) for r in X], atol=1e-12)
    assert_array_equal(D.remove_drift(X, k, -1), X)
