"""The machine's own floor for a periodic loop (issue 5): a bare ``cyclictest``-style probe.

One process per core, pinned to it, under SCHED_FIFO, sleeps to absolute deadlines at a fixed
rate and records how late it woke. It does nothing else, so what it sees is what the kernel
and the hypervisor give any periodic task on this machine:

- alone, it is the floor for the graph's figures: the same rate, the same 97 s, the same
  "missed cycle" rule (a period longer than 1.5 nominal periods) and the same jitter
  (|period - nominal|);
- beside the graph, at a priority above every loop node, a late wake-up at the moment of one
  of the graph's missed cycles says that no runnable task on that core got the CPU then:
  the stall is below nms (host preemption of the vCPU, or the kernel), not in it.

The steal time of each core (``/proc/stat``: time the hypervisor ran something else while
this vCPU wanted to run) is read around each probe.

Usage: python bench/probe.py [--rate 500] [--seconds 97] [--priority 90]
"""

import argparse
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time

import numpy as np

STALL_MS = 0.5  # a wake-up this late means the core ran nothing we asked for meanwhile


def steal_ms() -> dict[int, float]:
    """Steal time of each core so far (ms), from ``/proc/stat`` (USER_HZ ticks of 10 ms)."""
    out = {}
    with open('/proc/stat') as f:
        for line in f:
            if line.startswith('cpu') and line[3] != ' ':
                fields = line.split()
                out[int(fields[0][3:])] = 10.0 * int(fields[8])
    return out


def _loop(cpu: int, rate: float, seconds: float, priority: int, out: str):
    """The probe itself: sleep to each deadline, record the wake-up time (monotonic, s),
    for ``seconds`` or until a file ``out + '.stop'`` appears (looked for once a second)."""
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    Path(out + '.ready').touch()
    h = 1.0 / rate
    n = int(round(seconds * rate))
    every = int(rate)
    stop = Path(out + '.stop')
    woke = np.zeros(n)
    t0 = time.monotonic() + 0.05
    k = 0
    while k < n and not (k % every == 0 and stop.exists()):
        d = t0 + k * h - time.monotonic()
        if d > 0.0:
            time.sleep(d)
        woke[k] = time.monotonic()
        k += 1
    np.savez(out, t0=t0, h=h, woke=woke[:k])


class Probe:
    """The probe on every core, as child processes; ``start()``, then ``result()``, which
    ends the probes then if ``until_stopped`` (they run up to an hour), else waits for them
    to end after ``seconds``."""

    def __init__(self, rate: float, seconds: float = 3600.0, priority: int = 90,
                 until_stopped: bool = False):
        self.until_stopped = until_stopped
        self.rate, self.seconds, self.priority = rate, seconds, priority
        self.dir = Path(tempfile.mkdtemp(prefix='nms-probe-'))
        self.cpus = sorted(os.sched_getaffinity(0))
        self.procs = []

    def start(self) -> 'Probe':
        self.steal0 = steal_ms()
        for c in self.cpus:
            self.procs.append(subprocess.Popen(
                [sys.executable, __file__, '--child', str(c), '--rate', str(self.rate),
                 '--seconds', str(self.seconds), '--priority', str(self.priority),
                 '--npz', str(self.dir / f'cpu{c}.npz')]))
        # the probes are up and under SCHED_FIFO before what they watch starts
        end = time.monotonic() + 30.0
        while not all((self.dir / f'cpu{c}.npz.ready').exists() for c in self.cpus):
            if time.monotonic() > end or any(p.poll() is not None for p in self.procs):
                raise SystemExit('probe failed to start (SCHED_FIFO not permitted?)')
            time.sleep(0.01)
        return self

    def result(self) -> dict:
        """Wait for the probes; per core: wake-up lateness (ms) with its times, steal (ms)."""
        if self.until_stopped:
            for c in self.cpus:
                (self.dir / f'cpu{c}.npz.stop').touch()
        for p in self.procs:
            if p.wait(timeout=self.seconds + 60):
                raise SystemExit('probe failed (SCHED_FIFO not permitted?)')
        steal1 = steal_ms()
        out = {}
        for c in self.cpus:
            z = np.load(self.dir / f'cpu{c}.npz')
            target = z['t0'] + z['h'] * np.arange(len(z['woke']))
            out[c] = {'woke': z['woke'], 'late_ms': 1e3 * (z['woke'] - target),
                      'h': float(z['h']), 'steal_ms': steal1[c] - self.steal0[c]}
        return out


def loop_figures(r: dict) -> dict:
    """The graph's figures for one core's probe, computed as the stick servo computes them."""
    period = np.diff(r['woke'])
    dev = 1e3 * np.abs(period - r['h'])
    late = r['late_ms']
    return {'jitter_p50_ms': float(np.percentile(dev, 50)),
            'jitter_p99_ms': float(np.percentile(dev, 99)),
            'jitter_max_ms': float(dev.max()),
            'missed': int(np.sum(period > 1.5 * r['h'])), 'n': len(period),
            'late_p99_ms': float(np.percentile(late, 99)), 'late_max_ms': float(late.max()),
            'stalls': int(np.sum(late > STALL_MS)), 'steal_ms': r['steal_ms']}


def report(res: dict, what: str, indent: str = '  '):
    """Print each core's probe figures (``res`` from :meth:`Probe.result`)."""
    for c, r in res.items():
        f = loop_figures(r)
        print(f'{indent}probe on cpu{c} {what}: period jitter p50 {f["jitter_p50_ms"]:.3f} ms, '
              f'p99 {f["jitter_p99_ms"]:.3f} ms, max {f["jitter_max_ms"]:.2f} ms; missed '
              f'{f["missed"]} of {f["n"]}; wake-up late p99 {f["late_p99_ms"]:.3f} ms, max '
              f'{f["late_max_ms"]:.2f} ms, {f["stalls"]} over {STALL_MS} ms; steal '
              f'{f["steal_ms"]:.0f} ms')


def stalled_at(res: dict, t0: float, t1: float) -> list[int]:
    """The cores whose probe woke more than ``STALL_MS`` late within [t0, t1] (monotonic)."""
    cores = []
    for c, r in res.items():
        i = (r['woke'] >= t0) & (r['woke'] <= t1 + 2 * r['h'])
        if np.any(r['late_ms'][i] > STALL_MS):
            cores.append(c)
    return cores


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('--rate', type=float, default=500.0)
    ap.add_argument('--seconds', type=float, default=97.0)
    ap.add_argument('--priority', type=int, default=90)
    ap.add_argument('--child', type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument('--npz', default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child is not None:
        _loop(a.child, a.rate, a.seconds, a.priority, a.npz)
        return
    print(f'{a.rate:.0f} Hz, {a.seconds:.0f} s')
    report(Probe(a.rate, a.seconds, a.priority).start().result(), 'alone')


if __name__ == '__main__':
    main()
