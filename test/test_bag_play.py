"""``nms bag play`` (nms_nodes.bag_play) against live subscribers, and the DUECA-style replay:
a recorded run's pilot moment played into a stick servo of its own reproduces the run's stick.
"""

import json
import signal
import subprocess
import sys
import time

import numpy as np
from numpy.testing import assert_array_equal
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray, String

from nms_msgs_py import ARM_STATE, CONTROL_TOPIC, STATUS_TOPIC, topic_by_name
from nms_msgs_py.cdr import MultiArrayEncoder, records
from nms_msgs_py.contract import QosSpec
from nms_nodes import bag as B
from nms_nodes import graph as G
from nms_nodes.bag_play import parse_rate, parse_remaps
from nms_nodes.config import default_node_parameters
from nms_nodes.errors import ConfigError
from nms_nodes.nodes.qos import qos_profile
from nms_nodes.nodes.recorder import offered_qos
from nms_nodes.nodes.stick_servo import StickServoNode

pytestmark = pytest.mark.ros

ARM_T = '/nms/arm/state'
STICK_T = '/nms/stick/state'
# topics of these tests' own (another graph on the domain must not reach the probe)
REC_T = '/nms_test_play/arm'
CHAT_T = '/nms_test_play/chatter'
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
T0 = 1_700_000_000 * 10 ** 9  # log time of the first message (ns)


def string_cdr(text: str) -> bytes:
    """A String as it travels (and as the recorder records it): rmw pads the serialised
    payload to a multiple of 4 bytes, rosbags' serialiser does not."""
    raw = bytes(TYPESTORE.serialize_cdr(TYPESTORE.types['std_msgs/msg/String'](data=text),
                                        'std_msgs/msg/String'))
    return raw + b'\0' * (-len(raw) % 4)


def write_bag(bag, arm_hz=100.0, chat_hz=20.0, span_s=1.0):
    """A bag of arm-state records at ``arm_hz`` (offered reliable, volatile, depth 4000) and
    strings at ``chat_hz`` (offered best effort, transient local), over ``span_s``; returns
    {topic: [(log time ns, raw)]} in log-time order."""
    enc = MultiArrayEncoder(ARM_STATE.label, ARM_STATE.size)
    msgs: dict[str, list] = {REC_T: [], CHAT_T: []}
    for k in range(int(span_s * arm_hz) + 1):
        rec = np.arange(ARM_STATE.size, dtype=float) + k
        rec[0], rec[1] = k, k / arm_hz
        msgs[REC_T].append((T0 + round(k * 1e9 / arm_hz), enc(rec)))
    for k in range(int(span_s * chat_hz) + 1):
        msgs[CHAT_T].append((T0 + round(k * 1e9 / chat_hz) + 1000, string_cdr(f'hello {k}')))
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        arm = w.add_connection(REC_T, 'std_msgs/msg/Float64MultiArray', typestore=TYPESTORE,
                               offered_qos_profiles=[offered_qos(QosSpec())])
        chat = w.add_connection(CHAT_T, 'std_msgs/msg/String', typestore=TYPESTORE,
                                offered_qos_profiles=[offered_qos(
                                    QosSpec('best_effort', 'transient_local', 10))])
        # written out of order as the recorder does (a lock-step pilot leads the stick)
        for topic, conn in ((CHAT_T, chat), (REC_T, arm)):
            for stamp, raw in msgs[topic]:
                w.write(conn, stamp, raw)
    return msgs


class Probe:
    """Subscribers in a private context on the test's domain: arrival time and bytes."""

    def __init__(self, domain_id):
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain_id)
        self.node = Node('nms_test_probe', context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.got: dict[str, list] = {}
        self.subs = {}
        self.extra = []

    def listen(self, topic, cls, qos=None):
        self.got[topic] = []
        qos = qos or QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE)
        self.subs[topic] = self.node.create_subscription(
            cls, topic, lambda raw: self.got[topic].append((time.monotonic(), bytes(raw))),
            qos, raw=True)

    def spin_while(self, cond, what, timeout=30.0):
        end = time.monotonic() + timeout
        while cond():
            assert time.monotonic() < end, f'timed out after {timeout} s waiting for {what}'
            self.ex.spin_once(timeout_sec=0.005)

    def close(self):
        for n in [self.node] + self.extra:
            self.ex.remove_node(n)
            n.destroy_node()
        self.ex.shutdown()
        rclpy.try_shutdown(context=self.ctx)


@pytest.fixture
def probe(domain_id, monkeypatch):
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain_id))
    p = Probe(domain_id)
    yield p
    p.close()


def start_play(bag, domain_id, *args):
    # discovery takes 0.25 or 2.3 s, longer on a loaded machine: wait long enough for it
    return subprocess.Popen([sys.executable, '-m', 'nms_nodes.cli', 'bag', 'play', str(bag),
                             '--domain-id', str(domain_id), '--wait-for-subscribers', '20',
                             *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def run_play(probe, bag, domain_id, *args, timeout=60.0, before=None):
    """Play while the probe spins (after ``before(proc)``, if given); (stdout, stderr) of the
    finished player (exit 0)."""
    proc = start_play(bag, domain_id, *args)
    try:
        if before is not None:
            before(proc)
        probe.spin_while(lambda: proc.poll() is None, 'the player to end', timeout)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err + out
    # what was acknowledged before the player ended may still wait in our queue
    for _ in range(50):
        probe.ex.spin_once(timeout_sec=0.01)
    return out, err


def test_parse_rate_and_remaps():
    assert parse_rate('2') == 2.0 and parse_rate('max') == 0.0 and parse_rate('0') == 0.0
    for bad in ('-1', 'fast', 'inf', 'nan'):
        with pytest.raises(ConfigError, match='--rate'):
            parse_rate(bad)
    assert parse_remaps(['/a:=/b', 'c:=d']) == {'/a': '/b', '/c': '/d'}
    with pytest.raises(ConfigError, match="--remap '/a=/b': expected FROM:=TO"):
        parse_remaps(['/a=/b'])


def test_play_at_rate_two_every_message_in_order_on_time(probe, tmp_path, domain_id):
    """--rate 2 --clock: every message of both topics arrives, in its topic's order, bytes
    identical, each within 25 ms of its schedule ((t - t0) / 2 after the first), the arm
    states at 200 Hz within 2 %; the player's publishers offer the QoS the bag recorded;
    /clock carries the bag time, rising, from the first to the last log time."""
    bag = tmp_path / 'bag'
    sent = write_bag(bag, span_s=2.0)
    probe.listen(REC_T, Float64MultiArray)
    probe.listen(CHAT_T, String, QoSProfile(depth=100,
                                            reliability=ReliabilityPolicy.BEST_EFFORT))
    probe.listen('/clock', Clock, QoSProfile(depth=1000,
                                             reliability=ReliabilityPolicy.BEST_EFFORT))
    proc = start_play(bag, domain_id, '--rate', '2', '--clock', '50')
    try:
        probe.spin_while(lambda: not probe.got[REC_T], 'the first message')
        qos = {t: probe.node.get_publishers_info_by_topic(t)[0].qos_profile
               for t in (REC_T, CHAT_T)}
        probe.spin_while(lambda: proc.poll() is None, 'the player to end')
        assert proc.returncode == 0, proc.stderr.read()
        out = proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    for _ in range(20):
        probe.ex.spin_once(timeout_sec=0.01)
    assert qos[REC_T].reliability == ReliabilityPolicy.RELIABLE
    assert qos[REC_T].durability == DurabilityPolicy.VOLATILE
    assert qos[CHAT_T].reliability == ReliabilityPolicy.BEST_EFFORT
    assert qos[CHAT_T].durability == DurabilityPolicy.TRANSIENT_LOCAL
    for topic in (REC_T, CHAT_T):
        assert [raw for _, raw in probe.got[topic]] == [raw for _, raw in sent[topic]], topic
    w0 = probe.got[REC_T][0][0]
    late = [(w - w0) - (t - T0) * 1e-9 / 2 for topic in (REC_T, CHAT_T)
            for (w, _), (t, _) in zip(probe.got[topic], sent[topic])]
    assert max(np.abs(late)) < 0.025, max(np.abs(late))
    arrivals = np.array([w for w, _ in probe.got[REC_T]])
    rate = (len(arrivals) - 1) / (arrivals[-1] - arrivals[0])
    assert rate == pytest.approx(200.0, rel=0.02)
    clock = [clock_ns(raw) for _, raw in probe.got['/clock']]
    assert clock == sorted(clock) and len(clock) >= 40  # 50 Hz for ~1 s of wall clock
    assert clock[0] == T0 and clock[-1] == max(sent[CHAT_T][-1][0], sent[REC_T][-1][0])
    assert 'played 242 messages on 2 topics' in out and 'at rate 2' in out


def clock_ns(raw: bytes) -> int:
    msg = TYPESTORE.deserialize_cdr(raw, 'rosgraph_msgs/msg/Clock')
    return msg.clock.sec * 10 ** 9 + msg.clock.nanosec


def test_topics_and_remap_and_max_rate(probe, tmp_path, domain_id):
    """--topics plays only those, --remap publishes one under another name; --rate max
    sends 2001 messages far faster than recorded, every one arriving in order."""
    bag = tmp_path / 'bag'
    sent = write_bag(bag, arm_hz=1000.0, span_s=2.0)
    probe.listen('/nms_test_play/replayed', Float64MultiArray)
    probe.listen(REC_T, Float64MultiArray)
    probe.listen(CHAT_T, String)
    out, err = run_play(probe, bag, domain_id, '--rate', 'max', '--topics', REC_T,
                        '--remap', f'{REC_T}:=/nms_test_play/replayed')
    replayed = probe.got['/nms_test_play/replayed']
    # acknowledged means in the probe's queue: its Python callback may be hundreds behind
    probe.spin_while(lambda: len(replayed) < len(sent[REC_T]), 'every message', 10.0)
    assert [raw for _, raw in replayed] == [raw for _, raw in sent[REC_T]]
    assert probe.got[REC_T] == [] and probe.got[CHAT_T] == []
    assert 'played 2001 messages on 1 topics' in out and 'as fast as acknowledged' in out
    # not paced: the 2 s of the bag went out in a fraction of that (the probe's Python
    # callbacks take them at their own pace)
    assert float(out.split(' in ')[-1].split(' s')[0]) < 0.5, out
    assert 'remap' not in err  # the FROM:=TO is the player's, not a global rcl remap


def test_a_late_subscriber_gets_every_message(probe, tmp_path, domain_id):
    """--rate max --require-subscribers: the player waits for a subscriber that appears 5 s
    after it started (longer than the default 3 s wait after which it would have played
    into the void), then delivers every message to it."""
    bag = tmp_path / 'bag'
    sent = write_bag(bag, span_s=0.5)

    def subscribe_late(proc):
        end = time.monotonic() + 5.0
        while time.monotonic() < end:
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.1)
        probe.listen(REC_T, Float64MultiArray)

    _, err = run_play(probe, bag, domain_id, '--rate', 'max', '--topics', REC_T,
                      '--require-subscribers', before=subscribe_late)
    probe.spin_while(lambda: len(probe.got[REC_T]) < len(sent[REC_T]), 'every message', 10.0)
    assert [raw for _, raw in probe.got[REC_T]] == [raw for _, raw in sent[REC_T]]
    assert 'no subscriber' not in err


def test_a_required_subscriber_that_never_comes_is_one_line(tmp_path, domain_id):
    bag = tmp_path / 'bag'
    write_bag(bag, span_s=0.1)
    res = subprocess.run([sys.executable, '-m', 'nms_nodes.cli', 'bag', 'play', str(bag),
                          '--domain-id', str(domain_id), '--topics', REC_T,
                          '--wait-for-subscribers', '0.5', '--require-subscribers'],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and res.stderr == (
        f'nms: error: no subscriber on {REC_T} after 0.5 s (--require-subscribers)\n'), \
        res.stderr
    assert 'played' not in res.stdout


def test_loop_until_interrupted(probe, tmp_path, domain_id):
    """--loop plays the bag again and again; Ctrl-C ends it cleanly (exit 0, a summary)."""
    bag = tmp_path / 'bag'
    sent = write_bag(bag, span_s=0.2)
    probe.listen(REC_T, Float64MultiArray)
    proc = start_play(bag, domain_id, '--rate', '4', '--loop')
    try:
        n = len(sent[REC_T])
        probe.spin_while(lambda: len(probe.got[REC_T]) < 3 * n, 'three passes')
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    raws = [raw for _, raw in probe.got[REC_T]]
    assert raws[:3 * n] == [raw for _, raw in sent[REC_T]] * 3
    assert '(interrupted)' in out and 'passes' in out


def test_play_errors_are_one_line(tmp_path):
    bag = tmp_path / 'bag'
    write_bag(bag, span_s=0.1)
    for args, words in ((['--topics', '/nope'], 'no topic /nope in this bag'),
                        (['--remap', '/nope:=/x'], 'the bag plays no topic /nope'),
                        (['--rate', '-2'], '--rate')):
        res = subprocess.run([sys.executable, '-m', 'nms_nodes.cli', 'bag', 'play', str(bag),
                              *args], capture_output=True, text=True, timeout=60)
        assert res.returncode == 2 and res.stderr.count('\n') == 1, res.stderr
        assert res.stderr.startswith('nms: error: ') and words in res.stderr, res.stderr
    res = subprocess.run([sys.executable, '-m', 'nms_nodes.cli', 'bag', 'play',
                          str(tmp_path / 'none')], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and res.stderr == f'nms: error: {tmp_path / "none"}: no such bag\n'


def overrides(node: str, values: dict) -> list[Parameter]:
    """Parameter overrides for the values that differ from the node's defaults (an empty
    list cannot be an override: rclpy takes it for a byte array)."""
    defaults = default_node_parameters()[node]
    return [Parameter(k, value=v) for k, v in values.items()
            if k not in defaults or v != defaults[k]]


@pytest.mark.slow
def test_replayed_pilot_moment_reproduces_the_recorded_stick(probe, tmp_path, domain_id):
    """DUECA's replay: a lock-step run of the roll-tracking graph is recorded; its
    /nms/arm/state (the pilot's moment) is played into a stick servo started on its own
    (in-process, the run's parameters, prepared and started as the orchestrator does), and
    the stick's states reproduce the recorded /nms/stick/state bit for bit."""
    res = subprocess.run([sys.executable, '-m', 'nms_nodes.cli', 'experiment', '--out',
                          str(tmp_path / 'rec'), '--set', f'domain_id={domain_id}', '--set',
                          'runs=1', '--set', 'run_in_s=0.5', '--set', 'measure_s=1.0'],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr + res.stdout
    bag = tmp_path / 'rec' / 'run01'
    m = B.manifest(bag)
    params = m['config']['node_parameters']
    recorded = B.read_records(bag)[STICK_T]
    n = m['n_ticks']
    assert len(recorded) == n + 1
    # the pilot moment will come from the player, whose start takes longer than the
    # lock-step watchdog's 2 s: a longer watchdog (it never fires in a run that ends)
    over = dict(params['stick_servo'], lockstep_watchdog_s=60.0)
    stick = StickServoNode(context=probe.ctx,
                           parameter_overrides=overrides('stick_servo', over))
    probe.extra.append(stick)
    probe.ex.add_node(stick)
    control = probe.node.create_publisher(String, CONTROL_TOPIC.name,
                                          qos_profile(CONTROL_TOPIC.qos))
    statuses = []
    probe.node.create_subscription(String, STATUS_TOPIC.name,
                                   lambda msg: statuses.append(json.loads(msg.data)),
                                   qos_profile(STATUS_TOPIC.qos))
    stick_tp = topic_by_name(STICK_T)
    states = []
    probe.node.create_subscription(
        Float64MultiArray, STICK_T,
        lambda raw: states.extend(records(raw, stick_tp.layout.label, stick_tp.layout.size)),
        qos_profile(stick_tp.qos), raw=True)
    probe.spin_while(lambda: not (control.get_subscription_count()
                                  and stick.status_pub.get_subscription_count()),
                     'control and status to match')

    def send(**cmd):  # as the orchestrator's _send
        control.publish(String(data=json.dumps({**cmd, 'experiment': 'replay'})))
    blocks = G.message_blocks(params, m['config']['experiment']['block_ticks'])
    send(cmd='prepare', run=1, n_ticks=n, seed=m['seed'], clock='lockstep', blocks=blocks,
         planned={}, trial=None, rt_priority=0, pace_by_recorder=False)
    probe.spin_while(lambda: not [s for s in statuses if s['state'] == 'armed'], 'armed')
    send(cmd='go', run=1)
    probe.spin_while(lambda: not states, 'stick state 0')
    out, _ = run_play(probe, bag, domain_id, '--rate', 'max', '--topics', ARM_T,
                      timeout=120)
    probe.spin_while(lambda: len(states) < n + 1, 'every stick state')
    probe.spin_while(lambda: not [s for s in statuses if s['state'] == 'done'], 'done')
    assert f'played {n} messages on 1 topics' in out
    assert_array_equal(np.array(states), recorded)
