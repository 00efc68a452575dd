"""The run manifest (``runNN/manifest.json``): what ran, how, and how it ended."""

from __future__ import annotations

import json
from pathlib import Path
import platform


from nms_msgs_py import DISPLAY_FRAMES_TOPIC
from nms_nodes import __version__
from nms_nodes.config import model_parameters

__all__ = ['finalise_manifests', 'run_summary', 'write_manifest']

FORMAT = 'nms-run-manifest/2'


def run_summary(exp) -> str:
    """One line of what the experiment runs (the manifest's ``summary``): made from the
    resolved values, so it always says what was run."""
    from nms_nodes.science.params import STICK_NAMES
    v = exp.values
    if v['experiment'] == 'virtual_limb':
        n = len(exp.limb_setup().trials())
        return (f'virtual_limb, {v["limb_subject"]}, group {v["group"]}, EMG calibration and '
                f'{n} trial(s), {v["clock"]} clock')
    trials = exp.trials()
    if trials is not None:
        holds = sum(t.kind == 'calibration' for t in trials)
        return (f'{v["experiment"]}, {exp.subject_path.stem}, stick {v["stick"]} '
                f'({STICK_NAMES[v["stick"]]}) in run-in and run-out, {holds} calibration '
                f'hold(s) and {len(trials) - holds} test(s), {v["clock"]} clock')
    return (f'{v["experiment"]}, {exp.subject_path.stem}, stick {v["stick"]} '
            f'({STICK_NAMES[v["stick"]]}), {v["runs"]} run(s) of '
            f'{v["run_in_s"] + v["measure_s"]:g} s, {v["clock"]} clock, remnant '
            f'{"on" if v["remnant"] else "off"}')


def write_manifest(bag: Path, *, exp, params: dict, procs: dict, run: int, seed: int,
                   wall: float, cpus: dict, aborted: str | None = None,
                   aborted_at: float | None = None, run_id: str | None = None,
                   started_at: float | None = None, n_ticks: int | None = None,
                   trial: dict | None = None, hosts: dict | None = None) -> dict:
    v = exp.values
    n_ticks = exp.n_ticks if n_ticks is None else n_ticks
    rec = procs['recorder'].report
    nodes = {n: {'name': n, 'pid': p.popen.pid, 'exit_code': p.popen.poll(),
                 'stats': p.report.get('stats')} for n, p in procs.items()}
    for n, p in procs.items():
        host = getattr(p, 'host', None)  # an in-process stand-in (nms study) has none
        nodes[n]['host'] = host.spec if host is not None else 'local'
        if host is not None and not host.same_kernel:  # 'pid' is the local ssh's
            nodes[n]['remote_pid'] = p.status.get('pid')
    topics = rec.get('topics', {}) if rec.get('run') == run else {}
    sim_s = n_ticks / v['rate_hz']
    for st in topics.values():
        st['rate_hz'] = st['count'] / sim_s if sim_s else None
    faults = {n: p.fault for n, p in procs.items() if p.fault}
    stick = procs.get('stick_servo')
    safe = None if stick is None else (
        stick.safe or ((nodes['stick_servo']['stats'] or {}).get('safe_tail')))
    manifest = {
        'format': FORMAT,
        'software': {'nms': __version__, 'python': platform.python_version(),
                     'rmw': 'rmw_fastrtps_cpp', 'ros_distro': 'jazzy'},
        'experiment': v['experiment'],
        'description': v['description'],
        'summary': run_summary(exp),
        'run': run, 'run_name': bag.name, 'runs': len(exp.run_ticks()), 'seed': seed,
        'run_id': run_id,        # unique per recording: a copy of the bag keeps it
        'started_at': started_at,  # Unix time of go
        'clock': v['clock'],
        'n_ticks': n_ticks, 'rate_hz': v['rate_hz'],
        'measurement': _measurement(v, trial),
        'trial': trial,            # a stick-perturbation run: its hold or test
        'wall_s': wall,
        # lock-step only: real time runs at 1x by definition, its quality is loop_timing
        'realtime_factor': sim_s / wall if wall and v['clock'] == 'lockstep' else None,
        'nodes': nodes,
        'topics': topics,
        'records_lost': sum(t.get('lost', 0) for t in topics.values()),
        'lost_messages': sum(t.get('lost', 0) for t in topics.values()),
        'loop_timing': ((nodes['stick_servo']['stats'] or {}).get('period')
                        if 'stick_servo' in nodes else None),
        'cpus': cpus,
        # where the nodes ran; each host's clock minus this one's (ms), measured before
        # the run by the probe with the shortest round trip (docs/multihost.md)
        'hosts': hosts or {},
        'aborted': aborted,
        'aborted_at': aborted_at,  # Unix time of the abort decision
        'faults': faults,
        'safe_state': safe,        # the stick's safe state on the wire, if it entered it
        'estop': _estop(safe) or _latched(stick),
        'config': {'experiment': v, 'subject': exp.subject_values,
                   'subject_file': str(exp.subject_path),
                   'experiment_file': str(exp.source) if exp.source else None,
                   # with a person, their role's nodes too (not run: see 'person'), so that
                   # the analyses read the model they fit as from a model subject's run
                   'node_parameters': {**model_parameters(exp), **params}},
        'person': ({'participant': v['participant'] or 'person',
                    'role': exp.graph.person_role.role,
                    'not_started': list(exp.graph.person_role.replaces),
                    'truth_known': False} if v['person'] else None),
    }
    # from the bag, whenever the graph had a display: a run that the display's silence
    # ended has no recorder report of the topic, but its frames are recorded
    if DISPLAY_FRAMES_TOPIC.name in topics or 'display' in procs:
        manifest['display'] = display_summary(bag)
        # how the page found the frame period it judged this run by (fixed for the run)
        period = (nodes.get('display', {}).get('stats') or {}).get('period')
        manifest['display']['period'] = period if isinstance(period, dict) else None
    bag.mkdir(parents=True, exist_ok=True)
    with open(bag / 'manifest.json', 'w') as f:
        json.dump(manifest, f, indent=1, default=str)
    return manifest


def display_summary(bag: Path) -> dict:
    """The subject display's frame timing in a run, from its frame reports in the bag
    (``nms_nodes.web.frames.summarise``: frames, dropped, latency, the 95 %/1 % target)."""
    from nms_nodes.bag import read_records
    from nms_nodes.errors import NmsError
    from nms_nodes.web.frames import from_records, summarise
    try:
        recs = read_records(bag, [DISPLAY_FRAMES_TOPIC.name]).get(DISPLAY_FRAMES_TOPIC.name)
    except NmsError as exc:
        return {'error': str(exc)}
    return summarise(from_records(recs if recs is not None else []))


def _measurement(v: dict, trial: dict | None) -> dict:
    """Where the run's data for the analysis lie (s from the run's start)."""
    if trial is None:
        return {'start_s': v['run_in_s'], 'duration_s': v['measure_s']}
    if trial['kind'] == 'calibration':
        return {'start_s': 0.0, 'duration_s': trial['hold_s']}
    from nms_nodes.science.perturbation import TEST_S
    return {'start_s': trial['run_in_s'], 'duration_s': TEST_S}


def _latched(stick) -> dict | None:
    """An emergency stop that came with no run going (the stick held already): its
    record, from the stick's fault report."""
    est = (getattr(stick, 'fault', None) or {}).get('estop') if stick is not None else None
    if not est:
        return None
    return {'request_reason': est.get('reason'), 'source': est.get('source'),
            'request_stamp_ns': est.get('request_stamp_ns'), 'first_safe_ns': None,
            'react_ms': None, 'no_run_going': True}


def _estop(safe: dict | None) -> dict | None:
    """An emergency stop's own record: the reason exactly as given."""
    if not safe or not str(safe.get('reason') or '').startswith('emergency stop'):
        return None
    return {k: safe.get(k) for k in ('request_reason', 'source', 'request_stamp_ns',
                                     'first_safe_ns', 'react_ms')}


def finalise_manifests(bags, procs) -> None:
    codes = {n: p.popen.poll() for n, p in procs.items()}
    for bag in bags:
        path = bag / 'manifest.json'
        m = json.loads(path.read_text())
        for n, c in codes.items():
            m['nodes'][n]['exit_code'] = c
        path.write_text(json.dumps(m, indent=1, default=str))
