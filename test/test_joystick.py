"""The joystick device layer (nms_nodes/joystick.py) on SDL's virtual gamepad: the axis map
against its closed form, the UDP feed, device selection and its one-line errors, close and
loss, malformed datagrams."""

import math
import os
from pathlib import Path
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from nms_nodes import joystick as js
from nms_nodes.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
Q = 0.5 / js.AXIS_FULL + 1e-12  # int16 quantisation of a value in [-1, 1]


def _wait_read(dev, pred, timeout=5.0):
    """Poll ``dev.read()`` until ``pred(sample)`` holds; the sample, or fail at timeout."""
    deadline = time.monotonic() + timeout
    while True:
        sample = dev.read()
        if pred(sample):
            return sample
        if time.monotonic() > deadline:
            pytest.fail(f'{dev!r}: no sample satisfied the condition in {timeout} s '
                        f'(last {sample})')
        time.sleep(0.001)  # a poll interval, not a wait for an outcome


def _wait(cond, timeout=5.0, what='condition'):
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            pytest.fail(f'{what}: not reached in {timeout} s')
        time.sleep(0.001)


def _wait_lost(dev, timeout=5.0) -> str:
    """Poll ``dev.read()`` until it raises DeviceLost (the reader's next look); its line."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            dev.read()
        except js.DeviceLost as exc:
            return _one_line(exc)
        if time.monotonic() > deadline:
            pytest.fail(f'{dev!r}: not lost in {timeout} s')
        time.sleep(0.001)


def _virtual_indices():
    return [d['index'] for d in js.list_devices() if d['virtual']]


@pytest.fixture
def vdev():
    dev = js.open_device('virtual', js.AxisMap(axis=0, gain=1.0, dead_band=0.0))
    yield dev
    dev.close()


def _one_line(exc: BaseException) -> str:
    msg = str(exc)
    assert '\n' not in msg and msg
    return msg


# --- AxisMap ---------------------------------------------------------------------------------

@pytest.mark.parametrize('gain,db,invert,raw,expected', [
    (1.0, 0.0, False, 0.3, 0.3),                      # no band: linear
    (2.0, 0.1, False, 0.5, 2.0 * 0.4 / 0.9),
    (2.0, 0.1, False, -0.5, -2.0 * 0.4 / 0.9),
    (2.0, 0.1, False, 0.1, 0.0),                      # on the band's edge
    (2.0, 0.1, False, -0.05, 0.0),                    # inside
    (2.0, 0.1, False, 1.0, 2.0),                      # full deflection
    (2.0, 0.1, False, -1.0, -2.0),
    (2.0, 0.1, False, 1.7, 2.0),                      # clipped to the full deflection
    (2.0, 0.1, True, 0.5, -2.0 * 0.4 / 0.9),          # inverted
    (2.0, 0.1, True, -1.0, 2.0),
    (15.0, 0.5, False, 0.75, 15.0 * 0.25 / 0.5),      # the widest band
    (-3.0, 0.05, False, 1.0, -3.0),                   # a negative gain is a sign flip too
])
def test_axis_map_value_matches_closed_form(gain, db, invert, raw, expected):
    m = js.AxisMap(axis=0, gain=gain, dead_band=db, invert=invert)
    assert m.value(raw) == pytest.approx(expected, abs=1e-15)


@pytest.mark.parametrize('db', [0.0, 0.05, 0.2, 0.5])
def test_axis_map_is_continuous_at_the_band_edge(db):
    m = js.AxisMap(gain=7.0, dead_band=db)
    for eps in (1e-3, 1e-6, 1e-9):
        for s in (1.0, -1.0):
            assert m.value(s * (db + eps)) == pytest.approx(s * 7.0 * eps / (1 - db), abs=1e-12)
            assert abs(m.value(s * (db + eps))) < 7.0 * 2 * eps / (1 - db)
    assert m.value(db) == 0.0 and m.value(-db) == 0.0


@pytest.mark.parametrize('kw,word', [({'dead_band': 0.6}, 'dead_band'),
                                     ({'dead_band': -0.1}, 'dead_band'),
                                     ({'gain': math.inf}, 'gain'),
                                     ({'gain': math.nan}, 'gain'),
                                     ({'axis': -1}, 'axis'),
                                     ({'axis': 1.0}, 'axis')])
def test_axis_map_rejects_bad_parameters_in_one_line(kw, word):
    with pytest.raises(ConfigError) as exc:
        js.AxisMap(**kw)
    assert word in _one_line(exc.value)


# --- the virtual device and its feed ---------------------------------------------------------

def test_virtual_device_reads_back_what_is_sent(vdev):
    assert vdev.virtual and vdev.port > 0 and vdev.axes == js.VIRTUAL_AXES
    assert vdev.buttons == js.VIRTUAL_BUTTONS and vdev.name == js.VIRTUAL_NAME
    assert vdev.read() == (0.0, 0.0, 0)
    for target in (0.5, -0.25, 1.0, -1.0, 0.123456, 0.0):
        js.send_virtual(vdev.port, [target])
        raw, value, buttons = _wait_read(vdev, lambda s, t=target: abs(s[0] - t) <= Q)
        assert value == raw and buttons == 0  # gain 1, no band
    js.send_virtual(vdev.port, [-1.0])
    assert _wait_read(vdev, lambda s: s[0] < -0.5)[:2] == (-1.0, -1.0)  # exact at the end


def test_virtual_device_buttons_are_a_bit_mask(vdev):
    mask = (1 << 0) | (1 << 2) | (1 << 15)
    js.send_virtual(vdev.port, [0.0], buttons=mask)
    assert _wait_read(vdev, lambda s: s[2] != 0)[2] == mask
    js.send_virtual(vdev.port, [0.0], buttons=1 << 7)
    assert _wait_read(vdev, lambda s: s[2] != mask)[2] == 1 << 7
    js.send_virtual(vdev.port, [0.0], buttons=0)
    assert _wait_read(vdev, lambda s: s[2] != 1 << 7)[2] == 0


def test_virtual_values_that_arrive_before_the_first_read_are_all_applied(vdev):
    mask = (1 << 0) | (1 << 1) | (1 << 9)
    js.send_virtual(vdev.port, [0.25], buttons=mask)
    _wait(lambda: vdev.datagrams == 1, what='datagram received')
    # the reader's first look applies the rest state and this at once
    raw, _, buttons = _wait_read(vdev, lambda s: s[2] != 0)
    assert buttons == mask and raw == pytest.approx(0.25, abs=Q)


def test_virtual_device_applies_the_axis_map_to_the_mapped_axis():
    amap = js.AxisMap(axis=4, gain=12.0, dead_band=0.1, invert=True)
    with js.open_device('virtual', amap) as dev:
        # SDL starts a gamepad's trigger axes (4, 5) at -1; the device starts at rest
        assert dev.read() == (0.0, 0.0, 0)
        js.send_virtual(dev.port, [0.9, 0.9, 0.9, 0.9, 0.55, 0.9])
        raw, value, _ = _wait_read(dev, lambda s: s[0] != 0.0)
        assert raw == pytest.approx(0.55, abs=Q)
        assert value == pytest.approx(amap.value(raw), abs=1e-15)
        assert value == pytest.approx(-12.0 * 0.45 / 0.9, abs=12.0 * Q / 0.9)
        js.send_virtual(dev.port, {4: 0.08})  # inside the band
        raw, value, _ = _wait_read(dev, lambda s: s[0] < 0.5)
        assert raw == pytest.approx(0.08, abs=Q) and value == 0.0


def test_virtual_datagram_that_names_some_axes_keeps_the_others():
    with js.open_device('virtual', js.AxisMap(axis=2, dead_band=0.0)) as dev:
        js.send_virtual(dev.port, {2: 0.7})
        _wait_read(dev, lambda s: abs(s[0] - 0.7) <= Q)
        js.send_virtual(dev.port, {0: -0.3, 5: 0.2}, buttons=1)
        raw, _, buttons = _wait_read(dev, lambda s: s[2] == 1)
        assert raw == pytest.approx(0.7, abs=Q)


def test_malformed_datagrams_are_ignored_and_counted(vdev):
    js.send_virtual(vdev.port, [0.25], buttons=3)
    _wait_read(vdev, lambda s: s[2] == 3)
    good = vdev.datagrams
    bad = [b'\xff\xfe', b'not json', b'[0.5]', b'0.5', b'{"axes": [2.0]}',
           b'{"axes": [NaN]}', b'{"axes": [Infinity]}', b'{"axes": {"9": 0.1}}',
           b'{"axes": {"x": 0.1}}', b'{"axes": {"01": 0.1}}', b'{"axes": "0.5"}',
           b'{"axes": [true]}', b'{"axes": [0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1]}',
           b'{"buttons": 65536}', b'{"buttons": -1}', b'{"buttons": true}',
           b'{"buttons": 1.0}', b'{"axes": [0.5], "extra": 1}', b'']
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for data in bad:
            sock.sendto(data, ('127.0.0.1', vdev.port))
    _wait(lambda: vdev.bad_datagrams >= len(bad), what='bad datagrams counted')
    assert vdev.bad_datagrams == len(bad) and vdev.datagrams == good
    raw, _, buttons = vdev.read()
    assert raw == pytest.approx(0.25, abs=Q) and buttons == 3
    js.send_virtual(vdev.port, [-0.5], buttons=0)  # the feed still works
    _wait_read(vdev, lambda s: s[2] == 0 and abs(s[0] + 0.5) <= Q)


def test_send_virtual_rejects_what_the_device_would_drop():
    with pytest.raises(js.DeviceError) as exc:
        js.send_virtual(9, [0.0, 1.5])
    assert 'axis 1' in _one_line(exc.value)
    with pytest.raises(js.DeviceError):
        js.send_virtual(9, {0: math.nan})
    with pytest.raises(js.DeviceError) as exc:
        js.send_virtual(9, [0.0], buttons=-1)
    assert 'buttons' in _one_line(exc.value)


def test_virtual_port_can_be_chosen_and_a_taken_port_is_a_one_line_error():
    before = _virtual_indices()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(('127.0.0.1', 0))
        port = taken.getsockname()[1]
        with pytest.raises(js.DeviceError) as exc:
            js.open_device('virtual', js.AxisMap(), virtual_port=port)
        assert str(port) in _one_line(exc.value) and "'virtual'" in str(exc.value)
        assert _virtual_indices() == before  # nothing left attached
    with js.open_device('virtual', js.AxisMap(), virtual_port=port) as dev:
        assert dev.port == port
        js.send_virtual(port, [0.5])
        _wait_read(dev, lambda s: s[0] > 0.4)


# --- finding devices -------------------------------------------------------------------------

def test_list_devices_sees_the_virtual_device(vdev):
    found = [d for d in js.list_devices() if d['index'] == vdev.index]
    assert found == [{'index': vdev.index, 'name': js.VIRTUAL_NAME, 'guid': vdev.guid,
                      'axes': js.VIRTUAL_AXES, 'buttons': js.VIRTUAL_BUTTONS,
                      'virtual': True}]
    assert len(vdev.guid) == 32 and int(vdev.guid, 16) >= 0


@pytest.mark.parametrize('how', ['index', 'name', 'guid', 'first'])
def test_open_device_by_index_name_guid_reads_the_same_joystick(vdev, how):
    devices = js.list_devices()
    if how == 'first' and devices[0]['index'] != vdev.index:
        pytest.skip('a real joystick is connected ahead of the virtual one')
    if how in ('name', 'guid') and sum(d['name'] == js.VIRTUAL_NAME for d in devices) > 1:
        pytest.skip('another virtual device is attached')
    spec = {'index': str(vdev.index), 'name': 'NMS Virtual', 'guid': vdev.guid.upper(),
            'first': 'first'}[how]
    with js.open_device(spec, js.AxisMap(axis=1, gain=2.0, dead_band=0.0)) as other:
        assert (other.name, other.guid, other.index) == (vdev.name, vdev.guid, vdev.index)
        assert not other.virtual and other.port == 0 and other.bad_datagrams == 0
        js.send_virtual(vdev.port, {1: -0.4})
        _wait(lambda: vdev.datagrams == 1, what='datagram received')
        vdev.read()  # the feed is applied by the virtual device's owner
        raw, value, _ = _wait_read(other, lambda s: s[0] != 0.0)
        assert raw == pytest.approx(-0.4, abs=Q) and value == pytest.approx(2 * raw)


def test_missing_device_is_a_one_line_error_that_lists_what_there_is(vdev):
    n = len(js.list_devices())
    for spec in (str(n), str(n + 5), 'no such stick 3D', 'abcdef0123456789' * 2):
        with pytest.raises(js.DeviceError) as exc:
            js.open_device(spec, js.AxisMap())
        msg = _one_line(exc.value)
        assert msg.startswith(f'joystick device {spec!r}: not found (')
        assert f"{vdev.index} '{js.VIRTUAL_NAME}'" in msg and f'{n} joystick' in msg


def test_a_name_that_matches_two_joysticks_is_ambiguous(vdev):
    with js.open_device('virtual', js.AxisMap()) as second:
        with pytest.raises(js.DeviceError) as exc:
            js.open_device('virtual joy', js.AxisMap())
        msg = _one_line(exc.value)
        assert "'virtual joy'" in msg and 'matches' in msg
        assert f'{vdev.index} ' in msg and f'{second.index} ' in msg


def test_no_joystick_at_all_is_a_one_line_error():
    if js.list_devices():
        pytest.skip('a joystick is connected')
    for spec in ('', 'first'):
        with pytest.raises(js.DeviceError) as exc:
            js.open_device(spec, js.AxisMap())
        # the one line also says how to go on without a device
        assert _one_line(exc.value) == (f'joystick device {spec!r}: no joystick connected '
                                        '(SDL sees none)' + js.TRY_VIRTUAL)
    assert 'nodes.joystick.device=virtual' in js.TRY_VIRTUAL and 'nms joystick virtual' in \
        js.TRY_VIRTUAL
    with pytest.raises(js.DeviceError) as exc:
        js.open_device('0', js.AxisMap())
    assert _one_line(exc.value) == ("joystick device '0': not found (SDL sees no joystick)"
                                    + js.TRY_VIRTUAL)


def test_axis_out_of_range_is_a_one_line_error(vdev):
    before = _virtual_indices()
    with pytest.raises(js.DeviceError) as exc:
        js.open_device('virtual', js.AxisMap(axis=js.VIRTUAL_AXES))
    msg = _one_line(exc.value)
    assert "'virtual'" in msg and f'axis {js.VIRTUAL_AXES} out of range' in msg
    assert f'{js.VIRTUAL_AXES} axes: 0..{js.VIRTUAL_AXES - 1}' in msg
    assert _virtual_indices() == before  # the refused virtual device was detached
    with pytest.raises(js.DeviceError) as exc:
        js.open_device(str(vdev.index), js.AxisMap(axis=9))
    assert 'axis 9 out of range' in _one_line(exc.value)
    vdev.read()  # the joystick the refused open shared is still open


# --- close and loss --------------------------------------------------------------------------

def test_close_detaches_stops_the_feed_and_is_idempotent():
    dev = js.open_device('virtual', js.AxisMap())
    port = dev.port
    assert dev.index in _virtual_indices()
    feeds = [t for t in threading.enumerate() if t.name == f'joystick-feed-{port}']
    assert len(feeds) == 1 and feeds[0].is_alive()
    t0 = time.monotonic()
    dev.close()
    assert time.monotonic() - t0 < 0.09  # woken, not left to its 0.1 s receive timeout
    assert dev.bad_datagrams == 0  # the wake-up datagram is not counted
    assert js.VIRTUAL_NAME not in [d['name'] for d in js.list_devices()
                                   if d['guid'] == dev.guid and d['index'] == dev.index]
    assert not feeds[0].is_alive()
    dev.close()
    with pytest.raises(js.DeviceError) as exc:
        dev.read()
    assert "'virtual'" in _one_line(exc.value)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(('127.0.0.1', port))  # the feed's port is free again


def test_close_leaves_no_virtual_device_behind():
    before = len(js.list_devices())
    with js.open_device('virtual', js.AxisMap()):
        assert len(js.list_devices()) == before + 1
    assert len(js.list_devices()) == before


def test_a_joystick_that_goes_away_raises_device_lost_in_one_line():
    owner = js.open_device('virtual', js.AxisMap())
    other = js.open_device(str(owner.index), js.AxisMap())
    try:
        other.read()
        owner.close()  # detaches the joystick that `other` still holds
        line = _wait_lost(other)
        assert line.endswith('disconnected') and str(owner.index) in line
        with pytest.raises(js.DeviceLost):
            other.read()  # and stays lost
    finally:
        other.close()
        owner.close()


def test_an_unplugged_virtual_device_is_lost_through_sdl():
    before = len(js.list_devices())
    dev = js.open_device('virtual', js.AxisMap())
    try:
        js.send_virtual(dev.port, [0.5])
        _wait_read(dev, lambda s: s[0] > 0.4)
        js.unplug_virtual(dev.port)
        assert _wait_lost(dev).endswith('disconnected')
        assert len(js.list_devices()) == before  # SDL has no such device any more
        with pytest.raises(js.DeviceLost):
            dev.read()
        assert dev.bad_datagrams == 0
    finally:
        dev.close()  # nothing left to detach: still closes
    assert len(js.list_devices()) == before


# --- the process around SDL ------------------------------------------------------------------

def test_sdl_init_is_quiet_and_leaves_sigterm_to_the_process():
    """No pysdl2 warning, and SIGTERM still ends the process (SDL would catch it)."""
    code = ('import os, signal, time\n'
            'from nms_nodes import joystick as js\n'
            'd = js.open_device("virtual", js.AxisMap())\n'
            'd.read()\n'
            'print("up", flush=True)\n'
            'os.kill(os.getpid(), signal.SIGTERM)\n'
            'time.sleep(10)\n'  # the signal's default action ends the process before this
            'print("survived SIGTERM")\n')
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    res = subprocess.run([sys.executable, '-W', 'error::UserWarning', '-c', code], cwd=ROOT,
                         env=env, capture_output=True, text=True, timeout=60)
    assert res.stdout == 'up\n', res.stdout + res.stderr
    assert res.returncode == -signal.SIGTERM, res.stderr
    assert res.stderr == ''


def test_read_is_cheap_enough_for_500_hz(vdev):
    """The node reads at 500 Hz (2 ms); a read must cost a small fraction of that."""
    vdev.read()
    n = 2000
    t0 = time.perf_counter()
    for _ in range(n):
        vdev.read()
    per_read = (time.perf_counter() - t0) / n
    assert per_read < 200e-6, f'{per_read * 1e6:.0f} us per read'


def test_read_does_not_wait_on_a_stalled_sdl_and_a_stale_sample_is_a_lost_device():
    """SDL stalled (its lock held, as a slow hot-plug scan inside SDL_JoystickUpdate holds
    it): read() still answers at once with the newest sample and its age; past max_age_s
    the device reads as lost."""
    with js.open_device('virtual', js.AxisMap(), max_age_s=0.15) as dev:
        js.send_virtual(dev.port, [0.5])
        _wait_read(dev, lambda s: s[0] > 0.4)
        assert dev.age_s < 0.05
        worst, ages = 0.0, []
        with js._LOCK:  # the reader cannot sample while this is held
            t0 = time.monotonic()
            while time.monotonic() - t0 < 0.1:
                a = time.perf_counter()
                raw, _, _ = dev.read()
                worst = max(worst, time.perf_counter() - a)
                ages.append(dev.age_s)
                assert raw == pytest.approx(0.5, abs=Q)
                time.sleep(0.002)
            time.sleep(0.1)
            with pytest.raises(js.DeviceLost) as exc:
                dev.read()
            assert dev.age_s > 0.15  # the refused read's age
        assert 'no sample for' in _one_line(exc.value) and 'max_age_s 0.15' in str(exc.value)
        assert worst < 0.01, f'a read took {worst * 1e3:.1f} ms'
        assert ages[-1] > 0.08 and ages == sorted(ages)  # the same sample, growing older
        def fresh():  # SDL back: fresh samples again
            try:
                dev.read()
            except js.DeviceLost:
                return False
            return dev.age_s < 0.05
        _wait(fresh, what='a fresh sample')


def test_one_reader_thread_while_a_device_is_open():
    def readers():
        return [t for t in threading.enumerate() if t.name == 'joystick-reader']
    _wait(lambda: not readers(), what='no reader before')
    a = js.open_device('virtual', js.AxisMap())
    b = js.open_device('virtual', js.AxisMap())
    assert len(readers()) == 1
    a.close()
    assert len(readers()) == 1
    b.close()
    _wait(lambda: not readers(), timeout=1.0, what='the reader gone with the last device')


def test_max_age_must_be_a_positive_time():
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(js.DeviceError) as exc:
            js.open_device('virtual', js.AxisMap(), max_age_s=bad)
        assert 'max_age_s' in _one_line(exc.value)
