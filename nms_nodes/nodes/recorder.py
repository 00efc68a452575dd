"""``recorder``: writes every nms topic of a run into a rosbag2 bag (MCAP storage).

Raw CDR from the subscriptions goes straight into ``rosbags``' writer (no deserialisation);
the ticks of the records in each message (one, or a block) are read from the bytes to
count lost, duplicated and reordered records. When every data topic has delivered the
records the run planned, the recorder reports ``complete`` and goes on recording (the
stick's safe-state samples after the last tick); it closes the bag (metadata.yaml written)
on the orchestrator's ``close``, on ``shutdown`` or when its process ends. MCAP chunks are
kept small so a killed recorder loses little (see ``nms bag repair``). In lock-step it
publishes its progress, by which the stick servo paces the graph (``LOCKSTEP_WINDOW``).

Log times. A real-time run's messages are logged at their arrival (the wall clock, which is
the simulation's clock there). A lock-step run's are logged on its simulation time, as
rosbag2 records under ``use_sim_time``, so that Foxglove or PlotJuggler plot the run as it
happened: the axis starts at the epoch, the wall clock when the recorder opened the bag
(``prepare``; so the bags of a session start in the order they were run), and a data
message is logged at epoch + ``t`` of its first record. Messages without a simulation time
(control, status, e-stop) are logged at epoch + the ``t`` of the latest stick state
received (the pace-maker's tick: how far the graph had got when they arrived), everything
before the first stick state at the epoch. The recorder writes ``/clock``
(``rosgraph_msgs/msg/Clock``, the same epoch + t) every ``1 / SIM_CLOCK_HZ`` s of simulated
time up to the latest stick state; nothing is published on ``/clock``. The bag's
``custom_data`` says which: ``nms.log_time`` is ``simulation`` (with ``nms.sim_epoch_ns``)
or ``wall_clock``. Each connection carries the QoS its topic is offered with
(``offered_qos_profiles``, from the topic contract), so tools replay it as it was offered.
"""

from __future__ import annotations

import json
import math
import sys
import time

from rclpy.node import Node
from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness, QosReliability,
                                QosTime)
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores
from std_msgs.msg import Float64MultiArray, Int64, String

from nms_msgs_py import (CONTROL_TOPIC, ESTOP_TOPIC, EXPERIMENTER_TOPIC, RECORDER_PROGRESS_TOPIC,
                         STATUS_TOPIC)
from nms_msgs_py.cdr import records
from nms_msgs_py.contract import QosSpec
from nms_nodes import node_params as NP
from nms_nodes.errors import CdrError
from nms_nodes.nodes.core_node import for_me
from nms_nodes.nodes.process import exit_deadline, run, TEARDOWN_S
from nms_nodes.nodes.qos import qos_profile
from nms_nodes.nodes.ros_params import declare
from nms_nodes.nodes.sched import batch_priority, LOCKSTEP_NICE
from nms_nodes.nodes.state import HEARTBEAT_S, StatusReporter

__all__ = ['CLOCK_QOS', 'CLOCK_TOPIC', 'flush_bag', 'offered_qos', 'open_bag', 'RecorderNode',
           'SIM_CLOCK_HZ']

FLUSH_S = 0.25  # MCAP chunk period: what a SIGKILL can lose
PROGRESS_EVERY = 64  # ticks between progress reports (lock-step pacing)
CLOSE_WAIT_S = 1.0   # longest wait for the records a close names
RECORDED = (CONTROL_TOPIC, STATUS_TOPIC, ESTOP_TOPIC, EXPERIMENTER_TOPIC)  # and the data
CLOCK_TOPIC = '/clock'
CLOCK_TYPE = 'rosgraph_msgs/msg/Clock'
SIM_CLOCK_HZ = 100  # /clock messages per simulated second (lock-step bags)
_INFINITE = QosTime(0, 0)  # rmw's "default" duration: no deadline, lifespan or lease


def offered_qos(spec: QosSpec) -> Qos:
    """The rosbag2 ``offered_qos_profiles`` entry of a topic the contract offers as ``spec``."""
    return Qos(QosHistory.KEEP_LAST, spec.depth,
               QosReliability.RELIABLE if spec.reliability == 'reliable'
               else QosReliability.BEST_EFFORT,
               QosDurability.TRANSIENT_LOCAL if spec.durability == 'transient_local'
               else QosDurability.VOLATILE,
               _INFINITE, _INFINITE, QosLiveliness.AUTOMATIC, _INFINITE, False)


#: ``/clock`` as ROS offers it (rclcpp's ClockQoS: keep last 1, best effort).
CLOCK_QOS = offered_qos(QosSpec('best_effort', 'volatile', 1))


def open_bag(path) -> Writer:
    """A rosbag2 (version 9) bag with MCAP storage at ``path`` (which must not exist), open."""
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    return writer


def flush_bag(writer: Writer | None):
    """Close the MCAP chunk in memory and flush it to the file: what a SIGKILL loses is
    what came since (see ``nms bag repair``)."""
    storage = getattr(writer, 'storage', None)
    if storage is not None and storage.chunk.msgs:
        storage.close_chunk()
        storage.bio.flush()


class _TopicLog:
    """Accounting of one data topic: records are counted by their ticks."""

    def __init__(self, planned: int, per_tick: int = 1):
        self.planned = planned
        self.per_tick = per_tick  # records per servo tick (the raw EMG: several)
        self.count = 0         # records received
        self.messages = 0      # messages received (a message holds one record or a block)
        self.next_tick = 0
        self.gaps = 0          # ticks never received, though later ones were (lost)
        self.reordered = 0     # ticks older than one already seen
        self.after_plan = 0    # records past the run's last tick (the stick's safe tail)
        self.bytes = 0
        self.first_ns = None
        self.last_ns = None

    def add(self, tick: int, now: int):
        self.count += 1
        self.first_ns = self.first_ns or now
        self.last_ns = now
        if tick >= self.planned:
            self.after_plan += 1
        if tick >= self.next_tick:
            self.gaps += tick - self.next_tick
            self.next_tick = tick + 1
        else:
            self.reordered += 1
            self.gaps -= 1  # it was counted as lost when the gap opened

    @property
    def ticks(self) -> int:
        """Servo ticks recorded without a gap."""
        return self.next_tick // self.per_tick

    @property
    def complete(self) -> bool:
        return self.next_tick >= self.planned

    def as_dict(self):
        wall = ((self.last_ns or 0) - (self.first_ns or 0)) * 1e-9
        in_plan = self.count - self.after_plan
        return {'count': self.count, 'expected': self.planned, 'messages': self.messages,
                'lost': self.gaps,
                # planned records never produced: the run stopped before their ticks
                'not_produced': max(self.planned - in_plan - self.gaps, 0),
                'gaps': self.gaps, 'reordered': self.reordered,
                'after_plan': self.after_plan, 'bytes': self.bytes,
                'wall_rate_hz': (self.count - 1) / wall if wall > 0 else None}


class RecorderNode(StatusReporter, Node):
    NODE = 'recorder'

    def __init__(self, *, context=None, parameter_overrides=None):
        super().__init__(self.NODE, context=context,
                         parameter_overrides=parameter_overrides or [])
        defaults = NP.own_defaults(self.NODE)
        values = NP.validate(self.NODE, {k: declare(self, k, defaults[k], spec)
                                         for k, spec in NP.SPECS[self.NODE].items()})
        graph = NP.graph_of(values)
        self.pace_topic = graph.pace_topic
        absent = NP.absent_nodes(values)  # a replay's: no such topics
        self.topics = tuple(tp for tp in graph.topics if tp.publisher not in absent)
        # the progress (and the lock-step window) is the cores' ticks: the display's frames
        # are not paced by the graph's ticks
        self.paced = {tp.name for tp in self.topics if tp.publisher in graph.core_nodes}
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self._Clock = self.typestore.types[CLOCK_TYPE]
        self._Time = self.typestore.types['builtin_interfaces/msg/Time']
        self._init_status()
        self.progress_pub = self.create_publisher(Int64, RECORDER_PROGRESS_TOPIC.name,
                                                  qos_profile(RECORDER_PROGRESS_TOPIC.qos))
        self.subs = []
        for tp in self.topics + RECORDED:
            msg_cls = Float64MultiArray if tp.layout is not None else String
            self.subs.append(self.create_subscription(
                msg_cls, tp.name, self._cb(tp), qos_profile(tp.qos), raw=True))
        self.writer = None
        self.conns = {}
        self.sim = False        # this run's bag is logged on simulation time (lock-step)
        self.epoch_ns = 0       # the simulation time axis' origin (wall clock, ns)
        self.sim_ns = 0         # latest stick state's t (ns of simulated time)
        self.next_clock_ns = 0  # simulated time of the next /clock message
        self.logs: dict[str, _TopicLog] = {}
        self.progress_sent = 0
        self.sched = 'SCHED_OTHER'
        self.owns_process = False
        self.closing = None  # (reason, {topic: last tick to wait for}, monotonic deadline)
        self.finished = False
        self.exit_code = 0
        self.create_timer(HEARTBEAT_S, self._heartbeat)
        # Close MCAP chunks often (rosbags closes them at 1 MiB, ~2 s here): a recorder
        # killed with SIGKILL then loses at most the last 0.25 s (nms bag repair).
        self.create_timer(FLUSH_S, self._flush_and_close)
        self._last_flush = 0.0
        self.status()  # 'connecting' is reported (and logged) even if the first beat connects

    def status_tick(self):
        return self._progress()

    def _progress(self):
        return min((lg.ticks for tp, lg in self.logs.items() if tp in self.paced),
                   default=None)

    def _heartbeat(self):
        if self.state == 'connecting':
            n = len(self.topics)
            pubs = [s.get_publisher_count() for s in self.subs[:n]]
            if all(c >= 1 for c in pubs) and self.subs[n].get_publisher_count():
                self.state = 'ready'
        self.status()

    def _flush_and_close(self):
        self._flush()
        self._close_when_complete()

    def _close_when_complete(self):
        """A requested close waits for the last records named (the stick's braking, which
        travels on its own topic while the close command travels on another)."""
        if self.closing is None:
            return
        reason, wait_for, deadline = self.closing
        if time.monotonic() > deadline or all(
                self.logs[tp].next_tick > int(k) for tp, k in wait_for.items() if tp in self.logs):
            self.closing = None
            self._close(aborted=reason)
            self.state = 'ready'

    def _flush(self):
        self._last_flush = time.monotonic()
        flush_bag(self.writer)

    def on_exit(self):
        self._close(aborted='interrupted')

    def _open(self, cmd):
        self.writer = open_bag(cmd['bag'])
        self.conns = {tp.name: self.writer.add_connection(
            tp.name, tp.msg_type, typestore=self.typestore,
            offered_qos_profiles=[offered_qos(tp.qos)]) for tp in self.topics + RECORDED}
        self.sim = cmd.get('clock') == 'lockstep'
        self.epoch_ns, self.sim_ns, self.next_clock_ns = time.time_ns(), 0, 0
        self.writer.set_custom_data('nms.log_time', 'simulation' if self.sim else 'wall_clock')
        if self.sim:
            self.writer.set_custom_data('nms.sim_epoch_ns', str(self.epoch_ns))
            self.conns[CLOCK_TOPIC] = self.writer.add_connection(
                CLOCK_TOPIC, CLOCK_TYPE, typestore=self.typestore,
                offered_qos_profiles=[CLOCK_QOS])
            self._write_clock()
        n = int(cmd['n_ticks'])
        planned = {tp.name: tp.records_per_run(n) for tp in self.topics}
        planned.update({k: int(c) for k, c in cmd.get('planned', {}).items()})
        self.logs = {tp.name: _TopicLog(planned[tp.name],
                                        max(1, (planned[tp.name] - tp.final_record) // max(n, 1)))
                     for tp in self.topics}
        self.progress_sent = 0
        self.t_open = time.monotonic()

    def _close(self, aborted: str | None = None):
        if self.writer is None:
            return
        self.writer.close()
        self.writer = None
        stats = {tp: lg.as_dict() for tp, lg in self.logs.items()}
        self.status('recorded', bag=self.run['bag'], topics=stats, aborted=aborted,
                    wall_s=time.monotonic() - self.t_open)

    def _cb(self, tp):
        name = tp.name
        is_data = tp.layout is not None

        def cb(raw: bytes):
            if name == CONTROL_TOPIC.name:
                self._control(raw)
            if self.writer is None:
                return
            now = time.time_ns()
            recs = None
            if is_data:
                try:
                    recs = records(raw, tp.layout.label, tp.layout.size)
                except CdrError:
                    pass
            self.writer.write(self.conns[name], self._stamp(name, recs) if self.sim else now,
                              raw)
            if is_data:
                ticks = (-1,) if recs is None else recs[:, 0]
                log = self.logs[name]
                log.bytes += len(raw)
                log.messages += 1
                for tick in ticks:
                    log.add(int(tick), now)
                self._after_data()
        return cb

    def _stamp(self, name: str, recs) -> int:
        """A lock-step message's log time: epoch + the simulation time of its first record,
        or (no record) of the latest stick state; a stick state advances /clock."""
        t = recs[0, 1] if recs is not None and len(recs) else math.nan
        if not (math.isfinite(t) and t >= 0.0):
            return self.epoch_ns + self.sim_ns
        if name == self.pace_topic:
            last = recs[-1, 1]
            if math.isfinite(last) and last * 1e9 > self.sim_ns:
                self.sim_ns = round(last * 1e9)
                self._write_clock()
        return self.epoch_ns + round(t * 1e9)

    def _write_clock(self):
        """/clock up to the latest stick state, every 1 / SIM_CLOCK_HZ s of simulated time."""
        step = 10 ** 9 // SIM_CLOCK_HZ
        conn = self.conns[CLOCK_TOPIC]
        while self.next_clock_ns <= self.sim_ns:
            at = self.epoch_ns + self.next_clock_ns
            sec, nsec = divmod(at, 10 ** 9)
            msg = self._Clock(clock=self._Time(sec=sec, nanosec=nsec))
            self.writer.write(conn, at, self.typestore.serialize_cdr(msg, CLOCK_TYPE))
            self.next_clock_ns += step

    def _after_data(self):
        now_m = time.monotonic()
        if now_m - self._last_status > HEARTBEAT_S:  # see CoreNode._data_cb
            self._heartbeat()
        if now_m - self._last_flush > FLUSH_S:
            self._flush()
        progress = self._progress() or 0
        if progress >= self.progress_sent + PROGRESS_EVERY:
            self.progress_sent = progress
            self.progress_pub.publish(Int64(data=progress))
        if self.state == 'running' and all(lg.complete for lg in self.logs.values()):
            self.status('complete')
        self._close_when_complete()

    def _control(self, raw: bytes):
        from rclpy.serialization import deserialize_message
        try:
            cmd = json.loads(deserialize_message(raw, String).data)
        except ValueError:
            return
        if not isinstance(cmd, dict) or not for_me(cmd, self.NODE):
            return
        op = cmd.get('cmd')
        if op == 'prepare':
            self._close(aborted='superseded by a new run')
            self.run = cmd
            # never SCHED_FIFO (the loop nodes' only); in lock-step batch work like them
            if self.owns_process:
                self.sched = batch_priority(LOCKSTEP_NICE if cmd.get('clock') == 'lockstep'
                                            else 0)
            try:
                self._open(cmd)
            except Exception as exc:
                self.status('error', reason=f'recorder: cannot open bag: {exc}')
                return
            self.status('armed')
        elif op == 'go':
            self.status('running')
        elif op == 'ping':
            self.answer_ping(cmd)
        elif op == 'close':
            for tp, n in (cmd.get('planned') or {}).items():
                if tp in self.logs:  # a session whose length was known only at its end
                    self.logs[tp].planned = int(n)
            self.closing = (cmd.get('reason'), cmd.get('wait_for') or {},
                            time.monotonic() + CLOSE_WAIT_S)
            self._close_when_complete()
        elif op == 'shutdown':
            self._close(aborted='shutdown')
            self.finished = True
            exit_deadline(self, TEARDOWN_S)


def main(args=None):
    sys.exit(run(RecorderNode, args))


if __name__ == '__main__':
    main()
