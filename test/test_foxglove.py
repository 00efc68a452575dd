"""The Foxglove bridge against a real WebSocket client speaking ``foxglove.sdk.v1``: the
channels it advertises, the binary message frames it sends (the Foxglove WebSocket protocol
v1 layout: opcode 0x01, subscription id uint32 LE, log time uint64 LE, payload), its errors
and its stop. No ROS: the CDR bytes come from rosbags' serialiser."""

import asyncio
import json
import socket
import struct
import time

import aiohttp
import numpy as np
import pytest

from nms_nodes.errors import ConfigError, WebError
from nms_nodes.web.foxglove import FoxgloveBridge, SUBPROTOCOL

F64 = 'std_msgs/msg/Float64MultiArray'
STR = 'std_msgs/msg/String'
FRAME = struct.Struct('<BIQ')  # opcode, subscription id, log time (ns)


@pytest.fixture(scope='module')
def ts():
    from rosbags.typesys import get_typestore, Stores
    return get_typestore(Stores.ROS2_JAZZY)


def multiarray(ts, label, values) -> bytes:
    T = ts.types
    dim = T['std_msgs/msg/MultiArrayDimension'](label=label, size=len(values),
                                                stride=len(values))
    msg = T[F64](layout=T['std_msgs/msg/MultiArrayLayout'](dim=[dim], data_offset=0),
                 data=np.asarray(values, dtype=np.float64))
    return bytes(ts.serialize_cdr(msg, F64))


def string(ts, text) -> bytes:
    return bytes(ts.serialize_cdr(ts.types[STR](data=text), STR))


@pytest.fixture
def bridge():
    b = FoxgloveBridge([('/nms/stick/state', F64), ('/nms/status', STR)], port=0,
                       name='nms-test')
    b.start()
    yield b
    b.stop()


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 30))


async def until(cond, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, 'condition not met in time'
        await asyncio.sleep(0.01)


async def hello(ws, n_topics):
    """The serverInfo, then the channels of the advertise messages, by topic."""
    info = await ws.receive_json(timeout=5)
    channels = {}
    while len(channels) < n_topics:
        msg = await ws.receive_json(timeout=5)
        assert msg['op'] == 'advertise', msg
        channels.update({c['topic']: c for c in msg['channels']})
    return info, channels


async def subscribe(ws, sub_id, channel):
    await ws.send_str(json.dumps({'op': 'subscribe',
                                  'subscriptions': [{'id': sub_id, 'channelId': channel['id']}]}))


async def frame(ws):
    """(opcode, subscription id, log time, payload) of the next binary message."""
    while True:
        msg = await ws.receive(timeout=5)
        if msg.type == aiohttp.WSMsgType.BINARY:
            op, sub, t = FRAME.unpack_from(msg.data)
            return op, sub, t, bytes(msg.data[FRAME.size:])
        assert msg.type == aiohttp.WSMsgType.TEXT, msg  # a status message: skip it


def connect(sess, port, protocols=(SUBPROTOCOL,)):
    return sess.ws_connect(f'ws://127.0.0.1:{port}/', protocols=protocols)


def test_channels_advertise_ros2msg_schemas_and_a_subscriber_gets_the_cdr_bytes(bridge, ts):
    cdr = multiarray(ts, 'nms/stick_state/1', [3.0, 0.006, -1.25, 1e300])
    cdr2 = multiarray(ts, 'nms/stick_state/1', [4.0, 0.008, 2.5, -0.0])
    text = string(ts, '{"state": "running"}')

    async def main():
        async with aiohttp.ClientSession() as sess:
            async with connect(sess, bridge.start()) as ws:
                assert ws.protocol == SUBPROTOCOL
                info, chans = await hello(ws, 2)
                assert bridge.clients() == 0  # connected, subscribed to nothing
                await subscribe(ws, 7, chans['/nms/stick/state'])
                await until(lambda: bridge.clients() == 1)
                bridge.log('/nms/stick/state', cdr, stamp_ns=1_700_000_000_123_456_789)
                first = await frame(ws)
                bridge.log('/nms/status', text)  # nobody subscribed: not sent
                t0 = time.time_ns()
                bridge.log('/nms/stick/state', cdr2)
                second = await frame(ws)
                t1 = time.time_ns()
            await until(lambda: bridge.clients() == 0)  # the disconnect unsubscribes
            return info, chans, first, second, t0, t1

    info, chans, first, second, t0, t1 = run(main())
    assert info['op'] == 'serverInfo' and info['name'] == 'nms-test'
    f64, st = chans['/nms/stick/state'], chans['/nms/status']
    assert (f64['encoding'], f64['schemaName'], f64['schemaEncoding']) == \
        ('cdr', F64, 'ros2msg')
    assert (st['encoding'], st['schemaName'], st['schemaEncoding']) == \
        ('cdr', STR, 'ros2msg')
    # the definition with its nested types, as Foxglove parses ros2msg
    lines = f64['schema'].splitlines()
    assert lines[:2] == ['std_msgs/MultiArrayLayout layout', 'float64[] data']
    for line in ('MSG: std_msgs/MultiArrayLayout', 'std_msgs/MultiArrayDimension[] dim',
                 'uint32 data_offset', 'MSG: std_msgs/MultiArrayDimension', 'string label',
                 'uint32 size', 'uint32 stride'):
        assert line in lines, line
    assert st['schema'].strip() == 'string data'
    assert first == (1, 7, 1_700_000_000_123_456_789, cdr)
    op, sub, t, payload = second
    assert (op, sub, payload) == (1, 7, cdr2)
    assert t0 <= t <= t1  # no stamp given: the time of the call


def test_an_unknown_topic_is_ignored(bridge, ts):
    cdr = multiarray(ts, 'nms/stick_state/1', [5.0, 0.01])

    async def main():
        async with aiohttp.ClientSession() as sess:
            async with connect(sess, bridge.start()) as ws:
                _, chans = await hello(ws, 2)
                await subscribe(ws, 1, chans['/nms/stick/state'])
                await subscribe(ws, 2, chans['/nms/status'])
                await until(lambda: bridge.clients() == 1)
                bridge.log('/nms/no/such/topic', cdr, stamp_ns=1)
                bridge.log('/nms/stick/state', cdr, stamp_ns=2)
                return await frame(ws)

    assert run(main()) == (1, 1, 2, cdr)  # the next frame is the known topic's
    assert bridge.topics == ['/nms/stick/state', '/nms/status']


def test_two_bridges_in_one_process_keep_their_own_channels(ts):
    a = FoxgloveBridge([('/nms/a', F64)], port=0, name='a')
    b = FoxgloveBridge([('/nms/b', STR), ('/nms/a', F64)], port=0, name='b')
    mine, theirs = multiarray(ts, 'a', [1.0]), multiarray(ts, 'b', [2.0])

    async def main():
        async with aiohttp.ClientSession() as sess:
            async with connect(sess, a.start()) as wa, connect(sess, b.start()) as wb:
                _, chans_a = await hello(wa, 1)
                _, chans_b = await hello(wb, 2)
                await subscribe(wa, 1, chans_a['/nms/a'])
                await until(lambda: a.clients() == 1)
                b.log('/nms/a', theirs, stamp_ns=10)  # b's channel: not a's client's
                a.log('/nms/a', mine, stamp_ns=20)
                return chans_a, chans_b, await frame(wa), b.clients()

    try:
        chans_a, chans_b, got, b_clients = run(main())
    finally:
        a.stop()
        b.stop()
    assert set(chans_a) == {'/nms/a'} and set(chans_b) == {'/nms/a', '/nms/b'}
    assert got == (1, 1, 20, mine)
    assert b_clients == 0


def test_a_port_in_use_is_a_one_line_web_error():
    sock = socket.socket()
    sock.bind(('127.0.0.1', 0))
    sock.listen()
    port = sock.getsockname()[1]
    try:
        b = FoxgloveBridge([('/nms/a', F64)], port=port)
        with pytest.raises(WebError) as info:
            b.start()
    finally:
        sock.close()
    msg = str(info.value)
    assert isinstance(info.value, ConfigError)
    assert '\n' not in msg and f'127.0.0.1:{port}' in msg and 'in use' in msg
    assert b.clients() is None and b.url is None
    with pytest.raises(WebError, match='no-such-host.invalid') as info:
        FoxgloveBridge([], host='no-such-host.invalid', port=0).start()
    assert '\n' not in str(info.value)


def test_bad_topics_and_ports_are_web_errors():
    with pytest.raises(WebError, match="unknown message type 'std_msgs/msg/Nope'"):
        FoxgloveBridge([('/nms/a', 'std_msgs/msg/Nope')])
    with pytest.raises(WebError, match='/nms/a has two types'):
        FoxgloveBridge([('/nms/a', F64), ('/nms/a', STR)])
    with pytest.raises(WebError, match='port 70000'):
        FoxgloveBridge([('/nms/a', F64)], port=70000)
    assert FoxgloveBridge([('/nms/a', F64), ('/nms/a', F64)]).topics == ['/nms/a']


def test_stop_is_idempotent_disconnects_clients_and_frees_the_port(ts):
    b = FoxgloveBridge([('/nms/a', F64)], port=0)
    b.stop()  # before start: nothing to stop
    port = b.start()
    assert b.start() == port and b.url == f'ws://127.0.0.1:{port}'

    async def main():
        async with aiohttp.ClientSession() as sess:
            async with connect(sess, port) as ws:
                await hello(ws, 1)
                t0 = time.monotonic()
                await asyncio.to_thread(b.stop)
                stopped = time.monotonic() - t0
                while (await ws.receive(timeout=5)).type not in (
                        aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED,
                        aiohttp.WSMsgType.CLOSING, aiohttp.WSMsgType.ERROR):
                    pass
                return stopped

    assert run(main()) < 2.0
    b.stop()
    assert b.clients() is None and b.url is None
    b.log('/nms/a', multiarray(ts, 'a', [1.0]))  # after stop: nowhere to go, no error
    # the port is free again (for a server: the closed connection's TIME_WAIT remains)
    with socket.socket() as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(('127.0.0.1', port))
        sock.listen()
    again = FoxgloveBridge([('/nms/a', F64)], port=port)
    assert again.start() == port
    again.stop()
    assert b.start() > 0  # the channels stay: it can serve again
    b.stop()


def test_a_client_offering_only_the_old_subprotocol_is_refused(bridge):
    async def main():
        async with aiohttp.ClientSession() as sess:
            async with connect(sess, bridge.start(), protocols=('foxglove.websocket.v1',)):
                pass

    with pytest.raises(aiohttp.WSServerHandshakeError):
        run(main())


def test_log_never_waits_for_a_client_that_does_not_read(bridge, ts):
    """A subscriber that stops reading loses old messages; the caller goes on at full
    speed, and the newest message still reaches the client when it reads again."""
    n, pad = 20_000, multiarray(ts, 'nms/emg_raw/1', np.zeros(1000))  # 8 kB each: 160 MB
    marker = multiarray(ts, 'nms/emg_raw/1', [42.0])

    async def main():
        async with aiohttp.ClientSession() as sess:
            async with connect(sess, bridge.start()) as ws:
                _, chans = await hello(ws, 2)
                await subscribe(ws, 3, chans['/nms/stick/state'])
                await until(lambda: bridge.clients() == 1)

                def burst():
                    t0 = time.perf_counter()
                    for k in range(n):
                        bridge.log('/nms/stick/state', pad, stamp_ns=k)
                    bridge.log('/nms/stick/state', marker, stamp_ns=n)
                    return time.perf_counter() - t0

                # the test reads nothing while the burst runs (aiohttp's reader stops
                # taking from the socket once its own buffer is full)
                elapsed = await asyncio.wait_for(asyncio.to_thread(burst), 20)
                seen = 0
                while (f := await frame(ws))[3] != marker:
                    seen += 1
                return elapsed, seen, f

    elapsed, seen, last = run(main())
    print(f'{n} calls in {elapsed:.3f} s; {seen} of them reached the client')
    assert elapsed < 10.0, elapsed  # ~1 us a call on the lab machine
    assert seen < n  # old messages were dropped, not queued without bound
    assert last == (1, 3, n, marker)
