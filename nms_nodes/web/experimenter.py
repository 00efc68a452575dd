"""The experimenter's view model: the run's progress, the nodes' health and rates, the plotted
signals decimated for the page, and the page's commands validated against the session's state.

ROS-free and thread-safe: the ``display`` node feeds it from its topics (``on_status``,
``on_control``, ``on_sample``) and from the orchestrator (``on_session``), sends
:meth:`ExperimenterModel.snapshot` and :meth:`ExperimenterModel.plot_batch` to the page
(``static/experimenter.html``) and carries out what :meth:`ExperimenterModel.pop_commands`
returns. Every time ``now`` is the caller's clock in seconds (one clock for one model); ``t``
of a sample is the run's time (s).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
import math
import threading
import time

__all__ = ['CHANNEL', 'COMMANDS', 'ExperimenterChannel', 'ExperimenterModel', 'HEALTHY_AGE_S',
           'LIMB_TASK_TOPIC', 'PLOT_PERIOD_S', 'PLOT_RATE_HZ', 'RATE_WINDOW_S',
           'SESSION_STATES', 'SNAPSHOT_PERIOD_S']

COMMANDS = ('start', 'pause', 'resume', 'abort', 'estop')
SESSION_STATES = ('waiting', 'running', 'paused', 'between', 'done', 'aborted')
#: A node is healthy when its last status is at most this old (s) and not an error: the
#: nodes report at 10 Hz, the orchestrator calls one silent for 0.8 s hung.
HEALTHY_AGE_S = 1.0
#: Statuses over this span (s) give a node's rate (ticks per second).
RATE_WINDOW_S = 2.0
#: Points per second and signal sent to the page (the signals arrive at up to 500 Hz).
PLOT_RATE_HZ = 30.0
#: The page's channel (``/ws/experimenter``) and how often it gets a snapshot and plots (s).
CHANNEL = 'experimenter'
SNAPSHOT_PERIOD_S = 0.25
PLOT_PERIOD_S = 0.05
#: The virtual limb's task record: its trial, block, kind and phase give the progress.
LIMB_TASK_TOPIC = '/nms/limb/task'

# the codes of the task record's kind and phase (nms_msgs_py.LIMB_KINDS, LIMB_PHASES; not
# imported: the web layer depends on no ROS message package)
_KINDS = {-1: 'calibration', 0: 'standard', 1: 'near', 2: 'far', 3: 'switch'}
_PHASES = ('ready', 'active', 'moving', 'feedback', 'void', 'done', 'pause', 'rest', 'mvc',
           'end of session')
# in which session states each command may be given (estop: always)
_ALLOWED = {'pause': ('running',), 'resume': ('paused',),
            'abort': ('running', 'paused', 'between', 'waiting')}
_REASON = "from the experimenter's view"
_REASON_CHARS = 200


class _Node:
    """What the view keeps of one node's statuses."""

    __slots__ = ('name', 'state', 'run', 'tick', 'seen', 'reason', 'ticks')

    def __init__(self, name: str):
        self.name = name
        self.state: str | None = None
        self.run: int | None = None
        self.tick: int | None = None
        self.seen: float | None = None
        self.reason: str | None = None
        self.ticks: deque[tuple[float, int]] = deque()

    def rate_hz(self, now: float) -> float | None:
        """Ticks per second over the last RATE_WINDOW_S of statuses; None with fewer than
        two statuses of one run's ticks, or when the last is older than the window."""
        if len(self.ticks) < 2 or self.seen is None or now - self.seen > RATE_WINDOW_S:
            return None
        (t0, k0), (t1, k1) = self.ticks[0], self.ticks[-1]
        if t1 - t0 <= 0.0:
            return None
        return (k1 - k0) / (t1 - t0)


class _Series:
    """One plotted signal: decimation state and the points not yet sent."""

    __slots__ = ('name', 'unit', 'last_kept', 'last_t', 'pending')

    def __init__(self, name: str, unit: str, cap: int):
        self.name, self.unit = name, unit
        self.last_kept: float | None = None  # caller's clock of the last point kept
        self.last_t: float | None = None     # run time of the last point kept
        self.pending: deque[list[float | None]] = deque(maxlen=cap)


class ExperimenterModel:
    """The experimenter's view of one experiment.

    Parameters
    ----------
    experiment : the experiment's name (``roll_tracking``, ``hardware_perturbation``,
        ``virtual_limb``), shown in the header.
    nodes : the node names shown, in this order (statuses of other nodes add rows).
    signals : ``(topic, field, unit)`` per plotted signal, e.g.
        ``('/nms/stick/state', 'x_s', 'rad')``.
    runs : runs of the session.
    person : a person is the subject (else a model subject).
    window_s : the strip charts' time span (s of run time).
    wait_for_start : the session waits for the experimenter's start.
    trials : scheduled trials of a virtual-limb session (for "trial 12 of 276" and the
        fraction); None: unknown (``on_session`` may give it as ``'trials'``).
    """

    def __init__(self, experiment: str, nodes: list[str], signals: list[tuple[str, str, str]],
                 *, runs: int, person: bool, window_s: float = 10.0, wait_for_start: bool,
                 trials: int | None = None):
        if runs < 1:
            raise ValueError(f'runs must be >= 1, not {runs}')
        if not window_s > 0.0:
            raise ValueError(f'window_s must be > 0, not {window_s}')
        self.experiment = experiment
        self.runs = int(runs)
        self.person = bool(person)
        self.window_s = float(window_s)
        self.wait_for_start = bool(wait_for_start)
        self.trials = trials
        self._lock = threading.Lock()
        self._nodes = {n: _Node(n) for n in nodes}
        cap = int(math.ceil(self.window_s * PLOT_RATE_HZ)) + 1
        self._series: dict[str, _Series] = {}
        self._by_topic: dict[str, list[tuple[str, _Series]]] = {}
        for topic, fld, unit in signals:
            name = f'{topic} {fld}'
            if name in self._series:
                raise ValueError(f'signal {name!r} listed twice')
            s = _Series(name, unit, cap)
            self._series[name] = s
            self._by_topic.setdefault(topic, []).append((fld, s))
        self._state = 'waiting'
        self._session_seen = False  # the orchestrator's states override the control's
        self._run: int | None = None
        self._message = ''
        self._n_ticks: int | None = None
        self._trial: dict | None = None
        self._task: dict[str, int] | None = None  # the limb task's last trial/block/kind/phase
        self._pending: set[str] = set()   # accepted and not yet carried out (state unchanged)
        self._queue: list[dict] = []

    # ------------------------------------------------------------------ inputs
    def on_status(self, st: dict, now: float):
        """One ``/nms/status`` body (``node``, ``state``, ``run``, ``tick``, ``reason``...)."""
        name = st.get('node')
        if not isinstance(name, str) or not name:
            return
        with self._lock:
            nd = self._nodes.get(name)
            if nd is None:
                nd = self._nodes[name] = _Node(name)
            run, tick = st.get('run'), st.get('tick')
            tick = int(tick) if isinstance(tick, (int, float)) and math.isfinite(tick) else None
            # a new run, a restart or no tick: the rate starts again
            if tick is None or run != nd.run or (nd.ticks and tick < nd.ticks[-1][1]):
                nd.ticks.clear()
            if tick is not None:
                nd.ticks.append((now, tick))
                while nd.ticks and nd.ticks[0][0] < now - RATE_WINDOW_S:
                    nd.ticks.popleft()
            nd.state = str(st.get('state')) if st.get('state') is not None else None
            nd.run, nd.tick, nd.seen = run, tick, now
            reason = st.get('reason')
            nd.reason = _one_line(str(reason)) if reason else None

    def on_control(self, cmd: dict, now: float):
        """One ``/nms/control`` body: ``prepare`` gives the run, its ticks and its trial."""
        op = cmd.get('cmd')
        with self._lock:
            if op == 'prepare':
                self._run = _int(cmd.get('run'), self._run)
                self._n_ticks = _int(cmd.get('n_ticks'), None)
                trial = cmd.get('trial')
                self._trial = trial if isinstance(trial, dict) else None
            elif op == 'go':
                self._run = _int(cmd.get('run'), self._run)
                if not self._session_seen:
                    self._set_state('running')
            elif op == 'stop' and not self._session_seen:
                self._set_state('between')

    def on_session(self, info: dict, now: float):
        """The orchestrator's session state: ``state``, ``run``, ``runs``, ``message``
        (and ``trials`` of a virtual-limb session)."""
        with self._lock:
            self._session_seen = True
            state = info.get('state')
            if state in SESSION_STATES:
                self._set_state(state)
            self._run = _int(info.get('run'), self._run)
            runs = _int(info.get('runs'), None)
            if runs is not None and runs >= 1:
                self.runs = runs
            trials = _int(info.get('trials'), None)
            if trials is not None and trials >= 1:
                self.trials = trials
            if 'message' in info:
                self._message = _one_line(str(info.get('message') or ''))

    def on_sample(self, topic: str, t: float, values: dict[str, float], now: float):
        """One record of a plotted topic (or of the limb task), at run time ``t`` (s).

        Decimation: a signal keeps a sample when at least 1 / PLOT_RATE_HZ of the caller's
        clock has passed since the last it kept, or when the run time went back (a new
        run), so the page gets at most PLOT_RATE_HZ points per second and signal whatever
        the run's clock (real time or faster in lock-step)."""
        with self._lock:
            if topic == LIMB_TASK_TOPIC and 'trial' in values:
                self._task = {k: _int(values.get(k), -1) for k in ('trial', 'block', 'kind',
                                                                   'phase')}
            for fld, s in self._by_topic.get(topic, ()):
                v = values.get(fld)
                if v is None:
                    continue
                back = s.last_t is not None and t < s.last_t
                if not back and s.last_kept is not None \
                        and now - s.last_kept < 1.0 / PLOT_RATE_HZ:
                    continue
                s.last_kept, s.last_t = now, t
                v = float(v)
                s.pending.append([float(t), v if math.isfinite(v) else None])

    # ------------------------------------------------------------------ outputs
    def snapshot(self, now: float) -> dict:
        """The page's state: ``type`` ('snapshot'), ``experiment``, ``person``, ``state``,
        ``run``, ``runs``, ``progress`` ({'label', 'fraction': 0..1 or None}),
        ``condition``, ``phase`` (the limb task's, else None), ``nodes`` ([{'name',
        'state', 'run', 'tick', 'rate_hz', 'age_s', 'healthy', 'reason'}], in the order
        given, then the others as they appear), ``signals`` ([{'name', 'unit'}]),
        ``window_s``, ``message`` and ``buttons`` ({command: enabled})."""
        with self._lock:
            label, fraction = self._progress()
            return {
                'type': 'snapshot', 'experiment': self.experiment, 'person': self.person,
                'state': self._state, 'run': self._run, 'runs': self.runs,
                'progress': {'label': label, 'fraction': fraction},
                'condition': self._condition(), 'phase': self._phase(),
                'nodes': [self._node_row(nd, now) for nd in self._nodes.values()],
                'signals': [{'name': s.name, 'unit': s.unit} for s in self._series.values()],
                'window_s': self.window_s, 'message': self._message,
                'buttons': {c: self._allowed(c) is None for c in COMMANDS},
            }

    def plot_batch(self) -> dict | None:
        """The points kept since the last batch: ``{'type': 'plot', 'series': {name:
        [[t, v], ...]}}`` (v None for a non-finite value), None if there are none."""
        with self._lock:
            series = {}
            for s in self._series.values():
                if s.pending:
                    series[s.name] = list(s.pending)
                    s.pending.clear()
        return {'type': 'plot', 'series': series} if series else None

    def command(self, msg: dict, now: float) -> dict:
        """A page's ``{'type': 'command', 'cmd', 'reason'?}`` checked against the state:
        the acknowledgement ``{'type': 'ack', 'cmd', 'ok', 'message'}`` (a one-line
        message); an accepted command is queued for :meth:`pop_commands`."""
        cmd = msg.get('cmd') if isinstance(msg, dict) else None
        if not isinstance(msg, dict) or msg.get('type') != 'command':
            return _ack(cmd, False, 'not a command message (expected {"type": "command", '
                        '"cmd": ...})')
        if cmd not in COMMANDS:
            return _ack(cmd, False, f'unknown command {_one_line(repr(cmd))[:40]} (one of '
                        f'{", ".join(COMMANDS)})')
        reason = msg.get('reason')
        reason = _one_line(str(reason))[:_REASON_CHARS] if reason else _REASON
        with self._lock:
            why = self._allowed(cmd)
            if why is not None:
                return _ack(cmd, False, why)
            if cmd != 'estop':  # until the state changes, once is enough
                self._pending.add(cmd)
            self._queue.append({'cmd': cmd, 'reason': reason, 'at': now,
                                'state': self._state, 'run': self._run})
        return _ack(cmd, True, _DONE[cmd])

    def pop_commands(self) -> list[dict]:
        """The accepted commands since the last call, oldest first: ``{'cmd', 'reason',
        'at' (the caller's clock), 'state', 'run'}`` (the state they were accepted in)."""
        with self._lock:
            out, self._queue = self._queue, []
        return out

    # ------------------------------------------------------------------ helpers
    def _set_state(self, state: str):
        if state != self._state:
            self._pending.clear()
        self._state = state

    def _allowed(self, cmd: str) -> str | None:
        """None if ``cmd`` may be given now, else why not (one line)."""
        if cmd == 'estop':
            return None
        if cmd in self._pending:
            return f'{cmd} already requested (waiting for the session to follow)'
        if cmd == 'start':
            if not self.wait_for_start:
                return 'start: this session does not wait for a start (it starts by itself)'
            ok: tuple[str, ...] = ('waiting',)
        else:
            ok = _ALLOWED[cmd]
        if self._state in ok:
            return None
        return f'{cmd} is not possible while {self._state} (only while {" or ".join(ok)})'

    def _progress(self) -> tuple[str, float | None]:
        if self._task is not None and self._task['phase'] >= 0:
            return self._limb_progress()
        run, runs = self._run, self.runs
        if run is None:
            return (f'not started, {runs} run{"s" if runs != 1 else ""}', 0.0)
        if self._state == 'done':
            return (f'run {run} of {runs}, done', 1.0)
        within = 0.0
        ticks = [nd.tick for nd in self._nodes.values() if nd.run == run
                 and nd.tick is not None and nd.state in ('running', 'done')]
        if ticks and self._n_ticks:
            within = min(1.0, max(0.0, min(ticks) / self._n_ticks))
        label = f'run {run} of {runs}'
        if self._state == 'aborted':
            label += ', aborted'
        return label, min(1.0, max(0.0, (run - 1 + within) / runs))

    def _limb_progress(self) -> tuple[str, float | None]:
        task = self._task
        assert task is not None
        of = f' of {self.trials}' if self.trials else ''
        if task['phase'] == len(_PHASES) - 1:
            return 'end of session', 1.0
        if task['trial'] < 0:
            return 'calibration', 0.0 if self.trials else None
        n = task['trial'] + 1
        label = f'trial {n}{of}, block {task["block"]}, {_KINDS.get(task["kind"], "?")}'
        fraction = min(1.0, task['trial'] / self.trials) if self.trials else None
        return label, fraction

    def _condition(self) -> str:
        task, trial = self._task, self._trial
        if task is not None:
            if task['trial'] < 0:
                return 'calibration'
            return f'block {task["block"]}, {_KINDS.get(task["kind"], "?")}'
        if trial is not None:
            try:
                return _trial_text(trial)
            except (KeyError, TypeError, ValueError):
                return f'run {self._run}: trial {_one_line(str(trial))[:80]}'
        return f'run {self._run}' if self._run is not None else ''

    def _phase(self) -> str | None:
        if self._task is None or not 0 <= self._task['phase'] < len(_PHASES):
            return None
        return _PHASES[self._task['phase']]

    def _node_row(self, nd: _Node, now: float) -> dict:
        age = None if nd.seen is None else max(0.0, now - nd.seen)
        rate = nd.rate_hz(now)
        return {'name': nd.name, 'state': nd.state, 'run': nd.run, 'tick': nd.tick,
                'rate_hz': None if rate is None else round(rate, 1),
                'age_s': None if age is None else round(age, 2),
                'healthy': age is not None and age <= HEALTHY_AGE_S and nd.state != 'error',
                'reason': nd.reason}


_DONE = {'start': 'start: the session starts',
         'pause': 'pause: the session holds before the next run or trial',
         'resume': 'resume: the session goes on',
         'abort': 'abort: the run ends (the stick brakes to rest, the bag is closed)',
         'estop': 'e-stop sent: the stick goes to its safe state'}


def _trial_text(trial: dict) -> str:
    """A hardware-perturbation trial as 'test 12: +3.0 N, signal +1, rep 2' or
    'calibration hold 3: -4.0 Nm' (1-based, as the orchestrator's run lines)."""
    if trial['kind'] == 'calibration':
        moment = float(trial['offset_force']) * float(trial.get('lever', 0.35))
        return f'calibration hold {int(trial["index"]) + 1}: {moment:+.1f} Nm'
    return (f'test {int(trial["index"]) + 1}: {float(trial["offset_force"]):+.1f} N, signal '
            f'{int(trial["signal"]):+d}, rep {int(trial["repetition"]) + 1}')


def _ack(cmd, ok: bool, message: str) -> dict:
    return {'type': 'ack', 'cmd': cmd if isinstance(cmd, str) else None, 'ok': ok,
            'message': message}


def _int(x, default):
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        return default
    return int(x)


def _one_line(s: str) -> str:
    return ' '.join(s.split())


class ExperimenterChannel:
    """The model on a web server's channel: a snapshot to each new page, the page's commands
    validated and acknowledged, snapshots every SNAPSHOT_PERIOD_S and plot batches every
    PLOT_PERIOD_S from a daemon thread.

    Parameters
    ----------
    server : a :class:`nms_nodes.web.server.WebServer` (``add_channel``, ``broadcast``,
        ``send``, ``clients``), not imported here.
    model : the :class:`ExperimenterModel` shown.
    on_command : called (in the server's thread) after a command was accepted and queued,
        e.g. an rclpy guard condition's ``trigger``: the node then takes it with
        ``model.pop_commands()`` at once rather than at its next poll (an e-stop).
    clock : the model's clock (s).
    """

    def __init__(self, server, model: ExperimenterModel, *,
                 on_command: Callable[[], None] | None = None,
                 clock: Callable[[], float] = time.monotonic, channel: str = CHANNEL):
        self.server, self.model, self.channel = server, model, channel
        self.on_command = on_command
        self.clock = clock
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        server.add_channel(channel, on_message=self._message, on_connect=self._connect)

    def _connect(self, client_id: int) -> list[dict]:
        return [self.model.snapshot(self.clock())]

    def _message(self, client_id: int, msg: dict):
        if msg.get('type') != 'command':
            return
        ack = self.model.command(msg, self.clock())
        if ack['ok'] and self.on_command is not None:
            self.on_command()
        self.server.send(self.channel, client_id, ack)
        # the page sees the state the command was taken in at once, not in 0.25 s
        self.server.send(self.channel, client_id, self.model.snapshot(self.clock()))

    def start(self) -> 'ExperimenterChannel':
        if self._thread is None:
            self._thread = threading.Thread(target=self._pump, name='experimenter',
                                            daemon=True)
            self._thread.start()
        return self

    def stop(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)

    def _pump(self):
        next_snap = 0.0
        while not self._stop.wait(PLOT_PERIOD_S):
            batch = self.model.plot_batch()  # taken with no page too: no old points later
            if not self.server.clients(self.channel):
                continue
            if batch is not None:
                self.server.broadcast(self.channel, batch)
            now = self.clock()
            if now >= next_snap:
                self.server.broadcast(self.channel, self.model.snapshot(now))
                next_snap = now + SNAPSHOT_PERIOD_S
