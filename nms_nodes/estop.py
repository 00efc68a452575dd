"""Emergency stop from outside the experiment (``nms estop``).

Two paths, tried in this order:

1. the stick servo's local e-stop port (an abstract Unix datagram socket per ROS domain,
   ``nms_msgs_py.estop_socket``): no DDS discovery, so a new process reaches the stick in
   milliseconds and gets its acknowledgement back;
2. ROS: ``/nms/estop`` (JSON request) for a stick servo on another host, acknowledged by
   the stick's status on ``/nms/status``. A new DDS participant needs discovery first
   (0.25 s or 2.3 s measured on these machines), which is why the local port comes first.
   This participant discovers on the subnet (``SUBNET``) whatever the experiment's own
   range: it reaches a stick of this host's LOCALHOST experiments (on this host, both
   ranges meet) and one on another host (or network namespace) of a multi-host experiment,
   whose participants all discover on the subnet (docs/multihost.md). It never reaches an
   experiment confined to another host's localhost.

A long-lived client (``nms estop --watch``, the experimenter's view) holds both open, so a
stop costs no start-up and no discovery. A node of the experiment (the display, for the
experimenter's view) lends the client its own participant (``node=``): it builds no second
one, and so none joins the domain once the graph is ready (a participant joining held the
loop's publishers, docs/safety.md "The middleware"). Importing this module loads no numpy
and no rclpy: a new process's start-up is part of the time to the safe state.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import json
import os
import socket
import time

# the contract module alone: this path must start fast (no numpy, no rclpy until DDS)
from nms_msgs_py.contract import ESTOP_TOPIC, estop_socket, STATUS_TOPIC

__all__ = ['EstopClient', 'EstopResult', 'send_estop']

LOCAL_ACK_S = 0.5


@dataclass
class EstopResult:
    """What a stop reached: the acknowledgements (one per stick servo) and how."""

    domain_id: int
    reason: str
    stamp_ns: int
    acks: list = field(default_factory=list)
    path: str = ''
    elapsed_s: float = 0.0

    def text(self) -> str:
        if not self.acks:
            return (f'nothing stopped: no stick servo answered on ROS domain {self.domain_id} '
                    f'(local e-stop port and DDS, {self.elapsed_s:.1f} s)')
        parts = []
        for a in self.acks:
            what = (f'run {a["run"]} stopped' if a.get('was_running') else 'no run going')
            first = a.get('first_safe_ns')
            lat = (f', first safe sample {1e-6 * (first - self.stamp_ns):.1f} ms after the '
                   f'request' if first else '')
            parts.append(f'{a.get("node", "stick_servo")} (pid {a.get("pid")}): safe state, '
                         f'{what}{lat}')
        return (f'emergency stop acknowledged on ROS domain {self.domain_id} via {self.path} '
                f'in {1e3 * self.elapsed_s:.0f} ms by ' + '; '.join(parts))


def _request(reason: str, stamp_ns: int, source: str) -> str:
    return json.dumps({'reason': reason, 'stamp_ns': stamp_ns, 'source': source})


class _LocalPort:
    def __init__(self, domain_id: int):
        self.addr = estop_socket(domain_id)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind('')  # autobind: an abstract address the stick can answer to

    def stop(self, payload: str, wait_s: float) -> dict | None:
        try:
            self.sock.sendto(payload.encode(), self.addr)
        except (ConnectionRefusedError, FileNotFoundError):
            return None  # no stick servo on this host and domain
        self.sock.settimeout(wait_s)
        try:
            data, _ = self.sock.recvfrom(4096)
        except (socket.timeout, OSError):
            return None
        try:
            return json.loads(data)
        except ValueError:
            return None

    def close(self):
        self.sock.close()


class _RosPath:
    """A DDS participant on the domain: publisher on /nms/estop, status subscriber."""

    def __init__(self, domain_id: int):
        from nms_nodes.orchestrator.processes import ros_env
        os.environ.update({k: v for k, v in ros_env(domain_id, discovery='SUBNET').items()
                           if k.startswith(('ROS_', 'RMW_'))})
        import rclpy
        from rclpy.experimental import EventsExecutor
        from std_msgs.msg import String
        from nms_nodes.nodes.qos import qos_profile
        self.rclpy, self.String = rclpy, String
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node('nms_estop', context=self.ctx)
        self.ex = EventsExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.pub = self.node.create_publisher(String, ESTOP_TOPIC.name,
                                              qos_profile(ESTOP_TOPIC.qos))
        self.statuses: list[dict] = []
        self.node.create_subscription(String, STATUS_TOPIC.name, self._status,
                                      qos_profile(STATUS_TOPIC.qos))

    def _status(self, msg):
        try:
            st = json.loads(msg.data)
        except ValueError:
            return
        if st.get('node') == 'stick_servo':
            self.statuses.append(st)

    def connected(self) -> bool:
        """A stick servo's subscription is matched (the recorder's, which also takes
        /nms/estop, does not count: a message it alone gets stops nothing)."""
        if self.pub.get_subscription_count() == 0:
            return False
        return any(info.node_name == 'stick_servo' for info in
                   self.node.get_subscriptions_info_by_topic(ESTOP_TOPIC.name))

    def wait_connected(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end and not self.connected():
            self.ex.spin_once(timeout_sec=0.02)
        return self.connected()

    def stop(self, payload: str, stamp_ns: int, timeout: float) -> list:
        self.pub.publish(self.String(data=payload))
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.02)
            ack = _first_ack(self.statuses, stamp_ns)
            if ack:
                return [ack]
        return []

    def close(self):
        self.ex.remove_node(self.node)
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.ctx)


class _NodePath:
    """The ROS path on a node of the experiment's own: the owner spins it and hands the
    stick's statuses in (:meth:`EstopClient.on_status`); a stop waits for them here."""

    def __init__(self, node):
        from collections import deque
        from std_msgs.msg import String
        from nms_nodes.nodes.qos import qos_profile
        self.node, self.String = node, String
        self.pub = node.create_publisher(String, ESTOP_TOPIC.name, qos_profile(ESTOP_TOPIC.qos))
        self.statuses: deque = deque(maxlen=200)

    def on_status(self, st: dict):
        if st.get('node') == 'stick_servo':
            self.statuses.append(st)

    connected = _RosPath.connected

    def stop(self, payload: str, stamp_ns: int, timeout: float) -> list:
        self.pub.publish(self.String(data=payload))
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            ack = _first_ack(list(self.statuses), stamp_ns)  # (a copy: the owner appends)
            if ack:
                return [ack]
            time.sleep(0.005)  # the owner's executor takes the statuses in
        return []

    def close(self):
        pass  # the node is its owner's


def _first_ack(statuses, stamp_ns: int) -> dict | None:
    """The first of the stick's ``statuses`` that answers the request ``stamp_ns``."""
    return next((a for a in map(lambda st: _ack_of(st, stamp_ns), statuses) if a), None)


def _ack_of(st: dict, stamp_ns: int) -> dict | None:
    """The stick's status that answers the request stamped ``stamp_ns``, as an ack."""
    safe = st.get('safe') or {}
    idle = st.get('estop') or {}
    if safe.get('request_stamp_ns') == stamp_ns:
        return {'node': 'stick_servo', 'pid': st.get('pid'), 'was_running': True,
                'run': st.get('run'), 'first_safe_ns': safe.get('first_safe_ns')}
    if idle.get('request_stamp_ns') == stamp_ns:
        return {'node': 'stick_servo', 'pid': st.get('pid'), 'was_running': False,
                'run': st.get('run')}
    return None


def send_estop(domain_id: int, reason: str, *, timeout: float = 3.0) -> EstopResult:
    """Stop the stick servo of the experiment on ``domain_id`` (see the module docstring).

    The request is stamped now; ``timeout`` bounds the DDS path (discovery and ack)."""
    t0 = time.monotonic()
    stamp = time.time_ns()
    res = EstopResult(domain_id, reason, stamp)
    payload = _request(reason, stamp, f'nms estop (pid {os.getpid()})')
    port = _LocalPort(domain_id)
    try:
        ack = port.stop(payload, LOCAL_ACK_S)
    finally:
        port.close()
    if ack:
        res.acks, res.path = [ack], 'the local e-stop port'
    else:
        ros = _RosPath(domain_id)
        try:
            left = max(0.1, timeout - (time.monotonic() - t0))
            if ros.wait_connected(left):
                res.acks = ros.stop(payload, stamp, max(0.5, timeout - (time.monotonic() - t0)))
                res.path = '/nms/estop'
        finally:
            ros.close()
    res.elapsed_s = time.monotonic() - t0
    return res


class EstopClient:
    """A long-lived e-stop client: both paths open, so a stop costs neither start-up nor
    discovery (``nms estop --watch``; the experimenter's view)."""

    def __init__(self, domain_id: int, source: str = 'nms estop --watch', node=None):
        self.domain_id, self.source = domain_id, source
        self.port = _LocalPort(domain_id)
        self.ros = _RosPath(domain_id) if node is None else _NodePath(node)

    def on_status(self, st: dict):
        """A status from ``/nms/status``, for a client on a node of its owner (``node=``)."""
        if isinstance(self.ros, _NodePath):
            self.ros.on_status(st)

    def wait_connected(self, timeout: float) -> bool:
        return self.ros.wait_connected(timeout)

    def stop(self, reason: str) -> EstopResult:
        t0 = time.monotonic()
        stamp = time.time_ns()
        res = EstopResult(self.domain_id, reason, stamp)
        payload = _request(reason, stamp, self.source)
        # both at once: the topic needs no answer to be in force
        if self.ros.connected():
            self.ros.pub.publish(self.ros.String(data=payload))
        ack = self.port.stop(payload, LOCAL_ACK_S)
        if ack:
            res.acks, res.path = [ack], 'the local e-stop port'
        elif self.ros.connected():
            res.acks, res.path = self.ros.stop(payload, stamp, 1.0), '/nms/estop'
        res.elapsed_s = time.monotonic() - t0
        return res

    def close(self):
        self.port.close()
        self.ros.close()
