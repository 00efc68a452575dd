"""Node state on ``/nms/status`` (JSON), shared by every node: the orchestrator's view."""

from __future__ import annotations

import json
import os
import time

from rclpy.serialization import serialize_message
from std_msgs.msg import String

from nms_msgs_py import STATUS_TOPIC
from nms_nodes.nodes.process import EXPERIMENT_ENV
from nms_nodes.nodes.qos import qos_profile

__all__ = ['HEARTBEAT_S', 'StatusReporter']

HEARTBEAT_S = 0.1  # status period; the orchestrator aborts after hang_timeout_s (0.8 s)


class StatusReporter:
    """Mixin for an rclpy Node: ``status(state, **extra)`` publishes the node's state and
    logs every change of it. States: connecting -> ready -> armed -> running -> done | error
    (and back to ready on stop). While in error the reason is repeated by every report."""

    NODE = ''

    def _init_status(self):
        self.status_pub = self.create_publisher(String, STATUS_TOPIC.name,
                                                qos_profile(STATUS_TOPIC.qos))
        self.state = 'connecting'
        self.run = None
        self.reason = None
        self._logged_state = None
        self._last_status = 0.0

    def status_tick(self):
        """The node's progress (tick) for the status body."""
        return None

    def publish_thread(self):
        """Hook: the thread that sends this node's records off its loop's thread
        (``rt_publish.PublishThread``), if any: the status goes out from it too, after the
        records before it."""
        return None

    def status(self, state: str | None = None, **extra):
        if state:
            self.state = state
        if state == 'error' and 'reason' in extra:
            self.reason = extra['reason']
        # the experiment names this node's orchestrator where the pid cannot (another host)
        body = {'node': self.NODE, 'state': self.state, 'pid': os.getpid(),
                'experiment': os.environ.get(EXPERIMENT_ENV),
                'run': self.run['run'] if self.run else None, 'tick': self.status_tick(),
                **extra}
        if self.state == 'error':
            body.setdefault('reason', self.reason or f'{self.NODE}: error')
        if body['state'] != self._logged_state:
            why = f': {body["reason"]}' if 'reason' in body else ''
            self.get_logger().info(f'state {self._logged_state} -> {body["state"]} '
                                   f'(run {body["run"]}){why}')
            self._logged_state = body['state']
        msg = String(data=json.dumps(body))
        writer = self.publish_thread()
        if writer is None:
            self.status_pub.publish(msg)
        else:
            # an rclpy publish keeps the GIL while Fast DDS sends, and a send can wait on
            # a lock that a held send of the publish thread has (a frozen reader's full
            # shared-memory port): the whole process stopped for 295-298 ms
            writer.put(self.status_pub, serialize_message(msg))
        self._last_status = time.monotonic()

    def answer_ping(self, cmd: dict):
        """A clock probe (``ping``): the next status carries this host's wall-clock stamps
        of its arrival and of the answer (ns) with the probe's own, for the orchestrator's
        offset estimate (NTP-style, see ``orchestrator.experiment``)."""
        t1 = time.time_ns()
        self.status(pong={'t0': cmd.get('t0'), 't1': t1, 't2': time.time_ns()})
