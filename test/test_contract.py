"""The topic contract (nms_msgs_py) against what the code does: who publishes and who
consumes each data topic, as the cores do it, and which node modules run cores."""

import importlib
import inspect
import pkgutil

import numpy as np
import pytest
from rclpy.node import Node

from nms_msgs_py import (ALL_NODE_NAMES, CONTROL_TOPIC, CORE_NODES, ESTOP_TOPIC, GRAPHS,
                         graph_for, LOOP_NODES, NODE_NAMES,
                         RECORDER_PROGRESS_TOPIC, STATUS_TOPIC, TOPICS)
from nms_nodes import graph as G
from nms_nodes import nodes as node_pkg
from nms_nodes.config import default_node_parameters
from nms_nodes.graph import roll_tracking as rt
from nms_nodes.nodes.core_node import CoreNode

N_TICKS = 40  # short: simulate() runs every core to its end, so every topic has all its records


def _cores(n_ticks=N_TICKS):
    """The four cores of a reference run, built from the nodes' default parameters."""
    params = default_node_parameters()
    return {n: G.make_core(n, params[n], n_ticks, 1) for n in CORE_NODES}


@pytest.fixture(scope='module')
def emitted():
    """A short reference simulation with every core's start() and offer() wrapped: the
    topics each core emitted records on, with the records."""
    cores = _cores()
    seen = {n: {} for n in CORE_NODES}

    def wrap(name, fn):
        def called(*args):
            out = fn(*args)
            for topic, rec in out:
                seen[name].setdefault(topic, []).append(rec)
            return out
        return called

    for name, core in cores.items():
        core.offer = wrap(name, core.offer)
        if hasattr(core, 'start'):
            core.start = wrap(name, core.start)
    out = rt.simulate(rt.Cores(**cores))
    return seen, out


def test_cores_are_the_contracts_core_nodes():
    """make_core builds a core for exactly CORE_NODES (KeyError for the recorder and any
    other name), and rt.Cores holds one per core node, in that order."""
    assert set(_cores()) == set(CORE_NODES)
    params = default_node_parameters()
    with pytest.raises(KeyError):
        G.make_core('recorder', params['recorder'], 10, 1)
    fields = [f for f in rt.Cores.__dataclass_fields__ if f != 'consumers']
    assert tuple(fields) == CORE_NODES
    assert set(LOOP_NODES) <= set(CORE_NODES)


def test_consumers_are_the_cores_inputs():
    """Each data topic's consumers in the contract are exactly the core nodes whose core
    takes it as an input (the recorder, which writes every topic, is no consumer here), and
    every core input is a contract topic."""
    inputs = {n: type(core).inputs for n, core in _cores().items()}
    names = {tp.name for tp in TOPICS}
    for n, ins in inputs.items():
        assert set(ins) <= names, n
        assert len(set(ins)) == len(ins), n
    for tp in TOPICS:
        assert set(tp.consumers) == {n for n, ins in inputs.items() if tp.name in ins}, tp.name
        assert len(set(tp.consumers)) == len(tp.consumers), tp.name


def test_publishers_are_the_cores_that_emit(emitted):
    """Each data topic's publisher in the contract is the one core node whose core emitted
    records on it in a reference run; each core emits only the topics the contract gives it
    and each of those with its layout's size and the records per run the contract says."""
    seen, out = emitted
    names = {tp.name for tp in TOPICS}
    for tp in TOPICS:
        emitters = [n for n in CORE_NODES if tp.name in seen[n]]
        assert emitters == [tp.publisher], tp.name
    for n in CORE_NODES:
        assert set(seen[n]) == {tp.name for tp in TOPICS if tp.publisher == n}, n
        assert set(seen[n]) <= names
    for tp in TOPICS:
        recs = np.array(seen[tp.publisher][tp.name])
        assert recs.shape == (tp.records_per_run(N_TICKS), tp.layout.size), tp.name
        np.testing.assert_array_equal(recs[:, 0], np.arange(len(recs)), err_msg=tp.name)
        np.testing.assert_array_equal(out[tp.name], recs, err_msg=tp.name)


def test_every_named_node_is_known():
    """Publisher and consumers of every topic (data and control) are graph nodes, the
    orchestrator, or '*' (any node)."""
    known = set(NODE_NAMES) | {'orchestrator', '*'}
    for tp in TOPICS + (CONTROL_TOPIC, STATUS_TOPIC, ESTOP_TOPIC, RECORDER_PROGRESS_TOPIC):
        assert tp.publisher in known, tp.name
        assert set(tp.consumers) <= known, tp.name
    assert len(set(NODE_NAMES)) == len(NODE_NAMES)


def _node_modules():
    """{module name: its rclpy node class} for every module of nms_nodes.nodes that defines
    a Node subclass whose NODE is the module's name (a node process)."""
    found = {}
    for info in pkgutil.iter_modules(node_pkg.__path__):
        mod = importlib.import_module(f'{node_pkg.__name__}.{info.name}')
        classes = [c for c in vars(mod).values() if inspect.isclass(c)
                   and issubclass(c, Node) and c.__module__ == mod.__name__
                   and getattr(c, 'NODE', None) == info.name]
        if classes:
            assert len(classes) == 1, info.name
            assert callable(getattr(mod, 'main', None)), f'{info.name}: no main()'
            found[info.name] = classes[0]
    return found


def test_core_nodes_are_the_node_modules_that_run_cores():
    """CORE_NODES are exactly the node modules whose node class is a CoreNode (runs a core);
    NODE_NAMES are CORE_NODES and the recorder, each a node module (the orchestrator starts
    ``python -m nms_nodes.nodes.<name>``); a node module outside the graph (identification)
    runs no core; with a person, the joystick is a core node and the display is not."""
    modules = _node_modules()
    runs_core = {n for n, cls in modules.items() if issubclass(cls, CoreNode)}
    graphs = [graph_for(e, p, d) for e in GRAPHS for p in (0, 1) for d in (0, 1)]
    assert runs_core == {n for g in graphs for n in g.core_nodes}
    assert 'joystick' in runs_core and not issubclass(modules['display'], CoreNode)
    assert GRAPHS['roll_tracking'].core_nodes == CORE_NODES
    assert NODE_NAMES == CORE_NODES + ('recorder',)
    assert set(ALL_NODE_NAMES) <= set(modules)
    assert not issubclass(modules['recorder'], CoreNode)
    for n in set(modules) - set(ALL_NODE_NAMES):
        assert not issubclass(modules[n], CoreNode), n
    assert 'identification' in set(modules) - set(NODE_NAMES)


def test_realtime_nodes_are_those_another_core_waits_on():
    """In real time, SCHED_FIFO goes to the core nodes another core node's step waits on:
    every core of a model subject's roll-tracking run; not the stick-perturbation test's
    EMG node (only the recorder and the display read it) nor, with a person, the roll
    display's pilot node; the virtual limb's EMG node, whose ADC frames drive the task."""
    rt_nodes = {(e, p): graph_for(e, p, True).realtime_nodes
                for e in GRAPHS for p in (False, True)}
    assert rt_nodes[('roll_tracking', False)] == CORE_NODES
    assert rt_nodes[('roll_tracking', True)] == ('stick_servo', 'joystick')
    assert rt_nodes[('hardware_perturbation', False)] == ('stick_servo', 'arm_plant',
                                                          'nms_controller')
    assert rt_nodes[('hardware_perturbation', True)] == ('stick_servo', 'joystick')
    assert 'emg_acquisition' in rt_nodes[('virtual_limb', True)]
    for (e, p), nodes in rt_nodes.items():
        g = graph_for(e, p, True)
        for tp in g.topics:
            if set(tp.consumers) & set(g.core_nodes):
                assert tp.publisher in nodes, (e, p, tp.name)
