"""``nms joystick virtual``: drive the virtual joystick of a person's set-up without a device.

A person's experiment with ``nodes.joystick.device=virtual`` attaches an SDL virtual gamepad
in the joystick node and feeds it from UDP datagrams on ``nodes.joystick.virtual_port``
(47611 by default; ``nms_nodes.joystick.send_virtual``). This command sends them, 100 a
second, from one of:

- the keyboard (a terminal): left/right arrows (or ``a``/``d``) step the deflection by
  ``--step``, ``0``-``9`` set it to that tenth of full scale to the right (shift for the
  left is not read by terminals: ``-`` flips the sign), space or ``c`` centres it, ``q``
  quits; the deflection is shown on one line;
- a signal (``--signal sine|square|triangle``, ``--amplitude``, ``--frequency-hz``), for an
  unattended test of the whole loop.

Models are pure: :class:`KeyState` (key -> deflection) and :func:`signal_value`; the
command itself only reads keys, sends datagrams and prints.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
import os
import select
import sys
import time

from nms_nodes.errors import ConfigError

__all__ = ['KeyState', 'run_virtual', 'SIGNALS', 'signal_value']

SIGNALS = ('sine', 'square', 'triangle')
SEND_HZ = 100.0
LEFT = ('\x1b[D', 'a')
RIGHT = ('\x1b[C', 'd')


def signal_value(kind: str, t: float, amplitude: float, frequency_hz: float) -> float:
    """The deflection at time ``t`` (s) of a periodic test signal, in [-amplitude, amplitude]."""
    if kind not in SIGNALS:
        raise ConfigError(f'--signal {kind!r}: not one of {", ".join(SIGNALS)}')
    phase = (t * frequency_hz) % 1.0
    if kind == 'sine':
        return amplitude * math.sin(2 * math.pi * phase)
    if kind == 'square':
        return amplitude if phase < 0.5 else -amplitude
    return amplitude * (4 * phase - 1 if phase < 0.5 else 3 - 4 * phase)  # triangle


@dataclass
class KeyState:
    """The deflection the keys have set, in [-1, 1]."""

    step: float = 0.1
    value: float = 0.0
    done: bool = False

    def key(self, k: str) -> float:
        if k in LEFT:
            self.value -= self.step
        elif k in RIGHT:
            self.value += self.step
        elif k in (' ', 'c'):
            self.value = 0.0
        elif k == '-':
            self.value = -self.value
        elif k.isdigit() and len(k) == 1:
            self.value = int(k) / 10.0 if k != '0' else 0.0
        elif k in ('q', '\x03', '\x04'):  # q, Ctrl-C, Ctrl-D
            self.done = True
        self.value = min(1.0, max(-1.0, round(self.value, 6)))
        return self.value


def _keys(data: str):
    """Split terminal input into keys (an arrow is one three-character escape)."""
    i = 0
    while i < len(data):
        if data.startswith('\x1b[', i) and i + 2 < len(data):
            yield data[i:i + 3]
            i += 3
        else:
            yield data[i]
            i += 1


def _bar(value: float, width: int = 41) -> str:
    pos = int(round((value + 1.0) / 2.0 * (width - 1)))
    return ''.join('|' if i == width // 2 and i != pos else '#' if i == pos else '-'
                   for i in range(width))


def run_virtual(port: int, *, axis: int = 0, signal: str | None = None,
                amplitude: float = 0.5, frequency_hz: float = 0.2, seconds: float = 0.0,
                step: float = 0.1, host: str = '127.0.0.1', out=sys.stdout,
                keys_in=None) -> int:
    """Send the virtual joystick's axis ``axis`` to ``host:port`` at SEND_HZ until q, Ctrl-C
    or ``seconds`` (0: no end); from a signal, else from the keyboard (``keys_in``: a
    file-like object to read keys from instead of the terminal, for tests)."""
    from nms_nodes.joystick import send_virtual
    if not 0 < port < 65536:
        raise ConfigError(f'--port {port}: not a UDP port')
    if not 0.0 <= amplitude <= 1.0:
        raise ConfigError(f'--amplitude {amplitude:g}: must be in [0, 1] (full deflection 1)')
    if frequency_hz <= 0.0:
        raise ConfigError(f'--frequency-hz {frequency_hz:g}: must be > 0')
    if not 0.0 < step <= 1.0:
        raise ConfigError(f'--step {step:g}: must be in (0, 1]')
    if signal is not None:
        signal_value(signal, 0.0, amplitude, frequency_hz)  # the one-line check of its name
    state = KeyState(step=step)
    fd, old = None, None
    if signal is None and keys_in is None:
        if not sys.stdin.isatty():
            raise ConfigError('joystick virtual: the keyboard needs a terminal; give '
                              '--signal sine|square|triangle to run without one')
        import termios
        import tty
        fd = sys.stdin.fileno()
        old = termios.tcgetattr(fd)
        tty.setcbreak(fd)
    src = keys_in if keys_in is not None else sys.stdin
    print(f'virtual joystick on {host}:{port}, axis {axis}: ' + (
        f'{signal} of amplitude {amplitude:g} at {frequency_hz:g} Hz (Ctrl-C ends)'
        if signal else 'left/right arrows (a/d) step, 0-9 set, - flips, space centres, '
        'q quits'), file=out, flush=True)
    t0 = time.monotonic()
    k = 0
    try:
        while not state.done and not (seconds and time.monotonic() - t0 >= seconds):
            if signal is not None:
                value = signal_value(signal, time.monotonic() - t0, amplitude, frequency_hz)
            else:
                ready = select.select([src], [], [], 0)[0] if fd is not None else [src]
                if ready:
                    data = os.read(fd, 64).decode(errors='replace') if fd is not None \
                        else src.read(1)
                    if data == '' and fd is None:
                        state.done = True  # the end of the keys given
                    for key in _keys(data):
                        state.key(key)
                value = state.value
            send_virtual(port, {axis: value}, host=host)
            if k % 10 == 0:
                print(f'\r{value:+.2f} {_bar(value)}', end='', file=out, flush=True)
            k += 1
            time.sleep(max(0.0, t0 + k / SEND_HZ - time.monotonic()))
    except KeyboardInterrupt:
        pass
    finally:
        try:
            send_virtual(port, {axis: 0.0}, host=host)  # let go: centred
        except OSError:
            pass
        if old is not None:
            import termios
            termios.tcsetattr(fd, termios.TCSADRAIN, old)
        print('', file=out, flush=True)
    return 0
