"""Where a node of an experiment runs: this machine, a network namespace, or a host over ssh.

The experiment file's ``hosts:`` maps a node to a host spec (docs/multihost.md):

- ``local`` (the default): a child process of the orchestrator, as always;
- ``netns:NAME``: a child process in network namespace NAME (``ip netns exec``; root).
  Same kernel, so the same pid, clock and CPUs: what the tests use to stand in for hosts,
  and what a lab uses to keep a device's network apart;
- ``ssh:[USER@]HOST``: the same command on HOST over ssh. HOST must have nms installed at
  the same path (``sys.executable`` of this machine); the node's parameters and the Fast
  DDS profile travel inside the command and are written under /tmp there.

Any node placed off this machine makes the whole experiment discover on the subnet
(``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET``): a LOCALHOST participant is not reachable from
another host, or from another network namespace.
"""

from __future__ import annotations

import shlex

from nms_nodes.config import Host, LOCAL, parse_host

__all__ = ['clock_sample', 'Host', 'host_clocks', 'launcher', 'LOCAL', 'multihost', 'parse_host',
           'REMOTE_ENV']

#: what a node over ssh needs of the orchestrator's environment (the rest is the remote's)
REMOTE_ENV = ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE', 'RMW_IMPLEMENTATION',
              'PYTHONUNBUFFERED', 'NMS_EXPERIMENT', 'NMS_PROCESS_NODES')
# ssh without a terminal forwards no signal and never hangs the remote command up: with a
# forced one (-tt), the remote node gets SIGHUP when the session ends however it ends
# (the orchestrator's kill of ssh, ssh's own death, a lost link: ServerAlive* below)
SSH_OPTIONS = ('-tt', '-e', 'none', '-o', 'BatchMode=yes', '-o', 'ServerAliveInterval=1',
               '-o', 'ServerAliveCountMax=3')


def multihost(hosts: dict) -> bool:
    """Some node runs off this machine's network (another namespace or host)."""
    return any(parse_host(s).kind != LOCAL for s in hosts.values())


def launcher(host: Host, cmd: list[str], env: dict, files: dict | None = None,
             remote_dir: str = '/tmp/nms') -> tuple[list[str], dict]:
    """(argv, environment) that run ``cmd`` with ``env`` on ``host``.

    ``files`` ({local path: text}) are files ``cmd`` names: on a host over ssh they are
    written under ``remote_dir`` first and ``cmd`` names them there. ``ip netns exec``
    keeps the environment and execs the command (the pid stays the child's); ssh passes
    no environment, so ``env``'s :data:`REMOTE_ENV` part is set on the remote command line.
    """
    if host.kind == LOCAL:
        return list(cmd), env
    if host.kind == 'netns':
        return ['ip', 'netns', 'exec', host.target, *cmd], env
    files = files or {}
    moved = {path: f'{remote_dir}/{path.rsplit("/", 1)[-1]}' for path in files}
    remote_cmd = [moved.get(a, a) for a in cmd]
    extra = {k: moved.get(v, v) for k, v in env.items()
             if k in REMOTE_ENV or (k.endswith('_PROFILES_FILE') and v in moved)}
    script = [f'mkdir -p {shlex.quote(remote_dir)}']
    script += [f'printf %s {shlex.quote(text)} > {shlex.quote(moved[p])}'
               for p, text in files.items()]
    script.append('exec env ' + ' '.join(shlex.quote(f'{k}={v}') for k, v in extra.items())
                  + ' ' + ' '.join(map(shlex.quote, remote_cmd)))
    # ssh hands its arguments to the remote shell joined by spaces: one quoted string
    return ['ssh', *SSH_OPTIONS, host.target, ' && '.join(script)], env


def clock_sample(t0: int, t1: int, t2: int, t3: int) -> tuple[int, float]:
    """(round trip, offset) of one probe, NTP's estimate (ns): sent at ``t0`` and answered
    back at ``t3`` by this clock, received at ``t1`` and answered at ``t2`` by the other.

    offset = ((t1 - t0) + (t2 - t3)) / 2 is the other clock minus this one, exact when the
    two legs take equally long; its error is at most half the round trip
    (t3 - t0) - (t2 - t1), so the sample with the shortest round trip is the one to keep.
    """
    return (t3 - t0) - (t2 - t1), ((t1 - t0) + (t2 - t3)) / 2


def host_clocks(procs) -> dict:
    """Each host's clock against this one's from its nodes' probes (``Proc.pongs``): the
    offset (ms, the host's clock minus this one's) of the probe with the shortest round
    trip, that round trip (ms), the probes answered, and the node that answered it."""
    by_host: dict[str, list] = {}
    for p in procs:
        by_host.setdefault(p.host.spec, []).append(p)
    out = {}
    for spec, ps in by_host.items():
        samples = [(*clock_sample(*pong), p.name) for p in ps for pong in p.pongs]
        entry: dict = {'nodes': [p.name for p in ps], 'samples': len(samples)}
        if samples:
            rtt, offset, name = min(samples)
            entry.update(offset_ms=offset / 1e6, round_trip_ms=rtt / 1e6, node=name)
        out[spec] = entry
    return out
