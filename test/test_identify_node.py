"""The ``identification`` rclpy node's success path: it identifies the runs, writes
results.json and publishes the same results on ``/nms/identification/result``, received here
by a real rclpy subscriber on the test's own ROS domain."""

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

import helpers_bags as H

pytestmark = [pytest.mark.ros, pytest.mark.slow]
RESULT_TOPIC = '/nms/identification/result'


def test_identification_node_publishes_its_results(tmp_path, domain_id):
    """Two remnant-on runs (quarter-length window): the node exits 0 after publishing one
    message, transient local, whose JSON is results.json's; with the ML criterion asked
    for, the values are finite and the bound is reported."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String
    runs = H.write_runs(tmp_path / 'runs', ['subject=subject4', 'runs=2', 'run_in_s=5.0',
                                            f'measure_s={H.QUARTER_WINDOW_S!r}',
                                            *H.quarter_window()])[0].parent
    out = tmp_path / 'results.json'
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    node = rclpy.create_node('identification_listener', context=ctx)
    got = []
    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
    node.create_subscription(String, RESULT_TOPIC, lambda m: got.append(m.data), qos)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    proc = subprocess.Popen(
        [sys.executable, '-m', 'nms_nodes.nodes.identification', '--ros-args', '-p',
         f"bags:=['{runs}']", '-p', f'out:={out}', '-p', 'criterion:=ml'],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        end = time.monotonic() + 180
        while not got and time.monotonic() < end and proc.poll() is None:
            ex.spin_once(timeout_sec=0.1)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        ex.remove_node(node)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert proc.returncode == 0, stderr
    assert len(got) == 1, (got, stderr)
    body = json.loads(got[0])
    assert body == json.loads(out.read_text())
    assert body['method']['criterion'] == 'ml' and body['n_runs'] == 2
    assert set(body['parameters']) == {'K_p', 'dt_p', 'K_n', 'tau_nI', 'K_f'}
    for p in body['parameters'].values():
        assert np.isfinite(p['value']) and p['sd'] > 0 and p['cramer_rao_sd'] > 0
    assert body['configuration']['hardware_source'] == 'recorded subject'
    assert 'starts reached the best minimum' in stderr + stdout  # the summary, logged
