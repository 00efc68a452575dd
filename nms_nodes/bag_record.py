"""``nms bag record``: record topics of a running ROS 2 graph, as ``ros2 bag record`` does.

Topics named (or, with ``-a``, every topic the graph shows that is not hidden) are
subscribed to once a publisher of theirs is discovered, with the type the graph gives, and
recorded raw (CDR, never deserialised) into a rosbag2 bag with MCAP storage by the
recorder's writer (``nms_nodes.nodes.recorder.open_bag``, chunks closed every
``FLUSH_S``: a killed recorder loses little, see ``nms bag repair``). Discovery goes on
while recording: a topic that appears later is recorded from then on. Messages are logged
at their arrival on the wall clock (rosbag2's default; ``custom_data`` ``nms.log_time:
wall_clock``). Each connection carries the QoS its publishers offered (as the graph reports
them; where it gives history and depth as unknown, an nms topic's are the contract's); the
subscription is rosbag2's adaptation: reliable and transient local only if every publisher
offers it, the contract's depth for nms topics, else ``DEPTH``.

Accounting: an nms data topic (a topic of the contract carrying records) is counted by
its records' ticks with the recorder's ``_TopicLog``: lost (gaps among the ticks received,
counted from the first tick received, so a recording started mid-run loses nothing), and
reordered records; a tick 0 after later ones starts the count of a new run. Every topic has
its message and byte counts. The counts are printed at the end and kept in the bag's
``custom_data`` (``nms.record_stats``, JSON). It ends on Ctrl-C (SIGINT) or SIGTERM, or after
``--duration`` s, and closes the bag (metadata.yaml written) in every case.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import signal
import sys
import time

from nms_nodes.errors import BagError, ConfigError

__all__ = ['add_record_command', 'record']

DEPTH = 1000          # subscription depth of a topic outside the contract
DISCOVER_S = 0.5      # period of the look for new topics while recording


def _offered(info, contract_qos):
    """A publisher's offered profile (rclpy TopicEndpointInfo.qos_profile) as rosbags Qos."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, ReliabilityPolicy
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)
    q = info.qos_profile

    def dur(d):
        ns = d.nanoseconds
        if ns >= 2 ** 63 - 1 or ns < 0:  # infinite: rmw's "unspecified" as the recorder writes
            return QosTime(0, 0)
        return QosTime(*divmod(ns, 10 ** 9))
    history = {HistoryPolicy.KEEP_LAST: QosHistory.KEEP_LAST,
               HistoryPolicy.KEEP_ALL: QosHistory.KEEP_ALL}.get(q.history, QosHistory.UNKNOWN)
    depth = q.depth
    if history == QosHistory.UNKNOWN and contract_qos is not None:
        history, depth = QosHistory.KEEP_LAST, contract_qos.depth
    return Qos(
        history, depth,
        {ReliabilityPolicy.RELIABLE: QosReliability.RELIABLE,
         ReliabilityPolicy.BEST_EFFORT: QosReliability.BEST_EFFORT}.get(
            q.reliability, QosReliability.UNKNOWN),
        {DurabilityPolicy.VOLATILE: QosDurability.VOLATILE,
         DurabilityPolicy.TRANSIENT_LOCAL: QosDurability.TRANSIENT_LOCAL}.get(
            q.durability, QosDurability.UNKNOWN),
        dur(q.deadline), dur(q.lifespan),
        {LivelinessPolicy.AUTOMATIC: QosLiveliness.AUTOMATIC,
         LivelinessPolicy.MANUAL_BY_TOPIC: QosLiveliness.MANUAL_BY_TOPIC}.get(
            q.liveliness, QosLiveliness.UNKNOWN),
        dur(q.liveliness_lease_duration), bool(q.avoid_ros_namespace_conventions))


def _subscription_qos(infos, contract_qos):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    reliable = all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
    latched = all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=contract_qos.depth if contract_qos is not None else DEPTH,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def _topic_log():
    """The recorder's tick accounting for a recording of unknown extent (see the module
    docstring): counted from the first tick received, a tick 0 starts a new run."""
    from nms_nodes.nodes.recorder import _TopicLog

    class OpenLog(_TopicLog):
        def __init__(self):
            super().__init__(planned=2 ** 62)
            self.runs = 0

        def add(self, tick: int, now: int):
            if self.count == 0 and tick > 0:
                self.next_tick = tick
            elif tick == 0 and self.next_tick > 1:
                self.next_tick = 0
                self.runs += 1
            super().add(tick, now)

        def as_dict(self):
            d = super().as_dict()
            return {k: d[k] for k in ('count', 'messages', 'lost', 'reordered', 'bytes',
                                      'wall_rate_hz')} | {'runs': self.runs + 1}
    return OpenLog()


def _default_out() -> Path:
    return Path(time.strftime('rosbag2_%Y_%m_%d-%H_%M_%S'))


def record(out=None, topics=(), all_topics: bool = False, duration: float | None = None,
           domain_id: int | None = None, echo=print) -> dict:
    """Record ``topics`` (or every topic, ``all_topics``) of the graph on ``domain_id`` into
    the bag ``out`` (a directory that must not exist; default ``rosbag2_<date>-<time>``)
    until Ctrl-C / SIGTERM or ``duration`` s.

    Returns
    -------
    dict
        ``{'bag': path, 'wall_s': s recorded, 'topics': {topic: {'type', 'messages',
        'bytes'[, 'records': tick accounting of an nms data topic]}}}``.
    """
    from rosbags.typesys import get_typestore, Stores
    from nms_msgs_py.cdr import records
    from nms_msgs_py.contract import topic_by_name
    from nms_nodes.errors import CdrError
    from nms_nodes.nodes.recorder import FLUSH_S, flush_bag, open_bag
    from nms_nodes.ros_cli import GraphSession, message_type
    if not topics and not all_topics:
        raise ConfigError('bag record: name the topics to record, or -a for all of them')
    if topics and all_topics:
        raise ConfigError('bag record: give topics or -a, not both')
    if duration is not None and not duration > 0:
        raise ConfigError(f'--duration {duration:g}: must be > 0 (s)')
    out = Path(out) if out else _default_out()
    if out.exists():
        raise BagError(f'{out}: exists; bag record writes a new bag directory')
    if not out.parent.is_dir():
        raise BagError(f'{out}: directory {out.parent} does not exist')
    wanted = {n if n.startswith('/') else '/' + n for n in topics}
    typestore = get_typestore(Stores.ROS2_JAZZY)
    stats: dict[str, dict] = {}
    logs = {}
    skipped: dict[str, str] = {}

    def contract(name):
        try:
            return topic_by_name(name)
        except KeyError:
            return None

    stop = {'why': None}

    def on_term(signum, frame):
        stop['why'] = 'SIGTERM'
    try:
        old_term = signal.signal(signal.SIGTERM, on_term)
    except ValueError:  # not the main thread: Ctrl-C and --duration only
        old_term = None
    with GraphSession(domain_id) as g:
        try:
            writer = open_bag(out)
        except Exception as exc:
            raise BagError(f'{out}: cannot create the bag: {exc}')
        writer.set_custom_data('nms.log_time', 'wall_clock')
        conns, subs = {}, {}

        def subscribe(name, types):
            if len(types) != 1:
                skipped[name] = f'{len(types)} types on the graph ({", ".join(types)})'
                return
            type_str = types[0]
            if type_str not in typestore.types:
                skipped[name] = f'type {type_str} unknown to the bag writer'
                return
            try:
                cls = message_type(type_str)
            except ConfigError as exc:
                skipped[name] = str(exc)
                return
            infos = g.node.get_publishers_info_by_topic(name)
            tp = contract(name)
            cq = tp.qos if tp is not None else None
            conns[name] = writer.add_connection(
                name, type_str, typestore=typestore,
                offered_qos_profiles=[_offered(i, cq) for i in infos])
            stats[name] = {'type': type_str, 'messages': 0, 'bytes': 0}
            layout = tp.layout if tp is not None and type_str == tp.msg_type else None
            if layout is not None:
                logs[name] = _topic_log()
            conn, st, log = conns[name], stats[name], logs.get(name)

            def cb(raw: bytes):
                now = time.time_ns()
                writer.write(conn, now, raw)
                st['messages'] += 1
                st['bytes'] += len(raw)
                if log is not None:
                    try:
                        ticks = records(raw, layout.label, layout.size)[:, 0]
                    except CdrError:
                        ticks = (-1,)
                    log.bytes += len(raw)
                    log.messages += 1
                    for tick in ticks:
                        log.add(int(tick), now)
            subs[name] = g.node.create_subscription(cls, name, cb,
                                                    _subscription_qos(infos, cq), raw=True)

        def discover():
            for name, types in g.node.get_topic_names_and_types():
                if name in conns or name in skipped:
                    continue
                if all_topics:
                    if any(part.startswith('_') for part in name.split('/')):
                        continue
                elif name not in wanted:
                    continue
                if g.node.get_publishers_info_by_topic(name):
                    subscribe(name, sorted(types))

        t0 = time.monotonic()
        last_flush = last_look = 0.0
        announced: set[str] = set()
        try:
            while stop['why'] is None:
                now = time.monotonic()
                if duration is not None and now - t0 >= duration:
                    stop['why'] = f'{duration:g} s'
                    break
                if now - last_look >= DISCOVER_S:
                    last_look = now
                    discover()
                    for name in sorted(set(conns) - announced):
                        print(f'recording {name} ({stats[name]["type"]})', file=sys.stderr)
                    for name in sorted(set(skipped) - announced):
                        print(f'nms bag record: not recording {name}: {skipped[name]}',
                              file=sys.stderr)
                    announced |= set(conns) | set(skipped)
                if now - last_flush >= FLUSH_S:
                    last_flush = now
                    flush_bag(writer)
                g.ex.spin_once(timeout_sec=0.02)
        except KeyboardInterrupt:
            stop['why'] = 'Ctrl-C'
        finally:
            if old_term is not None:
                signal.signal(signal.SIGTERM, old_term)
            for name, log in logs.items():
                stats[name]['records'] = log.as_dict()
            wall = time.monotonic() - t0
            writer.set_custom_data('nms.record_stats', json.dumps(stats))
            for sub in subs.values():
                g.node.destroy_subscription(sub)
            writer.close()
    result = {'bag': out, 'wall_s': wall, 'topics': stats, 'skipped': skipped,
              'stopped': stop['why']}
    missing = sorted(wanted - set(stats) - set(skipped))
    echo(f'recorded {sum(s["messages"] for s in stats.values())} messages on {len(stats)} '
         f'topics in {wall:.1f} s to {out} (stopped: {stop["why"]})')
    for name, st in sorted(stats.items()):
        line = f'  {name}: {st["messages"]} messages, {st["bytes"]} bytes'
        r = st.get('records')
        if r is not None:
            line += f'; {r["count"]} records, {r["lost"]} lost, {r["reordered"]} reordered'
        echo(line)
    for name in missing:
        echo(f'  {name}: no publisher seen; nothing recorded')
    return result


# --------------------------------------------------------------------------------- CLI
def _record_cmd(args) -> int:
    record(args.output, args.topics, all_topics=args.all, duration=args.duration,
           domain_id=args.domain_id)
    return 0


def add_record_command(bsub: argparse._SubParsersAction) -> None:
    """``nms bag record`` under ``nms bag``'s sub-commands."""
    p = bsub.add_parser(
        'record', help='record topics of a running graph to rosbag2/MCAP (as ros2 bag record)',
        description='Record the named topics (or all, -a) of the graph on a ROS domain into a '
        'new rosbag2 bag with MCAP storage, raw, on the wall clock, with the offered QoS; nms '
        'data topics with loss accounting by their ticks. Ends on Ctrl-C or after --duration '
        's and closes the bag.')
    p.add_argument('topics', nargs='*', metavar='TOPIC', help='topics to record')
    p.add_argument('-a', '--all', action='store_true', help='every topic (not hidden ones), '
                   'also those that appear while recording')
    p.add_argument('-o', '--output', help='the bag directory to create (default '
                   'rosbag2_<date>-<time>)')
    # no -d: ros2 bag record's -d splits the bag (--max-bag-duration), and a user of ros2
    # typing it would otherwise get a recording that stops
    p.add_argument('--duration', type=float, default=None, metavar='S',
                   help='stop after S s (default: until Ctrl-C); bags are not split')
    p.add_argument('--domain-id', type=int, default=None,
                   help='ROS domain (default: ROS_DOMAIN_ID or 0)')
    p.set_defaults(func=_record_cmd)
