"""The publish thread (nms_nodes/nodes/rt_publish.py): records go out in order, through
rcl without the GIL, and a send that is held delays the records, never the caller."""

import ctypes
import threading
import time

import numpy as np
import pytest
import rclpy
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from nms_msgs_py.cdr import MultiArrayEncoder, records
from nms_nodes.nodes.rt_publish import PublishThread

pytestmark = pytest.mark.ros


@pytest.fixture
def node(domain_id):
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    n = Node('rt_publish_test', context=ctx)
    yield n
    n.destroy_node()
    rclpy.shutdown(context=ctx)


def _receive(node, got, n, timeout=5.0):
    from rclpy.executors import SingleThreadedExecutor
    ex = SingleThreadedExecutor(context=node.context)
    ex.add_node(node)
    end = time.monotonic() + timeout
    while len(got) < n and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    ex.remove_node(node)


def _pair(node):
    got = []
    node.create_subscription(Float64MultiArray, '/rt_publish/t',
                             lambda raw: got.extend(records(raw, 'x', 2)), 100, raw=True)
    pub = node.create_publisher(Float64MultiArray, '/rt_publish/t', 100)
    end = time.monotonic() + 5.0
    while pub.get_subscription_count() < 1 and time.monotonic() < end:
        time.sleep(0.01)
    return pub, got


def test_records_go_out_in_order_and_a_mark_tells_when(node):
    pub, got = _pair(node)
    enc = MultiArrayEncoder('x', 2)
    w = PublishThread()
    try:
        mark = {'event': threading.Event()}
        for k in range(50):
            w.put(pub, enc(np.array([k, 0.5 * k])), mark if k == 49 else None)
        assert mark['event'].wait(2.0)
        assert mark['call_ns'] <= mark['done_ns']
        assert w.flush(2.0)
        _receive(node, got, 50)
    finally:
        w.close()
    assert [int(r[0]) for r in got] == list(range(50))
    np.testing.assert_array_equal([r[1] for r in got], 0.5 * np.arange(50))
    assert w.stats()['sent'] == 50 and w.stats()['errors'] == 0


def test_a_held_send_holds_neither_the_caller_nor_the_gil(node):
    """A send held 0.3 s (Fast DDS's port check, stood for by a foreign call that sleeps
    without the GIL, as ctypes makes every call of a CDLL): the caller's puts return at
    once, a Python thread keeps running meanwhile, and the records follow in order."""
    pub, got = _pair(node)
    enc = MultiArrayEncoder('x', 2)
    w = PublishThread()
    libc = ctypes.CDLL(None)
    real = w._publish
    held = threading.Event()

    def slow_publish(ptr, msg, alloc):
        if not held.is_set():
            held.set()
            libc.usleep(300_000)
        return real(ptr, msg, alloc)
    w._publish = slow_publish
    spins = [0]
    stop = threading.Event()

    def python_work():  # needs the GIL to count
        while not stop.is_set():
            spins[0] += 1
    th = threading.Thread(target=python_work)
    th.start()
    try:
        w.put(pub, enc(np.array([0, 0.0])))
        assert held.wait(2.0)
        t0 = time.monotonic()
        n0 = spins[0]
        for k in range(1, 100):  # the loop's puts while the send is held
            w.put(pub, enc(np.array([k, 0.0])))
        put_s = time.monotonic() - t0
        time.sleep(0.1)
        assert spins[0] - n0 > 1000  # other Python threads ran during the held send
        assert w.queued > 0          # (it was still held)
        assert w.flush(3.0)
        _receive(node, got, 100)
    finally:
        stop.set()
        th.join()
        w.close()
    assert put_s < 0.05, f'{put_s * 1e3:.1f} ms for 99 puts'
    assert [int(r[0]) for r in got] == list(range(100))
    assert w.stats()['longest_send_ms'] >= 290


def test_an_urgent_record_goes_ahead_of_other_topics_not_of_its_own(node):
    """A safe sample put while the sender is held behind other topics' records: it is sent
    before those, after the records of its own topic put before it."""
    w = PublishThread()
    sent = []
    release = threading.Event()
    first = threading.Event()
    a = node.create_publisher(Float64MultiArray, '/rt_publish/a', 10)
    b = node.create_publisher(Float64MultiArray, '/rt_publish/b', 10)
    names = {a.handle.pointer: 'a', b.handle.pointer: 'b'}

    def record(ptr, msg, alloc):  # stands for the send: which topic, which record
        first.set()
        release.wait(2.0)
        m = msg._obj  # (ctypes.byref's object)
        sent.append((names[ptr], ctypes.string_at(m.buffer, m.buffer_length)))
        return 0
    w._publish = record
    try:
        w.put(a, b'a0')          # being sent (held)
        assert first.wait(2.0)
        w.put(b, b'b0')
        w.put(a, b'a1')
        w.put(b, b'b1')
        w.put(b, b'b2')
        mark = {'event': threading.Event()}
        w.put(a, b'safe', mark, urgent=True)
        release.set()
        assert mark['event'].wait(2.0) and w.flush(2.0)
    finally:
        w.close()
    assert [r for _, r in sent] == [b'a0', b'b0', b'a1', b'safe', b'b1', b'b2']
