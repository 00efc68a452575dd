"""In-process tests of the rclpy nodes (no processes, no orchestrator).

Each test has a private rclpy Context (as rclpy's own tests do: ``context = rclpy.Context();
rclpy.init(context=context)``) on a ROS domain of its own with localhost discovery; the
nodes under test, a probe node and a SingleThreadedExecutor live in that context, and a
fixture finalizer destroys them and shuts the context down. The probe speaks the topic
contract (QoS from ``nms_msgs_py``, not from the nodes' code).

Node classes take rclpy's ``context`` and ``parameter_overrides`` keywords; a class that
does not (yet) is expected to fail (strict), see ``_takes_context``.
"""

import importlib
import inspect
import json
import os
import time

import numpy as np
from numpy.testing import assert_array_equal
import pytest
import rclpy
from rcl_interfaces.msg import ParameterType
from rclpy.exceptions import InvalidParameterValueException
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray, String

from nms_msgs_py import (ALL_NODE_NAMES, CONTROL_TOPIC, CORE_NODES, NODE_NAMES, STATUS_TOPIC,
                         STICK_STATE, topic_by_name, TOPICS)
from nms_msgs_py.cdr import MultiArrayEncoder, records
from nms_nodes import graph as G
from nms_nodes import node_params as NP
from nms_nodes.config import default_node_parameters
from nms_nodes.errors import ParamError
from nms_nodes.graph import roll_tracking as rt

pytestmark = pytest.mark.ros

TIMEOUT_S = 10.0  # discovery inside one participant is immediate; this is for a loaded CI
STICK_T = '/nms/stick/state'
_TYPES = {'double': ParameterType.PARAMETER_DOUBLE, 'int': ParameterType.PARAMETER_INTEGER,
          'bool': ParameterType.PARAMETER_BOOL, 'string': ParameterType.PARAMETER_STRING,
          'double[]': ParameterType.PARAMETER_DOUBLE_ARRAY,
          'int[]': ParameterType.PARAMETER_INTEGER_ARRAY,
          'string[]': ParameterType.PARAMETER_STRING_ARRAY}


def node_class(name: str) -> type:
    """The rclpy node class that module ``nms_nodes.nodes.<name>`` runs (``NODE == name``)."""
    mod = importlib.import_module(f'nms_nodes.nodes.{name}')
    found = [c for c in vars(mod).values() if inspect.isclass(c) and issubclass(c, Node)
             and c.__module__ == mod.__name__ and getattr(c, 'NODE', None) == name]
    assert len(found) == 1, (name, found)
    return found[0]


def _takes_context(cls: type) -> bool:
    """Whether ``cls(context=..., parameter_overrides=...)`` reaches rclpy's Node: every
    ``__init__`` on the way passes keywords on (``**kw``) until one names both."""
    for klass in cls.__mro__:
        if klass is Node:
            return False
        init = klass.__dict__.get('__init__')
        if init is None:
            continue
        params = inspect.signature(init).parameters
        if {'context', 'parameter_overrides'} <= set(params):
            return True
        if not any(p.kind is p.VAR_KEYWORD for p in params.values()):
            return False
    return False


def _needs_context(name: str):
    """xfail (strict) while node ``name``'s class cannot run in a private context."""
    return pytest.mark.xfail(
        not _takes_context(node_class(name)), strict=True,
        reason=f'{node_class(name).__name__}.__init__ does not take context= and '
               'parameter_overrides= (keywords passed on to rclpy.node.Node)')


def _by_node(names):
    return [pytest.param(n, marks=_needs_context(n)) for n in names]


def qos(spec) -> QoSProfile:
    """The rclpy profile of a contract QosSpec (written here, not taken from the nodes)."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=spec.depth,
        reliability={'reliable': ReliabilityPolicy.RELIABLE,
                     'best_effort': ReliabilityPolicy.BEST_EFFORT}[spec.reliability],
        durability={'volatile': DurabilityPolicy.VOLATILE,
                    'transient_local': DurabilityPolicy.TRANSIENT_LOCAL}[spec.durability])


class Graph:
    """Nodes of one test in one private context, a probe node, and their executor."""

    def __init__(self, context):
        self.context = context
        self.executor = SingleThreadedExecutor(context=context)
        self.nodes = []
        self.statuses: list[dict] = []
        self.data: dict[str, list] = {}
        self.probe = Node('nms_test_probe', context=context)
        self.executor.add_node(self.probe)
        self.control = self.probe.create_publisher(String, CONTROL_TOPIC.name,
                                                   qos(CONTROL_TOPIC.qos))
        self.status_sub = self.probe.create_subscription(
            String, STATUS_TOPIC.name, lambda m: self.statuses.append(json.loads(m.data)),
            qos(STATUS_TOPIC.qos))
        self.data_subs = {}

    def node(self, name: str, **overrides):
        node = node_class(name)(context=self.context, parameter_overrides=[
            Parameter(k, value=v) for k, v in overrides.items()])
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def listen(self, topic: str):
        """Record every record the probe receives on data topic ``topic``."""
        tp = topic_by_name(topic)
        self.data[topic] = []

        def cb(raw):
            self.data[topic].extend(records(raw, tp.layout.label, tp.layout.size))
        self.data_subs[topic] = self.probe.create_subscription(
            Float64MultiArray, topic, cb, qos(tp.qos), raw=True)

    def send(self, **cmd):
        self.control.publish(String(data=json.dumps(cmd)))

    def spin_until(self, cond, what: str, timeout: float = TIMEOUT_S):
        end = time.monotonic() + timeout
        while not cond():
            assert time.monotonic() < end, f'timed out after {timeout} s waiting for {what}'
            self.executor.spin_once(timeout_sec=0.02)

    def status_of(self, name: str, state: str, run=None):
        return [s for s in self.statuses if s['node'] == name and s['state'] == state
                and (run is None or s['run'] == run)]

    def close(self):
        for node in self.nodes:
            if hasattr(node, 'on_exit'):  # as the process entry does: the recorder's bag
                node.on_exit()
            self.executor.remove_node(node)
            port = getattr(node, 'estop_port', None)  # the stick servo's local socket
            if port is not None:
                port.close()
            node.destroy_node()
        self.executor.remove_node(self.probe)
        self.probe.destroy_node()
        self.executor.shutdown()


@pytest.fixture
def ros(request, domain_id, monkeypatch):
    """A private rclpy context on this test's domain; shut down by a finalizer."""
    # the stick servo names its local e-stop port after ROS_DOMAIN_ID: one per test
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain_id))
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    request.addfinalizer(lambda: rclpy.try_shutdown(context=context))
    graph = Graph(context)
    request.addfinalizer(graph.close)
    return graph


def _matched(graph, node):
    """The probe's control reaches the node and the node's status reaches the probe."""
    return graph.control.get_subscription_count() >= 1 and \
        graph.status_sub.get_publisher_count() >= 1 and \
        node.status_pub.get_subscription_count() >= 1


# ------------------------------------------------------------------------ parameters
@pytest.mark.parametrize('name', _by_node(ALL_NODE_NAMES))
def test_parameters_declared_with_descriptors(ros, name):
    """A node declares exactly its node_params.SPECS, each read-only with its type,
    description and range (doubles and ints) or choices, at the embedded defaults (the
    default experiment); setting a read-only parameter is refused. (The joystick opens its
    device as it starts: SDL's virtual one here, which has no /dev/input.)"""
    given = {'device': 'virtual', 'virtual_port': 0} if name == 'joystick' else {}
    node = ros.node(name, **given)
    specs, defaults = NP.SPECS[name], default_node_parameters()[name]
    # less what rclpy declares on every node (use_sim_time, ...): the probe's
    rclpy_own = set(ros.probe.list_parameters([], 0).names)
    assert set(node.list_parameters([], 0).names) - rclpy_own == set(specs)
    for key, spec in specs.items():
        d = node.describe_parameter(key)
        assert d.read_only is True, key
        assert d.type == _TYPES[spec.type], key
        assert d.description == spec.doc, key
        fr, ir = list(d.floating_point_range), list(d.integer_range)
        if spec.lo is not None and spec.type == 'double':
            assert [(r.from_value, r.to_value) for r in fr] == [(spec.lo, spec.hi)], key
            assert ir == []
        elif spec.lo is not None and spec.type == 'int':
            assert [(r.from_value, r.to_value, r.step) for r in ir] == \
                [(spec.lo, spec.hi, 1)], key
            assert fr == []
        else:
            assert fr == ir == [], key
        if spec.choices:
            assert d.additional_constraints == 'one of: ' + ', '.join(spec.choices), key
        value = node.get_parameter(key).value
        if key in given:
            assert value == given[key]
        elif spec.type.endswith('[]'):
            assert_array_equal(value, defaults[key], err_msg=key)
        else:
            assert value == defaults[key] and type(value) is type(defaults[key]), key
    key = next(iter(specs))
    result = node.set_parameters([Parameter(key, value=defaults[key])])[0]
    assert not result.successful and 'read-only' in result.reason
    if hasattr(node, 'values'):  # a core node: what its cores are built from
        assert node.values == {**defaults, **given}


@pytest.mark.parametrize('name, key, bad, good', [
    pytest.param('stick_servo', 'position_limit_deg', 30.0, 20.0,
                 marks=_needs_context('stick_servo')),
    pytest.param('stick_servo', 'watchdog_cycles', 501, 50, marks=_needs_context('stick_servo')),
    pytest.param('arm_plant', 'K_c', 2e5, 2500.0, marks=_needs_context('arm_plant')),
    pytest.param('nms_controller', 'dt_n', 0.6, 0.03, marks=_needs_context('nms_controller')),
    pytest.param('pilot_display', 'K_a', 0.001, 3.0, marks=_needs_context('pilot_display')),
])
def test_override_outside_range_is_refused(ros, name, key, bad, good):
    """A parameter override outside the descriptor's range is refused when the node
    declares it (rclpy's InvalidParameterValueException); one inside is taken."""
    spec = NP.SPECS[name][key]
    assert not spec.lo <= bad <= spec.hi and spec.lo <= good <= spec.hi
    with pytest.raises(InvalidParameterValueException, match=key):
        ros.node(name, **{key: bad})
    node = ros.node(name, **{key: good})
    assert node.get_parameter(key).value == good and node.values[key] == good


@pytest.mark.parametrize('name, key, bad, words', [
    pytest.param('stick_servo', 'mode', 'torque',
                 "stick_servo: mode='torque' must be one of admittance, position",
                 marks=_needs_context('stick_servo')),
    pytest.param('recorder', 'storage', 'sqlite3', "recorder: storage='sqlite3' must be one "
                 'of mcap', marks=_needs_context('recorder')),
])
def test_override_outside_choices_is_refused(ros, name, key, bad, words):
    """A string override that is not one of the parameter's choices (which a descriptor
    cannot hold) is refused by the node's validation: a ParamError naming node, key and
    value."""
    with pytest.raises(ParamError) as exc:
        ros.node(name, **{key: bad})
    assert str(exc.value) == words


# ------------------------------------------------------------------------ run control
@pytest.mark.parametrize('name', _by_node(NODE_NAMES))
def test_prepare_answers_armed(ros, name, tmp_path):
    """``prepare`` on /nms/control: the node answers ``armed`` with the run on /nms/status
    (a core node with its core built for the run's ticks and seed, the recorder with its bag
    open); a prepare addressed to other nodes only is ignored; a core node answers ``stop``
    with ``ready`` and drops its core."""
    node = ros.node(name)
    ros.spin_until(lambda: _matched(ros, node), 'control and status to match')
    bag = tmp_path / 'bag'
    run = dict(cmd='prepare', n_ticks=20, seed=7, clock='lockstep', bag=str(bag))
    ros.send(**run, run=3, nodes=['someone_else'])
    ros.send(**run, run=4)
    ros.spin_until(lambda: ros.status_of(name, 'armed', 4), f'{name} armed')
    assert ros.status_of(name, 'armed') == ros.status_of(name, 'armed', 4)  # not run 3
    armed = ros.status_of(name, 'armed', 4)[0]
    assert armed['pid'] == os.getpid()
    if name in CORE_NODES:
        ref = G.make_core(name, default_node_parameters()[name], 20, 7)
        assert type(node.core) is type(ref)
        assert (node.core.run.n_ticks, node.core.run.seed) == (20, 7)
        assert node.core.k == 0
        ros.send(cmd='stop', run=4)
        ros.spin_until(lambda: [s for s in ros.statuses[ros.statuses.index(armed):]
                                if s['node'] == name and s['state'] == 'ready'],
                       f'{name} ready after stop')
        assert node.core is None
    else:  # the bag is open (metadata.yaml is written when it is closed)
        assert bag.is_dir() and not (bag / 'metadata.yaml').exists()
        assert len(list(bag.glob('*.mcap'))) == 1


@pytest.mark.parametrize('name', _by_node(['stick_servo']))
def test_stick_servo_publishes_first_state_on_go(ros, name):
    """On ``go`` (of its run; a go of another run is ignored) the stick reports ``running``
    and publishes state 0, the StickCore's first record bit for bit, and then waits for the
    pilot moment: no second state while two heartbeats pass, each at tick 0."""
    node = ros.node(name)
    ros.listen(STICK_T)
    sub = ros.data_subs[STICK_T]
    ros.spin_until(lambda: _matched(ros, node) and sub.get_publisher_count() >= 1,
                   'control, status and stick state to match')
    ros.send(cmd='prepare', run=0, n_ticks=10, seed=1, clock='lockstep')
    ros.spin_until(lambda: ros.status_of(name, 'armed', 0), 'armed')
    assert ros.data[STICK_T] == []
    # a go for another run is ignored (taken, it would send state 0 a second time)
    ros.send(cmd='go', run=1)
    ros.send(cmd='go', run=0)
    ros.spin_until(lambda: ros.data[STICK_T], 'the first stick state')
    n_status = len(ros.statuses)
    ros.spin_until(lambda: len([s for s in ros.statuses[n_status:] if s['node'] == name
                                and s['state'] == 'running']) >= 2, 'two heartbeats')
    first = G.make_core(name, default_node_parameters()[name], 10, 1).start()
    assert [tp for tp, _ in first] == [STICK_T]
    assert len(ros.data[STICK_T]) == 1
    assert_array_equal(ros.data[STICK_T][0], first[0][1])
    assert ros.data[STICK_T][0][0] == 0.0
    assert all(s['tick'] == 0 for s in ros.status_of(name, 'running', 0))


@pytest.mark.parametrize('name', _by_node(['pilot_display']))
def test_pilot_display_reproduces_reference_and_ignores_the_safe_tail(ros, name):
    """pilot_display fed the reference run's stick states publishes the reference's pilot
    commands and display states bit for bit and reports ``done``; stick states past the
    run's last tick (the stick's safe tail at the end of a real-time run) are dropped: no
    error, no display state for them. (Taken, they overran the core's history: "index 1751
    is out of bounds", every real-time run ended in an abort.)"""
    n, seed = 6, 3
    node = ros.node(name)
    stick = topic_by_name(STICK_T)
    pub = ros.probe.create_publisher(Float64MultiArray, STICK_T, qos(stick.qos))
    encode = MultiArrayEncoder(stick.layout.label, stick.layout.size)
    outputs = [tp.name for tp in TOPICS if tp.publisher == name]
    for topic in outputs:
        ros.listen(topic)
    ros.spin_until(lambda: _matched(ros, node) and pub.get_subscription_count() >= 1
                   and all(s.get_publisher_count() >= 1 for s in ros.data_subs.values()),
                   'control, status, stick state and outputs to match')
    ref = G.reference_simulation(default_node_parameters(), n, seed)
    ros.send(cmd='prepare', run=1, n_ticks=n, seed=seed, clock='lockstep')
    ros.spin_until(lambda: ros.status_of(name, 'armed', 1), 'armed')
    ros.send(cmd='go', run=1)
    ros.spin_until(lambda: ros.status_of(name, 'running', 1), 'running')
    for rec in ref[STICK_T]:
        pub.publish(encode(rec))
    # the status and the data travel on different topics: wait for both
    ros.spin_until(lambda: ros.status_of(name, 'done', 1) and all(
        len(ros.data[tp]) >= len(ref[tp]) for tp in outputs), 'done and every record')
    for topic in outputs:
        assert_array_equal(np.array(ros.data[topic]), ref[topic], err_msg=topic)
    tail = ref[STICK_T][-1].copy()
    tail[STICK_STATE.index['status']] = rt.SAFE_STATE
    h = ref[STICK_T][1][1]
    for k in (n + 1, n + 2):
        tail[0], tail[1] = k, k * h
        pub.publish(encode(tail))
    n_status = len(ros.statuses)

    def after():
        return [s['state'] for s in ros.statuses[n_status:] if s['node'] == name]
    ros.spin_until(lambda: len(after()) >= 3, 'three reports after the tail')
    assert set(after()) == {'done'} and not ros.status_of(name, 'error')
    assert len(ros.data[rt.DISP_T]) == n + 1
