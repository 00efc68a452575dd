"""The orchestrator's signal watcher: a signal is seen at once, from a thread, while the
main thread sits in rclpy's executor (whose spin_once runs no Python handler until it
returns), and its Python handler never raises inside rclpy."""

import os
import signal
import threading
import time

import pytest

from nms_nodes.orchestrator.experiment import SignalWatch


@pytest.fixture
def usr1():
    seen = []
    old = signal.signal(signal.SIGUSR1, lambda signum, frame: seen.append(time.monotonic()))
    yield seen
    signal.signal(signal.SIGUSR1, old)


def test_a_signal_reaches_the_watcher_while_the_executor_holds_the_main_thread(usr1):
    rclpy = pytest.importorskip('rclpy')
    from rclpy.experimental import EventsExecutor
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('signal_watch_test', context=ctx)
    ex = EventsExecutor(context=ctx)
    ex.add_node(node)
    got = []
    watch = SignalWatch(lambda signum: got.append((signum, time.monotonic())))
    try:
        sent = []

        def kill():
            time.sleep(0.1)
            sent.append(time.monotonic())
            os.kill(os.getpid(), signal.SIGUSR1)
        threading.Thread(target=kill).start()
        t0 = time.monotonic()
        ex.spin_once(timeout_sec=1.0)  # nothing to do: it holds the main thread for 1 s
        held = time.monotonic() - t0
    finally:
        watch.close()
        ex.remove_node(node)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert [s for s, _ in got] == [signal.SIGUSR1]
    assert got[0][1] - sent[0] < 0.05 < held  # at once, not when spin_once returned
    assert usr1  # the Python handler ran too


def test_close_restores_the_wakeup_fd_and_ends_the_thread(usr1):
    before = signal.set_wakeup_fd(-1)
    signal.set_wakeup_fd(before)
    watch = SignalWatch(lambda signum: None)
    watch.close()
    assert not watch._thread.is_alive()
    assert signal.set_wakeup_fd(before) == before
