"""A live Foxglove WebSocket bridge of the graph's topics (ROS-free; optional).

Foxglove Studio connects to ``ws://HOST:PORT`` ("Open connection" -> "Foxglove WebSocket")
and sees one channel per topic, with the topic's ROS 2 message definition as its schema
(``ros2msg``) and the raw CDR bytes as the messages (``cdr``): the bridge forwards what rclpy
hands a ``raw=True`` subscription, unchanged, so it never deserialises a message.

The server is the Foxglove SDK's (``foxglove-sdk``, import name ``foxglove``), running on its
own threads. It speaks the ``foxglove.sdk.v1`` subprotocol only (clients that offer only the
older ``foxglove.websocket.v1`` are refused) and frames each message as the Foxglove WebSocket
protocol v1 does: opcode 0x01, subscription id (uint32 LE), log time (uint64 LE, ns), payload.
Each bridge has its own SDK :class:`foxglove.Context`, so two bridges in one process (or
other users of the SDK's global context) never see each other's channels.

:meth:`FoxgloveBridge.log` only hands the bytes to the SDK: 0.1-0.2 us a call with no
client subscribed, 1-4 us with one (measured on the lab machine). A client that falls
behind loses its oldest messages (the SDK's per-client backlog of ``MESSAGE_BACKLOG``
messages); the caller never waits.
"""

from __future__ import annotations

import logging
import threading
from typing import Any, cast, TYPE_CHECKING

from nms_nodes.errors import WebError

try:
    import foxglove
    _HAVE_SDK = True
except ImportError:  # an optional dependency: the bridge says so when asked for
    _HAVE_SDK = False

if TYPE_CHECKING:
    from foxglove.websocket import ServerListener

__all__ = ['FoxgloveBridge', 'MESSAGE_BACKLOG', 'message_definition', 'SUBPROTOCOL']

SUBPROTOCOL = 'foxglove.sdk.v1'
MESSAGE_BACKLOG = 1024  # per client, the SDK's default: ~0.3 s of the graph's ~3000 msg/s
PIN = 'foxglove-sdk==0.30.3'

_TYPESTORE: Any = None


def message_definition(msg_type: str) -> str:
    """The ROS 2 message definition text (``ros2msg``: the type's fields, then each nested
    type after a ``MSG:`` separator) of ``msg_type``, e.g. ``'std_msgs/msg/String'``.

    Raises
    ------
    WebError
        ``msg_type`` is not a ROS 2 Jazzy type known to rosbags.
    """
    global _TYPESTORE
    from rosbags.typesys import get_typestore, Stores
    if _TYPESTORE is None:
        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    if msg_type not in _TYPESTORE.fielddefs:
        raise WebError(f'foxglove bridge: unknown message type {msg_type!r}')
    # ros_version=2: nested builtin_interfaces/Time stays a message (ROS 1 writes 'time')
    text, _ = _TYPESTORE.generate_msgdef(msg_type, ros_version=2)
    return text


class _Subscribers:
    """The SDK's server listener: which client subscribes to which channel (the SDK calls it
    from its own threads; a disconnect unsubscribes every channel of the client)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.by_client: dict[int, set[int]] = {}

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self.lock:
            self.by_client.setdefault(client.id, set()).add(channel.id)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        with self.lock:
            chans = self.by_client.get(client.id)
            if chans is not None:
                chans.discard(channel.id)
                if not chans:
                    del self.by_client[client.id]

    def count(self) -> int:
        with self.lock:
            return len(self.by_client)


class FoxgloveBridge:
    """A Foxglove WebSocket server (foxglove-sdk) with one channel per topic.

    Parameters
    ----------
    topics : list of (str, str)
        (topic name, ROS 2 type such as ``'std_msgs/msg/Float64MultiArray'``); the channel's
        schema is the type's message definition, its messages CDR. A topic listed twice with
        the same type is one channel.
    host : str
        Address to listen on (``'0.0.0.0'``: every interface).
    port : int
        TCP port, 0-65535 (0: one the system chooses; :meth:`start` returns it).
    name : str
        The server's name, shown by Foxglove Studio.

    Raises
    ------
    WebError
        foxglove-sdk is not installed, a type is unknown, a topic has two types, or the port
        is out of range.
    """

    def __init__(self, topics: list[tuple[str, str]], host: str = '127.0.0.1',
                 port: int = 8765, name: str = 'nms'):
        if not _HAVE_SDK:
            raise WebError(f'foxglove bridge: foxglove-sdk is not installed '
                           f'(pip install {PIN})')
        if not isinstance(port, int) or not 0 <= port <= 65535:
            raise WebError(f'foxglove bridge: port {port!r} is not in 0..65535')
        self.host, self.port, self.name = host, port, name
        _quiet_sdk_logging()
        self._context = foxglove.Context()
        self._listener = _Subscribers()
        self._lock = threading.Lock()
        self._server: Any = None
        types: dict[str, str] = {}
        schemas: dict[str, Any] = {}
        self._channels: dict[str, Any] = {}
        for topic, msg_type in topics:
            if types.setdefault(topic, msg_type) != msg_type:
                raise WebError(f'foxglove bridge: topic {topic} has two types, '
                               f'{types[topic]} and {msg_type}')
            if topic in self._channels:
                continue
            if msg_type not in schemas:
                schemas[msg_type] = foxglove.Schema(
                    name=msg_type, encoding='ros2msg',
                    data=message_definition(msg_type).encode('utf-8'))
            self._channels[topic] = foxglove.Channel(
                topic, schema=schemas[msg_type], message_encoding='cdr',
                context=self._context)
        # log() calls the SDK's channel directly: the Python wrapper's checks cost 0.2 us
        self._log = {topic: ch.base.log for topic, ch in self._channels.items()}

    @property
    def topics(self) -> list[str]:
        """The topics that have a channel."""
        return list(self._channels)

    @property
    def url(self) -> str | None:
        """``ws://host:port`` while the server runs, else None."""
        srv = self._server
        return None if srv is None else f'ws://{self.host}:{srv.port}'

    def start(self) -> int:
        """Start listening (a no-op if the server runs); returns the port.

        Raises
        ------
        WebError
            The port is in use or the host cannot be bound (one line).
        """
        with self._lock:
            if self._server is None:
                try:
                    self._server = foxglove.start_server(
                        name=self.name, host=self.host, port=self.port,
                        context=self._context, message_backlog_size=MESSAGE_BACKLOG,
                        server_listener=cast('ServerListener', self._listener))
                except (RuntimeError, OverflowError, ValueError) as exc:
                    reason = str(exc).splitlines()[0].removeprefix('FoxgloveError: ')
                    if 'in use' in reason:
                        reason = 'the port is in use'
                    raise WebError(f'foxglove bridge: cannot listen on '
                                   f'{self.host}:{self.port}: {reason}') from None
            return int(self._server.port)

    def log(self, topic: str, cdr: bytes, stamp_ns: int | None = None) -> None:
        """Forward one serialised message of ``topic`` to the subscribed clients.

        Parameters
        ----------
        topic : str
            The topic; one without a channel is ignored.
        cdr : bytes
            The message's CDR bytes, as rclpy gives them with ``raw=True`` (``bytes``).
        stamp_ns : int or None
            The log time, ns since the epoch (>= 0); None: the time of this call.

        Never blocks: the SDK queues the bytes per client and sends them from its threads
        (nothing at all without a subscriber, and before :meth:`start` or after :meth:`stop`).
        """
        log = self._log.get(topic)
        if log is not None:
            log(cdr, stamp_ns)

    def clients(self) -> int | None:
        """The number of clients subscribed to at least one channel, or None if the server
        does not run. The SDK reports subscriptions, not connections: a client connected but
        subscribed to nothing (Foxglove Studio with no panel showing a topic) is not
        counted."""
        return None if self._server is None else self._listener.count()

    def stop(self) -> None:
        """Stop the server and disconnect its clients; idempotent. The channels stay, so
        :meth:`start` may serve them again."""
        with self._lock:
            srv, self._server = self._server, None
        if srv is not None:
            srv.stop()


def _quiet_sdk_logging() -> None:
    """The SDK forwards its Rust logs to Python's ``foxglove`` loggers (a line per server
    start and stop at INFO); keep them to warnings unless someone set a level already."""
    log = logging.getLogger('foxglove')
    if log.level == logging.NOTSET:
        log.setLevel(logging.WARNING)
