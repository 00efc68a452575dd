"""``nms topic hz`` against a publisher at a known rate, with the measuring process under
CPU load: the rate comes from the publisher's stamps, and the first report waits
until the window asked for is full (issue 22: 706.9 Hz was printed for a 500 Hz topic)."""

import os
import re
import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.ros

RATE_HZ = 250.0

PUBLISHER = textwrap.dedent("""
    import os, sys, time
    import rclpy
    from std_msgs.msg import Int64
    try:  # the publisher keeps its rate whatever the load: the load is the reader's
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    except OSError:
        pass
    rclpy.init()
    node = rclpy.create_node('known_rate')
    pub = node.create_publisher(Int64, '/known_rate', 100)
    rate, seconds = float(sys.argv[1]), float(sys.argv[2])
    h = 1.0 / rate
    t0 = time.monotonic() + 0.5
    k = 0
    while k * h < seconds:
        d = t0 + k * h - time.monotonic()
        if d > 0:
            time.sleep(d)
        pub.publish(Int64(data=k))
        k += 1
    node.destroy_node()
    rclpy.try_shutdown()
""")

HOG = 'import time\nend = time.monotonic() + 30\nwhile time.monotonic() < end:\n    pass\n'


def test_hz_is_within_1_percent_of_a_known_rate_under_load(domain_id):
    env = {**os.environ, 'ROS_DOMAIN_ID': str(domain_id)}
    pub = subprocess.Popen([sys.executable, '-c', PUBLISHER, str(RATE_HZ), '20'], env=env)
    hogs = [subprocess.Popen([sys.executable, '-c', HOG]) for _ in range(os.cpu_count() or 2)]
    try:
        res = subprocess.run([sys.executable, '-m', 'nms_nodes.cli', 'topic', 'hz',
                              '/known_rate', '--window', '500', '--duration', '9',
                              '--timeout', '10'], env=env, capture_output=True, text=True,
                             timeout=60)
    finally:
        for p in hogs + [pub]:
            p.kill()
            p.wait()
    assert res.returncode == 0, res.stderr
    rates = [float(x) for x in re.findall(r'average rate: ([0-9.]+)', res.stdout)]
    windows = re.findall(r'window: (\d+)', res.stdout)
    assert rates, res.stdout
    assert set(windows) == {'500'}, res.stdout  # no report before the window was full
    for r in rates:
        assert abs(r / RATE_HZ - 1.0) < 0.01, res.stdout
