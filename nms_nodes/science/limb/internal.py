"""The model subject's internal forward models (SPEC B6; issue 24's hypotheses).

An internal forward model maps a rectangular excitation burst (amplitude A, duration D),
from rest, to the end angle the subject expects, given the one quantity it learns: the
actuator's gain g (Nm per unit excitation). Two families:

``naive`` (hypothesis H0)
    A torque ``g A`` on the limb the subject believes in (inertia, viscous and Coulomb
    friction) while the burst lasts: a linear force generator. Closed form
    (:func:`nms_nodes.science.limb.subject.model_end_angle`).
``muscle`` (hypothesis H1: a prior representation of muscle dynamics)
    SPEC B3's activation dynamics and Hill contractile element, force-length and
    force-velocity, acting through SPEC B1's moment arm on the same believed limb, driven
    by the excitation ``g A / g_ref``; ``g_ref = F0 MA(0)`` (46 Nm), so that g is in the
    naive model's unit and the two families' gains compare. The tendon is taken as rigid:
    the series elastic element stretches 1.9 % at F0 and makes the muscle stiff to
    integrate, while its effect on where a burst ends is small (a muscle model, not the
    plant's copy). What it holds that the naive model lacks is the force-velocity
    relation: the faster the limb, the weaker the muscle, so the torque per unit excitation
    is not one number across bursts.

The muscle family has no closed form: its end angles are tabulated once per believed limb
(a grid over ln(g A / g_ref) and ln D, all integrated together by RK4, about 1 s) and
interpolated bilinearly, which keeps the map monotone in both arguments, as root finding
on it needs.
"""

from __future__ import annotations

from functools import lru_cache
import math

import numpy as np

from nms_nodes.science.limb.params import ActivationParams, LimbParams, MuscleParams
from nms_nodes.science.limb.plant import (actuator_length, force_length,
                                          force_velocity, moment_arm)

__all__ = ['INTERNAL_MODELS', 'MUSCLE_MODEL', 'muscle_end_angle', 'muscle_table', 'NAIVE',
           'reference_gain']

NAIVE = 'naive'
MUSCLE_MODEL = 'muscle'
INTERNAL_MODELS = (NAIVE, MUSCLE_MODEL)

#: the table's range: drive g A / g_ref and duration (s); outside it the ends are clamped
_DRIVE = (2e-3, 4.0)
_DUR = (0.01, 1.6)
_N_DRIVE, _N_DUR = 96, 64
_DT = 1.0 / 300.0  # RK4 step (s): end angles move < 0.01 deg when halved (tested)


def reference_gain(limb: LimbParams = LimbParams(), m: MuscleParams = MuscleParams()) -> float:
    """g_ref = F0 MA(0) (Nm): a muscle's torque per unit activation at rest at the start."""
    return m.f0 * float(moment_arm(0.0, limb))


def _activation(a, drive, on, s, c1, c2):
    """Activation ``s`` after a point with activation ``a`` when the burst of ``drive``
    lasts ``on`` more (s; <= 0: over): da/dt = (u - a)(c1 u + c2), exact."""
    t_on = np.clip(on, 0.0, s)
    k = c1 * drive + c2
    a_end = drive + (a - drive) * np.exp(-k * t_on)
    return a_end * np.exp(-c2 * (s - t_on))


def _simulate(drive, duration, inertia, damping, coulomb, limb, m, act, dt=_DT):
    """End angles (rad) of the rigid-tendon muscle on the believed limb, for each pair of
    arrays ``drive`` (excitation) and ``duration`` (s), all integrated at once."""
    drive = np.asarray(drive, float)
    duration = np.asarray(duration, float)
    th = np.zeros_like(drive)
    om = np.zeros_like(drive)
    a = np.zeros_like(drive)
    moving = np.ones(drive.shape, bool)
    l_mt0 = float(actuator_length(0.0, limb))
    l_ce0 = m.rest_ce * m.l0
    horizon = float(duration.max()) + 3.0
    c1, c2 = act.c1, act.c2

    def acc(th, om, a):
        ma = moment_arm(th, limb)
        l_ce = actuator_length(th, limb) - l_mt0 + l_ce0
        # SPEC B3's force-velocity relation, no force beyond the maximal shortening speed
        f = a * m.f0 * force_length(l_ce, m) * np.maximum(force_velocity(-ma * om, m), 0.0)
        net = f * ma - damping * om - coulomb
        # at rest, friction holds the limb until the torque exceeds Coulomb's
        return np.where((om <= 0.0) & (net < 0.0), 0.0, net / inertia)

    t = 0.0
    while t < horizon and moving.any():
        # activation exactly at the step's points, the burst's end inside the step too (a
        # burst rounded to the step would move short bursts' ends by a degree)
        a1, a2 = _activation(a, drive, duration - t, 0.5 * dt, c1, c2), \
            _activation(a, drive, duration - t, dt, c1, c2)
        k1w, k1t = acc(th, om, a), om
        k2w, k2t = acc(th + 0.5 * dt * k1t, om + 0.5 * dt * k1w, a1), om + 0.5 * dt * k1w
        k3w, k3t = acc(th + 0.5 * dt * k2t, om + 0.5 * dt * k2w, a1), om + 0.5 * dt * k2w
        k4w, k4t = acc(th + dt * k3t, om + dt * k3w, a2), om + dt * k3w
        nom = om + dt / 6.0 * (k1w + 2 * k2w + 2 * k3w + k4w)
        nth = th + dt / 6.0 * (k1t + 2 * k2t + 2 * k3t + k4t)
        t += dt
        # after the burst, the limb stops for good once friction has brought it to rest
        stopped = moving & (t > duration) & (nom <= 0.0) & (om > 0.0)
        if stopped.any():  # the stop between the samples (speed linear over the step)
            frac = om / np.where(stopped, om - nom, 1.0)
            nth = np.where(stopped, th + frac * dt * 0.5 * om, nth)
            nom = np.where(stopped, 0.0, nom)
        rest = moving & (t > duration) & (om <= 0.0) & (nom <= 0.0)
        th = np.where(moving, nth, th)
        om = np.where(moving, np.maximum(nom, 0.0), om)
        a = np.where(moving, a2, a)
        moving &= ~(stopped | rest)
    return th


@lru_cache(maxsize=8)
def muscle_table(inertia: float, damping: float, coulomb: float,
                 limb: LimbParams = LimbParams(), m: MuscleParams = MuscleParams(),
                 act: ActivationParams = ActivationParams()):
    """(ln drive grid, ln duration grid, end angles (rad) [drive, duration], g_ref)."""
    ld = np.linspace(math.log(_DRIVE[0]), math.log(_DRIVE[1]), _N_DRIVE)
    lt = np.linspace(math.log(_DUR[0]), math.log(_DUR[1]), _N_DUR)
    D, T = np.meshgrid(np.exp(ld), np.exp(lt), indexing='ij')
    ends = _simulate(D.ravel(), T.ravel(), inertia, damping, coulomb, limb, m, act)
    ends = np.maximum.accumulate(np.maximum.accumulate(ends.reshape(D.shape), 0), 1)
    return ld, lt, ends, reference_gain(limb, m)


def muscle_end_angle(gain, amplitude, duration, inertia: float, damping: float,
                     coulomb: float):
    """End angle (rad) the muscle internal model predicts (bilinear in the table)."""
    ld, lt, ends, g_ref = muscle_table(float(inertia), float(damping), float(coulomb))
    g = np.asarray(gain, float)
    x = np.log(np.maximum(g * np.asarray(amplitude, float) / g_ref, 1e-300))
    y = np.log(np.maximum(np.asarray(duration, float), 1e-300))
    fx = np.clip((x - ld[0]) / (ld[1] - ld[0]), 0.0, len(ld) - 1.000001)
    fy = np.clip((y - lt[0]) / (lt[1] - lt[0]), 0.0, len(lt) - 1.000001)
    i, j = fx.astype(int), fy.astype(int)
    u, v = fx - i, fy - j
    out = ((1 - u) * (1 - v) * ends[i, j] + u * (1 - v) * ends[i + 1, j]
           + (1 - u) * v * ends[i, j + 1] + u * v * ends[i + 1, j + 1])
    # below the table's smallest drive the muscle does not move the limb
    return np.where(x < ld[0], 0.0, out)
