"""Real-time scheduling of a node process."""

from __future__ import annotations

import os

__all__ = ['realtime_priority', 'RT_RANK']

#: SCHED_FIFO rank above ``rt_priority``: the pace-maker first, then the other end of the
#: sample-accurate stick-arm exchange; controller and pilot have ticks of lead to spare. At
#: one priority a tick waited whenever both cores ran other loop nodes (FIFO peers do not
#: preempt each other).
RT_RANK = {'stick_servo': 2, 'arm_plant': 1}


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
