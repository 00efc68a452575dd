"""The graph daemon: one DDS participant per ROS domain that stays joined, so that ``nms
node|topic|param|service`` answer from a graph already discovered (ros2's daemon).

Without it each command started a participant and looked at the graph for ``--spin-time``
(3.5 s) before it answered: 6-10 s a call during a run, and a participant joining the graph
every time. The first command that needs the daemon starts it (``nms daemon start`` does
too); the others reuse it; ``nms daemon stop`` ends it; ``--no-daemon`` (or
``NMS_DAEMON=0``) runs a command in its own process as before. It leaves after
:data:`IDLE_S` without a request.

Protocol: an abstract Unix stream socket per domain (:func:`address`); a request is one
JSON line ``{"argv": [...], "cwd": ...}``, the answer one JSON line ``{"code": int,
"stdout": str, "stderr": str}``. The daemon runs the command's own function (``ros_cli``)
on its shared session, one request at a time, on the thread that spins it (rclpy's graph
calls are not made from two threads).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import socket
import subprocess
import sys
import time

from nms_nodes.errors import ConfigError, NmsError

__all__ = ['address', 'DAEMON_COMMANDS', 'IDLE_S', 'request', 'serve', 'start', 'status',
           'stop']

IDLE_S = 7200.0      # as ros2's daemon: leave after two hours without a request
START_S = 15.0       # longest wait for a new daemon to answer
#: (command, sub-command) pairs the daemon answers: the graph's lists and infos and the
#: parameter calls; streams (echo, hz, bw), pub and service call keep their own process
DAEMON_COMMANDS = {('node', 'list'), ('node', 'info'), ('topic', 'list'), ('topic', 'info'),
                   ('service', 'list'), ('param', 'list'), ('param', 'get'),
                   ('param', 'set'), ('param', 'dump')}


def address(domain_id: int) -> bytes:
    return f'\0nms/daemon/{int(domain_id)}'.encode()


def _send(domain_id: int, msg: dict, timeout: float) -> dict:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout)
        sock.connect(address(domain_id))  # ConnectionRefusedError: no daemon
        sock.sendall((json.dumps(msg) + '\n').encode())
        buf = b''
        while not buf.endswith(b'\n'):
            chunk = sock.recv(65536)
            if not chunk:
                raise ConnectionError('the daemon closed the connection')
            buf += chunk
    return json.loads(buf)


def status(domain_id: int) -> dict | None:
    """The daemon's own report ({pid, domain_id, up_s, requests}), or None if none runs."""
    try:
        return _send(domain_id, {'op': 'status'}, 2.0)
    except (OSError, ValueError):
        return None


def start(domain_id: int, wait: bool = True) -> dict:
    """Start the daemon of ``domain_id`` in the background (if none runs) and wait until it
    answers; its report."""
    st = status(domain_id)
    if st is not None:
        return st
    log = open(os.devnull, 'w')
    subprocess.Popen([sys.executable, '-m', 'nms_nodes.ros_daemon', str(domain_id)],
                     stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                     start_new_session=True, env=dict(os.environ))
    end = time.monotonic() + START_S
    while wait and time.monotonic() < end:
        st = status(domain_id)
        if st is not None:
            return st
        time.sleep(0.05)
    if wait:
        raise NmsError(f'the graph daemon of ROS domain {domain_id} did not start within '
                       f'{START_S:g} s (try --no-daemon)')
    return {}


def stop(domain_id: int) -> bool:
    """Stop the daemon of ``domain_id``; whether one was running."""
    try:
        _send(domain_id, {'op': 'stop'}, 5.0)
    except (OSError, ValueError):
        return False
    return True


def request(domain_id: int, argv: list[str], timeout: float = 120.0) -> dict:
    """Run ``nms ARGV`` in the daemon of ``domain_id`` (starting it if needed)."""
    try:
        return _send(domain_id, {'op': 'run', 'argv': argv}, timeout)
    except (ConnectionRefusedError, FileNotFoundError):
        start(domain_id)
        return _send(domain_id, {'op': 'run', 'argv': argv}, timeout)


# --- the daemon itself ------------------------------------------------------------------------

def _run(session, argv: list[str]) -> dict:
    """One command on the shared session: its exit code and what it printed."""
    from nms_nodes import ros_cli
    import argparse
    parser = argparse.ArgumentParser(prog='nms')
    ros_cli.add_commands(parser.add_subparsers(dest='command', required=True))
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            args = parser.parse_args(argv)
            with ros_cli.shared_session(session):
                code = args.func(args)
        except SystemExit as exc:  # argparse (the client parsed it already: rare)
            code = exc.code if isinstance(exc.code, int) else 2
        except NmsError as exc:
            text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            print(f'nms: error: {text}', file=sys.stderr)
            code = exc.exit_code
    return {'code': code, 'stdout': out.getvalue(), 'stderr': err.getvalue()}


def serve(domain_id: int) -> int:
    """The daemon's loop: spin the shared session, answer one request at a time."""
    from nms_nodes.ros_cli import GraphSession
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        listener.bind(address(domain_id))
    except OSError:
        return 0  # another daemon of this domain won the race
    listener.listen(8)
    listener.settimeout(0.0)
    session = GraphSession(domain_id, name=f'_nms_daemon_{os.getpid()}')
    t0 = last = time.monotonic()
    served = 0
    try:
        while time.monotonic() - last < IDLE_S:
            session.ex.spin_once(timeout_sec=0.02)  # the graph stays discovered
            try:
                conn, _ = listener.accept()
            except (BlockingIOError, InterruptedError):
                continue
            with conn:
                conn.settimeout(10.0)
                try:
                    buf = b''
                    while not buf.endswith(b'\n'):
                        chunk = conn.recv(65536)
                        if not chunk:
                            break
                        buf += chunk
                    msg = json.loads(buf or b'{}')
                    op = msg.get('op')
                    if op == 'status':
                        ans = {'pid': os.getpid(), 'domain_id': domain_id,
                               'up_s': time.monotonic() - t0, 'requests': served}
                    elif op == 'stop':
                        conn.sendall(b'{"stopped": true}\n')
                        break
                    elif op == 'run':
                        ans = _run(session, [str(a) for a in msg.get('argv', [])])
                        served += 1
                    else:
                        ans = {'code': 2, 'stdout': '', 'stderr': f'nms: error: {op!r}\n'}
                    conn.sendall((json.dumps(ans) + '\n').encode())
                except (OSError, ValueError):
                    pass  # a client that went away
            last = time.monotonic()
    finally:
        listener.close()
        session.close()
    return 0


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1 or not argv[0].isdigit():
        raise ConfigError('usage: python -m nms_nodes.ros_daemon DOMAIN_ID')
    code = serve(int(argv[0]))
    sys.stdout.flush()
    os._exit(code)  # as the nodes: no rclpy destructors at interpreter exit


if __name__ == '__main__':
    main()
