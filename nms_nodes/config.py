"""Experiment and subject files: loading, overrides and validation (no ROS import).

Every error is a :class:`ConfigError` with a one-line message naming the file, the key and
the value; nothing is started before the whole configuration has been validated.
"""

from __future__ import annotations

import copy
import json
from dataclasses import dataclass, replace
import math
import os
from pathlib import Path
import random
import re
import sys

import yaml

from nms_msgs_py import graph_for
from nms_nodes.errors import ConfigError
from nms_nodes.science import params as P
from nms_nodes.science.multisine import SPEC_A6, WINDOW_S
from nms_nodes.science.perturbation import OFFSET_FORCES_N

__all__ = ['config_dir', 'default_node_parameters', 'Experiment', 'EXPERIMENT_KEYS', 'Host',
           'load_experiment', 'load_subject', 'load_yaml', 'node_parameters', 'parse_host',
           'parse_override', 'pick_domain_id', 'resolve_subject_path', 'write_params_file']


def config_dir() -> Path:
    """The shipped config/: $NMS_CONFIG_DIR, the source checkout, or <prefix>/share/nms_nodes."""
    env = os.environ.get('NMS_CONFIG_DIR')
    if env:
        return Path(env)
    here = Path(__file__).resolve().parent.parent / 'config'
    if here.is_dir():
        return here
    for prefix in [sys.prefix] + os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        cand = Path(prefix) / 'share' / 'nms_nodes' / 'config'
        if prefix and cand.is_dir():
            return cand
    raise ConfigError('cannot find the nms config directory; set NMS_CONFIG_DIR')


def load_yaml(path: Path | str) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f'{path}: no such file')
    try:
        with open(path) as f:
            data = yaml.safe_load(f)
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        where = f' (line {mark.line + 1})' if mark else ''
        why = str(getattr(exc, 'problem', None) or exc).strip().splitlines() or ['?']
        raise ConfigError(f'{path}: not valid YAML{where}: {why[0]}')
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f'{path}: cannot read: {str(exc).splitlines()[0]}')
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f'{path}: expected a mapping at the top level, got '
                          f'{type(data).__name__}')
    return data


def _number(where: str, key: str, value, lo=None, hi=None, integer=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f'{where}: {key} must be a number, got {value!r}')
    if integer and (isinstance(value, float) and not value.is_integer()):
        raise ConfigError(f'{where}: {key} must be an integer, got {value!r}')
    if not math.isfinite(value):
        raise ConfigError(f'{where}: {key} must be finite, got {value!r}')
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ConfigError(f'{where}: {key}={value!r} is out of range [{lo}, {hi}]')
    return int(value) if integer else float(value)


def _number_list(where: str, key: str, value, lo, hi, integer=False) -> list:
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f'{where}: {key} must be a list of numbers, got {value!r}')
    return [_number(where, key, x, lo, hi, integer=integer) for x in value]


def _bool(where: str, key: str, value) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f'{where}: {key} must be true or false, got {value!r}')
    return value


# ----------------------------------------------------------------------------- subjects
def _subject_values(where: str, flat: dict, require_all: bool = True) -> dict:
    """Validate a flat mapping of SUBJECT_KEYS (+ REMNANT_KEYS)."""
    allowed = set(P.SUBJECT_KEYS) | set(P.REMNANT_KEYS)
    for key in flat:
        if key not in allowed:
            raise ConfigError(f'{where}: unknown key {key!r} (allowed: '
                              f'{", ".join(list(P.SUBJECT_KEYS) + list(P.REMNANT_KEYS))})')
    missing = [k for k in P.SUBJECT_KEYS if k not in flat]
    if missing and require_all:
        raise ConfigError(f'{where}: missing key(s) {", ".join(missing)}')
    out = {}
    for key, value in flat.items():
        lo, hi, _ = {**P.SUBJECT_KEYS, **P.REMNANT_KEYS}[key]
        out[key] = (_bool(where, key, value) if key == 'remnant'
                    else _number(where, key, value, lo, hi))
    return out


def resolve_subject_path(subject: str, stick: int) -> Path:
    """A subject name (looked up in config/subjects) or a path to a subject YAML."""
    if subject.endswith(('.yaml', '.yml')) or os.sep in subject:
        return Path(subject)
    d = config_dir() / 'subjects'
    for cand in (d / f'{subject}_stick{stick}.yaml', d / f'{subject}.yaml'):
        if cand.is_file():
            return cand
    names = sorted(p.stem for p in d.glob('*.yaml'))
    raise ConfigError(f'subject {subject!r}: not found in {d} (have: {", ".join(names)})')


def load_subject(subject: str, stick: int) -> tuple[P.Subject, dict, Path]:
    """Load a subject for a stick. Forms accepted:

    - flat: exactly the SPEC keys (I_a ... tau_fI), optionally with remnant keys;
    - rich: ``hardware:`` (arm keys), ``software:`` (either flat, or ``stick1:`` ...
      ``stick3:`` sections), optional ``remnant:``, ``name:`` and ``description:``.
    Returns (subject, flat values, path).
    """
    path = resolve_subject_path(subject, stick)
    made_for = re.search(r'_stick(\d+)$', path.stem)
    if made_for and int(made_for.group(1)) != stick:
        raise ConfigError(f'{path}: this subject file is for stick {made_for.group(1)}, the '
                          f'experiment uses stick={stick} (give the subject by name, e.g. '
                          f'subject={path.stem[:made_for.start()]}, or the file for stick '
                          f'{stick})')
    data = load_yaml(path)
    where = str(path)
    if 'hardware' in data or 'software' in data:
        extra = set(data) - {'name', 'description', 'hardware', 'software', 'remnant'}
        if extra:
            raise ConfigError(f'{where}: unknown key {sorted(extra)[0]!r}')
        sections = {k: data.get(k) or {} for k in ('hardware', 'software', 'remnant')}
        for key, sec in sections.items():
            if not isinstance(sec, dict):
                raise ConfigError(f'{where}: {key} must be a mapping, got {sec!r}')
        hw, sw, rem = sections['hardware'], sections['software'], sections['remnant']
        if any(str(k).startswith('stick') for k in sw):
            sec = sw.get(f'stick{stick}')
            if not isinstance(sec, dict):
                raise ConfigError(f'{where}: no software values for stick {stick}')
            sw = sec
        seen: dict = {}
        for key, sec in (('hardware', hw), ('software', sw), ('remnant', rem)):
            for k in sec:
                if k in seen:  # the later would silently win
                    raise ConfigError(f'{where}: {k!r} is given in both {seen[k]} and {key}')
                seen[k] = key
        flat = {**hw, **sw, **rem}
        name = str(data.get('name', path.stem))
    else:
        flat, name = dict(data), path.stem
    values = _subject_values(where, flat)
    try:
        subj = P.subject_from_values(name, values)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f'{where}: {exc}')
    return subj, values, path


def load_limb_subject(name: str) -> dict:
    """A virtual-limb model subject (SPEC B6): ``config/limb_subjects/NAME.yaml`` or a path;
    keys are ``limb.subject.SubjectParams``' fields (any not given keep their defaults).
    Returns every field's value."""
    from dataclasses import asdict
    from nms_nodes.science.limb.subject import SubjectParams
    path = Path(name)
    if not path.suffix:
        path = config_dir() / 'limb_subjects' / f'{name}.yaml'
    if not path.is_file():
        raise ConfigError(f'limb_subject={name!r}: no such file {path}')
    data = load_yaml(path)
    data.pop('name', None)
    data.pop('description', None)
    known = asdict(SubjectParams())
    for key, value in data.items():
        if key not in known:
            raise ConfigError(f'{path}: unknown key {key!r} (SPEC B6 model subject keys: '
                              f'{", ".join(known)})')
        if isinstance(known[key], bool):
            _bool(str(path), key, value)
        elif isinstance(known[key], str):
            # its choices are SubjectParams' own check (below), not repeated here
            if not isinstance(value, str):
                raise ConfigError(f'{path}: {key}={value!r}: must be a string')
        else:
            _number(str(path), key, value)
    try:
        return asdict(SubjectParams(**{**known, **data}))
    except (TypeError, ValueError) as exc:
        raise ConfigError(f'{path}: {exc}')


# -------------------------------------------------------------------------- experiments
#: Top-level experiment keys: (type, default, range/choices, doc).
EXPERIMENT_KEYS = {
    'experiment': (str, 'roll_tracking', ('roll_tracking', 'hardware_perturbation',
                                          'virtual_limb'),
                   'protocol to run: roll_tracking (SPEC A6), hardware_perturbation (the '
                   'stick-perturbation experiment, SPEC A5) or virtual_limb (Study B)'),
    'description': (str, '', None, 'free text'),
    'subject': (str, 'subject3', None, 'subject name in config/subjects or a path'),
    'stick': (int, 1, (1, 3), 'stick of SPEC A1 (1 standard, 2 no spring, 3 high mass)'),
    'runs': (int, 8, (1, 1000), 'runs per configuration'),
    'run_in_s': (float, 15.0, (0.0, 600.0), 'run-in before the measurement window (s)'),
    'measure_s': (float, WINDOW_S, (0.02, 3600.0), 'measurement window (s)'),
    'rate_hz': (float, P.RATE_HZ, (50.0, 2000.0), 'servo/simulation (frame) rate (Hz)'),
    'clock': (str, 'lockstep', ('lockstep', 'realtime'), 'lockstep: deterministic, fast'),
    'seed': (int, 1, (0, 2 ** 31 - 1), 'base seed; run k (run01 is 1) uses seed + k - 1'),
    'remnant': (bool, True, None, 'pilot remnant (and motor noise) on'),
    'disturbance_i1': (bool, True, None, 'multisine moment on the stick (SPEC A6)'),
    'disturbance_i2': (bool, True, None, 'multisine at the controlled-system input'),
    'lever_m': (float, P.LEVER_M, (0.05, 1.0), 'elbow-to-grip lever r (m) [choice]'),
    'domain_id': (int, -1, (-1, 232), 'ROS domain; -1: pick a free one'),
    'connect_timeout_s': (float, 30.0, (1.0, 600.0), 'wait for the graph to connect (s)'),
    'stall_timeout_s': (float, 20.0, (0.5, 600.0), 'abort a run with no progress (s)'),
    'hang_timeout_s': (float, 0.8, (0.3, 600.0), 'abort when a node is silent this long (s); '
                       'nodes report at 10 Hz'),
    'rt_priority': (int, 40, (0, 97), 'realtime clock: SCHED_FIFO priority of the loop nodes '
                    '(those another node waits on tick by tick) where the system allows it '
                    '(0: normal scheduling); the stick runs 2 and the arm 1 above it'),
    'cpu_layout': (str, 'auto', ('auto', 'loop_core', 'free'), 'loop_core: the stick and '
                   'the arm share one CPU, every other process the others (faster '
                   'lock-step: their hand-off stays on one CPU); free: the OS places '
                   'them; auto: loop_core in lock-step, free in real time'),
    'process_layout': (str, 'loop', ('loop', 'apart'), 'loop: the nodes the '
                       "stick's loop closes through (a model subject's arm, controller and "
                       "pilot; a person's joystick) run in the stick's process, called in its "
                       'tick, each still its own node (real time and lock-step); apart: one '
                       'process per node'),
    'dds_transport': (str, 'shm', ('shm', 'udp'), "shm: Fast DDS's own transports (shared "
                      'memory between processes); udp: UDP on the loopback interface alone, '
                      'with no shared-memory port checks (they held a publish ~333 ms when '
                      'a participant joined), but a participant joining still cost the '
                      'loop over UDP (docs/safety.md)'),
    'block_ticks': (int, 8, (1, 256), 'most records per message on topics off the stick-arm '
                    'loop (1: one message per tick)'),
    'offsets_n': (list, [float(f) for f in OFFSET_FORCES_N], (-60.0, 60.0),
                  'hardware_perturbation: offset forces at the grip (N, + pushes left)'),
    'signals': (list, [1, -1], (-1, 1), 'hardware_perturbation: test signals, 1 the signal '
                'and -1 its mirror image'),
    'repetitions': (int, 5, (1, 100), 'hardware_perturbation: repetitions of each offset '
                    'force and signal'),
    'calibration_moments_nm': (list, [-8.0, -6.0, -4.0, -2.0, 0.0, 2.0, 4.0, 6.0, 8.0],
                               (-40.0, 40.0), 'hardware_perturbation: moments of the '
                               'isometric EMG calibration holds (Nm), in this order'),
    'calibration_hold_s': (float, 4.0, (0.5, 120.0), 'hardware_perturbation: length of '
                           'each calibration hold (s)'),
    'run_out_s': (float, 2.0, (0.0, 600.0), 'hardware_perturbation: run-out after the test '
                  'signal (s)'),
    'group': (str, 'muscle', ('muscle', 'force_generator'), 'virtual_limb: the actuator '
              'the group practises with (SPEC B4)'),
    'trials': (int, 0, (0, 100000), 'virtual_limb: scheduled trials to run (0: all 276 of '
               'SPEC B4)'),
    'limb_subject': (str, 'limb_subject1', None, 'virtual_limb: model subject name in '
                     'config/limb_subjects or a path (SPEC B6 parameters)'),
    'hypothesis': (str, '', ('', 'h0', 'h1'), "virtual_limb: the model subject's internal "
                   'model as a hypothesis (issue 24): h0 naive (a force generator), h1 a '
                   "prior representation of muscle dynamics; empty: the subject file's"),
    **{f'calib_{k}': (float, d, (0.0, 600.0), f'virtual_limb: EMG calibration (SPEC B2) '
                      f'{what} (s)') for k, d, what in (
        ('settle_s', 3.0, 'rest before the first rest trial'), ('rest_s', 2.0, 'each rest '
                                                                 'trial'),
        ('gap_s', 5.0, 'pause between the rests and before the MVCs'), ('mvc_s', 3.0, 'each '
                                                                       'MVC'),
        ('mvc_rest_s', 30.0, 'rest between MVCs'))},
    'leave_timeout_s': (float, 10.0, (0.1, 600.0), 'virtual_limb: a trial whose limb does '
                        'not leave the start circle this long after it is freed is voided'),
    'stop_timeout_s': (float, 10.0, (0.1, 600.0), 'virtual_limb: a trial whose limb does not '
                       'stop this long after leaving is voided'),
    'replay': (str, '', None, 'roll_tracking: a recorded run (DIR/runNN) whose pilot moments '
               '(/nms/arm/state) are played into the stick servo instead of running the arm, '
               'controller and pilot (DUECA-style replay: one run, as long as the recorded '
               'one)'),
    'person': (bool, False, None, 'a person is the subject: the nodes of the role they take '
               'are not started (roll tracking and stick perturbation: arm, controller and '
               'pilot model, a joystick in their place; virtual limb: the model subject, the '
               'EMG from the amplifier); needs clock=realtime'),
    'participant': (str, '', None, "a person's (pseudonymous) identifier: the manifest "
                    'records it and the analyses label their data with it (default: person)'),
    'display': (bool, False, None, "the display node runs: the subject's display and the "
                "experimenter's view as web pages, frame timing in the bag (default: with "
                'a person)'),
    'nodes': (dict, {}, None, 'per-node ROS parameter overrides (node: ros__parameters:)'),
    'hosts': (dict, {}, None, 'where each node runs (node: local, netns:NAME or '
              'ssh:[USER@]HOST; default local); any node off this host makes the '
              'experiment discover on the subnet (docs/multihost.md)'),
}
#: Keys that belong to one experiment: set to another value in the other one's file, they
#: are refused (they would be silently ignored); the defaults that differ.
ONLY_FOR = {**{k: 'roll_tracking' for k in ('runs', 'measure_s', 'remnant', 'disturbance_i1',
                                             'disturbance_i2', 'replay')},
            **{k: 'hardware_perturbation' for k in ('offsets_n', 'signals', 'repetitions',
                                                     'calibration_moments_nm',
                                                     'calibration_hold_s', 'run_out_s')},
            **{k: 'virtual_limb' for k in ('group', 'trials', 'limb_subject', 'hypothesis',
                                            'calib_settle_s', 'calib_rest_s', 'calib_gap_s',
                                            'calib_mvc_s', 'calib_mvc_rest_s',
                                            'leave_timeout_s', 'stop_timeout_s')}}
#: Study B's hypotheses (issue 24) as the model subject's internal model family
HYPOTHESES = {'h0': 'naive', 'h1': 'muscle'}
#: A replay runs the stick servo (and the recorder) only.
REPLAY_ABSENT = ('arm_plant', 'nms_controller', 'pilot_display')
REPLAY_WATCHDOG_S = 30.0  # a replay stick's lock-step watchdog beyond the player's discovery


def replay_ticks(bag: str) -> int:
    """Ticks of the recorded run a replay plays (ConfigError: not a roll-tracking run)."""
    m = Path(bag) / 'manifest.json'
    try:
        data = json.loads(m.read_text())
        if data.get('experiment') != 'roll_tracking':
            raise ValueError(f'a {data.get("experiment")} run')
        return int(data['n_ticks'])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f'replay={bag}: not a recorded roll-tracking run ({exc})')


#: The virtual-limb keys every node of its graph gets (they must agree).
LIMB_TIMING = ('calib_settle_s', 'calib_rest_s', 'calib_gap_s', 'calib_mvc_s',
               'calib_mvc_rest_s', 'leave_timeout_s', 'stop_timeout_s')
DEFAULTS_FOR = {'hardware_perturbation': {'run_in_s': 5.0, 'disturbance_i1': False,
                                          'disturbance_i2': False},
                'virtual_limb': {'rate_hz': 75.0, 'runs': 1, 'run_in_s': 0.0,
                                 'measure_s': 1.0, 'disturbance_i1': False,
                                 'disturbance_i2': False, 'block_ticks': 1,
                                 'hang_timeout_s': 2.0}}


@dataclass(frozen=True)
class Experiment:
    """A resolved, validated experiment."""

    values: dict
    subject: P.Subject
    subject_values: dict
    subject_path: Path
    stick: P.StickParams
    source: Path | None
    overridden: frozenset = frozenset()  # keys given with --set (named in errors)

    @property
    def graph(self):
        """The experiment's node graph (``nms_msgs_py.GraphSpec``): with a person in their
        role, with the display node."""
        return graph_for(self.values['experiment'], bool(self.values.get('person')),
                         bool(self.values.get('display')))

    @property
    def absent(self) -> tuple[str, ...]:
        """The graph's nodes not started: a replay's recorded pilot moments stand in for the
        arm, controller and pilot (a person's graph has no nodes of their role at all)."""
        return REPLAY_ABSENT if self.values.get('replay') else ()

    @property
    def core_nodes(self) -> tuple[str, ...]:
        """The core nodes this experiment starts."""
        return tuple(n for n in self.graph.core_nodes if n not in self.absent)

    @property
    def node_names(self) -> tuple[str, ...]:
        return self.core_nodes + (('display',) if self.graph.display else ()) + ('recorder',)

    @property
    def n_ticks(self) -> int:
        """Ticks of a roll-tracking run (a stick-perturbation run's: ``trials()``; a
        replay's: the recorded run's)."""
        if self.values.get('replay'):
            return replay_ticks(self.values['replay'])
        return int(round((self.values['run_in_s'] + self.values['measure_s'])
                         * self.values['rate_hz']))

    def trials(self) -> list | None:
        """The runs of a stick-perturbation session (``graph.hardware.Trial``: calibration
        holds, then the tests in the protocol's order); None for roll tracking, whose runs
        are ``runs`` repeats."""
        if self.values['experiment'] != 'hardware_perturbation':
            return None
        from nms_nodes.graph.hardware import session_trials
        v = self.values
        return session_trials(v['seed'], calibration_moments=v['calibration_moments_nm'],
                              hold_s=v['calibration_hold_s'], forces=v['offsets_n'],
                              signals=v['signals'], repetitions=v['repetitions'],
                              lever=v['lever_m'], run_in_s=v['run_in_s'],
                              run_out_s=v['run_out_s'])

    def limb_setup(self):
        """A virtual-limb session's set-up (``graph.virtual_limb.LimbSetup``)."""
        from nms_nodes.node_params import limb_setup
        return limb_setup(node_parameters(self)['virtual_limb_task'], self.values['seed'])

    @property
    def dynamic(self) -> bool:
        """Runs end when the task says so (the virtual-limb session), not at a tick."""
        return self.values['experiment'] == 'virtual_limb'

    def run_ticks(self) -> list[int]:
        """Ticks of each run, in order (a virtual-limb session: the most it can take)."""
        if self.dynamic:
            return [self.limb_setup().max_frames()]
        trials = self.trials()
        if trials is None:
            return [self.n_ticks] * self.values['runs']
        return [t.n_ticks(self.values['rate_hz']) for t in trials]

    @property
    def h(self) -> float:
        return 1.0 / self.values['rate_hz']


def describe_keys() -> str:
    """Every experiment key and node parameter: type, range or choices, default, meaning
    (``nms experiment --help-config``)."""
    from nms_nodes import node_params as NP
    lines = ['Experiment keys (top level of the experiment file, or --set KEY=VALUE):']
    for key, (typ, default, rng, doc) in EXPERIMENT_KEYS.items():
        if typ is dict:
            continue
        allowed = (f'[{", ".join(map(str, rng))}]' if typ in (int, float) and rng
                   else f'each in [{rng[0]}, {rng[1]}]' if typ is list and rng
                   else f'one of {", ".join(map(str, rng))}' if rng else 'any')
        lines.append(f'  {key} ({typ.__name__}, {allowed}, default {default!r}): {doc}')
    lines.append(f'  hosts (mapping, node: host, or --set hosts.NODE=HOST; default {{}}): '
                 f'{EXPERIMENT_KEYS["hosts"][3]}')
    lines.append('')
    lines.append('Node parameters (nodes: NODE: ros__parameters: KEY, or --set '
                 'nodes.NODE.KEY=VALUE); defaults of the default experiment:')
    defaults = default_node_parameters()
    for node, specs in NP.SPECS.items():
        lines.append(f'  {node}:')
        for key, sp in specs.items():
            allowed = (f'[{sp.lo:g}, {sp.hi:g}]' if sp.lo is not None
                       else f'one of {", ".join(sp.choices)}' if sp.choices else '')
            value = defaults[node][key]
            shown = (f'{len(value)} values' if isinstance(value, list) and len(value) > 4
                     else repr(value))
            lines.append(f'    {key} ({sp.type}{", " + allowed if allowed else ""}, default '
                         f'{shown}): {sp.doc}')
    return '\n'.join(lines)


def parse_override(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` with VALUE parsed as YAML (so ``runs=2``, ``remnant=false``)."""
    if '=' not in text:
        raise ConfigError(f'--set {text!r}: expected KEY=VALUE')
    key, raw = text.split('=', 1)
    key = key.strip()
    try:
        value = yaml.safe_load(raw) if raw.strip() else ''
    except yaml.YAMLError:
        value = raw
    return key, value


def _apply_override(values: dict, key: str, value) -> None:
    parts = key.split('.')
    if parts[0] not in EXPERIMENT_KEYS:
        raise ConfigError(f'--set {key}: unknown key {parts[0]!r} (allowed: '
                          f'{", ".join(EXPERIMENT_KEYS)})')
    if len(parts) == 1:
        if parts[0] == 'subject' and not isinstance(value, str):
            value = str(value)
        values[key] = value
        return
    if parts[0] == 'hosts' and len(parts) == 2:
        hosts = values.setdefault('hosts', {})
        if not isinstance(hosts, dict):
            raise ConfigError(f'--set {key}: hosts must be a mapping, got {hosts!r}')
        hosts[parts[1]] = value
        return
    if parts[0] != 'nodes' or len(parts) != 3:
        raise ConfigError(f'--set {key}: nested keys are nodes.<node>.<parameter> and '
                          f'hosts.<node>')
    nodes = values.setdefault('nodes', {})
    if not isinstance(nodes, dict):
        raise ConfigError(f'--set {key}: nodes must be a mapping, got {nodes!r}')
    node = nodes.setdefault(parts[1], {'ros__parameters': {}})
    if not isinstance(node, dict) or not isinstance(node.setdefault('ros__parameters', {}),
                                                     dict):
        raise ConfigError(f'--set {key}: nodes.{parts[1]} must be a mapping with '
                          f'ros__parameters:')
    node['ros__parameters'][parts[2]] = value


def _validate_values(source: str, data: dict, overridden=frozenset()) -> dict:
    """Validate the top-level keys; an error names ``--set`` for a key set there, else the
    file (``source``)."""
    out = {}
    for key in data:
        if key not in EXPERIMENT_KEYS:
            raise ConfigError(f'{source}: unknown key {key!r} (allowed: '
                              f'{", ".join(EXPERIMENT_KEYS)})')
    kind = data.get('experiment', EXPERIMENT_KEYS['experiment'][1])
    defaults = DEFAULTS_FOR.get(kind, {}) if isinstance(kind, str) else {}
    for key, (typ, default, rng, _) in EXPERIMENT_KEYS.items():
        where = '--set' if key in overridden else source
        default = defaults.get(key, default)
        value = data.get(key, copy.deepcopy(default))
        if key in ONLY_FOR and kind != ONLY_FOR[key] and key in data and value != default:
            raise ConfigError(f'{where}: {key}={value!r} applies to {ONLY_FOR[key]} only '
                              f'(this is {kind})')
        if typ is list:
            value = _number_list(where, key, value, *rng,  # type: ignore[misc]
                                 integer=key == 'signals')
            if not value:
                raise ConfigError(f'{where}: {key} must not be empty')
        elif typ is bool:
            value = _bool(where, key, value)
        elif typ in (int, float):
            lo, hi = rng  # type: ignore[misc]
            value = _number(where, key, value, lo, hi, integer=typ is int)
        elif typ is str:
            if not isinstance(value, str):
                raise ConfigError(f'{where}: {key} must be a string, got {value!r}')
            if rng is not None and value not in rng:
                raise ConfigError(f'{where}: {key}={value!r} must be one of '
                                  f'{", ".join(map(str, rng))}')
        elif typ is dict:
            if not isinstance(value, dict):
                raise ConfigError(f'{where}: {key} must be a mapping, got {value!r}')
        out[key] = value
    where = source
    if 'display' not in data:
        out['display'] = out['person']  # a person sees the display; a model subject needs none
    if out['person']:
        for key, bad, why in (('clock', out['clock'] != 'realtime', 'a person runs on the wall '
                               'clock: clock=realtime'),
                              ('replay', bool(out['replay']), 'a replay has no subject')):
            if bad:
                where = '--set' if key in overridden or 'person' in overridden else source
                raise ConfigError(f'{where}: person=true with {key}={out[key]!r}: {why}')
    names = graph_for(out['experiment'], out['person'], out['display']).node_names
    for node, sec in out['nodes'].items():
        if node not in names:
            raise ConfigError(f'{where}: nodes: unknown node {node!r} (nodes of '
                              f'{out["experiment"]}: {", ".join(names)})')
        if not isinstance(sec, dict) or set(sec) != {'ros__parameters'} \
                or not isinstance(sec['ros__parameters'], dict):
            raise ConfigError(f'{where}: nodes.{node} must be a mapping with only '
                              f'ros__parameters:')
    _validate_hosts(source, out, overridden)
    if 0 in out['signals'] or len(set(out['signals'])) != len(out['signals']):
        where = '--set' if 'signals' in overridden else source
        raise ConfigError(f'{where}: signals={out["signals"]} must be 1 and/or -1, each once')
    rate = out['rate_hz']
    for key in ('run_in_s', 'measure_s', 'run_out_s', 'calibration_hold_s'):
        ticks = out[key] * rate
        if abs(ticks - round(ticks)) > 1e-6:
            where = '--set' if key in overridden or 'rate_hz' in overridden else source
            raise ConfigError(f'{where}: {key}={out[key]} is not a whole number of '
                              f'{rate:g} Hz samples')
    return out


# -------------------------------------------------------------------------- hosts
LOCAL = 'local'
# a namespace name as `ip netns add` takes it; a host as ssh takes it (no option, no space)
_NETNS = re.compile(r'[A-Za-z0-9_.-]{1,64}')
_SSH = re.compile(r'([A-Za-z0-9_.-]+@)?[A-Za-z0-9_.:\[\]-]+')


@dataclass(frozen=True)
class Host:
    """A parsed host spec: ``kind`` 'local' | 'netns' | 'ssh', ``target`` the namespace
    or ``[user@]host``."""

    kind: str
    target: str = ''

    @property
    def spec(self) -> str:
        return LOCAL if self.kind == LOCAL else f'{self.kind}:{self.target}'

    @property
    def same_kernel(self) -> bool:
        """The node's pid is the one this machine sees (signals, CPU placement, pdeathsig)."""
        return self.kind != 'ssh'


def parse_host(spec) -> Host:
    """A node's host spec in ``hosts:``: ``local``, ``netns:NAME`` (a network namespace on
    this machine) or ``ssh:[USER@]HOST`` (docs/multihost.md); ValueError saying why."""
    if not isinstance(spec, str):
        raise ValueError(f'must be a string (local, netns:NAME or ssh:[USER@]HOST), '
                         f'got {spec!r}')
    if spec == LOCAL:
        return Host(LOCAL)
    kind, _, target = spec.partition(':')
    if kind == 'netns' and _NETNS.fullmatch(target):
        return Host('netns', target)
    if kind == 'ssh' and _SSH.fullmatch(target) and not target.startswith('-'):
        return Host('ssh', target)
    raise ValueError(f'{spec!r} is not local, netns:NAME or ssh:[USER@]HOST')


def _validate_hosts(source: str, out: dict, overridden) -> None:
    """``hosts``: known nodes, valid specs; the recorder writes the bag the orchestrator
    reads, so it stays on this machine's file system (a namespace is fine)."""
    names = graph_for(out['experiment'], out['person'], out['display']).node_names
    for node, spec in out['hosts'].items():
        where = '--set' if f'hosts.{node}' in overridden else source
        if node not in names:
            raise ConfigError(f'{where}: hosts: unknown node {node!r} (nodes of '
                              f'{out["experiment"]}: {", ".join(names)})')
        try:
            host = parse_host(spec)
        except ValueError as exc:
            raise ConfigError(f'{where}: hosts.{node}: {exc}')
        if node == 'recorder' and host.kind == 'ssh':
            raise ConfigError(f'{where}: hosts.recorder={spec!r}: the recorder writes the '
                              f'bags here, so it runs on this machine (local or netns:NAME)')


def load_experiment(path: Path | str | None, overrides=()) -> Experiment:
    """Load (or default), apply ``--set`` overrides, validate everything."""
    data = load_yaml(path) if path is not None else {}
    where = str(path) if path is not None else 'defaults'
    overridden = set()
    for text in overrides:
        key, value = parse_override(text) if isinstance(text, str) else text
        _apply_override(data, key, value)
        overridden.add(key)
    values = _validate_values(where, data, frozenset(overridden))
    if values['replay']:
        replay_ticks(values['replay'])  # a recorded roll-tracking run, or one line
        values['runs'] = 1  # one recorded run, replayed once
    if values['domain_id'] < 0:
        values['domain_id'] = pick_domain_id()
    stick = P.StickParams.from_table(values['stick'], lever=values['lever_m'])
    subject, sub_values, sub_path = load_subject(values['subject'], values['stick'])
    if not values['remnant']:
        sub_values = {**sub_values, 'remnant': False}
        subject = P.subject_from_values(subject.name, sub_values)
    from nms_nodes import node_params as NP
    for key in NP.MIN_DELAY_SAMPLES if values['experiment'] == 'roll_tracking' else ():
        why = NP.delay_error(key, sub_values[key], values['rate_hz'])
        if why:
            raise ConfigError(f'{sub_path}: {why}')
    exp = Experiment(values, subject, sub_values, sub_path, stick,
                     Path(path) if path is not None else None, frozenset(overridden))
    node_parameters(exp)  # validates the nodes: overrides before anything starts
    return exp


def domain_in_use(domain_id: int, participants: int = 12) -> bool:
    """Whether DDS participants use ``domain_id`` on this host: Fast DDS binds the UDP
    metatraffic port 7400 + 250 d + 10 + 2 p of participant p (with shared memory and
    localhost discovery too), so a port that cannot be bound is taken."""
    import socket
    for p in range(participants):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(('0.0.0.0', 7400 + 250 * domain_id + 10 + 2 * p))
            except OSError:
                return True
    return False


def pick_domain_id() -> int:
    """A ROS domain for one experiment: random in 1..101 (Fast DDS port range on localhost),
    one that no participant on this host uses (two experiments on one domain would take each
    other's commands)."""
    rng = random.SystemRandom()
    candidates = list(range(1, 102))
    rng.shuffle(candidates)
    return next((d for d in candidates if not domain_in_use(d)), candidates[0])


# ------------------------------------------------------------------- node parameter files
def node_parameters(exp: Experiment) -> dict[str, dict]:
    """ROS parameters of every node (``node: ros__parameters:`` content), overrides applied."""
    from nms_nodes import node_params as NP
    v, s, st = exp.values, exp.subject_values, exp.stick
    tab = SPEC_A6
    arm_keys = ('I_a', 'B_m', 'K_pec', 'B_c', 'K_e', 'K_c')
    stick_keys = {'mass_kg': st.mass, 'spring_N_m': st.spring, 'damping_Ns_m': st.damping,
                  'lever_m': st.lever}
    arm_default, roll = P.ArmParams(0.0, 0.0, 0.0, 0.0), P.RollParams()
    params = {
        'stick_servo': {
            **NP.own_defaults('stick_servo'), 'rate_hz': v['rate_hz'], **stick_keys,
            'position_limit_deg': math.degrees(st.position_limit),
            'velocity_limit_deg_s': math.degrees(st.velocity_limit),
            'moment_limit_Nm': st.moment_limit,
            'acceleration_limit_rad_s2': st.acceleration_limit,
            'moment_rate_limit_Nm_s': st.moment_rate_limit,
            'servo_bandwidth_hz': st.servo_bandwidth / (2 * math.pi),
            'servo_zeta': st.servo_zeta,
            'i1_enabled': v['disturbance_i1'], 'i1_window_s': WINDOW_S,
            'i1_k': [int(r[0]) for r in tab], 'i1_phase_rad': [r[1] for r in tab],
            'i1_amp_N': [r[2] for r in tab],
        },
        'arm_plant': {'rate_hz': v['rate_hz'], **{k: s[k] for k in arm_keys},
                      'm_max': arm_default.m_max},
        'nms_controller': {
            'rate_hz': v['rate_hz'],
            **{k: s[k] for k in ('K_f', 'tau_fL', 'tau_fI', 'K_n', 'tau_nL', 'tau_nI', 'dt_n')},
            **{f'im_{k}': s[k] for k in arm_keys}, 'im_m_max': arm_default.m_max,
            **{f'im_{k}': val for k, val in stick_keys.items()},
            'motor_noise_std': exp.subject.pilot.motor_noise,
        },
        'pilot_display': {
            'rate_hz': v['rate_hz'],
            **{k: s[k] for k in ('K_p', 'tau_pL', 'tau_pI', 'dt_p')},
            'remnant': bool(exp.subject.pilot.remnant),
            'remnant_std': exp.subject.pilot.remnant_std,
            'remnant_corner': exp.subject.pilot.remnant_corner,
            'K_a': roll.K_a, 'tau_a': roll.tau_a,
            'i2_enabled': v['disturbance_i2'], 'i2_window_s': WINDOW_S,
            'i2_k': [int(r[3]) for r in tab], 'i2_phase_rad': [r[4] for r in tab],
            'i2_amp_deg': [r[5] for r in tab],
        },
        'recorder': NP.own_defaults('recorder'),
        'emg_acquisition': {**NP.own_defaults('emg_acquisition'), 'rate_hz': v['rate_hz']},
        'virtual_limb_task': {**NP.own_defaults('virtual_limb_task'), 'rate_hz': v['rate_hz']},
    }
    if v['experiment'] == 'virtual_limb':
        limb = {'group': v['group'], 'n_trials': v['trials'],
                **{k: v[k] for k in LIMB_TIMING}}
        sub = load_limb_subject(v['limb_subject'])
        if v['hypothesis']:
            sub['internal_model'] = HYPOTHESES[v['hypothesis']]
        params['virtual_limb_task'].update(limb)
        params['nms_controller'].update(limb, **{f'limb_{k}': x for k, x in sub.items()})
        params['emg_acquisition'].update(
            limb, raw_rate_hz=20 * v['rate_hz'], channels=['muscle'],
            emg_gain_V=[sub['emg_gain_v']], emg_drive=[1.0], crossfeed=[0.0],
            baseline_V=sub['emg_baseline_v'], cardiac=False)
    absent = list(REPLAY_ABSENT) if v.get('replay') else []
    graph = exp.graph
    params.setdefault('joystick', {})['rate_hz'] = v['rate_hz']
    from nms_nodes.web.views import DEFAULT_PLOTS
    params['display'] = {'plot_signals': [f'{tp} {f}' for tp, f, _ in
                                          DEFAULT_PLOTS[v['experiment']]]}
    params = {n: {**NP.own_defaults(n), **params[n], 'experiment': v['experiment'],
                  'absent_nodes': ','.join(absent), 'person': bool(v['person']),
                  'display': bool(v['display'])}
              for n in graph.node_names if n not in absent}
    for node, sec in v['nodes'].items():
        if node not in params:
            why = ('a replay plays its role' if node in absent else
                   'person=true: a person takes its role' if v['person'] else
                   'it runs with a person only' if node == 'joystick' else
                   'display=false')
            raise ConfigError(f'nodes.{node}: not started ({why})')
        for key, value in sec['ros__parameters'].items():
            if key not in params[node]:
                raise ConfigError(f'nodes.{node}: unknown parameter {key!r} (have: '
                                  f'{", ".join(params[node])})')
            params[node][key] = value
    e = params.get('emg_acquisition')
    if v.get('replay') and 'lockstep_watchdog_s' not in v['nodes'].get(
            'stick_servo', {}).get('ros__parameters', {}):
        # the player is a new participant: its discovery takes seconds, not a fault; it
        # waits for the stick up to connect_timeout_s and then fails with its own line
        params['stick_servo']['lockstep_watchdog_s'] = min(
            600.0, v['connect_timeout_s'] + REPLAY_WATCHDOG_S)
    if v.get('person') and e is not None and e['source'] == 'model':
        src = str(exp.source) if exp.source else 'defaults'
        raise ConfigError(f'{src}: person=true needs the EMG of the person: '
                          f'nodes.emg_acquisition.source=lsl (an amplifier) or bag (a replay)')
    if e is not None and e['source'] == 'lsl' and v['clock'] != 'realtime':
        # an amplifier streams in real time: a lock-step graph would wait on it each tick
        src = '--set' if 'nodes.emg_acquisition.source' in exp.overridden else (
            str(exp.source) if exp.source else 'defaults')
        raise ConfigError(f'{src}: nodes.emg_acquisition.source=lsl needs clock=realtime '
                          f'(a person and an amplifier run on the wall clock)')
    d = params.get('display')
    for entry in (d or {}).get('plot_signals') or []:
        parts = str(entry).split()
        tp = next((t for t in graph.topics if len(parts) == 2 and t.name == parts[0]), None)
        if tp is None or tp.layout is None or parts[1] not in tp.layout.index:
            src = '--set' if 'nodes.display.plot_signals' in exp.overridden else (
                str(exp.source) if exp.source else 'defaults')
            raise ConfigError(f"{src}: nodes.display.plot_signals: {entry!r} is not 'topic "
                              f"field' of this graph (topics: "
                              f"{', '.join(t.name for t in graph.topics)})")
    for node, values in params.items():
        try:
            params[node] = NP.validate(node, values)
        except NP.ParamError as exc:
            key = f'nodes.{node}.{exc.key}' if exc.key else None
            src = ('--set' if key in exp.overridden
                   else str(exp.source) if exp.source else 'defaults')
            raise ConfigError(f'{src}: {exc}')
    return params


def model_parameters(exp: Experiment) -> dict[str, dict]:
    """With a person: the parameters of the nodes of their role (not started), as the
    experiment's subject file gives them. The analyses read them from the manifest as they
    read a model subject's: the fixed values and the model they fit (for a person not the
    truth, which is unknown). Without a person: {}."""
    v = exp.values
    if not v['person']:
        return {}
    role = exp.graph.person_role
    model = replace(exp, values={**v, 'person': False, 'display': False, 'nodes': {
        n: sec for n, sec in v['nodes'].items() if n in role.replaces}})
    params = node_parameters(model)
    for n in role.replaces:  # the model's own view of the graph: not started with a person
        params[n]['person'] = False
    return {n: params[n] for n in role.replaces}


def write_params_file(path: Path, node: str, parameters: dict) -> None:
    # an empty list has no type in a ROS parameter file: the node's declared default is []
    parameters = {k: v for k, v in parameters.items() if v != []}
    with open(path, 'w') as f:
        yaml.safe_dump({node: {'ros__parameters': parameters}}, f, sort_keys=False)


def default_node_parameters() -> dict[str, dict]:
    """Embedded defaults of every node: subject 3, stick 1 from the SPEC tables in code, so a
    node started on its own (``ros2 run nms_nodes stick_servo``) runs the default experiment."""
    values = _validate_values('defaults', {'domain_id': 0})
    sv = dict(P.HARDWARE[3], **P.SOFTWARE[(3, 1)], remnant=True,
              remnant_std=P.PilotParams.remnant_std,
              remnant_corner=P.PilotParams.remnant_corner, motor_noise_std=0.0)
    subject = P.subject_from_values('subject3', sv)
    exp = Experiment(values, subject, sv, Path('<builtin>'), P.StickParams.from_table(1), None)
    params = node_parameters(exp)
    # the nodes of the other experiments, with their experiment's defaults; a person's
    # (the joystick, the display) with roll tracking's
    for kind, extra in (('virtual_limb', {}), ('hardware_perturbation', {}),
                        ('roll_tracking', {'person': True, 'clock': 'realtime'})):
        values = _validate_values('defaults', {'domain_id': 0, 'experiment': kind, **extra})
        exp = Experiment(values, subject, sv, Path('<builtin>'), P.StickParams.from_table(1),
                         None)
        params = {**{n: p for n, p in node_parameters(exp).items() if n not in params},
                  **params}
    return params
