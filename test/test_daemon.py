"""The graph daemon (``nms daemon``): node|topic|param|service answered in under a second
from a graph already discovered (ros2's answer well under a second through its daemon; each
nms command once took 6-10 s), the same output as a command with a participant of its own,
and the daemon stopped by ``nms daemon stop``."""

import os
import subprocess
import sys
import textwrap
import time

import pytest

pytestmark = pytest.mark.ros

NMS = [sys.executable, '-m', 'nms_nodes.cli']
BOUND_S = 1.0  # each command's whole process, start-up included

TALKER = textwrap.dedent("""
    import rclpy
    from rclpy.parameter import Parameter
    from std_msgs.msg import Int64
    rclpy.init()
    node = rclpy.create_node('probe_talker', parameter_overrides=[
        Parameter('rate_hz', Parameter.Type.DOUBLE, 500.0)],
        automatically_declare_parameters_from_overrides=True)
    pub = node.create_publisher(Int64, '/probe/count', 10)
    node.create_timer(0.1, lambda: pub.publish(Int64(data=1)))
    rclpy.spin(node)
""")


@pytest.fixture
def graph(domain_id, monkeypatch):
    monkeypatch.delenv('NMS_DAEMON', raising=False)
    env = {**os.environ, 'ROS_DOMAIN_ID': str(domain_id)}
    talker = subprocess.Popen([sys.executable, '-c', TALKER], env=env)
    yield env
    subprocess.run(NMS + ['daemon', 'stop'], env=env, capture_output=True, timeout=30)
    talker.kill()
    talker.wait()


def nms(env, *args, timeout=60):
    t0 = time.monotonic()
    res = subprocess.run(NMS + [str(a) for a in args], env=env, capture_output=True,
                         text=True, timeout=timeout)
    return res, time.monotonic() - t0


def test_graph_commands_answer_in_under_a_second_through_the_daemon(graph):
    env = graph
    res, _ = nms(env, 'daemon', 'start')
    assert res.returncode == 0 and 'running (pid' in res.stdout, res.stderr
    # the daemon discovers the graph once
    end = time.monotonic() + 30
    while '/probe_talker' not in nms(env, 'node', 'list')[0].stdout:
        assert time.monotonic() < end, 'the daemon never saw the talker'
        time.sleep(0.2)
    nms(env, 'param', 'get', 'probe_talker', 'rate_hz')  # its client is made once
    cases = [(('node', 'list'), '/probe_talker'),
             (('topic', 'list', '-t'), '/probe/count [std_msgs/msg/Int64]'),
             (('topic', 'info', '/probe/count'), 'Publisher count: 1'),
             (('node', 'info', '/probe_talker'), '/probe/count: std_msgs/msg/Int64'),
             (('param', 'get', 'probe_talker', 'rate_hz'), 'Double value is: 500.0'),
             (('service', 'list'), '/probe_talker/get_parameters')]
    for argv, want in cases:
        times = []
        for _ in range(3):  # the best of three: a loaded host's hiccup is not the command
            res, took = nms(env, *argv)
            assert res.returncode == 0 and want in res.stdout, (argv, res.stdout, res.stderr)
            times.append(took)
        assert min(times) < BOUND_S, f'{" ".join(argv)}: {times}'
        # the same answer as a command with a participant of its own
        own, own_took = nms(env, *argv, '--no-daemon')
        assert own.stdout == res.stdout, (argv, own.stdout, res.stdout)
    st, _ = nms(env, 'daemon', 'status')
    assert 'running (pid' in st.stdout and 'requests)' in st.stdout


def test_errors_come_back_as_one_line_and_the_daemon_stops(graph):
    env = graph
    res, _ = nms(env, 'node', 'info', 'nobody', '--timeout', '0.3')  # starts the daemon
    assert res.returncode == 2 and res.stdout == '', res
    assert res.stderr.startswith('nms: error: node /nobody not found on ROS domain') and \
        res.stderr.count('\n') == 1, res.stderr
    res, _ = nms(env, 'daemon', 'stop')
    assert 'stopped' in res.stdout
    res, _ = nms(env, 'daemon', 'status')
    assert 'not running' in res.stdout
