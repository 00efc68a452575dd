"""Unit tests of the Study A models and their integration (SPEC A1-A4, A6).

Covers the RK4 stage-exchange integrator (and the exact step of the same exchange), the
split stick/arm coupling, the state-space models against the closed-form responses, static
and energy facts, the stick limits, the Hermite delay history and the accuracy of the full
closed-loop reference simulation.
"""

import dataclasses
import math

import numpy as np
from numpy.testing import assert_allclose, assert_array_equal
import pytest
from scipy.linalg import expm

from nms_msgs_py import (ARM_STATE, CONTROLLER_STATE, CORE_NODES, DISPLAY_STATE,
                         PILOT_COMMAND, STICK_STATE)
from nms_nodes.errors import NmsError
from nms_nodes.graph import roll_tracking as rt
from nms_nodes.science import closed_form as cf
from nms_nodes.science import params as P
from nms_nodes.science.history import HermiteHistory
from nms_nodes.science.linear import lead_lag, rk4_stages, Rk4Map, STAGE_C, StateSpace
from nms_nodes.science.models import (ADMITTANCE, arm_stick_ss, controller_ss, pilot_ss,
                                      POSITION, roll_ss, ServoModel, stick_ss)
from nms_nodes.science.multisine import spec_i1, spec_i2, WINDOW_S

H = 1.0 / 500.0


def _subject(n=3, stick=1, remnant=False, **kw):
    """A model subject from the SPEC tables in params.py (hardware n, software (n, stick))."""
    values = {**P.HARDWARE[n], **P.SOFTWARE[(n, stick)], 'remnant': remnant, **kw}
    return P.subject_from_values(f'subject{n}', values)


def _r4(z):
    """RK4 stability polynomial R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24."""
    return 1.0 + z + z ** 2 / 2.0 + z ** 3 / 6.0 + z ** 4 / 24.0


def _arm_rec(k, ms_stages):
    rec = np.zeros(ARM_STATE.size)
    rec[0], rec[1] = k, k * H
    rec[ARM_STATE.slice('ms')] = ms_stages
    return rec


def _ctrl_rec(k, qm_stages):
    rec = np.zeros(CONTROLLER_STATE.size)
    rec[0], rec[1] = k, k * H
    rec[CONTROLLER_STATE.slice('qm')] = qm_stages
    return rec


def _drive_stick(stick, ms_stages, run=None):
    """StickCore fed arm records with the given (n, 4) pilot-moment stages: stick records."""
    n = len(ms_stages)
    core = rt.StickCore(stick, run or rt.RunSpec(n))
    recs = [core.start()[0][1]]
    for k in range(n):
        recs.append(core.offer(rt.ARM_T, _arm_rec(k, ms_stages[k]))[0][1])
    return np.array(recs), core


def _split_stick_arm(stick, arm, run, qm_stages, mode=ADMITTANCE, x_cmd=None):
    """StickCore + ArmCore exchanging records, with controller records carrying qm_stages."""
    stick_core = rt.StickCore(stick, run, mode, x_cmd)
    arm_core = rt.ArmCore(arm, run)
    srecs, arecs = [stick_core.start()[0][1]], []
    for k in range(run.n_ticks):
        assert arm_core.offer(rt.STICK_T, srecs[-1]) == []
        out = arm_core.offer(rt.CTRL_T, _ctrl_rec(k, qm_stages[k]))
        assert [tp for tp, _ in out] == [rt.ARM_T]
        arecs.append(out[0][1])
        srecs.append(stick_core.offer(rt.ARM_T, arecs[-1])[0][1])
    return np.array(srecs), np.array(arecs)


# ------------------------------------------------------------------------------ RK4
def _oscillator():
    """Damped oscillator x'' = -w^2 x - 2 z w x' + u, y = [x, x'] + [0, 0.5 u]."""
    w, z = 10.0, 0.3
    A = np.array([[0.0, 1.0], [-w * w, -2.0 * z * w]])
    return StateSpace(A, np.array([[0.0], [1.0]]), np.eye(2), np.array([[0.0], [0.5]]))


def _rk4_error(h, T=2.0, forced=True):
    """Max-norm error at T of rk4_stages against expm of the system (+ sine exosystem)."""
    ss, om = _oscillator(), 7.0
    x0 = np.array([0.3, -1.0])
    n = int(round(T / h))
    x = x0.copy()
    for k in range(n):
        t = (k + np.array(STAGE_C)) * h
        u = np.sin(om * t)[:, None] if forced else np.zeros((4, 1))
        x, _, _ = rk4_stages(ss, x, u, h)
    # exact: augment with z = [sin(om t), cos(om t)], z' = [[0, om], [-om, 0]] z
    M = np.zeros((4, 4))
    M[:2, :2] = ss.A
    M[:2, 2] = ss.B[:, 0]
    M[2, 3], M[3, 2] = om, -om
    exact = expm(M * T) @ np.concatenate((x0, [0.0, 1.0 if forced else 0.0]))
    return np.max(np.abs(x - exact[:2]))


@pytest.mark.parametrize('forced', [False, True])
def test_rk4_fourth_order_convergence(forced):
    """rk4_stages converges to the expm solution at 4th order: halving h cuts error ~16x."""
    errs = np.array([_rk4_error(h, forced=forced) for h in (0.005, 0.0025, 0.00125)])
    assert errs[-1] < 1e-10
    ratios = errs[:-1] / errs[1:]
    assert np.all((ratios > 15.0) & (ratios < 17.0)), ratios


def test_rk4_step_is_the_taylor_polynomial():
    """One step of x' = a x + b u with constant u is R(ah) x + (R(ah) - 1)/a b u exactly."""
    a, b, x0, u0, h = -3.7, 2.0, 0.8, 0.25, 0.05
    ss = StateSpace(np.array([[a]]), np.array([[b]]), np.array([[2.0]]), np.array([[0.5]]))
    x1, y, xs = rk4_stages(ss, np.array([x0]), np.full((4, 1), u0), h)
    R = _r4(a * h)
    assert_allclose(x1[0], R * x0 + (R - 1.0) / a * b * u0, rtol=1e-14)
    # stage states are the classic ones, outputs are C x_stage + D u_stage
    k1 = a * x0 + b * u0
    k2 = a * (x0 + 0.5 * h * k1) + b * u0
    k3 = a * (x0 + 0.5 * h * k2) + b * u0
    assert_allclose(xs[:, 0], [x0, x0 + 0.5 * h * k1, x0 + 0.5 * h * k2, x0 + h * k3],
                    rtol=1e-15)
    assert_allclose(y[:, 0], 2.0 * xs[:, 0] + 0.5 * u0, rtol=1e-15)


def test_rk4map_equals_rk4_stages():
    """The precomputed affine RK4 map gives rk4_stages' next state and stage outputs."""
    rng = np.random.default_rng(4)
    ss = StateSpace(rng.normal(size=(5, 5)) * 20, rng.normal(size=(5, 3)),
                    rng.normal(size=(2, 5)), rng.normal(size=(2, 3)))
    step = Rk4Map(ss, H)
    for _ in range(3):
        x, U = rng.normal(size=5), rng.normal(size=(4, 3))
        x1, y, _ = rk4_stages(ss, x, U, H)
        x1m, ym = step(x, U)
        assert_allclose(x1m, x1, rtol=1e-12, atol=1e-14)
        assert_allclose(ym, y, rtol=1e-12, atol=1e-14)


def test_exact_map_is_the_exact_step_with_quadratic_inputs():
    """ExactMap: the next state and the outputs at the stage times are the exact solution
    (solve_ivp at 1e-12) with each input the quadratic through its stage values, for the
    stiff position servo coupled to an arm as for a random block."""
    from scipy.integrate import solve_ivp
    from nms_nodes.science.linear import ExactMap
    rng = np.random.default_rng(5)
    servo = ServoModel.of(P.StickParams.from_table(1), POSITION)
    blocks = [arm_stick_ss(P.ArmParams(**P.HARDWARE[3]), servo),
              StateSpace(rng.normal(size=(4, 4)) * 20 - 40 * np.eye(4), rng.normal(size=(4, 2)),
                         rng.normal(size=(2, 4)), rng.normal(size=(2, 2)))]
    for ss in blocks:
        m = ss.B.shape[1]
        coef = rng.normal(size=(3, m))

        def u(t):
            return coef[0] + coef[1] * (t / H) + coef[2] * (t / H) ** 2

        x = rng.normal(size=ss.A.shape[0])
        x1, y = ExactMap(ss, H)(x, np.array([u(c * H) for c in STAGE_C]))
        sol = solve_ivp(lambda t, z: ss.A @ z + ss.B @ u(t), (0.0, H), x, method='DOP853',
                        rtol=1e-12, atol=1e-14, dense_output=True)
        assert_allclose(x1, sol.y[:, -1], rtol=0, atol=1e-11 * np.max(np.abs(x)))
        ref = np.array([ss.C @ sol.sol(c * H) + ss.D @ u(c * H) for c in STAGE_C])
        assert_allclose(y, ref, rtol=0, atol=1e-11 * np.max(np.abs(ref)))


def test_lead_lag_block():
    """lead_lag realises gain (1 + tau_l s)/(1 + tau_i s); tau_i = 0 is the pure gain."""
    w = np.array([0.1, 1.0, 7.0, 100.0])
    a, b, c, d = lead_lag(2.5, 0.1, 0.4)
    blk = StateSpace(np.array([[a]]), np.array([[b]]), np.array([[c]]), np.array([[d]]))
    assert_allclose(blk.freqresp(w)[:, 0, 0], 2.5 * (1 + 0.1j * w) / (1 + 0.4j * w),
                    rtol=1e-12)
    assert lead_lag(2.5, 0.0, 0.0)[2:] == (0.0, 2.5)


def test_statespace_rejects_inconsistent_shapes():
    """StateSpace checks the shapes of A, B, C, D."""
    with pytest.raises(ValueError, match='inconsistent'):
        StateSpace(np.zeros((2, 2)), np.zeros((3, 1)), np.zeros((1, 2)), np.zeros((1, 1)))


# ------------------------------------------------------------- split = monolithic
def test_split_stick_arm_equals_monolithic_rk4():
    """StickCore + ArmCore exchanging stage values reproduce one monolithic 5-state RK4 step
    of arm_stick_ss per tick (SPEC A6 accuracy requirement), to 1e-12."""
    stick, arm = P.StickParams.from_table(1), P.ArmParams(**P.HARDWARE[3])
    n = 400
    run = rt.RunSpec(n, i_1=spec_i1(P.LEVER_M))
    t = (np.arange(n)[:, None] + np.array(STAGE_C)) * H
    qm = 0.1 * np.sin(3.0 * t) + 0.05 * np.sin(23.0 * t) + 0.02
    srecs, arecs = _split_stick_arm(stick, arm, run, qm)

    mono = arm_stick_ss(arm, ServoModel.of(stick, ADMITTANCE))
    i1 = spec_i1(P.LEVER_M)(t)
    x = np.zeros(5)
    traj, ms_stages = [x], []
    for k in range(n):
        u = np.column_stack((qm[k], np.zeros(4), i1[k]))
        x, y, _ = rk4_stages(mono, x, u, H)
        traj.append(x)
        ms_stages.append(y[:, 0])
    traj, ms_stages = np.array(traj), np.array(ms_stages)
    S, A = STICK_STATE.index, ARM_STATE.index
    scale = np.max(np.abs(traj), axis=0)
    assert np.all(scale > 1e-3)  # every state is excited
    for col, (rec, name) in ((3, (srecs, S['x_s'])), (4, (srecs, S['xd_s']))):
        assert_allclose(rec[:, name], traj[:, col], rtol=0, atol=1e-12 * scale[col])
    for col, name in ((0, 'x_m'), (1, 'x_l'), (2, 'xd_l')):
        assert_allclose(arecs[:, A[name]], traj[:-1, col], rtol=0, atol=1e-12 * scale[col])
    ms_scale = np.max(np.abs(ms_stages))
    assert_allclose(arecs[:, ARM_STATE.slice('ms')], ms_stages, rtol=0, atol=1e-12 * ms_scale)
    assert_allclose(arecs[:, A['m_s']], ms_stages[:, 0], rtol=0, atol=1e-12 * ms_scale)
    # the stick publishes i_1 at t_k and its own stage positions for the controlled system
    assert_allclose(srecs[:-1, S['i_1']], i1[:, 0], rtol=1e-15)
    assert np.all(srecs[:, S['status']] == 0)


# ------------------------------------------------------- state space vs closed form
W = np.logspace(-1, 2.5, 40)


def _ratio(G, out_num, out_den, inp):
    return G[:, out_num, inp] / G[:, out_den, inp]


def _arm_pieces(arm, stick):
    """From arm_stick_ss with a position servo (stick unaffected by m_s): transfers with x_s
    as if it were an input. Returns m_s/q_m, m_s/x_s, x_l/q_m, x_l/x_s."""
    G = arm_stick_ss(arm, ServoModel.of(stick, POSITION)).freqresp(W)
    assert_allclose(G[:, 3, 0], 0.0, atol=1e-15)  # q_m does not move a position servo
    return G[:, 0, 0], _ratio(G, 0, 3, 2), G[:, 1, 0], _ratio(G, 1, 3, 2)


@pytest.mark.parametrize('n', [1, 2, 3, 4])
def test_arm_stick_ss_matches_closed_form_hardware(n):
    """arm_stick_ss: m_s/x_s with q_m = 0 is -Z_c (D - Z_c)/D (H_x at K_n = 0) and m_s/q_m
    with the stick held is Z_c P / D (closed_form.arm_terms), rel. 1e-9."""
    arm, stick = P.ArmParams(**P.HARDWARE[n]), P.StickParams.from_table(1)
    Gmq, Gmx, Glq, Glx = _arm_pieces(arm, stick)
    Z_c, Pq, D = cf.arm_terms(1j * W, arm)
    assert_allclose(Gmx, -Z_c * (D - Z_c) / D, rtol=1e-9)
    assert_allclose(Gmq, Z_c * Pq / D, rtol=1e-9)
    assert_allclose(Glq, Pq / D, rtol=1e-9)
    assert_allclose(Glx, Z_c / D, rtol=1e-9)


@pytest.mark.parametrize('stick_no', [1, 2, 3])
def test_admittance_stick_on_arm_matches_closed_form(stick_no):
    """Admittance stick on the passive arm: x_s/i_1 = 1/(Z_s - H_x(K_n = 0)); x_s/m_s of the
    stick alone is 1/Z_s."""
    arm, stick = P.ArmParams(**P.HARDWARE[3]), P.StickParams.from_table(stick_no)
    s = 1j * W
    Z_c, _, D = cf.arm_terms(s, arm)
    Z_s = cf.stick_impedance(s, stick)
    G = arm_stick_ss(arm, ServoModel.of(stick, ADMITTANCE)).freqresp(W)
    assert_allclose(G[:, 3, 2], 1.0 / (Z_s + Z_c * (D - Z_c) / D), rtol=1e-9)
    Gs = stick_ss(ServoModel.of(stick, ADMITTANCE)).freqresp(W)
    assert_allclose(Gs[:, 0, 0], 1.0 / Z_s, rtol=1e-9)
    assert_allclose(Gs[:, 1, 0], s / Z_s, rtol=1e-9)


def test_position_servo_is_critically_damped_50hz():
    """Position mode follows x_cmd through w^2/(s^2 + 2 w s + w^2), w = 2 pi 50 (SPEC A1)."""
    stick = P.StickParams.from_table(1)
    w0 = 2 * math.pi * 50.0
    G = stick_ss(ServoModel.of(stick, POSITION)).freqresp(W)
    s = 1j * W
    assert_allclose(G[:, 0, 1], w0 ** 2 / (s ** 2 + 2 * w0 * s + w0 ** 2), rtol=1e-12)
    assert_allclose(G[:, 0, 0], 0.0, atol=1e-15)  # unaffected by the pilot's moment


@pytest.mark.parametrize('col', [(2, 1), (3, 1), (3, 3), (4, 2), (4, 3)])
def test_controller_ss_matches_closed_form(col):
    """controller_ss: x_li/q_f is closed_form.internal_model G_q, q_f/x_t = H_f/(1 + H_f G_q),
    q_m/d_n = H_n without its delay, w_m adds to q_m, d_n does not reach x_li."""
    subj, stick = _subject(col[0], col[1]), P.StickParams.from_table(col[1])
    c = subj.controller
    G = controller_ss(c, subj.arm, ServoModel.of(stick, ADMITTANCE)).freqresp(W)
    s = 1j * W
    G_q = cf.internal_model(s, subj.arm, stick)
    H_f = c.K_f * (1 + c.tau_fL * s) / (1 + c.tau_fI * s)
    H_n = c.K_n * (1 + c.tau_nL * s) / (1 + c.tau_nI * s)
    assert_allclose(_ratio(G, 3, 1, 0), G_q, rtol=1e-9)
    assert_allclose(G[:, 1, 0], H_f / (1 + H_f * G_q), rtol=1e-9)
    assert_allclose(G[:, 0, 0], G[:, 1, 0], rtol=1e-12)  # q_n does not depend on x_t
    assert_allclose(G[:, 0, 1], H_n, rtol=1e-9)
    assert_allclose(G[:, 2, 1], H_n, rtol=1e-9)
    assert_allclose(G[:, 0, 2], 1.0, rtol=1e-12)
    assert_allclose(G[:, 3, 1], 0.0, atol=1e-15)
    assert_allclose(G[:, 4, 0], s * G[:, 3, 0], rtol=1e-9)


def _pilot_H_p(pilot, w):
    """x_t/e of pilot_ss: u_d and ud_d = s u_d, times the delay e^{-s dt_p}."""
    G = pilot_ss(pilot).freqresp(w)
    return (G[:, 0, 0] + 1j * w * G[:, 0, 1]) * np.exp(-1j * w * pilot.dt_p)


@pytest.mark.parametrize('col, lead', [((3, 1), (0.0, 0.0)), ((2, 1), (0.3, 0.0)),
                                       ((4, 3), (0.3, 0.1)), ((3, 3), (0.0, 0.2))])
def test_he_hx_composed_from_state_space_blocks(col, lead):
    """H_e and H_x of closed_form.H_e_H_x equal the loop closed by hand from arm_stick_ss,
    controller_ss and pilot_ss frequency responses (with exact delays), rel. 1e-9."""
    subj, stick = _subject(col[0], col[1]), P.StickParams.from_table(col[1])
    pilot = P.PilotParams(subj.pilot.K_p, subj.pilot.dt_p, *lead, remnant=False)
    c = subj.controller
    Gmq, Gmx, Glq, Glx = _arm_pieces(subj.arm, stick)
    Gc = controller_ss(c, subj.arm, ServoModel.of(stick, ADMITTANCE)).freqresp(W)
    S_f, G_q = Gc[:, 1, 0], _ratio(Gc, 3, 1, 0)
    H_n = Gc[:, 0, 1] * np.exp(-1j * W * c.dt_n)
    # x_t = 0: q_m = -H_n x_l
    H_x = Gmx - Gmq * H_n * Glx / (1 + H_n * Glq)
    # x_s = 0: q_m (1 + H_n Glq) = q_f (1 + H_n G_q), q_f = S_f H_p e
    H_e = Gmq * (1 + H_n * G_q) / (1 + H_n * Glq) * S_f * _pilot_H_p(pilot, W)
    He_cf, Hx_cf = cf.H_e_H_x(W, subj.arm, c, pilot, stick)
    assert_allclose(H_x, Hx_cf, rtol=1e-9)
    assert_allclose(H_e, He_cf, rtol=1e-9)


def test_pilot_lead_lag_and_roll_blocks():
    """pilot_ss realises K_p (1 + tau_pL s)/(1 + tau_pI s) on the delayed error; roll_ss is
    phi = K_a/(s (1 + tau_a s)) (x_s + i_2) (SPEC A4)."""
    for lead in ((0.0, 0.0), (0.25, 0.0), (0.25, 0.08)):
        pilot = P.PilotParams(0.52, 0.27, *lead)
        H_p = _pilot_H_p(pilot, W) * np.exp(1j * W * pilot.dt_p)
        assert_allclose(H_p, 0.52 * (1 + lead[0] * 1j * W) / (1 + lead[1] * 1j * W),
                        rtol=1e-12)
    G = roll_ss(P.RollParams()).freqresp(W)
    H_c = 2.0 / (1j * W * (1 + 0.5j * W))
    assert_allclose(G[:, 0, 0], H_c, rtol=1e-12)
    assert_allclose(G[:, 0, 1], H_c, rtol=1e-12)


# ---------------------------------------------------------------- static and energy
def test_static_arm_against_held_stick():
    """Constant q_m with the stick held (position mode, x_cmd = 0): the split cores settle on
    m_max q = (K_pec + K_c) x_l, x_m = x_l + m_max q / K_e, m_s = K_c x_l."""
    arm, stick = P.ArmParams(**P.HARDWARE[3]), P.StickParams.from_table(1)
    q, n = 0.1, 600  # slowest mode -41.7 1/s: e^-50 after 1.2 s
    x_l = arm.m_max * q / (arm.K_pec + arm.K_c)
    x_m = x_l + arm.m_max * q / arm.K_e
    m_s = arm.K_c * x_l
    # algebraic steady state of the 5-state model
    ss = arm_stick_ss(arm, ServoModel.of(stick, POSITION))
    x_ss = -np.linalg.solve(ss.A, ss.B @ np.array([q, 0.0, 0.0]))
    assert_allclose(x_ss, [x_m, x_l, 0.0, 0.0, 0.0], rtol=1e-12, atol=1e-15)
    run = rt.RunSpec(n)
    srecs, arecs = _split_stick_arm(stick, arm, run, np.full((n, 4), q), POSITION,
                                    x_cmd=np.zeros_like)
    A = ARM_STATE.index
    assert_allclose(arecs[-1, [A['x_l'], A['x_m'], A['m_s']]], [x_l, x_m, m_s], rtol=1e-10)
    assert_allclose(arecs[-1, A['xd_l']], 0.0, atol=1e-12)
    assert_array_equal(srecs[:, STICK_STATE.index['x_s']], 0.0)
    assert np.all(srecs[:, STICK_STATE.index['mode']] == POSITION)


def _pulse(n, n_on, level):
    ms = np.zeros((n, 4))
    ms[:n_on] = level
    return ms


def _energy(stick, recs):
    x, v = recs[:, STICK_STATE.index['x_s']], recs[:, STICK_STATE.index['xd_s']]
    return 0.5 * stick.I_s * v ** 2 + 0.5 * stick.K_s * x ** 2


def test_undamped_stick_conserves_energy_to_rk4_accuracy():
    """Stick without damping, free after a short push: energy 0.5 I x'^2 + 0.5 K x^2 changes
    by exactly |R(i w h)|^2 per step (RK4 on an oscillator), i.e. < 1e-7 over 5 periods."""
    stick = P.StickParams(mass=1.5, spring=400.0, damping=0.0)
    w0 = math.sqrt(stick.K_s / stick.I_s)
    n_on, n = 10, 10 + int(5 * 2 * math.pi / w0 / H)
    recs, _ = _drive_stick(stick, _pulse(n, n_on, 2.0))
    E = _energy(stick, recs)[n_on:]
    assert E[0] > 1e-3
    steps = np.arange(len(E))
    assert_allclose(E / E[0], abs(_r4(1j * w0 * H)) ** (2 * steps), rtol=1e-12)
    assert np.max(np.abs(E / E[0] - 1.0)) < 1e-7


@pytest.mark.parametrize('stick_no', [1, 2, 3])
def test_damped_stick_loses_energy_monotonically(stick_no):
    """With damping B_s the free stick's energy decreases every step, by the dissipated
    integral of B_s x'^2 (to 1e-3)."""
    stick = P.StickParams.from_table(stick_no)
    n_on, n = 10, 1000
    recs, _ = _drive_stick(stick, _pulse(n, n_on, 2.0))
    E = _energy(stick, recs)[n_on:]
    assert np.all(np.diff(E) < 0.0)
    v = recs[n_on:, STICK_STATE.index['xd_s']]
    dissipated = np.concatenate(([0.0], np.cumsum(0.5 * H * (v[1:] ** 2 + v[:-1] ** 2))))
    assert_allclose(E[0] - E, stick.B_s * dissipated, rtol=1e-3, atol=1e-6 * E[0])


# ----------------------------------------------------------------------------- limits
def test_position_limit():
    """A huge pilot moment drives the stick to its end stop: |x_s| never exceeds 22 deg,
    the position flag is set (no velocity or moment flag), and the stick comes to rest at
    the stop (within the braking curve's margin a h^2 / 8 = 0.5 mrad). Before the first
    flag the stick is free: its states are those of the same stick with the stops at
    +-180 deg, bit for bit."""
    stick = P.StickParams.from_table(1)
    far = dataclasses.replace(stick, position_limit=math.pi)
    lim = math.radians(22.0)
    assert stick.position_limit == pytest.approx(lim, rel=1e-15)
    for sign in (1.0, -1.0):
        recs, core = _drive_stick(stick, np.full((500, 4), sign * 50.0))
        free, free_core = _drive_stick(far, np.full((500, 4), sign * 50.0))
        assert free_core.limit_events == 0
        x = recs[:, STICK_STATE.index['x_s']]
        status = recs[:, STICK_STATE.index['status']].astype(int)
        assert np.max(np.abs(x)) <= lim
        margin = stick.acceleration_limit * H * H / 8.0
        assert lim - margin <= sign * x[-1] <= lim
        assert recs[-1, STICK_STATE.index['xd_s']] == 0.0
        assert np.any(status & rt.POSITION_LIMIT)
        assert not np.any(status & (rt.VELOCITY_LIMIT | rt.MOMENT_LIMIT))
        assert core.limit_events == np.count_nonzero(status)
        first = np.argmax(status != 0)
        assert first > 10  # it takes the stick a while to get there
        assert_array_equal(recs[:first], free[:first])
        assert not np.array_equal(recs[first], free[first])


def test_velocity_limit():
    """A rate limit of 20 deg/s holds |x_s'| to it and sets the velocity flag only."""
    vl = math.radians(20.0)
    stick = P.StickParams(velocity_limit=vl)
    recs, _ = _drive_stick(stick, np.full((300, 4), 5.0))
    v = recs[:, STICK_STATE.index['xd_s']]
    status = recs[:, STICK_STATE.index['status']].astype(int)
    assert np.max(np.abs(v)) <= vl
    assert np.max(v) == vl
    assert np.any(status == rt.VELOCITY_LIMIT)
    assert set(np.unique(status)) == {0, rt.VELOCITY_LIMIT}


def test_moment_limit_clips_the_pilot_moment():
    """A pilot moment beyond moment_limit is clipped (flag 4, alone, every step): the stick
    moves as if pushed with exactly the limit."""
    stick = P.StickParams(moment_limit=5.0)
    over, _ = _drive_stick(stick, np.full((50, 4), 9.0))
    at, _ = _drive_stick(stick, np.full((50, 4), 5.0))
    S = STICK_STATE.index
    assert_array_equal(over[:, [S['x_s'], S['xd_s']]], at[:, [S['x_s'], S['xd_s']]])
    assert np.max(np.abs(at[:, S['x_s']])) > 1e-3  # it moved
    assert rt.MOMENT_LIMIT == 4
    assert_array_equal(over[1:, S['status']], rt.MOMENT_LIMIT)
    assert_array_equal(at[:, S['status']], 0)


def _cores(n=10):
    subj, stick = _subject(3, 1), P.StickParams.from_table(1)
    return rt.make_cores(subj, stick, rt.RunSpec(n))


_SIZES = {rt.STICK_T: STICK_STATE.size, rt.ARM_T: ARM_STATE.size,
          rt.CTRL_T: CONTROLLER_STATE.size, rt.CMD_T: PILOT_COMMAND.size}


def _tick(topic, k):
    rec = np.zeros(_SIZES[topic])
    rec[0], rec[1] = k, k * H
    return rec


@pytest.mark.parametrize('node, topic', [(n, tp) for n in CORE_NODES
                                         for tp in getattr(_cores(), n).inputs])
@pytest.mark.parametrize('fault', ['gap', 'repeat'])
def test_cores_reject_out_of_order_records(node, topic, fault):
    """Every core, on every input: a record with a tick gap (a lost message) or a repeated
    tick (a duplicated or reordered one) raises SequenceError naming the topic and the
    ticks."""
    core = getattr(_cores(), node)
    if hasattr(core, 'start'):
        core.start()
    core.offer(topic, _tick(topic, 0))
    bad = 2 if fault == 'gap' else 0
    with pytest.raises(rt.SequenceError, match=f'^{topic}: got tick {bad}, expected 1$'):
        core.offer(topic, _tick(topic, bad))
    assert issubclass(rt.SequenceError, NmsError)


# ------------------------------------------------------------------ Hermite history
def _cubic(t):
    return (np.stack([1 + 2 * t - 3 * t ** 2 + 0.5 * t ** 3, -0.2 + 4 * t ** 3], axis=-1),
            np.stack([2 - 6 * t + 1.5 * t ** 2, 12 * t ** 2], axis=-1))


def _filled(n=10, h=0.01):
    hist = HermiteHistory(n + 2, 2, h)
    for k in range(n):
        val, der = _cubic(k * h)
        hist.push(k, val, der)
    return hist


@pytest.mark.parametrize('q', [0.0, 0.25, 0.5, 3.5, 4.0, 8.99, 9.0])
def test_hermite_exact_for_cubics(q):
    """Cubic Hermite on value and derivative reproduces a cubic (and its slope) exactly."""
    hist = _filled()
    val, der = hist.at(q)
    ev, ed = _cubic(q * hist.h)
    assert_allclose(val, ev, rtol=1e-12, atol=1e-14)
    assert_allclose(der, ed, rtol=1e-10, atol=1e-12)
    assert_allclose(hist.at1(q), (ev[0], ed[0]), rtol=1e-10, atol=1e-12)


def test_hermite_not_exact_for_quartic():
    """Sanity of the exactness test: a quartic is not reproduced between samples."""
    h = 0.1
    hist = HermiteHistory(3, 1, h)
    for k in range(3):
        t = k * h
        hist.push(k, [t ** 4], [4 * t ** 3])
    assert abs(hist.at(1.5)[0][0] - (1.5 * h) ** 4) > 1e-6


def test_hermite_zero_before_start_and_missing_samples():
    """Before tick 0 the system is at rest (zeros, even with no sample); a sample not yet
    pushed raises IndexError; pushing out of order raises ValueError."""
    hist = HermiteHistory(5, 2, 0.01)
    assert_array_equal(hist.at(-0.5)[0], [0.0, 0.0])
    assert_array_equal(hist.at(-3.0)[1], [0.0, 0.0])
    assert hist.at1(-0.01) == (0.0, 0.0)
    with pytest.raises(IndexError):
        hist.at(0.0)
    hist.push(0, [1.0, 2.0], [0.0, 0.0])
    assert_array_equal(hist.at(0.0)[0], [1.0, 2.0])
    with pytest.raises(IndexError):
        hist.at(0.5)
    with pytest.raises(IndexError):
        hist.at1(1.0)
    with pytest.raises(ValueError, match='expected 1'):
        hist.push(2, [0.0, 0.0], [0.0, 0.0])


@pytest.mark.parametrize('q, need', [(-2.5, -1), (-1e-9, -1), (0.0, 0), (1e-9, 1), (0.5, 1),
                                     (1.0, 1), (1.5, 2), (7.0, 7), (7.25, 8)])
def test_hermite_needed(q, need):
    """needed(q) is the highest sample at(q) reads: at(q) works iff count > needed(q)."""
    assert HermiteHistory.needed(q) == need
    hist = HermiteHistory(12, 1, 0.01)
    for k in range(max(need, 0)):
        hist.push(k, [0.0], [0.0])
    if need >= 0:
        with pytest.raises(IndexError):
            hist.at(q)
        hist.push(need, [1.0], [0.0])
    hist.at(q)


# ------------------------------------------------------------------------ remnant
def _remnant_std(h, seconds=60.0, seed=0):
    """Sample std of the remnant r a PilotCore produces at step h with a zero error input."""
    n = int(round(seconds / h))
    core = rt.PilotCore(P.PilotParams(K_p=0.52, dt_p=0.27), P.RollParams(),
                        rt.RunSpec(n, h=h, seed=seed))
    out = core.start()
    rec = np.zeros(STICK_STATE.size)
    for j in range(n + 1):
        rec[0], rec[1] = j, j * h
        out += core.offer(rt.STICK_T, rec)
    cmd = np.array([r for tp, r in out if tp == rt.CMD_T])
    assert len(cmd) == n
    assert_array_equal(cmd[:, PILOT_COMMAND.index['x_t']], cmd[:, PILOT_COMMAND.index['r']])
    return np.std(cmd[int(1.0 / h):, PILOT_COMMAND.index['r']])


@pytest.mark.parametrize('rate_hz', [100.0, 500.0, 1000.0, 2000.0])
def test_remnant_variance_of_the_discrete_filter(rate_hz):
    """The remnant as the PilotCore integrates it, r_{k+1} = a r_k + b n_k (n unit white
    noise held over a step), has the stationary variance b^2 / (1 - a^2) = remnant_std^2 at
    every configurable rate (100-2000 Hz): a = R(-w_c h), and the std is remnant_std to
    0.1 % (the gain's continuous-time formula is off by O((w_c h)^2): 4e-4 at 100 Hz)."""
    h = 1.0 / rate_hz
    core = rt.PilotCore(P.PilotParams(K_p=0.52, dt_p=0.27), P.RollParams(), rt.RunSpec(10, h=h))
    zero = np.zeros((4, 3))
    a = core.pilot_map(np.array([0.0, 1.0]), zero)[0]
    assert a[0] == 0.0  # the remnant state does not feed the lead-lag state
    noise = zero.copy()
    noise[:, 2] = 1.0
    b = core.pilot_map(np.zeros(2), noise)[0][1]
    assert_array_equal(core.pilot_map(np.array([1.0, 0.0]), zero)[0][1], 0.0)
    assert a[1] == pytest.approx(_r4(-P.PilotParams.remnant_corner * h), rel=1e-14)
    var = b * b / (1.0 - a[1] * a[1])
    assert math.sqrt(var) == pytest.approx(P.PilotParams.remnant_std, rel=1e-3)


@pytest.mark.parametrize('rate_hz', [500.0, 1000.0])
def test_remnant_std_at_the_run_rate(rate_hz):
    """The remnant a PilotCore adds to x_t has sample std remnant_std (0.025 rad) at the
    configured rate, within 4 sd of a 59 s sample's std: a first-order process of corner
    w_c gives sd(std) / std = 1 / sqrt(2 w_c T) = 2.9 %."""
    corner, seconds = P.PilotParams.remnant_corner, 60.0 - 1.0
    rel = 4.0 / math.sqrt(2.0 * corner * seconds)
    assert rel < 0.12
    std = _remnant_std(1.0 / rate_hz)
    assert std == pytest.approx(P.PilotParams.remnant_std, rel=rel)


# ------------------------------------------------------------- full closed loop
RUN_IN_S = 25.0  # 15 s leaves a slow closed-loop transient worth ~1 % at the high bins


@pytest.fixture(scope='module')
def settled_run():
    """Noise-free subject 3, stick 1 reference simulation; one 81.92 s window after 25 s."""
    subj, stick = _subject(3, 1), P.StickParams.from_table(1)
    i1, i2 = spec_i1(P.LEVER_M), spec_i2()
    n0, n = int(RUN_IN_S / H), int(round(WINDOW_S / H))
    out = rt.simulate(rt.make_cores(subj, stick, rt.RunSpec(n0 + n, seed=0, i_1=i1, i_2=i2)))
    S, A, Dp = STICK_STATE.index, ARM_STATE.index, DISPLAY_STATE.index
    win = slice(n0, n0 + n)
    st, ar, di = out[rt.STICK_T][win], out[rt.ARM_T][win], out[rt.DISP_T][win]
    assert_array_equal(st[:, 0], np.arange(n0, n0 + n))
    assert_array_equal(ar[:, 0], st[:, 0])
    assert_array_equal(di[:, 0], st[:, 0])
    sig = dict(x_s=st[:, S['x_s']], m_s=ar[:, A['m_s']], e=di[:, Dp['e']],
               i_1=st[:, S['i_1']], i_2=di[:, Dp['i_2']])
    return subj, stick, i1, i2, sig, out


def test_simulate_records(settled_run):
    """simulate() returns every topic with ticks 0..N-1 (N+1 for stick and display) and no
    limit flags in the default experiment."""
    *_, out = settled_run
    n = int(RUN_IN_S / H) + int(round(WINDOW_S / H))
    for topic, size, count in ((rt.STICK_T, STICK_STATE.size, n + 1),
                               (rt.ARM_T, ARM_STATE.size, n),
                               (rt.CTRL_T, CONTROLLER_STATE.size, n),
                               (rt.CMD_T, PILOT_COMMAND.size, n),
                               (rt.DISP_T, DISPLAY_STATE.size, n + 1)):
        assert out[topic].shape == (count, size), topic
        assert_array_equal(out[topic][:, 0], np.arange(count))
        assert_allclose(out[topic][:, 1], np.arange(count) * H, rtol=1e-15)
    assert np.all(out[rt.STICK_T][:, STICK_STATE.index['status']] == 0)


@pytest.mark.parametrize('name', ['x_s', 'm_s', 'e'])
def test_closed_loop_matches_closed_form(settled_run, name):
    """Fourier coefficients of x_s, m_s and e at the excited bins, normalised by each
    disturbance's own coefficients, match closed_form.responses to < 0.1 % (SPEC A6 says
    0.05 % for RK4 at 500 Hz with stage interpolation)."""
    subj, stick, i1, i2, sig, _ = settled_run
    attr = {'x_s': 'xs', 'm_s': 'ms', 'e': 'e'}[name]
    for dist, key in ((i1, 'i1'), (i2, 'i2')):
        model = getattr(cf.responses(dist.w, subj, stick), f'{attr}_{key}')
        F = np.fft.rfft(sig[name])[dist.k] / np.fft.rfft(sig[f'i_{key[1]}'])[dist.k]
        assert_allclose(F, model, rtol=1e-3)


def test_closed_loop_energy_only_at_excited_bins(settled_run):
    """After the run-in the signals are periodic in the window: the off-bin spectrum (what is
    left of the transient, leakage) is < 1e-7 of the peak (~3e-9 after 25 s)."""
    *_, i1, i2, sig, _ = settled_run
    for name in ('x_s', 'm_s', 'e'):
        X = np.abs(np.fft.rfft(sig[name]))
        off = np.ones(X.size, bool)
        off[i1.k] = off[i2.k] = False
        assert X[off].max() < 1e-7 * X.max(), name


@pytest.mark.parametrize('dt_n, dt_p, max_block', [
    (0.02, 0.27, 8), (0.021, 0.27, 300), (0.004, 0.27, 8), (0.004, 0.006, 8), (0.05, 0.01, 64),
    (0.006, 0.006, 8)])
def test_blocked_delivery_same_records_no_stall(dt_n, dt_p, max_block):
    """Delivering records in block_sizes' blocks (as the nodes publish them) neither stalls
    the graph nor changes a value, for delays down to the shortest allowed; a controller
    block one longer than its lead does stall (the rule is tight there, and simulate()
    detects a stall)."""
    subj = _subject(3, 1, remnant=True, dt_n=dt_n, dt_p=dt_p)
    stick = P.StickParams.from_table(1)
    spec = rt.RunSpec(600, seed=4, i_1=spec_i1(P.LEVER_M), i_2=spec_i2())
    ref = rt.simulate(rt.make_cores(subj, stick, spec))
    blocks = rt.block_sizes(dt_n, dt_p, H, max_block)
    assert blocks[rt.STICK_T] == blocks[rt.ARM_T] == 1 and blocks[rt.DISP_T] == max_block
    got = rt.simulate(rt.make_cores(subj, stick, spec), blocks)
    for topic in ref:
        assert_array_equal(got[topic], ref[topic], err_msg=topic)
    lead = math.floor(dt_n / H) - 1
    lead_p = math.floor(dt_p / H) - 1
    assert 1 <= blocks[rt.CTRL_T] <= lead and blocks[rt.CTRL_T] + blocks[rt.CMD_T] <= lead_p + 2
    with pytest.raises(RuntimeError, match='stalled'):
        rt.simulate(rt.make_cores(subj, stick, spec), {rt.CTRL_T: lead + 1})
