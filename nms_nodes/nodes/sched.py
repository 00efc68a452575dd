"""Real-time scheduling of a node process."""

from __future__ import annotations

import os

__all__ = ['batch_priority', 'LOCKSTEP_NICE', 'realtime_priority', 'RT_RANK', 'run_priority']

#: SCHED_FIFO rank above ``rt_priority``: the pace-maker first, then the other end of the
#: sample-accurate stick-arm exchange; controller and pilot have ticks of lead to spare. At
#: one priority a tick waited whenever both cores ran other loop nodes (FIFO peers do not
#: preempt each other).
RT_RANK = {'stick_servo': 2, 'arm_plant': 1, 'joystick': 1}  # the joystick: in the arm's place


#: Lock-step is batch work that takes every CPU it can get: its processes run at this
#: niceness, so that interactive commands (an e-stop, whose start-up is part of its time to
#: the safe state) and the orchestrator get the CPU first. Nothing changes on an idle host.
LOCKSTEP_NICE = 5


def batch_priority(nice: int) -> str:
    """Every thread of this process at niceness ``nice`` (SCHED_OTHER)."""
    try:
        for tid in os.listdir('/proc/self/task'):
            os.setpriority(os.PRIO_PROCESS, int(tid), nice)
    except OSError as exc:
        return f'nice not permitted ({exc})'
    return f'SCHED_OTHER nice {nice}'


def realtime_priority(priority: int) -> str:
    """Put every thread of this process (the executor and Fast DDS' receive threads) under
    SCHED_FIFO at ``priority`` (0: back to SCHED_OTHER). Returns what was done; where the
    system does not allow it (no CAP_SYS_NICE / rtprio limit) the run goes on without."""
    policy = os.SCHED_FIFO if priority > 0 else os.SCHED_OTHER
    try:
        for tid in os.listdir('/proc/self/task'):
            os.sched_setscheduler(int(tid), policy, os.sched_param(max(priority, 0)))
    except (OSError, AttributeError) as exc:
        return f'not permitted ({exc.__class__.__name__}: {exc})'
    return f'SCHED_FIFO {priority}' if priority > 0 else 'SCHED_OTHER'


def run_priority(node: str, cmd: dict, current: str, loop: bool = True) -> str:
    """The scheduling of ``node`` for the run that ``cmd`` (prepare) describes: SCHED_FIFO
    at ``rt_priority`` + rank in real time (where allowed) for a ``loop`` node (one the loop
    waits on, ``GraphSpec.realtime_nodes``), normal priority for the others; LOCKSTEP_NICE in
    lock-step. (A side node under SCHED_FIFO took the most real-time CPU of a person's
    session, 0.4-0.6 of a CPU, from the display and the browser: bench/results.md.)"""
    if cmd.get('clock') == 'realtime':
        prio = int(cmd.get('rt_priority', 0)) if loop else 0
        prio = prio and prio + RT_RANK.get(node, 0)
        if prio or current.startswith('SCHED_FIFO'):
            return realtime_priority(prio)
        return batch_priority(0)
    if current.startswith('SCHED_FIFO'):
        realtime_priority(0)
    return batch_priority(LOCKSTEP_NICE)
