"""The displays' web server (no browser): pages, channels, clock-sync pongs, broadcasts from
other threads, a backed-up client skipped without blocking, errors and stopping; and the
summary of the page's frame reports (:mod:`nms_nodes.web.frames`)."""

import asyncio
import base64
import json
import os
import socket
import threading
import time

import aiohttp
import numpy as np
import pytest

from nms_nodes.errors import ConfigError, RecordsError
from nms_nodes.web import STATIC
from nms_nodes.web.frames import as_array, FRAME_FIELDS, summarise
from nms_nodes.web.server import WebError, WebServer


@pytest.fixture
def server(tmp_path):
    page = tmp_path / 'page.html'
    page.write_text('<!doctype html><p>page</p>')
    static = tmp_path / 'static'
    static.mkdir()
    (static / 'app.js').write_text('console.log(1);')
    (tmp_path / 'secret.txt').write_text('secret')
    received, threads = [], []

    def on_message(cid, msg):
        threads.append(threading.current_thread().name)
        received.append((cid, msg))

    s = WebServer()
    s.add_page('/', page)
    s.add_page('/display', page)
    s.add_static('/static', static)
    s.add_channel('display', on_message=on_message,
                  on_connect=lambda cid: [{'type': 'hello', 'client': cid}])
    s.start()
    s.received, s.threads = received, threads
    yield s
    s.stop()


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 20))


def until(cond, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, 'condition not met in time'
        time.sleep(0.01)


def test_pages_and_static_files_are_served_and_nothing_else(server):
    async def main():
        out = {}
        async with aiohttp.ClientSession() as sess:
            for path in ('/', '/display', '/static/app.js', '/nope', '/static/', '/static',
                         '/static/missing.js', '/static/%2e%2e/secret.txt', '/ws/other'):
                url = aiohttp.client.URL(server.url(path), encoded=True)
                async with sess.get(url) as r:
                    out[path] = (r.status, r.headers.get('Cache-Control'), await r.text())
        return out

    out = run(main())
    assert out['/'][:2] == (200, 'no-store') and '<p>page</p>' in out['/'][2]
    assert out['/display'][0] == 200
    assert out['/static/app.js'][0] == 200 and 'console.log' in out['/static/app.js'][2]
    for path in ('/nope', '/static/', '/static', '/static/missing.js',
                 '/static/%2e%2e/secret.txt', '/ws/other'):
        assert out[path][0] == 404, path
        assert 'secret' not in out[path][2]


def test_the_display_page_files_are_in_the_package():
    for name in ('display.html', 'display.js', 'common.js', 'display.css'):
        assert (STATIC / name).is_file(), name


def test_hello_on_connect_then_ping_pong_on_the_server_clock(server):
    async def main():
        async with aiohttp.ClientSession() as sess:
            async with sess.ws_connect(server.url('/ws/display')) as ws:
                hello = await ws.receive_json()
                assert server.clients('display') == 1
                t0 = time.time()
                await ws.send_str(json.dumps({'type': 'ping', 't_page': 123.25}))
                pong = await ws.receive_json()
                return hello, pong, t0, time.time()

    hello, pong, t0, t1 = run(main())
    assert hello['type'] == 'hello' and hello['client'] >= 1
    assert pong['type'] == 'pong' and pong['t_page'] == 123.25
    assert t0 <= pong['t_server'] <= t1
    assert not server.received  # pings are the server's own
    until(lambda: server.clients('display') == 0)


def test_messages_reach_on_message_in_the_server_thread_and_bad_json_is_ignored(server):
    async def main():
        async with aiohttp.ClientSession() as sess:
            async with sess.ws_connect(server.url('/ws/display')) as ws:
                hello = await ws.receive_json()
                for text in ('{broken', '[1, 2]', '"x"', json.dumps({'type': 'frames', 'n': 1}),
                             json.dumps({'type': 'sound', 'name': 'ding'})):
                    await ws.send_str(text)
                await ws.send_bytes(b'{"type": "binary"}')
                # the pong comes after every message above was handled (one reader, in order)
                await ws.send_str(json.dumps({'type': 'ping', 't_page': 0}))
                await ws.receive_json()
                return hello['client']

    cid = run(main())
    assert server.received == [(cid, {'type': 'frames', 'n': 1}),
                               (cid, {'type': 'sound', 'name': 'ding'})]
    assert all(name.startswith('web:') for name in server.threads), server.threads


def test_broadcast_from_another_thread_arrives_in_order_and_send_reaches_one_client(server):
    n = 2000

    async def main():
        async with aiohttp.ClientSession() as sess:
            a = await sess.ws_connect(server.url('/ws/display'))
            b = await sess.ws_connect(server.url('/ws/display'))
            await a.receive_json()
            id_b = (await b.receive_json())['client']

            def push():
                for k in range(n):
                    server.broadcast('display', {'type': 'sample', 'tick': k,
                                                 'data': {'phi': float('nan')}})
                server.send('display', id_b, {'type': 'only_b'})
                server.broadcast('display', {'type': 'end'})

            threading.Thread(target=push).start()
            got = {}
            for name, ws in (('a', a), ('b', b)):
                msgs = []
                while not msgs or msgs[-1]['type'] != 'end':
                    msgs.append(await ws.receive_json())
                got[name] = msgs
            await a.close()
            await b.close()
            return got

    got = run(main())
    for name in ('a', 'b'):
        ticks = [m['tick'] for m in got[name] if m['type'] == 'sample']
        assert ticks == list(range(n)), name
        assert all(m['data']['phi'] is None for m in got[name] if m['type'] == 'sample')
    assert [m['type'] for m in got['b'][-2:]] == ['only_b', 'end']
    assert not any(m['type'] == 'only_b' for m in got['a'])
    assert server.skipped['display'] == 0


def _stalled_client(port):
    """A WebSocket client that completes the handshake and then never reads."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(('127.0.0.1', port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f'GET /ws/display HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n'
                  'Upgrade: websocket\r\nConnection: Upgrade\r\n'
                  f'Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n').encode())
    head = b''
    while b'\r\n\r\n' not in head:
        head += sock.recv(1)  # byte by byte: leave the hello frame unread
    assert head.startswith(b'HTTP/1.1 101'), head
    return sock


def test_a_backed_up_client_is_skipped_without_blocking_the_caller_or_growing(server):
    stalled = _stalled_client(server.port)
    until(lambda: server.clients('display') == 1)
    chunk = 'x' * 100_000
    t0 = time.monotonic()
    for k in range(500):  # 50 MB
        server.broadcast('display', {'type': 'sample', 'tick': k, 'pad': chunk})
    elapsed = time.monotonic() - t0
    assert elapsed < 2.0, elapsed  # JSON encoding only: no wait on the socket
    until(lambda: server.skipped['display'] > 400)
    # the stalled client holds at most the limit plus one message queued in the server
    (client,) = server._channels['display'].clients.values()
    assert client.queued <= server.max_backlog_bytes + len(chunk) + 100
    # a reading client still gets the newest messages
    marker = threading.Event()

    async def reader():
        async with aiohttp.ClientSession() as sess:
            async with sess.ws_connect(server.url('/ws/display')) as ws:
                await ws.receive_json()  # hello
                marker.set()
                while (await ws.receive_json())['type'] != 'end':
                    pass

    def pusher():
        marker.wait(5)
        while not done.is_set():
            server.broadcast('display', {'type': 'end'})
            time.sleep(0.05)  # the pace of a repeated message, not a wait for an effect

    done = threading.Event()
    threading.Thread(target=pusher, daemon=True).start()
    try:
        run(reader())
    finally:
        done.set()
        stalled.close()


def test_port_in_use_is_a_one_line_config_error(server):
    other = WebServer(port=server.port, key='nodes.display.experimenter_port')
    with pytest.raises(WebError) as info:
        other.start()
    msg = str(info.value)
    assert isinstance(info.value, ConfigError)
    assert '\n' not in msg and 'in use' in msg
    assert msg.startswith(f'nodes.display.experimenter_port={server.port}: cannot serve on')
    other.stop()


def test_bad_files_and_unknown_channels_are_errors(tmp_path):
    s = WebServer()
    with pytest.raises(WebError, match='no such file'):
        s.add_page('/', tmp_path / 'missing.html')
    with pytest.raises(WebError, match='no such directory'):
        s.add_static('/static', tmp_path / 'missing')
    with pytest.raises(WebError, match="channel 'nope'"):
        s.broadcast('nope', {})
    with pytest.raises(WebError, match="port=0: host 'no-such-host.invalid'"):
        WebServer(host='no-such-host.invalid', key='port').start()


def test_stop_is_idempotent_closes_clients_and_joins(server):
    async def main():
        async with aiohttp.ClientSession() as sess:
            async with sess.ws_connect(server.url('/ws/display')) as ws:
                await ws.receive_json()
                t0 = time.monotonic()
                await asyncio.to_thread(server.stop)
                stopped = time.monotonic() - t0
                msg = await ws.receive()
                return stopped, msg.type

    stopped, kind = run(main())
    assert stopped < 2.0
    assert kind in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.CLOSING)
    assert not server._thread.is_alive()
    server.stop()
    server.broadcast('display', {'type': 'late'})  # after stop: dropped, no error
    with pytest.raises(aiohttp.ClientConnectionError):
        run(_get(server.url('/')))


async def _get(url):
    async with aiohttp.ClientSession() as sess:
        async with sess.get(url) as r:
            return r.status


# the frame statistics (nms_nodes.web.frames) ---------------------------------------------

def _frames_table():
    # index t_present t_draw interval dropped period tick stamp lat lat_oldest n_new n_late
    return np.array([
        [0, 100.02, 100.00, 0.02, 0, 0.02, 5, 99.99, 0.03, 0.035, 2, 0],
        [1, 100.06, 100.04, 0.04, 1, 0.02, 6, 100.03, 0.03, 0.03, 1, 0],
        [2, 100.08, 100.06, 0.02, 0, 0.02, 6, 100.03, 0.05, 0.05, 0, 0],  # nothing new
        [3, 100.10, 100.08, 0.02, 0, 0.02, 9, 100.01, 0.09, 0.10, 3, 2],
    ])


def test_frame_summary_against_hand_computed_values():
    s = summarise(_frames_table())
    assert FRAME_FIELDS[0] == 'index' and FRAME_FIELDS[-1] == 'n_late' and len(FRAME_FIELDS) == 12
    assert s['frames'] == 4 and s['dropped'] == 1 and s['samples'] == 6 and s['late'] == 2
    assert s['refresh_hz'] == pytest.approx(50.0)
    assert s['dropped_fraction'] == pytest.approx(1 / 5)
    assert s['on_time_fraction'] == pytest.approx(2 / 3)
    # over the frames that drew something new: newest 30, 30, 90 ms; oldest 35, 30, 100 ms
    # (p95 by linear interpolation at rank 0.95 * 2 = 1.9)
    assert s['latency_ms'] == pytest.approx({'p50': 30.0, 'p95': 84.0, 'max': 90.0})
    assert s['latency_oldest_ms'] == pytest.approx({'p50': 35.0, 'p95': 93.5, 'max': 100.0})
    assert s['meets_target'] is False


@pytest.mark.parametrize('dropped, late, meets', [(0, 0, True), (1, 5, True), (2, 0, False),
                                                   (0, 6, False)])
def test_the_target_is_95_percent_on_time_and_under_1_percent_dropped(dropped, late, meets):
    """100 frames of one sample each: 1 dropped in 101 vsyncs passes, 2 in 102 do not; 5 late
    samples of 100 are exactly 95 % on time (passes), 6 are not."""
    t = np.arange(100) / 60
    rows = np.column_stack([np.arange(100), t + 1 / 60, t, np.full(100, 1 / 60),
                            np.zeros(100), np.full(100, 1 / 60), np.arange(100), t - 0.005,
                            np.full(100, 0.0217), np.full(100, 0.0217), np.ones(100),
                            np.zeros(100)])
    rows[:dropped, 4] = 1
    rows[:late, 11] = 1
    s = summarise(rows)
    assert s['refresh_hz'] == pytest.approx(60.0)
    assert s['dropped_fraction'] == pytest.approx(dropped / (100 + dropped))
    assert s['on_time_fraction'] == pytest.approx(1 - late / 100)
    assert s['meets_target'] is meets


def test_frame_summary_of_nothing_divides_by_nothing():
    for empty in ([], np.empty((0, 12))):
        s = summarise(empty)
        assert s['frames'] == 0 and s['dropped'] == 0 and s['samples'] == 0
        assert s['refresh_hz'] is None and s['dropped_fraction'] is None
        assert s['on_time_fraction'] is None and s['meets_target'] is False
        assert s['latency_ms'] == {'p50': None, 'p95': None, 'max': None}
    # frames without any sample yet (tick -1, stamp null from the page)
    rows = as_array([[0, 1.0, 0.98, 0.0167, 0, 0.0167, -1, None, None, None, 0, 0]])
    assert np.isnan(rows[0, 7])
    s = summarise(rows)
    assert s['frames'] == 1 and s['samples'] == 0 and s['on_time_fraction'] is None
    assert s['dropped_fraction'] == 0.0 and s['meets_target'] is False


def test_frame_reports_of_the_wrong_shape_are_records_errors():
    with pytest.raises(RecordsError, match='shape'):
        as_array(np.zeros((3, 11)))
    with pytest.raises(RecordsError, match='not a table'):
        as_array([[0, 'x'] + [0] * 10])


def test_a_token_guards_the_pages_and_channels_not_the_static_files(tmp_path):
    """With a token (the experimenter's view): a page or channel without it, or with
    another, is 403; the page with it in its address sets this port's cookie, and the
    cookie alone then opens the channel, as the page's own WebSocket does; static files
    need nothing."""
    page = tmp_path / 'page.html'
    page.write_text('<p>view</p>')
    static = tmp_path / 'static'
    static.mkdir()
    (static / 'app.js').write_text('console.log(1);')
    s = WebServer(token='tok-123456')
    s.add_page('/experimenter', page)
    s.add_static('/static', static)
    s.add_channel('experimenter', on_connect=lambda cid: [{'type': 'hello'}])
    port = s.start()
    base = f'http://127.0.0.1:{port}'
    assert s.url('/experimenter') == f'{base}/experimenter?token=tok-123456'

    async def main():
        out = {}
        async with aiohttp.ClientSession() as bare:
            for name, path in (('none', '/experimenter'), ('wrong', '/experimenter?token=x'),
                               ('ws', '/ws/experimenter'), ('static', '/static/app.js')):
                async with bare.get(base + path) as r:
                    out[name] = (r.status, await r.text())
        jar = aiohttp.CookieJar(unsafe=True)  # keeps cookies of an IP address
        async with aiohttp.ClientSession(cookie_jar=jar) as sess:
            async with sess.get(s.url('/experimenter')) as r:
                out['page'] = (r.status, await r.text(), r.cookies.get(f'nms_token_{port}'))
            async with sess.ws_connect(f'ws://127.0.0.1:{port}/ws/experimenter') as ws:
                out['hello'] = await ws.receive_json()
        async with aiohttp.ClientSession() as bare:
            async with bare.ws_connect(s.url('/ws/experimenter')) as ws:
                out['query'] = await ws.receive_json()
        return out

    try:
        out = run(main())
    finally:
        s.stop()
    for name in ('none', 'wrong', 'ws'):
        assert out[name][0] == 403 and 'needs its token' in out[name][1], (name, out[name])
    assert out['static'][0] == 200
    status, text, cookie = out['page']
    assert status == 200 and '<p>view</p>' in text
    assert cookie.value == 'tok-123456' and cookie['httponly'] and \
        cookie['samesite'] == 'Strict'
    assert out['hello'] == {'type': 'hello'} and out['query'] == {'type': 'hello'}
