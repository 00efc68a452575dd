"""``nms node|topic|param|service``: what users reach for in the ``ros2`` CLI (not on PyPI),
for any running ROS 2 graph on a chosen domain.

The commands and their output follow ros2cli's (``ros2 topic hz`` prints ``average rate:
500.012`` and ``min: ... max: ... std dev: ... window: ...``, ``ros2 param get`` prints
``Double value is: 500.0``, ...). As ros2's, the lists, infos and parameter calls are
answered by a graph daemon (``nms_nodes.ros_daemon``: one participant per domain that stays
joined, started by the first such command, ``nms daemon stop`` ends it), in well under a
second. With ``--no-daemon`` (or ``NMS_DAEMON=0``), and for the streams:

- the command starts its own DDS participant (a hidden node ``_nms_cli_<pid>``) on
  ``--domain-id`` (default ``ROS_DOMAIN_ID`` or 0), with ``ROS_AUTOMATIC_DISCOVERY_RANGE=
  LOCALHOST`` unless the environment sets it;
- discovery of the other participants is spread over up to about 3 s on these machines
  (0.25 s or 2.3 s each): listings (``node list``, ``topic list``, ``service list``, ``topic
  info``) look for ``--spin-time`` (3.5 s, counted from the participant's start: the
  daemon's is long past) before they answer; a command about one node, topic or service
  goes on as soon as it is seen and gives up after ``--timeout`` (5 s) with one line saying
  what was not found;
- streaming commands (``echo``, ``hz``, ``bw``) run until Ctrl-C, or for ``--duration`` s
  or (``echo``) ``--times`` messages; ``echo --once`` and ``--times`` give up once the topic
  has had no publisher for ``--timeout`` s.

nms' record topics (``std_msgs/msg/Float64MultiArray`` whose ``layout.dim[0].label`` names a
layout of :data:`nms_msgs_py.LAYOUTS`) are echoed as named fields with their units from the
contract: one YAML document per record (units as comments, so that the output stays YAML),
``--csv`` rows under a header ``name [unit]``, ``--raw`` the plain message. ``topic pub`` and
``service call`` take YAML values like ros2's and set them on the message recursively
(``rosidl_runtime_py`` is not available from PyPI).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import math
import os
import sys
import threading
import time
from typing import Any, Callable

from nms_msgs_py import ALL_DATA_TOPICS
from nms_nodes.errors import ConfigError, GraphError, NmsError, ParamError

__all__ = ['add_commands', 'GraphSession', 'message_to_dict', 'message_type',
           'record_layout', 'service_type', 'set_message_fields']

DEFAULT_TIMEOUT = 5.0     # s: longest wait for one node/topic/service to be discovered
DEFAULT_SPIN_TIME = 3.5   # s: a listing's look at the graph (discovery took up to 3.0 s)
TRUNCATE = 128            # array elements shown by echo, as ros2 echo's --truncate-length


# --- the participant ----------------------------------------------------------------------

def resolve_domain(domain_id: int | None) -> int:
    """``--domain-id``, else ``ROS_DOMAIN_ID``, else 0; one line if it is no ROS domain."""
    if domain_id is None:
        text = os.environ.get('ROS_DOMAIN_ID', '').strip() or '0'
        if not text.isdigit() or not 0 <= int(text) <= 232:
            raise ConfigError(f'ROS_DOMAIN_ID={text!r}: not a ROS domain (0..232)')
        domain_id = int(text)
    if not 0 <= domain_id <= 232:
        raise ConfigError(f'--domain-id {domain_id}: not a ROS domain (0..232)')
    return domain_id


_SHARED: list = []  # the graph daemon's session, while it runs a command (ros_daemon)


@contextlib.contextmanager
def shared_session(session):
    """Within: commands on ``session``'s domain use it instead of a participant of their
    own (the graph daemon)."""
    _SHARED.append(session)
    try:
        yield session
    finally:
        _SHARED.pop()


def _session(domain_id: int | None):
    """The session a command runs on: the daemon's, else a new one (closed after)."""
    if _SHARED and _SHARED[-1].domain_id == resolve_domain(domain_id):
        return contextlib.nullcontext(_SHARED[-1])
    return GraphSession(domain_id)


class GraphSession:
    """A hidden rclpy node on ``domain_id`` with its own context and executor.

    Parameters
    ----------
    domain_id : int
        ROS domain (0..232).
    """

    def __init__(self, domain_id: int | None = None, name: str | None = None):
        domain_id = resolve_domain(domain_id)
        os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        self.domain_id = domain_id
        self.rclpy = rclpy
        self.ctx = rclpy.Context()
        # no rclpy signal handler: Ctrl-C raises KeyboardInterrupt in the spin loop
        # args=[]: the command's own arguments are not rcl's (a FROM:=TO would be a remap)
        rclpy.init(args=[], context=self.ctx, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name or f'_nms_cli_{os.getpid()}', context=self.ctx,
                                      start_parameter_services=False)
        self.clients: dict[str, Any] = {}  # service clients by service name, made once
        # SingleThreadedExecutor: spin_once of the EventsExecutor does not deliver service
        # responses reliably; 500 Hz of raw messages is well within this one's reach
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.t0 = time.monotonic()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    #: how long :meth:`close` waits for the participant to go (s)
    CLOSE_TIMEOUT_S = 5.0

    def close(self):
        """Destroy the node and shut the context down, waiting at most
        :data:`CLOSE_TIMEOUT_S`: deleting a Fast DDS participant can hang inside rmw while
        another participant of the process is busy (seen once in 10 CI runs, a foreign
        node spinning beside the command), and a command that has done its work must still
        end. A participant left behind is reported on stderr and goes with the process."""
        failed: list[BaseException] = []

        def _close():
            try:
                try:
                    self.ex.remove_node(self.node)
                    self.node.destroy_node()
                finally:
                    self.rclpy.try_shutdown(context=self.ctx)
            except BaseException as exc:  # re-raised on the caller's thread
                failed.append(exc)
        t = threading.Thread(target=_close, name='nms-cli-close', daemon=True)
        t.start()
        t.join(self.CLOSE_TIMEOUT_S)
        if t.is_alive():
            print(f'nms: the ROS participant did not close within {self.CLOSE_TIMEOUT_S:g} s '
                  '(inside Fast DDS); left to the process exit', file=sys.stderr)
        elif failed:
            raise failed[0]

    def spin(self, seconds: float):
        """Run callbacks for ``seconds``."""
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            self.ex.spin_once(timeout_sec=min(left, 0.05))

    def wait(self, cond: Callable[[], Any], timeout: float):
        """Spin until ``cond()`` is truthy (returned) or ``timeout`` s pass (None)."""
        end = time.monotonic() + timeout
        while True:
            got = cond()
            if got:
                return got
            if time.monotonic() >= end:
                return None
            self.ex.spin_once(timeout_sec=0.02)

    def settle(self, spin_time: float):
        """Spin until ``spin_time`` s after the session started (a listing's look)."""
        self.spin(self.t0 + spin_time - time.monotonic())

    # graph queries ---------------------------------------------------------------------

    def node_names(self, hidden: bool = False) -> list[str]:
        names = [_join(ns, n) for n, ns in self.node.get_node_names_and_namespaces()]
        return sorted({n for n in names if hidden or not _hidden(n)})

    def topics(self, hidden: bool = False) -> dict[str, list[str]]:
        return {n: t for n, t in sorted(self.node.get_topic_names_and_types())
                if hidden or not _hidden(n)}

    def services(self, hidden: bool = False) -> dict[str, list[str]]:
        return {n: t for n, t in sorted(self.node.get_service_names_and_types())
                if hidden or not _hidden(n)}

    def server_types(self, service: str) -> list[str]:
        """Types of the servers of ``service`` (clients, ours too, have theirs)."""
        types: set[str] = set()
        for n, ns in self.node.get_node_names_and_namespaces():
            try:
                servers = self.node.get_service_names_and_types_by_node(n, ns)
            except Exception:  # the node left in between (rclpy raises NodeNameNonExistentError)
                continue
            types.update(t for s, ts in servers if s == service for t in ts)
        return sorted(types)

    def find_node(self, name: str, timeout: float) -> tuple[str, str]:
        """(name, namespace) of the node ``name`` ('/ns/name' or 'name'), once discovered."""
        full = _absolute(name)

        def found():
            return next(((n, ns) for n, ns in self.node.get_node_names_and_namespaces()
                         if _join(ns, n) == full), None)
        got = self.wait(found, timeout)
        if got is None:
            raise GraphError(f'node {full} not found on ROS domain {self.domain_id} '
                           f'(waited {timeout:g} s)')
        return got

    def find_topic(self, name: str, timeout: float) -> list[str]:
        """Types of topic ``name`` once a publisher or subscription of it is discovered."""
        full = _absolute(name)
        got = self.wait(lambda: dict(self.node.get_topic_names_and_types()).get(full), timeout)
        if not got:
            raise GraphError(f'topic {full} not found on ROS domain {self.domain_id} '
                           f'(waited {timeout:g} s)')
        return got

    def find_publishers(self, name: str, timeout: float) -> list[str]:
        """Types of topic ``name`` once one of its publishers is discovered."""
        full = _absolute(name)
        got = self.wait(lambda: self.node.get_publishers_info_by_topic(full), timeout)
        if not got:
            raise GraphError(f'topic {full}: no publisher on ROS domain {self.domain_id} '
                           f'(waited {timeout:g} s)')
        return sorted({i.topic_type for i in got})


def _join(ns: str, name: str) -> str:
    return (ns.rstrip('/') + '/' + name) if ns else '/' + name


def _absolute(name: str) -> str:
    return name if name.startswith('/') else '/' + name


def _hidden(name: str) -> bool:
    return any(part.startswith('_') for part in name.split('/'))


# --- interface types -----------------------------------------------------------------------

def _interface(type_str: str, kind: str):
    parts = type_str.strip().split('/')
    if len(parts) == 2:
        parts = [parts[0], kind, parts[1]]
    if len(parts) != 3 or parts[1] != kind or not all(parts):
        raise ConfigError(f'{kind} type {type_str!r}: expected pkg/{kind}/Name')
    try:
        cls = getattr(importlib.import_module(f'{parts[0]}.{kind}'), parts[2])
    except (ImportError, AttributeError):
        raise ConfigError(f'{kind} type {type_str!r} is not installed in this Python')
    return cls


def message_type(type_str: str):
    """The message class of ``pkg/msg/Name`` (or ``pkg/Name``); ConfigError if unknown."""
    return _interface(type_str, 'msg')


def service_type(type_str: str):
    """The service class of ``pkg/srv/Name`` (or ``pkg/Name``); ConfigError if unknown."""
    return _interface(type_str, 'srv')


def _type_name(cls) -> str:
    mod = cls.__module__.split('.')
    return f'{mod[0]}/{mod[1]}/{cls.__name__}'


# --- YAML values -> message ----------------------------------------------------------------

_FLOATS = ('float', 'double', 'long double')
_INTS = ('char', 'int8', 'uint8', 'int16', 'uint16', 'int32', 'uint32', 'int64', 'uint64')
# the generated setters check ranges only with ROS_PYTHON_CHECK_FIELDS set: checked here
_INT_RANGES = {f'{u}int{b}': ((0, 2 ** b - 1) if u else (-2 ** (b - 1), 2 ** (b - 1) - 1))
               for u in ('', 'u') for b in (8, 16, 32, 64)}


def _convert(value, slot, where: str):
    """``value`` (from YAML) as the Python value of a field of rosidl type ``slot``."""
    from rosidl_parser import definition as D
    if isinstance(slot, D.NamespacedType):
        cls = getattr(importlib.import_module('.'.join(slot.namespaces)), slot.name)
        msg = cls()
        if value is not None:
            set_message_fields(msg, value, where)
        return msg
    if isinstance(slot, D.AbstractNestedType):  # arrays and sequences
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f'{where}: expected a list, got {value!r}')
        if isinstance(slot, D.Array) and len(value) != slot.size:
            raise ConfigError(f'{where}: expected {slot.size} values, got {len(value)}')
        if isinstance(slot, D.BoundedSequence) and len(value) > slot.maximum_size:
            raise ConfigError(f'{where}: at most {slot.maximum_size} values, got {len(value)}')
        items = [_convert(v, slot.value_type, f'{where}[{i}]') for i, v in enumerate(value)]
        if isinstance(slot.value_type, D.BasicType) and \
                slot.value_type.typename in ('octet', 'byte'):
            return [bytes([b]) if isinstance(b, int) else b for b in items]
        return items
    if isinstance(slot, D.AbstractGenericString):
        text = '' if value is None else str(value)
        if getattr(slot, 'maximum_size', None) is not None and len(text) > slot.maximum_size:
            raise ConfigError(f'{where}: at most {slot.maximum_size} characters, got '
                              f'{len(text)}')
        return text
    if isinstance(slot, D.BasicType):
        t = slot.typename
        try:
            if t in _FLOATS:
                return float(value)
            if t == 'boolean':
                if not isinstance(value, bool):
                    raise ValueError
                return value
            if t in ('octet', 'byte'):
                return bytes([int(value)]) if not isinstance(value, bytes) else value
            if t in _INTS:
                if isinstance(value, bool) or (isinstance(value, float)
                                               and not value.is_integer()):
                    raise ValueError
                lo, hi = _INT_RANGES.get(t, (-math.inf, math.inf))
                if not lo <= int(value) <= hi:
                    raise ConfigError(f'{where}: {value!r} is out of range for {t} '
                                      f'[{lo}, {hi}]')
                return int(value)
        except ConfigError:
            raise
        except (TypeError, ValueError):
            raise ConfigError(f'{where}: {value!r} is not a valid {t}')
    raise ConfigError(f'{where}: fields of type {slot!r} cannot be set')


def set_message_fields(msg, values, where: str | None = None) -> None:
    """Set the fields of ``msg`` from ``values`` (a dict from YAML), recursively.

    Unnamed fields keep their defaults; an unknown field, a wrong type or a value out of its
    range is a :class:`~nms_nodes.errors.ConfigError` naming the field. Where ROS'
    ``rosidl_runtime_py`` is installed (a sourced ROS; not on PyPI), its setter is used.
    """
    where = where or _type_name(type(msg))
    if values is None:
        return
    try:
        from rosidl_runtime_py import set_message_fields as ros_setter
    except ImportError:
        ros_setter = None
    if ros_setter is not None and where == _type_name(type(msg)):
        try:
            ros_setter(msg, values)
        except Exception as exc:  # it raises AttributeError, TypeError, ValueError, ...
            reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise ConfigError(f'{where}: {values!r} rejected ({reason})')
        return
    if not isinstance(values, dict):
        raise ConfigError(f'{where}: expected a mapping of field names to values, got '
                          f'{values!r}')
    fields = msg.get_fields_and_field_types()
    slots = dict(zip(fields, type(msg).SLOT_TYPES))
    for key, value in values.items():
        if key not in fields:
            raise ConfigError(f'{where} has no field {key!r} (fields: '
                              f'{", ".join(fields) or "none"})')
        converted = _convert(value, slots[key], f'{where}.{key}')
        try:
            setattr(msg, key, converted)
        except (AssertionError, TypeError, ValueError) as exc:
            reason = str(exc).splitlines()[0] if str(exc) else 'invalid value'
            raise ConfigError(f'{where}.{key}: {value!r} rejected ({reason})')


def _yaml_values(text: str | None, what: str):
    import yaml
    if text is None or not text.strip():
        return {}
    try:
        values = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f'{what}: not YAML: {str(exc).splitlines()[0]}')
    return {} if values is None else values


# --- message -> YAML / CSV ------------------------------------------------------------------

def message_to_dict(msg, truncate: int | None = TRUNCATE) -> dict:
    """Fields of ``msg`` as plain Python (dicts, lists, numbers, strings), in order; arrays
    longer than ``truncate`` end with ``'...'`` as in ros2 echo."""
    return {k: _plain(getattr(msg, k), truncate) for k in msg.get_fields_and_field_types()}


def _plain(v, truncate):
    if hasattr(v, 'get_fields_and_field_types'):
        return message_to_dict(v, truncate)
    if isinstance(v, (bytes, bytearray)):
        v = list(v)
    if hasattr(v, 'tolist'):
        v = v.tolist()
    if isinstance(v, (list, tuple)) or type(v).__name__ == 'array':
        items = [_plain(x, truncate) for x in v]
        if truncate is not None and len(items) > truncate:
            items = items[:truncate] + ['...']
        return items
    return v


def _yaml_dump(d: dict) -> str:
    import yaml
    return yaml.safe_dump(d, sort_keys=False, allow_unicode=True, default_flow_style=False)


def _flatten(v) -> list:
    if isinstance(v, dict):
        return [x for item in v.values() for x in _flatten(item)]
    if isinstance(v, list):
        return [x for item in v for x in _flatten(item)]
    return [v]


def _csv_cell(v) -> str:
    s = repr(v) if isinstance(v, float) else str(v)
    return f'"{s}"' if any(c in s for c in ',"\n') else s


# --- nms records -----------------------------------------------------------------------------

def record_layout(raw: bytes):
    """The contract's layout of a serialised Float64MultiArray record message, or None."""
    from nms_msgs_py import LAYOUTS
    from nms_msgs_py.cdr import multiarray_header
    try:
        label, _, _ = multiarray_header(raw)
    except NmsError:
        return None
    return LAYOUTS.get(label)


def _value(name: str, v: float) -> str:
    if name == 'tick' and float(v).is_integer():
        return str(int(v))
    return repr(float(v))


def _record_yaml(layout, rec, i: int, n: int) -> str:
    head = f'# {layout.label}' + (f' record {i + 1}/{n}' if n > 1 else '')
    lines = [head] + [f'{f.name}: {_value(f.name, v)}' + (f'  # {f.unit}' if f.unit != '1'
                                                            else '')
                      for f, v in zip(layout.fields, rec)]
    return '\n'.join(lines) + '\n---'


def _record_csv_header(layout) -> str:
    return ','.join(_csv_cell(f'{f.name} [{f.unit}]') for f in layout.fields)


def _record_csv_row(layout, rec) -> str:
    return ','.join(_value(f.name, v) for f, v in zip(layout.fields, rec))


# --- shared options ---------------------------------------------------------------------------

def _common(p: argparse.ArgumentParser, spin: bool = False, hidden: bool = False,
            timeout: bool = True) -> None:
    p.add_argument('--domain-id', type=int, default=None,
                   help='ROS domain (default: ROS_DOMAIN_ID or 0)')
    p.add_argument('--no-daemon', action='store_true',
                   help="a participant of its own, not the graph daemon's (nms daemon; "
                   'NMS_DAEMON=0 too); streams always have their own')
    if timeout:  # a list looks at the graph for --spin-time and names nothing to wait for
        p.add_argument('--timeout', type=float, default=DEFAULT_TIMEOUT,
                       help='longest wait for discovery of the node, topic or service named '
                       f'(s, default {DEFAULT_TIMEOUT:g})')
    if spin:
        p.add_argument('--spin-time', type=float, default=DEFAULT_SPIN_TIME,
                       help='how long to look at the graph before answering: discovery of '
                       f'each participant takes 0.25 or 2.3 s (s, default {DEFAULT_SPIN_TIME:g})')
    if hidden:
        p.add_argument('-a', '--include-hidden', action='store_true',
                       help='also hidden nodes, topics and services (a name part starting '
                       '"_")')


def _qos_args(p: argparse.ArgumentParser, publisher: bool = False) -> None:
    p.add_argument('--qos-reliability', choices=('system_default', 'reliable', 'best_effort'),
                   help='default: reliable' if publisher else
                   "default: best_effort on nms's data topics (a viewer must not cost the "
                   "loop a repair), else the publishers' (reliable if all are)")
    p.add_argument('--qos-durability', choices=('system_default', 'volatile',
                                                'transient_local'),
                   help='default: volatile' if publisher else
                   "default: the publishers' (transient_local if all are)")
    p.add_argument('--qos-depth', type=int, default=None, help='queue depth (default 100)')


def _qos(args, publishers=(), viewer: bool = False) -> Any:
    """Profile from the --qos-* options; unset ones follow ``publishers`` like ros2's, but
    a ``viewer`` of the loop's data is best effort (``VIEWER_QOS``: a reliable reader that
    is stopped, then resumes, makes the stick's writer repair every sample it missed)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    if args.qos_depth is not None and args.qos_depth < 1:
        raise ConfigError(f'--qos-depth {args.qos_depth}: must be at least 1')
    rel = args.qos_reliability
    if rel is None and viewer:
        rel = 'best_effort'
    if rel is None:
        rel = 'reliable' if publishers and all(
            p.qos_profile.reliability == ReliabilityPolicy.RELIABLE for p in publishers) \
            else 'best_effort' if publishers else 'reliable'
    dur = args.qos_durability
    if dur is None:
        dur = 'transient_local' if publishers and all(
            p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
            for p in publishers) else 'volatile'
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=args.qos_depth or 100,
                      reliability=getattr(ReliabilityPolicy, rel.upper()),
                      durability=getattr(DurabilityPolicy, dur.upper()))


def _positive(kind):
    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f'{text!r} is not a number')
        if not v > 0:
            raise argparse.ArgumentTypeError(f'{text!r} must be positive')
        return v
    return parse


def _out(text: str = '') -> None:
    print(text, flush=True)


def _command(func: Callable[[Any], int]) -> Callable[[Any], int]:
    """``func`` as a sub-command: a reader that went away (``| head``) ends it quietly."""
    def run(args) -> int:
        try:
            return func(args)
        except BrokenPipeError:
            # later writes (and the interpreter's final flush) must not fail again
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return 0
    run.__name__ = run.__qualname__ = func.__name__
    run.__doc__ = func.__doc__
    return run


# --- node ------------------------------------------------------------------------------------

def _node_list(args) -> int:
    with _session(args.domain_id) as g:
        g.settle(args.spin_time)
        names = g.node_names(args.include_hidden)
    if args.count_nodes:
        _out(str(len(names)))
    for n in [] if args.count_nodes else names:
        _out(n)
    return 0


def _node_info(args) -> int:
    from rclpy.action import (get_action_client_names_and_types_by_node,
                              get_action_server_names_and_types_by_node)
    with _session(args.domain_id) as g:
        name, ns = g.find_node(args.node, args.timeout)
        nd = g.node

        def look():
            return (nd.get_subscriber_names_and_types_by_node(name, ns),
                    nd.get_publisher_names_and_types_by_node(name, ns),
                    nd.get_service_names_and_types_by_node(name, ns),
                    nd.get_client_names_and_types_by_node(name, ns),
                    get_action_server_names_and_types_by_node(nd, name, ns),
                    get_action_client_names_and_types_by_node(nd, name, ns))
        # the node's endpoints come with its participant; wait until they stop changing
        seen, stable_since = look(), time.monotonic()
        while time.monotonic() - stable_since < 0.5:
            g.spin(0.1)
            now = look()
            if now != seen:
                seen, stable_since = now, time.monotonic()
    _out(_join(ns, name))
    for title, items in zip(('Subscribers', 'Publishers', 'Service Servers', 'Service Clients',
                             'Action Servers', 'Action Clients'), seen):
        _out(f'  {title}:')
        for topic, types in sorted(items):
            if args.include_hidden or not _hidden(topic):
                _out(f'    {topic}: {", ".join(types)}')
    return 0


# --- topic -----------------------------------------------------------------------------------

def _topic_list(args) -> int:
    with _session(args.domain_id) as g:
        g.settle(args.spin_time)
        topics = g.topics(args.include_hidden)
        counts = {t: (g.node.count_publishers(t), g.node.count_subscribers(t))
                  for t in topics}
    if args.count_topics:
        _out(str(len(topics)))
        return 0
    if args.verbose:
        for i, what in enumerate(('publisher', 'subscriber')):
            _out(('Published' if i == 0 else 'Subscribed') + ' topics:')
            for t, types in topics.items():
                if counts[t][i]:
                    c = counts[t][i]
                    _out(f' * {t} [{", ".join(types)}] {c} {what}{"s" if c > 1 else ""}')
            _out()
        return 0
    for t, types in topics.items():
        _out(t + (f' [{", ".join(types)}]' if args.show_types else ''))
    return 0


def _topic_info(args) -> int:
    with _session(args.domain_id) as g:
        types = g.find_topic(args.topic, args.timeout)
        g.settle(args.spin_time)  # the counts need every participant, not the first one
        name = _absolute(args.topic)
        types = dict(g.node.get_topic_names_and_types()).get(name, types)
        pubs = g.node.get_publishers_info_by_topic(name)
        subs = [s for s in g.node.get_subscriptions_info_by_topic(name)
                if args.include_hidden or not _hidden(_join(s.node_namespace, s.node_name))]
    end = '\n\n' if args.verbose else '\n'
    print(f'Type: {types[0] if len(types) == 1 else ", ".join(types)}', end=end)
    print(f'Publisher count: {len(pubs)}', end=end)
    for info in pubs if args.verbose else ():
        print(info, end=end)
    print(f'Subscription count: {len(subs)}', end=end)
    for info in subs if args.verbose else ():
        print(info, end=end)
    sys.stdout.flush()
    return 0


class _Stream:
    """Counts messages of a raw subscription and says when a streaming command ends."""

    def __init__(self, args):
        self.duration = getattr(args, 'duration', None)
        self.times = getattr(args, 'times', None)
        self.n = 0
        self.t_start = time.monotonic()

    def done(self) -> bool:
        return (self.times is not None and self.n >= self.times) or (
            self.duration is not None and time.monotonic() - self.t_start >= self.duration)


def _run_stream(g: GraphSession, stream: _Stream, every: float | None = None,
                tick: Callable[[], None] | None = None, watch: tuple[str, float] | None = None
                ) -> int:
    """Spin until ``stream`` is done or Ctrl-C, calling ``tick`` every ``every`` s.

    ``watch = (topic, timeout)``: give up (GraphError) once the topic has had no publisher for
    ``timeout`` s, so that ``echo --once`` of a graph that ended does not wait forever.
    """
    from rclpy.executors import ExternalShutdownException
    next_tick = time.monotonic() + (every or 0.0)
    last_publisher = time.monotonic()
    try:
        while not stream.done():
            g.ex.spin_once(timeout_sec=0.05)
            now = time.monotonic()
            if tick is not None and now >= next_tick:
                tick()
                next_tick += every
            if watch is not None:
                if g.node.count_publishers(watch[0]):
                    last_publisher = now
                elif now - last_publisher > watch[1]:
                    raise GraphError(f'topic {watch[0]}: no publisher left on ROS domain '
                                   f'{g.domain_id} for {watch[1]:g} s, after {stream.n} '
                                   'message(s)')
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    return 0


def _topic_echo(args) -> int:
    if args.times is not None and args.times < 1:
        raise ConfigError(f'--times {args.times}: must be at least 1')
    from rclpy.serialization import deserialize_message
    if args.once:
        args.times = 1
    with _session(args.domain_id) as g:
        name = _absolute(args.topic)
        types = g.find_publishers(name, args.timeout)
        cls = message_type(types[0])
        pubs = g.node.get_publishers_info_by_topic(name)
        stream = _Stream(args)
        header = {}

        def show(raw: bytes):
            layout = None if args.raw else record_layout(raw)
            if layout is not None:
                from nms_msgs_py.cdr import records
                recs = records(raw, layout.label, layout.size)
                if args.csv:
                    if header.get(layout.label) is None:
                        header[layout.label] = True
                        _out(_record_csv_header(layout))
                    for rec in recs:
                        _out(_record_csv_row(layout, rec))
                else:
                    for i, rec in enumerate(recs):
                        _out(_record_yaml(layout, rec, i, len(recs)))
            else:
                msg = deserialize_message(raw, cls)
                if args.csv:
                    _out(','.join(_csv_cell(v) for v in _flatten(message_to_dict(msg, None))))
                else:
                    _out(_yaml_dump(message_to_dict(msg)) + '---')

        def callback(raw):
            if stream.done():
                return
            stream.n += 1
            show(raw)
        viewer = name in {tp.name for tp in ALL_DATA_TOPICS}
        g.node.create_subscription(cls, name, callback, _qos(args, pubs, viewer), raw=True)
        return _run_stream(g, stream, watch=None if args.times is None else
                           (name, args.timeout))


def _hz_line(deltas: list[float]) -> str | None:
    """ros2 topic hz's report of the arrival intervals ``deltas`` (s)."""
    if not deltas:
        return None
    n = len(deltas)
    mean = sum(deltas) / n
    std = math.sqrt(sum((d - mean) ** 2 for d in deltas) / n)
    rate = 1.0 / mean if mean > 0 else 0.0
    return (f'average rate: {rate:.3f}\n\tmin: {min(deltas):.3f}s max: {max(deltas):.3f}s '
            f'std dev: {std:.5f}s window: {n}')


def _best_effort(depth: int = 1000):
    # as ros2 hz/bw: best effort, which costs a real-time publisher nothing; a deep queue so
    # that a slow spin does not drop (which would read as a lower rate)
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.BEST_EFFORT)


def _topic_hz(args) -> int:
    """ros2 topic hz's report of the publishing rate, from the time each message was
    published (its ``source_timestamp``, the writer's stamp), not the time the executor got
    round to it: a callback served late, then a backlog at once, read as 706 Hz for a 500 Hz
    topic; the reader's reception stamps still read 508-516 Hz when the first samples came
    in a burst after the reader joined. A message lost on the way leaves its gap (as in
    ros2's). With ``--window N`` the first report waits until N intervals are in; by default
    it comes after a second, as ros2's does."""
    from collections import deque
    window = args.window or 10000
    with _session(args.domain_id) as g:
        name = _absolute(args.topic)
        cls = message_type(g.find_publishers(name, args.timeout)[0])
        deltas: deque = deque(maxlen=window)
        last: list = []
        stream = _Stream(args)

        def callback(_raw, info):
            now = (info.get('source_timestamp') or info.get('received_timestamp')
                   or time.time_ns())
            if last:
                if now > last[0]:  # a reordered stamp (two publishers) is skipped
                    deltas.append((now - last[0]) * 1e-9)
                    last[0] = now
            else:
                last.append(now)
            stream.n += 1
        printed = [0]

        def report():
            if args.window is not None and len(deltas) < window:
                return  # the window asked for is not full yet
            if stream.n != printed[0] and (line := _hz_line(list(deltas))):
                printed[0] = stream.n
                _out(line)
        g.node.create_subscription(cls, name, callback, _best_effort(), raw=True)
        _out(f'Subscribed to [{name}]')
        _run_stream(g, stream, 1.0, report)
        if args.duration is not None:
            report()
    return 0


def _bw_line(times: list[int], sizes: list[int]) -> str | None:
    """ros2 topic bw's report of messages of ``sizes`` (B) received at ``times`` (ns): the
    bytes after the first over the window's own span (its first to its last reception),
    so that an executor that served the window late does not lower the rate."""
    if len(times) < 2 or times[-1] <= times[0]:
        return None
    total = sum(sizes)
    bps = (total - sizes[0]) / ((times[-1] - times[0]) * 1e-9)
    unit = (lambda x: f'{x:.0f} B') if bps < 1000 else \
        (lambda x: f'{x / 1000:.2f} KB') if bps < 1e6 else (lambda x: f'{x / 1e6:.2f} MB')
    return (f'{unit(bps)}/s from {len(times)} messages\n\tMessage size mean: '
            f'{unit(total / len(times))} min: {unit(min(sizes))} max: {unit(max(sizes))}')


def _topic_bw(args) -> int:
    """ros2 topic bw's report, from the time each message reached this process's DDS
    reader (``received_timestamp``): the bandwidth the reader took in."""
    from collections import deque
    with _session(args.domain_id) as g:
        name = _absolute(args.topic)
        cls = message_type(g.find_publishers(name, args.timeout)[0])
        times: deque = deque(maxlen=args.window)
        sizes: deque = deque(maxlen=args.window)
        stream = _Stream(args)

        def callback(raw, info):
            times.append(info.get('received_timestamp') or time.time_ns())
            sizes.append(len(raw))
            stream.n += 1

        def report():
            line = _bw_line(list(times), list(sizes))
            if line:
                _out(line)
        g.node.create_subscription(cls, name, callback, _best_effort(), raw=True)
        _out(f'Subscribed to [{name}]')
        _run_stream(g, stream, 1.0, report)
        if args.duration is not None:
            report()  # what arrived since the last report
    return 0


def _topic_pub(args) -> int:
    cls = message_type(args.type)
    msg = cls()
    set_message_fields(msg, _yaml_values(args.values, 'VALUES'))
    if args.once:
        args.times = 1
    if args.times is not None and args.times < 1:
        raise ConfigError(f'--times {args.times}: must be at least 1')
    with _session(args.domain_id) as g:
        name = _absolute(args.topic)
        qos = _qos(args)
        pub = g.node.create_publisher(cls, name, qos)
        if args.times is not None:
            # as ros2 pub --times: the first message goes out once a subscription matched
            if not g.wait(lambda: pub.get_subscription_count() > 0, args.timeout):
                raise GraphError(f'topic {name}: no subscription matched on ROS domain '
                               f'{g.domain_id} (waited {args.timeout:g} s); nothing published')
        _out('publisher: beginning loop')
        stream = _Stream(args)
        period = 1.0 / args.rate
        next_t = time.monotonic()
        from rclpy.executors import ExternalShutdownException
        try:
            while args.times is None or stream.n < args.times:
                g.spin(max(0.0, next_t - time.monotonic()))
                stream.n += 1
                _out(f'publishing #{stream.n}: {msg!r}\n')
                pub.publish(msg)
                next_t += period
            if qos.reliability.name == 'RELIABLE':
                pub.wait_for_all_acked(_duration(args.timeout))
            g.spin(0.1)  # as ros2 pub's --keep-alive
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
    return 0


def _duration(seconds: float):
    from rclpy.duration import Duration
    return Duration(nanoseconds=int(seconds * 1e9))


# --- param -----------------------------------------------------------------------------------

class _ParamClient:
    """Calls of the standard parameter services of one node (rcl_interfaces)."""

    def __init__(self, g: GraphSession, node: str, timeout: float):
        from rcl_interfaces import srv
        self.g, self.timeout, self.srv = g, timeout, srv
        name, ns = g.find_node(node, timeout)
        self.node = _join(ns, name)
        self.clients = g.clients  # the session's: a daemon makes each client once

    def call(self, service: str, **fields):
        kind = {'list_parameters': 'ListParameters', 'get_parameters': 'GetParameters',
                'set_parameters': 'SetParameters',
                'describe_parameters': 'DescribeParameters'}[service]
        cls = getattr(self.srv, kind)
        key = f'{self.node}/{service}'
        client = self.clients.get(key)
        if client is None:
            client = self.clients[key] = self.g.node.create_client(cls, key)
        if not self.g.wait(client.service_is_ready, self.timeout):
            raise GraphError(f'node {self.node} offers no {service} service on ROS domain '
                           f'{self.g.domain_id} (waited {self.timeout:g} s)')
        req = cls.Request()
        for k, v in fields.items():
            setattr(req, k, v)
        future = client.call_async(req)
        if not self.g.wait(future.done, self.timeout):
            raise GraphError(f'{self.node}/{service}: no response within {self.timeout:g} s')
        return future.result()

    def names(self) -> list[str]:
        return sorted(self.call('list_parameters').result.names)

    def describe(self, names: list[str]):
        return self.call('describe_parameters', names=names).descriptors

    def get(self, names: list[str]):
        return self.call('get_parameters', names=names).values


def _py_value(pvalue):
    from rclpy.parameter import parameter_value_to_python
    v = parameter_value_to_python(pvalue)
    return v.tolist() if hasattr(v, 'tolist') else list(v) if type(v).__name__ == 'array' \
        else v


_LABELS = {1: 'Boolean value is:', 2: 'Integer value is:', 3: 'Double value is:',
           4: 'String value is:', 5: 'Byte values are:', 6: 'Boolean values are:',
           7: 'Integer values are:', 8: 'Double values are:', 9: 'String values are:'}
_TYPE_NAMES = {0: 'not set', 1: 'boolean', 2: 'integer', 3: 'double', 4: 'string',
               5: 'byte array', 6: 'boolean array', 7: 'integer array', 8: 'double array',
               9: 'string array'}


def _param_list(args) -> int:
    with _session(args.domain_id) as g:
        pc = _ParamClient(g, args.node, args.timeout)
        names = pc.names()
        types = [d.type for d in pc.describe(names)] if args.param_type and names else []
    for i, n in enumerate(names):
        _out(f'  {n}' + (f' (type: {_TYPE_NAMES.get(types[i], types[i])})' if types else ''))
    return 0


def _param_get(args) -> int:
    with _session(args.domain_id) as g:
        pc = _ParamClient(g, args.node, args.timeout)
        values = pc.get([args.name])
    if not values or values[0].type == 0:
        raise ParamError(f'{pc.node}: parameter {args.name!r} is not set')
    v = _py_value(values[0])
    _out(str(v) if args.hide_type else f'{_LABELS[values[0].type]} {v}')
    return 0


def _param_set(args) -> int:
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rclpy.parameter import get_parameter_value
    value = get_parameter_value(args.value)
    with _session(args.domain_id) as g:
        pc = _ParamClient(g, args.node, args.timeout)
        desc = pc.describe([args.name])
        declared = desc[0].type if desc else ParameterType.PARAMETER_NOT_SET
        # '500' for a double parameter means 500.0, as a user writes it
        if declared == ParameterType.PARAMETER_DOUBLE and \
                value.type == ParameterType.PARAMETER_INTEGER:
            value = ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                   double_value=float(value.integer_value))
        elif declared == ParameterType.PARAMETER_DOUBLE_ARRAY and \
                value.type == ParameterType.PARAMETER_INTEGER_ARRAY:
            value = ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY,
                                   double_array_value=[float(x) for x in
                                                       value.integer_array_value])
        res = pc.call('set_parameters', parameters=[Parameter(name=args.name, value=value)])
    result = res.results[0] if res.results else None
    if result is None or not result.successful:
        reason = (result.reason if result is not None else '') or 'refused'
        err = ParamError(f'{pc.node}: setting parameter {args.name!r} to {args.value} failed: '
                         + ' '.join(reason.split()))
        err.key = args.name
        raise err
    _out('Set parameter successful')
    return 0


def _param_dump(args) -> int:
    with _session(args.domain_id) as g:
        pc = _ParamClient(g, args.node, args.timeout)
        names = pc.names()
        values = pc.get(names) if names else []
    params: dict = {}
    for n, v in zip(names, values):
        node = params
        *parents, leaf = n.split('.')  # ros2 param dump nests dotted names
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = _py_value(v)
    _out(_yaml_dump({pc.node: {'ros__parameters': params}}).rstrip('\n'))
    return 0


# --- service ---------------------------------------------------------------------------------

def _service_list(args) -> int:
    with _session(args.domain_id) as g:
        g.settle(args.spin_time)
        services = g.services(args.include_hidden)
    if args.count_services:
        _out(str(len(services)))
        return 0
    for s, types in services.items():
        _out(s + (f' [{", ".join(types)}]' if args.show_types else ''))
    return 0


def _service_call(args) -> int:
    cls = service_type(args.type)
    req = cls.Request()
    set_message_fields(req, _yaml_values(args.values, 'VALUES'))
    with _session(args.domain_id) as g:
        name = _absolute(args.service)
        client = g.node.create_client(cls, name)
        want, other, looked = _type_name(cls), [], [0.0]

        def ready_or_other():
            # a client of another type never matches: look for the servers' types too
            if client.service_is_ready():
                return True
            if time.monotonic() - looked[0] > 0.2:
                looked[0] = time.monotonic()
                other[:] = [t for t in g.server_types(name) if t != want]
            return bool(other)
        g.wait(ready_or_other, args.timeout)
        if not client.service_is_ready():
            if other:
                raise ConfigError(f'service {name} is a {", ".join(other)}, not a {want}')
            raise GraphError(f'service {name} not found on ROS domain {g.domain_id} '
                           f'(waited {args.timeout:g} s)')
        _out(f'requester: making request: {req!r}\n')
        future = client.call_async(req)
        if not g.wait(future.done, args.timeout):
            raise GraphError(f'service {name}: no response within {args.timeout:g} s')
        _out(f'response:\n{future.result()!r}\n')
    return 0


# --- the parsers -----------------------------------------------------------------------------

def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``node``, ``topic``, ``param`` and ``service`` to nms' sub-commands."""
    n = sub.add_parser('node', help='nodes of a running ROS 2 graph (as ros2 node)')
    ns = n.add_subparsers(dest='node_command', required=True)
    p = ns.add_parser('list', help='names of the nodes')
    _common(p, spin=True, hidden=True, timeout=False)
    p.add_argument('-c', '--count-nodes', action='store_true', help='only their number')
    p.set_defaults(func=_command(_node_list))
    p = ns.add_parser('info', help="a node's subscribers, publishers, services and actions")
    p.add_argument('node', help='node name (/ns/name or name)')
    _common(p, hidden=True)
    p.set_defaults(func=_command(_node_info))

    t = sub.add_parser('topic', help='topics of a running ROS 2 graph (as ros2 topic)')
    ts = t.add_subparsers(dest='topic_command', required=True)
    p = ts.add_parser('list', help='names of the topics')
    _common(p, spin=True, hidden=True, timeout=False)
    p.add_argument('-t', '--show-types', action='store_true', help='with their types')
    p.add_argument('-c', '--count-topics', action='store_true', help='only their number')
    p.add_argument('-v', '--verbose', action='store_true',
                   help='published and subscribed topics with their endpoint counts')
    p.set_defaults(func=_command(_topic_list))
    p = ts.add_parser('info', help='type, publisher and subscription counts of a topic')
    p.add_argument('topic')
    _common(p, spin=True, hidden=True)
    p.add_argument('-v', '--verbose', action='store_true',
                   help="each endpoint's node, type, GID and QoS")
    p.set_defaults(func=_command(_topic_info))
    p = ts.add_parser('echo', help="print a topic's messages; nms records with field names "
                      'and units')
    p.add_argument('topic')
    _common(p)
    p.add_argument('--once', action='store_true', help='the first message, then exit')
    p.add_argument('--times', type=int, help='stop after this many messages')
    p.add_argument('--duration', type=_positive(float), help='stop after this many seconds')
    p.add_argument('--csv', action='store_true',
                   help='comma-separated values; nms records under a header "name [unit]"')
    p.add_argument('--raw', action='store_true',
                   help='nms records as the plain Float64MultiArray (layout and data)')
    _qos_args(p)
    p.set_defaults(func=_command(_topic_echo))
    p = ts.add_parser('hz', help='rate of a topic (arrival times at this process)')
    p.add_argument('topic')
    _common(p)
    p.add_argument('-w', '--window', type=_positive(int), default=None,
                   help='intervals averaged over; the first report waits until they are '
                   'in (default: 10000, a report a second from the first second on)')
    p.add_argument('--duration', type=_positive(float),
                   help='stop after this many seconds (default: until Ctrl-C)')
    p.set_defaults(func=_command(_topic_hz))
    p = ts.add_parser('bw', help='bandwidth used by a topic')
    p.add_argument('topic')
    _common(p)
    p.add_argument('-w', '--window', type=_positive(int), default=100,
                   help='messages averaged over (default 100)')
    p.add_argument('--duration', type=_positive(float),
                   help='stop after this many seconds (default: until Ctrl-C)')
    p.set_defaults(func=_command(_topic_bw))
    p = ts.add_parser('pub', help='publish a message given in YAML')
    p.add_argument('topic')
    p.add_argument('type', help='message type, e.g. std_msgs/msg/String')
    p.add_argument('values', nargs='?', default='{}',
                   help="field values in YAML, e.g. \"{data: 'hello'}\" (default {})")
    _common(p)
    how = p.add_mutually_exclusive_group()
    how.add_argument('-1', '--once', action='store_true',
                     help='publish once (after a subscription matched), then exit')
    how.add_argument('-t', '--times', type=int,
                     help='publish this many times (after a subscription matched), then exit')
    p.add_argument('-r', '--rate', type=_positive(float), default=1.0,
                   help='publishing rate (Hz, default 1)')
    _qos_args(p, publisher=True)
    p.set_defaults(func=_command(_topic_pub))

    m = sub.add_parser('param', help="a running node's parameters (as ros2 param)")
    ms = m.add_subparsers(dest='param_command', required=True)
    p = ms.add_parser('list', help="names of a node's parameters")
    p.add_argument('node')
    _common(p)
    p.add_argument('--param-type', action='store_true', help='with their types')
    p.set_defaults(func=_command(_param_list))
    p = ms.add_parser('get', help='value of a parameter')
    p.add_argument('node')
    p.add_argument('name')
    _common(p)
    p.add_argument('--hide-type', action='store_true', help='the value only')
    p.set_defaults(func=_command(_param_get))
    p = ms.add_parser('set', help='set a parameter (refused for read-only ones)')
    p.add_argument('node')
    p.add_argument('name')
    p.add_argument('value', help='the value in YAML (true, 3, 2.5, text, [1, 2])')
    _common(p)
    p.set_defaults(func=_command(_param_set))
    p = ms.add_parser('dump', help="a node's parameters as a --params-file YAML")
    p.add_argument('node')
    _common(p)
    p.set_defaults(func=_command(_param_dump))

    s = sub.add_parser('service', help='services of a running ROS 2 graph (as ros2 service)')
    ss = s.add_subparsers(dest='service_command', required=True)
    p = ss.add_parser('list', help='names of the services')
    _common(p, spin=True, hidden=True, timeout=False)
    p.add_argument('-t', '--show-types', action='store_true', help='with their types')
    p.add_argument('-c', '--count-services', action='store_true', help='only their number')
    p.set_defaults(func=_command(_service_list))
    p = ss.add_parser('call', help='call a service with a request given in YAML')
    p.add_argument('service')
    p.add_argument('type', help='service type, e.g. std_srvs/srv/SetBool')
    p.add_argument('values', nargs='?', default='{}', help='request fields in YAML '
                   '(default {})')
    _common(p)
    p.set_defaults(func=_command(_service_call))
