"""Parameter specifications of every node (ROS-free), shared by the nodes and the orchestrator.

A node declares exactly these parameters with descriptors (description, range, read-only);
the orchestrator validates a resolved configuration against the same table before it starts
any process, so a bad value never gives a half-run experiment.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
import re

import numpy as np

from nms_nodes.errors import ParamError
from nms_nodes.science import emg
from nms_nodes.science import params as P
from nms_nodes.science import perturbation as pt
from nms_nodes.science.emg import CHANNELS as EMG_CHANNELS
from nms_nodes.science.models import ADMITTANCE, POSITION
from nms_nodes.science.multisine import Multisine

__all__ = ['absent_nodes', 'arm_params', 'controller_params', 'delay_error', 'emg_source_args',
           'emg_subject',
           'EXPERIMENTS', 'graph_of', 'limb_setup', 'limb_subject',
           'hold_subject', 'i1_signal', 'i2_signal',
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


_RATE = ('rate_hz', Spec('double', 'servo/simulation (frame) rate (Hz)', 50.0, 2000.0))
#: Which experiment's graph the node joins (its topics and its core).
EXPERIMENTS = ('roll_tracking', 'hardware_perturbation', 'virtual_limb')
_EXP = ('experiment', Spec('string', 'the experiment whose graph the node joins (its topics '
                           'and its core)', choices=EXPERIMENTS, default='roll_tracking'))
#: Nodes of the graph that do not run: a person takes their role.
_ABSENT = ('absent_nodes', Spec('string', 'nodes of the graph not started, comma-separated (a '
                                'person takes their role): their topics are not waited for',
                                default=''))

#: A person takes a role in the graph (``nms_msgs_py.GraphSpec.for_person``).
_PERSON = ('person', Spec('bool', 'a person takes part: the graph without the nodes they '
                          'replace, with the joystick where the experiment has one',
                          default=False))
#: The subject display node runs (its frame reports are part of the graph).
_DISPLAY = ('display', Spec('bool', 'the display node runs (subject display, experimenter '
                            'view; its frame reports recorded)', default=False))


def graph_of(v: dict):
    """The graph a node with parameters ``v`` joins."""
    from nms_msgs_py import graph_for
    return graph_for(v['experiment'], bool(v.get('person')), bool(v.get('display')))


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


def _limb_subject_specs() -> dict[str, Spec]:
    """The virtual-limb model subject's parameters (SPEC B6; ``limb.subject.SubjectParams``,
    whose docstring says what each is) as ``limb_<field>``."""
    from dataclasses import fields
    from nms_nodes.science.limb.subject import SubjectParams
    out = {}
    for f in fields(SubjectParams):
        default = getattr(SubjectParams(), f.name)
        if isinstance(default, bool):
            out[f'limb_{f.name}'] = Spec('bool', f'virtual limb: model subject {f.name} (SPEC '
                                         'B6)', default=default)
        elif isinstance(default, str):
            from nms_nodes.science.limb.internal import INTERNAL_MODELS
            out[f'limb_{f.name}'] = Spec('string', f'virtual limb: model subject {f.name} '
                                         '(SPEC B6, issue 24)', choices=INTERNAL_MODELS,
                                         default=default)
        else:
            out[f'limb_{f.name}'] = Spec('double', f'virtual limb: model subject {f.name} '
                                         '(SPEC B6)', -1e3, 1e3, default=float(default))
    return out


_LIMB = {
    'group': Spec('string', 'virtual limb: the actuator the group practises with (SPEC B4)',
                  choices=('muscle', 'force_generator'), default='muscle'),
    'n_trials': Spec('int', 'virtual limb: scheduled trials to run (0: all 276)', 0, 100000,
                     default=0),
    'max_voided': Spec('int', 'virtual limb: voided trials (each repeated) after which the '
                       'session ends', 0, 10000, default=50),
    **{f'calib_{k}': Spec('double', f'virtual limb: EMG calibration {k} (s), SPEC B2 '
                          '[choice]', 0.0, 600.0, default=d)
       for k, d in (('settle_s', 3.0), ('rest_s', 2.0), ('gap_s', 5.0), ('mvc_s', 3.0),
                    ('mvc_rest_s', 30.0))},
    'leave_timeout_s': Spec('double', 'virtual limb: void a trial not left within (s)', 0.1,
                            600.0, default=10.0),
    'stop_timeout_s': Spec('double', 'virtual limb: void a trial not stopped within (s)', 0.1,
                           600.0, default=10.0),
}

SPECS: dict[str, dict[str, Spec]] = {
    'stick_servo': dict([_EXP, _ABSENT, _PERSON, _DISPLAY, _RATE], **{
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
                                'safe state', 1, 500, default=8),
        'rate_fault_fraction': Spec('double', 'realtime: fraction of late cycles in any 1 s '
                                    'that stops the run (the loop misses its rate)', 0.01,
                                    1.0, default=0.25),
        'lockstep_watchdog_s': Spec('double', 'lockstep: seconds without a pilot moment '
                                    'before the safe state', 0.1, 600.0, default=2.0),
        'tick_spin_us': Spec('double', 'realtime: the pace-maker sleeps until this long '
                             'before each tick and polls the clock for the rest (us; 0: '
                             'sleeps to the tick), so that its wake-up latency does not '
                             'become period jitter; at most a tenth of the period (50 us '
                             'at 2 kHz: the polling would take 40 % of a CPU)', 0.0, 500.0,
                             default=200.0),
        **_multisine('i1', 'amp_N', 'N at the grip'),
        'force_sensor_noise_Nm': Spec('double', "stick-perturbation experiment: sd of the "
                                      "force sensor's white noise v on the measured moment "
                                      '(Nm per sample), SPEC A5', 0.0, 10.0, default=0.1),
    }),
    'arm_plant': dict([_EXP, _ABSENT, _PERSON, _DISPLAY, _RATE, *(_sub(k) for k in _ARM)], **{
        'm_max': Spec('double', 'maximum muscle moment (Nm), scales q_m', 1.0, 1000.0)}),
    'nms_controller': dict([_EXP, _ABSENT, _PERSON, _DISPLAY, _RATE,
                            *(_sub(k) for k in ('K_f', 'tau_fL', 'tau_fI', 'K_n', 'tau_nL',
                                                'tau_nI', 'dt_n')),
                            *(_sub(k, 'im_', 'internal model ') for k in _ARM)], **{
        'im_m_max': Spec('double', 'internal model m_max (Nm)', 1.0, 1000.0),
        **{f'im_{k}': sp for k, sp in _STICK.items()},
        'motor_noise_std': Spec('double', 'white noise added to q_m per sample (std)', 0.0, 1.0),
        # the model subject of the stick-perturbation experiment (SPEC A5); it plans the
        # activation for a moment with its internal model (im_*) of its arm
        'K_q': Spec('double', 'stick-perturbation: activation to q_m gain K_q [choice]', 0.05,
                    20.0, default=1.0),
        'tau_q': Spec('double', 'stick-perturbation: activation to q_m lag tau_q (s) '
                      '[choice]', 0.001, 2.0, default=0.05),
        'activation_sd': Spec('double', 'stick-perturbation: sd of the activation '
                              'fluctuation the EMG sees (moment / m_max) [choice]', 0.0, 1.0,
                              default=0.02),
        'qw_sd_Nm': Spec('double', 'stick-perturbation: sd of the coloured moment '
                         'm_max q_w the EMG does not see (Nm), SPEC A5 w', 0.0, 50.0,
                         default=2.0),
        'noise_omega_rad_s': Spec('double', 'stick-perturbation: corner omega_w of the '
                                  'coloured activation noise (rad/s), SPEC A5', 0.1, 1000.0,
                                  default=float(2 * math.pi)),
        'noise_zeta': Spec('double', 'stick-perturbation: damping zeta_w of the coloured '
                           'noise, SPEC A5', 0.05, 5.0, default=0.75),
        **_LIMB, **_limb_subject_specs(),
    }),
    'pilot_display': dict([_EXP, _ABSENT, _PERSON, _DISPLAY, _RATE,
                           *(_sub(k) for k in ('K_p', 'tau_pL', 'tau_pI', 'dt_p'))], **{
        'remnant': Spec('bool', 'remnant on'),
        'remnant_std': Spec('double', 'remnant std on x_t (rad) [choice]', 0.0, 0.5),
        'remnant_corner': Spec('double', 'remnant low-pass corner (rad/s)', 0.1, 1000.0),
        'K_a': Spec('double', 'roll gain K_a (rad/rad), SPEC A4', 0.01, 100.0),
        'tau_a': Spec('double', 'roll lag tau_a (s), SPEC A4', 0.01, 10.0),
        **_multisine('i2', 'amp_deg', 'deg'),
    }),
    'emg_acquisition': dict([_EXP, _ABSENT, _PERSON, _DISPLAY, _RATE], **{
        'raw_rate_hz': Spec('double', 'raw EMG rate (Hz): an integer multiple of rate_hz',
                            1000.0, 2000.0, default=1000.0),
        'channels': Spec('string[]', 'EMG channel names in slot order (at most 7; the '
                         'error bar uses the rotators among them)', default=list(EMG_CHANNELS)),
        'source': Spec('string', 'model: synthesised from the model subject; lsl: a Lab '
                       'Streaming Layer inlet (an amplifier); bag: replay of a recorded run',
                       choices=('model', 'lsl', 'bag'), default='model'),
        'cardiac': Spec('bool', 'model: heartbeat cross-feed from a cardiac signal',
                        default=True),
        'emg_gain_V': Spec('double[]', 'model: raw EMG sd at full excitation per channel (V)',
                           default=list(pt.EMG_GAIN_V)),
        'emg_drive': Spec('double[]', 'model: drive of each channel by the activation (+1 '
                          'medial, -1 lateral, 0 co-contraction only)',
                          default=list(pt.EMG_DRIVE)),
        'crossfeed': Spec('double[]', 'model: cardiac cross-feed gain per channel',
                          default=list(pt.CROSSFEED)),
        'cocontraction': Spec('double', 'model: co-contraction excitation', 0.0, 1.0,
                              default=pt.COCONTRACTION),
        'baseline_V': Spec('double', 'model: raw EMG sd at rest (V)', 0.0, 1e-3,
                           default=emg.BASELINE_V),
        'lsl_name': Spec('string', 'lsl: stream name to resolve ("" : by type)', default=''),
        'lsl_type': Spec('string', 'lsl: stream type to resolve', default='EMG'),
        'lsl_resolve_s': Spec('double', 'lsl: how long to look for the stream (s)', 0.1,
                              60.0, default=5.0),
        'lsl_timeout_s': Spec('double', 'lsl: a stream silent this long has dropped out (s)',
                              0.01, 10.0, default=0.5),
        'lsl_cardiac_channel': Spec('int', 'lsl: index of the cardiac channel in the stream '
                                    '(-1: none)', -1, 255, default=-1),
        'lsl_scale_to_v': Spec('double', 'lsl: factor from stream units to V (1e-6 for uV)',
                               1e-12, 1e3, default=1.0),
        'bag_path': Spec('string', 'bag: run directory to replay the raw EMG from',
                         default=''),
        'bag_topic': Spec('string', 'bag: topic of the raw EMG', default='/nms/emg/raw'),
        'score_full_V': Spec('double', 'error bar full deflection (V), SPEC A5', 1e-7, 1e-2,
                             default=emg.SCORE_FULL_V),
        'score_tau_s': Spec('double', 'error bar low-pass time constant (s), SPEC A5', 0.01,
                            60.0, default=emg.SCORE_TAU_S),
        'score_slice_s': Spec('double', 'error bar slice (s), SPEC A5', 0.002, 10.0,
                              default=emg.SCORE_SLICE_S),
        **_LIMB,
    }),
    'virtual_limb_task': dict([_EXP, _ABSENT, _PERSON, _DISPLAY, _RATE], **_LIMB),
    'joystick': dict([_EXP, _ABSENT, _PERSON, _DISPLAY, _RATE], **{
        'device': Spec('string', "the joystick: '' (the first), an SDL index, a part of its "
                       "name, its GUID, or 'virtual' (an SDL virtual gamepad fed over UDP: "
                       'tests, demos)', default=''),
        'axis': Spec('int', 'the axis read (SDL axis index)', 0, 63, default=0),
        'input_mode': Spec('string', 'moment: the deflection is the pilot moment on the '
                           'simulated stick (an isometric force stick); position: it is a '
                           'stick position the simulated stick is coupled to',
                           choices=('moment', 'position'), default='moment'),
        'gain': Spec('double', 'full deflection: moment (Nm) or position (rad)', 0.0, 100.0,
                     default=5.0),
        'dead_band': Spec('double', 'fraction of full deflection read as 0', 0.0, 0.5,
                          default=0.05),
        'invert': Spec('bool', 'reverse the axis (SDL axes are + right / + back)',
                       default=False),
        'coupling_stiffness_Nm_rad': Spec('double', 'position mode: stiffness of the '
                                          'coupling to the stick (Nm/rad)', 0.0, 10000.0,
                                          default=60.0),
        'coupling_damping_Nms_rad': Spec('double', 'position mode: damping of the coupling '
                                         '(Nm s/rad)', 0.0, 1000.0, default=3.0),
        'max_sample_age_s': Spec('double', 'a device sample older than this (s) when the '
                                 'tick reads it ends the run as a lost device (SDL stalled)',
                                 0.005, 5.0, default=0.25),
        'virtual_port': Spec('int', "device='virtual': UDP port of its feed on 127.0.0.1 "
                             '(0: a free one, in the log)', 0, 65535, default=47611),
    }),
    'display': {'experiment': _EXP[1], 'absent_nodes': _ABSENT[1], 'person': _PERSON[1],
                'display': _DISPLAY[1],
                'host': Spec('string', 'address the pages are served on (0.0.0.0: every '
                             'interface, for a display on another machine)',
                             default='127.0.0.1'),
                'port': Spec('int', "the subject display's port (its page is /; 0: a free "
                             'one, printed)', 0, 65535, default=8760),
                'experimenter_port': Spec('int', "the experimenter's view's port "
                                          '(/experimenter; 0: a free one)', 0, 65535,
                                          default=8761),
                'experimenter_token': Spec('string', "the experimenter's view's access "
                                           'token, in the address printed (8-64 letters, '
                                           "digits, - or _; '': a new random one per "
                                           'session)', default=''),
                'refresh_hz': Spec('double', "the display's refresh rate (0: measured by the "
                                   'page)', 0.0, 500.0, default=0.0),
                'forward_hz': Spec('double', 'most samples per second sent to the subject '
                                   'display (above twice its refresh rate: the newest is '
                                   'always on time)', 10.0, 2000.0, default=250.0),
                'plot_signals': Spec('string[]', "experimenter's live plots, 'topic field' "
                                     "entries (default: the experiment's)",
                                     default=['/nms/display/state phi', '/nms/stick/state x_s',
                                              '/nms/arm/state m_s']),
                'foxglove_port': Spec('int', "a live Foxglove bridge of the graph's topics "
                                      'on this port (foxglove.sdk.v1; 0: off)', 0, 65535,
                                      default=0),
                'wait_for_start': Spec('bool', "a session waits for the experimenter's start",
                                       default=False),
                'max_roll_deg': Spec('double', 'pilot display: roll at the scale end (deg)',
                                     5.0, 180.0, default=90.0),
                'full_scale_Nm': Spec('double', 'error-bar display: the force gauge full '
                                      'scale (Nm)', 0.1, 100.0, default=20.0)},
    'recorder': {'experiment': _EXP[1], 'absent_nodes': _ABSENT[1], 'person': _PERSON[1],
                 'display': _DISPLAY[1],
                 'storage': Spec('string', 'bag storage plugin', choices=('mcap',),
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
    elif sp.type == 'string[]':
        if not isinstance(val, (list, tuple)) or not all(isinstance(x, str) for x in val):
            raise bad
        val = [str(x) for x in val]
    else:
        if not isinstance(val, (list, tuple)) or any(
                isinstance(x, bool) or not isinstance(x, (int, float)) for x in val):
            raise bad
        val = [int(x) for x in val] if sp.type == 'int[]' else [float(x) for x in val]
    return val


def _cross_checks(node: str, v: dict) -> None:
    tok = v.get('experimenter_token')
    if tok and not re.fullmatch(r'[A-Za-z0-9_-]{8,64}', tok):
        raise _keyed(f'{node}: experimenter_token={tok!r} must be 8-64 letters, digits, - '
                     f"or _ ('': a random one)", 'experimenter_token')
    if v.get('mode') == 'position':
        # a value validation accepts must run: a fixed position mode has no command to
        # follow; the stick-perturbation experiment switches it per test
        err = ParamError(f'{node}: mode=position has no command to follow: roll tracking '
                         f'runs the stick in admittance mode, and the stick-perturbation '
                         f'experiment (hardware_perturbation) switches it to position mode '
                         f'in each test itself')
        err.key = 'mode'
        raise err
    if node == 'emg_acquisition':
        unknown = [c for c in v['channels'] if c not in EMG_CHANNELS]
        if v['source'] == 'model' and unknown and v['experiment'] == 'hardware_perturbation':
            raise _keyed(f'{node}: channel {unknown[0]!r} is not one the model subject has '
                         f'({", ".join(EMG_CHANNELS)})', 'channels')
        ratio = v['raw_rate_hz'] / v['rate_hz']
        if abs(ratio - round(ratio)) > 1e-9:
            raise _keyed(f'{node}: raw_rate_hz={v["raw_rate_hz"]:g} is not an integer '
                         f'multiple of rate_hz={v["rate_hz"]:g}', 'raw_rate_hz')
        if not 1 <= len(v['channels']) <= 7 or len(set(v['channels'])) != len(v['channels']):
            raise _keyed(f'{node}: channels must name 1 to 7 different channels, got '
                         f'{v["channels"]}', 'channels')
        for key in ('emg_gain_V', 'emg_drive', 'crossfeed'):
            if len(v[key]) != len(v['channels']):
                raise _keyed(f'{node}: {key} has {len(v[key])} values for '
                             f'{len(v["channels"])} channels', key)
        if v['source'] == 'bag' and not v['bag_path']:
            raise _keyed(f'{node}: source=bag needs bag_path', 'bag_path')
    for name in ('i1', 'i2'):
        if f'{name}_k' in v:
            amp = [k for k in v if k.startswith(f'{name}_amp')][0]
            n = {len(v[f'{name}_k']), len(v[f'{name}_phase_rad']), len(v[amp])}
            if len(n) != 1:
                raise ParamError(f'{node}: {name}_k, {name}_phase_rad and {amp} must have '
                                 f'the same length')
            if any(k <= 0 for k in v[f'{name}_k']):
                raise ParamError(f'{node}: {name}_k must be positive integers')
    for key in MIN_DELAY_SAMPLES if v.get('experiment') == 'roll_tracking' else ():
        why = delay_error(key, v[key], v['rate_hz']) if key in v else None
        if why:
            raise ParamError(f'{node}: {why}')
    for lead, lag in (('tau_fL', 'tau_fI'), ('tau_nL', 'tau_nI')):
        if lag in v and v[lag] == 0.0 and v[lead] != 0.0:
            raise ParamError(f'{node}: {lead}={v[lead]} needs {lag} > 0')


def _keyed(text: str, key: str) -> ParamError:
    err = ParamError(text)
    err.key = key
    return err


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


def hold_subject(v: dict) -> pt.ModelSubject:
    """The stick-perturbation model subject of nms_controller's parameters: its arm is its
    internal model (im_*), by which it plans the activation for a moment."""
    noise = pt.NoiseModel(qw_sd=v['qw_sd_Nm'], rate_hz=v['rate_hz'],
                          omega_w=v['noise_omega_rad_s'], zeta_w=v['noise_zeta'])
    return pt.ModelSubject(arm_params(v, 'im_'), K_q=v['K_q'], tau_q=v['tau_q'],
                           activation_sd=v['activation_sd'], noise=noise)


def emg_subject(v: dict) -> pt.ModelSubject:
    """The EMG side of the model subject (emg_acquisition's model source): the per-channel
    values of the configured ``channels``, in the order of ``emg.CHANNELS``."""
    def full(key: str, default) -> tuple:
        out = list(default)
        for name, x in zip(v['channels'], v[key]):
            out[EMG_CHANNELS.index(name)] = x
        return tuple(out)
    return pt.ModelSubject(P.ArmParams(0.0, 0.0, 0.0, 0.0),
                           emg_gain_v=full('emg_gain_V', pt.EMG_GAIN_V),
                           emg_drive=full('emg_drive', pt.EMG_DRIVE),
                           cocontraction=v['cocontraction'], baseline_v=v['baseline_V'],
                           crossfeed=full('crossfeed', pt.CROSSFEED))


def absent_nodes(v: dict) -> set[str]:
    """The graph's nodes a node's ``absent_nodes`` parameter names."""
    return {n.strip() for n in v.get('absent_nodes', '').split(',') if n.strip()}


def limb_setup(v: dict, seed: int):
    """The virtual-limb session's shared set-up (``graph.virtual_limb.LimbSetup``) from a
    node's parameters: every node of the session makes the same one."""
    from nms_nodes.graph.virtual_limb import LimbSetup
    from nms_nodes.science.limb.params import ExcitationParams, PlantParams
    raw = v.get('raw_rate_hz', 20 * v['rate_hz'])
    from nms_nodes.science.limb.params import TaskParams
    ex = ExcitationParams(raw_rate_hz=raw, adc_rate_hz=v['rate_hz'],
                          settle_s=v['calib_settle_s'], rest_s=v['calib_rest_s'],
                          gap_s=v['calib_gap_s'], mvc_s=v['calib_mvc_s'],
                          mvc_rest_s=v['calib_mvc_rest_s'])
    task = TaskParams(leave_timeout_s=v['leave_timeout_s'], stop_timeout_s=v['stop_timeout_s'])
    return LimbSetup(v['group'], seed, plant=PlantParams(rate_hz=v['rate_hz']), excitation=ex,
                     task=task, n_trials=v['n_trials'] or None, max_voided=v['max_voided'])


def limb_subject(v: dict):
    """The virtual-limb model subject (SPEC B6) of nms_controller's ``limb_*`` parameters;
    the EMG node's (``emg_gain_V``, ``baseline_V``) set its EMG."""
    from dataclasses import fields
    from nms_nodes.science.limb.subject import SubjectParams
    if 'limb_gain_prior' in v:
        return SubjectParams(**{f.name: v[f'limb_{f.name}'] for f in fields(SubjectParams)})
    return SubjectParams(emg_gain_v=v['emg_gain_V'][0], emg_baseline_v=v['baseline_V'])


def emg_source_args(v: dict) -> tuple[str, dict]:
    """(kind, arguments) of emg_acquisition's source (``emg_sources.make_source``)."""
    kind, chans = v['source'], list(v['channels'])
    if kind == 'model':
        return kind, {'subject': emg_subject(v), 'rate_hz': v['raw_rate_hz'],
                      'channels': chans, 'cardiac': v['cardiac']}
    if kind == 'lsl':
        return kind, {'name': v['lsl_name'] or None, 'type': v['lsl_type'],
                      'timeout_s': v['lsl_timeout_s'], 'channels': chans,
                      'rate_hz': v['raw_rate_hz'],
                      'cardiac_index': v['lsl_cardiac_channel'],
                      'scale_to_v': v['lsl_scale_to_v'],
                      'resolve_timeout_s': v['lsl_resolve_s']}
    return kind, {'bag': v['bag_path'], 'topic': v['bag_topic'], 'channels': chans}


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
