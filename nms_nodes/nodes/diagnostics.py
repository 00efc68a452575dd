"""Per-run diagnostics of a node: compute time, GC pauses, page faults, stalls."""

from __future__ import annotations

import gc
from pathlib import Path
import platform
import resource
import sys
import threading
import time
import traceback

__all__ = ['GcPauses', 'page_faults', 'StallWatch', 'Stats', 'thread_sched']

STALL_S = 0.05  # a real-time node's data path quiet this long past its inputs' block period
# x86_64 system calls a stalled executor thread is seen in (others: their number)
_SYSCALLS = {'0': 'read', '1': 'write', '7': 'poll', '23': 'select', '35': 'nanosleep',
             '202': 'futex', '230': 'clock_nanosleep', '232': 'epoll_wait',
             '270': 'pselect6', '271': 'ppoll', '281': 'epoll_pwait', '441': 'epoll_pwait2'}


def page_faults() -> tuple[int, int]:
    """(major, minor) page faults of this process so far; a major one is a disk read."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_majflt, r.ru_minflt


class Stats:
    """Running statistics of per-step compute time (s)."""

    def __init__(self):
        self.n, self.total, self.max = 0, 0.0, 0.0

    def add(self, dt: float):
        self.n += 1
        self.total += dt
        self.max = max(self.max, dt)

    def as_dict(self):
        return {'steps': self.n, 'compute_mean_us': 1e6 * self.total / max(self.n, 1),
                'compute_max_us': 1e6 * self.max}


class GcPauses:
    """Pauses of Python's cyclic garbage collector, per generation (a real-time loop must
    know whether the GC, rather than the middleware, made a cycle late)."""

    def __init__(self):
        self.t0 = 0.0
        self.reset()
        gc.callbacks.append(self._cb)

    def reset(self):
        self.count = [0, 0, 0]
        self.max_ms = [0.0, 0.0, 0.0]

    def _cb(self, phase, info):
        if phase == 'start':
            self.t0 = time.perf_counter()
            return
        g = info['generation']
        self.count[g] += 1
        self.max_ms[g] = max(self.max_ms[g], 1e3 * (time.perf_counter() - self.t0))

    def as_dict(self):
        return {'collections': list(self.count), 'max_pause_ms': list(self.max_ms)}

    def close(self):
        if self._cb in gc.callbacks:
            gc.callbacks.remove(self._cb)


def thread_sched(tid: int) -> dict:
    """A thread's state from ``/proc``: ``state`` (R running, S sleeping, D in the disk...),
    ``syscall`` (the system call it is in, or 'running'), and its CPU time and time spent
    waiting for a CPU so far (``schedstat``, ms). What cannot be read is left out."""
    base = Path(f'/proc/self/task/{tid}')
    out = {}
    try:
        stat = (base / 'stat').read_text()
        out['state'] = stat[stat.rindex(')') + 2]
    except (OSError, ValueError, IndexError):
        pass
    try:
        call = (base / 'syscall').read_text().split()[0]
        out['syscall'] = (_SYSCALLS.get(call, call) if platform.machine() == 'x86_64'
                          else call)
    except (OSError, IndexError):
        pass
    try:
        run_ns, wait_ns = (base / 'schedstat').read_text().split()[:2]
        out['cpu_ms'], out['runqueue_ms'] = int(run_ns) * 1e-6, int(wait_ns) * 1e-6
    except (OSError, ValueError):
        pass
    return out


class StallWatch:
    """What a node's executor thread was doing when its data path went quiet in a run.

    The data path calls :meth:`beat` (a stamp, nothing more); a thread of its own looks
    every ``POLL_S``, and when ``limit_s`` passed without a beat while ``active()`` it takes
    the executor thread's Python stack and ``/proc`` state, and when the beats resume it
    adds how long the gap was and the CPU time the thread got and the time it waited for a
    CPU in it. A late tick then tells which it was: the executor waiting for a sample (DDS
    late: asleep in ``epoll_wait``/``futex`` inside rclpy's wait), a callback busy (on the
    CPU), or the process not given a CPU (run-queue time). ``seen_after_ms`` far above the
    limit means the watch itself did not run: the interpreter lock held, or no CPU.
    """

    POLL_S = 0.01
    KEEP = 5  # stalls of a run kept in full (the count and the longest: all of them)

    def __init__(self, active, log=None, limit_s: float = STALL_S):
        self.active, self.log, self.limit_s = active, log, limit_s
        self.ident = self.tid = None  # the thread that arms it: the executor's
        self.last = None  # monotonic time of the last beat (None: not watching)
        self._gap = None  # (last, now) of the latest beat that came over the limit
        self.t_arm = 0.0
        self.reset()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name='nms-stall-watch', daemon=True)
        self._thread.start()

    def reset(self):
        self.count, self.max_ms, self.stalls, self.watched = 0, 0.0, [], False
        self._open = self._gap = None

    def arm(self, limit_s: float | None = None):
        """Watch from now (a run's go, in the executor's thread: the one watched), with
        ``limit_s`` if given."""
        self.reset()
        self.ident, self.tid = threading.get_ident(), threading.get_native_id()
        if limit_s is not None:
            self.limit_s = limit_s
        self.watched = True
        self.t_arm = self.last = time.monotonic()

    def beat(self):
        last = self.last
        if last is not None:
            now = time.monotonic()
            if now - last > self.limit_s:
                self._gap = (last, now)
            self.last = now

    def disarm(self):
        self.last = None

    def _run(self):
        while not self._stop.wait(self.POLL_S):
            last, now = self.last, time.monotonic()
            op = self._open
            if op is not None and (last != op['_last'] or last is None or not self.active()):
                op_last = op['_last']
                self._close(op, last if last is not None and last != op['_last'] else now,
                            ended=last is not None and last != op['_last'])
                gap = self._gap
                if gap is not None and gap[0] == op_last:
                    self._gap = None  # the one just closed
            gap = self._gap
            if gap is not None and self._open is None:
                self._gap = None
                if self.active():
                    self._unseen(*gap)
            if last is None or self._open is not None or not self.active():
                continue
            if now - last > self.limit_s:
                self._open = self._capture(last, now)

    def _capture(self, last: float, now: float) -> dict:
        frame = sys._current_frames().get(self.ident)
        # the innermost 8 frames, without their source lines (no file read under the GIL)
        frames = traceback.StackSummary.extract(traceback.walk_stack(frame), limit=8,
                                                lookup_lines=False) if frame else []
        stack = [f'{Path(f.filename).name}:{f.lineno} {f.name}' for f in reversed(frames)]
        return {'_last': last, '_t': now, 'at_s': last - self.t_arm,
                'seen_after_ms': 1e3 * (now - last), '_sched': thread_sched(self.tid),
                'stack': stack}

    def _unseen(self, last: float, end: float):
        gap_ms = round(1e3 * (end - last), 2)
        self._add({'at_s': round(last - self.t_arm, 4), 'gap_ms': gap_ms, 'ended': True,
                   'seen_after_ms': gap_ms, 'seen': 'at its end', 'state': None,
                   'syscall': None, 'window_ms': 0.0, 'stack': []})

    def _close(self, op: dict, end: float, ended: bool):
        s0, s1 = op.pop('_sched'), thread_sched(self.tid)
        rec = {'at_s': round(op['at_s'], 4), 'gap_ms': round(1e3 * (end - op.pop('_last')), 2),
               'ended': ended, 'seen_after_ms': round(op['seen_after_ms'], 2),
               'state': s0.get('state'), 'syscall': s0.get('syscall'),
               'window_ms': round(1e3 * (time.monotonic() - op.pop('_t')), 2)}
        for k in ('cpu_ms', 'runqueue_ms'):  # over the window: from seen to the end
            if k in s0 and k in s1:
                rec[k] = round(s1[k] - s0[k], 3)
        rec['stack'] = op['stack']
        self._open = None
        self._add(rec)

    def _add(self, rec: dict):
        self.count += 1
        self.max_ms = max(self.max_ms, rec['gap_ms'])
        if len(self.stalls) < self.KEEP:
            self.stalls.append(rec)
        if self.log is not None and rec.get('seen') == 'at its end':
            self.log(f'stall: no input for {rec["gap_ms"]:.0f} ms at {rec["at_s"]:.3f} s into '
                     'the run (seen at its end: the watch thread did not run in it, the '
                     'process stopped or given no CPU)')
        elif self.log is not None:
            self.log(f'stall: no input for {rec["gap_ms"]:.0f} ms at {rec["at_s"]:.3f} s into '
                     f'the run (seen after {rec["seen_after_ms"]:.0f} ms; executor thread '
                     f'{rec["state"]} in {rec["syscall"]}; over the last '
                     f'{rec["window_ms"]:.0f} ms of it: on a CPU {rec.get("cpu_ms", "?")} ms, '
                     f'waiting for one {rec.get("runqueue_ms", "?")} ms); stack: '
                     + ' > '.join(rec['stack']))

    def as_dict(self) -> dict:
        if not self.watched:  # a lock-step run, or a node fed nothing
            return {'watched': False}
        return {'watched': True, 'limit_ms': round(1e3 * self.limit_s, 3),
                'count': self.count, 'max_ms': self.max_ms, 'first': list(self.stalls)}

    def close(self):
        self._stop.set()
        self.last = None
        if self._thread is not threading.current_thread():
            self._thread.join(1.0)
