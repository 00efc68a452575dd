"""``nms joystick virtual``: the keyboard's and the signals' deflections, and the datagrams
a virtual device's feed receives from the command."""

import io
import json
import socket
import subprocess
import sys

import pytest

from nms_nodes.errors import ConfigError
from nms_nodes.joystick_drive import _keys, KeyState, run_virtual, signal_value


def test_keys_step_set_flip_centre_and_quit():
    k = KeyState(step=0.25)
    assert [k.key(c) for c in ('d', 'd', '\x1b[C', '\x1b[C', 'd')] == [0.25, 0.5, 0.75, 1.0,
                                                                     1.0]  # held at 1
    assert k.key('-') == -1.0 and k.key('a') == -1.0 and k.key(' ') == 0.0
    assert k.key('7') == 0.7 and k.key('\x1b[D') == 0.45 and k.key('c') == 0.0
    assert not k.done and (k.key('q'), k.done) == (0.0, True)
    assert list(_keys('a\x1b[Cd\x1b[D')) == ['a', '\x1b[C', 'd', '\x1b[D']


@pytest.mark.parametrize('kind, t, want', [
    ('sine', 1.25, 0.5), ('sine', 3.75, -0.5), ('square', 1.0, 0.5), ('square', 3.0, -0.5),
    ('triangle', 0.0, -0.5), ('triangle', 2.5, 0.5), ('triangle', 1.25, 0.0)])
def test_signals_at_their_quarter_periods(kind, t, want):
    assert signal_value(kind, t, 0.5, 0.2) == pytest.approx(want, abs=1e-12)


def test_a_bad_signal_or_port_is_one_line():
    with pytest.raises(ConfigError, match="--signal 'saw'"):
        signal_value('saw', 0.0, 0.5, 1.0)
    with pytest.raises(ConfigError, match='--amplitude 2'):
        run_virtual(47611, signal='sine', amplitude=2.0)
    with pytest.raises(ConfigError, match='--port 0'):
        run_virtual(0, signal='sine')


def _listen():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(('127.0.0.1', 0))
    sock.settimeout(5.0)
    return sock


def _drain(sock) -> list[float]:
    values = []
    sock.settimeout(0.5)
    try:
        while True:
            values.append(json.loads(sock.recv(4096))['axes']['0'])
    except socket.timeout:
        return values


def test_keys_given_reach_the_feed_and_it_is_centred_at_the_end():
    sock = _listen()
    out = io.StringIO()
    run_virtual(sock.getsockname()[1], keys_in=io.StringIO('ddd-'), out=out)
    values = _drain(sock)
    assert values[-1] == 0.0  # let go when it ends
    assert values[:4] == pytest.approx([0.1, 0.2, 0.3, -0.3])
    assert 'left/right arrows' in out.getvalue()


def test_the_command_sends_a_signal_100_times_a_second():
    sock = _listen()
    res = subprocess.run([sys.executable, '-m', 'nms_nodes.cli', 'joystick', 'virtual',
                          '--port', str(sock.getsockname()[1]), '--signal', 'square',
                          '--amplitude', '0.8', '--frequency-hz', '1', '--seconds', '1'],
                         capture_output=True, text=True, timeout=30)
    assert res.returncode == 0, res.stderr
    values = _drain(sock)
    assert 80 <= len(values) <= 102 and values[-1] == 0.0
    assert set(values[:-1]) == {0.8, -0.8}
