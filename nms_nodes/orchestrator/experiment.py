"""The orchestrator: starts, supervises and stops the node processes of an experiment.

It replaces launch files (not available from PyPI). One experiment = one ROS domain with
discovery limited to this host, or to the subnet when a node runs on another host
(``hosts``, docs/multihost.md); every node is its own process with a generated
``--params-file``; the orchestrator talks to them over ``/nms/control`` and ``/nms/status``.

Every way a run can end early (a node's fault, a crash, a hang, Ctrl-C, SIGTERM, SIGHUP)
takes one path: the stick servo is told to stop and brakes to rest on the wire, the other
cores stop, the recorder records the braking and closes the bag, the manifest says why.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time
import uuid

from nms_msgs_py import (CONTROL_TOPIC, DISPLAY_FRAMES_TOPIC, estop_socket, EXPERIMENTER_TOPIC,
                         STATUS_TOPIC)
from nms_nodes import config as C
from nms_nodes import graph as G
from nms_nodes.errors import ConfigError, ExperimentError
from nms_nodes.orchestrator.hosts import host_clocks, multihost
from nms_nodes.orchestrator.manifest import finalise_manifests, write_manifest
from nms_nodes.orchestrator.placement import place, restore
from nms_nodes.orchestrator.processes import (exit_problems, fastdds_profile, kill_all,
                                              loop_guests, Proc, PROFILE_VARS, ros_env, spawn)
from nms_nodes.orchestrator.progress import RunProgress

__all__ = ['Orchestrator', 'run_experiment']

SAFE_WAIT_S = 4.0    # longest wait for the stick to report itself braked to rest
LIMB_STOP_WAIT_S = 0.3  # the virtual limb's voided-trial record reaches the recorder
LIMB_TRIAL_S = 4.5   # a virtual-limb trial's typical length (s), for the progress estimate
CLOSE_WAIT_S = 5.0   # longest wait for the recorder to close the bag
DISPLAY_WAIT_S = 2.0  # longest wait for the display's last frame reports of a run
CLOCK_PROBES = 5     # clock probes per node before each run of a multi-host experiment
PROBE_WAIT_S = 1.0   # longest wait for one probe's answers
REPLAY_END_S = 5.0   # longest wait for a replay's player to end on its own after the run
SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class Aborted(ExperimentError):
    """The experimenter aborted the run from their view (the path of Ctrl-C)."""

    def __init__(self, cmd: dict):
        super().__init__("aborted from the experimenter's view"
                         + (f' ({cmd["reason"]})' if cmd.get('reason') and 'view' not in
                            str(cmd['reason']) else ''))
        self.stamp_ns = int(cmd.get('stamp_ns') or time.time_ns())


class Interrupted(ExperimentError):
    """A signal ended the experiment (Ctrl-C, SIGTERM, SIGHUP)."""

    def __init__(self, signum: int, stamp_ns: int | None = None):
        name = signal.Signals(signum).name
        super().__init__('interrupted by SIGINT (Ctrl-C)' if name == 'SIGINT'
                         else f'terminated by {name}')
        self.stamp_ns = stamp_ns or time.time_ns()


def _stopped(p: Proc) -> bool:
    """The node's process is stopped (SIGSTOP, a debugger: state T or t in /proc)."""
    if not p.host.same_kernel:
        return False
    try:
        stat = Path(f'/proc/{p.popen.pid}/stat').read_text()
    except OSError:
        return False
    return stat[stat.rindex(')') + 2:][:1] in ('T', 't')  # the field after (comm)


class SignalWatch:
    """Calls ``on_signal(signum)`` from a thread of its own as a signal arrives (Python's
    wake-up fd; a Python handler must be installed for it to be written), while the main
    thread may sit in the executor's spin_once, which runs no Python handler until it
    returns. The main thread restores the previous wake-up fd with :meth:`close`."""

    def __init__(self, on_signal):
        import socket
        self._r, self._w = socket.socketpair()
        self._w.setblocking(False)
        self._old = signal.set_wakeup_fd(self._w.fileno(), warn_on_full_buffer=False)
        self.on_signal = on_signal
        self._thread = threading.Thread(target=self._run, name='signals', daemon=True)
        self._thread.start()

    def _run(self):
        while True:
            try:
                data = self._r.recv(64)
            except OSError:
                return
            if not data:
                return  # closed
            for signum in data:
                try:
                    self.on_signal(signum)
                except Exception:  # the main thread's path still follows the signal
                    pass

    def close(self):
        signal.set_wakeup_fd(self._old)
        self._w.close()  # the thread's recv returns b''
        self._thread.join(1.0)
        self._r.close()


def _check_port(host: str, port: int, key: str) -> None:
    """The display can serve on ``host:port`` (a WebError, a ConfigError naming ``key``, if
    not): the node's own bind, tried before any process starts."""
    from nms_nodes.web.server import listen
    if port:
        listen(host, port, key).close()


def check_out_dir(out: Path) -> None:
    """The run directory can be made and holds no runs yet (ConfigError otherwise)."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f'--out {out}: exists and is not a directory')
    if out.is_dir() and any(out.glob('run[0-9]*')):
        raise ConfigError(f'--out {out}: already holds runs; choose a new --out')
    try:
        (out / 'params').mkdir(parents=True, exist_ok=True)
        (out / 'logs').mkdir(exist_ok=True)
    except OSError as exc:
        raise ConfigError(f'--out {out}: cannot create it ({exc.strerror or exc})')


class Orchestrator:
    """Runs one validated :class:`~nms_nodes.config.Experiment` into ``out``.

    ``progress``: 'auto' | 'bar' | 'lines' | 'none' (see :class:`RunProgress`)."""

    def __init__(self, exp: C.Experiment, out: Path, *, echo=print, progress: str = 'none',
                 warn=None):
        self.exp, self.out, self.echo, self.progress_mode = exp, Path(out), echo, progress
        self.warn = warn or (lambda text: print(text, file=sys.stderr, flush=True))
        self.params = C.node_parameters(exp)
        self.core_nodes, self.node_names = exp.core_nodes, exp.node_names
        self.trials = exp.trials()
        self.ticks = exp.run_ticks()
        self.procs: dict[str, Proc] = {}
        self.exp_id = uuid.uuid4().hex  # in every command: the nodes take only ours
        self.node = None
        self.executor = None
        self._signalled = None   # (signum, stamp ns) of a signal not yet raised
        self._aborting = False   # in the abort path: signals are ignored (one abort only)
        self.cpus: dict = {}
        self._own_cpus: dict = {}
        self.hosts: dict = {}
        self.multihost = False
        self.clocks: dict = {}  # host spec -> its clock against ours (manifest 'hosts')
        self._probe = None      # the clock probe whose answers count (its t0)
        self.commands: list = []  # the experimenter's, from their view (/nms/experimenter)
        self.paused = False
        self.running = 0  # the run going on (0: none)
        self.started = not (self.params.get('display', {}).get('wait_for_start'))

    # --------------------------------------------------------------- life cycle
    def run(self) -> list[Path]:
        check_out_dir(self.out)
        self._check_domain_free()
        v = self.exp.values
        if v['experiment'] == 'roll_tracking' and not v['replay'] and not v['person']:
            from nms_nodes.design import identifiability_problems
            for text in identifiability_problems(self.exp):  # say so before the run
                self.warn(f'warning: {text}')
        self._check_sources()
        if v['person']:
            self.echo(f'a person takes part, as {self.exp.graph.person_role.role}')
        profile = self.out / 'params' / 'fastdds.xml'
        self.hosts = self.exp.values['hosts']
        self.multihost = multihost(self.hosts)
        transport = self.exp.values['dds_transport']
        profile.write_text(fastdds_profile(transport, self.multihost))
        env = ros_env(self.exp.values['domain_id'], profile,
                      'SUBNET' if self.multihost else 'LOCALHOST', transport)
        os.environ.update({k: env[k] for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE',
                                               'RMW_IMPLEMENTATION', *PROFILE_VARS)
                           if k in env})
        bags = []
        # Ctrl-C, SIGTERM and SIGHUP take the same path as a failed run
        old = {sig: signal.signal(sig, self._on_signal) for sig in SIGNALS}
        watch = SignalWatch(self._signal_now)
        try:
            self._start_ros()
            v = self.exp.values
            self.procs = spawn(self.out, self.node_names, self.params, env, self.exp_id,
                               self.hosts, loop_guests(self.exp.graph, v['process_layout']))
            self._wait_ready()
            urls = self.procs['display'].status.get('urls') if 'display' in self.procs else None
            if urls:
                self.echo(f"subject display: {urls['display']}  experimenter's view: "
                          f"{urls['experimenter']}" + (f"  foxglove: {urls['foxglove']}"
                                                       if urls.get('foxglove') else ''))
            # a node over ssh runs on another machine's CPUs (its local pid is ssh's)
            owner = {}  # (a guest's process is its host's: placed as its host)
            for n, p in self.procs.items():
                if p.host.same_kernel:
                    owner.setdefault(p.popen.pid, n)
            pids = {n: pid for pid, n in owner.items()}
            self.cpus, self._own_cpus = place(self.exp.values['cpu_layout'],
                                              self.exp.values['clock'], pids)
            for r in range(1, len(self.ticks) + 1):
                self._hold(r)
                bags.append(self._run_one(r))
            self._session('done', len(self.ticks), 'session complete')
            self._shutdown()
        except BaseException:
            # the nodes are asked to end first (a signal would shut rclpy down under a
            # callback that is still closing the bag or logging); signals only for the rest
            if self.node is not None and self.procs:
                try:
                    self._send(cmd='shutdown')
                    self._spin_until_exited(5.0)
                except Exception:  # the abort itself must not fail here
                    pass
            kill_all(self.procs.values())
            raise
        finally:
            self._stop_ros()
            restore(self._own_cpus)
            watch.close()
            for sig, handler in old.items():
                signal.signal(sig, handler)
        finalise_manifests(bags, self.procs)
        return bags

    def _check_domain_free(self):
        """Refuse, before anything starts (exit 2), a domain on which another experiment's
        stick servo runs on this host: it holds the domain's local e-stop port. (One on
        another host, or a graph without a stick, is found once the graph is up.)"""
        import socket
        domain = self.exp.values['domain_id']
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
            try:
                sock.bind(estop_socket(domain))
            except OSError:
                raise ConfigError(f'domain_id={domain}: another experiment runs on ROS '
                                  f'domain {domain} (its stick servo holds the local e-stop '
                                  f'port): choose another domain_id, or -1') from None

    def _start_ros(self):
        import rclpy
        from rclpy.experimental import EventsExecutor
        from std_msgs.msg import String
        from nms_nodes.nodes.qos import qos_profile
        self._rclpy, self._String = rclpy, String
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node('nms_orchestrator', context=self.context)
        self.control = self.node.create_publisher(String, CONTROL_TOPIC.name,
                                                  qos_profile(CONTROL_TOPIC.qos))
        self.node.create_subscription(String, STATUS_TOPIC.name, self._on_status,
                                      qos_profile(STATUS_TOPIC.qos))
        self.node.create_subscription(String, EXPERIMENTER_TOPIC.name, self._on_command,
                                      qos_profile(EXPERIMENTER_TOPIC.qos))
        self.executor = EventsExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _stop_ros(self):
        if self.node is not None:
            self.executor.remove_node(self.node)
            self.node.destroy_node()
            self._rclpy.try_shutdown(context=self.context)
            self.node = None

    def _on_status(self, msg):
        t3 = time.time_ns()  # a clock probe's answer: its arrival, first
        try:
            st = json.loads(msg.data)
        except ValueError:
            return
        name = st.get('node')
        p = self.procs.get(name)
        # a node of that name but another process: another experiment on this domain (a
        # node over ssh has a pid of its host's: its experiment id says it is ours)
        if p is not None and (st.get('pid') == p.popen.pid if p.host.same_kernel
                              else st.get('experiment') == self.exp_id):
            st['received'] = time.monotonic()
            pong = st.get('pong')
            if isinstance(pong, dict) and pong.get('t0') == self._probe:
                p.pongs.append((pong['t0'], pong['t1'], pong['t2'], t3))
            self.procs[name].status = st
            if 'safe' in st:
                self.procs[name].safe = st['safe']
            if st.get('state') == 'error' and not self.procs[name].fault:
                self.procs[name].fault = st
            if 'stats' in st or 'topics' in st:
                # the end-of-run event carries the report; heartbeats that repeat the state
                # afterwards do not, so keep it apart
                self.procs[name].report = st

    def _on_command(self, msg):
        try:
            cmd = json.loads(msg.data)
        except ValueError:
            return
        # (another experiment's display, on this domain by mistake, is not ours to obey)
        if isinstance(cmd, dict) and 'display' in self.procs \
                and cmd.get('experiment') in (None, self.exp_id):
            self.commands.append(cmd)

    def _check_commands(self):
        """The experimenter's commands: abort ends the run by the path of Ctrl-C; pause
        holds the session before its next run; start and resume let it go on."""
        while self.commands:
            cmd = self.commands.pop(0)
            op = cmd.get('cmd')
            if op == 'abort':
                raise Aborted(cmd)
            if self.exp.dynamic and self.running and op in ('pause', 'resume'):
                # a virtual-limb session is one run: its task holds the next trial
                self._send(cmd='pause', on=op == 'pause', run=self.running,
                           nodes=['virtual_limb_task'])
                self._session('paused' if op == 'pause' else 'running', self.running,
                              'the next trial waits at the start' if op == 'pause' else '')
            elif op == 'pause':
                self.paused = True
            elif op in ('start', 'resume'):
                self.paused, self.started = False, True

    def _session(self, state: str, run: int, message: str = ''):
        """The session's state, for the experimenter's view."""
        if 'display' in self.procs:
            trials = len(self.exp.limb_setup().trials()) if self.exp.dynamic else None
            self._send(cmd='session', state=state, run=run, runs=len(self.ticks),
                       message=message, trials=trials, nodes=['display'])

    def _hold(self, r: int):
        """Before run ``r``: wait for the experimenter's start (the first) or resume."""
        if self.started and not self.paused:
            return
        what = 'start' if not self.started else 'resume'
        self._session('waiting' if not self.started else 'paused', r,
                      f'press {what} to begin run {r}')
        self.echo(f"waiting for the experimenter's {what} (run {r}/{len(self.ticks)})")
        while not self.started or self.paused:
            self._check_procs()
            self._spin(0.05)

    @staticmethod
    def _on_signal(signum, frame):
        """The Python handler of Ctrl-C, SIGTERM and SIGHUP: it must exist for Python to write
        the wake-up fd that ``SignalWatch`` reads, and it does nothing else. It runs only when
        the executor's spin_once returns (up to 50 ms late), and wherever the main thread is
        then, inside rclpy's conversion of a message too, where an exception raised here
        became a RuntimeError and a traceback ("Unable to convert call argument '0' to Python
        object", seen in CI). The watcher notes the signal at once; the next spin raises it."""

    def _signal_now(self, signum: int):
        """The watcher thread, as the signal arrives: its stamp, and a running stick of
        this host stopped by its local port now (the main thread's abort path follows)."""
        if self._signalled is None:
            self._signalled = (signum, time.time_ns())
        r = self.running
        if r:
            stamp = self._signalled[1]
            self._stop_stick_locally(dict(cmd='stop', run=r, stamp_ns=stamp,
                                          reason=str(Interrupted(signum, stamp)),
                                          nodes=list(self.core_nodes)))

    def _check_signal(self):
        if self._signalled is not None and not self._aborting:
            signum, stamp = self._signalled
            self._signalled = None  # raised once: a second signal is a new one
            raise Interrupted(signum, stamp)

    def _spin(self, seconds: float):
        end = time.monotonic() + seconds
        while True:
            self._check_signal()
            if time.monotonic() >= end:
                return
            self.executor.spin_once(timeout_sec=max(0.0, min(0.05, end - time.monotonic())))

    # --------------------------------------------------------------- supervision
    def _check_procs(self):
        self._check_signal()  # first: the stick's fault from a signal's stop is the signal
        self._check_commands()
        now = time.monotonic()
        # nodes report at 10 Hz, also from their data path when busy; in real time the
        # stick's own watchdog (a few cycles) is what protects the person
        for p in self.procs.values():
            rc = p.popen.poll()
            if rc is not None:
                tail = p.tail()
                raise ExperimentError(f'{p.name} exited with code {rc}'
                                      + (f': {tail}' if tail else ''))
            if p.fault:
                raise ExperimentError(p.fault.get('reason', f'{p.name} reported an error'))
        limit = self.exp.values['hang_timeout_s']
        silent = [(now - p.status['received'], p.name) for p in self.procs.values()
                  if p.status.get('received') is not None]
        quiet, name = max(silent, default=(0.0, ''))
        if quiet > limit:
            # one stopped process can silence others (seen: the stick, or the arm, fell
            # silent after the controller was stopped, likely through Fast DDS shared
            # memory): a process the kernel has stopped is the cause, else the one silent
            # longest (to within a heartbeat: the others may have gone silent first)
            stopped = [(q, n) for q, n in silent if q > limit
                       and _stopped(self.procs[n])]
            quiet, name = max(stopped, default=(quiet, name))
            raise ExperimentError(f'{name} stopped responding (no status for {quiet:.1f} s'
                                  + (', its process stopped)' if stopped else ')'))

    def _wait(self, what: str, cond, timeout: float, progress=None):
        end = time.monotonic() + timeout
        while not cond():
            self._check_procs()
            if time.monotonic() > end:
                raise ExperimentError(f'timed out after {timeout:g} s waiting for {what}')
            self._spin(0.05)
            if progress:
                end = max(end, progress())

    def _wait_ready(self):
        t0 = time.monotonic()

        def ready():
            names = self.node.get_node_names()
            twice = sorted({n for n in self.node_names if names.count(n) > 1})
            if twice:  # its commands would reach our nodes, ours its nodes
                raise ExperimentError(f'another experiment runs on ROS domain '
                                      f'{self.exp.values["domain_id"]} (two {twice[0]} '
                                      f'nodes): choose another domain_id, or -1')
            return all(p.status.get('state') == 'ready' for p in self.procs.values())

        def which():
            return ', '.join(n for n, p in self.procs.items()
                             if p.status.get('state') != 'ready')
        try:
            self._wait('the node graph to connect', ready, self.exp.values['connect_timeout_s'])
        except ExperimentError as exc:
            if 'timed out' in str(exc):
                raise ExperimentError(f'{exc} (not ready: {which()})')
            raise
        self.echo(f'graph connected in {time.monotonic() - t0:.1f} s '
                  f'(ROS_DOMAIN_ID={self.exp.values["domain_id"]})')

    def _send(self, **cmd):
        self.control.publish(self._String(data=json.dumps({**cmd,
                                                           'experiment': self.exp_id})))

    # --------------------------------------------------------------- one run
    def _run_one(self, r: int) -> Path:
        """Run ``r`` (1-based, as ``runNN`` on disk and in every log)."""
        v = self.exp.values
        total = len(self.ticks)
        bag = self.out / f'run{r:0{max(2, len(str(total)))}d}'
        n = self.ticks[r - 1]
        trial = self.trials[r - 1].as_dict() if self.trials is not None else None
        seed = v['seed'] + r - 1
        for p in self.procs.values():
            p.report, p.safe = {}, {}
        t0 = time.monotonic()
        last = {'tick': -1, 't': time.monotonic()}
        sim_total = n / v['rate_hz']
        if self.exp.dynamic:  # a session ends when its trials are done: an estimate
            setup = self.exp.limb_setup()
            sim_total = setup.n_calibration / v['rate_hz'] + LIMB_TRIAL_S * len(setup.trials())
        bar = RunProgress(self.progress_mode, sim_total, f'run {r}/{total}')
        self.run_id, self.started_at = uuid.uuid4().hex, None
        self.clocks = self._measure_clocks()

        # a replay's first tick waits for the player to discover the stick (it waits up to
        # connect_timeout_s for it, then fails with its own line)
        grace = v['connect_timeout_s'] if v.get('replay') else 0.0

        def progress():
            tick = min((self.procs[c].status.get('tick') or 0) for c in self.core_nodes)
            if tick != last['tick']:
                last.update(tick=tick, t=time.monotonic())
                bar.update(tick / v['rate_hz'])
            return last['t'] + v['stall_timeout_s'] + (grace if tick <= 0 else 0.0)

        def finished():
            return all(self.procs[c].status.get('state') == 'done'
                       and self.procs[c].report.get('run') == r for c in self.core_nodes) \
                and (self.exp.dynamic
                     or self.procs['recorder'].status.get('state') == 'complete')

        try:
            blocks, planned = self._blocks(n)
            if 'display' in self.procs:  # known at the run's end (_close_bag)
                planned = {**planned, DISPLAY_FRAMES_TOPIC.name: 0}
            self._send(cmd='prepare', run=r, n_ticks=n, seed=seed, clock=v['clock'],
                       bag=str(bag), blocks=blocks, planned=planned, trial=trial,
                       rt_priority=v['rt_priority'], pace_by_recorder=v['clock'] == 'lockstep')
            self._wait(f'run {r} to arm', lambda: all(
                p.status.get('state') == 'armed' and p.status.get('run') == r
                for p in self.procs.values()), 10.0)
            t0 = time.monotonic()
            self.started_at = time.time()
            self._send(cmd='go', run=r)
            self.running = r
            self._session('running', r)
            player = self._start_replay() if v.get('replay') else None
            try:
                self._wait(f'run {r}', lambda: self._replay_ok(player) and finished(),
                           v['stall_timeout_s'], progress)
                self._stop_replay(REPLAY_END_S)  # played all: its last acks, its summary
            finally:
                self._stop_replay()
            wall = time.monotonic() - t0
            self.running = 0
            self._end_display(r, 'flush')
            self._close_bag(r, None)
        except ExperimentError as exc:
            bar.close()
            t_abort = time.time()
            self._abort(r, exc)
            self._write(bag, r, seed, time.monotonic() - t0, aborted=str(exc),
                        aborted_at=t_abort, n_ticks=n, trial=trial)
            raise ExperimentError(f'run {r}: {exc}')
        bar.close()
        if self.exp.dynamic:  # the frames the session took
            n = self._published().get('/nms/limb/task', n + 1) - 1
        m = self._write(bag, r, seed, wall, n_ticks=n, trial=trial)
        self._session('between', r, f'run {r} done')
        lost = {tp: st['lost'] for tp, st in m['topics'].items() if st.get('lost')}
        if lost:  # never in lock-step (paced by the recorder); in real time, a starved one
            tp, k = max(lost.items(), key=lambda kv: kv[1])
            raise ExperimentError(f'run {r}: recorder fell behind: {k} records lost on {tp}'
                                  + (f' (and {sum(lost.values()) - k} on other topics)'
                                     if len(lost) > 1 else ''))
        self.echo(self._run_line(r, m, bag, n, trial))
        return bag

    def _measure_clocks(self) -> dict:
        """Every host's clock against this one's (``hosts.host_clocks``), from
        ``CLOCK_PROBES`` probes between runs (the recorder has no bag open: they are not
        recorded). Hosts on one machine share its clock: not probed."""
        if not self.multihost:
            return {'local': {'nodes': list(self.procs), 'offset_ms': 0.0,
                              'note': 'one machine: one clock'}}
        for p in self.procs.values():
            p.pongs = []
        for _ in range(CLOCK_PROBES):
            self._probe = t0 = time.time_ns()  # the probe's id: a late answer is not its
            self._send(cmd='ping', t0=t0)
            end = time.monotonic() + PROBE_WAIT_S
            while time.monotonic() < end and any(not p.pongs or p.pongs[-1][0] != t0
                                                 for p in self.procs.values()):
                self._check_procs()
                self._spin(0.005)
        self._probe = None
        return host_clocks(self.procs.values())

    def _start_replay(self):
        """DUECA-style replay: the recorded run's pilot moments (/nms/arm/state) played
        into the stick servo as fast as it takes them (the stick paces the graph), by
        ``nms bag play`` in a process of its own (a player thread would hold this process'
        interpreter, and supervision with it). Its messages are volatile: played before
        the stick servo was discovered they would be lost, so it waits for the subscriber as
        long as the graph may take to connect, and fails if there is none."""
        log = open(self.out / 'logs' / 'replay.log', 'w')
        cmd = [sys.executable, '-m', 'nms_nodes.cli', 'bag', 'play', self.exp.values['replay'],
               '--rate', '0', '--topics', '/nms/arm/state', '--domain-id',
               str(self.exp.values['domain_id']), '--wait-for-subscribers',
               str(self.exp.values['connect_timeout_s']), '--require-subscribers']
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True,
                                env={**os.environ, 'PYTHONUNBUFFERED': '1'})
        self._replayer = (proc, log)
        return proc

    def _replay_ok(self, player) -> bool:
        """A player that failed ends the run with its last line."""
        if player is None:
            return True
        rc = player.poll()
        if rc:
            log = self.out / 'logs' / 'replay.log'
            lines = [ln for ln in log.read_text(errors='replace').splitlines() if ln.strip()]
            raise ExperimentError(f'replay: nms bag play exited with code {rc}'
                                  + (f': {lines[-1]}' if lines else ''))
        return True

    def _stop_replay(self, grace_s: float = 0.0):
        proc, log = getattr(self, '_replayer', (None, None))
        if proc is not None:
            end = time.monotonic() + grace_s
            while proc.poll() is None and time.monotonic() < end:
                self._spin(0.05)  # the nodes' status goes on arriving
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(5.0)
                except Exception:
                    proc.kill()
            log.close()
            self._replayer = (None, None)

    def _blocks(self, n: int) -> tuple[dict, dict]:
        """Message blocks and planned records by topic of a run of ``n`` ticks."""
        v = self.exp.values
        if self.exp.dynamic:
            from nms_nodes.graph import virtual_limb as vl
            return vl.block_sizes(v['block_ticks']), vl.planned_records(n)
        if v.get('replay'):  # the stick alone: one state per message
            return {'/nms/stick/state': 1}, {}
        if v['person'] and self.trials is None:  # what a person sees goes out at once
            return self._person_blocks(), {}
        if self.trials is None:
            return G.message_blocks(self.params, v['block_ticks']), {}
        from nms_nodes.graph import hardware as hw
        e = self.params['emg_acquisition']
        ratio = int(round(e['raw_rate_hz'] / e['rate_hz']))
        return (hw.block_sizes(1 if v['person'] else v['block_ticks'], ratio),
                hw.planned_records(n, ratio))

    #: Most messages a second on one topic of a person's roll-tracking run whose loop
    #: closes in the stick's process: above it (rate_hz 2000) a message carries several
    #: records, so the recorder, the display and the pilot display are not handed 2000
    #: messages a second per topic; each record still is in the bag, with its own stamp.
    PERSON_MESSAGES_HZ = 500.0

    def _person_blocks(self) -> dict:
        """Records per message of a person's roll tracking: one, or at rates above
        ``PERSON_MESSAGES_HZ`` as many as keep each topic at that many messages a second,
        where no consumer over DDS waits on them (the joystick in the stick's process)."""
        k = math.ceil(self.exp.values['rate_hz'] / self.PERSON_MESSAGES_HZ - 1e-9)
        stick, joy = self.procs.get('stick_servo'), self.procs.get('joystick')
        if k <= 1 or stick is None or joy is None or joy.popen is not stick.popen:
            return {}
        return {tp.name: k for tp in self.exp.graph.topics}

    def _check_sources(self):
        """A real EMG source (an LSL stream, a bag), a person's joystick and the display's
        ports are opened once before any process starts: a missing one is a one-line
        ConfigError, never a half-run experiment."""
        j = self.params.get('joystick')
        if j is not None and j['device'] != 'virtual':
            from nms_nodes.nodes.joystick import open_joystick
            open_joystick(j).close()
        d = self.params.get('display')
        if d is not None:
            for key in ('port', 'experimenter_port', 'foxglove_port'):
                _check_port(d['host'], d[key], f'nodes.display.{key}')
        e = self.params.get('emg_acquisition')
        if e is None or e['source'] == 'model':
            return
        if e['source'] == 'lsl' and not os.environ.get('LSLAPICFG'):
            # liblsl's INFO lines on stderr would bury a one-line error; warnings stay
            cfg = self.out / 'params' / 'lsl_api.cfg'
            cfg.write_text('[log]\nlevel = -1\n')
            os.environ['LSLAPICFG'] = str(cfg)
        from nms_nodes.emg_sources import make_source
        from nms_nodes.node_params import emg_source_args
        kind, args = emg_source_args(e)
        src = make_source(kind, **args)
        try:
            src.open()
        finally:
            src.close()

    def _run_line(self, r: int, m: dict, bag: Path, n: int, trial: dict | None) -> str:
        v = self.exp.values
        sim_s = n / v['rate_hz']
        what = ''
        if trial is not None:
            moment = trial['offset_force'] * trial['lever']
            what = (f' (calibration hold {trial["index"] + 1}, {moment:+.1f} Nm)'
                    if trial['kind'] == 'calibration' else
                    f' (test {trial["index"] + 1}, {trial["offset_force"]:+.2f} N, signal '
                    f'{trial["signal"]:+d}, repetition {trial["repetition"] + 1})')
        line = (f'run {r}/{len(self.ticks)}{what}: {sim_s:.2f} s simulated in '
                f'{m["wall_s"]:.1f} s')
        lt = m.get('loop_timing')
        if v['clock'] == 'lockstep':
            line += f' ({m["realtime_factor"]:.2f}x real time)'
        elif lt:
            cycles = max(n, 1)
            line += (f'; real-time loop: {lt["missed_cycles"]} missed cycles '
                     f'({100 * lt["missed_cycles"] / cycles:.3f} %), jitter p99 '
                     f'{lt["jitter_p99_ms"]:.3f} ms, {lt["late_ticks"]} late ticks')
            stalls = {k: st['stalls'] for k, st in
                      ((k, nd.get('stats') or {}) for k, nd in m['nodes'].items())
                      if (st.get('stalls') or {}).get('count')}
            if stalls:  # each in the node's log, with what its executor was doing
                k, st = max(stalls.items(), key=lambda kv: kv[1]['max_ms'])
                line += (f'; {sum(x["count"] for x in stalls.values())} input stalls, the '
                         f'longest {st["max_ms"]:.0f} ms in {k} (see logs/{k}.log)')
        return line + f' -> {bag}'

    def _abort(self, r: int, exc: ExperimentError):
        """Stop the run: the stick brakes to rest on the wire while the recorder records,
        then the bag is closed."""
        stamp = getattr(exc, 'stamp_ns', None) or time.time_ns()
        old = {sig: signal.signal(sig, signal.SIG_IGN) for sig in SIGNALS}  # one abort only
        self._aborting = True
        try:
            cmd = dict(cmd='stop', run=r, reason=str(exc), stamp_ns=stamp,
                       nodes=list(self.core_nodes))
            self._stop_stick_locally(cmd)
            self._send(**cmd)
            self._session('aborted', r, str(exc))
            stick = self.procs.get('stick_servo')

            def braked():
                if stick is None:  # the virtual limb: its task holds it and says so
                    return time.monotonic() > t_stop + LIMB_STOP_WAIT_S
                return 'at_rest' in stick.safe or stick.popen.poll() is not None \
                    or (stick.fault and 'safe' not in stick.fault)
            t_stop = time.monotonic()
            end = time.monotonic() + SAFE_WAIT_S
            while time.monotonic() < end and not braked():
                self._spin(0.02)
            self._end_display(r, 'stop')
            self._close_bag(r, str(exc), strict=False)
        finally:
            self._aborting, self._signalled = False, None  # a signal in the abort: this one
            for sig, handler in old.items():
                signal.signal(sig, handler)

    def _stop_stick_locally(self, cmd: dict):
        """The stop to a stick servo of this host by its local e-stop port as well: read
        every tick, it needs no DDS (a reliable sample lost in transport is repaired at the
        writer's next heartbeat, 50 ms; Ctrl-C's stop was seen 115-190 ms late that way)."""
        stick = self.procs.get('stick_servo')
        if stick is None or stick.host.kind != C.LOCAL:
            return  # another host's (or namespace's) port is out of reach: /nms/control
        import socket
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
                s.sendto(json.dumps({**cmd, 'experiment': self.exp_id}).encode(),
                         estop_socket(int(os.environ['ROS_DOMAIN_ID'])))
        except OSError:  # no port (another stick had it): /nms/control still carries it
            pass

    def _published(self) -> dict[str, int]:
        """Records each data topic's publisher reported for the run just done."""
        out: dict[str, int] = {}
        for c in self.core_nodes:
            out.update((self.procs[c].report.get('stats') or {}).get('published') or {})
        return out

    def _end_display(self, r: int, op: str):
        """The display's run is over: its last frame reports go to the bag, and the number
        it published is the recorder's plan for them (``_close_bag``)."""
        d = self.procs.get('display')
        if d is None:
            return
        self._send(cmd=op, run=r, nodes=['display'])
        end = time.monotonic() + DISPLAY_WAIT_S
        while time.monotonic() < end and d.report.get('run') != r and d.popen.poll() is None:
            self._spin(0.02)

    def _display_frames(self, r: int) -> int | None:
        d = self.procs.get('display')
        if d is None or d.report.get('run') != r:
            return None
        return ((d.report.get('stats') or {}).get('published') or {}).get(
            DISPLAY_FRAMES_TOPIC.name)

    def _close_bag(self, r: int, reason: str | None, strict: bool = True):
        rec = self.procs['recorder']
        stick = self.procs.get('stick_servo')
        last = stick.safe.get('last_safe_tick') if stick is not None else None
        wait_for, planned = ({'/nms/stick/state': last} if last is not None else {}), {}
        if self.exp.dynamic and reason is None:
            # the session's length is known now: every record published must be in the bag
            planned = self._published()
            wait_for = {tp: n - 1 for tp, n in planned.items() if n}
        frames = self._display_frames(r)
        if frames is not None:  # as many as the display drew and reported
            planned[DISPLAY_FRAMES_TOPIC.name] = frames
            if frames:
                wait_for[DISPLAY_FRAMES_TOPIC.name] = frames - 1
        self._send(cmd='close', run=r, reason=reason, nodes=['recorder'], wait_for=wait_for,
                   planned=planned)

        def closed():
            return rec.report.get('run') == r and 'topics' in rec.report
        if strict:
            self._wait(f'the recorder to close run {r}', closed, CLOSE_WAIT_S)
            return
        end = time.monotonic() + CLOSE_WAIT_S
        while time.monotonic() < end and not closed() and rec.popen.poll() is None:
            self._spin(0.05)

    def _write(self, bag, r, seed, wall, **kw) -> dict:
        return write_manifest(bag, exp=self.exp, params=self.params, procs=self.procs, run=r,
                              seed=seed, wall=wall, cpus=self.cpus, run_id=self.run_id,
                              started_at=self.started_at, hosts=self.clocks, **kw)

    def _spin_until_exited(self, timeout: float):
        end = time.monotonic() + timeout
        while time.monotonic() < end and any(p.popen.poll() is None
                                             for p in self.procs.values()):
            self._spin(0.05)

    def _shutdown(self, timeout: float = 10.0):
        self._send(cmd='shutdown')
        self._spin_until_exited(timeout)
        kill_all(self.procs.values())
        bad, hung = exit_problems(self.procs)
        for n in hung:
            self.warn(f'warning: {n}: its ROS teardown hung after its last run; its exit '
                      f'deadline ended it (its stack: {self.procs[n].log})')
        if bad:
            raise ExperimentError('nodes exited with errors: ' + ', '.join(
                f'{n} ({c})' for n, c in bad.items()))


def run_experiment(path, out, overrides=(), echo=print, progress: str = 'none') -> list[Path]:
    exp = C.load_experiment(path, overrides)
    return Orchestrator(exp, out, echo=echo, progress=progress).run()
