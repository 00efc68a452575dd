"""The node shell around one science core per run: run control, data in and out, status.

Run control (``/nms/control``, JSON): ``prepare`` builds the core for a run (ticks, seed,
clock), each node answers ``armed``; ``go`` starts the data flow; ``stop`` ends the run
(the stick servo first brakes to rest on the wire, see ``stick_servo``); ``shutdown`` ends
the process. A command with a ``nodes`` list is for those nodes only. Status
(``/nms/status``) is published at 10 Hz and on events; the orchestrator treats a node
silent for ``hang_timeout_s`` as hung.
"""

from __future__ import annotations

from collections import deque
import json
import os
import time

import numpy as np
from rclpy.node import Node
from rclpy.qos import ReliabilityPolicy
from std_msgs.msg import Float64MultiArray, String

from nms_msgs_py import CONTROL_TOPIC
from nms_msgs_py.cdr import MultiArrayEncoder, records
from nms_nodes import graph as G
from nms_nodes.graph.roll_tracking import Blocker
from nms_nodes.nodes.diagnostics import GcPauses, page_faults, STALL_S, StallWatch, Stats
from nms_nodes.nodes.process import EXPERIMENT_ENV, exit_deadline, process_nodes, TEARDOWN_S
from nms_nodes.nodes.qos import qos_profile
from nms_nodes.nodes.rt_publish import PublishThread
from nms_nodes.node_params import absent_nodes, graph_of
from nms_nodes.nodes.ros_params import declare_validated
from nms_nodes.nodes.sched import run_priority
from nms_nodes.nodes.state import HEARTBEAT_S, StatusReporter

__all__ = ['core_node', 'CoreNode', 'for_me']


def for_me(cmd: dict, name: str) -> bool:
    """A control command addressed to node ``name`` (no ``nodes`` list: to every node) by
    this node's own orchestrator: a second experiment on the same ROS domain must not
    drive it (a node started by hand takes every command)."""
    own = os.environ.get(EXPERIMENT_ENV)
    if own and cmd.get('experiment') != own:
        return False
    return 'nodes' not in cmd or name in cmd['nodes']


class CoreNode(StatusReporter, Node):
    """A node that runs one science core per run; subclasses set NODE and may pace output.

    ``context`` and ``parameter_overrides`` are rclpy's (a test runs nodes in-process
    with a private context)."""

    NODE = ''
    #: in real time, publish the data from a thread of its own (``rt_publish``) when the
    #: node's loop closes in its process (no input over DDS: the stick servo with a
    #: person's joystick as its guest), so that it never waits on a send. Where the loop
    #: waits for a partner's answer to the very record it sends (a model subject's arm),
    #: the send is on its path anyway, and the hand-over to a thread only added latency:
    #: late ticks in 2 of 5 real-time roll-tracking runs (40, 181) against 1 of 5 (13)
    PUBLISH_OFF_LOOP = False

    def __init__(self, *, context=None, parameter_overrides=None):
        super().__init__(self.NODE, context=context,
                         parameter_overrides=parameter_overrides or [])
        self.values = declare_validated(self, self.NODE)
        self.graph = graph_of(self.values)
        # the other nodes of this process: records between them are handed over in-process
        # (``host``), not subscribed to (a node in a test's process: none)
        self.local_nodes = set(process_nodes()) - {self.NODE}
        self.guests = []      # the nodes this one runs in its own loop (``host``)
        self.served = {}      # topic -> the guests that consume it
        self.to_guest = deque()  # (topic, record, from) still to hand over (``serve``)
        self.serving = False
        # real time: the data go out from a thread of their own, not the loop's (set by a
        # node with PUBLISH_OFF_LOOP at its first real-time run; a guest uses its host's)
        self.writer: PublishThread | None = None
        self.failed = None    # why the core failed (``model_fault``)
        self.host_node = None  # the node whose loop runs this one
        self.published = [tp for tp in self.graph.topics if tp.publisher == self.NODE]
        self.consumed = {tp.name for tp in self.graph.topics if self.NODE in tp.consumers}
        self.inputs = self.input_topics()
        self.pubs = {tp.name: self.create_publisher(Float64MultiArray, tp.name,
                                                    qos_profile(tp.qos))
                     for tp in self.published}
        self.layouts = {tp.name: tp.layout for tp in self.graph.topics}
        self.planned: dict[str, int] = {}  # records of the run by topic (set at prepare)
        # data go as raw CDR both ways: no Python message objects per sample
        self._encode = {tp.name: MultiArrayEncoder(tp.layout.label, tp.layout.size)
                        for tp in self.published}
        self.subs = [self.create_subscription(
            Float64MultiArray, tp.name, self._data_cb(tp.name), qos_profile(tp.qos), raw=True)
            for tp in self.inputs]
        self._init_status()
        self.control_sub = self.create_subscription(String, CONTROL_TOPIC.name, self._control,
                                                    qos_profile(CONTROL_TOPIC.qos))
        self.core = None
        self.finished = False
        self.exit_code = 0
        self.stats = Stats()
        self.gc_pauses = GcPauses()
        # a real-time run's quiet data path: what the executor thread was doing (logged)
        self.stall = StallWatch(lambda: self.state == 'running' and self.core is not None,
                                self.get_logger().warning)
        self.counts: dict[str, int] = {}
        self.blocker = Blocker({}, 0)
        self.sched = 'SCHED_OTHER'
        self.owns_process = False  # set by process.run: then the scheduling is the node's
        self.t_go = 0.0
        self.t_done = 0.0
        self.cpu_go = 0.0
        self.faults_go = (0, 0)
        self.heartbeat = self.create_timer(HEARTBEAT_S, self._heartbeat)
        self.status()  # 'connecting' is reported (and logged) even if the first beat connects

    def input_topics(self) -> list:
        """The topics this node's core is fed (the contract's, for its experiment) over DDS:
        not those of another node of this process."""
        return [tp for tp in self.graph.topics if self.NODE in tp.consumers
                and tp.publisher not in self.local_nodes]

    def host(self, guest: 'CoreNode'):
        """Run ``guest`` (a node of this process) in this node's loop: this node hands it
        the records it consumes (:meth:`take`), its own and the other guests', and feeds
        its own core the guests' answers."""
        self.guests.append(guest)
        guest.host_node = self
        self.served = {tp.name: [g for g in self.guests if g.NODE in tp.consumers]
                       for tp in self.graph.topics}

    def serve(self, out, origin: 'CoreNode | None' = None):
        """The loop's other nodes in this process (``host``: a person's joystick, a model
        subject's arm, controller and pilot): each record as it goes out (``out``, from this
        node or the guest ``origin``) is handed to the guests that consume it, and their
        answers in turn to the guests and to this node's core, so that the loop closes in
        this node's tick with no DDS hop and no other process inside it. Not re-entered: a
        record an answer releases at once waits in ``to_guest`` for the loop below."""
        if not self.guests:
            return
        mine = self.consumed
        self.to_guest.extend((t, r, origin) for t, r in out if self.served.get(t) or (
            origin is not None and t in mine))
        if self.serving:
            return
        self.serving = True
        try:
            while self.to_guest and self.core is not None:
                self.stall.beat()  # the loop's own input: its guests' answers, each tick
                # a lock-step loop holds the executor for as long as the recorder lets it
                # run ahead: the host's duties of an executor return (its status, the
                # stick's e-stop port) are done from here meanwhile (in real time the
                # executor returns every tick)
                if self.lockstep_loop():
                    if time.monotonic() - self._last_status > HEARTBEAT_S:
                        self._heartbeat()
                    self.serve_poll()
                topic, rec, origin = self.to_guest.popleft()
                if origin is not None and topic in mine and self.feed(topic, [rec]) is None:
                    return  # (this node's fault: its safe state, in feed)
                for guest in self.served.get(topic, ()):
                    if guest is origin:
                        continue
                    answers = guest.take(topic, rec)
                    if guest.failed and guest.core is None:
                        self.guest_failed(guest)
                        return
                    self.to_guest.extend(
                        (t, r, guest) for t, r in answers
                        if self.served.get(t) or t in mine)
        finally:
            self.serving = False

    def serve_poll(self):
        """Hook: run in :meth:`serve`'s loop, between records (the stick: its e-stop port)."""

    def guest_failed(self, guest: 'CoreNode'):
        """Hook: the guest ``guest``'s core failed in this node's loop: so does this run."""
        self.model_fault(guest.failed)

    def _viewers(self, topic: str) -> int:
        """Best-effort readers of ``topic`` in the graph: viewers, never a consumer."""
        return sum(1 for info in self.get_subscriptions_info_by_topic(topic)
                   if info.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT)

    def take(self, topic: str, rec: np.ndarray) -> list:
        """A guest's data path: the host's record ``rec`` on ``topic``, handed over in the
        host's loop; the guest's core answers, its records are published (for the recorder
        and the viewers) and returned to the host."""
        if self.core is None:
            return []
        out = self.feed(topic, [rec]) or []
        # a lock-step loop in one process holds the executor for as long as the recorder
        # lets it run ahead: a guest also reports from its data path (as _data_cb does)
        if self.lockstep_loop() and time.monotonic() - self._last_status > HEARTBEAT_S:
            self._heartbeat()
        return out

    def lockstep_loop(self) -> bool:
        """A lock-step run is going (its loop, in one process, may hold the executor)."""
        return bool(self.run) and self.run.get('clock') != 'realtime'

    def core_kw(self) -> dict:
        """Hook: what the core needs beyond the parameters (the EMG node: its source)."""
        return {}

    def status_tick(self):
        return getattr(self.core, 'tick', getattr(self.core, 'k', None))

    def destroy_node(self):
        if self.writer is not None:  # sends what is queued, before the publishers go
            self.writer.close()
            self.writer = None
        self.gc_pauses.close()
        self.stall.close()
        super().destroy_node()

    # ------------------------------------------------------------------ status
    def _matched(self) -> bool:
        absent = absent_nodes(self.values) | self.local_nodes  # (local: not over DDS)
        # every consumer and the recorder matched on this side too: a reader that has seen
        # this writer while this writer has not seen it yet misses the first records (a
        # pilot display got tick 12 first). Viewers (best effort: the display node, a
        # tool) count apart, or they could stand in for a consumer not matched yet
        ok = all(self.pubs[tp.name].get_subscription_count()
                 >= len(set(tp.consumers) - absent) + 1 + self._viewers(tp.name)
                 for tp in self.published)
        # an absent node's topic has no publisher yet (a replay's player starts with the run)
        ok = ok and all(s.get_publisher_count() >= 1 for s, tp in zip(self.subs, self.inputs)
                        if tp.publisher not in absent)
        return ok and self.control_sub.get_publisher_count() >= 1 \
            and self.status_pub.get_subscription_count() >= 1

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
        if not isinstance(cmd, dict) or not for_me(cmd, self.NODE):
            return
        op = cmd.get('cmd')
        if op == 'prepare':
            self.run = cmd
            self.failed = None
            self.core = G.make_core(self.NODE, self.values, int(cmd['n_ticks']),
                                    int(cmd['seed']), cmd.get('trial'), **self.core_kw())
            self.stats = Stats()
            if self.PUBLISH_OFF_LOOP and self.writer is None and not self.inputs \
                    and cmd.get('clock') == 'realtime':
                self.writer = PublishThread(f'{self.NODE}-publish')
            if self.owns_process:
                self.sched = run_priority(self.NODE, cmd, self.sched,
                                          loop=self.NODE in self.graph.realtime_nodes)
            elif self.host_node is not None:
                self.sched = f'in the {self.host_node.NODE} process'
            self.counts = {tp.name: 0 for tp in self.published}
            self.planned = {tp.name: tp.records_per_run(int(cmd['n_ticks']))
                            for tp in self.graph.topics}
            self.planned.update({k: int(n) for k, n in cmd.get('planned', {}).items()})
            self.blocker = Blocker({k: int(b) for k, b in cmd.get('blocks', {}).items()},
                                   int(cmd['n_ticks']), self.planned)
            self.prepare(cmd)
            self.status('armed')
        elif op == 'go' and self.run and cmd.get('run') == self.run['run']:
            self.t_go = time.monotonic()
            self.cpu_go = time.process_time()
            self.faults_go = page_faults()
            self.gc_pauses.reset()
            self._arm_stall_watch()
            self.status('running')
            self.go(cmd)
            self._check_done()
        elif op == 'stop':
            self.stop_run(cmd)
        elif op == 'ping':
            self.answer_ping(cmd)
        elif op == 'shutdown':
            self.finished = True
            exit_deadline(self, TEARDOWN_S)
        elif op == 'pause' and self.run and cmd.get('run') == self.run['run'] \
                and hasattr(self.core, 'pause'):
            self.core.pause(bool(cmd.get('on')))  # within a run (the virtual limb's trials)

    def prepare(self, cmd: dict):
        """Hook: per-run set-up beyond the core (e.g. pacing)."""

    def _arm_stall_watch(self):
        """In real time, a node fed every tick or block watches for a gap longer than
        ``STALL_S`` past its inputs' longest block (lock-step waits for the slowest node)."""
        self.stall.disarm()
        self.stall.reset()
        if self.run.get('clock') != 'realtime' or not (self.inputs or self.guests):
            return
        blocks = self.run.get('blocks', {})
        block = max((int(blocks.get(tp.name, 1)) for tp in self.inputs), default=1)
        self.stall.arm(STALL_S + block / float(self.values.get('rate_hz', 500.0)))

    def go(self, cmd: dict):
        if hasattr(self.core, 'start'):
            out = self.core.start()
            self.emit(out)
            if self.host_node is not None:  # to the other nodes of the host's loop
                self.host_node.serve(out, origin=self)

    def stop_run(self, cmd: dict):
        """The run is stopped (aborted by the orchestrator, or after it ended)."""
        self.core, self.run = None, None
        self.stall.disarm()
        if self.state != 'error':
            self.status('ready')

    def _data_cb(self, topic: str):
        layout = self.layouts[topic]

        def cb(raw: bytes):
            self.stall.beat()
            if self.core is None:
                return
            out = self.feed(topic, records(raw, layout.label, layout.size))
            if out is None:
                return
            if self.host_node is not None:  # a guest fed over DDS (its partner elsewhere)
                self.host_node.serve(out, origin=self)
            # under lock-step load the executor serves timers late (seconds): a busy node
            # also reports from its data path, so supervision sees it alive
            if time.monotonic() - self._last_status > HEARTBEAT_S:
                self._heartbeat()
        return cb

    def feed(self, topic: str, recs) -> list | None:
        """The core's data path: records on ``topic`` to the core (each past ``received``;
        none past the run's last tick), its answers published and returned; None if the
        core failed (the run ends, ``model_fault``)."""
        t0 = time.perf_counter()
        try:
            out = []
            planned = self.planned.get(topic, 0)
            for rec in recs:
                # past the run's last tick: the stick's safe samples, not for the cores
                if rec[0] >= planned or not self.received(topic, rec := rec.copy()):
                    continue
                out += self.core.offer(topic, rec)
        except Exception as exc:  # a lost/reordered sample, a model fault, a device lost
            self.model_fault(f'{self.NODE}: {exc}')
            return None
        self.stats.add(time.perf_counter() - t0)
        self.emit(out)
        self._check_done()
        return out

    def model_fault(self, reason: str):
        """The core failed (a lost record, a model fault): the run ends with an error."""
        self.failed = reason
        self.stall.disarm()
        self.status('error', reason=reason)
        self.core = None

    def received(self, topic: str, rec: np.ndarray) -> bool:
        """Hook: a record arrived (before the core sees it); False drops it."""
        return True

    def emit(self, out):
        """Publish records; a topic with a block size > 1 goes out in blocks of that many
        (and with its last record), see ``roll_tracking.block_sizes``."""
        for topic, rec in out:
            self.write_records(topic, self.blocker.add(topic, rec))

    def write_records(self, topic: str, recs: list):
        """Send ``recs`` (none, one, or a block) as one message."""
        if len(recs) == 1:
            self.publish(topic, recs[0])
        elif recs:
            self.write(topic, self._encode[topic](np.stack(recs)))
            self.counts[topic] += len(recs)

    def publish(self, topic: str, rec: np.ndarray):
        self.write(topic, self._encode[topic](rec))
        self.counts[topic] += 1

    def publish_thread(self) -> PublishThread | None:
        """The publish thread of this node or its host, if any."""
        return self.writer or (self.host_node.writer if self.host_node else None)

    def write(self, topic: str, raw: bytes, mark: dict | None = None):
        """Send a serialized record: from the publish thread if there is one (this node's
        or its host's; ``mark``: see ``PublishThread.put``; a marked record, a safe sample,
        goes ahead of the other topics' queued records), else in this call."""
        writer = self.publish_thread()
        if writer is not None:
            writer.put(self.pubs[topic], raw, mark, urgent=mark is not None)
            return
        if mark is not None:
            mark['call_ns'] = time.time_ns()
        self.pubs[topic].publish(raw)
        if mark is not None:
            mark['done_ns'] = time.time_ns()
            mark['event'].set()

    def done_stats(self) -> dict:
        wall = max(self.t_done - self.t_go, 1e-9)
        cpu = time.process_time() - self.cpu_go
        return {**self.stats.as_dict(), 'wall_s': wall, 'cpu_s': cpu,
                'cpu_percent': 100.0 * cpu / wall, 'published': dict(self.counts),
                'scheduling': self.sched,
                # page faults in the run: a major one is a disk read inside a tick
                'page_faults': dict(zip(('major', 'minor'), np.subtract(
                    page_faults(), self.faults_go).tolist())),
                'gc': self.gc_pauses.as_dict(), 'stalls': self.stall.as_dict(),
                **({'publish_thread': self.writer.stats()} if self.writer else {})}

    def _check_done(self):
        if self.core is not None and self.core.done and self.state == 'running' \
                and self.output_flushed():
            self.t_done = time.monotonic()
            self.stall.disarm()
            if self.end_run():
                self.status('done', stats=self.done_stats())

    def end_run(self) -> bool:
        """Hook: the run's last step is done; False defers 'done' (the stick servo first
        brakes to rest on the wire and reports done itself)."""
        return True

    def output_flushed(self) -> bool:
        return True


def core_node(name: str):
    """(node class, process entry ``main(args=None)``) of a node that is its core and
    nothing more (the arm plant, the controller, the pilot/display): one per process."""
    import sys
    from nms_nodes.nodes.process import run
    cls = type(''.join(w.title() for w in name.split('_')) + 'Node', (CoreNode,),
               {'NODE': name, '__doc__': f'``{name}``: the node around its core.',
                '__module__': f'nms_nodes.nodes.{name}'})

    def main(args=None):
        sys.exit(run(cls, args))
    return cls, main
