"""Parameters of Study B (SPEC B1-B4) as frozen dataclasses.

SI units throughout (m, rad, N, Nm, kg m^2, s). Values are SPEC B1-B4's; those SPEC marks
[choice], and the ones it leaves open (marked [choice] here), are documented defaults that
stay parameters. Degrees appear only in the defaults, converted once with ``math.radians``.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

__all__ = ['ActivationParams', 'ACTUATORS', 'ExcitationParams', 'FORCE_GENERATOR',
           'ForceGeneratorParams', 'LimbParams', 'MUSCLE', 'MuscleParams', 'Numerics',
           'other_actuator', 'PlantParams', 'ProtocolParams', 'RATE_HZ', 'SEE_OVER_L0',
           'SEE_OVER_SLACK', 'TaskParams']

#: Display refresh = simulation rate = EMG sampling rate (SPEC B2, B4), Hz.
RATE_HZ = 75.0

#: Actuator kinds (SPEC B3).
MUSCLE = 'muscle'
FORCE_GENERATOR = 'force_generator'
ACTUATORS = (MUSCLE, FORCE_GENERATOR)

#: SEE extension readings (SPEC B3): over the optimal CE length, or over the slack length.
SEE_OVER_L0 = 'l0'
SEE_OVER_SLACK = 'slack'


def other_actuator(kind: str) -> str:
    """The actuator a dynamics-switch trial swaps to (SPEC B4)."""
    if kind not in ACTUATORS:
        raise ValueError(f'actuator must be one of {ACTUATORS}, got {kind!r}')
    return FORCE_GENERATOR if kind == MUSCLE else MUSCLE


@dataclass(frozen=True)
class LimbParams:
    """Virtual limb on a hinge (SPEC B1): geometry, friction, passive range-of-motion torque.

    Angles: theta = 0 at the start, positive clockwise (rad).

    Attributes
    ----------
    length : limb length (m), drawn on the display.
    inertia : about the hinge (kg m^2).
    origin_x : actuator origin, fixed this far right of the axis (m).
    insertion : insertion along the limb from the axis (m).
    start_direction : [choice, SPEC B1] direction of the limb at theta = 0, counter-clockwise
        from vertical-up (rad); theta = 90 deg + start_direction is the right horizontal.
    passive_offset : [choice, SPEC B1] theta' = theta - passive_offset is the angle the
        passive torque is a function of (rad; default: theta' from vertical-up).
    w_th : friction's linear stick band half-width (rad/s).
    t_brk, t_c : breakaway and Coulomb friction torques (Nm).
    f : viscous friction (Nm s/rad); SPEC prints 1.5, notes about 10 reproduces the speeds.
    c_v : Stribeck decay coefficient (s/rad).
    passive_a, passive_b, passive_c : T_P = a b^(theta'+c) - a b^(-theta'+c), theta' in deg.
    """

    length: float = 0.435
    inertia: float = 0.5
    origin_x: float = 0.423
    insertion: float = 0.04
    start_direction: float = math.radians(30.0)
    passive_offset: float = math.radians(30.0)
    w_th: float = 0.005
    t_brk: float = 0.5824
    t_c: float = 0.4659
    f: float = 1.5
    c_v: float = 10.0
    passive_a: float = 1e-15
    passive_b: float = 0.65
    passive_c: float = -10.6

    def __post_init__(self):
        for name in ('length', 'inertia', 'origin_x', 'insertion', 'w_th', 'c_v',
                     'passive_b'):
            if not getattr(self, name) > 0.0:
                raise ValueError(f'LimbParams.{name} must be > 0, got {getattr(self, name)}')
        for name in ('t_brk', 't_c', 'f', 'passive_a'):
            if getattr(self, name) < 0.0:
                raise ValueError(f'LimbParams.{name} must be >= 0, got {getattr(self, name)}')


@dataclass(frozen=True)
class ActivationParams:
    """Excitation -> activation (SPEC B3): da/dt = (u - a)(c1 u + c2).

    [choice, SPEC B3] c2 = 1/tau_deact, c1 = 1/tau_act - c2: the rate is 1/tau_act at full
    excitation and 1/tau_deact at none.
    """

    tau_act: float = 0.010
    tau_deact: float = 0.050

    def __post_init__(self):
        if not 0.0 < self.tau_act <= self.tau_deact:
            raise ValueError(f'need 0 < tau_act <= tau_deact, got {self.tau_act}, '
                             f'{self.tau_deact}')

    @property
    def c2(self) -> float:
        return 1.0 / self.tau_deact

    @property
    def c1(self) -> float:
        return 1.0 / self.tau_act - self.c2


@dataclass(frozen=True)
class ForceGeneratorParams:
    """Linear force generator F = a F0 (SPEC B3); F0 in N."""

    f0: float = 1400.0


@dataclass(frozen=True)
class MuscleParams:
    """Two-component Hill muscle (SPEC B3): CE (force-length, force-velocity) and SEE.

    Attributes
    ----------
    f0 : maximal isometric force (N).
    l0 : optimal CE length (m).
    width : force-length width W: f_L = max(0, 1 - ((L_CE/L0 - 1)/W)^2) [choice form].
    a_rel : Hill's a/P0 (a' in SPEC).
    b_rel : Hill's b/L0 (1/s).
    ecc_plateau : eccentric plateau e (x isometric force).
    see_alpha : SEE F = alpha (exp(beta eps) - 1), alpha in N.
    see_beta : SEE beta (1).
    see_slack : SEE slack length L_S (m). [choice] SPEC prints "0.285 cm"; read as 0.285 m
        (a misprinted unit). With the default extension reading L_S cancels out of the
        dynamics (the muscle-tendon offset is pinned by rest_ce); it matters only for the
        ``slack`` reading.
    see_reading : [choice, SPEC B3] 'l0': eps = (L_SEE - L_S)/L0 (default);
        'slack': eps = (L_SEE - L_S)/L_S.
    rest_ce : CE length over L0 with the limb at rest at the start, the muscle inactive and
        the SEE just slack (SPEC B3: 1.27); pins the muscle-tendon length offset.
    """

    f0: float = 1400.0
    l0: float = 0.058
    width: float = 0.8
    a_rel: float = 0.29
    b_rel: float = 3.51
    ecc_plateau: float = 2.48
    see_alpha: float = 409.0
    see_beta: float = 12.0
    see_slack: float = 0.285
    see_reading: str = SEE_OVER_L0
    rest_ce: float = 1.27

    def __post_init__(self):
        if self.see_reading not in (SEE_OVER_L0, SEE_OVER_SLACK):
            raise ValueError(f'see_reading must be {SEE_OVER_L0!r} or {SEE_OVER_SLACK!r}, '
                             f'got {self.see_reading!r}')
        if not self.ecc_plateau > 1.0:
            raise ValueError(f'ecc_plateau must be > 1, got {self.ecc_plateau}')
        for name in ('f0', 'l0', 'width', 'a_rel', 'b_rel', 'see_alpha', 'see_beta',
                     'see_slack', 'rest_ce'):
            if not getattr(self, name) > 0.0:
                raise ValueError(f'MuscleParams.{name} must be > 0, got {getattr(self, name)}')

    @property
    def v_max(self) -> float:
        """Largest CE speed b/a' in L0/s (SPEC B3: 12.1), shortening and lengthening cap."""
        return self.b_rel / self.a_rel

    @property
    def c_e(self) -> float:
        """Eccentric constant (e - 1) b/(1 + a') in L0/s: slope-continuous at v = 0."""
        return (self.ecc_plateau - 1.0) * self.b_rel / (1.0 + self.a_rel)

    @property
    def see_ref(self) -> float:
        """Length the SEE extension is measured over (m)."""
        return self.l0 if self.see_reading == SEE_OVER_L0 else self.see_slack


@dataclass(frozen=True)
class Numerics:
    """Internal integration of the plant per 1/75 s frame (SPEC B3 Numerics) [choice values].

    The muscle: per substep, the limb by RK4 with the CE length held, then the CE length by
    an implicit (backward Euler) update at the new limb angle, which stays stable however
    stiff the CE/SEE pair gets at low activation. The force generator: RK4. Activation is
    exact within a frame (the excitation is held over the frame, so da/dt is linear in a).

    muscle_substeps : per frame (SPEC: at least 30 with an implicit CE update).
    fg_substeps : per frame (SPEC: 2 or more).
    hold_substeps : per frame for the CE while the limb is held (isometric; the limb does
        not move, so only the recorded force depends on it).
    newton_tol : CE length tolerance of the implicit update (m).
    """

    muscle_substeps: int = 30
    fg_substeps: int = 4
    hold_substeps: int = 4
    newton_tol: float = 1e-12

    def __post_init__(self):
        if self.muscle_substeps < 1 or self.fg_substeps < 1 or self.hold_substeps < 1:
            raise ValueError('substeps must be >= 1')


@dataclass(frozen=True)
class PlantParams:
    """One virtual limb with its actuator: what a plant node or the simulation needs."""

    actuator: str = MUSCLE
    limb: LimbParams = LimbParams()
    activation: ActivationParams = ActivationParams()
    muscle: MuscleParams = MuscleParams()
    force_generator: ForceGeneratorParams = ForceGeneratorParams()
    numerics: Numerics = Numerics()
    rate_hz: float = RATE_HZ

    def __post_init__(self):
        if self.actuator not in ACTUATORS:
            raise ValueError(f'actuator must be one of {ACTUATORS}, got {self.actuator!r}')
        if not self.rate_hz > 0.0:
            raise ValueError(f'rate_hz must be > 0, got {self.rate_hz}')


@dataclass(frozen=True)
class ExcitationParams:
    """EMG envelope and calibration (SPEC B2).

    The lab's analog envelope filter ahead of a 75 Hz ADC is modelled digitally: the raw EMG
    is synthesised at ``raw_rate_hz`` [choice: 1500 Hz = 20 x 75 Hz, above the surface EMG
    band], rectified, low-passed (5th-order Butterworth, 4 Hz) at that rate, and the envelope
    is sampled at every 75 Hz frame instant.

    Calibration (SPEC B2): two 2 s rest trials (FEMG_REST = mean), three 3 s MVCs with 30 s
    rests (FEMG_MVC = max); FEMG_THRESH = 1.35 FEMG_REST. [choice] Before the first trial
    ``settle_s`` of rest lets the filter settle; ``gap_s`` of rest separates the two rest
    trials and the rest trials from the first MVC; an MVC ramps up over ``mvc_ramp_s``.
    """

    order: int = 5
    cutoff_hz: float = 4.0
    raw_rate_hz: float = 1500.0
    adc_rate_hz: float = RATE_HZ
    thresh_factor: float = 1.35
    rest_trials: int = 2
    rest_s: float = 2.0
    mvc_trials: int = 3
    mvc_s: float = 3.0
    mvc_rest_s: float = 30.0
    settle_s: float = 3.0
    gap_s: float = 5.0
    mvc_ramp_s: float = 0.5

    def __post_init__(self):
        ratio = self.raw_rate_hz / self.adc_rate_hz
        if not (ratio >= 1.0 and abs(ratio - round(ratio)) < 1e-9):
            raise ValueError(f'raw_rate_hz ({self.raw_rate_hz}) must be a whole multiple of '
                             f'adc_rate_hz ({self.adc_rate_hz})')
        if not self.thresh_factor >= 1.0:
            raise ValueError(f'thresh_factor must be >= 1, got {self.thresh_factor}')

    @property
    def decimation(self) -> int:
        """Raw samples per ADC sample."""
        return int(round(self.raw_rate_hz / self.adc_rate_hz))


@dataclass(frozen=True)
class TaskParams:
    """Trial logic (SPEC B4).

    Attributes
    ----------
    start_radius : [choice, SPEC B4] the limb has left the start circle when |theta| exceeds
        this (rad).
    target_tol : success and green target within this of the target centre (rad).
    stop_speed, stop_window : stopped when |omega| < stop_speed for stop_window; the stop
        time is the start of that window [choice, SPEC B4].
    ready_s : [choice] limb held at the start (at rest, muscle inactive) before it is freed.
    feedback_s : [choice] limb held where it stopped while the result is shown.
    leave_timeout_s, stop_timeout_s : [choice] a trial whose limb does not leave the start
        circle, or does not stop after leaving it, within these is voided.
    void_s : [choice] limb held while a voided trial's reason is shown.
    repeat_voided : [choice] a voided trial is run again, so the protocol's totals hold.
    """

    start_radius: float = math.radians(4.0)
    target_tol: float = math.radians(4.0)
    stop_speed: float = math.radians(4.0)
    stop_window: float = 0.3
    ready_s: float = 1.0
    feedback_s: float = 1.5
    leave_timeout_s: float = 10.0
    stop_timeout_s: float = 10.0
    void_s: float = 2.0
    repeat_voided: bool = True


@dataclass(frozen=True)
class ProtocolParams:
    """Study B protocol (SPEC B4): 4 blocks x 69 trials; angles in rad.

    [choice] The probes are trials 10, 20, ..., 60 of each block, near first, alternating
    (so 3 near and 3 far per block); the switch trials are 25, 45, 65 (1-based).
    """

    blocks: int = 4
    trials_per_block: int = 69
    standard: float = math.radians(60.0)
    near: float = math.radians(45.0)
    far: float = math.radians(75.0)
    probe_every: int = 10
    switch_trials: tuple = (25, 45, 65)
    near_first: bool = True
