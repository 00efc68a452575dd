"""The stall watch (nms_nodes.nodes.diagnostics.StallWatch) against stalls made on purpose:
the executor thread asleep, busy on the CPU, the watch inactive or disarmed."""

import platform
import threading
import time

import pytest

from nms_nodes.nodes.diagnostics import StallWatch, thread_sched

LIMIT_S = 0.05


def beat_for(watch, seconds, period=0.002):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        watch.beat()
        time.sleep(period)


def wait_for(cond, timeout=5.0):
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, 'timed out'
        time.sleep(0.005)


@pytest.fixture
def watch():
    logged = []
    active = {'on': True}
    w = StallWatch(lambda: active['on'], logged.append, LIMIT_S)
    w.logged, w.switch = logged, active
    yield w
    w.close()


def test_thread_sched_reads_this_thread():
    s = thread_sched(threading.get_native_id())
    assert s['state'] == 'R'
    if platform.machine() == 'x86_64':  # it reads its own /proc file
        assert s['syscall'] == 'read'
    assert s['cpu_ms'] > 0 and s['runqueue_ms'] >= 0


def stall_asleep_in_the_executor(watch, seconds):
    time.sleep(seconds)  # the stack's innermost frame: this line


def test_an_asleep_executor_stall_is_told_by_its_stack_and_system_call(watch):
    watch.arm()
    beat_for(watch, 0.1)
    stall_asleep_in_the_executor(watch, 0.25)
    beat_for(watch, 0.05)
    watch.disarm()
    d = watch.as_dict()
    assert d['watched'] and d['count'] == 1 and d['limit_ms'] == 50.0, d
    rec = d['first'][0]
    assert rec['ended'] and 245 <= rec['gap_ms'] < 1000 and rec['gap_ms'] == d['max_ms']
    assert 0.09 <= rec['at_s'] < 0.5
    assert LIMIT_S * 1e3 <= rec['seen_after_ms'] < rec['gap_ms']
    assert rec['stack'][-1].startswith('test_stall_watch.py:') and \
        rec['stack'][-1].endswith(' stall_asleep_in_the_executor'), rec['stack']
    assert rec['state'] == 'S'
    if platform.machine() == 'x86_64':
        assert rec['syscall'] == 'clock_nanosleep'
    # asleep: the window took next to no CPU time
    assert rec['cpu_ms'] < 0.5 * rec['window_ms'], rec
    assert len(watch.logged) == 1 and 'stall: no input for' in watch.logged[0] \
        and 'stall_asleep_in_the_executor' in watch.logged[0]


def test_a_busy_executor_stall_shows_its_cpu_time(watch):
    watch.arm()
    beat_for(watch, 0.05)
    end = time.monotonic() + 0.3
    while time.monotonic() < end:  # a callback busy in Python
        pass
    watch.beat()
    wait_for(lambda: watch.count == 1)
    rec = watch.as_dict()['first'][0]
    assert rec['gap_ms'] >= 295 and rec['state'] in ('R', 'S'), rec
    # the watch shares the interpreter with the busy thread: while the watch reads /proc it
    # holds the GIL, so the busy thread is then on a CPU or waiting for the GIL (a futex; a CI
    # run caught it just woken from one, R in futex). It was never asleep anywhere else
    assert rec['syscall'] in ('running', 'futex'), rec
    # and it saw the stall late or not, but the busy thread was on a CPU (or waiting for one,
    # on a loaded machine) all along
    assert rec['cpu_ms'] + rec['runqueue_ms'] > 0.5 * rec['window_ms'], rec


def test_no_stall_while_inactive_or_disarmed_and_an_open_one_is_closed(watch):
    watch.switch['on'] = False
    watch.arm()
    time.sleep(0.15)
    assert watch.count == 0
    watch.switch['on'] = True
    watch.disarm()
    time.sleep(0.15)
    assert watch.count == 0
    watch.arm()
    wait_for(lambda: watch._open is not None)
    watch.disarm()  # the run ended inside the stall
    wait_for(lambda: watch.count == 1)
    rec = watch.as_dict()['first'][0]
    assert not rec['ended'] and rec['gap_ms'] >= 50
    watch.reset()
    assert watch.as_dict() == {'watched': False}


def test_a_gap_the_watch_did_not_see_is_told_by_the_beat_that_ends_it():
    """The whole process stopped (SIGSTOP): on resume the executor may beat before the watch
    thread looks. Stood for here by a watch that looks every 2 s."""
    class Slow(StallWatch):
        POLL_S = 2.0

    logged = []
    w = Slow(lambda: True, logged.append, LIMIT_S)
    try:
        w.arm()
        time.sleep(0.2)  # the gap: no beat, and the watch does not look in it
        w.beat()
        beat_for(w, 0.1)
        wait_for(lambda: w.count == 1, 5.0)
        rec = w.as_dict()['first'][0]
        assert rec['seen'] == 'at its end' and rec['ended'] and rec['stack'] == [], rec
        assert 200 <= rec['gap_ms'] < 400 and rec['seen_after_ms'] == rec['gap_ms'], rec
        assert len(logged) == 1 and 'seen at its end' in logged[0], logged
    finally:
        w.close()


def test_beats_on_time_make_no_stall(watch):
    watch.arm()
    beat_for(watch, 0.3, period=0.005)
    watch.disarm()
    assert watch.as_dict()['count'] == 0 and watch.logged == []


@pytest.mark.ros
def test_a_stopped_node_reports_its_stall_in_the_manifest_log_and_run_line(tmp_path,
                                                                          domain_id):
    """Real time: the pilot/display process stopped for 0.3 s mid-run (SIGSTOP, its watch
    thread with it); the run ends normally (the stick's watchdog and rate guard relaxed),
    and the node's stall is in its manifest stats, its log and the run's line, seen late
    (the watch was stopped too): by the watch, with the stack, when it ran first after the
    stop, else by the beat that ended it."""
    import os
    import signal
    from nms_nodes import bag as B
    from test_safety import node_pids, start_running
    proc = start_running(tmp_path, domain_id, 'runs=1', 'clock=realtime', 'run_in_s=1.0',
                         'measure_s=8.0', 'nodes.stick_servo.watchdog_cycles=500',
                         'nodes.stick_servo.rate_fault_fraction=1.0', 'process_layout=apart',
                         recorded=30_000)
    pid = node_pids(tmp_path)['pilot_display']
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(0.3)
    finally:
        os.kill(pid, signal.SIGCONT)
    # the stop must have come within the run (in one CI run 100 kB of bag came after its
    # end, when no watch is armed)
    log = (tmp_path / 'logs' / 'pilot_display.log').read_text()
    assert 'running -> done' not in log, log
    try:
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert 'input stalls, the longest' in out and 'see logs/' in out, out
    st = B.manifest(tmp_path / 'run01')['nodes']['pilot_display']['stats']['stalls']
    assert st['watched'] and st['count'] >= 1 and st['max_ms'] >= 280, st
    rec = max(st['first'], key=lambda r: r['gap_ms'])
    assert rec['ended'] and rec['seen_after_ms'] >= 250, rec
    assert bool(rec['stack']) == (rec.get('seen') != 'at its end'), rec
    log = (tmp_path / 'logs' / 'pilot_display.log').read_text()
    assert 'stall: no input for' in log, log
