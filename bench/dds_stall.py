"""What a DDS event costs a 500 Hz publishing loop: the stall behind issue 21, isolated.

Two processes close a loop as the stick servo and its partner do (state out, moment back,
raw CDR, the contract's data QoS), paced by the loop at ``--rate`` on the wall clock. Beside
them, on a schedule: a participant that joins, subscribes to the state for 1 s and leaves
(``nms topic echo``), and a viewer that is frozen (SIGSTOP) for 5 s. The loop records how long
each publish call took and its longest gap between two sends.

Usage: python bench/dds_stall.py [--seconds 30] [--rate 500] [--env K=V ...]
       [--viewer-qos reliable|best_effort] [--join-every 2] [--freeze-every 10]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time

TOPIC_S = '/probe/state'
TOPIC_M = '/probe/moment'


def _qos(kind: str, depth: int = 4000):
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=(ReliabilityPolicy.RELIABLE if kind == 'reliable'
                                   else ReliabilityPolicy.BEST_EFFORT))


def loop(rate: float, seconds: float, out: str):
    import numpy as np
    import rclpy
    from rclpy.experimental import EventsExecutor
    from std_msgs.msg import Float64MultiArray
    from nms_msgs_py.cdr import MultiArrayEncoder
    rclpy.init()
    node = rclpy.create_node('probe_loop')
    pub = node.create_publisher(Float64MultiArray, TOPIC_S, _qos('reliable'))
    enc = MultiArrayEncoder('stick', 8)
    back = []
    node.create_subscription(Float64MultiArray, TOPIC_M, lambda raw: back.append(1),
                             _qos('reliable'), raw=True)
    ex = EventsExecutor()
    ex.add_node(node)
    end = time.monotonic() + 20
    while pub.get_subscription_count() < 2 and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    h = 1.0 / rate
    n = int(seconds * rate)
    call = np.zeros(n)
    sent = np.zeros(n)
    late = 0
    rec = np.zeros(8)
    t0 = time.monotonic() + 0.1
    for k in range(n):
        tick = t0 + k * h
        while True:
            d = tick - time.monotonic()
            if d <= 0:
                break
            ex.spin_once(timeout_sec=max(d - 2e-4, 0.0)) if d > 3e-4 else None
        if k and not back:
            late += 1
        back.clear()
        rec[0] = k
        a = time.monotonic()
        pub.publish(enc(rec))
        sent[k] = b = time.monotonic()
        call[k] = b - a
    gaps = np.diff(sent)
    res = {'publish_ms_max': 1e3 * call.max(), 'publish_ms_p99': 1e3 * np.percentile(call, 99),
           'gap_ms_max': 1e3 * gaps.max(), 'gaps_over_2T': int((gaps > 2 * h).sum()),
           'late_moments': late, 'ticks': n, 'worst_at_s': float(sent[1 + gaps.argmax()] - t0)}
    with open(out, 'w') as f:
        json.dump(res, f)
    node.destroy_node()
    rclpy.try_shutdown()


def partner():
    import rclpy
    from rclpy.experimental import EventsExecutor
    from std_msgs.msg import Float64MultiArray
    rclpy.init()
    node = rclpy.create_node('probe_partner')
    pub = node.create_publisher(Float64MultiArray, TOPIC_M, _qos('reliable'))
    node.create_subscription(Float64MultiArray, TOPIC_S, lambda raw: pub.publish(raw),
                             _qos('reliable'), raw=True)
    ex = EventsExecutor()
    ex.add_node(node)
    while rclpy.ok():
        ex.spin_once(timeout_sec=0.1)


def viewer(kind: str, linger: float):
    import rclpy
    from std_msgs.msg import Float64MultiArray
    rclpy.init()
    node = rclpy.create_node(f'probe_viewer_{os.getpid()}')
    node.create_subscription(Float64MultiArray, TOPIC_S, lambda raw: None, _qos(kind),
                             raw=True)
    end = time.monotonic() + linger
    while rclpy.ok() and time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    node.destroy_node()
    rclpy.try_shutdown()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--role', default='main')
    ap.add_argument('--seconds', type=float, default=30.0)
    ap.add_argument('--rate', type=float, default=500.0)
    ap.add_argument('--env', action='append', default=[])
    ap.add_argument('--viewer-qos', default='reliable')
    ap.add_argument('--join-every', type=float, default=2.0)
    ap.add_argument('--freeze-every', type=float, default=10.0)
    ap.add_argument('--out', default='/tmp/dds_stall.json')
    a = ap.parse_args(argv)
    if a.role == 'loop':
        return loop(a.rate, a.seconds, a.out) or 0
    if a.role == 'partner':
        return partner() or 0
    if a.role.startswith('viewer'):
        return viewer(a.viewer_qos, float(a.role.split(':')[1])) or 0
    env = {**os.environ, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
           'ROS_DOMAIN_ID': os.environ.get('ROS_DOMAIN_ID', '77'),
           'RMW_IMPLEMENTATION': 'rmw_fastrtps_cpp'}
    env.update(dict(kv.split('=', 1) for kv in a.env))
    me = [sys.executable, __file__]
    procs = [subprocess.Popen(me + ['--role', 'partner'], env=env)]
    frozen = subprocess.Popen(me + ['--role', 'viewer:1e9', '--viewer-qos', a.viewer_qos],
                              env=env)
    procs.append(frozen)
    lp = subprocess.Popen(me + ['--role', 'loop', '--seconds', str(a.seconds), '--rate',
                                str(a.rate), '--out', a.out], env=env)
    joins = []
    t0 = time.monotonic()
    next_join = t0 + 5.0
    next_freeze = t0 + 8.0
    while lp.poll() is None:
        now = time.monotonic()
        if a.join_every and now > next_join:
            joins.append(subprocess.Popen(me + ['--role', 'viewer:1', '--viewer-qos',
                                                a.viewer_qos], env=env))
            next_join += a.join_every
        if a.freeze_every and now > next_freeze:
            frozen.send_signal(signal.SIGSTOP)
            time.sleep(5.0)
            frozen.send_signal(signal.SIGCONT)
            next_freeze += a.freeze_every
        time.sleep(0.05)
    for p in procs + joins:
        p.send_signal(signal.SIGCONT)
        p.send_signal(signal.SIGINT)
    for p in procs + joins:
        try:
            p.wait(5)
        except subprocess.TimeoutExpired:
            p.kill()
    res = json.load(open(a.out))
    res['env'] = a.env
    res['viewer_qos'] = a.viewer_qos
    print(json.dumps(res))
    return 0


if __name__ == '__main__':
    sys.exit(main())
