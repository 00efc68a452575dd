"""``nms bag play``: republish a bag into a live ROS 2 graph, as ``ros2 bag play`` does.

The messages go out as recorded (raw CDR, never deserialised), in log-time order, each on a
publisher of its topic's type with the QoS the bag recorded it offered with
(``offered_qos_profiles``; rosbag2's adaptation of several: reliable and transient-local only
where every publisher offered it), on ``--domain-id`` (default ``ROS_DOMAIN_ID`` or 0) from a
hidden node as ``nms topic`` uses (:class:`nms_nodes.ros_cli.GraphSession`).

Pacing: message ``i`` goes out ``(t_i - t_0) / rate`` s of wall clock after the first, ``t``
its log time (a lock-step run's simulated time, a real-time run's wall clock, see
``nms_nodes.nodes.recorder``). ``--rate 0`` (or ``max``) sends them unpaced, in bursts of
``BURST`` messages with a 1 ms pause between (a burst of more than the shared-memory
transport's port queue, 512 samples, is dropped at the reader and only repaired by DDS
reliability on its next heartbeat, up to 3 s later), and every ``3/4 depth`` messages a
reliable publisher waits until its readers have acknowledged what it sent, so that no
sample is overwritten in its history before it was delivered (a wait that can take up to
a heartbeat period: Fast DDS acknowledges on its heartbeats). An acknowledged sample is in
the reader's queue, not yet taken: a subscriber whose callback is slower than the player by
more than its queue depth (4000 for nms data topics) still drops, as with ``ros2 bag
play``. Before the first message
the player waits up to ``--wait-for-subscribers`` s for a subscriber on every topic (a
volatile topic's messages before discovery are lost), then plays regardless, or with
``--require-subscribers`` stops with an error (the orchestrator's replay). At the end it
waits for every reliable publisher's messages to be acknowledged before the node goes.

``--clock [HZ]`` publishes ``/clock`` (``rosgraph_msgs/msg/Clock``, the playback's bag time)
at HZ (default 100) of wall clock, or at every 1 / HZ s of bag time at ``--rate max``, for
nodes with ``use_sim_time``; the bag's own ``/clock`` (a lock-step bag's) is then not
played. Without it a recorded ``/clock`` is played like any topic.
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys
import time

from nms_nodes.errors import BagError, ConfigError, GraphError

__all__ = ['add_play_command', 'parse_rate', 'parse_remaps', 'play', 'qos_from_bag']

WAIT_S = 3.0          # default wait for subscribers (discovery takes 0.25 or 2.3 s here)
ACK_TIMEOUT_S = 30.0  # longest wait for the acknowledgements of one batch / at the end
BURST = 64            # --rate max: messages between 1 ms pauses (see the docstring)
CLOCK_HZ = 100.0
CLOCK_TYPE = 'rosgraph_msgs/msg/Clock'


def parse_rate(text) -> float:
    """``--rate``: a factor > 0 of the recorded pace, or 0 / ``max``: as fast as acknowledged
    (returned as 0.0)."""
    if isinstance(text, str) and text.strip().lower() == 'max':
        return 0.0
    try:
        rate = float(text)
    except (TypeError, ValueError):
        raise ConfigError(f'--rate {text!r}: not a number (a factor of the recorded pace, '
                          f'or 0 / max)')
    if not rate >= 0.0 or rate == float('inf'):
        raise ConfigError(f'--rate {text!r}: must be a finite factor >= 0 (0 or max: as fast '
                          f'as the subscribers take them)')
    return rate


def parse_remaps(items) -> dict[str, str]:
    """``FROM:=TO`` pairs (absolute topic names; a name without ``/`` gets one)."""
    out: dict[str, str] = {}
    for item in items or ():
        src, sep, dst = item.partition(':=')
        if not sep or not src.strip() or not dst.strip():
            raise ConfigError(f'--remap {item!r}: expected FROM:=TO, e.g. '
                              f'/nms/arm/state:=/replay/arm/state')
        out[_absolute(src.strip())] = _absolute(dst.strip())
    return out


def _absolute(name: str) -> str:
    return name if name.startswith('/') else '/' + name


def qos_from_bag(profiles, default_depth: int = 10):
    """The rclpy QoSProfile to replay a connection offered with ``profiles`` (rosbags
    ``Qos`` tuples): rosbag2's adaptation of several offers; none: reliable, volatile,
    keep last ``default_depth``."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rosbags.interfaces import QosDurability, QosHistory, QosReliability
    profiles = list(profiles or ())
    if not profiles:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=default_depth,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
    reliable = all(q.reliability == QosReliability.RELIABLE for q in profiles)
    latched = all(q.durability == QosDurability.TRANSIENT_LOCAL for q in profiles)
    keep_all = all(q.history == QosHistory.KEEP_ALL for q in profiles)
    depth = max((q.depth for q in profiles), default=0) or default_depth
    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL if keep_all else HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def _open(path: Path):
    from nms_nodes.bag import _reader  # the bag tools' one-line errors for what is no bag
    return _reader(path)


class _Out:
    """One played topic: its publisher, its batch count for acknowledgements."""

    def __init__(self, pub, qos, name: str):
        self.pub, self.name, self.count, self.sent = pub, name, 0, 0
        from rclpy.qos import ReliabilityPolicy
        self.reliable = qos.reliability == ReliabilityPolicy.RELIABLE
        self.batch = max(1, qos.depth * 3 // 4)


def play(path, *, rate: float = 1.0, topics=None, remap=None, loop: bool = False,
         clock_hz: float | None = None, domain_id: int | None = None,
         wait_s: float = WAIT_S, require_subscribers: bool = False, echo=print) -> dict:
    """Play the bag at ``path`` into the graph on ``domain_id``.

    Parameters
    ----------
    path : path of the bag (a directory with metadata.yaml)
    rate : float
        Factor of the recorded pace (1: as recorded); 0: as fast as acknowledged.
    topics : iterable of str, optional
        Play only these topics of the bag (BagError for one it does not have).
    remap : dict, optional
        {recorded topic: topic to publish it on}.
    loop : bool
        Start again at the end, until interrupted (Ctrl-C).
    clock_hz : float, optional
        Publish /clock at this rate (see the module docstring).
    domain_id : int, optional
        ROS domain (default ROS_DOMAIN_ID or 0).
    wait_s : float
        Longest wait for a subscriber on every topic before the first message (s).
    require_subscribers : bool
        A topic without a subscriber after ``wait_s`` is a GraphError, not played into the
        void.

    Returns
    -------
    dict
        ``{'messages': {published topic: messages sent}, 'passes': completed passes,
        'wall_s': s playing, 'bag_s': the span of the messages played (s of log time),
        'interrupted': bool}``.
    """
    path = Path(path)
    remap = dict(remap or {})
    if clock_hz is not None and not clock_hz > 0:
        raise ConfigError(f'--clock {clock_hz}: must be a rate > 0 (Hz)')
    reader = _open(path)
    try:
        conns = list(reader.connections)
        have = sorted({c.topic for c in conns})
        if topics:
            wanted = {_absolute(t) for t in topics}
            missing = sorted(wanted - set(have))
            if missing:
                raise BagError(f'{path}: no topic {missing[0]} in this bag (it has '
                               f'{", ".join(have)})')
            conns = [c for c in conns if c.topic in wanted]
        if clock_hz is not None:  # ours replaces the recorded one
            conns = [c for c in conns if c.topic != '/clock']
        unknown = sorted(set(remap) - {c.topic for c in conns})
        if unknown:
            raise ConfigError(f'--remap {unknown[0]}:=...: the bag plays no topic '
                              f'{unknown[0]}')
        if not conns:
            raise BagError(f'{path}: nothing to play (no topics)')
        return _play(path, reader, conns, rate, remap, loop, clock_hz, domain_id, wait_s,
                     require_subscribers, echo)
    finally:
        reader.close()


def _play(path, reader, conns, rate, remap, loop, clock_hz, domain_id, wait_s, require,
          echo):
    from rclpy.duration import Duration
    from nms_nodes.ros_cli import GraphSession, message_type
    by_topic: dict[str, list] = {}
    for c in conns:
        by_topic.setdefault(c.topic, []).append(c)
    types = {}
    for topic, cs in by_topic.items():
        kinds = sorted({c.msgtype for c in cs})
        if len(kinds) > 1:
            raise BagError(f'{path}: {topic} is recorded with {len(kinds)} types '
                           f'({", ".join(kinds)}): play it with --topics apart from the others')
        types[topic] = message_type(kinds[0])
    clock_cls = message_type(CLOCK_TYPE) if clock_hz is not None else None
    stats = {'messages': {}, 'passes': 0, 'wall_s': 0.0, 'bag_s': 0.0, 'interrupted': False}
    with GraphSession(domain_id) as g:
        outs = {}
        for topic, cs in by_topic.items():
            qos = qos_from_bag([q for c in cs for q in c.ext.offered_qos_profiles])
            name = remap.get(topic, topic)
            outs[topic] = _Out(g.node.create_publisher(types[topic], name, qos), qos, name)
            stats['messages'][name] = 0
        clock_pub = None
        if clock_cls is not None:
            from rclpy.qos import QoSProfile, ReliabilityPolicy
            clock_pub = g.node.create_publisher(clock_cls, '/clock', QoSProfile(
                depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
        if wait_s > 0:
            g.wait(lambda: all(o.pub.get_subscription_count() for o in outs.values()), wait_s)
            alone = [o.name for o in outs.values() if not o.pub.get_subscription_count()]
            if alone and require:
                raise GraphError(f'no subscriber on {", ".join(alone)} after {wait_s:g} s '
                                 f'(--require-subscribers)')
            if alone:
                print(f'nms bag play: no subscriber on {", ".join(alone)} after {wait_s:g} s; '
                      f'playing regardless', file=sys.stderr)
        ack = Duration(seconds=ACK_TIMEOUT_S)
        w_start = time.monotonic()
        try:
            while True:
                first, last = _one_pass(reader, conns, outs, rate, clock_pub, clock_hz, ack,
                                        stats)
                stats['passes'] += 1
                stats['bag_s'] = max(stats['bag_s'], (last - first) * 1e-9)
                if not loop:
                    break
        except KeyboardInterrupt:
            stats['interrupted'] = True
        finally:
            stats['wall_s'] = time.monotonic() - w_start
            for o in outs.values():
                if o.reliable:
                    o.pub.wait_for_all_acked(ack)
        for o in outs.values():
            stats['messages'][o.name] = o.sent
    n = sum(stats['messages'].values())
    how = 'as fast as acknowledged' if rate == 0 else f'at rate {rate:g}'
    echo(f'played {n} messages on {len(outs)} topics from {path} {how}: '
         f'{stats["bag_s"]:.3f} s of the bag in {stats["wall_s"]:.3f} s'
         + (f', {stats["passes"]} passes' if loop else '')
         + (' (interrupted)' if stats['interrupted'] else ''))
    return stats


def _one_pass(reader, conns, outs, rate, clock_pub, clock_hz, ack, stats):
    """Play every message once; (first, last) log time (ns)."""
    t0 = None
    t = burst = 0
    w0 = time.monotonic()
    next_clock = None
    step = round(1e9 / clock_hz) if clock_hz else None
    for conn, t, raw in reader.messages(connections=conns):
        if t0 is None:
            t0, next_clock = t, t
        if rate > 0:
            due = w0 + (t - t0) * 1e-9 / rate
            while True:
                now = time.monotonic()
                if clock_pub is not None:  # /clock at clock_hz of wall clock meanwhile
                    bag_now = t0 + int((now - w0) * rate * 1e9)
                    if bag_now >= next_clock:
                        _clock(clock_pub, min(bag_now, t))
                        next_clock = bag_now + int(rate * 1e9 / clock_hz)
                if now >= due:
                    break
                wake = due if clock_pub is None else min(
                    due, w0 + (next_clock - t0) * 1e-9 / rate)
                time.sleep(max(0.0, min(wake - now, 0.05)))
        elif clock_pub is not None and t >= next_clock:
            _clock(clock_pub, t)
            next_clock = t + step
        o = outs[conn.topic]
        o.pub.publish(bytes(raw))
        o.sent += 1
        o.count += 1
        if rate == 0:
            burst += 1
            if burst >= BURST:
                burst = 0
                time.sleep(0.001)
            if o.reliable and o.count >= o.batch:
                o.count = 0
                o.pub.wait_for_all_acked(ack)
    if clock_pub is not None and t0 is not None:
        _clock(clock_pub, t)
    return (t0 or 0), t


def _clock(pub, t_ns: int):
    from builtin_interfaces.msg import Time
    from rosgraph_msgs.msg import Clock
    sec, nsec = divmod(int(t_ns), 10 ** 9)
    pub.publish(Clock(clock=Time(sec=sec, nanosec=nsec)))


# --------------------------------------------------------------------------------- CLI
def _play_cmd(args) -> int:
    play(Path(args.bag), rate=parse_rate(args.rate), topics=args.topics,
         remap=parse_remaps(args.remap), loop=args.loop, clock_hz=args.clock,
         domain_id=args.domain_id, wait_s=args.wait_for_subscribers,
         require_subscribers=args.require_subscribers)
    return 0


def add_play_command(bsub: argparse._SubParsersAction) -> None:
    """``nms bag play`` under ``nms bag``'s sub-commands."""
    p = bsub.add_parser(
        'play', help='republish a bag into a running graph (as ros2 bag play)',
        description='Republish the messages of a bag into the graph on a ROS domain, raw, in '
        'log-time order, paced by their log times at --rate, with the QoS the bag recorded. '
        "A lock-step run's bag is logged on its simulated time, so --rate 1 plays it at the "
        'pace of the simulation.')
    p.add_argument('bag', help='a bag (a directory with metadata.yaml)')
    p.add_argument('-r', '--rate', default='1', help='factor of the recorded pace (default 1); '
                   '0 or max: as fast as the subscribers acknowledge')
    p.add_argument('--topics', nargs='+', metavar='TOPIC', help='play only these topics')
    p.add_argument('--remap', nargs='+', default=[], metavar='FROM:=TO',
                   help='publish a recorded topic under another name')
    p.add_argument('-l', '--loop', action='store_true', help='play again at the end, until '
                   'Ctrl-C')
    p.add_argument('--clock', type=float, nargs='?', const=CLOCK_HZ, default=None,
                   metavar='HZ', help='publish /clock with the bag time at HZ (default '
                   f'{CLOCK_HZ:g}) instead of playing a recorded /clock')
    p.add_argument('--wait-for-subscribers', type=float, default=WAIT_S, metavar='S',
                   help='wait up to S s for a subscriber on every topic before the first '
                   f'message (default {WAIT_S:g}; 0: do not wait)')
    p.add_argument('--require-subscribers', action='store_true',
                   help='a topic still without a subscriber after the wait is an error '
                   '(default: play regardless)')
    p.add_argument('--domain-id', type=int, default=None,
                   help='ROS domain (default: ROS_DOMAIN_ID or 0)')
    p.set_defaults(func=_play_cmd)
