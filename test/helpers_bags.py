"""Roll-tracking runs written as the node graph writes them, without the node graph.

The records come from the in-process reference simulation
(:func:`nms_nodes.graph.reference_simulation`, which the graph reproduces bit for bit, see
test_graph.py); the bag is written as the recorder writes it (rosbags ``Writer``, MCAP,
the topics and types of ``nms_msgs_py.TOPICS`` plus control and status, raw CDR in the
graph's message blocks) and the manifest by the orchestrator's own writer, given the
reports the processes would have made. A 97 s run takes ~5 s here against ~30 s through
the graph.

Simulations are cached per process: one configuration and seed is simulated once, to the
longest length asked for, and shorter runs are its first ticks (the cores are causal and
draw their noise up front, so a shorter run is exactly a prefix; test_identify_bags.py
checks it).
"""

from __future__ import annotations

import json
from pathlib import Path
import time
import uuid

import numpy as np

from nms_msgs_py import CONTROL_TOPIC, STATUS_TOPIC, TOPICS
from nms_msgs_py.cdr import MultiArrayEncoder
from nms_nodes import config as C
from nms_nodes import graph as G
from nms_nodes.science.multisine import SPEC_A6

EXPERIMENT = C.config_dir() / 'experiments' / 'roll_tracking.yaml'

#: A multisine window a quarter of SPEC A6's (20.48 s): the sines' frequencies are SPEC's
#: bins over 4, rounded up for i_1 and down for i_2 so the two sets stay apart and every bin
#: a whole number of periods (1 to 137 periods, 0.05-6.7 Hz). For tests that need many
#: short runs; SPEC's window itself is 81.92 s.
QUARTER_WINDOW_S = 81.92 / 4
QUARTER_K1 = [-(-int(r[0]) // 4) for r in SPEC_A6]
QUARTER_K2 = [int(r[3]) // 4 for r in SPEC_A6]


def quarter_window() -> list[str]:
    """``--set`` overrides for the quarter-length multisine window (same amplitudes and
    phases as SPEC A6)."""
    out = []
    for node, name, k in (('stick_servo', 'i1', QUARTER_K1), ('pilot_display', 'i2',
                                                               QUARTER_K2)):
        out += [f'nodes.{node}.{name}_window_s={QUARTER_WINDOW_S!r}',
                f'nodes.{node}.{name}_k={k}']
    return out


def load(overrides=()) -> C.Experiment:
    """The shipped roll-tracking experiment with ``overrides`` (a fixed ROS domain: none is
    used)."""
    return C.load_experiment(EXPERIMENT, ['domain_id=0', *overrides])


_SIMS: dict[tuple, tuple[int, dict, float]] = {}


def noise_free(params: dict) -> bool:
    """No noise source in these node parameters: every seed gives the same run."""
    pd = params['pilot_display']
    return (not pd['remnant'] or pd['remnant_std'] == 0.0) \
        and params['nms_controller']['motor_noise_std'] == 0.0


def records(params: dict, n_ticks: int, seed: int, at_least: int = 0) -> tuple[dict, float]:
    """({topic: (n, size) records}, wall s it took) of a run of ``n_ticks``, simulated once
    per configuration and seed (to ``max(n_ticks, at_least)`` ticks) and cut to length."""
    key = (json.dumps(params, sort_keys=True), None if noise_free(params) else seed)
    have = _SIMS.get(key)
    if have is None or have[0] < n_ticks:
        n = max(n_ticks, at_least)
        t0 = time.monotonic()
        have = _SIMS[key] = (n, G.reference_simulation(params, n, seed),
                             time.monotonic() - t0)
    n, recs, wall = have
    out = {}
    for tp in TOPICS:
        rows = recs[tp.name]
        out[tp.name] = rows[rows[:, 0] < tp.records_per_run(n_ticks)]
    return out, wall * n_ticks / n


def _blocks(rows: np.ndarray, size: int) -> list[np.ndarray]:
    """A topic's records in the messages the graph sends them in (a node's Blocker: blocks
    of ``size`` from tick 0, the last one cut at the topic's last record)."""
    if size == 1:
        return list(rows)
    return [rows[i:i + size] for i in range(0, len(rows), size)]


def write_run(bag: Path, exp: C.Experiment, r: int, *, at_least: int = 0) -> Path:
    """Run ``r`` (1, 2, ...; seed ``seed + r - 1``) of ``exp`` as bag directory ``bag`` with
    its manifest, as the orchestrator numbers and seeds them."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import get_typestore, Stores
    v = exp.values
    params = C.node_parameters(exp)
    n, seed, h = exp.n_ticks, v['seed'] + r - 1, exp.h
    recs, wall = records(params, n, seed, at_least)
    sizes = G.message_blocks(params, v['block_ticks'])
    ts = get_typestore(Stores.ROS2_JAZZY)
    string = ts.types['std_msgs/msg/String']

    def cdr_string(text: str) -> bytes:
        return bytes(ts.serialize_cdr(string(data=text), 'std_msgs/msg/String'))

    t0 = time.time_ns()
    msgs = []  # (receive time ns, topic, raw)
    stats = {}
    for tp in TOPICS:
        enc = MultiArrayEncoder(tp.layout.label, tp.layout.size)
        rows = recs[tp.name]
        nbytes = 0
        for block in _blocks(rows, sizes.get(tp.name, 1)):
            raw = enc(block)
            nbytes += len(raw)
            last = block if block.ndim == 1 else block[-1]
            msgs.append((t0 + int(1e9 * (last[0] + 1) * h * 0.3), tp.name, raw))
        count = len(rows)
        stats[tp.name] = {'count': count, 'expected': tp.records_per_run(n), 'lost': 0,
                          'gaps': 0, 'reordered': 0, 'bytes': nbytes,
                          'wall_rate_hz': count / wall if wall else None}
    cmds = [{'cmd': 'prepare', 'run': r, 'n_ticks': n, 'seed': seed, 'clock': v['clock'],
             'bag': str(bag), 'blocks': sizes, 'rt_priority': v['rt_priority']},
            {'cmd': 'go', 'run': r}]
    msgs += [(t0 - 2000 + i, CONTROL_TOPIC.name, cdr_string(json.dumps(c)))
             for i, c in enumerate(cmds)]
    t_end = max(m[0] for m in msgs) + 1
    msgs += [(t_end + i, STATUS_TOPIC.name, cdr_string(json.dumps(
        {'node': name, 'state': 'done', 'run': r, 'tick': n})))
        for i, name in enumerate(params)]
    bag = Path(bag)
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {tp.name: w.add_connection(tp.name, tp.msg_type, typestore=ts)
                 for tp in TOPICS + (CONTROL_TOPIC, STATUS_TOPIC)}
        for t, topic, raw in sorted(msgs, key=lambda m: m[0]):
            w.write(conns[topic], t, raw)
    write_manifest(bag, exp, params, r, seed, wall, stats)
    return bag


def write_manifest(bag: Path, exp: C.Experiment, params: dict, r: int, seed: int,
                   wall: float, topics: dict) -> dict:
    """The orchestrator's own manifest writer, given the processes' reports a graph run
    would have made (the recorder's topic counts; no pids, clean exits)."""
    from types import SimpleNamespace
    from nms_nodes.orchestrator.manifest import write_manifest as orchestrator_manifest

    def proc(report):
        return SimpleNamespace(popen=SimpleNamespace(pid=None, poll=lambda: 0),
                               report=report, fault={}, safe={}, status={})
    procs = {n: proc({'run': r, 'stats': None}) for n in params}
    procs['recorder'] = proc({'run': r, 'topics': topics})
    cpus = {'layout': 'free', 'note': 'in-process reference simulation (tests)'}
    return orchestrator_manifest(Path(bag), exp=exp, params=params, procs=procs, run=r,
                                 seed=seed, wall=wall, cpus=cpus, run_id=uuid.uuid4().hex,
                                 started_at=time.time())


def write_runs(out: Path, overrides=(), *, at_least: int = 0) -> list[Path]:
    """Every run of the experiment (``runs`` of them) as ``out/runNN``, as ``nms
    experiment --out out`` leaves them."""
    exp = load(overrides)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return [write_run(out / f'run{r:02d}', exp, r, at_least=at_least)
            for r in range(1, exp.values['runs'] + 1)]
