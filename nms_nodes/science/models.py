"""State-space models of Study A (SPEC A1-A4).

Sign conventions follow SPEC: m_s = K_c (x_l - x_s) + B_c (x_l' - x_s') is the moment of the
pilot on the stick; the stick obeys I_s x_s'' = m_s - B_s x_s' - K_s x_s + m_ws.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nms_nodes.science.linear import lead_lag, StateSpace
from nms_nodes.science.params import ArmParams, ControllerParams, PilotParams, RollParams
from nms_nodes.science.params import StickParams

__all__ = ['ADMITTANCE', 'arm_stick_ss', 'controller_ss', 'pilot_ss', 'POSITION', 'remnant_gain',
           'roll_ss', 'ServoModel', 'stick_ss']

ADMITTANCE, POSITION = 0, 1


@dataclass(frozen=True)
class ServoModel:
    """What the stick servo advertises each tick: ``x'' = a0 x + a1 x' + b_m m_s + b_u u``.

    Admittance mode: the simulated stick (u = disturbance moment m_ws). Position mode: a
    2nd-order position loop on the command (u = x_cmd), unaffected by the pilot's moment.
    Exchanging this "impedance" lets the arm plant integrate the coupled stick-arm step.
    """

    a0: float
    a1: float
    b_m: float
    b_u: float

    @classmethod
    def of(cls, stick: StickParams, mode: int) -> 'ServoModel':
        if mode == ADMITTANCE:
            return cls(-stick.K_s / stick.I_s, -stick.B_s / stick.I_s,
                       1.0 / stick.I_s, 1.0 / stick.I_s)
        w, z = stick.servo_bandwidth, stick.servo_zeta
        return cls(-w * w, -2.0 * z * w, 0.0, w * w)


def stick_ss(servo: ServoModel) -> StateSpace:
    """Stick: x = [x_s, xd_s], u = [m_s, u_servo], y = [x_s, xd_s]."""
    A = np.array([[0.0, 1.0], [servo.a0, servo.a1]])
    B = np.array([[0.0, 0.0], [servo.b_m, servo.b_u]])
    return StateSpace(A, B, np.eye(2), np.zeros((2, 2)))


def arm_stick_ss(arm: ArmParams, servo: ServoModel) -> StateSpace:
    """Arm hardware coupled to the stick through the skin (SPEC A2).

    x = [x_m, x_l, xd_l, x_s, xd_s], u = [q_m, m_wl, u_servo],
    y = [m_s, x_l, xd_l, x_s, xd_s].
    """
    Ia, Bm, Kp, Bc, Ke, Kc, mm = (arm.I_a, arm.B_m, arm.K_pec, arm.B_c, arm.K_e, arm.K_c,
                                  arm.m_max)
    ms = np.array([0.0, Kc, Bc, -Kc, -Bc])  # m_s as a row on the state
    A = np.zeros((5, 5))
    A[0, 0], A[0, 1] = -Ke / Bm, Ke / Bm
    A[1, 2] = 1.0
    A[2] = (np.array([Ke, -Ke - Kp, 0.0, 0.0, 0.0]) - ms) / Ia
    A[3, 4] = 1.0
    A[4] = servo.b_m * ms
    A[4, 3] += servo.a0
    A[4, 4] += servo.a1
    B = np.zeros((5, 3))
    B[0, 0] = mm / Bm
    B[2, 1] = 1.0 / Ia
    B[4, 2] = servo.b_u
    C = np.vstack([ms, np.eye(5)[1:]])
    return StateSpace(A, B, C, np.zeros((5, 3)))


def controller_ss(ctrl: ControllerParams, arm: ArmParams, servo: ServoModel) -> StateSpace:
    """Neuromuscular controller with internal model (SPEC A3).

    x = [x_mi, x_li, xd_li, x_si, xd_si, z_f, z_n] (internal model of arm + stick, then the
    lead-lag states of H_f and H_n), u = [x_t, d_n, w_m] with d_n = (x_li - x_l) delayed by
    dt_n (supplied from history) and w_m motor noise; y = [q_m, q_f, q_n, x_li, xd_li].
    The internal model is driven by q_f only and sees no disturbance.
    """
    im = arm_stick_ss(arm, servo)
    af, bf, cf, df = lead_lag(ctrl.K_f, ctrl.tau_fL, ctrl.tau_fI)
    an, bn, cn, dn = lead_lag(ctrl.K_n, ctrl.tau_nL, ctrl.tau_nI)
    # q_f = cf z_f + df (x_t - x_li) as a row on [x (7), u (3)]
    qf_x = np.array([0.0, -df, 0.0, 0.0, 0.0, cf, 0.0])
    qf_u = np.array([df, 0.0, 0.0])
    qn_x = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, cn])
    qn_u = np.array([0.0, dn, 0.0])
    A = np.zeros((7, 7))
    B = np.zeros((7, 3))
    A[:5, :5] = im.A
    A[:5] += np.outer(im.B[:, 0], qf_x)
    B[:5] += np.outer(im.B[:, 0], qf_u)
    A[5, 1], A[5, 5], B[5, 0] = -bf, af, bf
    A[6, 6], B[6, 1] = an, bn
    C = np.vstack([qf_x + qn_x, qf_x, qn_x, np.eye(7)[1], np.eye(7)[2]])
    D = np.vstack([qf_u + qn_u + np.array([0.0, 0.0, 1.0]), qf_u, qn_u, np.zeros(3),
                   np.zeros(3)])
    return StateSpace(A, B, C, D)


def roll_ss(roll: RollParams) -> StateSpace:
    """Aircraft roll phi = K_a/(s(1 + tau_a s)) (x_s + i_2): x = [phi, phid], u = [x_s, i_2]."""
    A = np.array([[0.0, 1.0], [0.0, -1.0 / roll.tau_a]])
    B = np.array([[0.0, 0.0], [roll.K_a / roll.tau_a, roll.K_a / roll.tau_a]])
    return StateSpace(A, B, np.eye(2), np.zeros((2, 2)))


def pilot_ss(pilot: PilotParams, h: float = 1.0 / 500.0) -> StateSpace:
    """Pilot lead-lag and remnant filter: x = [z_p, r], u = [u_d, ud_d, n], y = [x_t, r].

    u_d, ud_d: displayed error and its rate delayed by dt_p (from history); n: unit white
    noise held over the step. With tau_pI = 0 the lead acts on the delayed error rate.
    The remnant r' = w_c (g n - r) has std ``remnant_std`` for n of unit variance held over
    each step of h (s): the gain depends on the step, so pass the run's step.
    """
    A = np.zeros((2, 2))
    B = np.zeros((2, 3))
    C = np.zeros((2, 2))
    D = np.zeros((2, 3))
    if pilot.tau_pI > 0.0:
        a, b, c, d = lead_lag(pilot.K_p, pilot.tau_pL, pilot.tau_pI)
        A[0, 0], B[0, 0], C[0, 0], D[0, 0] = a, b, c, d
    else:
        A[0, 0] = -1.0
        D[0, 0], D[0, 1] = pilot.K_p, pilot.K_p * pilot.tau_pL
    wc = pilot.remnant_corner
    A[1, 1] = -wc
    B[1, 2] = wc * remnant_gain(pilot, h)
    C[0, 1] = 1.0
    C[1, 1] = 1.0
    return StateSpace(A, B, C, D)


def remnant_gain(pilot: PilotParams, h: float = 1.0 / 500.0) -> float:
    """Gain g on unit noise held over h so that the low-pass output has std remnant_std."""
    if not pilot.remnant:
        return 0.0
    # Held unit noise ~ white noise of two-sided PSD h; first-order output variance
    # g^2 h w_c / 2 (valid for w_c h << 1).
    return pilot.remnant_std * np.sqrt(2.0 / (h * pilot.remnant_corner))
