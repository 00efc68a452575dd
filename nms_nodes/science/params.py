"""Parameters of Study A (SPEC A1-A4) as frozen dataclasses, with their valid ranges.

SI units throughout (rad, Nm, kg m^2, s). Tables are transcribed from SPEC; values marked
[choice] in SPEC are documented defaults that stay configurable.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
import math

__all__ = ['ArmParams', 'check_subject_values', 'ControllerParams', 'HARDWARE', 'LEVER_M',
           'PilotParams', 'RATE_HZ', 'REMNANT_KEYS', 'RollParams', 'SOFTWARE', 'STICK_NAMES',
           'StickParams', 'STICKS', 'Subject', 'subject_from_values', 'SUBJECT_KEYS',
           'UNSTABLE_COLUMNS', 'UNLIKE', 'UNLIKE_HW']

#: Servo and simulation rate (SPEC A1).
RATE_HZ = 500.0

#: SPEC A1 stick table, defined at the grip: (mass kg, spring N/m, damping N s/m).
STICKS = {
    1: (1.5, 400.0, 26.1),   # standard
    2: (1.5, 0.0, 26.1),     # no spring
    3: (4.0, 400.0, 26.1),   # high mass
}
STICK_NAMES = {1: 'standard', 2: 'no spring', 3: 'high mass'}

#: [choice] lever elbow -> grip (SPEC A1): adult forearm plus half a hand.
LEVER_M = 0.35


@dataclass(frozen=True)
class StickParams:
    """Side stick on the servo (SPEC A1), converted to elbow coordinates with ``lever``.

    mass (kg), spring (N/m), damping (N s/m) at the grip; limits in SI.
    """

    mass: float = 1.5
    spring: float = 400.0
    damping: float = 26.1
    lever: float = LEVER_M
    position_limit: float = math.radians(22.0)   # rad, SPEC A1
    velocity_limit: float = math.radians(600.0)  # rad/s [choice]
    moment_limit: float = 60.0                   # Nm on the measured pilot moment [choice]
    acceleration_limit: float = 1000.0           # rad/s^2 [choice]
    moment_rate_limit: float = 5000.0            # Nm/s on the measured pilot moment [choice]
    servo_bandwidth: float = 2 * math.pi * 50.0  # rad/s, position mode (SPEC A1)
    servo_zeta: float = 1.0                      # critically damped position loop

    @property
    def I_s(self) -> float:
        return self.mass * self.lever ** 2

    @property
    def B_s(self) -> float:
        return self.damping * self.lever ** 2

    @property
    def K_s(self) -> float:
        return self.spring * self.lever ** 2

    @classmethod
    def from_table(cls, stick: int, **kw) -> 'StickParams':
        if stick not in STICKS:
            raise ValueError(f'stick must be one of {sorted(STICKS)}, got {stick!r}')
        m, k, b = STICKS[stick]
        return cls(mass=m, spring=k, damping=b, **kw)


@dataclass(frozen=True)
class ArmParams:
    """Arm hardware (SPEC A2): inertia, muscle (linear Hill), skin/tissue coupling."""

    I_a: float
    B_m: float
    K_pec: float
    B_c: float
    K_e: float = 30.0
    K_c: float = 300.0
    m_max: float = 40.0


@dataclass(frozen=True)
class ControllerParams:
    """Neuromuscular controller (SPEC A3): H_f (feedforward) and H_n (neural feedback)."""

    K_f: float
    tau_fL: float
    tau_fI: float
    K_n: float
    tau_nL: float
    tau_nI: float
    dt_n: float


@dataclass(frozen=True)
class PilotParams:
    """McRuer-Jex pilot (SPEC A4) with remnant [choice]."""

    K_p: float
    dt_p: float
    tau_pL: float = 0.0
    tau_pI: float = 0.0
    remnant: bool = True
    remnant_std: float = 0.025      # rad, std of the remnant added to x_t [choice, README]
    remnant_corner: float = 10.0    # rad/s, first-order low-pass corner (SPEC A4)
    motor_noise_std: float = 0.0    # std of white noise added to q_m (per 500 Hz sample)

    @property
    def motor_noise(self) -> float:
        """Motor noise in effect: like the remnant, only when the remnant is on."""
        return self.motor_noise_std if self.remnant else 0.0


@dataclass(frozen=True)
class RollParams:
    """Controlled system H_c = K_a / (s (1 + tau_a s)) (SPEC A4)."""

    K_a: float = 2.0
    tau_a: float = 0.5


@dataclass(frozen=True)
class Subject:
    """A model subject: arm hardware, controller and pilot parameters."""

    name: str
    arm: ArmParams
    controller: ControllerParams
    pilot: PilotParams


#: Subject-file keys (SPEC names), with (min, max) and unit. Ranges are physical plausibility
#: and numerical validity (a delay must be at least one sample), not the SPEC spread.
SUBJECT_KEYS = {
    'I_a': (1e-3, 1.0, 'kg m^2'),
    'B_m': (1e-3, 50.0, 'Nm s/rad'),
    'K_pec': (0.0, 500.0, 'Nm/rad'),
    'B_c': (0.0, 500.0, 'Nm s/rad'),
    'K_e': (1e-3, 1e4, 'Nm/rad'),
    'K_c': (1e-3, 1e5, 'Nm/rad'),
    'K_p': (0.0, 50.0, 'rad/rad'),
    'tau_pL': (0.0, 5.0, 's'),
    'tau_pI': (0.0, 5.0, 's'),
    'dt_p': (1.0 / RATE_HZ, 1.0, 's'),
    'K_n': (0.0, 100.0, '1/rad'),
    'tau_nL': (0.0, 5.0, 's'),
    'tau_nI': (0.0, 5.0, 's'),
    'dt_n': (1.0 / RATE_HZ, 0.5, 's'),
    'K_f': (0.0, 100.0, '1/rad'),
    'tau_fL': (0.0, 5.0, 's'),
    'tau_fI': (0.0, 5.0, 's'),
}
REMNANT_KEYS = {
    'remnant': (None, None, 'bool'),
    'remnant_std': (0.0, 0.5, 'rad'),
    'remnant_corner': (0.1, 1000.0, 'rad/s'),
    'motor_noise_std': (0.0, 1.0, '1'),
}


def check_subject_values(values: dict) -> None:
    """Cross-key checks on a complete subject mapping; raises ValueError naming the key."""
    for lead, lag in (('tau_fL', 'tau_fI'), ('tau_nL', 'tau_nI')):
        if values[lag] == 0.0 and values[lead] != 0.0:
            raise ValueError(f'{lead}={values[lead]} needs {lag} > 0 (improper lead-lag)')


def subject_from_values(name: str, v: dict) -> Subject:
    """Build a Subject from a validated flat mapping of SUBJECT_KEYS (+ REMNANT_KEYS)."""
    check_subject_values(v)
    arm = ArmParams(**{f.name: v[f.name] for f in fields(ArmParams) if f.name in v})
    ctrl = ControllerParams(**{f.name: v[f.name] for f in fields(ControllerParams)})
    pil = PilotParams(**{f.name: v[f.name] for f in fields(PilotParams) if f.name in v})
    return Subject(name, arm, ctrl, pil)


#: SPEC A2 hardware table (means over accepted runs).
HARDWARE = {
    1: dict(B_m=0.273, K_pec=4.45, B_c=8.17, I_a=0.0539, K_e=30.0, K_c=300.0),
    2: dict(B_m=0.320, K_pec=7.57, B_c=10.54, I_a=0.0656, K_e=30.0, K_c=3000.0),
    3: dict(B_m=0.538, K_pec=9.14, B_c=7.01, I_a=0.0417, K_e=30.0, K_c=300.0),
    4: dict(B_m=0.292, K_pec=8.67, B_c=13.56, I_a=0.0906, K_e=30.0, K_c=300.0),
}

_SW_KEYS = ('K_p', 'dt_p', 'K_n', 'tau_nL', 'tau_nI', 'dt_n', 'K_f', 'tau_fL', 'tau_fI')
_SW_TABLE = {  # SPEC A4 software table, columns (subject, stick)
    (2, 1): (0.256, 0.247, 1.200, 0.2, 0.491, 0.02, 1.546, 0.1, 0.3),
    (2, 2): (0.707, 0.309, 1.287, 0.1, 0.273, 0.02, 3.309, 0.1, 0.5),
    (2, 3): (0.437, 0.285, 1.591, 0.1, 0.119, 0.02, 6.521, 0.0, 0.3),
    (3, 1): (0.520, 0.270, 3.187, 0.07, 0.427, 0.02, 2.952, 0.0, 0.4),
    (3, 2): (0.274, 0.259, 1.345, 0.1, 0.477, 0.02, 3.199, 0.0, 0.3),
    (3, 3): (0.489, 0.213, 1.259, 0.1, 0.104, 0.02, 1.566, 0.1, 0.3),
    (4, 1): (0.946, 0.212, 1.425, 0.1, 0.138, 0.02, 2.969, 0.1, 0.5),
    (4, 2): (0.769, 0.267, 5.443, 0.1, 0.312, 0.02, 7.846, 0.1, 0.5),
    (4, 3): (0.689, 0.247, 1.704, 0.08, 0.056, 0.02, 6.612, 0.08, 0.5),
}
SOFTWARE = {key: dict(zip(_SW_KEYS, vals), tau_pL=0.0, tau_pI=0.0)
            for key, vals in _SW_TABLE.items()}
#: SPEC A4: these two columns give an unstable closed loop (kept as stability-check cases).
UNSTABLE_COLUMNS = ((2, 3), (3, 2))

#: Two subjects unlike SPEC A4's (every default free parameter outside the table's range),
#: on the arm UNLIKE_HW: what an identification must find from starts that are no
#: subject's (tests and benches).
UNLIKE_HW = dict(I_a=0.07, B_m=0.4, K_pec=6.0, B_c=9.0, K_e=30.0, K_c=300.0)
UNLIKE = {
    'high gains': dict(K_p=1.3, dt_p=0.18, K_n=7.0, tau_nL=0.1, tau_nI=0.6, dt_n=0.02,
                       K_f=1.2, tau_fL=0.1, tau_fI=0.4, tau_pL=0.0, tau_pI=0.0),
    'low gains': dict(K_p=0.15, dt_p=0.34, K_n=0.8, tau_nL=0.1, tau_nI=0.04, dt_n=0.02,
                      K_f=9.0, tau_fL=0.1, tau_fI=0.4, tau_pL=0.0, tau_pI=0.0),
}
