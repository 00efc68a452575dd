"""A small web server for the subject's displays: registered pages, static files and JSON
WebSocket channels, on its own asyncio loop in a daemon thread (ROS-free).

The callers (an rclpy node, a test) live in other threads: :meth:`WebServer.broadcast` and
:meth:`WebServer.send` only encode the message and hand it to the server's loop, so they
never block. Each client has its own send queue; a client whose backlog (queued plus the
socket's unsent bytes) exceeds ``max_backlog_bytes`` misses messages (counted in
:attr:`WebServer.skipped`) instead of growing memory or stalling the others.

Every channel answers the page's clock-sync pings at once, from the server thread:
``{"type": "ping", "t_page": x}`` -> ``{"type": "pong", "t_page": x, "t_server": time.time()}``.

A server with a ``token`` (the experimenter's view: its commands run the session) serves its
pages and channels only to a request that carries it, as Jupyter does: in the address
(``?token=...``, :meth:`WebServer.url` adds it), after which the page's cookie (this port's,
``SameSite=Strict``: a page of another site cannot use it) carries it for the page's
WebSocket; anything else gets 403. Static files (scripts, styles) hold no secret and need no
token.
"""

from __future__ import annotations

import asyncio
from collections import deque
from collections.abc import Callable
import errno
import hmac
import itertools
import json
import logging
import math
from pathlib import Path
import socket
import threading
import time
from typing import Any

from aiohttp import web, WSMsgType

from nms_nodes.errors import WebError

__all__ = ['listen', 'WebError', 'WebServer']

_log = logging.getLogger(__name__)

MAX_BACKLOG_BYTES = 256 * 1024  # per client: ~0.5 s of 500 Hz samples of ~1 kB

OnMessage = Callable[[int, dict], None]
OnConnect = Callable[[int], list[dict] | None]


def _plain(o: Any) -> Any:
    """JSON for numpy scalars and arrays (``json.dumps(default=...)``)."""
    if hasattr(o, 'tolist'):
        return o.tolist()
    raise TypeError(f'{type(o).__name__} is not JSON serialisable')


def _finite(o: Any) -> Any:
    """``o`` with non-finite floats as None (JSON has no NaN; the page's parser rejects it)."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    if hasattr(o, 'tolist'):
        return _finite(o.tolist())
    return o


def encode(msg: dict) -> str:
    """Compact JSON of ``msg``; NaN and infinities become null."""
    try:
        return json.dumps(msg, separators=(',', ':'), allow_nan=False, default=_plain)
    except ValueError:
        return json.dumps(_finite(msg), separators=(',', ':'), allow_nan=False,
                          default=_plain)


class _Client:
    """One WebSocket connection: its queue and the task that drains it."""

    def __init__(self, cid: int, ws: web.WebSocketResponse, request: web.Request):
        self.id = cid
        self.ws = ws
        self.request = request
        self.queue: deque[str] = deque()
        self.queued = 0  # bytes (characters) in the queue
        self.wake = asyncio.Event()
        self.task: asyncio.Task | None = None

    def backlog(self) -> int:
        tr = self.request.transport
        return self.queued + (tr.get_write_buffer_size() if tr is not None else 0)

    def put(self, data: str, first: bool = False) -> None:
        if first:
            self.queue.appendleft(data)
        else:
            self.queue.append(data)
        self.queued += len(data)
        self.wake.set()

    async def pump(self) -> None:
        while True:
            while self.queue:
                data = self.queue.popleft()
                self.queued -= len(data)
                await self.ws.send_str(data)
            self.wake.clear()
            await self.wake.wait()


class _Channel:
    def __init__(self, on_message: OnMessage | None, on_connect: OnConnect | None):
        self.on_message = on_message
        self.on_connect = on_connect
        self.clients: dict[int, _Client] = {}


def listen(host: str, port: int, key: str = 'port') -> socket.socket:
    """A non-blocking TCP socket listening on ``host:port`` (0: a free port), or
    :class:`WebError` in one line naming ``key``, the setting that gave the port (the node
    serves with it; the orchestrator checks a port with it before any process starts)."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except OSError as exc:
        raise WebError(f'{key}={port}: host {host!r}: {exc.strerror or exc}') from None
    family, kind, proto, _, addr = infos[0]
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT after a restart
    try:
        sock.bind(addr)
        sock.listen(64)
    except OSError as exc:
        sock.close()
        why = 'already in use' if exc.errno == errno.EADDRINUSE else exc.strerror or str(exc)
        raise WebError(f'{key}={port}: cannot serve on {host}:{port} ({why}); choose '
                       'another port') from None
    sock.setblocking(False)
    return sock


class WebServer:
    """aiohttp app on its own asyncio loop in a daemon thread: pages and WebSocket channels.

    Parameters
    ----------
    host : str
        Address to listen on ('127.0.0.1': this machine only; '0.0.0.0': a display on
        another machine).
    port : int
        TCP port; 0 picks a free one (see :meth:`start`).
    max_backlog_bytes : int
        A client with more than this many bytes unsent misses further messages.
    key : str
        The setting that gave the port, for the one line of an error.
    token : str, optional
        Pages and channels only for requests that carry it (see the module docstring).

    Pages, static directories and channels may be registered before or after :meth:`start`.
    """

    def __init__(self, host: str = '127.0.0.1', port: int = 0, *,
                 max_backlog_bytes: int = MAX_BACKLOG_BYTES, key: str = 'nodes.display.port',
                 token: str | None = None):
        self.host = host
        self.token = token or None
        self.port = int(port)
        self.key = key
        self.max_backlog_bytes = int(max_backlog_bytes)
        self.skipped: dict[str, int] = {}
        self._pages: dict[str, Path] = {}
        self._static: dict[str, Path] = {}
        self._channels: dict[str, _Channel] = {}
        self._ids = itertools.count(1)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._runner: web.AppRunner | None = None
        self._stopped = False

    # registration -----------------------------------------------------------------------

    def add_page(self, route: str, file: Path) -> None:
        """Serve ``file`` (html) at ``GET route`` (no caching: a reload gets the new page)."""
        file = Path(file)
        if not file.is_file():
            raise WebError(f'display page {file}: no such file')
        self._pages['/' + route.strip('/')] = file.resolve()

    def add_static(self, prefix: str, directory: Path) -> None:
        """Serve the files under ``directory`` at ``prefix/...`` (no listing)."""
        directory = Path(directory)
        if not directory.is_dir():
            raise WebError(f'static directory {directory}: no such directory')
        self._static['/' + prefix.strip('/') + '/'] = directory.resolve()

    def add_channel(self, name: str, on_message: OnMessage | None = None,
                    on_connect: OnConnect | None = None) -> None:
        """A JSON WebSocket channel at ``/ws/<name>``.

        ``on_message(client_id, msg)`` runs in the server thread for every JSON object
        received except pings (malformed JSON and non-objects are ignored);
        ``on_connect(client_id)`` returns the messages a new client gets first.
        """
        if not name or '/' in name:
            raise WebError(f'channel name {name!r}: must be a non-empty word')
        self._channels[name] = _Channel(on_message, on_connect)
        self.skipped.setdefault(name, 0)

    # life cycle ----------------------------------------------------------------------------

    def start(self) -> int:
        """Bind and serve; returns the port. :class:`WebError` if the port is taken."""
        if self._thread is not None:
            return self.port
        sock = listen(self.host, self.port, self.key)
        self.port = sock.getsockname()[1]
        loop = asyncio.new_event_loop()
        ready: list[BaseException | None] = []
        started = threading.Event()

        def run() -> None:
            asyncio.set_event_loop(loop)
            try:
                loop.run_until_complete(self._serve(sock))
                ready.append(None)
            except BaseException as exc:  # handed to start()
                ready.append(exc)
                started.set()
                return
            started.set()
            loop.run_forever()
            loop.run_until_complete(self._cleanup())
            loop.close()

        self._loop = loop
        self._thread = threading.Thread(target=run, name=f'web:{self.port}', daemon=True)
        self._thread.start()
        if not started.wait(5.0) or not ready or ready[0] is not None:
            self._thread = None
            sock.close()
            why = ready[0] if ready else 'timeout'
            raise WebError(f'display port {self.port}: the server did not start ({why})')
        return self.port

    async def _serve(self, sock: socket.socket) -> None:
        app = web.Application()
        app.router.add_route('GET', '/{tail:.*}', self._handle)
        app.on_shutdown.append(self._close_sockets)
        self._runner = web.AppRunner(app, handle_signals=False, access_log=None,
                                     shutdown_timeout=0.5)
        await self._runner.setup()
        await web.SockSite(self._runner, sock).start()

    async def _close_sockets(self, app: web.Application) -> None:
        clients = [c for ch in self._channels.values() for c in ch.clients.values()]
        for c in clients:
            if c.task is not None:
                c.task.cancel()
        # a client that does not read (full socket) cannot take a close frame: give up soon
        await asyncio.gather(*(asyncio.wait_for(c.ws.close(code=1001), 0.3) for c in clients),
                             return_exceptions=True)
        for c in clients:
            if c.request.transport is not None:
                c.request.transport.abort()

    async def _cleanup(self) -> None:
        if self._runner is not None:
            await self._runner.cleanup()

    def url(self, route: str = '/') -> str:
        """The address of ``route`` on this server (after :meth:`start`)."""
        host = self.host
        if host in ('0.0.0.0', '::', ''):
            host = '127.0.0.1'
        elif ':' in host:
            host = f'[{host}]'
        query = f'?token={self.token}' if self.token else ''
        return f'http://{host}:{self.port}/{route.lstrip("/")}{query}'

    def _cookie(self) -> str:
        return f'nms_token_{self.port}'  # cookies are per host, not per port

    def _authorised(self, request: web.Request) -> tuple[bool, bool]:
        """(the request may have the page or channel, it carried the token in its address)."""
        if self.token is None:
            return True, False
        given = request.query.get('token')
        if given is not None and hmac.compare_digest(given, self.token):
            return True, True
        cookie = request.cookies.get(self._cookie())
        return cookie is not None and hmac.compare_digest(cookie, self.token), False

    def stop(self) -> None:
        """Close every socket and join the server thread (idempotent; at most ~2 s)."""
        if self._stopped:
            return
        self._stopped = True
        loop, thread = self._loop, self._thread
        if loop is None or thread is None:
            return
        try:
            loop.call_soon_threadsafe(loop.stop)
        except RuntimeError:  # the loop is already closed
            pass
        thread.join(2.0)

    # sending ---------------------------------------------------------------------------

    def broadcast(self, channel: str, msg: dict) -> None:
        """Send ``msg`` to every client of ``channel`` (any thread; never blocks)."""
        self._post(channel, None, encode(msg))

    def send(self, channel: str, client_id: int, msg: dict) -> None:
        """Send ``msg`` to one client (any thread; never blocks)."""
        self._post(channel, client_id, encode(msg))

    def _post(self, channel: str, client_id: int | None, data: str) -> None:
        if channel not in self._channels:
            raise WebError(f'display channel {channel!r}: not registered '
                           f'(known: {", ".join(sorted(self._channels)) or "none"})')
        loop = self._loop
        if loop is None or self._stopped:
            return
        try:
            loop.call_soon_threadsafe(self._deliver, channel, client_id, data)
        except RuntimeError:  # stopped meanwhile
            pass

    def _deliver(self, channel: str, client_id: int | None, data: str) -> None:
        ch = self._channels[channel]
        if client_id is None:
            targets = list(ch.clients.values())
        else:
            c = ch.clients.get(client_id)
            targets = [c] if c is not None else []
        for c in targets:
            if c.backlog() > self.max_backlog_bytes:
                self.skipped[channel] = self.skipped.get(channel, 0) + 1
            else:
                c.put(data)

    def clients(self, channel: str) -> int:
        """How many clients are connected to ``channel``."""
        ch = self._channels.get(channel)
        return len(ch.clients) if ch is not None else 0

    # serving ---------------------------------------------------------------------------

    async def _handle(self, request: web.Request) -> web.StreamResponse:
        path = request.path
        page = self._pages.get(path.rstrip('/') or '/')
        channel = path.startswith('/ws/') and path[4:] in self._channels
        if page is not None or channel:
            ok, in_address = self._authorised(request)
            if not ok:
                raise web.HTTPForbidden(text='nms: this page needs its token: open the '
                                        'address that nms experiment printed (...?token=...)\n')
            if page is None:
                return await self._websocket(request, path[4:])
            res = self._file(page)
            if in_address and self.token:
                res.set_cookie(self._cookie(), self.token, httponly=True, samesite='Strict',
                               path='/')
            return res
        for prefix, directory in self._static.items():
            if path.startswith(prefix):
                target = (directory / path[len(prefix):]).resolve()
                if target.is_file() and target.is_relative_to(directory):
                    return self._file(target)
        raise web.HTTPNotFound()

    @staticmethod
    def _file(path: Path) -> web.FileResponse:
        return web.FileResponse(path, headers={'Cache-Control': 'no-store'})

    async def _websocket(self, request: web.Request, name: str) -> web.WebSocketResponse:
        ch = self._channels[name]
        ws = web.WebSocketResponse(compress=False, heartbeat=None, max_msg_size=16 << 20,
                                   timeout=0.5)
        await ws.prepare(request)
        c = _Client(next(self._ids), ws, request)
        if ch.on_connect is not None:
            try:
                for msg in ch.on_connect(c.id) or []:
                    c.put(encode(msg))
            except Exception:  # a faulty callback must not take the server down
                _log.exception('display channel %s: on_connect failed', name)
        ch.clients[c.id] = c
        c.task = asyncio.ensure_future(c.pump())
        try:
            async for m in ws:
                if m.type != WSMsgType.TEXT:
                    continue
                t = time.time()
                try:
                    msg = json.loads(m.data)
                except ValueError:
                    continue
                if not isinstance(msg, dict):
                    continue
                if msg.get('type') == 'ping':
                    c.put(encode({'type': 'pong', 't_page': msg.get('t_page'),
                                  't_server': t}), first=True)
                elif ch.on_message is not None:
                    try:
                        ch.on_message(c.id, msg)
                    except Exception:
                        _log.exception('display channel %s: on_message failed', name)
        finally:
            ch.clients.pop(c.id, None)
            c.task.cancel()
        return ws
