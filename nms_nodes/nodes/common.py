"""Shared node shell: parameters from descriptors, run control, status, message conversion.

Run control (``/nms/control``, JSON): ``prepare`` builds the core for a run (ticks, seed,
clock), each node answers ``armed``; ``go`` starts the data flow; ``stop`` drops the run;
``shutdown`` ends the process. Status (``/nms/status``) is published at 10 Hz and on
events; the orchestrator treats a node silent for ``hang_timeout_s`` as hung.
"""

from __future__ import annotations

import faulthandler
import gc
import json
import math
import os
import resource
import signal
import sys
import threading
import time

import numpy as np
import rclpy
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType)
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray, String

from nms_msgs_py import CONTROL_TOPIC, STATUS_TOPIC, TOPICS
from nms_msgs_py.cdr import MultiArrayEncoder, records
from nms_msgs_py.contract import QosSpec
from nms_nodes import graph as G
from nms_nodes import node_params as NP
from nms_nodes.graph.roll_tracking import Blocker

#: SCHED_FIFO rank above ``rt_priority``: the pace-maker first, then the other end of the
#: sample-accurate stick-arm exchange; controller and pilot have ticks of lead to spare. At
#: one priority a tick waited whenever both cores ran other loop nodes (FIFO peers do not
#: preempt each other).
RT_RANK = {'stick_servo': 2, 'arm_plant': 1}
HEARTBEAT_S = 0.1  # status period; the orchestrator aborts after hang_timeout_s (0.8 s)
TEARDOWN_S = 3.0   # longest a node may take to destroy its ROS objects after its last run

_TYPES = {
    'double': ParameterType.PARAMETER_DOUBLE, 'int': ParameterType.PARAMETER_INTEGER,
    'bool': ParameterType.PARAMETER_BOOL, 'string': ParameterType.PARAMETER_STRING,
    'double[]': ParameterType.PARAMETER_DOUBLE_ARRAY,
    'int[]': ParameterType.PARAMETER_INTEGER_ARRAY,
}


def qos_profile(spec: QosSpec) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=spec.depth,
        reliability=(ReliabilityPolicy.RELIABLE if spec.reliability == 'reliable'
                     else ReliabilityPolicy.BEST_EFFORT),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if spec.durability == 'transient_local'
                    else DurabilityPolicy.VOLATILE))


def descriptor(spec: NP.Spec) -> ParameterDescriptor:
    d = ParameterDescriptor(type=_TYPES[spec.type], description=spec.doc, read_only=True)
    if spec.type == 'double' and spec.lo is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(spec.lo),
                                                     to_value=float(spec.hi), step=0.0)]
    elif spec.type == 'int' and spec.lo is not None:
        d.integer_range = [IntegerRange(from_value=int(spec.lo), to_value=int(spec.hi), step=1)]
    if spec.choices:
        d.additional_constraints = 'one of: ' + ', '.join(spec.choices)
    return d


def realtime_priority(priority: int) -> str:
    """Put every thread of this process (the executor and Fast DDS' receive threads) under
    SCHED_FIFO at ``priority`` (0: back to SCHED_OTHER). Returns what was done; where the
    system does not allow it (no CAP_SYS_NICE / rtprio limit) the run goes on without."""
    policy = os.SCHED_FIFO if priority > 0 else os.SCHED_OTHER
    try:
        for tid in os.listdir('/proc/self/task'):
            os.sched_setscheduler(int(tid), policy, os.sched_param(max(priority, 0)))
    except (OSError, AttributeError) as exc:
        return f'not permitted ({exc.__class__.__name__}: {exc})'
    return f'SCHED_FIFO {priority}' if priority > 0 else 'SCHED_OTHER'


def _faults() -> tuple[int, int]:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_majflt, r.ru_minflt


def log_transition(node, body: dict):
    """Log a change of the node's state to its log (the status topic, recorded in every
    bag, carries each state anyway)."""
    if body['state'] != getattr(node, '_logged_state', None):
        why = f': {body["reason"]}' if 'reason' in body else ''
        node.get_logger().info(f'state {getattr(node, "_logged_state", None)} -> '
                               f'{body["state"]} (run {body["run"]}){why}')
        node._logged_state = body['state']


class _Stats:
    """Running statistics of per-step compute time (s)."""

    def __init__(self):
        self.n, self.total, self.max = 0, 0.0, 0.0

    def add(self, dt: float):
        self.n += 1
        self.total += dt
        self.max = max(self.max, dt)

    def as_dict(self):
        return {'steps': self.n, 'compute_mean_us': 1e6 * self.total / max(self.n, 1),
                'compute_max_us': 1e6 * self.max}


class _GcPauses:
    """Pauses of Python's cyclic garbage collector, per generation (a real-time loop must
    know whether the GC, rather than the middleware, made a cycle late)."""

    def __init__(self):
        self.t0 = 0.0
        self.reset()
        gc.callbacks.append(self._cb)

    def reset(self):
        self.count = [0, 0, 0]
        self.max_ms = [0.0, 0.0, 0.0]

    def _cb(self, phase, info):
        if phase == 'start':
            self.t0 = time.perf_counter()
            return
        g = info['generation']
        self.count[g] += 1
        self.max_ms[g] = max(self.max_ms[g], 1e3 * (time.perf_counter() - self.t0))

    def as_dict(self):
        return {'collections': list(self.count), 'max_pause_ms': list(self.max_ms)}


class CoreNode(Node):
    """A node that runs one science core per run; subclasses set NODE and may pace output."""

    NODE = ''

    def __init__(self):
        super().__init__(self.NODE)
        self.values = self._declare()
        self.published = [tp for tp in TOPICS if tp.publisher == self.NODE]
        self.inputs = [tp for tp in TOPICS if self.NODE in tp.consumers]
        self.pubs = {tp.name: self.create_publisher(Float64MultiArray, tp.name,
                                                    qos_profile(tp.qos))
                     for tp in self.published}
        self.layouts = {tp.name: tp.layout for tp in TOPICS}
        # data go as raw CDR both ways: no Python message objects per sample
        self._encode = {tp.name: MultiArrayEncoder(tp.layout.label, tp.layout.size)
                        for tp in self.published}
        self.subs = [self.create_subscription(
            Float64MultiArray, tp.name, self._data_cb(tp.name), qos_profile(tp.qos), raw=True)
            for tp in self.inputs]
        self.status_pub = self.create_publisher(String, STATUS_TOPIC.name,
                                                qos_profile(STATUS_TOPIC.qos))
        self.control_sub = self.create_subscription(String, CONTROL_TOPIC.name, self._control,
                                                    qos_profile(CONTROL_TOPIC.qos))
        self.core = None
        self.run = None
        self.state = 'connecting'
        self.finished = False
        self.exit_code = 0
        self.stats = _Stats()
        self.gc_pauses = _GcPauses()
        self.counts: dict[str, int] = {}
        self.blocker = Blocker({}, 0)
        self.sched = 'SCHED_OTHER'
        self.t_go = 0.0
        self.t_done = 0.0
        self.cpu_go = 0.0
        self.faults_go = (0, 0)
        self._last_status = 0.0
        self.heartbeat = self.create_timer(HEARTBEAT_S, self._heartbeat)
        self.status()  # 'connecting' is reported (and logged) even if the first beat connects

    # ------------------------------------------------------------------ parameters
    def _declare(self) -> dict:
        from nms_nodes.config import default_node_parameters
        specs = NP.SPECS[self.NODE]
        defaults = default_node_parameters()[self.NODE]
        values = {}
        for key, spec in specs.items():
            self.declare_parameter(key, defaults[key], descriptor=descriptor(spec))
            values[key] = self.get_parameter(key).value
        return NP.validate(self.NODE, {k: (list(v) if isinstance(v, (list, tuple))
                                              or hasattr(v, 'tolist') else v)
                                       for k, v in values.items()})

    # ------------------------------------------------------------------ status
    def _matched(self) -> bool:
        ok = all(self.pubs[tp.name].get_subscription_count() >= len(tp.consumers) + 1
                 for tp in self.published)
        ok = ok and all(s.get_publisher_count() >= 1 for s in self.subs)
        return ok and self.control_sub.get_publisher_count() >= 1 \
            and self.status_pub.get_subscription_count() >= 1

    def status(self, state: str | None = None, **extra):
        if state:
            self.state = state
        if state == 'error' and 'reason' in extra:
            self.reason = extra['reason']  # repeated by every heartbeat while in error
        body = {'node': self.NODE, 'state': self.state, 'pid': os.getpid(),
                'run': self.run['run'] if self.run else None,
                'tick': getattr(self.core, 'k', None), **extra}
        if self.state == 'error':
            body.setdefault('reason', getattr(self, 'reason', f'{self.NODE}: error'))
        log_transition(self, body)
        self.status_pub.publish(String(data=json.dumps(body)))
        self._last_status = time.monotonic()

    def _heartbeat(self):
        if self.state == 'connecting' and self._matched():
            self.state = 'ready'
        self.status()

    # ------------------------------------------------------------------ run control
    def _control(self, msg: String):
        try:
            cmd = json.loads(msg.data)
        except ValueError:
            self.get_logger().error(f'bad control message {msg.data!r}')
            return
        op = cmd.get('cmd')
        if op == 'prepare':
            self.run = cmd
            self.core = G.make_core(self.NODE, self.values, int(cmd['n_ticks']),
                                     int(cmd['seed']))
            self.stats = _Stats()
            prio = int(cmd.get('rt_priority', 0)) if cmd.get('clock') == 'realtime' else 0
            prio = prio and prio + RT_RANK.get(self.NODE, 0)
            if prio or self.sched != 'SCHED_OTHER':
                self.sched = realtime_priority(prio)
            self.counts = {tp.name: 0 for tp in self.published}
            self.blocker = Blocker({k: int(b) for k, b in cmd.get('blocks', {}).items()},
                                   int(cmd['n_ticks']))
            self.prepare(cmd)
            self.status('armed')
        elif op == 'go' and self.run and cmd.get('run') == self.run['run']:
            self.t_go = time.monotonic()
            self.cpu_go = time.process_time()
            self.faults_go = _faults()
            self.gc_pauses.reset()
            self.status('running')
            self.go(cmd)
            self._check_done()
        elif op == 'stop':
            self.core, self.run = None, None
            if self.state != 'error':
                self.status('ready')
        elif op == 'shutdown':
            self.finished = True
            exit_deadline(self, TEARDOWN_S)

    def prepare(self, cmd: dict):
        """Hook: per-run set-up beyond the core (e.g. pacing)."""

    def go(self, cmd: dict):
        if hasattr(self.core, 'start'):
            self.emit(self.core.start())

    def _data_cb(self, topic: str):
        layout = self.layouts[topic]

        def cb(raw: bytes):
            if self.core is None:
                return
            t0 = time.perf_counter()
            try:
                out = []
                for rec in records(raw, layout.label, layout.size):
                    rec = rec.copy()
                    self.received(topic, rec)
                    out += self.core.offer(topic, rec)
            except Exception as exc:  # a lost/reordered sample or a model fault ends the run
                self.status('error', reason=f'{self.NODE}: {exc}')
                self.core = None
                return
            self.stats.add(time.perf_counter() - t0)
            self.emit(out)
            self._check_done()
            # under lock-step load the executor serves timers late (seconds): a busy node
            # also reports from its data path, so supervision sees it alive
            if time.monotonic() - self._last_status > HEARTBEAT_S:
                self._heartbeat()
        return cb

    def received(self, topic: str, rec: np.ndarray):
        """Hook: a record arrived (before the core sees it)."""

    def emit(self, out):
        """Publish records; a topic with a block size > 1 goes out in blocks of that many
        (and with its last record), see ``roll_tracking.block_sizes``."""
        for topic, rec in out:
            ready = self.blocker.add(topic, rec)
            if len(ready) == 1:
                self.publish(topic, ready[0])
            elif ready:
                self.pubs[topic].publish(self._encode[topic](np.stack(ready)))
                self.counts[topic] += len(ready)

    def publish(self, topic: str, rec: np.ndarray):
        self.pubs[topic].publish(self._encode[topic](rec))
        self.counts[topic] += 1

    def done_stats(self) -> dict:
        wall = max(self.t_done - self.t_go, 1e-9)
        cpu = time.process_time() - self.cpu_go
        return {**self.stats.as_dict(), 'wall_s': wall, 'cpu_s': cpu,
                'cpu_percent': 100.0 * cpu / wall, 'published': dict(self.counts),
                'scheduling': self.sched,
                # page faults in the run: a major one is a disk read inside a tick
                'page_faults': dict(zip(('major', 'minor'), np.subtract(
                    _faults(), self.faults_go).tolist())),
                'gc': self.gc_pauses.as_dict()}

    def _check_done(self):
        if self.core is not None and self.core.done and self.state == 'running' \
                and self.output_flushed():
            self.t_done = time.monotonic()
            self.end_run()
            self.status('done', stats=self.done_stats())

    def end_run(self):
        """Hook: the run's last step is done (e.g. the stick goes to its safe state)."""

    def output_flushed(self) -> bool:
        return True


def exit_deadline(node, seconds: float):
    """End the process ``seconds`` from now whatever it is doing (once armed, for good).

    rclpy with Fast DDS can deadlock in its teardown now and then (seen twice in ~30 full
    test runs: SIGINT and SIGTERM no longer reached Python, the orchestrator had to SIGKILL).
    Armed when the orchestrator asks for shutdown, with the work done: a stuck process logs
    its Python stack to its log (faulthandler's own thread, no GIL needed) and exits with
    its own exit code. If the stuck call holds the GIL, that exit cannot run either; SIGALRM
    (no Python handler: the kernel ends the process) is the last resort.
    """
    if getattr(node, '_exit_timer', None) is not None:
        return
    faulthandler.dump_traceback_later(seconds, exit=False)
    node._exit_timer = threading.Timer(seconds + 0.5, lambda: os._exit(node.exit_code))
    node._exit_timer.daemon = True
    node._exit_timer.start()
    signal.alarm(math.ceil(seconds) + 2)


def run(node_cls, args=None) -> int:
    """Process entry: init, build the node (parameter errors: one line, returns 2), spin
    until ``node.finished``; ``node.on_exit()`` (if any) runs before the node is destroyed,
    then the process ends with the node's exit code (``os._exit``, see below)."""
    rclpy.init(args=args)
    try:
        node = node_cls()
    except Exception as exc:  # rclpy raises its own types for bad parameter overrides
        print(f'{node_cls.NODE}: {exc}'.splitlines()[0], file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    from rclpy.experimental import EventsExecutor
    executor = EventsExecutor()
    executor.add_node(node)
    try:
        # EventsExecutor.spin() without timeout ignores SIGINT (ROS2_NOTES): spin_once loop.
        # a node may pace itself off the executor's own wait (the stick servo in real
        # time): ``wait_s()`` bounds the wait, ``after_wait()`` runs after each return
        wait_s = getattr(node, 'wait_s', lambda: 0.1)
        after_wait = getattr(node, 'after_wait', lambda: None)
        while rclpy.ok() and not node.finished:
            executor.spin_once(timeout_sec=wait_s())
            after_wait()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if hasattr(node, 'on_exit'):
            node.on_exit()
        exit_deadline(node, TEARDOWN_S)
        node.destroy_node()
        rclpy.try_shutdown()
    # Leave without Python destroying rclpy's remaining objects: one such destructor (an
    # event handler's, as run() returned) deadlocked with the GIL held, in a recorder
    # whose bag was already closed.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(node.exit_code)
