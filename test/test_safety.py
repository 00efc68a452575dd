"""Fault injection: crashed, hung and stalled nodes, a killed recorder, two experiments at
once (the e-stop paths and the watchdog: test_estop.py). Each test injects the fault and
checks the promised outcome."""

import json
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import time

import pytest

from nms_nodes import bag as B
from nms_nodes.nodes.process import PROCESS_NODES_ENV

from reruns import LOADED_HOST

pytestmark = pytest.mark.ros

LONG = ('runs=1', 'run_in_s=1.0', 'measure_s=600.0')  # far longer than any test waits


def start(out, domain_id, *sets):
    args = [sys.executable, '-m', 'nms_nodes.cli', 'experiment', '--out', str(out),
            '--set', f'domain_id={domain_id}']
    for s in sets:
        args += ['--set', s]
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for(cond, timeout, what):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f'timed out waiting for {what}')


def node_pids(out: Path) -> dict:
    """Node processes of this experiment (their --params-file lies under out), by node: a
    guest (``NMS_PROCESS_NODES``: in real time the loop's nodes in the stick's process) is
    given its host's pid."""
    pids = {}
    for d in Path('/proc').iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / 'cmdline').read_bytes().split(b'\0')
        except OSError:
            continue
        text = [c.decode(errors='replace') for c in cmd]
        if any(str(out) in c for c in text) and '-m' in text:
            mod = text[text.index('-m') + 1]
            if mod.startswith('nms_nodes.nodes.'):
                pids[mod.rsplit('.', 1)[1]] = int(d.name)
                try:
                    env = (d / 'environ').read_bytes().split(b'\0')
                except OSError:
                    continue
                for var in env:
                    if var.startswith(PROCESS_NODES_ENV.encode() + b'='):
                        for name in var.split(b'=', 1)[1].decode().split(','):
                            pids[name] = int(d.name)
    return pids


def running(out: Path, proc) -> bool:
    """The run is under way: the bag exists and the graph has been stepping for a while."""
    assert proc.poll() is None, proc.communicate()
    return (out / 'run01').is_dir() and len(node_pids(out)) == 5


def start_running(out, domain_id, *sets, recorded=300_000, attempts=3):
    """Start an experiment and wait until its run is under way and the recorder has written
    ``recorded`` bytes (chunks are flushed every 0.25 s): a fault then hits a moving graph.

    In real time, a stall of the shared VM's host can trip the stick's watchdog or rate
    guard before the test injects its fault (seen in CI in a noisy hour: 8 cycles = 16 ms).
    Such a run is started again, at most ``attempts`` times, as is one whose graph did not
    connect (once in CI a node process wrote nothing for 30 s after its start: its cause is
    open, and not what these tests measure); any other end fails the test.
    """
    for attempt in range(attempts):
        proc = start(out, domain_id, *sets)
        try:
            wait_for(lambda: running(out, proc), 60, 'the run to start')
            wait_for(lambda: running(out, proc) and sum(
                f.stat().st_size for f in (out / 'run01').glob('*.mcap')) >= recorded,
                60, f'{recorded} bytes of recording')
            return proc
        except AssertionError as exc:
            guard = any(m in str(exc) for m in ('stick_servo: watchdog:', 'stick_servo: rate:',
                                                 'waiting for the node graph to connect'))
            if proc.poll() is None or not guard or attempt == attempts - 1:
                raise
            assert_no_orphans(out)
            for f in out.iterdir():
                shutil.rmtree(f) if f.is_dir() else f.unlink()


def finish(proc, timeout=30):
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f'the experiment did not end within {timeout} s; its output: '
                             f'{out[-1500:]!r}, errors: {err[-1500:]!r}; '
                             + _log_tails(proc.args)) from None
    return proc.returncode, err


def _log_tails(args, lines=6) -> str:
    """The last lines of each node's log of the experiment started with ``args`` (a CI
    run's temporary directories are gone by the time its failure is read)."""
    try:
        logs = Path(args[args.index('--out') + 1]) / 'logs'
    except (ValueError, IndexError):
        return 'no --out'
    tails = []
    for log in sorted(logs.glob('*.log')):
        text = log.read_text(errors='replace').splitlines()[-lines:]
        tails.append(f'{log.name}: ' + ' | '.join(text))
    return '; '.join(tails) or f'no logs in {logs}'


def node_log(out: Path, node: str) -> str:
    """The lines of ``node`` in its process's log (the loop's nodes share the stick's)."""
    return '\n'.join(ln for log in sorted((out / 'logs').glob('*.log'))
                     for ln in log.read_text(errors='replace').splitlines()
                     if f'[{node}]:' in ln)


def assert_no_orphans(out):
    wait_for(lambda: not node_pids(out), 5.0, 'node processes to exit')


@pytest.mark.parametrize('victim', ['arm_plant', 'pilot_display'])
def test_crashed_node_aborts_within_a_second(tmp_path, domain_id, victim):
    # apart: the victim a process of its own (with the shipped layout it runs in the
    # stick's process, and its crash is the stick's: test_process_groups)
    proc = start_running(tmp_path, domain_id, *LONG, 'process_layout=apart')
    t_kill = time.time()
    os.kill(node_pids(tmp_path)[victim], signal.SIGKILL)
    t0 = time.monotonic()
    wait_for(lambda: proc.poll() is not None, 15, 'the orchestrator to abort')
    rc, err = finish(proc)
    assert rc == 1 and f'{victim} exited with code -9' in err, err
    assert time.monotonic() - t0 < 8.0   # the abort, closing the bag and clean-up
    m = B.manifest(tmp_path / 'run01')
    assert m['aborted_at'] - t_kill < 1.0  # the abort decision
    assert victim in m['aborted']
    B.info(tmp_path / 'run01')
    assert_no_orphans(tmp_path)


@pytest.mark.parametrize('clock', ['lockstep', 'realtime'])
def test_hung_node_is_detected_within_a_second(tmp_path, domain_id, clock):
    """SIGSTOP of the controller: the process is alive but silent. Lock-step: supervision
    names it (hang_timeout_s 0.8 s; the stick's lock-step watchdog waits 2 s). Real time:
    the stick's watchdog, far faster, stops the run once the arm has used the controller's
    lead. Either way the abort is decided less than 1 s after the hang."""
    # the rate guard off: host stalls in a noisy hour would stop the run before the hang
    # apart: the controller a process of its own (as on two hosts); with the shipped
    # layout it runs in the stick's process, and a stop of it is the stick's
    proc = start_running(tmp_path, domain_id, *LONG, f'clock={clock}',
                         'nodes.stick_servo.rate_fault_fraction=1.0', 'process_layout=apart')
    pid = node_pids(tmp_path)['nms_controller']
    env = Path(f'/proc/{pid}/environ').read_bytes().split(b'\0')  # nms' Fast DDS profile
    assert f'FASTRTPS_DEFAULT_PROFILES_FILE={tmp_path}/params/fastdds.xml'.encode() in env
    t_hang = time.time()
    os.kill(pid, signal.SIGSTOP)
    wait_for(lambda: proc.poll() is not None, 15, 'the orchestrator to abort')
    rc, err = finish(proc)
    want = ('nms_controller stopped responding' if clock == 'lockstep'
            else 'stick_servo: watchdog: no pilot moment for 8 cycles')
    assert rc == 1 and want in err, err
    m = B.manifest(tmp_path / 'run01')
    assert m['aborted_at'] - t_hang < 1.0, m['aborted']
    assert_no_orphans(tmp_path)


def test_killed_recorder_leaves_a_repairable_bag(tmp_path, domain_id):
    # enough recorded that the repaired bag has well over 500 ticks
    proc = start_running(tmp_path, domain_id, *LONG, recorded=1_000_000)
    os.kill(node_pids(tmp_path)['recorder'], signal.SIGKILL)
    rc, err = finish(proc)
    assert rc == 1 and 'recorder exited' in err, err
    bag = tmp_path / 'run01'
    with pytest.raises(B.BagError, match='bag repair'):
        B.info(bag)
    res = subprocess.run([sys.executable, '-m', 'nms_nodes.cli', 'bag', 'repair', str(bag)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    fixed = tmp_path / 'repaired' / 'run01'
    recs = B.read_records(fixed)
    # chunks are closed every 0.25 s: at most that much is lost before the kill
    n = len(recs['/nms/stick/state'])
    assert n > 500
    ticks = recs['/nms/stick/state'][:, 0]
    assert (ticks == range(n)).all()
    assert json.loads((fixed / 'manifest.json').read_text())['repaired']
    assert_no_orphans(tmp_path)


@LOADED_HOST
def test_two_experiments_at_once_do_not_interfere(tmp_path, domain_id):
    """Two graphs on their own domains, side by side: both complete, same data."""
    short = ('runs=1', 'run_in_s=0.5', 'measure_s=2.0')
    a = start(tmp_path / 'a', domain_id, *short)
    b = start(tmp_path / 'b', (domain_id + 37) % 100 + 1, *short)
    ra, ea = finish(a, 300)
    rb, eb = finish(b, 300)
    assert ra == 0 and rb == 0, ea + eb
    x = B.read_records(tmp_path / 'a' / 'run01')
    y = B.read_records(tmp_path / 'b' / 'run01')
    for topic in x:
        assert (x[topic] == y[topic]).all()


def test_lockstep_results_do_not_depend_on_cpu_load(tmp_path, domain_id):
    """Two busy loops hog both cores: the lock-step run is slower but its data are exactly
    the reference's (results must not depend on machine load), with nothing lost."""
    from nms_nodes.graph import reference_simulation
    hogs = [subprocess.Popen([sys.executable, '-c', 'while True: pass']) for _ in range(2)]
    try:
        proc = start(tmp_path, domain_id, 'runs=1', 'run_in_s=0.5', 'measure_s=2.0')
        rc, err = finish(proc, 300)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    assert rc == 0, err
    m = B.manifest(tmp_path / 'run01')
    assert m['lost_messages'] == 0
    ref = reference_simulation(m['config']['node_parameters'], m['n_ticks'], m['seed'])
    got = B.read_records(tmp_path / 'run01')
    for topic in ref:
        assert (ref[topic] == got[topic]).all(), topic


@pytest.mark.parametrize('sig', [signal.SIGTERM, signal.SIGKILL])
def test_no_orphans_when_the_orchestrator_is_terminated_or_killed(tmp_path, domain_id, sig):
    """SIGTERM: the normal abort path (exit 1, bag closed). SIGKILL: the nodes still go,
    through their parent-death signal."""
    proc = start_running(tmp_path, domain_id, *LONG)
    proc.send_signal(sig)
    rc, err = finish(proc)
    if sig == signal.SIGTERM:  # the rest of that path: test_estop.py
        assert rc == 1 and 'terminated by SIGTERM' in err, err
        assert 'terminated by SIGTERM' in B.manifest(tmp_path / 'run01')['aborted']
    else:
        assert rc == -signal.SIGKILL
    assert_no_orphans(tmp_path)


def test_realtime_loop_missing_its_rate_aborts(tmp_path, domain_id):
    """Real time: the arm is slowed (SIGSTOP 8 ms / SIGCONT 6 ms, so it misses about half the
    cycles); rate supervision stops the run: safe state on the wire, one-line reason, no
    orphans."""
    # the watchdog relaxed: on a loaded host a stop of the arm can outlast 8 cycles, and it
    # is the rate guard this test is about
    proc = start_running(tmp_path, domain_id, 'runs=1', 'clock=realtime', 'run_in_s=1.0',
                         'measure_s=600.0', 'nodes.stick_servo.watchdog_cycles=100',
                         'process_layout=apart')  # the arm a process of its own
    arm = node_pids(tmp_path)['arm_plant']
    t_end = time.monotonic() + 20.0
    try:
        while proc.poll() is None and time.monotonic() < t_end:  # the fault being injected
            os.kill(arm, signal.SIGSTOP)
            time.sleep(0.008)
            os.kill(arm, signal.SIGCONT)
            time.sleep(0.006)
    except ProcessLookupError:  # the abort has ended the arm
        pass
    finally:
        try:
            os.kill(arm, signal.SIGCONT)
        except ProcessLookupError:
            pass
    rc, err = finish(proc)
    assert rc == 1 and 'stick_servo: rate:' in err and 'cycles late' in err, err
    from test_estop import safe_tail
    safe_tail(tmp_path / 'run01')  # braked to rest on the wire, read from the bag
    assert B.manifest(tmp_path / 'run01')['safe_state']['source'] == 'rate guard'
    assert_no_orphans(tmp_path)


def test_exit_deadline_ends_a_stuck_process():
    """A node whose teardown hangs (here: a sleep, as rclpy's would in C) still exits after
    the deadline, with its own exit code and its Python stack in its log."""
    script = ('import time, types\n'
              'from nms_nodes.nodes.process import exit_deadline\n'
              'node = types.SimpleNamespace(exit_code=7)\n'
              'exit_deadline(node, 0.3)\n'
              'exit_deadline(node, 60.0)  # armed once: the first deadline stands\n'
              'time.sleep(60)\n')
    t0 = time.monotonic()
    res = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True,
                         timeout=30)
    assert res.returncode == 7 and time.monotonic() - t0 < 20
    assert 'time.sleep(60)' in res.stderr or '<string>' in res.stderr, res.stderr


def test_exit_deadline_ends_a_process_stuck_with_the_gil():
    """Teardown stuck inside a call that holds the GIL (here a catastrophic regex, as a C
    destructor waiting on a lock would): the stack still reaches the log and SIGALRM ends
    the process."""
    script = ('import re, types\n'
              'from nms_nodes.nodes.process import exit_deadline\n'
              'node = types.SimpleNamespace(exit_code=0)\n'
              'exit_deadline(node, 0.3)\n'
              "re.match('(a+)+$', 'a' * 60 + 'b')\n")
    res = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == -signal.SIGALRM, (res.returncode, res.stderr)
    assert 'Timeout' in res.stderr and '<string>' in res.stderr, res.stderr


@LOADED_HOST
def test_lockstep_never_loses_records_with_a_slow_recorder(tmp_path, domain_id):
    """Lock-step with one message per record (block_ticks=1) and the recorder starved
    (stopped 30 ms of every 40): the graph is paced by the recorder, so nothing is lost and
    the data are exactly the reference's, however slow the reader (issue: 1 305 records
    were lost on a slow host before the pacing)."""
    from nms_nodes.graph import reference_simulation
    proc = start(tmp_path, domain_id, 'runs=1', 'run_in_s=0.5', 'measure_s=12.0',
                 'block_ticks=1')
    wait_for(lambda: running(tmp_path, proc), 60, 'the run to start')
    rec = node_pids(tmp_path)['recorder']
    try:
        while proc.poll() is None:  # the fault being injected
            os.kill(rec, signal.SIGSTOP)
            time.sleep(0.03)
            os.kill(rec, signal.SIGCONT)
            time.sleep(0.01)
    except ProcessLookupError:
        pass
    finally:
        try:
            os.kill(rec, signal.SIGCONT)
        except ProcessLookupError:
            pass
    rc, err = finish(proc, 300)
    assert rc == 0, err
    m = B.manifest(tmp_path / 'run01')
    assert m['records_lost'] == 0
    assert all(t['count'] == t['expected'] and t['messages'] == t['count']
               for t in m['topics'].values()), m['topics']
    ref = reference_simulation(m['config']['node_parameters'], m['n_ticks'], m['seed'])
    got = B.read_records(tmp_path / 'run01')
    for topic in ref:
        assert (ref[topic] == got[topic]).all(), topic
    assert_no_orphans(tmp_path)


def test_a_second_experiment_on_the_same_domain_is_refused(tmp_path, domain_id):
    """Two experiments given one ROS domain: the second says so in one line and stops, and
    the first takes none of its commands (each command carries its experiment's id): the
    first's nodes were armed once, by their own orchestrator. (The two graphs still share
    the domain's topics while both run, which can disturb the first's data flow: hence the
    refusal, and domain_id=-1 picks a free domain.)"""
    first = start(tmp_path / 'a', domain_id, 'runs=1', 'run_in_s=0.5', 'measure_s=20.0')
    wait_for(lambda: running(tmp_path / 'a', first), 60, 'the first run to start')
    t0 = time.monotonic()
    second = start(tmp_path / 'b', domain_id, 'runs=1', 'run_in_s=0.5', 'measure_s=2.0')
    rc, err = finish(second, 120)
    took = time.monotonic() - t0
    errors = [ln for ln in err.splitlines() if not ln.startswith('warning: ')]
    # refused as bad input, before anything starts: no node, no log, no waiting for a graph
    assert rc == 2 and len(errors) == 1, err
    assert f'another experiment runs on ROS domain {domain_id}' in errors[0]
    assert not list((tmp_path / 'b').glob('logs/*.log')) and took < 10, took
    finish(first, 300)
    for node in ('stick_servo', 'arm_plant', 'recorder'):
        log = node_log(tmp_path / 'a', node)
        assert log.count('-> armed') == 1, (node, log)
    assert not (tmp_path / 'b' / 'run01').exists()  # the second never prepared a run
    assert_no_orphans(tmp_path / 'a')
    assert_no_orphans(tmp_path / 'b')


def test_a_free_domain_is_picked(monkeypatch):
    """domain_id=-1 picks a domain no participant on this host uses."""
    from nms_nodes import config as C
    used = set(range(1, 101))  # all but 101 taken
    monkeypatch.setattr(C, 'domain_in_use', lambda d: d in used)
    assert C.pick_domain_id() == 101
