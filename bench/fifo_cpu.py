"""Who takes the CPU under SCHED_FIFO (issue 21): every thread of every nms node process
(and Chromium's), sampled every 100 ms from ``/proc``; over each 1 s window, each SCHED_FIFO
thread's CPU time. Run it beside a session; it prints, per thread, its busiest second.

Usage: python bench/fifo_cpu.py SECONDS
"""

import collections
import os
import sys
import time

SCHED_FIFO = 1


def _procs() -> dict[int, str]:
    out = {}
    for pid in filter(str.isdigit, os.listdir('/proc')):
        try:
            cmd = open(f'/proc/{pid}/cmdline', 'rb').read().replace(b'\0', b' ').decode()
        except OSError:
            continue
        if 'nms_nodes.' in cmd:
            out[int(pid)] = cmd.split('nms_nodes.')[-1].split()[0]
        elif 'chrom' in cmd:
            out[int(pid)] = 'chromium'
    return out


def _threads(pid: int) -> dict[int, tuple[str, int, int, int]]:
    """tid: (comm, policy, rt priority, CPU time in ns)."""
    res = {}
    try:
        tids = os.listdir(f'/proc/{pid}/task')
    except OSError:
        return res
    for tid in tids:
        try:
            st = open(f'/proc/{pid}/task/{tid}/stat').read()
            f = st[st.rindex(')') + 2:].split()  # from field 3 (state) on
            run = int(open(f'/proc/{pid}/task/{tid}/schedstat').read().split()[0])
            res[int(tid)] = (st[st.index('(') + 1:st.rindex(')')], int(f[38]), int(f[37]), run)
        except (OSError, ValueError, IndexError):
            continue
    return res


def main():
    end = time.monotonic() + float(sys.argv[1])
    hist: collections.deque = collections.deque()
    busiest: dict = {}
    while time.monotonic() < end:
        t = time.monotonic()
        snap = {(pid, tid): (name, *th) for pid, name in _procs().items()
                for tid, th in _threads(pid).items()}
        hist.append((t, snap))
        while hist and t - hist[0][0] > 1.0:
            t0, old = hist.popleft()
            total = 0.0
            for key, (name, comm, policy, prio, run) in snap.items():
                if key in old and policy == SCHED_FIFO:
                    ms = 1e-6 * (run - old[key][4]) / (t - t0)  # ms of CPU per second
                    total += ms
                    if ms > busiest.get((name, comm), (0.0,))[0]:
                        busiest[(name, comm)] = (ms, prio)
            if total > busiest.get(('all', 'SCHED_FIFO'), (0.0,))[0]:
                busiest[('all', 'SCHED_FIFO')] = (total, 0)
        time.sleep(0.1)
    for (name, comm), (ms, prio) in sorted(busiest.items(), key=lambda kv: -kv[1][0]):
        if ms >= 5:
            print(f'{name:22s} {comm:16s} FIFO {prio:2d}  {ms:6.0f} ms/s at most')


if __name__ == '__main__':
    main()
