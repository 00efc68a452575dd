"""The virtual limb and its actuators (SPEC B1, B3) against closed forms and a reference ODE.

Geometry and moment arms, friction's two branches, the passive torque, exact activation,
the Hill muscle's force-velocity relation and its inverse, the pinned rest length, the
isometric equilibrium, coasting against friction, the float inner loop against the array
definitions integrated by scipy, and the step-halving accuracy SPEC B3 asks for.
"""

from dataclasses import replace
import math

import numpy as np
from numpy.testing import assert_allclose
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from nms_nodes.science.limb import plant as P
from nms_nodes.science.limb.params import (ActivationParams, FORCE_GENERATOR, LimbParams,
                                           MUSCLE, MuscleParams, Numerics, PlantParams,
                                           SEE_OVER_SLACK)

LIMB = LimbParams()
MUS = MuscleParams()
DT = 1.0 / 75.0


def _plant(actuator, limb=LIMB, **numerics):
    return P.Plant(PlantParams(actuator=actuator, limb=limb,
                               numerics=replace(Numerics(), **numerics)))


def _burst_run(plant, amp, dur, seconds=4.0):
    """Frames of a rectangular excitation burst from rest: arrays theta, omega (rad, rad/s)."""
    s = plant.rest_state()
    th, om = [], []
    for k in range(int(round(seconds / DT))):
        s, _ = plant.step(s, amp if k * DT < dur - 1e-12 else 0.0)
        th.append(s.theta)
        om.append(s.omega)
    return np.array(th), np.array(om)


# -- B1 geometry --------------------------------------------------------------------------

def test_moment_arms_as_spec_reports():
    # SPEC B1: 33 mm at rest, 39 mm at 45 deg, 30 mm at 75 deg
    ma = P.moment_arm(np.radians([0.0, 45.0, 75.0]), LIMB) * 1000.0
    assert_allclose(ma, [33.0, 39.0, 30.0], atol=0.5)
    assert_allclose(ma, [32.976, 39.434, 30.234], atol=1e-3)


def test_moment_arm_is_minus_dl_dtheta():
    th = np.radians(np.linspace(-20.0, 130.0, 31))
    d = 1e-6
    num = -(P.actuator_length(th + d, LIMB) - P.actuator_length(th - d, LIMB)) / (2 * d)
    assert_allclose(P.moment_arm(th, LIMB), num, rtol=1e-7, atol=1e-12)


def test_geometry_start_direction_and_lengths():
    # theta = 120 deg is the right horizontal [choice]: insertion on the line to the origin
    assert P.actuator_length(math.radians(120.0), LIMB) == pytest.approx(0.423 - 0.04)
    assert P.moment_arm(math.radians(120.0), LIMB) == pytest.approx(0.0, abs=1e-15)
    # theta = 0: 30 deg counter-clockwise from vertical-up
    x, y = 0.04 * math.sin(math.radians(-30.0)), 0.04 * math.cos(math.radians(-30.0))
    assert P.actuator_length(0.0, LIMB) == pytest.approx(math.hypot(x - 0.423, y))
    # the other start direction is a parameter
    tilted = replace(LIMB, start_direction=0.0)
    assert P.actuator_length(math.radians(90.0), tilted) == pytest.approx(0.383)


# -- B1 friction and passive torque ---------------------------------------------------------

def test_friction_outer_branch_closed_form():
    for w in (0.005, 0.1, 1.0, 3.0):
        ref = 0.4659 + (0.5824 - 0.4659) * math.exp(-10.0 * w) + 1.5 * w
        assert P.friction_torque(w, LIMB) == pytest.approx(-ref, rel=1e-12)
        assert P.friction_torque(-w, LIMB) == pytest.approx(ref, rel=1e-12)


def test_friction_stick_band_linear_and_continuous():
    slope = (1.5 * 0.005 + 0.4659 + (0.5824 - 0.4659) * math.exp(-0.05)) / 0.005
    assert slope == pytest.approx(116.84, abs=0.01)   # SPEC B3: about 117 Nm s/rad
    w = np.array([-0.004, -1e-4, 0.0, 1e-4, 0.0049])
    assert_allclose(P.friction_torque(w, LIMB), -slope * w, rtol=1e-12)
    eps = 1e-12
    inside = P.friction_torque(0.005 - eps, LIMB)
    outside = P.friction_torque(0.005, LIMB)
    assert inside == pytest.approx(outside, abs=1e-9)
    # f is a parameter
    assert P.friction_torque(1.0, replace(LIMB, f=10.0)) == pytest.approx(
        -(0.4659 + 0.1165 * math.exp(-10.0) + 10.0))


def test_passive_torque_closed_form_and_offset():
    for tp_deg in (-70.0, -30.0, 0.0, 45.0, 70.0):
        th = math.radians(tp_deg + 30.0)
        ref = 1e-15 * 0.65 ** (tp_deg - 10.6) - 1e-15 * 0.65 ** (-tp_deg - 10.6)
        assert P.passive_torque(th, LIMB) == pytest.approx(ref, rel=1e-9, abs=1e-30)
    # restoring and steep near +-70 deg of theta', negligible over the task
    assert P.passive_torque(math.radians(100.0), LIMB) == pytest.approx(-1.20, abs=0.01)
    assert P.passive_torque(math.radians(-40.0), LIMB) == pytest.approx(1.20, abs=0.01)
    assert abs(P.passive_torque(math.radians(75.0), LIMB)) < 1e-4
    moved = replace(LIMB, passive_offset=0.0)
    assert P.passive_torque(math.radians(70.0), moved) == pytest.approx(
        P.passive_torque(math.radians(100.0), LIMB), rel=1e-12)


# -- B3 activation, force generator, muscle -------------------------------------------------

def test_activation_constants_and_exact_solution():
    act = ActivationParams()
    assert (act.c1, act.c2) == pytest.approx((80.0, 20.0))
    # rate 1/tau_act at full excitation, 1/tau_deact at none
    assert P.activation_rate(0.0, 1.0, act) == pytest.approx(100.0)
    assert P.activation_rate(1.0, 0.0, act) == pytest.approx(-20.0)
    t = np.linspace(0.0, 0.1, 11)
    for a0, u in ((0.0, 1.0), (0.7, 0.2), (0.3, 0.0)):
        a = P.activation_after(a0, u, t, act)
        d = 1e-7
        rate = (P.activation_after(a0, u, t + d, act) - P.activation_after(a0, u, t - d, act)
                ) / (2 * d)
        assert_allclose(rate, P.activation_rate(a, u, act), rtol=1e-6, atol=1e-8)


def test_force_generator_force_is_a_f0():
    pl = _plant(FORCE_GENERATOR)
    s = pl.rest_state()
    for _ in range(10):
        s, out = pl.hold_step(s, 0.3)
    assert out.force == pytest.approx(1400.0 * s.activation)
    a_ref = P.activation_after(0.0, 0.3, 10 * DT, ActivationParams())
    assert s.activation == pytest.approx(a_ref, rel=1e-12)
    assert out.torque == pytest.approx(out.force * P.moment_arm(0.0, LIMB))


def test_force_length_and_velocity_closed_forms():
    assert P.force_length(MUS.l0, MUS) == 1.0
    assert P.force_length(1.27 * MUS.l0, MUS) == pytest.approx(1.0 - (0.27 / 0.8) ** 2)
    assert P.force_length(1.9 * MUS.l0, MUS) == 0.0
    assert MUS.v_max == pytest.approx(12.1, abs=0.01)         # SPEC B3: b/a' = 12.1 L0/s
    # concentric: zero force at the maximal shortening speed, Hill's hyperbola between
    assert P.force_velocity(-MUS.v_max * MUS.l0, MUS) == pytest.approx(0.0, abs=1e-12)
    vs = 1.0
    hill = ((1 + 0.29) * 3.51 / (vs + 3.51)) - 0.29
    assert P.force_velocity(-vs * MUS.l0, MUS) == pytest.approx(hill)
    # eccentric: continuous in value and slope at 0, rising to the plateau
    d = 1e-7 * MUS.l0
    f_m, f_0, f_p = P.force_velocity([-d, 0.0, d], MUS)
    assert f_0 == 1.0
    assert (f_p - f_0) / d == pytest.approx((f_0 - f_m) / d, rel=1e-5)
    assert P.force_velocity(1e6, MUS) == pytest.approx(2.48, rel=1e-5)


def test_ce_velocity_inverts_force_velocity_and_caps():
    fi = 700.0
    v = np.linspace(-MUS.v_max, 8.0, 81) * MUS.l0
    keep = v <= 12.1 * MUS.l0
    F = P.force_velocity(v, MUS) * fi
    vi = P.ce_velocity(F, fi, MUS)
    lengthening_cap = MUS.v_max * MUS.l0
    assert_allclose(vi[keep], np.minimum(v[keep], lengthening_cap), atol=1e-12)
    # the cap b/a' is reached at F = 2.11 F_iso and held beyond, up to the plateau and above
    r_cap = (1.0 + MUS.v_max / MUS.c_e * 2.48) / (1.0 + MUS.v_max / MUS.c_e)
    assert r_cap == pytest.approx(2.11, abs=0.005)
    assert_allclose(P.ce_velocity(np.array([r_cap, 2.3, 2.48, 5.0]) * fi, fi, MUS),
                    lengthening_cap, rtol=1e-9)
    # no isometric force: no CE motion (SPEC B3)
    assert P.ce_velocity(100.0, 0.0, MUS) == 0.0


def test_see_readings():
    ext_f0 = MUS.l0 * math.log1p(1400.0 / 409.0) / 12.0
    assert P.see_force(ext_f0, MUS) == pytest.approx(1400.0)
    assert ext_f0 / MUS.l0 == pytest.approx(0.124, abs=1e-3)
    slack = replace(MUS, see_reading=SEE_OVER_SLACK)
    assert P.see_force(0.124 * 0.285, slack) == pytest.approx(1400.0, rel=0.01)
    assert P.see_force(-1e-3, MUS) == 0.0


def test_muscle_rest_pins_ce_at_1_27_l0_and_stays():
    pl = _plant(MUSCLE)
    s = pl.rest_state()
    assert s.l_ce / MUS.l0 == pytest.approx(1.27, abs=1e-12)
    assert P.see_extension(0.0, s.l_ce, LIMB, MUS) == pytest.approx(0.0, abs=1e-15)
    assert P.mt_offset(LIMB, MUS) == pytest.approx(1.27 * 0.058 + 0.285 - 0.44435, abs=1e-5)
    for _ in range(750):  # 10 s, no excitation: the limb rests where friction holds it
        s, out = pl.step(s, 0.0)
    assert s.l_ce / MUS.l0 == pytest.approx(1.27, abs=1e-12)
    assert abs(s.theta) < 1e-7 and out.force == 0.0


def test_isometric_muscle_reaches_force_length_equilibrium():
    pl = _plant(MUSCLE)
    s = pl.rest_state()
    u = 0.4
    for _ in range(150):
        s, out = pl.hold_step(s, u)
    big = P.actuator_length(0.0, LIMB) + P.mt_offset(LIMB, MUS) - MUS.see_slack

    def gap(l_ce):
        return P.see_force(big - l_ce, MUS) - u * MUS.f0 * P.force_length(l_ce, MUS)
    l_eq = brentq(gap, 0.9 * MUS.l0, 1.27 * MUS.l0, xtol=1e-14)
    assert s.l_ce == pytest.approx(l_eq, abs=1e-9)
    assert out.force == pytest.approx(u * MUS.f0 * P.force_length(l_eq, MUS), rel=1e-6)
    assert abs(s.v_ce) < 1e-6


@pytest.mark.parametrize('actuator', [MUSCLE, FORCE_GENERATOR])
def test_coasting_against_friction_closed_form(actuator):
    # no Stribeck term, no passive torque: I w' = -f w - T_C until the stick band
    limb = replace(LIMB, t_brk=LIMB.t_c, passive_a=0.0)
    pl = _plant(actuator, limb)
    w0 = 2.0
    s = replace(pl.rest_state(), omega=w0)
    for _ in range(150):
        s, _ = pl.step(s, 0.0)
    tau, v = 0.5 / 1.5, 0.4659 / 1.5
    stop = tau * w0 - v * tau * math.log1p(w0 / v)
    # the stick band adds at most w_th I / slope of creep
    assert s.theta == pytest.approx(stop, abs=3e-5)
    assert abs(s.omega) < 1e-8


def _reference_ode(actuator, amp, dur, seconds, f=1.5):
    """The array definitions of plant.py as one ODE, integrated frame by frame by scipy."""
    limb = replace(LIMB, f=f)
    act = ActivationParams()

    def rhs(t, x, u):
        th, om, a, l_ce = x
        if actuator == MUSCLE:
            F = float(P.see_force(P.see_extension(th, l_ce, limb, MUS), MUS))
            vce = float(P.ce_velocity(F, a * MUS.f0 * P.force_length(l_ce, MUS), MUS))
        else:
            F, vce = a * 1400.0, 0.0
        T = F * P.moment_arm(th, limb) + P.passive_torque(th, limb) + P.friction_torque(
            om, limb)
        return [om, float(T) / 0.5, P.activation_rate(a, u, act), vce]
    x = [0.0, 0.0, 0.0, 1.27 * MUS.l0]
    for k in range(int(round(seconds / DT))):
        u = amp if k * DT < dur - 1e-12 else 0.0
        sol = solve_ivp(rhs, (0.0, DT), x, args=(u,), method='LSODA', rtol=1e-10,
                        atol=[1e-12, 1e-10, 1e-12, 1e-14])
        x = sol.y[:, -1]
    return x


@pytest.mark.parametrize('actuator', [MUSCLE, FORCE_GENERATOR])
def test_plant_matches_reference_ode(actuator):
    # 0.6 s: burst, activation decay into the stiff low-activation range, limb still moving
    # (later, LSODA crawls through the kinks of the stiff CE at activations near zero)
    th, om = _burst_run(_plant(actuator), 0.2, 0.15, seconds=0.6)
    x = _reference_ode(actuator, 0.2, 0.15, 0.6)
    assert math.degrees(th[-1]) == pytest.approx(math.degrees(x[0]), abs=0.005)
    assert math.degrees(om[-1]) == pytest.approx(math.degrees(x[1]), abs=0.02)


@pytest.mark.parametrize('f', [1.5, 10.0])
@pytest.mark.parametrize('actuator,n', [(MUSCLE, Numerics().muscle_substeps),
                                        (FORCE_GENERATOR, Numerics().fg_substeps)])
def test_halving_the_internal_step_moves_end_points_less_than_0_1_deg(actuator, n, f):
    limb = replace(LIMB, f=f)
    bursts = ((0.2, 0.15), (0.05, 0.5), (0.4, 0.08)) if f < 5.0 else (
        (0.2, 0.4), (0.1, 0.8), (0.4, 0.2))
    for amp, dur in bursts:
        coarse, _ = _burst_run(_plant(actuator, limb, muscle_substeps=n, fg_substeps=n),
                               amp, dur)
        fine, _ = _burst_run(_plant(actuator, limb, muscle_substeps=2 * n,
                                    fg_substeps=2 * n), amp, dur)
        assert abs(coarse[-1]) > math.radians(5.0)      # it moved, and
        assert abs(coarse[-1] - coarse[-2]) < 1e-7      # it stopped
        assert abs(math.degrees(coarse[-1] - fine[-1])) < 0.1


def test_twenty_percent_burst_peak_speeds_fall_with_viscous_friction():
    # SPEC B1 note: f = 1.5 lets a 20 % burst reach speeds near 140 deg/s; f = 10 about 50
    peaks = {}
    for f in (1.5, 10.0):
        _, om = _burst_run(_plant(FORCE_GENERATOR, replace(LIMB, f=f)), 0.2, 0.15, 2.0)
        peaks[f] = math.degrees(om.max())
    assert 100.0 < peaks[1.5] < 180.0
    assert 30.0 < peaks[10.0] < 70.0
