"""A hand on a powered stick in position mode: the stick-perturbation experiment (SPEC A5)
stopped while its fast test signal plays, in real time. An emergency stop (``nms estop
--watch``, the experimenter's client) and Ctrl-C (SIGINT to the orchestrator) each bring
the stick to its safe state: the bag ends in contiguous SAFE_STATE samples (status flag
32) from the first one after the request, braked to rest within the acceleration limit,
the first of them published within test_estop.py's bound of the request's stamp, and the
run is recorded as aborted with its reason.

The stop is sent when the stick itself says the test signal is under way: its status on
``/nms/status`` (10 Hz) reports run 2 (the test; run 1 is a 0.5 s calibration hold) at a
tick 0.6 s past the test signal's start; the bag then shows that the first safe sample
fell inside the test signal with the stick in position mode until it."""

import json
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from nms_msgs_py import PERTURBATION_STATE, STICK_STATE, STATUS_TOPIC
from nms_nodes import bag as B
from nms_nodes import config as C
from nms_nodes.graph.hardware import PHASE, Trial
from nms_nodes.graph.roll_tracking import SAFE_STATE
from nms_nodes.science.models import POSITION

from test_estop import ESTOP, PERIOD_NS, react_parts, safe_tail, strings
from test_safety import assert_no_orphans, finish

pytestmark = pytest.mark.ros

HW_FILE = C.config_dir() / 'experiments' / 'hardware_perturbation.yaml'
#: One calibration hold (0.5 s), then one test: 5 s of run-in, the 2.9 s test signal.
#: The shipped scheduling: SCHED_FIFO for the loop nodes (stick, arm, subject model), the EMG
#: node at normal priority (nothing waits on it tick by tick). With the EMG node FIFO too,
#: this graph's five processes on the 2-CPU VM once left the arm silent for 200 ms a second
#: into a run, so these tests ran with normal scheduling until 2026-12-24 (docs/safety.md).
#: The shipped guards: the arm and the subject model run in the stick's process
#: (``process_layout: loop``), so no other process's stall can starve the stick's loop.
ONE_TEST = ('clock=realtime', 'calibration_moments_nm=[0.0]', 'calibration_hold_s=0.5',
            'repetitions=1', 'signals=[1]', 'offsets_n=[4.5]')
#: The stop goes out this far into the test signal (it lasts 2.9 s).
INTO_SIGNAL_S = 0.6


def start_hw(out, domain_id, *sets):
    args = [sys.executable, '-m', 'nms_nodes.cli', 'experiment', str(HW_FILE), '--out',
            str(out), '--set', f'domain_id={domain_id}']
    for s in (*ONE_TEST, *sets):
        args += ['--set', s]
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


class StickStatus:
    """The stick servo's latest status on ``/nms/status`` (a hidden node on the domain)."""

    def __init__(self, domain_id: int):
        from std_msgs.msg import String
        from nms_nodes.nodes.qos import qos_profile
        from nms_nodes.ros_cli import GraphSession
        self.session = GraphSession(domain_id)
        self.last: dict = {}
        self.session.node.create_subscription(String, STATUS_TOPIC.name, self._on,
                                              qos_profile(STATUS_TOPIC.qos))

    def _on(self, msg):
        st = json.loads(msg.data)
        if st.get('node') == 'stick_servo':
            self.last = st

    def wait(self, proc, cond, what: str, timeout: float = 60.0) -> dict:
        """Until ``cond(status)``; the experiment must still be running."""
        def there():
            if proc.poll() is not None:
                raise AssertionError(f'the experiment ended early: {proc.communicate()}')
            return cond(self.last)
        got = self.session.wait(there, timeout)
        assert got, f'timed out waiting for {what} (last stick status {self.last})'
        return dict(self.last)

    def wait_into_signal(self, proc) -> dict:
        """Until the stick reports run 2 running INTO_SIGNAL_S past the test signal's
        start (and not within a second of its end)."""
        tl = Trial('test', 0, 4.5).timeline(500.0)
        at = tl.start + int(INTO_SIGNAL_S * 500)
        st = self.wait(proc, lambda st: st.get('run') == 2 and st.get('state') == 'running'
                       and (st.get('tick') or 0) >= at, 'the test signal')
        assert st['tick'] < tl.stop - 500, f'too late into the test signal: {st}'
        return st

    def start_until(self, out, domain_id, *sets, until=None, attempts: int = 3):
        """start_hw, then ``until(proc)`` (default: wait_into_signal); a run that the stick's
        watchdog or rate guard stopped before (a host stall of the shared VM: 200 ms seen
        with normal scheduling, as test_safety.start_running) is started again, at most
        ``attempts`` times."""
        for attempt in range(attempts):
            proc = start_hw(out, domain_id, *sets)
            try:
                (until or self.wait_into_signal)(proc)
                return proc
            except AssertionError as exc:
                guard = 'stick_servo: watchdog:' in str(exc) or 'stick_servo: rate:' in str(exc)
                if proc.poll() is None or not guard or attempt == attempts - 1:
                    stop(proc)
                    raise
                assert_no_orphans(out)
                for f in out.iterdir():
                    shutil.rmtree(f) if f.is_dir() else f.unlink()
                self.last = {}
            except BaseException:
                stop(proc)
                raise

    def close(self):
        self.session.close()


def stop(proc):
    """A test that failed before the experiment ended: end it (SIGTERM takes the safety
    path and stops its nodes), SIGKILL if it does not end."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()


@pytest.fixture
def stick_status(domain_id):
    s = StickStatus(domain_id)
    yield s
    s.close()


def check_safe_in_the_test_signal(bag) -> tuple[dict, dict]:
    """The test run's bag: the safe tail (test_estop.safe_tail: contiguous SAFE_STATE
    samples to the end, at rest, braked within 1000 rad/s^2), which is also the run's own
    acceleration limit; its first sample inside the test signal, the stick in position
    mode on it until then. Returns (manifest, the stick's safe-state report)."""
    m = B.manifest(bag)
    assert m['trial']['kind'] == 'test' and m['clock'] == 'realtime'
    _, tail, report = safe_tail(bag, 'realtime')  # braked on the wall clock, SCHED_FIFO
    S = STICK_STATE.index
    limit = m['config']['node_parameters']['stick_servo']['acceleration_limit_rad_s2']
    assert limit == 1000.0            # safe_tail's bound is the run's limit
    acc = np.diff(tail[:, S['xd_s']]) * m['rate_hz']
    assert np.abs(acc).max() <= limit * 1.001
    recs = B.read_records(bag, ['/nms/stick/state', '/nms/perturbation/state'])
    st, pe = recs['/nms/stick/state'], recs['/nms/perturbation/state']
    assert (st[:, 0] == np.arange(len(st))).all() and (pe[:, 0] == np.arange(len(pe))).all()
    first = report['first_safe_tick']
    assert (st[first:, S['status']].astype(int) & SAFE_STATE).all()
    assert not (st[:first, S['status']].astype(int) & SAFE_STATE).any()
    tl = Trial.of(m['trial']).timeline(m['rate_hz'])
    assert tl.start + INTO_SIGNAL_S * m['rate_hz'] <= first < tl.stop, (first, tl)
    # the protocol state stops with the run's steps: its last record is in the test
    assert pe[-1, PERTURBATION_STATE.index['phase']] == PHASE['test']
    # (a record's mode is the mode of the step that produced it: position from start + 1)
    assert (st[tl.start + 1:first + 1, S['mode']] == POSITION).all()
    # it was following the test signal, moving, when it was stopped
    assert np.abs(st[first - 50:first, S['xd_s']]).max() > 0.3
    return m, report


def test_estop_during_the_test_signal_brings_the_stick_to_rest(tmp_path, domain_id,
                                                               stick_status):
    """nms estop --watch (the experimenter's client, started before the experiment; its
    Enter reaches the stick's local e-stop port without discovery) while the test signal plays:
    within test_estop's bound for it (< 50 ms from the request's stamp) the first safe
    sample is on the wire; the stick acknowledges; the reason reaches the manifest."""
    reason = 'hand off the stick: "test signal" 0.6 s in'
    watch = subprocess.Popen(ESTOP + ['--domain-id', str(domain_id), '--watch', '--timeout',
                                      '0.1', '--reason', reason],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    proc = None
    try:
        assert watch.stdout.readline().startswith('watching ROS domain')
        proc = stick_status.start_until(tmp_path, domain_id)
        t_enter = time.time_ns()
        watch.stdin.write('\n')
        watch.stdin.flush()
        ack = watch.stdout.readline()
        assert 'acknowledged' in ack and 'run 2 stopped' in ack, ack
        watch.stdin.write('q\n')
        watch.stdin.flush()
        assert watch.wait(10) == 0
    except BaseException:
        if proc is not None:
            stop(proc)
        raise
    finally:
        watch.kill()
        watch.wait()
    rc, err = finish(proc)
    assert rc == 1 and f'emergency stop: {reason}' in err and err.count('\n') == 1, err
    bag = tmp_path / 'run02'
    m, report = check_safe_in_the_test_signal(bag)
    assert m['aborted'].endswith(f'emergency stop: {reason}')
    assert m['estop']['request_reason'] == reason and m['safe_state']['at_rest']
    stamp = m['estop']['request_stamp_ns']
    assert t_enter <= stamp
    after = report['first_safe_ns'] - stamp
    assert 0 < after < 50e6, f'{after / 1e6:.1f} ms from the request to the safe state'
    assert B.manifest(tmp_path / 'run01')['aborted'] is None    # the hold had ended
    assert not (tmp_path / 'run03').exists()
    assert_no_orphans(tmp_path)


def test_ctrl_c_during_the_test_signal_brings_the_stick_to_rest(tmp_path, domain_id,
                                                                stick_status):
    proc = stick_status.start_until(tmp_path, domain_id)
    proc.send_signal(signal.SIGINT)
    rc, err = finish(proc)
    name = 'interrupted by SIGINT (Ctrl-C)'
    assert rc == 1 and name in err and err.count('\n') == 1, err
    bag = tmp_path / 'run02'
    m, report = check_safe_in_the_test_signal(bag)
    assert name in m['aborted'] and m['safe_state']['at_rest']
    stops = [json.loads(d) for _, d in strings(bag, '/nms/control')]
    stamp = [c for c in stops if c.get('cmd') == 'stop'][0]['stamp_ns']
    # test_estop's bound for Ctrl-C: the stop command's stamp -> first safe sample
    assert 0 < report['first_safe_ns'] - stamp < 10 * PERIOD_NS, react_parts(bag, stamp)
    for log in (tmp_path / 'logs').glob('*.log'):
        text = log.read_text()
        assert 'Traceback' not in text and 'FATAL' not in text, (log.name, text[-2000:])
    assert 'ABORTED' in B.info(bag)
    assert_no_orphans(tmp_path)


def test_an_estop_with_no_run_going_ends_the_session(tmp_path, domain_id, stick_status):
    """An e-stop right after a run has ended (the stick braked and holding, the next run
    about to start) is latched: no further run starts, the session ends with its reason
    (exit 1), the run's manifest records the request, and nms estop says no run was going.
    (It used to be acknowledged while the session went on.)"""
    from std_msgs.msg import String
    from nms_nodes.estop import send_estop
    from nms_nodes.nodes.qos import qos_profile
    done = []   # every 'done' event of the stick (the state lasts ~0.1-0.5 s between runs)

    def on(msg):
        st = json.loads(msg.data)
        if st.get('node') == 'stick_servo' and st.get('state') == 'done':
            done.append(st)
    stick_status.session.node.create_subscription(String, STATUS_TOPIC.name, on,
                                                  qos_profile(STATUS_TOPIC.qos))
    # (holds of 3 s: this process' subscription must be discovered by the stick before
    # run 1 ends, which under load took longer than a 1 s hold once in CI)
    def run_1_done(proc):
        stick_status.wait(proc, lambda st: any(d.get('run') == 1 for d in done), 'run 1 done')
    proc = stick_status.start_until(tmp_path, domain_id, 'calibration_moments_nm=[0.0, 0.0]',
                                    'calibration_hold_s=3.0', until=run_1_done)
    res = send_estop(domain_id, 'between runs')
    assert 'no run going' in res.text(), res.text()
    rc, err = finish(proc)
    assert rc == 1 and 'emergency stop: between runs (no run going)' in err, err
    assert err.count('\n') == 1, err
    runs = sorted(p.name for p in tmp_path.glob('run*'))
    assert 'run03' not in runs, runs        # the test never started
    m = B.manifest(tmp_path / runs[-1])
    assert 'between runs' in m['aborted']
    assert m['estop']['no_run_going'] and 'between runs' in m['estop']['request_reason']
    assert_no_orphans(tmp_path)
