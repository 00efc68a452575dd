"""``nms bag record`` (nms_nodes.bag_record) against publishers in a live graph."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rosbags.interfaces import QosDurability, QosReliability
from rosbags.rosbag2 import Reader
from std_msgs.msg import Float64MultiArray, String
import yaml

from nms_msgs_py import STICK_STATE, topic_by_name
from nms_msgs_py.cdr import MultiArrayEncoder
from nms_nodes.nodes.qos import qos_profile

pytestmark = pytest.mark.ros

STICK_T = '/nms/stick/state'
CHAT_T = '/chatter'
SKIP = 40  # every SKIP-th tick is never published: the recording must count it lost


class Talker:
    """Publishes stick states (tick k, t = k / 500) with ticks missing, and strings."""

    def __init__(self, domain_id):
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain_id)
        self.node = Node('nms_test_talker', context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.stick = self.node.create_publisher(Float64MultiArray, STICK_T,
                                                qos_profile(topic_by_name(STICK_T).qos))
        self.chat = self.node.create_publisher(String, CHAT_T, 10)
        self.enc = MultiArrayEncoder(STICK_STATE.label, STICK_STATE.size)
        self.sent: dict[int, bytes] = {}
        self.k = 0

    def step(self):
        k = self.k
        self.k += 1
        if k % SKIP != SKIP // 2:
            rec = np.full(STICK_STATE.size, 0.5) * k
            rec[0], rec[1] = k, k / 500
            raw = self.enc(rec)
            self.sent[k] = raw
            self.stick.publish(raw)
        if k % 10 == 0:
            self.chat.publish(String(data=f'hello {k}'))
        self.ex.spin_once(timeout_sec=0.004)

    def close(self):
        self.ex.remove_node(self.node)
        self.node.destroy_node()
        self.ex.shutdown()
        rclpy.try_shutdown(context=self.ctx)


@pytest.fixture
def talker(domain_id, monkeypatch):
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain_id))
    t = Talker(domain_id)
    yield t
    t.close()


def start_record(domain_id, *args):
    return subprocess.Popen([sys.executable, '-m', 'nms_nodes.cli', 'bag', 'record',
                             '--domain-id', str(domain_id), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def talk_until(talker, cond, what, timeout=60.0):
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, f'timed out after {timeout} s waiting for {what}'
        talker.step()


def finish(proc):
    try:
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err + out
    return out, err


def read(bag):
    with Reader(bag) as reader:
        msgs: dict[str, list] = {}
        for conn, _, raw in reader.messages():
            msgs.setdefault(conn.topic, []).append(bytes(raw))
        conns = {c.topic: c for c in reader.connections}
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    return msgs, conns, meta['custom_data']


def check_stick(talker, msgs, stats):
    """The recorded stick states are the published ones from the first recorded on, bytes
    identical, none missing; the skipped ticks among them are counted lost, none else."""
    got = msgs[STICK_T]
    ticks = sorted(k for k, raw in talker.sent.items() if raw in set(got))
    first, last = ticks[0], ticks[-1]
    assert got == [talker.sent[k] for k in range(first, last + 1) if k in talker.sent]
    skipped = sum(1 for k in range(first, last + 1) if k not in talker.sent)
    assert skipped >= 2
    rec = stats[STICK_T]['records']
    assert rec['lost'] == skipped and rec['count'] == len(got) and rec['reordered'] == 0
    assert stats[STICK_T]['messages'] == len(got)


def test_record_named_topics_for_a_duration(talker, tmp_path, domain_id):
    """-o DIR TOPIC TOPIC --duration: both topics recorded until the duration is up, the bag
    closed; the stick's loss accounting finds exactly the ticks never published; the
    offered QoS is recorded; the counts are printed and kept in custom_data."""
    bag = tmp_path / 'rec'
    # the duration counts from the start, discovery included (seconds on a loaded host)
    proc = start_record(domain_id, '-o', str(bag), STICK_T, CHAT_T, '--duration', '4')
    talk_until(talker, lambda: proc.poll() is not None, 'the recording to end')
    out, err = finish(proc)
    msgs, conns, custom = read(bag)
    assert set(msgs) == {STICK_T, CHAT_T}
    stats = json.loads(custom['nms.record_stats'])
    assert custom['nms.log_time'] == 'wall_clock'
    check_stick(talker, msgs, stats)
    # the talker's pace over what is left of 4 s after discovery (up to 3.8 s here)
    assert len(msgs[STICK_T]) > 20
    assert stats[CHAT_T]['messages'] == len(msgs[CHAT_T]) > 5
    assert 'records' not in stats[CHAT_T]  # not an nms data topic: messages only
    (q,) = conns[STICK_T].ext.offered_qos_profiles
    assert q.reliability == QosReliability.RELIABLE and q.durability == QosDurability.VOLATILE
    assert q.depth == topic_by_name(STICK_T).qos.depth
    assert f'recorded {len(msgs[STICK_T]) + len(msgs[CHAT_T])} messages on 2 topics' in out
    assert '(stopped: 4 s)' in out
    assert f'{STICK_T}: {len(msgs[STICK_T])} messages' in out
    assert f'records, {stats[STICK_T]["records"]["lost"]} lost, 0 reordered' in out


def test_record_all_until_ctrl_c(talker, tmp_path, domain_id):
    """-a records every topic that is not hidden; Ctrl-C ends it with the bag closed."""
    bag = tmp_path / 'all'
    proc = start_record(domain_id, '-o', str(bag), '-a')
    # the writer flushes its chunk every 0.25 s: the file grows once messages come in; 60 kB
    # hold some 250 stick states, several skipped ticks (20 kB held 71 and one skip in CI:
    # the other topics share the bytes)
    talk_until(talker, lambda: sum(f.stat().st_size for f in bag.glob('*.mcap')) > 60000,
               'messages in the bag')
    proc.send_signal(signal.SIGINT)
    talk_until(talker, lambda: proc.poll() is not None, 'the recording to end', timeout=20)
    out, _ = finish(proc)
    msgs, conns, custom = read(bag)
    assert {STICK_T, CHAT_T} <= set(msgs) and not any('/_' in t for t in conns)
    check_stick(talker, msgs, json.loads(custom['nms.record_stats']))
    assert '(stopped: Ctrl-C)' in out


def test_record_mistakes_are_one_line(tmp_path):
    (tmp_path / 'there').mkdir()
    for args, words in (([], 'name the topics to record, or -a'),
                        (['-a', STICK_T], 'give topics or -a, not both'),
                        (['-o', str(tmp_path / 'there'), STICK_T], 'exists'),
                        (['-o', str(tmp_path / 'no' / 'bag'), STICK_T], 'does not exist'),
                        (['--duration', '0', STICK_T], '--duration 0: must be > 0')):
        res = subprocess.run([sys.executable, '-m', 'nms_nodes.cli', 'bag', 'record', *args],
                             capture_output=True, text=True, timeout=60, cwd=tmp_path)
        assert res.returncode == 2 and res.stderr.count('\n') == 1, res.stderr
        assert res.stderr.startswith('nms: error: ') and words in res.stderr, res.stderr
