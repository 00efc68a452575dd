"""A USB joystick or gamepad as the person's side stick: the device layer (ROS-free, SDL 2).

Anything SDL 2 sees as a joystick works (USB HID joysticks, gamepads). One axis is read;
:class:`AxisMap` turns its deflection into the output (a moment in Nm, or a stick position in
rad), with a dead band, a gain and an optional sign flip. SDL is initialised once per process,
lazily, for its joystick subsystem only (``SDL_VIDEODRIVER=dummy``, no signal handlers: SDL
would otherwise take over SIGTERM and the orchestrator could not stop the node). Every SDL call
is made under one module lock. One reader thread per process samples the open devices every
millisecond (:data:`POLL_S`); :meth:`Device.read` takes the newest sample without calling SDL,
so SDL's hot-plug scan (inside SDL_JoystickUpdate, every 3 s) cannot stall the caller; a sample
older than ``max_age_s`` reads as a lost device.

The virtual device (``open_device('virtual', ...)``) is an SDL virtual gamepad attached in this
process (6 axes, 16 buttons, named ``nms virtual joystick``); since it exists only inside the
process that attached it, it is fed from outside over UDP on ``127.0.0.1:port``. A daemon
thread receives the datagrams and only stores the newest values; the reader thread applies them
to the virtual device and then reads it back through the same SDL calls as a real device.

Datagram format (one UTF-8 JSON object per datagram; :func:`send_virtual` writes it)::

    {"axes": [a0, a1, ...], "buttons": 5}      # axes 0.. in order
    {"axes": {"0": a0, "3": a3}}               # only the axes named

    {"unplug": true}                           # the cable pulled (unplug_virtual)

``axes`` values are numbers in [-1, 1] (full deflection; they are stored as the int16
``round(a * 32767)``), ``buttons`` is the bit mask of pressed buttons (bit i = button i,
0 <= mask < 2**16). Both keys are optional: what a datagram does not name keeps its value.
``unplug`` detaches the virtual device at the reader's next look, which then finds it gone
through SDL as it would a real one (``DeviceLost`` from the next :meth:`Device.read`).
A datagram that is not such an object (not JSON, another key, an axis or a bit the device does
not have, a value outside [-1, 1] or not finite) is ignored and counted in
:attr:`Device.bad_datagrams`.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass
import json
import math
import os
import socket
import threading
import time
from typing import Any
import warnings

from nms_nodes.errors import ConfigError, DeviceError, DeviceLost

__all__ = ['AXIS_FULL', 'AxisMap', 'Device', 'DeviceError', 'DeviceLost', 'list_devices',
           'open_device', 'send_virtual', 'unplug_virtual', 'VIRTUAL_AXES', 'VIRTUAL_BUTTONS',
           'VIRTUAL_NAME']

#: SDL's axis value at full deflection (int16); raw = value / AXIS_FULL, clipped to [-1, 1].
AXIS_FULL = 32767
#: The virtual gamepad: SDL's game-controller layout (2 sticks, 2 triggers) and its buttons.
VIRTUAL_AXES = 6
VIRTUAL_BUTTONS = 16
VIRTUAL_NAME = 'nms virtual joystick'
_VIRTUAL_NAME_C = VIRTUAL_NAME.encode()  # module-lifetime bytes: SDL gets a pointer to them

#: The reader thread's period (s): a sample is about this old when read.
POLL_S = 0.001
#: :func:`open_device`'s max_age_s.
DEFAULT_MAX_AGE_S = 0.25

_RECV_TIMEOUT_S = 0.1  # how often the feed thread looks at its stop flag
_MAX_DATAGRAM = 65507


@dataclass(frozen=True)
class AxisMap:
    """Which axis is read and how its deflection becomes the output.

    Parameters
    ----------
    axis : SDL axis index (0-based).
    gain : output at full deflection (Nm in moment mode, rad in position mode).
    dead_band : fraction of full deflection read as 0, in [0, 0.5] (a centred stick that
        does not quite return to 0 commands nothing).
    invert : flip the output's sign (the axis points the other way than the stick).
    """

    axis: int = 0
    gain: float = 1.0
    dead_band: float = 0.05
    invert: bool = False

    def __post_init__(self):
        if isinstance(self.axis, bool) or not isinstance(self.axis, int) or self.axis < 0:
            raise ConfigError(f'joystick axis map: axis {self.axis!r} is not an index >= 0')
        if not isinstance(self.gain, (int, float)) or not math.isfinite(self.gain):
            raise ConfigError(f'joystick axis map: gain {self.gain!r} is not a finite number')
        if not isinstance(self.dead_band, (int, float)) or not 0.0 <= self.dead_band <= 0.5:
            raise ConfigError(
                f'joystick axis map: dead_band {self.dead_band!r} outside [0, 0.5]')

    def value(self, raw: float) -> float:
        """Output for a deflection ``raw`` in [-1, 1] (clipped to it; NaN stays NaN).

        0 inside ``|raw| <= dead_band``; outside, ``gain * sign(raw) * (|raw| - db) / (1 - db)``:
        continuous at the band's edge and ``+-gain`` at ``+-1``; the sign flipped if ``invert``.
        """
        r = 1.0 if raw > 1.0 else -1.0 if raw < -1.0 else float(raw)
        m = abs(r)
        if m <= self.dead_band:
            return 0.0
        out = self.gain * math.copysign((m - self.dead_band) / (1.0 - self.dead_band), r)
        return -out if self.invert else out


# --- SDL, once per process -------------------------------------------------------------------

_LOCK = threading.RLock()  # every SDL call: SDL's joystick API is not promised thread-safe
_sdl: Any = None


def _lib() -> Any:
    """The ``sdl2`` module with the joystick subsystem up (initialised on first use)."""
    global _sdl
    if _sdl is not None:
        return _sdl
    with _LOCK:
        if _sdl is not None:
            return _sdl
        os.environ.setdefault('SDL_VIDEODRIVER', 'dummy')
        try:
            with warnings.catch_warnings():
                warnings.filterwarnings('ignore', message='Using SDL2 binaries',
                                        category=UserWarning)
                import sdl2
        except (ImportError, RuntimeError) as exc:  # pysdl2 raises RuntimeError: no library
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise DeviceError(f'joystick: SDL 2 is not available ({msg})') from None
        # SDL's events subsystem would otherwise install SIGINT/SIGTERM handlers that only
        # queue a quit event: the process could no longer be stopped with SIGTERM.
        sdl2.SDL_SetHint(sdl2.SDL_HINT_NO_SIGNAL_HANDLERS, b'1')
        sdl2.SDL_SetHint(sdl2.SDL_HINT_JOYSTICK_ALLOW_BACKGROUND_EVENTS, b'1')
        if sdl2.SDL_Init(sdl2.SDL_INIT_JOYSTICK) != 0:
            raise DeviceError(f'joystick: SDL_Init failed ({_error(sdl2)})')
        # Nobody pumps SDL's event queue: read() polls the state (SDL_JoystickUpdate), and
        # queued joystick events would only pile up.
        sdl2.SDL_JoystickEventState(sdl2.SDL_IGNORE)
        _sdl = sdl2
        return _sdl


def _error(sdl) -> str:
    err = sdl.SDL_GetError()
    return err.decode('utf-8', 'replace') if err else 'no reason given'


def _text(b) -> str:
    return b.decode('utf-8', 'replace') if b else ''


def _guid(sdl, guid) -> str:
    buf = ctypes.create_string_buffer(33)
    sdl.SDL_JoystickGetGUIDString(guid, buf, 33)
    return buf.value.decode('ascii', 'replace')


def _joysticks(sdl) -> list[tuple[int, str, str]]:
    """(index, name, guid) of every joystick SDL sees now (hot-plugging looked at first)."""
    sdl.SDL_JoystickUpdate()
    return [(i, _text(sdl.SDL_JoystickNameForIndex(i)),
             _guid(sdl, sdl.SDL_JoystickGetDeviceGUID(i)))
            for i in range(sdl.SDL_NumJoysticks())]


def _inventory(found) -> str:
    if not found:
        return 'SDL sees no joystick'
    n = len(found)
    listed = ', '.join(f'{i} {nm!r}' for i, nm, _ in found)
    return f'{n} joystick{"s" if n != 1 else ""}: {listed}'


def list_devices() -> list[dict]:
    """Every joystick SDL sees: ``index``, ``name``, ``guid``, ``axes``, ``buttons``,
    ``virtual`` (``axes``/``buttons`` None for a device SDL cannot open)."""
    with _LOCK:
        sdl = _lib()
        out = []
        for i, name, guid in _joysticks(sdl):
            axes = buttons = None
            js = sdl.SDL_JoystickOpen(i)  # SDL 2 counts axes of open joysticks only
            if js:
                axes = int(sdl.SDL_JoystickNumAxes(js))
                buttons = int(sdl.SDL_JoystickNumButtons(js))
                sdl.SDL_JoystickClose(js)  # reference-counted: a Device's handle stays open
            out.append({'index': i, 'name': name, 'guid': guid, 'axes': axes,
                        'buttons': buttons, 'virtual': bool(sdl.SDL_JoystickIsVirtual(i))})
        return out


# --- the UDP feed of a virtual device --------------------------------------------------------

_UNPLUG: tuple[dict[int, int], int | None] = ({}, None)  # _parse: unplug (by identity)


def _parse(data: bytes, naxes: int, nbuttons: int) -> tuple[dict[int, int], int | None] | None:
    """(axis -> int16, buttons or None) of a datagram, :data:`_UNPLUG` for ``{"unplug":
    true}``; None if it is malformed."""
    try:
        msg = json.loads(data.decode('utf-8'))
    except (UnicodeDecodeError, ValueError):
        return None
    if msg == {'unplug': True}:
        return _UNPLUG
    if not isinstance(msg, dict) or not set(msg) <= {'axes', 'buttons'}:
        return None
    axes = msg.get('axes', {})
    if isinstance(axes, list):
        items = list(enumerate(axes))
    elif isinstance(axes, dict):
        try:
            items = [(int(k), v) for k, v in axes.items() if str(int(k)) == k]
        except ValueError:
            return None
        if len(items) != len(axes):
            return None
    else:
        return None
    values = {}
    for k, v in items:
        if not 0 <= k < naxes or isinstance(v, bool) or not isinstance(v, (int, float)) \
                or not -1.0 <= v <= 1.0:  # NaN fails the range test too
            return None
        values[k] = round(v * AXIS_FULL)
    buttons = msg.get('buttons')
    if buttons is not None and (isinstance(buttons, bool) or not isinstance(buttons, int)
                                or not 0 <= buttons < 1 << nbuttons):
        return None
    return values, buttons


class _Feed:
    """Receives a virtual device's datagrams; keeps the newest values until the reader applies
    them (the thread makes no SDL call)."""

    def __init__(self, port: int, naxes: int, nbuttons: int, label: str):
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind(('127.0.0.1', port))
        except OSError as exc:
            self._sock.close()
            raise DeviceError(f'joystick device {label!r}: cannot listen on UDP 127.0.0.1:'
                              f'{port} ({exc.strerror or exc})') from None
        self._sock.settimeout(_RECV_TIMEOUT_S)
        self.port = self._sock.getsockname()[1]
        self._naxes, self._nbuttons = naxes, nbuttons
        self._lock = threading.Lock()
        self._axes = [0] * naxes  # at rest: SDL starts a gamepad's triggers at -32768
        self._buttons = 0
        self._dirty = True
        self.unplugged = False
        self.datagrams = 0
        self.bad_datagrams = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f'joystick-feed-{self.port}',
                                        daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                data = self._sock.recv(_MAX_DATAGRAM)
            except socket.timeout:
                continue
            except OSError:
                return  # closed
            if self._stop.is_set():
                return  # close()'s wake-up call
            parsed = _parse(data, self._naxes, self._nbuttons)
            with self._lock:
                if parsed is None:
                    self.bad_datagrams += 1
                    continue
                if parsed is _UNPLUG:
                    self.unplugged = True
                    self.datagrams += 1
                    continue
                axes, buttons = parsed
                for k, v in axes.items():
                    self._axes[k] = v
                if buttons is not None:
                    self._buttons = buttons
                self._dirty = True
                self.datagrams += 1

    def take(self) -> tuple[list[int], int] | None:
        """The newest values if any arrived since the last call, else None."""
        with self._lock:
            if not self._dirty:
                return None
            self._dirty = False
            return list(self._axes), self._buttons

    def close(self):
        self._stop.set()
        try:  # wake the thread now rather than at its next receive timeout
            self._sock.sendto(b'', ('127.0.0.1', self.port))
        except OSError:
            pass
        self._thread.join(timeout=5 * _RECV_TIMEOUT_S)
        self._sock.close()


def unplug_virtual(port: int, host: str = '127.0.0.1') -> None:
    """Pull a virtual device's cable: it is detached at its next read (module docstring)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.sendto(b'{"unplug": true}', (host, port))


def send_virtual(port: int, axes: dict[int, float] | list[float], buttons: int = 0,
                 host: str = '127.0.0.1') -> None:
    """Send one datagram to a virtual device: the axes given (values in [-1, 1]) and the
    buttons' bit mask (see the module docstring for the format)."""
    if isinstance(axes, dict):
        items = list(axes.items())
        payload: Any = {str(int(k)): float(v) for k, v in items}
    else:
        items = list(enumerate(axes))
        payload = [float(v) for v in axes]
    for k, v in items:
        if not -1.0 <= float(v) <= 1.0:
            raise DeviceError(f'joystick send_virtual: axis {k} value {v!r} outside [-1, 1]')
    if isinstance(buttons, bool) or not isinstance(buttons, int) or buttons < 0:
        raise DeviceError(f'joystick send_virtual: buttons {buttons!r} is not a bit mask')
    data = json.dumps({'axes': payload, 'buttons': buttons}).encode()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.sendto(data, (host, port))


# --- devices ---------------------------------------------------------------------------------

#: How to go on without a device (the end of the one line that says there is none).
TRY_VIRTUAL = ('; to try without one: --set nodes.joystick.device=virtual, then nms joystick '
               'virtual in a second terminal (docs/person.md)')


def _select(sdl, device: str) -> int:
    """The device index that the device string names (see :func:`open_device`)."""
    found = _joysticks(sdl)
    key = device.strip().lower()
    if key in ('', 'first'):
        if not found:
            raise DeviceError(f'joystick device {device!r}: no joystick connected '
                              f'(SDL sees none){TRY_VIRTUAL}')
        return 0
    hits = [f for f in found if f[2].lower() == key]  # a GUID first: it may be all digits
    if not hits and key.isdecimal():
        i = int(key)
        if i >= len(found):
            raise DeviceError(f'joystick device {device!r}: not found ({_inventory(found)})'
                              + (TRY_VIRTUAL if not found else ''))
        return i
    hits = hits or [f for f in found if key in f[1].lower()]
    if not hits:
        raise DeviceError(f'joystick device {device!r}: not found ({_inventory(found)})'
                          + (TRY_VIRTUAL if not found else ''))
    if len(hits) > 1:
        raise DeviceError(f'joystick device {device!r}: matches {len(hits)} joysticks ('
                          + ', '.join(f'{i} {nm!r}' for i, nm, _ in hits)
                          + '); give its index')
    return hits[0][0]


def _attach_virtual(sdl) -> int:
    desc = sdl.SDL_VirtualJoystickDesc()
    desc.version = sdl.SDL_VIRTUAL_JOYSTICK_DESC_VERSION
    desc.type = sdl.SDL_JOYSTICK_TYPE_GAMECONTROLLER
    desc.naxes, desc.nbuttons = VIRTUAL_AXES, VIRTUAL_BUTTONS
    desc.name = _VIRTUAL_NAME_C
    index = sdl.SDL_JoystickAttachVirtualEx(ctypes.byref(desc))
    if index < 0:
        raise DeviceError(f"joystick device 'virtual': SDL cannot attach a virtual "
                          f'joystick ({_error(sdl)})')
    return int(index)


def _detach_virtual(sdl, instance_id: int):
    for i in range(sdl.SDL_NumJoysticks()):  # indices shift as devices come and go
        if sdl.SDL_JoystickGetDeviceInstanceID(i) == instance_id:
            sdl.SDL_JoystickDetachVirtual(i)
            return


def open_device(device: str, axis_map: AxisMap, *, virtual_port: int = 0,
                max_age_s: float = DEFAULT_MAX_AGE_S) -> Device:
    """Open the joystick that ``device`` names.

    Parameters
    ----------
    device : ``''`` or ``'first'``: the first joystick; a decimal index ``'N'``; an exact
        GUID (32 hex digits, any case); otherwise a case-insensitive substring of the name
        (it must match one joystick only). ``'virtual'``: attach an SDL virtual gamepad in
        this process, fed over UDP (module docstring).
    axis_map : the axis read and its mapping.
    virtual_port : UDP port of a virtual device on 127.0.0.1 (0: a free one; see
        :attr:`Device.port`).
    max_age_s : a sample older than this when read is a lost device (see :meth:`Device.read`).

    Raises
    ------
    DeviceError : no such joystick, the axis is not on it, SDL cannot open it (one line).
    """
    if not isinstance(device, str):
        raise DeviceError(f'joystick device {device!r}: not a string')
    if not 0.0 < max_age_s < math.inf:
        raise DeviceError(f'joystick max_age_s {max_age_s!r}: not a positive time')
    with _LOCK:
        sdl = _lib()
        virtual = device.strip().lower() == 'virtual'
        index = _attach_virtual(sdl) if virtual else _select(sdl, device)
        js = sdl.SDL_JoystickOpen(index)
        if not js:
            err = _error(sdl)
            if virtual:
                sdl.SDL_JoystickDetachVirtual(index)
            raise DeviceError(f'joystick device {device!r}: SDL cannot open joystick {index} '
                              f'({err})')
        dev = Device(sdl, js, index, device, axis_map)
        if dev.axis_map.axis >= dev.axes:
            dev._release()
            if virtual:
                _detach_virtual(sdl, dev._instance)
            raise DeviceError(f'joystick device {device!r} ({dev.name!r}): axis '
                              f'{axis_map.axis} out of range (it has {dev.axes} axes'
                              + (f': 0..{dev.axes - 1})' if dev.axes else ')'))
        if virtual:
            dev.virtual = True
            try:
                dev._feed = _Feed(virtual_port, dev.axes, dev.buttons, device)
            except DeviceError:
                dev._release()
                _detach_virtual(sdl, dev._instance)
                raise
            dev.port = dev._feed.port
        dev.max_age_s = float(max_age_s)
        _READER.add(dev)  # sampled once now: read() has a sample from the start
        return dev


class _Reader:
    """The process's one SDL reader: every :data:`POLL_S` it applies the virtual devices'
    feeds, calls SDL_JoystickUpdate once and stores each open device's state. SDL's hot-plug
    detection runs inside SDL_JoystickUpdate every 3 s and may scan /dev/input: whatever it
    costs delays the samples here, not the node's tick (read() only takes the newest one).
    The thread runs while a device is open."""

    def __init__(self):
        self._devices: list[Device] = []
        self._thread: threading.Thread | None = None

    def add(self, dev: Device):
        """Register ``dev`` and sample it (caller holds _LOCK)."""
        self._devices.append(dev)
        self._poll([dev])
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name='joystick-reader',
                                            daemon=True)
            self._thread.start()

    def remove(self, dev: Device):
        """Caller holds _LOCK; the thread ends at its next look if no device is left."""
        if dev in self._devices:
            self._devices.remove(dev)

    def _poll(self, devices: list[Device]):
        sdl = devices[0]._sdl
        for d in devices:
            if d._feed is not None:
                d._apply_feed()
        sdl.SDL_JoystickUpdate()
        t_ns = time.monotonic_ns()
        for d in devices:
            d._sample(t_ns)

    def _run(self):
        while True:
            with _LOCK:
                if not self._devices:
                    self._thread = None
                    return
                self._poll(self._devices)
            time.sleep(POLL_S)


_READER = _Reader()


class Device:
    """An open joystick (see :func:`open_device`); :meth:`read` samples its axis and buttons.

    Attributes
    ----------
    name, guid : SDL's name and GUID string of the joystick.
    index : its SDL device index when opened (indices shift as devices come and go).
    axes, buttons : how many it has.
    port : UDP port of a virtual device's feed (0 for a real device).
    virtual : True for ``open_device('virtual', ...)``.
    device : the device string it was opened with.
    """

    def __init__(self, sdl, js, index: int, device: str, axis_map: AxisMap):
        self._sdl, self._js = sdl, js
        self.device = device
        self.axis_map = axis_map
        self.index = index
        self.name = _text(sdl.SDL_JoystickName(js))
        self.guid = _guid(sdl, sdl.SDL_JoystickGetGUID(js))
        self.axes = int(sdl.SDL_JoystickNumAxes(js))
        self.buttons = int(sdl.SDL_JoystickNumButtons(js))
        self._instance = int(sdl.SDL_JoystickInstanceID(js))
        self.port = 0
        self.virtual = False
        self._feed: _Feed | None = None
        self._applied_axes = [1 << 16] * self.axes  # not an int16: unknown, set them all
        self._applied_buttons: int | None = None  # unknown: set them all
        self._closed = False
        self.max_age_s = DEFAULT_MAX_AGE_S
        self.age_s = 0.0  # of the sample the last read() returned
        self._slock = threading.Lock()  # the sample: the reader writes, read() takes
        self._lost = False
        self._last = (0, 0, time.monotonic_ns())

    @property
    def bad_datagrams(self) -> int:
        """Malformed datagrams the virtual feed ignored (0 for a real device)."""
        return self._feed.bad_datagrams if self._feed is not None else 0

    @property
    def datagrams(self) -> int:
        """Datagrams the virtual feed accepted (0 for a real device)."""
        return self._feed.datagrams if self._feed is not None else 0

    def read(self) -> tuple[float, float, int]:
        """The newest sample: ``(raw, value, buttons)``; :attr:`age_s` is set to its age.

        ``raw`` is the axis' deflection in [-1, 1] (SDL's int16 / 32767, clipped), ``value``
        is ``axis_map.value(raw)``, ``buttons`` the bit mask of pressed buttons (bit i =
        button i). The process's reader thread samples every open device each
        :data:`POLL_S`; read() makes no SDL call, so it never waits on SDL.

        Raises
        ------
        DeviceLost : the joystick is no longer attached, or the newest sample is older than
            ``max_age_s`` (SDL stalled: the value is not the person's any more).
        DeviceError : read after :meth:`close`.
        """
        with self._slock:
            closed, lost, (a, buttons, t_ns) = self._closed, self._lost, self._last
        if closed:
            raise DeviceError(f'joystick device {self.device!r}: read after close')
        if lost:
            raise DeviceLost(f'joystick device {self.device!r} ({self.name!r}): disconnected')
        self.age_s = age = (time.monotonic_ns() - t_ns) * 1e-9
        if age > self.max_age_s:
            raise DeviceLost(f'joystick device {self.device!r} ({self.name!r}): no sample '
                             f'for {age * 1e3:.0f} ms (max_age_s {self.max_age_s:g})')
        raw = max(-1.0, min(1.0, a / AXIS_FULL))
        return raw, self.axis_map.value(raw), buttons

    def _apply_feed(self):
        """A virtual device: the feed's newest values onto SDL's device (under _LOCK)."""
        sdl, js = self._sdl, self._js
        new = self._feed.take()
        if new is not None:  # set only what changed: each SDL call costs ~2 us
            axes, buttons = new
            for k, v in enumerate(axes):
                if v != self._applied_axes[k]:
                    sdl.SDL_JoystickSetVirtualAxis(js, k, v)
            changed = (1 << self.buttons) - 1 if self._applied_buttons is None \
                else buttons ^ self._applied_buttons
            for b in range(self.buttons):
                if changed >> b & 1:
                    sdl.SDL_JoystickSetVirtualButton(js, b, buttons >> b & 1)
            self._applied_axes, self._applied_buttons = axes, buttons
        if self._feed.unplugged and sdl.SDL_JoystickGetAttached(js):
            _detach_virtual(sdl, self._instance)

    def _sample(self, t_ns: int):
        """Take the state SDL_JoystickUpdate left (under _LOCK)."""
        sdl, js = self._sdl, self._js
        if not sdl.SDL_JoystickGetAttached(js):
            with self._slock:
                self._lost = True
            return
        a = sdl.SDL_JoystickGetAxis(js, self.axis_map.axis)
        buttons = 0
        for b in range(self.buttons):
            if sdl.SDL_JoystickGetButton(js, b):
                buttons |= 1 << b
        with self._slock:
            self._last = (a, buttons, t_ns)

    def _release(self):
        self._sdl.SDL_JoystickClose(self._js)
        with self._slock:
            self._closed = True

    def close(self):
        """Close the joystick; a virtual one is detached and its feed stopped. Idempotent."""
        with _LOCK:
            if self._closed:
                return
            _READER.remove(self)
            self._release()
            if self._feed is not None:
                _detach_virtual(self._sdl, self._instance)
        if self._feed is not None:
            self._feed.close()  # outside the lock: joins the thread

    def __enter__(self) -> Device:
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self):
        state = 'closed' if self._closed else f'index {self.index}'
        return f'<Device {self.name!r} {state} axis {self.axis_map.axis}>'
