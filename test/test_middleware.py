"""The middleware and the person's loop (issue 21): the experiment's DDS transport, QoS by
role, and a real-time run with the shipped guards through a viewer frozen by SIGSTOP."""

import argparse
import json
import os
from pathlib import Path
import re
import signal
import subprocess
import sys
import time

import pytest

from nms_msgs_py import ALL_DATA_TOPICS, DATA_TOPICS, VIEWER_QOS
from nms_nodes.orchestrator.processes import fastdds_profile, PROFILE_VARS, ros_env

from reruns import LOADED_HOST

NMS = [sys.executable, '-m', 'nms_nodes.cli']


def test_the_udp_profile_keeps_every_participant_on_the_loopback_interface():
    text = fastdds_profile('udp')
    assert '<type>UDPv4</type>' in text
    assert '<interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>' in text
    assert '<useBuiltinTransports>false</useBuiltinTransports>' in text
    # announced by unicast to every local participant id a LOCALHOST tool may have
    assert '<maxInitialPeersRange>32</maxInitialPeersRange>' in text
    assert '<udpv4><address>127.0.0.1</address></udpv4>' in text
    assert 'is_default_profile="true"' in text
    # on several hosts: Fast DDS's own transports (docs/multihost.md)
    assert 'transport_descriptor' not in fastdds_profile('udp', multihost=True)
    # shm: Fast DDS's own transports, the heartbeat profiles alone
    shm = fastdds_profile('shm')
    assert 'transport_descriptor' not in shm and shm.count('<data_writer') == 3
    with pytest.raises(ValueError, match='dds_transport'):
        fastdds_profile('tcp')


def test_udp_needs_the_subnet_range_and_a_profile_of_the_users_keeps_localhost(
        tmp_path, monkeypatch):
    for k in PROFILE_VARS:
        monkeypatch.delenv(k, raising=False)
    profile = tmp_path / 'fastdds.xml'
    env = ros_env(5, profile, 'LOCALHOST', 'udp')
    # rmw_fastrtps' LOCALHOST range forces shared memory on: the profile keeps it local
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'SUBNET'
    assert all(env[k] == str(profile) for k in PROFILE_VARS)
    assert ros_env(5, profile, 'LOCALHOST', 'shm')['ROS_AUTOMATIC_DISCOVERY_RANGE'] == \
        'LOCALHOST'
    monkeypatch.setenv(PROFILE_VARS[0], str(tmp_path / 'mine.xml'))
    env = ros_env(5, profile, 'LOCALHOST', 'udp')
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert env[PROFILE_VARS[0]] == str(tmp_path / 'mine.xml')


def test_viewers_are_best_effort_keep_last():
    assert (VIEWER_QOS.reliability, VIEWER_QOS.durability) == ('best_effort', 'volatile')
    assert all(tp.qos.reliability == 'reliable' for tp in DATA_TOPICS)  # loop partners


def test_topic_echo_views_the_loops_data_best_effort():
    from rclpy.qos import ReliabilityPolicy
    from nms_nodes.ros_cli import _qos

    class Pub:  # what get_publishers_info_by_topic gives: a reliable publisher
        from rclpy.qos import DurabilityPolicy, QoSProfile
        qos_profile = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.VOLATILE)
    args = argparse.Namespace(qos_reliability=None, qos_durability=None, qos_depth=None)
    assert _qos(args, [Pub()], viewer=True).reliability == ReliabilityPolicy.BEST_EFFORT
    assert _qos(args, [Pub()]).reliability == ReliabilityPolicy.RELIABLE  # as ros2's
    args.qos_reliability = 'reliable'  # asked for: the user's choice
    assert _qos(args, [Pub()], viewer=True).reliability == ReliabilityPolicy.RELIABLE
    assert '/nms/stick/state' in {tp.name for tp in ALL_DATA_TOPICS}


def _udp_sockets(pid: int) -> list[str]:
    """Local addresses (hex ip:port of /proc/net/udp) of the UDP sockets ``pid`` holds."""
    inodes = set()
    for fd in Path(f'/proc/{pid}/fd').iterdir():
        try:
            m = re.match(r'socket:\[(\d+)\]', os.readlink(fd))
        except OSError:
            continue
        if m:
            inodes.add(m.group(1))
    out = []
    for line in Path('/proc/net/udp').read_text().splitlines()[1:]:
        f = line.split()
        if f[9] in inodes:
            out.append(f[1])
    return out


@pytest.mark.ros
@LOADED_HOST
@pytest.mark.parametrize('transport', ['shm', 'udp'])
def test_a_frozen_viewer_costs_the_loop_nothing_with_the_shipped_guards(
        tmp_path, domain_id, transport):
    """The shipped guards (watchdog 8 cycles, rate guard 25 %): a viewer (`nms topic echo`,
    best effort: VIEWER_QOS) that joined before the run is stopped (SIGSTOP) for 4 s in it,
    then resumes; the run completes, on either transport. A frozen RELIABLE viewer's repairs
    held the loop over a second and stopped such a run (docs/safety.md, "The middleware").
    Over UDP the nodes map no shared memory and hold UDP sockets on loopback only. Joins
    during the run are not part of this test: they still cost the loop (that note)."""
    from test_safety import finish, node_pids, start, wait_for
    env = {**os.environ, 'ROS_DOMAIN_ID': str(domain_id)}
    seen = tmp_path / 'viewer.txt'
    with open(seen, 'w') as f:  # joins now: it waits for the stick's publisher
        viewer = subprocess.Popen(NMS + ['topic', 'echo', '/nms/stick/state', '--csv',
                                         '--timeout', '90'], stdout=f,
                                  stderr=subprocess.DEVNULL, env=env)
    proc = start(tmp_path, domain_id, 'runs=1', 'clock=realtime', 'run_in_s=1.0',
                 'measure_s=14.0', f'dds_transport={transport}')
    try:
        wait_for(lambda: (tmp_path / 'run01').is_dir() and len(node_pids(tmp_path)) == 5,
                 60, 'the run to start')
        for name, pid in node_pids(tmp_path).items() if transport == 'udp' else ():
            assert '/dev/shm/fastrtps' not in Path(f'/proc/{pid}/maps').read_text(), name
            addrs = _udp_sockets(pid)
            # 0100007F: 127.0.0.1; the multicast group (239.255.0.1: 0100FFEF) is bound too
            assert addrs and all(a.split(':')[0] in ('0100007F', '0100FFEF') for a in addrs), \
                (name, addrs)
        wait_for(lambda: seen.stat().st_size > 20_000, 30, 'the viewer to see the stick')
        time.sleep(2.0)
        viewer.send_signal(signal.SIGSTOP)
        time.sleep(4.0)
        viewer.send_signal(signal.SIGCONT)
        rc, err = finish(proc, timeout=60)
    finally:
        viewer.send_signal(signal.SIGCONT)
        viewer.kill()
        viewer.wait()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc == 0, err
    m = json.loads((tmp_path / 'run01' / 'manifest.json').read_text())
    assert not m['aborted']
    period = m['nodes']['stick_servo']['stats']['period']
    assert period['longest_late_run'] < 8 and period['most_late_per_s'] <= 125, period
