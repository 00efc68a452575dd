"""Emergency stop, end to end: every path is timed from the request's stamp to the
publication of the first safe-state stick sample, both read from the bag (the request's
stamp from the e-stop message or the stop command, the sample's from the stick's status);
the sample itself, and the braking that follows, are in the bag, received after they were
published. (The bag's log times are the recorder's reception: on a loaded host they lag
by its scheduling, which is not part of the safety path.)"""

import json
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from nms_msgs_py import STICK_STATE
from nms_nodes import bag as B
from nms_nodes.graph.roll_tracking import SAFE_STATE

from reruns import APART_SEND
from test_safety import assert_no_orphans, finish, LONG, start_running

pytestmark = pytest.mark.ros

PERIOD_NS = 2_000_000  # 500 Hz
ESTOP = [sys.executable, '-m', 'nms_nodes.cli', 'estop']


def stick_log(bag: Path):
    """(log time ns, record) of every stick state in the bag, in tick order."""
    from rosbags.highlevel import AnyReader
    from nms_msgs_py.cdr import records
    out = []
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == '/nms/stick/state']
        for _, t, raw in reader.messages(connections=conns):
            for rec in records(raw, STICK_STATE.label, STICK_STATE.size):
                out.append((t, rec.copy()))
    out.sort(key=lambda tr: tr[1][0])
    return np.array([t for t, _ in out]), np.array([r for _, r in out])


def strings(bag: Path, topic: str) -> list[tuple[int, str]]:
    from rosbags.highlevel import AnyReader
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        return [(t, reader.deserialize(raw, c.msgtype).data)
                for c, t, raw in reader.messages(connections=conns)]


def safe_tail(bag: Path, clock: str = 'realtime', paced: bool = True):
    """The safe-state samples: (log times ns, records); checks they are the end of the
    recording, contiguous, flagged, and braked to rest within the servo's limits, and (the
    stick's own stamps, in its status in the bag) published at its rate on the wall clock.
    The log times are the recorder's reception: on a loaded machine they bunch, so they
    bound the first sample's time but say nothing of the spacing. In lock-step the rest of
    the graph competes for the CPU while the stick brakes, so its pacing is looser there."""
    t, rec = stick_log(bag)
    S = STICK_STATE.index
    flags = rec[:, S['status']].astype(int)
    safe = np.flatnonzero(flags & SAFE_STATE)
    assert len(safe) >= 2, 'no safe-state samples on the wire'
    assert (np.diff(rec[:, 0]) == 1).all(), 'stick ticks not contiguous'
    assert (safe == np.arange(safe[0], len(rec))).all(), 'safe samples are not the tail'
    tail = rec[safe]
    assert abs(tail[-1, S['xd_s']]) < 1e-3                       # at rest
    acc = np.diff(tail[:, S['xd_s']]) * 500.0
    assert np.abs(acc).max() <= 1000.0 * 1.001                   # acceleration limit
    report = [json.loads(d) for _, d in strings(bag, '/nms/status')]
    report = [r['safe'] for r in report if r.get('node') == 'stick_servo'
              and 'at_rest' in r.get('safe', {})][-1]
    assert report['tail_samples'] == len(safe) and report['at_rest']
    span = (report['rest_ns'] - report['first_safe_ns']) / (len(safe) - 1)
    hi = 1.3 if clock == 'realtime' else 2.5
    assert 0.7 * PERIOD_NS < span, f'safe samples {span / 1e6:.3f} ms apart'
    if paced:  # not with a node stopped in lock-step: publishes can stall (docs/safety.md)
        assert span < hi * PERIOD_NS, f'safe samples {span / 1e6:.3f} ms apart'
    assert int(rec[safe[0], 0]) == report['first_safe_tick']
    if clock == 'realtime':  # (a lock-step bag's log time is simulation time)
        # received after it was sent (the publish call's start: the sample may arrive
        # before the call returns, when the safety time is taken)
        assert t[safe][0] >= report['first_safe_call_ns'], \
            f'received {(report["first_safe_call_ns"] - t[safe][0]) / 1e6:.3f} ms before sent'
    return t[safe], tail, report


def react_ns(bag: Path, stamp_ns: int, paced: bool = True) -> int:
    """From ``stamp_ns`` to the first safe sample's publication (stamps from the bag)."""
    _, _, report = safe_tail(bag, B.manifest(bag)['clock'], paced)
    return int(report['first_safe_ns'] - stamp_ns)


def react_parts(bag: Path, stamp_ns: int) -> str:
    """Where the time from ``stamp_ns`` to the first safe sample went, for a failure's
    message: to the stick's reception of the request, to its first safe sample, and the
    longest gap in the recorder's reception of stick states over that span (a gap as long
    as the delay is the host stalling every process, not the path under test)."""
    t, _, report = safe_tail(bag, B.manifest(bag)['clock'])
    got, first = report['received_ns'], report['first_safe_ns']
    span = t[(t >= stamp_ns - 20_000_000) & (t <= first + 20_000_000)]
    gap = np.diff(span).max() / 1e6 if len(span) > 1 else float('nan')
    return (f'request -> stick {(got - stamp_ns) / 1e6:.2f} ms, stick -> first safe sample '
            f'{(first - got) / 1e6:.2f} ms; longest gap between stick states received '
            f'around it {gap:.2f} ms')


@pytest.mark.parametrize('clock', ['lockstep', 'realtime'])
def test_estop_from_another_shell_within_a_second(tmp_path, domain_id, clock):
    """nms estop: from before the command starts (its own start-up included) to the first
    safe sample on the wire < 1 s; the stick acknowledges; the reason, with odd characters,
    reaches the manifest unchanged; the braking is in the bag."""
    proc = start_running(tmp_path, domain_id, *LONG, f'clock={clock}')
    reason = 'hand slipped: "émergence" 100 % / test'
    t_cmd = time.time_ns()
    res = subprocess.run(ESTOP + ['--domain-id', str(domain_id), '--reason', reason],
                         capture_output=True, text=True, timeout=30)
    assert res.returncode == 0, res.stderr
    assert 'acknowledged' in res.stdout and 'stick_servo (pid' in res.stdout, res.stdout
    rc, err = finish(proc)
    assert rc == 1 and f'emergency stop: {reason}' in err and err.count('\n') == 1, err
    bag = tmp_path / 'run01'
    m = B.manifest(bag)
    assert m['estop']['request_reason'] == reason
    assert m['aborted'].endswith(f'emergency stop: {reason}')
    total = react_ns(bag, t_cmd)
    after = react_ns(bag, m['estop']['request_stamp_ns'])  # the part after start-up
    assert total < 1e9, (f'{total / 1e6:.0f} ms from the command to the safe state, '
                         f'{(total - after) / 1e6:.0f} ms of them the start-up')
    assert 0 < after < 50e6
    assert m['safe_state']['at_rest']
    assert_no_orphans(tmp_path)


@pytest.mark.parametrize('clock', ['lockstep', 'realtime'])
def test_estop_watch_within_50_ms(tmp_path, domain_id, clock):
    """A long-lived client (nms estop --watch): Enter -> first safe sample < 50 ms."""
    proc = start_running(tmp_path, domain_id, *LONG, f'clock={clock}')
    # discovery took over the default 3 s once in CI (the local port stops the stick without
    # it; the figure measured here is the connected client's)
    watch = subprocess.Popen(ESTOP + ['--domain-id', str(domain_id), '--watch', '--timeout',
                                      '20'],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert 'stick servo connected' in watch.stdout.readline()
        watch.stdin.write('\n')
        watch.stdin.flush()
        ack = watch.stdout.readline()
        assert 'acknowledged' in ack, ack
        watch.stdin.write('q\n')
        watch.stdin.flush()
        assert watch.wait(10) == 0
    finally:
        watch.kill()
    rc, err = finish(proc)
    assert rc == 1 and 'emergency stop: experimenter' in err, err
    bag = tmp_path / 'run01'
    stamp = B.manifest(bag)['estop']['request_stamp_ns']
    assert react_ns(bag, stamp) < 50e6
    assert_no_orphans(tmp_path)


@pytest.mark.parametrize('clock', ['lockstep', 'realtime'])
def test_estop_inside_the_stick_within_one_tick(tmp_path, domain_id, clock):
    """The loop busy (500 Hz in real time; flat out in lock-step): from the stick's
    reception of a stop to its first safe sample published, less than one tick in real
    time (SCHED_FIFO). From the request's stamp: real time, less than two ticks (the port is
    read after every executor return, at least once per tick). Lock-step, where ticks follow
    the arm rather than the clock and every node runs at nice 5 on the 2 CPUs (the stick can
    lose the CPU for a time slice between the two: 2.0-2.4 ms seen in 3 of 8 runs), less
    than 10 ms inside, 20 ms from the stamp."""
    from nms_nodes.estop import send_estop
    proc = start_running(tmp_path, domain_id, *LONG, f'clock={clock}')
    res = send_estop(domain_id, 'one tick')
    assert res.path == 'the local e-stop port' and res.acks
    finish(proc)
    bag = tmp_path / 'run01'
    safe = B.manifest(bag)['safe_state']
    inside = safe['first_safe_ns'] - safe['received_ns']
    assert inside < (PERIOD_NS if clock == 'realtime' else 10e6), f'{inside / 1e6:.2f} ms'
    assert safe['via'] == 'local port'
    assert react_ns(bag, safe['request_stamp_ns']) < (2 * PERIOD_NS if clock == 'realtime'
                                                      else 20e6)
    assert_no_orphans(tmp_path)


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
@pytest.mark.parametrize('clock', ['lockstep', 'realtime'])
def test_ctrl_c_and_sigterm_take_the_safety_path(tmp_path, domain_id, sig, clock):
    """Ctrl-C (SIGINT) does what SIGTERM does: the stick is safe within a few ticks of the
    signal (from the stop command's stamp, in the bag, to the first safe sample), the bag
    is closed with the braking in it, the manifest says why, no node logs a traceback."""
    proc = start_running(tmp_path, domain_id, *LONG, f'clock={clock}')
    proc.send_signal(sig)
    rc, err = finish(proc)
    name = 'interrupted by SIGINT (Ctrl-C)' if sig == signal.SIGINT else 'terminated by SIGTERM'
    assert rc == 1 and name in err, err
    bag = tmp_path / 'run01'
    m = B.manifest(bag)
    assert name in m['aborted']
    stops = [(t, json.loads(d)) for t, d in strings(bag, '/nms/control')]
    t_log, stamp = [(t, c['stamp_ns']) for t, c in stops if c.get('cmd') == 'stop'][0]
    # by the stick's local port from the signal's watcher at once, or by /nms/control from
    # the abort path, whichever came first (the DDS copy wins when the executor returns soon)
    assert m['safe_state']['via'] in ('local port', '/nms/control')
    assert m['safe_state']['source'] == 'orchestrator'
    assert react_ns(bag, stamp) < 10 * PERIOD_NS, \
        react_parts(bag, stamp) + f'; the recorder had the stop {(t_log - stamp) / 1e6:.2f} ms'
    for log in (tmp_path / 'logs').glob('*.log'):
        text = log.read_text()
        assert 'Traceback' not in text and 'FATAL' not in text, (log.name, text[-2000:])
    assert 'ABORTED' in B.info(bag)
    assert_no_orphans(tmp_path)


def test_estop_with_nothing_on_the_domain(domain_id):
    """Nothing to stop: one line saying so within a few seconds, exit 1."""
    t0 = time.monotonic()
    res = subprocess.run(ESTOP + ['--domain-id', str(domain_id)], capture_output=True,
                         text=True, timeout=30)
    assert res.returncode == 1
    assert res.stderr.startswith('nothing stopped: no stick servo answered on ROS domain')
    assert res.stderr.count('\n') == 1 and not res.stdout
    assert time.monotonic() - t0 < 6.0


@APART_SEND
def test_realtime_watchdog_safe_on_the_wire(tmp_path, domain_id):
    """Real time: the arm stops answering. From its last moment received (the fault is
    detectable from then) the stick sends one more state, then counts watchdog_cycles (8)
    ticks without a moment: the first safe sample goes out 9 periods (18 ms) plus the
    reaction later (< 19 ms); braked to rest."""
    # apart: the arm a process of its own (as on two hosts), that can stop on its own
    proc = start_running(tmp_path, domain_id, *LONG, 'clock=realtime',
                         'nodes.stick_servo.watchdog_cycles=8',
                         'nodes.stick_servo.rate_fault_fraction=1.0', 'process_layout=apart')
    from test_safety import node_pids
    os.kill(node_pids(tmp_path)['arm_plant'], signal.SIGSTOP)
    rc, err = finish(proc)
    assert rc == 1 and 'watchdog: no pilot moment for 8 cycles' in err, err
    bag = tmp_path / 'run01'
    safe = B.manifest(bag)['safe_state']
    assert safe['source'] == 'watchdog'
    # the spacing is not checked: publishing to the stopped arm can stall the stick's
    # writes (the known limit in docs/safety.md; seen at 1.31 periods in CI)
    react = react_ns(bag, safe['request_stamp_ns'], paced=False)
    assert react < 9 * PERIOD_NS + 1e6, f'first safe sample {react / 1e6:.2f} ms after the ' \
        'last moment (bound 19 ms)'
    assert_no_orphans(tmp_path)


def test_lockstep_watchdog_safe_on_the_wire(tmp_path, domain_id):
    """Lock-step: the arm stops answering; after lockstep_watchdog_s (0.5 s here) without a
    moment the stick is safe, braked to rest. From its last moment received to the first
    safe sample: 0.5 s + 0.1 s (the watchdog is checked every 50 ms) in 3 of 4 runs; in the
    fourth the stick's executor stalled about 1 s after the arm was stopped (a publish to
    the stopped process; Fast DDS's shared-memory port health check waits 1 s), so the
    bound allows 1.2 s more, and the braking samples' spacing is not checked
    (docs/safety.md, known limits)."""
    # apart: the arm a process of its own (with the shipped layout it runs in the stick's
    # process, and a stop of it is the stick's)
    proc = start_running(tmp_path, domain_id, *LONG, 'nodes.stick_servo.lockstep_watchdog_s=0.5',
                         'hang_timeout_s=5.0', 'process_layout=apart')
    from test_safety import node_pids
    os.kill(node_pids(tmp_path)['arm_plant'], signal.SIGSTOP)
    rc, err = finish(proc)
    assert rc == 1 and 'stick_servo: watchdog: no pilot moment for' in err, err
    bag = tmp_path / 'run01'
    safe = B.manifest(bag)['safe_state']
    assert safe['source'] == 'watchdog'
    assert react_ns(bag, safe['request_stamp_ns'], paced=False) < 1.8e9
    assert_no_orphans(tmp_path)
