"""``nms study virtual-limb``: a Study B study of model subjects, from one command.

Each session is the in-process reference of the virtual-limb graph
(:func:`nms_nodes.graph.virtual_limb.simulate_session_graph`: the same cores the nodes
run, which the graph reproduces bit for bit), written as the recorder writes a session's
bag (MCAP, the graph's topics, raw CDR, logged on the simulation time) with the
orchestrator's manifest, so every tool reads it as a graph run (``nms bag info``, ``nms bag
export``, ``nms analyze``). Sessions run in parallel over the cores (processes) with a
progress bar, or on a Dask distributed cluster (``--scheduler ADDRESS``) for studies that
outgrow one machine. The study ends with the analysis (``nms analyze virtual-limb``) of
its sessions.

Subject ``s`` (1-based) of group ``g`` runs with seed ``seed + 1000 * group index + s``:
its noise (calibration EMG, session EMG, its own motor noise) is its own, its parameters
the subject file's.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
import time
import uuid

from nms_nodes import config as C
from nms_nodes.errors import ConfigError, ExperimentError

__all__ = ['GROUPS', 'run_study', 'session_bag', 'write_session']

GROUPS = {'muscle': 'muscle', 'force': 'force_generator', 'force_generator': 'force_generator'}
EXPERIMENT = C.config_dir() / 'experiments' / 'virtual_limb.yaml'


def _experiment(group: str, seed: int, overrides=()) -> C.Experiment:
    return C.load_experiment(EXPERIMENT, ['domain_id=0', f'group={group}', f'seed={seed}',
                                          *overrides])


def write_session(bag: Path, exp: C.Experiment) -> dict:
    """Simulate one session of ``exp`` in process and write it as bag directory ``bag``
    with its manifest; returns a summary (bag, frames, wall and CPU s)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import get_typestore, Stores
    from nms_msgs_py import CONTROL_TOPIC, GRAPHS
    from nms_msgs_py.cdr import MultiArrayEncoder
    from nms_nodes.graph import virtual_limb as vl
    from nms_nodes.node_params import limb_setup, limb_subject
    t0, c0 = time.monotonic(), time.process_time()
    params = C.node_parameters(exp)
    setup = limb_setup(params['virtual_limb_task'], exp.values['seed'])
    recs = vl.simulate_session_graph(setup, limb_subject(params['nms_controller']))
    wall = time.monotonic() - t0
    frames = len(recs[vl.TASK_T]) - 1
    ts = get_typestore(Stores.ROS2_JAZZY)
    string = ts.types['std_msgs/msg/String']
    epoch = time.time_ns()
    stats, msgs = {}, []
    sizes = vl.block_sizes(1)
    for tp in GRAPHS['virtual_limb'].topics:
        rows = recs[tp.name]
        enc = MultiArrayEncoder(tp.layout.label, tp.layout.size)
        size = sizes.get(tp.name, 1)
        nbytes = 0
        for i in range(0, len(rows), size):
            block = rows[i:i + size]
            raw = enc(block if size > 1 else block[0])
            nbytes += len(raw)
            msgs.append((epoch + int(round(1e9 * block[0][1])), tp.name, raw))
        stats[tp.name] = {'count': len(rows), 'expected': len(rows), 'lost': 0, 'gaps': 0,
                          'reordered': 0, 'bytes': nbytes, 'wall_rate_hz': None}
    cmd = {'cmd': 'prepare', 'run': 1, 'n_ticks': frames, 'seed': exp.values['seed'],
           'clock': 'lockstep', 'bag': str(bag), 'source': 'nms study (in-process reference)'}
    msgs.append((epoch - 1, CONTROL_TOPIC.name,
                 bytes(ts.serialize_cdr(string(data=json.dumps(cmd)), 'std_msgs/msg/String'))))
    bag = Path(bag)
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {tp.name: w.add_connection(tp.name, tp.msg_type, typestore=ts)
                 for tp in GRAPHS['virtual_limb'].topics + (CONTROL_TOPIC,)}
        for t, topic, raw in sorted(msgs, key=lambda m: m[0]):
            w.write(conns[topic], t, raw)
    _manifest(bag, exp, params, frames, wall, stats, recs['end_reason'])
    return {'bag': str(bag), 'frames': frames, 'wall_s': wall,
            'cpu_s': time.process_time() - c0, 'end_reason': recs['end_reason']}


def _manifest(bag: Path, exp, params, frames: int, wall: float, topics: dict, end: str):
    from types import SimpleNamespace
    from nms_nodes.orchestrator.manifest import write_manifest

    def proc(report):
        return SimpleNamespace(popen=SimpleNamespace(pid=None, poll=lambda: 0),
                               report=report, fault={}, safe={}, status={})
    procs = {n: proc({'run': 1, 'stats': None}) for n in params}
    procs['recorder'] = proc({'run': 1, 'topics': topics})
    cpus = {'layout': 'free', 'note': 'in-process reference of the graph (nms study)'}
    write_manifest(bag, exp=exp, params=params, procs=procs, run=1, seed=exp.values['seed'],
                   wall=wall, cpus=cpus, run_id=uuid.uuid4().hex, started_at=time.time(),
                   n_ticks=frames, aborted=end or None)


def session_bag(out: Path, group: str, subject: int) -> Path:
    return Path(out) / f'{group}_s{subject:02d}' / 'run01'


def _one(job: tuple) -> dict:
    """A worker's session (a top-level function: processes and Dask pickle it)."""
    os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
    out, group, subject, seed, overrides = job
    exp = _experiment(group, seed, overrides)
    return {**write_session(session_bag(Path(out), group, subject), exp), 'group': group,
            'subject': subject, 'seed': seed}


def run_study(out: Path, *, groups, subjects: int, seed: int = 1, trials: int = 0,
              limb_subject: str | None = None, jobs: int | None = None,
              scheduler: str | None = None, progress: str = 'auto', analyse: bool = True,
              fit_learning: bool = False, hypothesis: str = '', echo=print) -> dict:
    """Run ``subjects`` model-subject sessions per group into ``out`` (one directory per
    session, as ``nms experiment`` leaves it), then analyse them; returns the study's
    summary (also ``out/study.json``); with ``fit_learning`` the analysis also fits the
    learning model to each session. ``hypothesis`` (``h0``, ``h1``; issue 24) sets
    the model subjects' internal model (``C.HYPOTHESES``) over the subject file's."""
    out = Path(out)
    if out.exists() and any(out.glob('*/run01')):
        raise ConfigError(f'--out {out}: already holds sessions; choose a new --out')
    overrides = [f'trials={trials}'] + ([f'limb_subject={limb_subject}'] if limb_subject
                                        else []) + ([f'hypothesis={hypothesis}'] if hypothesis
                                                    else [])
    names = [GROUPS[g] for g in groups]
    for g in names:  # every configuration is valid before anything runs
        _experiment(g, seed, overrides)
    jobs_list = [(str(out), g, s, seed + 1000 * gi + s, overrides)
                 for gi, g in enumerate(names) for s in range(1, subjects + 1)]
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    bar = _bar(progress, len(jobs_list))
    if scheduler:
        done = _on_dask(scheduler, jobs_list, bar)
        where = f'Dask scheduler {scheduler}'
    else:
        n = max(1, min(jobs or os.cpu_count() or 1, len(jobs_list)))
        done = _on_processes(n, jobs_list, bar)
        where = f'{n} process(es)'
    bar.close()
    wall = time.monotonic() - t0
    summary = {'sessions': sorted(done, key=lambda d: (d['group'], d['subject'])),
               'groups': names, 'subjects_per_group': subjects, 'seed': seed,
               'hypothesis': hypothesis or None,
               'trials': trials or 276, 'wall_s': wall, 'ran_on': where,
               'cpu_s': sum(d['cpu_s'] for d in done)}
    echo(f'{len(done)} session(s) in {wall:.1f} s on {where} '
         f'({summary["cpu_s"]:.0f} s CPU) -> {out}')
    if analyse:
        from nms_nodes.analysis.virtual_limb import run_analyze
        run_analyze([str(out)], out / 'results.json', out / 'report', echo=echo,
                    fit_learning=fit_learning)
        summary['results'] = str(out / 'results.json')
    (out / 'study.json').write_text(json.dumps(summary, indent=1))
    return summary


class _Lines:
    def __init__(self, total: int):
        self.total, self.n = total, 0

    def update(self, k: int = 1):
        self.n += k
        print(f'session {self.n}/{self.total} done', flush=True)

    def close(self):
        pass


def _bar(mode: str, total: int):
    import sys
    if mode == 'none':
        return _Quiet()
    if mode == 'lines' or (mode == 'auto' and not sys.stderr.isatty()):
        return _Lines(total)
    from tqdm import tqdm
    return tqdm(total=total, desc='sessions', unit='session', file=sys.stderr)


class _Quiet:
    def update(self, k: int = 1):
        pass

    def close(self):
        pass


def _on_processes(n: int, jobs: list, bar) -> list:
    from concurrent.futures import as_completed, ProcessPoolExecutor
    import multiprocessing
    done = []
    # spawn: a worker must not inherit this process' threads (a DDS participant, BLAS)
    with ProcessPoolExecutor(n, mp_context=multiprocessing.get_context('spawn')) as pool:
        for fut in as_completed([pool.submit(_one, j) for j in jobs]):
            done.append(_result(fut))
            bar.update(1)
    return done


def _on_dask(address: str, jobs: list, bar) -> list:
    try:
        from distributed import as_completed, Client
    except ImportError:  # pragma: no cover - pinned in requirements.txt
        raise ConfigError('--scheduler needs dask distributed (pip install distributed)')
    try:
        client = Client(address, timeout=10)
    except (OSError, TimeoutError) as exc:
        raise ConfigError(f'--scheduler {address}: cannot connect ({exc})')
    done = []
    try:
        futures = client.map(_one, jobs, pure=False)
        for fut in as_completed(futures):
            done.append(_result(fut))
            bar.update(1)
    finally:
        client.close()
    return done


def _result(fut) -> dict:
    try:
        return fut.result()
    except ConfigError:
        raise
    except Exception as exc:  # a session that failed: the study says which and why
        raise ExperimentError(f'a session failed: {type(exc).__name__}: '
                              f'{str(exc).splitlines()[0] if str(exc) else ""}')
