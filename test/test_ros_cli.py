"""``nms node|topic|param|service`` (nms_nodes.ros_cli): the YAML-to-message setter and the
record formats directly, then every command against one real-time nms experiment and a
foreign rclpy node (std_msgs/String publisher and subscription, std_srvs/SetBool service)
that share a ROS domain for the whole module."""

import argparse
import os
from pathlib import Path
import re
import shutil
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from nms_msgs_py import DISPLAY_STATE, STICK_STATE
from nms_msgs_py.cdr import MultiArrayEncoder
from nms_nodes import ros_cli as R
from nms_nodes.errors import ConfigError, NmsError, ParamError
from reruns import DISCOVERY
from test_safety import wait_for


def nms(*argv) -> int:
    """Run ``nms <argv>`` through the parsers add_commands builds (as nms_nodes.cli will)."""
    p = argparse.ArgumentParser(prog='nms')
    R.add_commands(p.add_subparsers(dest='command', required=True))
    args = p.parse_args([str(a) for a in argv])
    return args.func(args)


# Listings look at the graph this long (s): more than the default, as the shared test host
# under load has taken 3 s to discover a participant.
SPIN = ('--spin-time', 5)


# --- without a graph --------------------------------------------------------------------------

def test_set_message_fields_sets_nested_arrays_and_sequences():
    from geometry_msgs.msg import PoseArray
    from std_msgs.msg import Float64MultiArray
    msg = PoseArray()
    R.set_message_fields(msg, {'header': {'frame_id': 'map', 'stamp': {'sec': 3}},
                               'poses': [{'position': {'x': 1, 'y': 2.5}},
                                         {'orientation': {'w': 1}}]})
    assert msg.header.frame_id == 'map' and msg.header.stamp.sec == 3
    assert [(p.position.x, p.position.y) for p in msg.poses] == [(1.0, 2.5), (0.0, 0.0)]
    assert msg.poses[1].orientation.w == 1.0
    arr = Float64MultiArray()
    R.set_message_fields(arr, {'layout': {'dim': [{'label': 'a', 'size': 2, 'stride': 2}]},
                               'data': [1, 2.5]})
    assert arr.layout.dim[0].label == 'a' and list(arr.data) == [1.0, 2.5]
    back = R.message_to_dict(arr)
    assert back == {'layout': {'dim': [{'label': 'a', 'size': 2, 'stride': 2}],
                               'data_offset': 0}, 'data': [1.0, 2.5]}
    from sensor_msgs.msg import Imu
    imu = Imu()  # fixed-size array double[9]
    R.set_message_fields(imu, {'orientation_covariance': list(range(9))})
    assert list(imu.orientation_covariance) == [float(i) for i in range(9)]


@pytest.mark.parametrize('values, match', [
    ({'dta': 'x'}, r"std_msgs/msg/String has no field 'dta' \(fields: data\)"),
    ('hello', 'expected a mapping'),
])
def test_set_message_fields_names_what_is_wrong(values, match):
    from std_msgs.msg import String
    with pytest.raises(ConfigError, match=match):
        R.set_message_fields(String(), values)


@pytest.mark.parametrize('type_, values, match', [
    ('std_msgs/msg/Int8', {'data': 300}, r'Int8.data: 300 is out of range for int8 \[-128, 127'),
    ('std_msgs/msg/UInt64', {'data': -1}, r'out of range for uint64 \[0, 18446744073709551615'),
    ('sensor_msgs/msg/Imu', {'orientation_covariance': [0.0]}, r'expected 9 values, got 1'),
    ('std_msgs/msg/Int32', {'data': 1.5}, r'1.5 is not a valid int32'),
    ('std_msgs/msg/Bool', {'data': 'yes'}, r"'yes' is not a valid boolean"),
    ('geometry_msgs/msg/Point', {'x': [1]}, r'\[1\] is not a valid double'),
    ('std_msgs/msg/Float64MultiArray', {'data': 3}, r'data: expected a list'),
])
def test_wrong_values_are_one_line_config_errors(type_, values, match):
    with pytest.raises(ConfigError, match=match) as exc:
        R.set_message_fields(R.message_type(type_)(), values)
    assert '\n' not in str(exc.value)


def test_unknown_types_are_config_errors():
    with pytest.raises(ConfigError, match="'std_msgs/msg/Nope' is not installed"):
        R.message_type('std_msgs/msg/Nope')
    with pytest.raises(ConfigError, match='expected pkg/srv/Name'):
        R.service_type('std_srvs/msg/SetBool')
    assert R.service_type('std_srvs/SetBool').__name__ == 'SetBool'


def test_record_formats_name_fields_with_units():
    rec = np.arange(STICK_STATE.size, dtype=float)
    raw = MultiArrayEncoder(STICK_STATE.label, STICK_STATE.size)(rec)
    assert R.record_layout(raw) is STICK_STATE
    text = R._record_yaml(STICK_STATE, rec, 0, 1).splitlines()
    assert text[:4] == ['# nms/stick_state/1', 'tick: 0', 't: 1.0  # s', 'x_s: 2.0  # rad']
    assert text[-1] == '---'
    header = R._record_csv_header(STICK_STATE).split(',')
    assert header[:3] == ['tick [1]', 't [s]', 'x_s [rad]'] and len(header) == STICK_STATE.size
    assert R._record_csv_row(STICK_STATE, rec).split(',')[:3] == ['0', '1.0', '2.0']
    block = MultiArrayEncoder(DISPLAY_STATE.label, DISPLAY_STATE.size)(
        np.zeros((3, DISPLAY_STATE.size)))
    assert R.record_layout(block) is DISPLAY_STATE
    assert R._record_yaml(DISPLAY_STATE, np.zeros(6), 1, 3).startswith(
        '# nms/display_state/1 record 2/3\n')
    from std_msgs.msg import Float64MultiArray
    from rclpy.serialization import serialize_message
    assert R.record_layout(serialize_message(Float64MultiArray(data=[1.0]))) is None


def test_hz_and_bw_lines_are_ros2s():
    assert R._hz_line([0.002] * 500) == ('average rate: 500.000\n\tmin: 0.002s max: 0.002s '
                                         'std dev: 0.00000s window: 500')
    # the bytes after the first over the window's span: 2 x 208 B in 1 s after the first
    assert R._bw_line([0, 5 * 10**8, 10**9], [208, 208, 208]) == (
        '416 B/s from 3 messages\n\tMessage size mean: 208 B min: 208 B max: 208 B')
    assert R._bw_line([10**9], [208]) is None


# --- against a running graph ------------------------------------------------------------------

def _node_pids(out: Path) -> list[int]:
    """Processes of the experiment in ``out`` (the orchestrator's --out, the nodes'
    --params-file lie under it)."""
    pids = []
    for d in Path('/proc').iterdir():
        try:
            cmd = (d / 'cmdline').read_bytes() if d.name.isdigit() else b''
        except OSError:
            continue
        if str(out).encode() in cmd and b'nms_nodes' in cmd:
            pids.append(int(d.name))
    return pids


class Experiment:
    """A real-time experiment of 600 s in the background (every shipped guard, the
    orchestrator's hang timeout included; its loop in the stick's process), started again
    if it ends (``starts``, printed with -s: 1 in four runs of the module on 2026-12-24)."""

    SETS = ('runs=1', 'run_in_s=1.0', 'measure_s=600.0', 'clock=realtime')

    def __init__(self, root: Path, domain_id: int):
        self.root, self.domain_id, self.starts, self.proc = root, domain_id, 0, None
        self.ended: list[str] = []  # the end of each ended experiment's stderr

    MAX_STARTS = 6  # for the whole module

    def ensure(self):
        """Wait until a run is under way (started again, at most MAX_STARTS times in all, if it
        ended)."""
        while self.proc is None or self.proc.poll() is not None:
            if self.proc is not None:
                self.ended.append(' '.join(self.err.read_text().split()[-40:]))
            if self.starts == self.MAX_STARTS:
                raise AssertionError(f'the experiment ended {self.starts} times: '
                                     + ' | '.join(self.ended))
            self.starts += 1
            self.out = self.root / f'exp{self.starts}'
            args = [sys.executable, '-m', 'nms_nodes.cli', 'experiment', '--out', str(self.out),
                    '--progress', 'none', '--set', f'domain_id={self.domain_id}']
            for s in self.SETS:
                args += ['--set', s]
            self.err = self.root / f'exp{self.starts}.stderr'
            with open(self.err, 'w') as err:  # a file: a pipe nobody reads could fill up
                self.proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=err)
            try:
                wait_for(lambda: self.proc.poll() is not None or sum(
                    f.stat().st_size for f in (self.out / 'run01').glob('*.mcap')) > 100_000,
                    60, 'the run to start')
            except AssertionError:
                self.stop()
                raise
        return self

    def check(self, check, attempts: int = 3):
        """Run ``check()`` on a running graph; again (at most ``attempts`` times) if it failed
        because the experiment ended meanwhile."""
        for attempt in range(attempts):
            self.ensure()
            try:
                return check()
            except (AssertionError, NmsError):
                if self.proc.poll() is None or attempt == attempts - 1:
                    raise

    def stop(self):
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)  # the orchestrator stops its nodes in order
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for out in (d for d in self.root.glob('exp*') if d.is_dir()):
            for pid in _node_pids(out):
                os.kill(pid, signal.SIGKILL)
            wait_for(lambda: not _node_pids(out), 10, 'the node processes to exit')


class Spun:
    """An rclpy node of its own context on ``domain_id``, spun on a thread of its own until
    :meth:`close`; ``setup(node)`` makes its endpoints before the spinning starts."""

    def __init__(self, domain_id: int, name: str, namespace: str | None = None):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        self.rclpy = rclpy
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain_id)
        self.node = rclpy.create_node(name, namespace=namespace, context=self.ctx)
        self.setup(self.node)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.running = True
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def setup(self, node):
        raise NotImplementedError

    def _spin(self):
        while self.running:
            self.ex.spin_once(timeout_sec=0.05)

    def close(self):
        self.running = False
        self.thread.join(5)
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.ctx)


class Foreign(Spun):
    """An rclpy node that is not nms': String publisher, String subscription, SetBool."""

    def __init__(self, domain_id: int):
        self.received, self.flag, self.n = [], None, 0
        super().__init__(domain_id, 'foreign_talker', '/lab')

    def setup(self, node):
        from std_msgs.msg import String
        from std_srvs.srv import SetBool
        self.pub = node.create_publisher(String, '/chatter', 10)
        node.create_subscription(String, '/lab/input', lambda m: self.received.append(m.data),
                                 10)
        node.create_service(SetBool, '/lab/set_flag', self._set_flag)
        node.create_timer(0.05, self._talk)

    def _talk(self):
        self.n += 1
        self.pub.publish(self.pub.msg_type(data=f'hello {self.n}'))

    def _set_flag(self, req, res):
        self.flag = req.data
        res.success, res.message = True, f'flag is {req.data}'
        return res


@pytest.fixture(scope='module')
def graph(tmp_path_factory):
    """(domain, Experiment, Foreign) on a domain of this module's own."""
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    domain = 1 + (os.getpid() * 7 + 61) % 100
    root = tmp_path_factory.mktemp('ros_cli')
    exp = Experiment(root, domain)
    foreign = Foreign(domain)
    try:
        exp.ensure()
        yield domain, exp, foreign
    finally:
        foreign.close()
        exp.stop()
        # shown with pytest -s: how often the loaded host made the real-time run abort
        print(f'\nexperiment started {exp.starts} time(s); ended: {exp.ended}')
        shutil.rmtree(root, ignore_errors=True)



@pytest.mark.ros
def test_node_list_shows_the_nms_nodes_and_a_foreign_one(graph, capsys):
    domain, exp, _ = graph

    def check():
        assert nms('node', 'list', '--domain-id', domain, *SPIN) == 0
        names = capsys.readouterr().out.split()
        for n in ('stick_servo', 'arm_plant', 'nms_controller', 'pilot_display', 'recorder'):
            assert f'/{n}' in names, names
        assert '/lab/foreign_talker' in names
        assert not any(n.startswith('/_') for n in names)  # the CLI's own node is hidden
        assert nms('node', 'info', '/lab/foreign_talker', '--domain-id', domain) == 0
        info = capsys.readouterr().out
        assert info.startswith('/lab/foreign_talker\n  Subscribers:\n    /lab/input: '
                               'std_msgs/msg/String\n'), info
        assert '  Publishers:\n    /chatter: std_msgs/msg/String\n' in info
        assert '    /lab/set_flag: std_srvs/srv/SetBool\n' in info
    exp.check(check)


@pytest.mark.ros
def test_topic_list_and_info_show_types_and_endpoints(graph, capsys):
    domain, exp, _ = graph

    def check():
        assert nms('topic', 'list', '-t', '--domain-id', domain, *SPIN) == 0
        lines = capsys.readouterr().out.splitlines()
        from nms_msgs_py import DATA_TOPICS
        for tp in DATA_TOPICS:
            assert f'{tp.name} [{tp.msg_type}]' in lines, lines
        assert '/chatter [std_msgs/msg/String]' in lines
        assert nms('topic', 'info', '/nms/stick/state', '--verbose', '--domain-id', domain,
                   *SPIN) == 0
        out = capsys.readouterr().out
        assert out.startswith('Type: std_msgs/msg/Float64MultiArray\n\nPublisher count: 1\n\n')
        # in real time the arm and the pilot take the stick state in the stick's process:
        # the recorder alone reads it over DDS (lock-step: the arm, the pilot and it)
        assert 'Subscription count: 1\n' in out
        assert 'Node name: stick_servo' in out and 'Reliability: RELIABLE' in out
    exp.check(check)


class Reader(Spun):
    """A second reader of ``topic`` in this process (its own rclpy context and thread, the
    tools' best-effort QoS): each message's writer stamp and reception stamp (ns), the
    reference that ``hz`` and ``bw`` are checked against. The real-time graph's own rate is
    not theirs to check: on a host whose hypervisor takes 12 % of each core (steal, measured
    on 2026-12-24) it published the stick state at 424-448 Hz (test_graph checks the loop)."""

    def __init__(self, domain_id: int, topic: str):
        self.topic, self.stamps, self.lock = topic, [], threading.Lock()
        super().__init__(domain_id, 'reference_reader')
        wait_for(lambda: len(self.stamps) > 100, 30, f'the reference reader to get {topic}')

    def setup(self, node):
        from std_msgs.msg import Float64MultiArray
        node.create_subscription(Float64MultiArray, self.topic, self._take, R._best_effort(),
                                 raw=True)

    def _take(self, _raw, info):
        with self.lock:
            self.stamps.append((info['source_timestamp'], info['received_timestamp']))

    def last(self, n: int) -> np.ndarray:
        """The last ``n`` messages' (writer, reception) stamps (ns), as an (n, 2) array."""
        with self.lock:
            return np.array(self.stamps[-n:], dtype=np.int64)


@pytest.fixture
def reader(graph):
    r = Reader(graph[0], '/nms/stick/state')
    try:
        yield r
    finally:
        r.close()


def _rate(stamps) -> float:
    """Messages per second over ``stamps`` (ns): intervals over their span."""
    return (len(stamps) - 1) / ((stamps[-1] - stamps[0]) * 1e-9)


@pytest.mark.ros
def test_hz_of_the_stick_state_is_the_rate_it_was_published_at(graph, reader, capsys):
    """3 s of arrivals: the rate ``hz`` prints is that of the messages' writer stamps over
    its window, within 1 % of the reference reader's over the same number of messages up to
    the same moment (a message ``hz`` lost would stretch its window and show)."""
    domain, exp, _ = graph

    def measure():
        assert nms('topic', 'hz', '/nms/stick/state', '--duration', 3, '--domain-id',
                   domain) == 0
        return capsys.readouterr().out, reader.last(200_000)
    out, ref = exp.check(measure)
    assert out.startswith('Subscribed to [/nms/stick/state]\n')
    last = out.strip().splitlines()[-1]
    assert re.fullmatch(r'\tmin: \d\.\d{3}s max: \d\.\d{3}s std dev: \d\.\d{5}s '
                        r'window: \d+', last), out
    rate = float(re.findall(r'^average rate: ([0-9.]+)$', out, re.M)[-1])
    window = int(last.rsplit(' ', 1)[1])
    assert window / rate > 2.5, out  # about 3 s of intervals, each one in
    assert window < len(ref), (window, len(ref))
    expected = _rate(ref[-window - 1:, 0])
    assert rate == pytest.approx(expected, rel=0.01), (out, expected)
    assert 300.0 < rate <= 505.0, out  # a 500 Hz stick, whatever the host takes from it


@pytest.mark.ros
def test_bw_of_the_stick_state(graph, reader, capsys):
    """Message sizes exactly; the bandwidth of the last 100 messages within 10 % of their
    size times the rate at which the reference reader received its last 100."""
    domain, exp, _ = graph
    size = len(MultiArrayEncoder(STICK_STATE.label, STICK_STATE.size)(
        np.zeros(STICK_STATE.size)))  # every stick state message has this size
    kb = f'{size / 1000:.2f} KB'

    def measure():
        assert nms('topic', 'bw', '/nms/stick/state', '--duration', 2.5, '--domain-id',
                   domain) == 0
        return capsys.readouterr().out, reader.last(100)
    out, ref = exp.check(measure)
    assert out.startswith('Subscribed to [/nms/stick/state]\n')
    reports = re.findall(r'^([0-9.]+) (K?B)/s from (\d+) messages\n\tMessage size mean: '
                         r'(.*)$', out, re.M)
    assert reports, out
    for bw, unit, n, sizes in reports:
        one = kb if unit == 'KB' else f'{size} B'  # the unit follows the bandwidth
        assert sizes == f'{one} min: {one} max: {one}', out
    bw, unit, n, sizes = reports[-1]
    expected = size * _rate(ref[:, 1]) / 1000
    assert unit == 'KB' and n == '100', out
    assert float(bw) == pytest.approx(expected, rel=0.1), (out, expected)


@pytest.mark.ros
def test_echo_once_shows_named_fields_with_units(graph, capsys):
    domain, exp, _ = graph

    def check():
        assert nms('topic', 'echo', '/nms/stick/state', '--once', '--domain-id', domain) == 0
        out = capsys.readouterr().out
        assert out.startswith('# nms/stick_state/1\ntick: ')
        assert re.search(r'^x_s: -?\d\S*  # rad$', out, re.M), out
        assert out.count('---') == 1
        import yaml
        rec = yaml.safe_load(out.split('---')[0])
        assert list(rec) == list(STICK_STATE.names)
        assert rec['t'] == pytest.approx(rec['tick'] / 500)
        assert nms('topic', 'echo', '/nms/stick/state', '--once', '--raw', '--domain-id',
                   domain) == 0
        raw = yaml.safe_load(capsys.readouterr().out.split('---')[0])
        assert raw['layout']['dim'][0]['label'] == STICK_STATE.label
        assert len(raw['data']) == STICK_STATE.size
    exp.check(check)


@pytest.mark.ros
def test_echo_csv_writes_a_header_and_rows(graph, capsys):
    domain, exp, _ = graph

    def check():
        assert nms('topic', 'echo', '/nms/stick/state', '--csv', '--times', 5, '--domain-id',
                   domain) == 0
        lines = capsys.readouterr().out.splitlines()
        assert lines[0] == R._record_csv_header(STICK_STATE) and lines[0].startswith(
            'tick [1],t [s],x_s [rad],xd_s [rad/s],')
        rows = np.array([[float(v) for v in ln.split(',')] for ln in lines[1:]])
        assert rows.shape == (5, STICK_STATE.size)
        # in order, none twice; a best-effort viewer may lose some under load, by design
        # (a 7-tick gap once in five runs of the module, on a host losing 12 % to steal)
        assert (np.diff(rows[:, 0]) >= 1).all()
        np.testing.assert_allclose(rows[:, 1], rows[:, 0] / 500.0)
    exp.check(check)


@pytest.mark.ros
@DISCOVERY
def test_param_get_set_list_dump(graph, capsys):
    domain, exp, _ = graph

    def check():
        assert nms('param', 'get', 'stick_servo', 'rate_hz', '--domain-id', domain) == 0
        assert capsys.readouterr().out == 'Double value is: 500.0\n'
        with pytest.raises(ParamError) as exc:
            nms('param', 'set', '/stick_servo', 'rate_hz', '400', '--domain-id', domain)
        assert str(exc.value) == ("/stick_servo: setting parameter 'rate_hz' to 400 failed: "
                                  'Trying to set a read-only parameter: rate_hz.')
        assert nms('param', 'get', 'stick_servo', 'rate_hz', '--hide-type',
                   '--domain-id', domain) == 0
        assert capsys.readouterr().out == '500.0\n'  # unchanged
        assert nms('param', 'list', 'stick_servo', '--domain-id', domain) == 0
        assert '  rate_hz\n' in capsys.readouterr().out
        assert nms('param', 'dump', 'stick_servo', '--domain-id', domain) == 0
        import yaml
        dump = yaml.safe_load(capsys.readouterr().out)
        assert dump['/stick_servo']['ros__parameters']['rate_hz'] == 500.0
    exp.check(check)


@pytest.mark.ros
@DISCOVERY
def test_foreign_node_is_echoed_called_and_published_to(graph, capsys):
    domain, _, foreign = graph
    assert nms('topic', 'echo', '/chatter', '--once', '--domain-id', domain) == 0
    out = capsys.readouterr().out
    assert re.fullmatch(r'data: hello \d+\n---\n', out), out
    assert nms('service', 'call', '/lab/set_flag', 'std_srvs/srv/SetBool', '{data: true}',
               '--domain-id', domain) == 0
    out = capsys.readouterr().out
    assert out == ('requester: making request: std_srvs.srv.SetBool_Request(data=True)\n\n'
                   "response:\nstd_srvs.srv.SetBool_Response(success=True, message='flag is "
                   "True')\n\n")
    assert foreign.flag is True
    with pytest.raises(ConfigError, match='service /lab/set_flag is a std_srvs/srv/SetBool, '
                       'not a std_srvs/srv/Trigger'):
        nms('service', 'call', '/lab/set_flag', 'std_srvs/srv/Trigger', '--domain-id', domain)
    assert nms('topic', 'pub', '/lab/input', 'std_msgs/msg/String', '{data: ping}', '--once',
               '--domain-id', domain) == 0
    assert "publishing #1: std_msgs.msg.String(data='ping')" in capsys.readouterr().out
    wait_for(lambda: 'ping' in foreign.received, 5, 'the published message to arrive')
    t0 = time.monotonic()
    assert nms('topic', 'pub', '/lab/input', 'std_msgs/String', '{data: tick}', '--times', 3,
               '--rate', 10, '--domain-id', domain) == 0
    assert time.monotonic() - t0 > 0.2  # three messages at 10 Hz span 0.2 s
    wait_for(lambda: foreign.received.count('tick') == 3, 5, 'three messages to arrive')
    assert nms('service', 'list', '-t', '--domain-id', domain, *SPIN) == 0
    assert '/lab/set_flag [std_srvs/srv/SetBool]' in capsys.readouterr().out.splitlines()


@pytest.mark.ros
def test_what_is_not_there_is_said_in_one_line(graph, monkeypatch):
    domain, exp, _ = graph

    def check():
        cases = [(('node', 'info', 'nobody'), 'node /nobody not found on ROS domain'),
                 (('topic', 'echo', '/nothing', '--once'), 'topic /nothing: no publisher on ROS'),
                 (('param', 'get', 'nobody', 'x'), 'node /nobody not found'),
                 (('service', 'call', '/nothing', 'std_srvs/srv/Trigger'),
                  'service /nothing not found')]
        for argv, want in cases:
            with pytest.raises(NmsError, match=want) as exc:
                nms(*argv, '--timeout', '0.3', '--domain-id', domain)
            assert '\n' not in str(exc.value)
        with pytest.raises(ParamError, match=r"/stick_servo: parameter 'nope' is not set"):
            nms('param', 'get', 'stick_servo', 'nope', '--domain-id', domain)
        monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))  # the default domain
        with pytest.raises(NmsError, match=f'node /nobody not found on ROS domain {domain} '):
            nms('node', 'info', 'nobody', '--timeout', 0.3)
        monkeypatch.setenv('ROS_DOMAIN_ID', 'lab')
        with pytest.raises(ConfigError, match=r"ROS_DOMAIN_ID='lab': not a ROS domain"):
            nms('node', 'list')
    exp.check(check)


@pytest.mark.ros
def test_a_participant_that_will_not_close_does_not_hold_the_command(capsys):
    # the hang once seen in CI (destroy_node inside Fast DDS), stood in for by a destroy
    # that waits: close returns after its timeout, says so, and the participant goes later
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    session = R.GraphSession(1 + (os.getpid() * 11 + 7) % 100)
    release, real = threading.Event(), session.node.destroy_node

    def held():
        release.wait(30)
        real()
    session.node.destroy_node = held
    session.CLOSE_TIMEOUT_S = 0.5
    t0 = time.monotonic()
    session.close()
    took = time.monotonic() - t0
    release.set()
    assert 0.5 <= took < 5, took
    assert 'did not close within 0.5 s' in capsys.readouterr().err
    wait_for(lambda: not session.ctx.ok(), 10, 'the context to shut down')
