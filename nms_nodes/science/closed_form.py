"""Closed-form frequency responses of Study A (SPEC A2-A4, A6).

All functions take angular frequencies w (rad/s) and return complex arrays of the same shape.
m_s = H_e e + H_x x_s (SPEC A6): H_e is the pilot-moment response to the displayed error,
H_x the moment response to stick movement. The delays are exact (e^{-s dt}).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nms_nodes.science.params import (ArmParams, ControllerParams, PilotParams, RollParams,
                                      StickParams, Subject)

__all__ = ['arm_terms', 'H_e_H_x', 'internal_model', 'pilot_response', 'responses', 'Responses',
           'roll_response', 'stick_impedance']


def _lead_lag(s, gain, tau_l, tau_i):
    return gain * (1.0 + tau_l * s) / (1.0 + tau_i * s)


@dataclass(frozen=True)
class Responses:
    """Open- and closed-loop responses at w: H_e, H_x, and i_1/i_2 -> x_s, e, m_s."""

    w: np.ndarray
    H_e: np.ndarray
    H_x: np.ndarray
    xs_i1: np.ndarray
    xs_i2: np.ndarray
    e_i1: np.ndarray
    e_i2: np.ndarray
    ms_i1: np.ndarray
    ms_i2: np.ndarray


def pilot_response(s, pilot: PilotParams):
    """H_p = K_p (1 + tau_pL s) / (1 + tau_pI s) e^(-dt_p s) (SPEC A4)."""
    return _lead_lag(s, pilot.K_p, pilot.tau_pL, pilot.tau_pI) * np.exp(-s * pilot.dt_p)


def roll_response(s, roll: RollParams):
    """H_c = K_a / (s (1 + tau_a s)) (SPEC A4)."""
    return roll.K_a / (s * (1.0 + roll.tau_a * s))


def arm_terms(s, arm: ArmParams):
    """(Z_c, P, D): skin impedance, activation->force, limb dynamic stiffness with x_s fixed."""
    Z_c = arm.K_c + arm.B_c * s
    H_m = arm.K_e / (arm.B_m * s + arm.K_e)
    Z_m = arm.B_m * s * H_m
    P = arm.m_max * H_m
    D = arm.I_a * s ** 2 + arm.K_pec + Z_m + Z_c
    return Z_c, P, D


def stick_impedance(s, stick: StickParams):
    return stick.I_s * s ** 2 + stick.B_s * s + stick.K_s


def internal_model(s, arm: ArmParams, stick: StickParams):
    """G_q: internal model (arm + stick copy) from q_f to x_li."""
    Z_c, P, D = arm_terms(s, arm)
    Z_s = stick_impedance(s, stick)
    return P / (D - Z_c ** 2 / (Z_s + Z_c))


def H_e_H_x(w, arm: ArmParams, ctrl: ControllerParams, pilot: PilotParams,
            stick: StickParams):
    s = 1j * np.asarray(w, dtype=float)
    Z_c, P, D = arm_terms(s, arm)
    G_q = internal_model(s, arm, stick)
    H_f = _lead_lag(s, ctrl.K_f, ctrl.tau_fL, ctrl.tau_fI)
    H_n = _lead_lag(s, ctrl.K_n, ctrl.tau_nL, ctrl.tau_nI) * np.exp(-s * ctrl.dt_n)
    H_p = pilot_response(s, pilot)
    S_f = H_f / (1.0 + G_q * H_f)
    den = D + P * H_n
    H_e = Z_c * P * S_f * (1.0 + H_n * G_q) * H_p / den
    H_x = -Z_c * (den - Z_c) / den
    return H_e, H_x


def responses(w, subject: Subject, stick: StickParams,
              roll: RollParams = RollParams()) -> Responses:
    """Closed loop of SPEC A4/A6: Z_s x_s = m_s + i_1, e = -H_c (x_s + i_2)."""
    w = np.asarray(w, dtype=float)
    s = 1j * w
    H_e, H_x = H_e_H_x(w, subject.arm, subject.controller, subject.pilot, stick)
    H_c = roll_response(s, roll)
    Z_s = stick_impedance(s, stick)
    den = Z_s + H_e * H_c - H_x
    xs_i1, xs_i2 = 1.0 / den, -H_e * H_c / den
    e_i1, e_i2 = -H_c * xs_i1, -H_c * (xs_i2 + 1.0)
    return Responses(w, H_e, H_x, xs_i1, xs_i2, e_i1, e_i2,
                     H_e * e_i1 + H_x * xs_i1, H_e * e_i2 + H_x * xs_i2)
