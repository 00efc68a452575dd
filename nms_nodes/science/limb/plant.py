"""The virtual limb and its two actuators (SPEC B1, B3), with explicit state.

Geometry, friction, passive torque, activation, force generator and Hill muscle are plain
functions of SI arguments (for tests and for readers); :class:`Plant` integrates them one
75 Hz frame at a time with internal substeps, its inner loop written on floats because it
runs 30-100 times per frame.

Conventions: theta = 0 at the start, positive clockwise (rad); the actuator origin lies on
the horizontal through the axis, ``origin_x`` to its right; the insertion ``insertion``
along the limb. Shortening the actuator turns the limb clockwise: the moment arm
``MA = -dL/dtheta`` is positive over the task. CE velocity is dL_CE/dt: negative when
shortening.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

from nms_nodes.science.limb.params import (ActivationParams, FORCE_GENERATOR, LimbParams,
                                           MUSCLE, MuscleParams, PlantParams)

# ------------------------------------------------------------------------------------------
# B1: geometry, friction, passive torque


def limb_direction(theta, limb: LimbParams):
    """Direction of the limb, clockwise from vertical-up (rad)."""
    return theta - limb.start_direction


def actuator_length(theta, limb: LimbParams):
    """L(theta) = |insertion - origin| (m) (SPEC B1)."""
    phi = limb_direction(np.asarray(theta, float), limb)
    r, d = limb.insertion, limb.origin_x
    return np.sqrt(r * r + d * d - 2.0 * r * d * np.sin(phi))


def moment_arm(theta, limb: LimbParams):
    """MA = -dL/dtheta (m), analytic (SPEC B1)."""
    phi = limb_direction(np.asarray(theta, float), limb)
    r, d = limb.insertion, limb.origin_x
    return r * d * np.cos(phi) / actuator_length(theta, limb)


def friction_torque(omega, limb: LimbParams):
    """Armstrong/Canudas-de-Wit friction (Nm), opposing omega (rad/s) (SPEC B1).

    Coulomb + Stribeck + viscous outside |omega| < w_th; a linear stick band inside, which
    meets the outer branch at |omega| = w_th.
    """
    w = np.asarray(omega, float)
    aw = np.abs(w)
    outer = np.sign(w) * (limb.t_c + (limb.t_brk - limb.t_c) * np.exp(-limb.c_v * aw)) \
        + limb.f * w
    stick = limb.f * limb.w_th + limb.t_c + (limb.t_brk - limb.t_c) * np.exp(
        -limb.c_v * limb.w_th)
    return -np.where(aw >= limb.w_th, outer, w * stick / limb.w_th)


def passive_torque(theta, limb: LimbParams):
    """Range-of-motion torque T_P = a b^(theta'+c) - a b^(-theta'+c) (Nm), theta' in deg."""
    tp = np.degrees(np.asarray(theta, float) - limb.passive_offset)
    a, b, c = limb.passive_a, limb.passive_b, limb.passive_c
    return a * b ** (tp + c) - a * b ** (-tp + c)


# ------------------------------------------------------------------------------------------
# B3: activation, force generator, Hill muscle


def activation_rate(a, u, act: ActivationParams):
    """da/dt = (u - a)(c1 u + c2) (1/s)."""
    return (u - a) * (act.c1 * u + act.c2)


def activation_after(a0, u, t, act: ActivationParams):
    """Activation after time t (s) at constant excitation u: exact solution of the ODE."""
    return u + (a0 - u) * np.exp(-(act.c1 * u + act.c2) * t)


def force_length(l_ce, m: MuscleParams):
    """f_L = max(0, 1 - ((L_CE/L0 - 1)/W)^2) (SPEC B3 [choice])."""
    x = (np.asarray(l_ce, float) / m.l0 - 1.0) / m.width
    return np.maximum(0.0, 1.0 - x * x)


def force_velocity(v_ce, m: MuscleParams):
    """F/F_iso at CE velocity v_ce (m/s; > 0 lengthening) (SPEC B3).

    Concentric: Hill's (F + a' F_iso)(v_sh + b) = (1 + a') F_iso b, v_sh = -v; eccentric:
    e - (e - 1) c_e/(c_e + v), equal in value and slope at v = 0. Defined for
    -b/a' <= v/L0 (zero force at the maximal shortening speed).
    """
    v = np.asarray(v_ce, float) / m.l0
    vs = np.maximum(-v, 0.0)
    conc = (1.0 + m.a_rel) * m.b_rel / (vs + m.b_rel) - m.a_rel
    e, ce = m.ecc_plateau, m.c_e
    ecc = e - (e - 1.0) * ce / (ce + np.maximum(v, 0.0))
    return np.where(v <= 0.0, conc, ecc)


def ce_velocity(force, f_iso, m: MuscleParams):
    """CE velocity (m/s) at which the CE bears ``force`` with isometric force f_iso (N).

    The inverse of :func:`force_velocity`; lengthening is capped at b/a' (which it reaches
    at F = 2.11 F_iso, below the plateau); v = 0 where f_iso = 0 (SPEC B3).
    """
    F = np.asarray(force, float)
    Fi = np.asarray(f_iso, float)
    pos = Fi > 0.0
    r = np.where(pos, F / np.where(pos, Fi, 1.0), 0.0)
    e, ce, vm = m.ecc_plateau, m.c_e, m.v_max
    conc = -m.b_rel * (1.0 - r) / (r + m.a_rel)
    ecc = np.minimum(ce * (r - 1.0) / np.maximum(e - r, 1e-300), vm)
    v = np.where(r <= 1.0, conc, np.where(r < e, ecc, vm))
    return np.where(pos, v * m.l0, 0.0)


def see_force(extension, m: MuscleParams):
    """SEE force F = alpha (exp(beta eps) - 1) for eps > 0, else 0 (N); extension in m."""
    eps = np.asarray(extension, float) / m.see_ref
    return np.where(eps > 0.0, m.see_alpha * np.expm1(m.see_beta * np.maximum(eps, 0.0)), 0.0)


def mt_offset(limb: LimbParams, m: MuscleParams) -> float:
    """Muscle-tendon length minus actuator length (m): L_MT = L(theta) + offset.

    Pinned (SPEC B3) so that at theta = 0, with the SEE just slack, L_CE = rest_ce L0.
    """
    return m.rest_ce * m.l0 + m.see_slack - float(actuator_length(0.0, limb))


def see_extension(theta, l_ce, limb: LimbParams, m: MuscleParams):
    """L_SEE - L_S (m) at limb angle theta and CE length l_ce."""
    return actuator_length(theta, limb) + mt_offset(limb, m) - m.see_slack - l_ce


# ------------------------------------------------------------------------------------------
# The plant


@dataclass(frozen=True)
class PlantState:
    """State of the limb and its actuator at a frame instant.

    theta (rad), omega (rad/s), activation (1), l_ce (m) and v_ce (m/s; the CE velocity of
    the last implicit update, which the next frame's substeps extrapolate the CE length
    with); l_ce and v_ce are NaN for the force generator.
    """

    theta: float
    omega: float
    activation: float
    l_ce: float
    v_ce: float


@dataclass(frozen=True)
class PlantOutput:
    """What a frame reports besides the state: actuator force (N), active torque (Nm)."""

    force: float
    torque: float


class Plant:
    """One limb with one actuator, stepped one frame (1/rate_hz) at a time.

    The object holds only constants derived from :class:`PlantParams`; the state is passed in
    and returned (:class:`PlantState`). The excitation is held over the frame.
    """

    def __init__(self, params: PlantParams = PlantParams()):
        self.params = params
        lb, act, m = params.limb, params.activation, params.muscle
        self.muscle = params.actuator == MUSCLE
        self.dt = 1.0 / params.rate_hz
        self.substeps = (params.numerics.muscle_substeps if self.muscle
                         else params.numerics.fg_substeps)
        self._c1, self._c2 = act.c1, act.c2
        # geometry: L^2 = r^2 + d^2 - 2 r d sin(phi); MA = r d cos(phi) / L
        self._rr_dd = lb.insertion ** 2 + lb.origin_x ** 2
        self._rd = lb.insertion * lb.origin_x
        self._dir0 = lb.start_direction
        self._inv_i = 1.0 / lb.inertia
        # friction
        self._wth, self._tc, self._dtb, self._fv, self._cv = (
            lb.w_th, lb.t_c, lb.t_brk - lb.t_c, lb.f, lb.c_v)
        self._stick = (lb.f * lb.w_th + lb.t_c + (lb.t_brk - lb.t_c) * math.exp(
            -lb.c_v * lb.w_th)) / lb.w_th
        # passive: a b^(x + c) - a b^(c - x) = a (p - b^(2c)/p), p = b^(x + c), x in deg
        self._pa, self._lnb = lb.passive_a, math.log(lb.passive_b)
        self._b2c = lb.passive_b ** (2.0 * lb.passive_c)
        self._pc, self._poff = lb.passive_c, lb.passive_offset
        # actuator
        self._f0 = m.f0 if self.muscle else params.force_generator.f0
        self._l0, self._w = m.l0, m.width
        self._ar, self._bl0 = m.a_rel, m.b_rel * m.l0
        self._e, self._cel0, self._vml0 = m.ecc_plateau, m.c_e * m.l0, m.v_max * m.l0
        self._alpha, self._kb = m.see_alpha, m.see_beta / m.see_ref
        self._l_rest = m.rest_ce * m.l0
        # SEE extension = L(theta) - L(0) + rest_ce L0 - L_CE (the offset pinned, SPEC B3)
        self._ext0 = self._l_rest - float(actuator_length(0.0, lb))
        self._tol = params.numerics.newton_tol
        self._hold_substeps = params.numerics.hold_substeps
        self._acc = self._make_acc()
        k = m.v_max / m.c_e   # F/F_iso at which lengthening reaches the cap (2.11)
        self._rcap = (1.0 + k * m.ecc_plateau) / (1.0 + k)

    # -- state ---------------------------------------------------------------------------

    def rest_state(self, theta: float = 0.0) -> PlantState:
        """At rest at theta (default the start), activation 0; the muscle's SEE just slack
        at theta (at the start: L_CE = rest_ce L0)."""
        if not self.muscle:
            return PlantState(float(theta), 0.0, 0.0, math.nan, math.nan)
        l_ce = self._l_rest + self._length(theta) - self._length(0.0)
        return PlantState(float(theta), 0.0, 0.0, l_ce, 0.0)

    def output(self, state: PlantState) -> PlantOutput:
        """Actuator force (the SEE's for the muscle) and active torque at ``state``."""
        th = state.theta
        ma = self._rd * math.cos(th - self._dir0) / self._length(th)
        if self.muscle:
            F = self._see(self._length(th) + self._ext0 - state.l_ce)
        else:
            F = state.activation * self._f0
        return PlantOutput(F, F * ma)

    # -- frame steps ---------------------------------------------------------------------

    def step(self, state: PlantState, u: float) -> tuple[PlantState, PlantOutput]:
        """Advance one frame with excitation u (held, clipped to [0, 1])."""
        u = min(max(float(u), 0.0), 1.0)
        n = self.substeps
        h = self.dt / n
        a0 = state.activation
        # exact activation within the frame: a(t) = u + (a0 - u) exp(-k t)
        k = self._c1 * u + self._c2
        eh2, eh = math.exp(-0.5 * k * h), math.exp(-k * h)
        th, om, l_ce = state.theta, state.omega, state.l_ce
        da = a0 - u
        if self.muscle:
            if a0 == 0.0 and u == 0.0 and self._length(th) + self._ext0 - l_ce <= 0.0:
                # inactive and slack: F_iso = 0 so v_CE = 0 and no force; only the limb moves
                # (friction and passive torque), a non-stiff system
                nl = self.params.numerics.fg_substeps
                hl = self.dt / nl
                for _ in range(nl):   # the SEE force is zero while slack: acc's F = 0
                    th, om = self._rk4_muscle(th, om, l_ce, 0.0, hl)
                if self._length(th) + self._ext0 - l_ce <= 0.0:
                    return PlantState(th, om, 0.0, l_ce, 0.0), PlantOutput(0.0, 0.0)
                th, om = state.theta, state.omega   # the SEE went taut: the full model
            v = state.v_ce
            for _ in range(n):
                th, om = self._rk4_muscle(th, om, l_ce, v, h)
                da *= eh
                l_new = self._implicit_ce(th, l_ce, u + da, h, v)
                v = (l_new - l_ce) / h
                l_ce = l_new
            new = PlantState(th, om, u + da, l_ce, v)
            return new, self.output(new)
        for _ in range(n):
            th, om = self._rk4_fg(th, om, u + da, u + da * eh2, u + da * eh, h)
            da *= eh
        new = PlantState(th, om, u + da, math.nan, math.nan)
        return new, self.output(new)

    def hold_step(self, state: PlantState, u: float) -> tuple[PlantState, PlantOutput]:
        """Advance one frame with the limb held where it is (omega = 0): the actuator works
        isometrically (the safe state, and the task's holding phases)."""
        u = min(max(float(u), 0.0), 1.0)
        a = activation_after(state.activation, u, self.dt, self.params.activation)
        a = float(a)
        th = state.theta
        if not self.muscle:
            new = PlantState(th, 0.0, a, math.nan, math.nan)
            return new, self.output(new)
        n = self._hold_substeps
        h = self.dt / n
        k = self._c1 * u + self._c2
        eh = math.exp(-k * h)
        da = state.activation - u
        l_ce, v = state.l_ce, state.v_ce
        for _ in range(n):
            da *= eh
            l_new = self._implicit_ce(th, l_ce, u + da, h, v)
            v = (l_new - l_ce) / h
            l_ce = l_new
        new = PlantState(th, 0.0, u + da, l_ce, v)
        return new, self.output(new)

    # -- inner loop (floats) -------------------------------------------------------------

    def _length(self, th: float) -> float:
        return math.sqrt(self._rr_dd - 2.0 * self._rd * math.sin(th - self._dir0))

    def _see(self, ext: float) -> float:
        return self._alpha * math.expm1(self._kb * ext) if ext > 0.0 else 0.0

    def _make_acc(self):
        """Limb acceleration (rad/s^2) as a closure over local constants: the inner loop.

        ``acc(th, om, x)``: x is the CE length (muscle) or the active force F (N, force
        generator, with ``muscle=False``)."""
        dir0, rrdd, rd, rd2 = self._dir0, self._rr_dd, self._rd, 2.0 * self._rd
        ext0, alpha, kb = self._ext0, self._alpha, self._kb
        lnbdeg = self._lnb * 180.0 / math.pi
        pk = self._lnb * (self._pc - math.degrees(self._poff))
        pa, b2c = self._pa, self._b2c
        wth, stick, tc, dtb, cv, fv = (self._wth, self._stick, self._tc, self._dtb, self._cv,
                                       self._fv)
        inv_i = self._inv_i
        sin, cos, sqrt, exp = math.sin, math.cos, math.sqrt, math.exp
        muscle = self.muscle

        def acc(th, om, x):
            s = th - dir0
            L = sqrt(rrdd - rd2 * sin(s))
            if muscle:
                ext = L + ext0 - x
                F = alpha * (exp(kb * ext) - 1.0) if ext > 0.0 else 0.0
            else:
                F = x
            p = exp(lnbdeg * th + pk)
            aw = om if om >= 0.0 else -om
            if aw < wth:
                tf = -om * stick
            else:
                t = tc + dtb * exp(-cv * aw)
                tf = (-t if om > 0.0 else t) - fv * om
            return (F * rd * cos(s) / L + pa * (p - b2c / p) + tf) * inv_i
        return acc

    def _rk4_muscle(self, th, om, l_ce, v, h):
        # the limb, with the CE length extrapolated over the substep at its last velocity v
        acc = self._acc
        k1v = acc(th, om, l_ce)
        o2 = om + 0.5 * h * k1v
        l_mid = l_ce + 0.5 * h * v
        k2v = acc(th + 0.5 * h * om, o2, l_mid)
        o3 = om + 0.5 * h * k2v
        k3v = acc(th + 0.5 * h * o2, o3, l_mid)
        o4 = om + h * k3v
        k4v = acc(th + h * o3, o4, l_ce + h * v)
        return (th + h / 6.0 * (om + 2.0 * o2 + 2.0 * o3 + o4),
                om + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v))

    def _rk4_fg(self, th, om, a0, a_mid, a1, h):
        acc, f0 = self._acc, self._f0
        k1v = acc(th, om, a0 * f0)
        o2 = om + 0.5 * h * k1v
        k2v = acc(th + 0.5 * h * om, o2, a_mid * f0)
        o3 = om + 0.5 * h * k2v
        k3v = acc(th + 0.5 * h * o2, o3, a_mid * f0)
        o4 = om + h * k3v
        k4v = acc(th + h * o3, o4, a1 * f0)
        return (th + h / 6.0 * (om + 2.0 * o2 + 2.0 * o3 + o4),
                om + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v))

    def _implicit_ce(self, th: float, l_ce: float, a: float, h: float, v0: float) -> float:
        """Backward Euler for the CE length x over a substep h at limb angle th.

        Solved as force balance at the new length, G(x) = F_SEE(x) - F_iso(x) f_V(v) = 0
        with v = (x - l_ce)/h: G falls with x (the SEE unloads as the CE lengthens, the CE
        bears more as it lengthens faster), and -v_max <= v <= v_max brackets the root. In
        this form the equation stays well scaled however small F_iso gets (where the
        velocity form, v = v_CE(F, F_iso), turns into a step). The two ends of the bracket
        are the SPEC B3 limits: lengthening capped at v_max once F >= 2.11 F_iso, and
        shortening at v_max while the SEE stays slack. Safeguarded Newton from the last
        substep's velocity v0.
        """
        fa = a * self._f0
        if fa <= 0.0:
            return l_ce                       # v_CE = 0 where F_iso = 0 (SPEC B3)
        big = self._length(th) + self._ext0   # SEE extension = big - x
        alpha, kb, l0, w = self._alpha, self._kb, self._l0, self._w
        ar, b, e, ce = self._ar, self._bl0 / l0, self._e, self._cel0 / l0
        hl0 = h * l0
        lo, hi = l_ce - h * self._vml0, l_ce + h * self._vml0
        y = (hi / l0 - 1.0) / w
        fi_hi = fa * (1.0 - y * y)
        if fi_hi <= 0.0:
            return l_ce
        ext = big - hi
        if ext > 0.0 and alpha * math.expm1(kb * ext) >= self._rcap * fi_hi:
            return hi                         # lengthening at the cap
        if big - lo <= 0.0:
            return lo                         # slack while shortening at v_max
        x = l_ce + h * v0
        if not lo < x < hi:
            x = 0.5 * (lo + hi)
        exp = math.exp
        for _ in range(100):
            ext = big - x
            if ext > 0.0:
                ex = exp(kb * ext)
                F, dF = alpha * (ex - 1.0), alpha * kb * ex   # dF/dext
            else:
                F = dF = 0.0
            y = (x / l0 - 1.0) / w
            fl = 1.0 - y * y
            dfl = -2.0 * y / (w * l0)
            v = (x - l_ce) / hl0              # L0/s
            if v <= 0.0:
                q = b - v
                fv = (1.0 + ar) * b / q - ar
                dfv = (1.0 + ar) * b / (q * q)
            else:
                q = ce + v
                fv = e - (e - 1.0) * ce / q
                dfv = (e - 1.0) * ce / (q * q)
            g = F - fa * fl * fv
            if g > 0.0:
                lo = x
            else:
                hi = x
            dg = -dF - fa * (fl * dfv / hl0 + dfl * fv)
            x_new = x - g / dg if dg < 0.0 else 0.5 * (lo + hi)
            if not lo < x_new < hi:
                x_new = 0.5 * (lo + hi)
            if abs(x_new - x) <= self._tol or hi - lo <= self._tol:
                return x_new
            x = x_new
        return x


__all__ = ['FORCE_GENERATOR', 'MUSCLE', 'Plant', 'PlantOutput', 'PlantState',
           'activation_after', 'activation_rate', 'actuator_length', 'ce_velocity',
           'force_length', 'force_velocity', 'friction_torque', 'limb_direction',
           'moment_arm', 'mt_offset', 'passive_torque', 'see_extension',
           'see_force']
