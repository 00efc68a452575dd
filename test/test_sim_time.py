"""Log times of the recorder's bags: a lock-step run on its simulation time with /clock, a
real-time run on the wall clock; both with the contract's offered QoS (nms_nodes.nodes.recorder).
"""

import json
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rosbags.interfaces import QosDurability, QosHistory, QosReliability
from rosbags.rosbag2 import Reader
from rosbags.typesys import get_typestore, Stores
from std_msgs.msg import Float64MultiArray, String
import yaml

from nms_msgs_py import (CONTROL_TOPIC, ESTOP_TOPIC, EXPERIMENTER_TOPIC, STATUS_TOPIC,
                         topic_by_name, TOPICS)
from nms_msgs_py.cdr import MultiArrayEncoder, records
from nms_nodes import bag as B
from nms_nodes.config import default_node_parameters
from nms_nodes.graph import reference_simulation
from nms_nodes.nodes.qos import qos_profile
from nms_nodes.nodes.recorder import RecorderNode, SIM_CLOCK_HZ

pytestmark = pytest.mark.ros

TIMEOUT_S = 10.0
STICK_T = '/nms/stick/state'
CTRL_T = '/nms/controller/state'
MS = 1_000_000  # ns
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def read_bag(bag):
    """(metadata custom_data, {topic: [(log time ns, raw)]}, {topic: connection})."""
    with Reader(bag) as reader:
        msgs: dict[str, list] = {}
        for conn, stamp, raw in reader.messages():
            msgs.setdefault(conn.topic, []).append((stamp, bytes(raw)))
        conns = {c.topic: c for c in reader.connections}
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    return meta.get('custom_data') or {}, msgs, conns


def clock_ns(raw: bytes) -> int:
    msg = TYPESTORE.deserialize_cdr(raw, 'rosgraph_msgs/msg/Clock')
    return msg.clock.sec * 10 ** 9 + msg.clock.nanosec


def assert_contract_qos(conns):
    """Every nms topic's connection carries its contract QoS as the offered profile."""
    for topic, conn in conns.items():
        if topic == '/clock':
            continue
        spec = topic_by_name(topic).qos
        (q,) = conn.ext.offered_qos_profiles
        assert q.history == QosHistory.KEEP_LAST and q.depth == spec.depth, topic
        assert q.reliability == (QosReliability.RELIABLE if spec.reliability == 'reliable'
                                 else QosReliability.BEST_EFFORT), topic
        assert q.durability == (QosDurability.TRANSIENT_LOCAL
                                if spec.durability == 'transient_local'
                                else QosDurability.VOLATILE), topic


def assert_on_sim_time(msgs, epoch: int, sim_end_ns: int):
    """Data messages at epoch + t of their first record (to 1 ms; exactly, to the ns
    rounding, in fact); /clock every 1/SIM_CLOCK_HZ s from the epoch to the last stick
    state, its value its log time; nothing logged outside [epoch, epoch + sim end]."""
    for tp in TOPICS:
        for stamp, raw in msgs[tp.name]:
            t = records(raw, tp.layout.label, tp.layout.size)[0, 1]
            off = stamp - epoch - t * 1e9  # in this order: 1e18 ns as a double is 256 ns
            assert abs(off) < 1 * MS, (tp.name, stamp - epoch, t)
            assert abs(off) <= 1, (tp.name, stamp - epoch, t)
    clock = msgs['/clock']
    stamps = np.array([s for s, _ in clock])
    assert [clock_ns(raw) for _, raw in clock] == list(stamps)
    step = 10 ** 9 // SIM_CLOCK_HZ
    assert stamps[0] == epoch and np.all(np.diff(stamps) == step)
    assert stamps[-1] <= epoch + sim_end_ns < stamps[-1] + step
    every = [s for topic in msgs.values() for s, _ in topic]
    assert min(every) == epoch and max(every) == epoch + sim_end_ns


@pytest.fixture
def ros(request, domain_id, monkeypatch):
    """A recorder in a private rclpy context with a probe publishing to it."""
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain_id))
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    request.addfinalizer(lambda: rclpy.try_shutdown(context=context))
    ex = SingleThreadedExecutor(context=context)
    rec = RecorderNode(context=context)
    probe = Node('nms_test_probe', context=context)
    for n in (rec, probe):
        ex.add_node(n)

    def close():
        rec.on_exit()
        for n in (rec, probe):
            ex.remove_node(n)
            n.destroy_node()
        ex.shutdown()
    request.addfinalizer(close)
    return ex, rec, probe


def spin_until(ex, cond, what):
    end = time.monotonic() + TIMEOUT_S
    while not cond():
        assert time.monotonic() < end, f'timed out waiting for {what}'
        ex.spin_once(timeout_sec=0.02)


def record_run(ros, bag, clock: str, n: int = 30, seed: int = 4):
    """Feed the recorder a prepare, go, the reference run's records of every data topic
    (the controller's in blocks of 4: a block is logged at its first record) in the order
    a lock-step graph sends them, an e-stop after stick state n/2, and a close; returns
    (reference, [(topic, wall ns before publishing, wall ns once the recorder had it)])."""
    ex, rec, probe = ros
    control = probe.create_publisher(String, CONTROL_TOPIC.name, qos_profile(CONTROL_TOPIC.qos))
    estop = probe.create_publisher(String, ESTOP_TOPIC.name, qos_profile(ESTOP_TOPIC.qos))
    pubs = {tp.name: probe.create_publisher(Float64MultiArray, tp.name, qos_profile(tp.qos))
            for tp in TOPICS}
    spin_until(ex, lambda: all(p.get_subscription_count() for p in
                               [control, estop, *pubs.values()]), 'the recorder to subscribe')
    ref = reference_simulation(default_node_parameters(), n, seed)
    enc = {tp.name: MultiArrayEncoder(tp.layout.label, tp.layout.size) for tp in TOPICS}

    def send(**cmd):
        control.publish(String(data=json.dumps(cmd)))
    send(cmd='prepare', run=1, n_ticks=n, seed=seed, clock=clock, bag=str(bag))
    spin_until(ex, lambda: rec.writer is not None, 'the bag to open')
    send(cmd='go', run=1)
    sent = []
    for k in range(n + 1):
        for tp in TOPICS:
            recs = ref[tp.name]
            if tp.name == CTRL_T:
                block = recs[k:k + 4] if k % 4 == 0 else recs[:0]
            else:
                block = recs[k:k + 1]
            if not len(block):
                continue
            log = rec.logs[tp.name]
            got = log.messages
            before = time.time_ns()
            pubs[tp.name].publish(enc[tp.name](block) if len(block) > 1
                                  else enc[tp.name](block[0]))
            # one at a time: the executor takes ready subscriptions in its own order
            spin_until(ex, lambda: log.messages > got, f'{tp.name} {k}')
            sent.append((tp.name, before, time.time_ns()))
        if k == n // 2:
            estop.publish(String(data='probe: halfway'))
            conn = rec.conns[ESTOP_TOPIC.name]
            spin_until(ex, lambda: rec.writer.counts[conn.id], 'the e-stop recorded')
    spin_until(ex, lambda: all(lg.complete for lg in rec.logs.values()), 'every record')
    send(cmd='close', run=1)
    spin_until(ex, lambda: rec.writer is None, 'the bag to close')
    return ref, sent


def test_lockstep_bag_is_logged_on_simulation_time(ros, tmp_path):
    """A lock-step bag: every data message at epoch + t of its first record, /clock at
    100 Hz of simulated time from the epoch to the last stick state, control, status and
    e-stop messages at the simulated time of the latest stick state (never past the last,
    never before the epoch); the bag says so, and carries the contract's QoS."""
    bag = tmp_path / 'bag'
    n = 30
    ref, _ = record_run(ros, bag, 'lockstep', n)
    custom, msgs, conns = read_bag(bag)
    assert custom['nms.log_time'] == 'simulation'
    epoch = int(custom['nms.sim_epoch_ns'])
    h = ref[STICK_T][1, 1]
    assert_on_sim_time(msgs, epoch, round(n * h * 1e9))
    assert len(msgs[CTRL_T]) == -(-n // 4)  # blocks
    # the e-stop arrived after stick state n/2 and before n/2 + 1 was sent
    (stamp, _), = msgs[ESTOP_TOPIC.name]
    assert stamp == epoch + round(n // 2 * h * 1e9)
    for topic in (CONTROL_TOPIC.name, STATUS_TOPIC.name):
        stamps = [s for s, _ in msgs[topic]]
        assert stamps == sorted(stamps), topic
        assert epoch <= stamps[0] and stamps[-1] <= epoch + round(n * h * 1e9), topic
    # before the first stick state, at the epoch (the close closes the bag: not in it)
    (prepare, _), (go, _) = msgs[CONTROL_TOPIC.name]
    assert prepare == go == epoch
    assert_contract_qos(conns)
    assert set(conns) == {tp.name for tp in TOPICS} | {
        CONTROL_TOPIC.name, STATUS_TOPIC.name, ESTOP_TOPIC.name, EXPERIMENTER_TOPIC.name,
        '/clock'}
    assert 'Duration:          0.060 s (simulated time, first to last message)' in \
        B.info(bag).splitlines()


def test_realtime_bag_is_logged_on_the_wall_clock(ros, tmp_path):
    """A real-time bag: each message at its arrival on the wall clock (after it was
    published, before the recorder had taken it), no /clock; the contract's QoS too."""
    bag = tmp_path / 'bag'
    _, sent = record_run(ros, bag, 'realtime', 20)
    custom, msgs, conns = read_bag(bag)
    assert custom['nms.log_time'] == 'wall_clock' and 'nms.sim_epoch_ns' not in custom
    assert '/clock' not in msgs and '/clock' not in conns
    got = sorted((s, topic) for topic, m in msgs.items() if topic.startswith('/nms/') and
                 topic_by_name(topic).layout is not None for s, _ in m)
    assert [topic for _, topic in got] == [topic for topic, _, _ in sent]
    for (stamp, _), (_, before, after) in zip(got, sent):
        assert before <= stamp <= after
    assert_contract_qos(conns)
    assert any('(wall clock, first to last message)' in ln for ln in B.info(bag).splitlines())


def test_lockstep_experiment_bag_spans_its_simulated_duration(tmp_path, domain_id):
    """A 1.5 s lock-step run of the roll-tracking graph (separate processes) gives a bag
    that spans 1.5 s of simulated time, every data message at epoch + t, /clock at
    100 Hz, the contract's QoS; nms bag info says simulated."""
    res = subprocess.run([sys.executable, '-m', 'nms_nodes.cli', 'experiment', '--out',
                          str(tmp_path), '--set', f'domain_id={domain_id}', '--set', 'runs=1',
                          '--set', 'run_in_s=0.5', '--set', 'measure_s=1.0'],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr + res.stdout
    bag = tmp_path / 'run01'
    m = B.manifest(bag)
    sim_ns = round(m['n_ticks'] / m['rate_hz'] * 1e9)
    custom, msgs, conns = read_bag(bag)
    epoch = int(custom['nms.sim_epoch_ns'])
    assert_on_sim_time(msgs, epoch, sim_ns)
    with Reader(bag) as reader:
        assert abs(reader.duration - sim_ns) < 1 * MS
    assert_contract_qos(conns)
    assert 'Duration:          1.500 s (simulated time, first to last message)' in \
        B.info(bag).splitlines()
