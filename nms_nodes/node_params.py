"""Parameter specifications of every node (ROS-free), shared by the nodes and the orchestrator.

A node declares exactly these parameters with descriptors (description, range, read-only);
the orchestrator validates a resolved configuration against the same table before it starts
any process, so a bad value never gives a half-run experiment.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

from nms_nodes.errors import ParamError
from nms_nodes.science import params as P
from nms_nodes.science.models import ADMITTANCE, POSITION
from nms_nodes.science.multisine import Multisine

__all__ = ['arm_params', 'controller_params', 'delay_error', 'i1_signal', 'i2_signal',
           'MIN_DELAY_SAMPLES', 'pilot_params', 'roll_params', 'servo_mode', 'Spec', 'SPECS',
           'stick_params', 'validate']


@dataclass(frozen=True)
class Spec:
    """One parameter: type ('double', 'int', 'bool', 'string', 'double[]', 'int[]'), range,
    and its default where it is the node's own (not derived from the experiment, the subject
    or the science layer's parameter classes)."""

    type: str
    doc: str
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] | None = None
    default: object = None


def _sub(key: str, prefix: str = '', doc: str = '') -> tuple[str, Spec]:
    lo, hi, unit = P.SUBJECT_KEYS[key]
    return prefix + key, Spec('double', f'{doc}{key} ({unit}), SPEC A2-A4', lo, hi)


_RATE = ('rate_hz', Spec('double', 'servo/simulation rate (Hz)', 100.0, 2000.0))


def own_defaults(node: str) -> dict:
    """The node's own parameter defaults (the ones the table above holds)."""
    return {k: sp.default for k, sp in SPECS[node].items() if sp.default is not None}
_ARM = ('I_a', 'B_m', 'K_pec', 'B_c', 'K_e', 'K_c')
_STICK = {
    'mass_kg': Spec('double', 'stick mass at the grip (kg), SPEC A1', 0.05, 50.0),
    'spring_N_m': Spec('double', 'stick spring at the grip (N/m)', 0.0, 1e5),
    'damping_Ns_m': Spec('double', 'stick damping at the grip (N s/m)', 0.0, 1e4),
    'lever_m': Spec('double', 'elbow-to-grip lever r (m) [choice 0.35]', 0.05, 1.0),
}


def _multisine(name: str, amp_key: str, amp_unit: str):
    return {
        f'{name}_enabled': Spec('bool', f'{name} multisine on'),
        f'{name}_window_s': Spec('double', 'multisine period (s): integer periods', 1.0, 3600.0),
        f'{name}_k': Spec('int[]', 'periods per window of each sine'),
        f'{name}_phase_rad': Spec('double[]', 'phase of each sine (rad)'),
        f'{name}_{amp_key}': Spec('double[]', f'amplitude of each sine ({amp_unit})'),
    }


SPECS: dict[str, dict[str, Spec]] = {
    'stick_servo': dict([_RATE], **{
        'mode': Spec('string', 'admittance (simulated stick) or position (follow x_cmd)',
                     choices=('admittance', 'position'), default='admittance'),
        **_STICK,
        'position_limit_deg': Spec('double', 'end stops, +- (deg), SPEC A1', 1.0, 22.0),
        'velocity_limit_deg_s': Spec('double', 'rate limit (deg/s)', 1.0, 2000.0),
        'moment_limit_Nm': Spec('double', 'largest pilot moment accepted (Nm)', 0.1, 200.0),
        'acceleration_limit_rad_s2': Spec('double', 'acceleration limit (rad/s^2)', 1.0, 5000.0),
        'moment_rate_limit_Nm_s': Spec('double', 'pilot-moment rate limit (Nm/s)', 1.0, 5e4),
        'servo_bandwidth_hz': Spec('double', 'position-mode loop bandwidth (Hz)', 1.0, 200.0),
        'servo_zeta': Spec('double', 'position-mode loop damping ratio', 0.1, 5.0),
        'watchdog_cycles': Spec('int', 'realtime: cycles without a pilot moment before the '
                                'safe state', 1, 100, default=8),
        'rate_fault_fraction': Spec('double', 'realtime: fraction of late cycles in any 1 s '
                                    'that stops the run (the loop misses its rate)', 0.01,
                                    1.0, default=0.25),
        'lockstep_watchdog_s': Spec('double', 'lockstep: seconds without a pilot moment '
                                    'before the safe state', 0.1, 600.0, default=2.0),
        'tick_spin_us': Spec('double', 'realtime: the pace-maker sleeps until this long '
                             'before each tick and polls the clock for the rest (us; 0: '
                             'sleeps to the tick), so that its wake-up latency does not '
                             'become period jitter', 0.0, 500.0, default=200.0),
        **_multisine('i1', 'amp_N', 'N at the grip'),
    }),
    'arm_plant': dict([_RATE, *(_sub(k) for k in _ARM)], **{
        'm_max': Spec('double', 'maximum muscle moment (Nm), scales q_m', 1.0, 1000.0)}),
    'nms_controller': dict([_RATE, *(_sub(k) for k in ('K_f', 'tau_fL', 'tau_fI', 'K_n',
                                                         'tau_nL', 'tau_nI', 'dt_n')),
                            *(_sub(k, 'im_', 'internal model ') for k in _ARM)], **{
        'im_m_max': Spec('double', 'internal model m_max (Nm)', 1.0, 1000.0),
        **{f'im_{k}': sp for k, sp in _STICK.items()},
        'motor_noise_std': Spec('double', 'white noise added to q_m per sample (std)', 0.0, 1.0),
    }),
    'pilot_display': dict([_RATE, *(_sub(k) for k in ('K_p', 'tau_pL', 'tau_pI', 'dt_p'))], **{
        'remnant': Spec('bool', 'remnant on'),
        'remnant_std': Spec('double', 'remnant std on x_t (rad) [choice]', 0.0, 0.5),
        'remnant_corner': Spec('double', 'remnant low-pass corner (rad/s)', 0.1, 1000.0),
        'K_a': Spec('double', 'roll gain K_a (rad/rad), SPEC A4', 0.01, 100.0),
        'tau_a': Spec('double', 'roll lag tau_a (s), SPEC A4', 0.01, 10.0),
        **_multisine('i2', 'amp_deg', 'deg'),
    }),
    'recorder': {'storage': Spec('string', 'bag storage plugin', choices=('mcap',),
                                 default='mcap')},
}


def validate(node: str, values: dict) -> dict:
    """Check a node's parameters against SPECS; returns them with ints/floats normalised."""
    specs = SPECS[node]
    unknown = set(values) - set(specs)
    if unknown:
        raise ParamError(f'{node}: unknown parameter {sorted(unknown)[0]!r}')
    missing = set(specs) - set(values)
    if missing:
        raise ParamError(f'{node}: missing parameter {sorted(missing)[0]!r}')
    out = {}
    for key, sp in specs.items():
        try:
            out[key] = _check(node, key, sp, values[key])
        except ParamError as exc:
            exc.key = key
            raise
    _cross_checks(node, out)
    return out


def _check(node: str, key: str, sp: Spec, val):
    """One value against its spec; returns it normalised (int/float, lists)."""
    bad = ParamError(f'{node}: {key}={val!r} is not a valid {sp.type} ({sp.doc})')
    if sp.type == 'bool':
        if not isinstance(val, bool):
            raise bad
    elif sp.type == 'string':
        if not isinstance(val, str) or (sp.choices and val not in sp.choices):
            raise ParamError(f'{node}: {key}={val!r} must be one of '
                             f'{", ".join(sp.choices or ())}')
    elif sp.type in ('double', 'int'):
        if isinstance(val, bool) or not isinstance(val, (int, float)) \
                or not math.isfinite(val):
            raise bad
        if (sp.lo is not None and val < sp.lo) or (sp.hi is not None and val > sp.hi):
            raise ParamError(f'{node}: {key}={val!r} is out of range [{sp.lo}, {sp.hi}]')
        val = float(val) if sp.type == 'double' else int(val)
    else:
        if not isinstance(val, (list, tuple)) or any(
                isinstance(x, bool) or not isinstance(x, (int, float)) for x in val):
            raise bad
        val = [int(x) for x in val] if sp.type == 'int[]' else [float(x) for x in val]
    return val


def _cross_checks(node: str, v: dict) -> None:
    if v.get('mode') == 'position':
        # a value validation accepts must run: position mode needs the commanded trajectory
        # of the stick-perturbation experiment, which the roll-tracking graph does not have
        err = ParamError(f'{node}: mode=position needs the stick-perturbation experiment '
                         f'(SPEC A5), which is not available yet; roll tracking runs the '
                         f'stick in admittance mode')
        err.key = 'mode'
        raise err
    for name in ('i1', 'i2'):
        if f'{name}_k' in v:
            amp = [k for k in v if k.startswith(f'{name}_amp')][0]
            n = {len(v[f'{name}_k']), len(v[f'{name}_phase_rad']), len(v[amp])}
            if len(n) != 1:
                raise ParamError(f'{node}: {name}_k, {name}_phase_rad and {amp} must have '
                                 f'the same length')
            if any(k <= 0 for k in v[f'{name}_k']):
                raise ParamError(f'{node}: {name}_k must be positive integers')
    for key in MIN_DELAY_SAMPLES:
        why = delay_error(key, v[key], v['rate_hz']) if key in v else None
        if why:
            raise ParamError(f'{node}: {why}')
    for lead, lag in (('tau_fL', 'tau_fI'), ('tau_nL', 'tau_nI')):
        if lag in v and v[lag] == 0.0 and v[lead] != 0.0:
            raise ParamError(f'{node}: {lead}={v[lead]} needs {lag} > 0')


#: Shortest delays the graph can run, in samples: the controller's step k reads x_l at
#: (k + 1) h - dt_n, so below two samples it would wait for the arm's step k, which waits
#: for it.
MIN_DELAY_SAMPLES = {'dt_p': 1, 'dt_n': 2}


def delay_error(key: str, value: float, rate_hz: float) -> str | None:
    """Why delay ``key`` = ``value`` (s) cannot run at ``rate_hz``, or None."""
    samples = MIN_DELAY_SAMPLES[key]
    if value < samples / rate_hz:
        return (f'{key}={value:g} is shorter than {samples} sample{"s" * (samples > 1)} '
                f'({samples}/{rate_hz:g} s)')
    return None


# --------------------------------------------------------------- parameters -> models
def stick_params(v: dict, prefix: str = '') -> P.StickParams:
    g = {k: v[prefix + k] for k in _STICK}
    kw = {}
    if not prefix:
        kw = dict(position_limit=math.radians(v['position_limit_deg']),
                  velocity_limit=math.radians(v['velocity_limit_deg_s']),
                  moment_limit=v['moment_limit_Nm'],
                  acceleration_limit=v['acceleration_limit_rad_s2'],
                  moment_rate_limit=v['moment_rate_limit_Nm_s'],
                  servo_bandwidth=2 * math.pi * v['servo_bandwidth_hz'],
                  servo_zeta=v['servo_zeta'])
    return P.StickParams(mass=g['mass_kg'], spring=g['spring_N_m'],
                         damping=g['damping_Ns_m'], lever=g['lever_m'], **kw)


def servo_mode(v: dict) -> int:
    return ADMITTANCE if v['mode'] == 'admittance' else POSITION


def arm_params(v: dict, prefix: str = '') -> P.ArmParams:
    return P.ArmParams(**{k: v[prefix + k] for k in _ARM}, m_max=v[prefix + 'm_max'])


def controller_params(v: dict) -> P.ControllerParams:
    return P.ControllerParams(**{k: v[k] for k in ('K_f', 'tau_fL', 'tau_fI', 'K_n',
                                                    'tau_nL', 'tau_nI', 'dt_n')})


def pilot_params(v: dict) -> P.PilotParams:
    return P.PilotParams(K_p=v['K_p'], dt_p=v['dt_p'], tau_pL=v['tau_pL'],
                         tau_pI=v['tau_pI'], remnant=v['remnant'],
                         remnant_std=v['remnant_std'], remnant_corner=v['remnant_corner'])


def roll_params(v: dict) -> P.RollParams:
    return P.RollParams(K_a=v['K_a'], tau_a=v['tau_a'])


def i1_signal(v: dict) -> Multisine | None:
    if not v['i1_enabled']:
        return None
    lever = v['lever_m']
    return Multisine(np.array(v['i1_k']), np.array(v['i1_amp_N']) * lever,
                     np.array(v['i1_phase_rad']), v['i1_window_s'])


def i2_signal(v: dict) -> Multisine | None:
    if not v['i2_enabled']:
        return None
    return Multisine(np.array(v['i2_k']), np.radians(v['i2_amp_deg']),
                     np.array(v['i2_phase_rad']), v['i2_window_s'])
