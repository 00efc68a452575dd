"""The orchestrator: starts, supervises and stops the node processes of an experiment.

It replaces launch files (not available from PyPI). One experiment = one ROS domain with
discovery limited to this host; every node is its own process with a generated
``--params-file``; the orchestrator talks to them over ``/nms/control`` and ``/nms/status``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import json
import os
from pathlib import Path
import platform
import signal
import subprocess
import sys
import time

from nms_msgs_py import CONTROL_TOPIC, ESTOP_TOPIC, LOOP_NODES, NODE_NAMES, STATUS_TOPIC
from nms_nodes import __version__
from nms_nodes import config as C
from nms_nodes import graph as G
from nms_nodes import node_params as NP
from nms_nodes.errors import ExperimentError


def _die_with_parent():
    """In the child before exec: SIGINT when the orchestrator dies, however it dies (also
    SIGKILL), so no node outlives it; SIGINT lets rclpy shut the node down cleanly."""
    import ctypes
    PR_SET_PDEATHSIG = 1
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGINT)


def _terminated(signum, frame):
    raise ExperimentError(f'terminated by {signal.Signals(signum).name}')


# Fast DDS repairs a lost reliable sample when the writer's periodic heartbeat makes the
# reader ask for it: every 3 s by default. A status sample dropped under full load then
# arrived 2-3 s late, which a sub-second supervision reads as a hang; an e-stop message
# could be as late. The low-rate topics that supervision and safety depend on get a 50 ms
# heartbeat (rmw_fastrtps applies a profile named after the topic). The data topics keep
# the default: a short period on them cost real-time cycles, and their own flow carries
# piggy-backed heartbeats.
_FAST_TOPICS = (STATUS_TOPIC.name, CONTROL_TOPIC.name, ESTOP_TOPIC.name)
FASTDDS_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<!-- written by nms for every participant of this experiment -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
""" + ''.join(f"""  <data_writer profile_name="{topic}">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>50000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
""" for topic in _FAST_TOPICS) + '</profiles>\n'
PROFILE_VARS = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')


def ros_env(domain_id: int, profile: Path | None = None) -> dict:
    """Environment of the experiment's processes: its domain, localhost discovery, Fast DDS,
    and nms' Fast DDS profile unless the user names one."""
    env = dict(os.environ)
    env.update(ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               RMW_IMPLEMENTATION='rmw_fastrtps_cpp', PYTHONUNBUFFERED='1')
    env.pop('ROS_STATIC_PEERS', None)
    if profile is not None and not any(env.get(k) for k in PROFILE_VARS):
        env.update({k: str(profile) for k in PROFILE_VARS})
    return env


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen
    log: Path
    status: dict = field(default_factory=dict)
    report: dict = field(default_factory=dict)  # last end-of-run status (stats, topics)
    fault: dict = field(default_factory=dict)   # the status that reported an error

    def tail(self, n: int = 3) -> str:
        try:
            lines = [ln for ln in self.log.read_text(errors='replace').splitlines() if ln.strip()]
        except OSError:
            return ''
        return ' | '.join(lines[-n:])


class Orchestrator:
    """Runs one validated :class:`~nms_nodes.config.Experiment` into ``out``."""

    def __init__(self, exp: C.Experiment, out: Path, *, echo=print):
        self.exp, self.out, self.echo = exp, Path(out), echo
        self.params = C.node_parameters(exp)
        self.procs: dict[str, Proc] = {}
        self.node = None
        self.executor = None
        self.statuses: dict[str, dict] = {}
        self.cpus: dict = {}
        self._own_cpus: dict = {}

    # --------------------------------------------------------------- life cycle
    def run(self) -> list[Path]:
        if self.out.exists() and any(self.out.glob('run*')):
            raise ExperimentError(f'{self.out}: already holds runs; choose a new --out')
        (self.out / 'params').mkdir(parents=True, exist_ok=True)
        (self.out / 'logs').mkdir(exist_ok=True)
        profile = self.out / 'params' / 'fastdds.xml'
        profile.write_text(FASTDDS_PROFILE)
        env = ros_env(self.exp.values['domain_id'], profile)
        os.environ.update({k: env[k] for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE',
                                               'RMW_IMPLEMENTATION', *PROFILE_VARS)
                           if k in env})
        bags = []
        # SIGTERM/SIGHUP take the same path as a failed run: stop the nodes, close the bag
        old = {sig: signal.signal(sig, _terminated) for sig in (signal.SIGTERM, signal.SIGHUP)}
        try:
            self._start_ros()
            self._spawn(env)
            self._wait_ready()
            self.cpus = self._place()
            for r in range(self.exp.values['runs']):
                bags.append(self._run_one(r))
            self._shutdown()
        except BaseException:
            self._kill_all()
            raise
        finally:
            self._stop_ros()
            for tid, cpus in self._own_cpus.items():
                try:
                    os.sched_setaffinity(tid, cpus)
                except OSError:  # a thread that has ended
                    pass
            for sig, handler in old.items():
                signal.signal(sig, handler)
        self._finalise_manifests(bags)
        return bags

    def _start_ros(self):
        import rclpy
        from rclpy.experimental import EventsExecutor
        from std_msgs.msg import String
        from nms_nodes.nodes.common import qos_profile
        self._rclpy, self._String = rclpy, String
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node('nms_orchestrator', context=self.context)
        self.control = self.node.create_publisher(String, CONTROL_TOPIC.name,
                                                  qos_profile(CONTROL_TOPIC.qos))
        self.node.create_subscription(String, STATUS_TOPIC.name, self._on_status,
                                      qos_profile(STATUS_TOPIC.qos))
        self.executor = EventsExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _stop_ros(self):
        if self.node is not None:
            self.executor.remove_node(self.node)
            self.node.destroy_node()
            self._rclpy.try_shutdown(context=self.context)
            self.node = None

    def _spawn(self, env):
        for name in NODE_NAMES:
            pfile = self.out / 'params' / f'{name}.yaml'
            C.write_params_file(pfile, name, self.params.get(name, {}))
            log = self.out / 'logs' / f'{name}.log'
            cmd = [sys.executable, '-m', f'nms_nodes.nodes.{name}', '--ros-args',
                   '--params-file', str(pfile)]
            with open(log, 'w') as f:
                # own process group: a Ctrl-C at the terminal reaches the orchestrator only,
                # which then stops the nodes in order.
                popen = subprocess.Popen(cmd, env=env, stdout=f, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL, start_new_session=True,
                                         preexec_fn=_die_with_parent)
            self.procs[name] = Proc(name, popen, log)

    def _on_status(self, msg):
        try:
            st = json.loads(msg.data)
        except ValueError:
            return
        name = st.get('node')
        if name in self.procs:
            st['received'] = time.monotonic()
            self.procs[name].status = st
            if st.get('state') == 'error' and not self.procs[name].fault:
                self.procs[name].fault = st
            if 'stats' in st or 'topics' in st:
                # the end-of-run event carries the report; heartbeats that repeat the state
                # afterwards do not, so keep it apart
                self.procs[name].report = st

    def _spin(self, seconds: float):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=max(0.0, min(0.05, end - time.monotonic())))

    def _check_procs(self):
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
            # one stopped process can silence others (seen: the stick fell silent after the
            # controller was stopped, likely through Fast DDS shared memory): the one
            # silent longest is the cause
            raise ExperimentError(f'{name} stopped responding (no status for {quiet:.1f} s)')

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

    def _place(self) -> dict:
        """CPU layout of the processes (``cpu_layout``); returns what each got, read back.

        In lock-step the stick and the arm hand each tick to each other: one runs while the
        other waits. On one CPU the hand-off is a local wake-up; on two, each tick crosses
        CPUs twice, and in a VM a cross-CPU wake-up is an interrupt through the hypervisor.
        The other nodes, the recorder and this process take the remaining CPUs, so they
        never preempt the loop. Measured on the 2-core VM in interleaved 97 s runs: 3.06-3.92x
        real time against 2.35-2.56x placed by the OS (30 s runs with the two on different
        CPUs on purpose: 2.1-2.4x).
        """
        mode = self.exp.values['cpu_layout']
        if mode == 'auto':
            mode = 'loop_core' if self.exp.values['clock'] == 'lockstep' else 'free'
        try:
            allowed = sorted(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            return {'layout': 'free', 'note': 'CPU affinity not available'}
        if mode == 'free' or len(allowed) < 2:
            return {'layout': 'free', 'note': None if mode == 'free' else 'one CPU only'}
        loop, rest = {allowed[-1]}, set(allowed[:-1])
        placed = {'layout': 'loop_core'}
        pids = {n: p.popen.pid for n, p in self.procs.items()}
        pids['orchestrator'] = os.getpid()
        # this process is given back its CPUs at the end (it may be a test or a notebook)
        self._own_cpus = {int(t): os.sched_getaffinity(int(t))
                          for t in os.listdir(f'/proc/{os.getpid()}/task')}
        for name, pid in pids.items():
            cpus = loop if name in LOOP_NODES else rest
            try:  # every thread: affinity is per thread (DDS threads exist already)
                tids = [int(t) for t in os.listdir(f'/proc/{pid}/task')]
                for tid in tids:
                    os.sched_setaffinity(tid, cpus)
                placed[name] = sorted(set().union(*(os.sched_getaffinity(t) for t in tids)))
            except OSError as exc:
                placed[name] = f'not placed ({exc.strerror or exc})'
        return placed

    def _send(self, **cmd):
        self.control.publish(self._String(data=json.dumps(cmd)))

    def _run_one(self, r: int) -> Path:
        v = self.exp.values
        bag = self.out / f'run{r + 1:02d}'
        n = self.exp.n_ticks
        seed = v['seed'] + r
        for p in self.procs.values():
            p.report = {}
        t0 = time.monotonic()
        last = {'tick': -1, 't': time.monotonic()}

        def progress():
            tick = min((p.status.get('tick') or 0) for p in self.procs.values())
            if tick != last['tick']:
                last.update(tick=tick, t=time.monotonic())
            return last['t'] + v['stall_timeout_s']

        def finished():
            states = {n: p.status.get('state') for n, p in self.procs.items()}
            return all(s == 'done' for n, s in states.items() if n != 'recorder') \
                and self.procs['recorder'].report.get('run') == r \
                and all(p.report.get('run') == r for p in self.procs.values())

        try:
            self._send(cmd='prepare', run=r, n_ticks=n, seed=seed, clock=v['clock'],
                       bag=str(bag), blocks=G.message_blocks(self.params, v['block_ticks']),
                       rt_priority=v['rt_priority'])
            self._wait(f'run {r + 1} to arm', lambda: all(
                p.status.get('state') == 'armed' and p.status.get('run') == r
                for p in self.procs.values()), 10.0)
            t0 = time.monotonic()
            self._send(cmd='go', run=r)
            self._wait(f'run {r + 1}', finished, v['stall_timeout_s'], progress)
        except ExperimentError as exc:
            # stop the others, let the recorder close the bag, record why and when
            t_abort = time.time()
            self._send(cmd='stop', run=r, reason=str(exc))
            end = time.monotonic() + 2.0
            while time.monotonic() < end and not self.procs['recorder'].report.get('topics') \
                    and self.procs['recorder'].popen.poll() is None:
                self._spin(0.05)
            self._write_manifest(bag, r, seed, time.monotonic() - t0, aborted=str(exc),
                                 aborted_at=t_abort)
            raise ExperimentError(f'run {r + 1}: {exc}')
        wall = time.monotonic() - t0
        self._write_manifest(bag, r, seed, wall)
        sim_s = n / v['rate_hz']
        self.echo(f'run {r + 1}/{v["runs"]}: {sim_s:.2f} s simulated in {wall:.1f} s '
                  f'({sim_s / wall:.2f}x real time) -> {bag}')
        return bag

    def _write_manifest(self, bag: Path, r: int, seed: int, wall: float, aborted=None,
                        aborted_at=None):
        rec = self.procs['recorder'].report
        nodes = {n: {'name': n, 'pid': p.popen.pid, 'exit_code': p.popen.poll(),
                     'stats': p.report.get('stats')} for n, p in self.procs.items()}
        topics = rec.get('topics', {}) if rec.get('run') == r else {}
        sim_s = self.exp.n_ticks / self.exp.values['rate_hz']
        for st in topics.values():
            st['rate_hz'] = st['count'] / sim_s if sim_s else None
        manifest = {
            'format': 'nms-run-manifest/1',
            'software': {'nms': __version__, 'python': platform.python_version(),
                         'rmw': 'rmw_fastrtps_cpp', 'ros_distro': 'jazzy'},
            'experiment': self.exp.values['experiment'],
            'run': r, 'run_name': bag.name, 'seed': seed,
            'clock': self.exp.values['clock'],
            'n_ticks': self.exp.n_ticks, 'rate_hz': self.exp.values['rate_hz'],
            'measurement': {'start_s': self.exp.values['run_in_s'],
                            'duration_s': self.exp.values['measure_s']},
            'wall_s': wall, 'realtime_factor': sim_s / wall if wall else None,
            'nodes': nodes,
            'topics': topics,
            'lost_messages': sum(t.get('lost', 0) for t in topics.values()),
            'loop_timing': (nodes['stick_servo']['stats'] or {}).get('period'),
            'cpus': self.cpus,
            'aborted': aborted,
            'aborted_at': aborted_at,  # Unix time of the abort decision
            'faults': {n: p.fault for n, p in self.procs.items() if p.fault},
            'config': {'experiment': self.exp.values, 'subject': self.exp.subject_values,
                       'subject_file': str(self.exp.subject_path),
                       'experiment_file': str(self.exp.source) if self.exp.source else None,
                       'node_parameters': self.params},
        }
        bag.mkdir(parents=True, exist_ok=True)
        with open(bag / 'manifest.json', 'w') as f:
            json.dump(manifest, f, indent=1, default=str)

    def _finalise_manifests(self, bags):
        codes = {n: p.popen.poll() for n, p in self.procs.items()}
        for bag in bags:
            path = bag / 'manifest.json'
            m = json.loads(path.read_text())
            for n, c in codes.items():
                m['nodes'][n]['exit_code'] = c
            path.write_text(json.dumps(m, indent=1, default=str))

    def _shutdown(self, timeout: float = 10.0):
        self._send(cmd='shutdown')
        end = time.monotonic() + timeout
        while time.monotonic() < end and any(p.popen.poll() is None
                                             for p in self.procs.values()):
            self._spin(0.05)
        self._kill_all()
        bad = {n: p.popen.returncode for n, p in self.procs.items() if p.popen.returncode}
        if bad:
            raise ExperimentError('nodes exited with errors: ' + ', '.join(
                f'{n} ({c})' for n, c in bad.items()))

    def _kill_all(self):
        for sig, wait in ((signal.SIGINT, 3.0), (signal.SIGTERM, 2.0), (signal.SIGKILL, 2.0)):
            alive = [p for p in self.procs.values() if p.popen.poll() is None]
            if not alive:
                return
            for p in alive:
                try:
                    os.killpg(p.popen.pid, sig)
                except ProcessLookupError:
                    pass
            end = time.monotonic() + wait
            for p in alive:
                try:
                    p.popen.wait(timeout=max(0.0, end - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass


def run_experiment(path, out, overrides=(), echo=print) -> list[Path]:
    exp = C.load_experiment(path, overrides)
    return Orchestrator(exp, out, echo=echo).run()


def send_estop(domain_id: int, reason: str, timeout: float = 10.0) -> int:
    """Emergency stop from outside the experiment: call the stick's Trigger service and
    publish on ``/nms/estop``. Returns how many servos acknowledged (0 or 1)."""
    os.environ.update({k: v for k, v in ros_env(domain_id).items()
                       if k.startswith(('ROS_', 'RMW_'))})
    import rclpy
    from rclpy.experimental import EventsExecutor
    from std_msgs.msg import String
    from std_srvs.srv import Trigger
    from nms_nodes.nodes.common import qos_profile
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('nms_estop', context=ctx)
    ex = EventsExecutor(context=ctx)
    ex.add_node(node)
    try:
        pub = node.create_publisher(String, ESTOP_TOPIC.name, qos_profile(ESTOP_TOPIC.qos))
        cli = node.create_client(Trigger, ESTOP_TOPIC.name)
        end = time.monotonic() + timeout
        # discovery takes 0.25-2.5 s (ROS2_NOTES): wait for the service or the subscriber
        while time.monotonic() < end and not cli.service_is_ready() \
                and pub.get_subscription_count() == 0:
            ex.spin_once(timeout_sec=0.05)
        acked = 0
        if cli.service_is_ready():
            fut = cli.call_async(Trigger.Request())
            while time.monotonic() < end and not fut.done():
                ex.spin_once(timeout_sec=0.05)
            acked = int(bool(fut.done() and fut.result().success))
        if pub.get_subscription_count():
            pub.publish(String(data=reason))  # also reaches servos without the service
            ex.spin_once(timeout_sec=0.2)
        return acked or int(pub.get_subscription_count() > 0)
    finally:
        ex.remove_node(node)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
