"""Node processes of an experiment: their environment, start, and their end."""

from __future__ import annotations

from dataclasses import dataclass, field
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

from nms_msgs_py import CONTROL_TOPIC, ESTOP_TOPIC, STATUS_TOPIC
from nms_nodes import config as C
from nms_nodes.nodes.process import EXPERIMENT_ENV, PARENT_ENV, PROCESS_NODES_ENV
from nms_nodes.orchestrator.hosts import Host, launcher, LOCAL, parse_host

__all__ = ['fastdds_profile', 'kill_all', 'loop_guests', 'process_groups', 'Proc',
           'PROFILE_VARS', 'ros_env', 'spawn', 'TRANSPORTS']

# Fast DDS repairs a lost reliable sample when the writer's periodic heartbeat makes the
# reader ask for it: every 3 s by default. A status sample dropped under full load then
# arrived 2-3 s late, which a sub-second supervision reads as a hang; an e-stop message
# could be as late. The low-rate topics that supervision and safety depend on get a 50 ms
# heartbeat (rmw_fastrtps applies a profile named after the topic). The data topics keep
# the default: a short period on them cost real-time cycles, and their own flow carries
# piggy-backed heartbeats.
_FAST_TOPICS = (STATUS_TOPIC.name, CONTROL_TOPIC.name, ESTOP_TOPIC.name)
_WRITERS = ''.join(f"""  <data_writer profile_name="{topic}">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>50000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
""" for topic in _FAST_TOPICS)
# ``dds_transport: udp``: the experiment's participants talk UDP only. With Fast DDS's
# shared memory (2.14), every process that discovers a new participant opens its port and
# runs a health check that waited about 333 ms with the GIL held inside publish
# (eProsima/Fast-DDS#6535): each `nms topic echo` that joined stalled the whole graph at
# once. rmw_fastrtps' LOCALHOST range
# forces shared memory on, so the nodes run with the SUBNET range and this profile keeps
# them on the loopback interface. Not the default yet: a participant joining during a run
# still made the loop late for about a second over UDP (docs/safety.md). With nodes on
# several hosts (``hosts:``) Fast DDS keeps its own transports: in the network namespaces
# that stand for hosts in the tests, a UDP-only stick never answered an e-stop client of
# another namespace (same kernel: Fast DDS took it for the same host).
# A LOCALHOST participant (ros2, nms topic) announces itself by unicast to the first 4
# participant ids of this host only and hears no multicast: so each of ours also announces
# itself by unicast to 127.0.0.1, to the first 32 ids, which every local participant hears.
_UDP = """  <transport_descriptors>
    <transport_descriptor>
      <transport_id>nms_udp</transport_id>
      <type>UDPv4</type>
      <maxInitialPeersRange>32</maxInitialPeersRange>{whitelist}
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="nms_participant" is_default_profile="true">
    <rtps>
      <builtin>
        <initialPeersList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </initialPeersList>
      </builtin>
      <userTransports><transport_id>nms_udp</transport_id></userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
"""
_LOOPBACK = '\n      <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>'
_HEAD = """<?xml version="1.0" encoding="UTF-8" ?>
<!-- written by nms for every participant of this experiment -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
"""
TRANSPORTS = ('shm', 'udp')


def fastdds_profile(transport: str = 'shm', multihost: bool = False) -> str:
    """The Fast DDS profile of an experiment's participants (``TRANSPORTS``)."""
    if transport not in TRANSPORTS:
        raise ValueError(f'dds_transport {transport!r}: not one of {TRANSPORTS}')
    udp = _UDP.format(whitelist=_LOOPBACK) if transport == 'udp' and not multihost else ''
    return _HEAD + udp + _WRITERS + '</profiles>\n'

PROFILE_VARS = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')


def ros_env(domain_id: int, profile: Path | None = None, discovery: str = 'LOCALHOST',
            transport: str = 'shm') -> dict:
    """Environment of the experiment's processes: its domain, its discovery range
    (LOCALHOST; SUBNET when a node runs on another host, see ``hosts``), Fast DDS, and nms'
    Fast DDS profile unless the user names one. ``transport`` 'udp': ``profile`` keeps the
    participants on UDP (and, with LOCALHOST, on the loopback interface), so the range
    given to rmw is SUBNET, which does not force shared memory on; a profile of the user's
    own keeps LOCALHOST (and Fast DDS's transports)."""
    env = dict(os.environ)
    own = any(env.get(k) for k in PROFILE_VARS)
    if transport == 'udp' and profile is not None and not own and discovery == 'LOCALHOST':
        discovery = 'SUBNET'
    env.update(ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE=discovery,
               RMW_IMPLEMENTATION='rmw_fastrtps_cpp', PYTHONUNBUFFERED='1')
    env.pop('ROS_STATIC_PEERS', None)
    if profile is not None and not own:
        env.update({k: str(profile) for k in PROFILE_VARS})
    return env


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen
    log: Path
    status: dict = field(default_factory=dict)
    report: dict = field(default_factory=dict)  # last end-of-run status (stats, topics)
    fault: dict = field(default_factory=dict)   # the status that reported an error
    safe: dict = field(default_factory=dict)    # the stick's latest safe-state report
    host: Host = Host(LOCAL)
    pongs: list = field(default_factory=list)   # clock probes: (t0, t1, t2, t3) ns

    def tail(self, n: int = 3) -> str:
        try:
            lines = [ln for ln in self.log.read_text(errors='replace').splitlines() if ln.strip()]
        except OSError:
            return ''
        return ' | '.join(lines[-n:])


def loop_guests(graph, layout: str = 'loop') -> dict[str, str]:
    """{guest: host}: with ``process_layout: loop``, the nodes the stick's loop closes
    through (``GraphSpec.loop_partners``: a person's joystick, a model subject's arm,
    controller and pilot) run inside the stick servo's process and are called in its tick,
    so that no DDS hop, and no other process's preemption, stands inside the loop
    (docs/safety.md, "The loop in one process"). Each keeps its name, parameters, status,
    topics and manifest entry. In lock-step the same layout closes the loop with no round
    trip over DDS per tick: 2.7-2.9 times faster, the bags bit for bit the same
    (bench/results.md, 2026-12-24, 23:45)."""
    if layout != 'loop':
        return {}
    return {n: 'stick_servo' for n in graph.loop_partners}


def process_groups(names, hosts: dict | None = None,
                   guests: dict | None = None) -> dict[str, list[str]]:
    """{process's own node: the nodes it runs, its own first}: a guest (``guests``, see
    ``loop_guests``) in its host's process when both are in the graph, on the same host."""
    where = {n: (hosts or {}).get(n, LOCAL) for n in names}
    groups = {n: [n] for n in names}
    for guest, host in (guests or {}).items():
        if guest in groups and host in groups and where[guest] == where[host]:
            groups[host].append(groups.pop(guest)[0])
    return groups


def spawn(out: Path, names, params: dict, env: dict, experiment: str,
          hosts: dict | None = None, guests: dict | None = None) -> dict[str, Proc]:
    """Start one process per node (a guest in its host's, ``process_groups``) with its
    generated ``--params-file`` and log, on its host (``hosts``: node -> spec, default
    local); the node takes only commands of ``experiment`` and follows this process' death
    (over ssh: the end of its session). A guest's Proc shares its host's process and log."""
    base = {**env, EXPERIMENT_ENV: experiment}
    profiles = {v for k, v in env.items() if k in PROFILE_VARS and Path(v).is_file()}
    procs = {}
    for name, group in process_groups(names, hosts, guests).items():
        host = parse_host((hosts or {}).get(name, LOCAL))
        pfiles = []
        for n in group:
            pfiles.append(out / 'params' / f'{n}.yaml')
            C.write_params_file(pfiles[-1], n, params.get(n, {}))
        log = out / 'logs' / f'{name}.log'
        cmd = [sys.executable, '-m', f'nms_nodes.nodes.{name}', '--ros-args']
        for pfile in pfiles:  # each node takes its own section
            cmd += ['--params-file', str(pfile)]
        # a node over ssh has another parent: it ends with its session instead
        node_env = {**base, PARENT_ENV: str(os.getpid())} if host.same_kernel else base
        if len(group) > 1:
            node_env = {**node_env, PROCESS_NODES_ENV: ','.join(group)}
        files = {str(f): Path(f).read_text() for f in (*pfiles, *profiles)} \
            if host.kind == 'ssh' else None
        argv, node_env = launcher(host, cmd, node_env, files, f'/tmp/nms-{experiment}')
        with open(log, 'w') as f:
            # own session: a Ctrl-C at the terminal reaches the orchestrator only, which
            # then stops the nodes in order (the stick braked to rest first)
            popen = subprocess.Popen(argv, env=node_env, stdout=f, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, start_new_session=True)
        for n in group:
            procs[n] = Proc(n, popen, log, host=host)
    return dict(sorted(procs.items(), key=lambda kv: list(names).index(kv[0])))


def exit_problems(procs: dict) -> tuple[dict, list]:
    """The nodes that ended badly once asked to shut down ({name: returncode}), and those
    their exit deadline ended (``process.exit_deadline``'s SIGALRM, its last resort when a
    hung ROS teardown holds the GIL): armed only by the shutdown, after the node's last run,
    so their work is whole; their stack is in their log."""
    hung = [n for n, p in procs.items() if p.popen.returncode == -signal.SIGALRM]
    bad = {n: p.popen.returncode for n, p in procs.items()
           if p.popen.returncode and n not in hung}
    return bad, hung


def kill_all(procs) -> None:
    """SIGINT, then SIGTERM, then SIGKILL to every process still alive."""
    for sig, wait in ((signal.SIGINT, 3.0), (signal.SIGTERM, 2.0), (signal.SIGKILL, 2.0)):
        alive = [p for p in procs if p.popen.poll() is None]
        if not alive:
            return
        for p in alive:
            try:
                os.killpg(p.popen.pid, sig)
            except ProcessLookupError:
                pass
        end = time.monotonic() + wait
        for p in alive:
            try:
                p.popen.wait(timeout=max(0.0, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
