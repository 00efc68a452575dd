"""Process entry of every node: init, spin, leave safely (exit deadline, parent death)."""

from __future__ import annotations

import ctypes
import faulthandler
import math
import os
import signal
import sys
import threading

import rclpy
from rclpy.executors import ExternalShutdownException

__all__ = ['die_with_parent', 'exit_deadline', 'EXPERIMENT_ENV', 'node_class', 'PARENT_ENV',
           'process_nodes', 'PROCESS_NODES_ENV', 'run', 'TEARDOWN_S']

TEARDOWN_S = 3.0   # longest a node may take to destroy its ROS objects after its last run
PARENT_ENV = 'NMS_PARENT_PID'  # set by the orchestrator for the processes it starts
EXPERIMENT_ENV = 'NMS_EXPERIMENT'  # the experiment's id: a node takes only its commands
#: The nodes of this process when it runs more than its own, set by the orchestrator (a
#: person's joystick in the stick servo's process, docs/safety.md "The person's device in
#: the stick's process"): comma-separated, the process's own node first.
PROCESS_NODES_ENV = 'NMS_PROCESS_NODES'


def process_nodes() -> tuple[str, ...]:
    """The node names this process runs (``PROCESS_NODES_ENV``; empty: one node)."""
    return tuple(n for n in os.environ.get(PROCESS_NODES_ENV, '').split(',') if n)


def node_class(name: str):
    """The rclpy node class of the node module ``nms_nodes.nodes.<name>``."""
    import importlib
    mod = importlib.import_module(f'nms_nodes.nodes.{name}')
    for obj in vars(mod).values():
        if isinstance(obj, type) and getattr(obj, 'NODE', None) == name \
                and obj.__module__ == mod.__name__:
            return obj
    raise KeyError(f'nms_nodes.nodes.{name} defines no node class')


def die_with_parent() -> None:
    """SIGINT when the orchestrator dies, however it dies (also SIGKILL), so that no node
    outlives it; SIGINT lets rclpy shut the node down cleanly.

    Set here, in the child itself, rather than in a ``preexec_fn`` (unsafe once the parent
    runs threads, as the orchestrator's DDS participant does). A parent that died before
    this line ran is caught by comparing the parent pid with the one it handed down.
    """
    parent = os.environ.get(PARENT_ENV)
    if not parent:
        return  # started by hand (ros2 run, a test): nothing to follow
    PR_SET_PDEATHSIG = 1
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGINT)
    if os.getppid() != int(parent):
        os.kill(os.getpid(), signal.SIGINT)


def exit_deadline(node, seconds: float):
    """End the process ``seconds`` from now whatever it is doing (once armed, for good).

    rclpy with Fast DDS can deadlock in its teardown now and then (seen twice in ~30 full
    test runs: SIGINT and SIGTERM no longer reached Python, the orchestrator had to SIGKILL).
    Armed when the orchestrator asks for shutdown, with the work done: a stuck process logs
    its Python stack to its log (faulthandler's own thread, no GIL needed) and exits with
    its own exit code. If the stuck call holds the GIL, that exit cannot run either; SIGALRM
    (no Python handler: the kernel ends the process) is the last resort.
    """
    if getattr(node, '_exit_timer', None) is not None:
        return
    faulthandler.dump_traceback_later(seconds, exit=False)
    node._exit_timer = threading.Timer(seconds + 0.5, lambda: os._exit(node.exit_code))
    node._exit_timer.daemon = True
    node._exit_timer.start()
    signal.alarm(math.ceil(seconds) + 2)


def run(node_cls, args=None) -> int:
    """Process entry: init, build the node (parameter errors: one line, returns 2), spin
    until ``node.finished``; ``node.on_exit()`` (if any) runs before the node is destroyed,
    then the process ends with the node's exit code (``os._exit``, see below)."""
    die_with_parent()
    rclpy.init(args=args)
    guests = []
    try:
        node = node_cls()
        # the other nodes of this process (PROCESS_NODES_ENV), handed to the first: it
        # calls them in its own loop (``host``), not over DDS
        for name in process_nodes()[1:]:
            node_cls = node_class(name)
            guests.append(node_cls())
            node.host(guests[-1])
    except Exception as exc:  # rclpy raises its own types for bad parameter overrides
        print(f'{node_cls.NODE}: {exc}'.splitlines()[0], file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    node.owns_process = True  # its scheduling may be set (a node in a test's process: not)
    from rclpy.experimental import EventsExecutor
    executor = EventsExecutor()
    executor.add_node(node)
    for guest in guests:
        executor.add_node(guest)
    try:
        # EventsExecutor.spin() without a timeout blocks, runs no callbacks and ignores
        # SIGINT (rclpy 7.1.6): a spin_once loop.
        # a node may pace itself off the executor's own wait (the stick servo in real
        # time): ``wait_s()`` bounds the wait, ``after_wait()`` runs after each return
        wait_s = getattr(node, 'wait_s', lambda: 0.1)
        after_wait = getattr(node, 'after_wait', lambda: None)
        while rclpy.ok() and not node.finished:
            executor.spin_once(timeout_sec=wait_s())
            after_wait()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if hasattr(node, 'on_exit'):
            node.on_exit()
        exit_deadline(node, TEARDOWN_S)
        for guest in guests:
            guest.destroy_node()
        node.destroy_node()
        rclpy.try_shutdown()
    # Leave without Python destroying rclpy's remaining objects: one such destructor (an
    # event handler's, as run() returned) deadlocked with the GIL held, in a recorder
    # whose bag was already closed.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(node.exit_code)
