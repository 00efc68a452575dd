"""Per-run diagnostics of a node: compute time, GC pauses, page faults."""

from __future__ import annotations

import gc
import resource
import time

__all__ = ['GcPauses', 'page_faults', 'Stats']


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
