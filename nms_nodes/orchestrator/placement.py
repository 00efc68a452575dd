"""CPU placement of an experiment's processes (``cpu_layout``)."""

from __future__ import annotations

import os

from nms_msgs_py import LOOP_NODES

__all__ = ['place', 'restore']


def place(mode: str, clock: str, pids: dict[str, int]) -> tuple[dict, dict]:
    """Place the processes; returns (what each got, read back; this process' threads' CPUs
    before, for :func:`restore`).

    In lock-step the stick and the arm hand each tick to each other: one runs while the
    other waits. On one CPU the hand-off is a local wake-up; on two, each tick crosses
    CPUs twice, and in a VM a cross-CPU wake-up is an interrupt through the hypervisor.
    The other nodes, the recorder and this process take the remaining CPUs, so they
    never preempt the loop (measured figures: bench/results.md).
    """
    if mode == 'auto':
        mode = 'loop_core' if clock == 'lockstep' else 'free'
    try:
        allowed = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return {'layout': 'free', 'note': 'CPU affinity not available'}, {}
    if mode == 'free' or len(allowed) < 2:
        return {'layout': 'free', 'note': None if mode == 'free' else 'one CPU only'}, {}
    loop, rest = {allowed[-1]}, set(allowed[:-1])
    placed = {'layout': 'loop_core'}
    pids = {**pids, 'orchestrator': os.getpid()}
    # this process is given back its CPUs at the end (it may be a test or a notebook)
    own = {int(t): os.sched_getaffinity(int(t)) for t in os.listdir(f'/proc/{os.getpid()}/task')}
    for name, pid in pids.items():
        # (a person's joystick is the arm's end of the stick's exchange)
        cpus = loop if name in LOOP_NODES + ('joystick',) else rest
        try:  # every thread: affinity is per thread (DDS threads exist already)
            tids = [int(t) for t in os.listdir(f'/proc/{pid}/task')]
            for tid in tids:
                os.sched_setaffinity(tid, cpus)
            placed[name] = sorted(set().union(*(os.sched_getaffinity(t) for t in tids)))
        except OSError as exc:
            placed[name] = f'not placed ({exc.strerror or exc})'
    return placed, own


def restore(own: dict) -> None:
    for tid, cpus in own.items():
        try:
            os.sched_setaffinity(tid, cpus)
        except OSError:  # a thread that has ended
            pass
