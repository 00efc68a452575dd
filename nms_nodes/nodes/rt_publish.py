"""Publishing off the real-time loop's thread and GIL (issue 21; ros2_control's rule).

rclpy's ``Publisher.publish`` keeps the GIL while Fast DDS sends, and Fast DDS can hold a
send: opening a participant's shared-memory port waits up to a third of the *joining*
participant's ``healthy_check_timeout_ms``, 333 ms by default (eProsima/Fast-DDS#6535,
docs/safety.md). Inside the stick's tick that froze the stick, the person's device read
and every other thread of the process. :class:`PublishThread` is realtime_tools'
RealtimePublisher for rclpy: the loop hands the serialized record over (a deque append and
an event) and one thread of its own sends the records in order, through
``rcl_publish_serialized_message`` called with ctypes, which releases the GIL for the call.
A held send then delays the records on the wire, never the loop.
"""

from __future__ import annotations

from collections import deque
import ctypes
import threading
import time

__all__ = ['PublishThread', 'rcl_library']


class _SerializedMessage(ctypes.Structure):
    """rcl_serialized_message_t (rcutils_uint8_array_t): buffer, length, capacity and an
    allocator (four function pointers and a state), unused by a publish."""

    _fields_ = [('buffer', ctypes.c_void_p), ('buffer_length', ctypes.c_size_t),
                ('buffer_capacity', ctypes.c_size_t), ('allocate', ctypes.c_void_p),
                ('deallocate', ctypes.c_void_p), ('reallocate', ctypes.c_void_p),
                ('zero_allocate', ctypes.c_void_p), ('state', ctypes.c_void_p)]


_RCL = None


def rcl_library() -> ctypes.CDLL:
    """The librcl that rclpy loaded into this process (found in /proc/self/maps: the same
    copy, whatever the library path says)."""
    global _RCL
    if _RCL is None:
        import rclpy.impl.implementation_singleton  # noqa: F401  (rclpy loads librcl)
        with open('/proc/self/maps') as f:
            paths = {line.split()[-1] for line in f if line.rstrip().endswith('/librcl.so')}
        if len(paths) != 1:
            raise RuntimeError(f'librcl.so: {len(paths)} copies mapped in this process')
        lib = ctypes.CDLL(paths.pop())  # CDLL, not PyDLL: each call releases the GIL
        fn = lib.rcl_publish_serialized_message
        fn.argtypes = [ctypes.c_void_p, ctypes.POINTER(_SerializedMessage), ctypes.c_void_p]
        fn.restype = ctypes.c_int32
        _RCL = lib
    return _RCL


class PublishThread:
    """One thread that publishes what :meth:`put` hands it, in order, without the GIL.

    ``put(publisher, raw, mark)``: ``publisher`` an rclpy Publisher, ``raw`` the serialized
    message; a ``mark`` (a dict) gets ``call_ns`` and ``done_ns`` (``time.time_ns()`` at the
    call and at its return) and its ``event`` set once the record is sent. ``close()`` sends
    what is queued (at most ``timeout`` s) and ends the thread."""

    def __init__(self, name: str = 'nms-publish'):
        self._publish = rcl_library().rcl_publish_serialized_message
        self._queue: deque = deque()
        self._wake = threading.Event()
        self._stop = False
        self._puts = 0   # records handed over, and sent (or failed): flush() compares them
        self._done = 0
        self.sent = 0
        self.errors = 0
        self.longest_s = 0.0  # the longest single send: what the loop did not wait for
        self.max_queued = 0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def put(self, publisher, raw: bytes, mark: dict | None = None, urgent: bool = False):
        """Queue a record; ``urgent`` (a safe sample): ahead of every queued record of the
        other publishers, behind those of its own (a topic stays in order)."""
        self._puts += 1  # (the loop's thread alone puts)
        ptr = publisher.handle.pointer
        item = (ptr, raw, mark)
        if urgent:
            # list() copies in one step under the GIL (iterating the deque itself could
            # meet the sender's popleft); the sender pops from the left meanwhile, so the
            # index can only fall behind: the record still lands after its own topic's
            snap = list(self._queue)
            at = next((len(snap) - i for i, it in enumerate(reversed(snap)) if it[0] == ptr),
                      0)
            self._queue.insert(at, item)
        else:
            self._queue.append(item)
        self.max_queued = max(self.max_queued, len(self._queue))
        self._wake.set()

    @property
    def queued(self) -> int:
        return len(self._queue)

    def flush(self, timeout: float) -> bool:
        """Wait until everything put so far is sent; False at ``timeout``."""
        target, end = self._puts, time.monotonic() + timeout
        while self._done < target:
            if time.monotonic() > end:
                return False
            time.sleep(0.0002)
        return True

    def _run(self):
        msg = _SerializedMessage()
        while True:
            self._wake.wait()
            self._wake.clear()
            while self._queue:
                ptr, raw, mark = self._queue.popleft()
                msg.buffer = ctypes.cast(ctypes.c_char_p(raw), ctypes.c_void_p)
                msg.buffer_length = msg.buffer_capacity = len(raw)
                t0 = time.monotonic()
                call_ns = time.time_ns()
                ret = self._publish(ptr, ctypes.byref(msg), None)
                done_ns = time.time_ns()
                self.longest_s = max(self.longest_s, time.monotonic() - t0)
                if ret:
                    self.errors += 1
                else:
                    self.sent += 1
                if mark is not None:
                    mark.update(call_ns=call_ns, done_ns=done_ns if not ret else None)
                    mark['event'].set()
                self._done += 1
            if self._stop and not self._queue:
                return

    def close(self, timeout: float = 1.0):
        """Send what is queued (up to ``timeout``), then end the thread (before the
        publishers are destroyed)."""
        self._stop = True
        self._wake.set()
        self._thread.join(timeout)

    def stats(self) -> dict:
        return {'sent': self.sent, 'errors': self.errors, 'max_queued': self.max_queued,
                'longest_send_ms': 1e3 * self.longest_s}
