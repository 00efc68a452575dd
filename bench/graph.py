"""Node-graph benchmarks (issue 5): real-time loop, lock-step speed, recording.

Runs the roll-tracking graph through the orchestrator exactly as a user would, reads the
run manifests and prints the figures, each with its target and the ratio to it:

  realtime   the graph against the wall clock at 500 Hz and 1 kHz: period jitter (p50, p99,
             max), missed cycles, sample-to-moment loop latency, CPU per process; and two
             floors: a bare rclpy ping-pong between two processes (the middleware's) and a
             bare periodic loop per core (the machine's, ``probe.py``). The probe also runs
             beside the graph, above every loop node's priority, so that each missed cycle
             of the graph is put down to the machine (the probe was late then too: no task
             got that core) or to nms (it was not)
  lockstep   a full 97 s run as a multiple of real time, against the in-process reference,
             against the processes placed by the OS (cpu_layout=free) and against the
             ping-pong floor measured just before
  recording  messages and bytes per second without loss, `nms bag info` time
  identify   wall time of `nms identify` (a fresh process, as a user runs it) on the 8 bags of
             one configuration, for each fit criterion

Usage: python bench/graph.py [--seconds 97] [--skip-realtime] [--no-probe] [--skip-identify]
                             [--out DIR]
"""

import argparse
import json
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time

from nms_nodes.bag import info
from nms_nodes.graph import reference_simulation
from nms_nodes.orchestrator import ros_env

from probe import Probe, report as report_probe, stalled_at  # noqa: E402  (bench/ is the script dir)


def experiment(out: Path, *sets, may_abort: bool = False) -> dict:
    """Run an experiment through the CLI; the first run's manifest. ``may_abort``: a run
    that a guard stopped (a real-time run in a noisy hour) is reported, not fatal."""
    args = [sys.executable, '-m', 'nms_nodes.cli', 'experiment', '--out', str(out)]
    for s in sets:
        args += ['--set', s]
    res = subprocess.run(args, capture_output=True, text=True)
    manifest = out / 'run01' / 'manifest.json'
    if res.returncode and not (may_abort and manifest.is_file()):
        raise SystemExit(f'experiment failed: {res.stderr.strip()}')
    return json.loads(manifest.read_text())


PING = r"""
import sys, time
import numpy as np
import rclpy
from rclpy.experimental import EventsExecutor
from std_msgs.msg import Float64MultiArray
from nms_nodes.nodes.qos import qos_profile
from nms_msgs_py.contract import DATA_QOS
role, n = sys.argv[1], int(sys.argv[2])
rclpy.init()
node = rclpy.create_node('ping_' + role)
q = qos_profile(DATA_QOS)
pub = node.create_publisher(Float64MultiArray, '/bench/' + role, q)
other = 'b' if role == 'a' else 'a'
rtt = []
state = {'k': 0, 't': 0.0}
def cb(msg):
    if role == 'b':
        pub.publish(msg)
        return
    rtt.append(time.perf_counter() - state['t'])
    state['k'] += 1
    send()
def send():
    m = Float64MultiArray(); m.data = [float(state['k'])] * 19
    state['t'] = time.perf_counter(); pub.publish(m)
node.create_subscription(Float64MultiArray, '/bench/' + other, cb, q)
ex = EventsExecutor(); ex.add_node(node)
end = time.monotonic() + 30
while time.monotonic() < end and (pub.get_subscription_count() == 0
                                  or node.count_publishers('/bench/' + other) == 0):
    ex.spin_once(timeout_sec=0.05)
if role == 'a':
    time.sleep(0.5); send()
t0 = time.monotonic()
while time.monotonic() - t0 < 60 and (role == 'b' or len(rtt) < n):
    ex.spin_once(timeout_sec=0.05)
    if role == 'b' and time.monotonic() - t0 > 20 + n / 500:
        break
if role == 'a':
    r = 1e3 * np.array(rtt[100:])  # the first round trips include discovery warm-up
    print(f'{np.percentile(r, 50):.4f} {np.percentile(r, 99):.4f} {r.max():.4f} {len(rtt)}')
"""


def ping_pong(n: int = 5000) -> tuple[float, float, float, float]:
    """Round-trip time (ms) p50, p99, max and round trips/s of a bare two-process ping."""
    with tempfile.NamedTemporaryFile('w', suffix='.py', delete=False) as f:
        f.write(PING)
    env = ros_env(200 + os.getpid() % 30)  # what the nodes run with: localhost discovery
    b = subprocess.Popen([sys.executable, f.name, 'b', str(n)], env=env)
    t0 = time.monotonic()
    a = subprocess.run([sys.executable, f.name, 'a', str(n)], capture_output=True, text=True,
                       env=env)
    wall = time.monotonic() - t0
    b.wait(timeout=60)
    p50, p99, mx, count = a.stdout.split()
    return float(p50), float(p99), float(mx), int(count) / wall


def attribute(m: dict, probe: dict) -> dict:
    """The graph's missed cycles by cause: the machine stalled (the probe was late then
    too), else the moment came back late (arm, controller or the exchange), else the stick
    itself ran late."""
    out = {'machine': 0, 'moment late': 0, 'stick late': 0}
    for miss in m['loop_timing'].get('missed_at', []):
        out['machine' if stalled_at(probe, miss['start_s'], miss['end_s']) else
            'moment late' if miss['moment_late'] else 'stick late'] += 1
    return out


def report_realtime(m: dict, rate: float, probe: dict | None = None):
    if m.get('aborted'):
        print(f'  {rate:6.0f} Hz: the run was stopped after {m["wall_s"]:.1f} s: '
              f'{m["aborted"]}')
        if probe is not None:
            report_probe(probe, 'beside the graph', ' ' * 10)
        return
    lt, st = m['loop_timing'], m['nodes']['stick_servo']['stats']
    n = m['n_ticks']
    missed_frac = lt['missed_cycles'] / n
    target = ('no missed cycle' if rate <= 500 else f'< 0.1 %: '
              f'{100 * missed_frac / 0.1:.1f}x')
    print(f'  {rate:6.0f} Hz: period jitter p50 {lt["jitter_p50_ms"]:.3f} ms, '
          f'p99 {lt["jitter_p99_ms"]:.3f} ms (target 0.1: {lt["jitter_p99_ms"] / 0.1:.1f}x), '
          f'max {lt["jitter_max_ms"]:.2f} ms; missed {lt["missed_cycles"]} of {n} '
          f'({100 * missed_frac:.3f} %; target {target}), late {lt["late_ticks"]} (longest '
          f'run {lt.get("longest_late_run")}); lost {m["lost_messages"]}; '
          f'{st.get("scheduling")}')
    if probe is not None:
        c = attribute(m, probe)
        print(f'          missed cycles by cause: a machine stall (the probe, above every loop '
              f'node, late too) {c["machine"]}; otherwise nms\'s: the moment back late '
              f'{c["moment late"]}, the stick itself late {c["stick late"]}')
        report_probe(probe, 'beside the graph', ' ' * 10)
    timer = st.get('period', {}).get('timer_jitter_p99_ms', float('nan'))
    pub = st.get('period', {}).get('publish_call_ms', {})
    loop = {k: v['stats'] for k, v in m['nodes'].items() if v.get('stats') and 'gc' in v['stats']}
    print(f'          pacing alone: jitter p99 {timer:.3f} ms; publish call p50 '
          f'{pub.get("p50", float("nan")):.3f} ms, p99 {pub.get("p99", float("nan")):.3f} ms; '
          f'GC collections: ' + ', '.join(f'{k} {sum(v["gc"]["collections"])}'
                                          for k, v in loop.items())
          + '; major page faults: ' + ', '.join(
              f'{k} {v.get("page_faults", {}).get("major")}' for k, v in loop.items()))
    lat = st.get('loop_latency_ms', {})
    print(f'          loop latency stick->arm->stick p50 {lat.get("p50", float("nan")):.3f} '
          f'ms, p99 {lat.get("p99", float("nan")):.3f} ms; CPU per process: ' + ', '.join(
              f'{k} {v["stats"]["cpu_percent"]:.0f} %' for k, v in m['nodes'].items()
              if v.get('stats') and 'cpu_percent' in v['stats']))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('--seconds', type=float, default=97.0, help='realtime run length')
    ap.add_argument('--skip-realtime', action='store_true')
    ap.add_argument('--no-probe', action='store_true',
                    help='run the graph without the probe beside it')
    ap.add_argument('--skip-identify', action='store_true')
    ap.add_argument('--out', default=None)
    a = ap.parse_args()
    out = Path(a.out or tempfile.mkdtemp(prefix='nms-bench-'))
    if not a.skip_realtime:
        print('real-time loop (targets: 500 Hz no missed cycle, p99 jitter < 0.1 ms; '
              '1 kHz < 0.1 % missed)')
        p50, p99, mx, rate = ping_pong()
        print(f'  floor: bare rclpy ping-pong, 2 processes: round trip p50 {p50:.3f} ms, '
              f'p99 {p99:.3f} ms, max {mx:.2f} ms ({rate:.0f} round trips/s)')
        for rate in (500.0, 1000.0):
            print(f'  floor: the bare periodic loop alone, {a.seconds:.0f} s at {rate:.0f} Hz')
            report_probe(Probe(rate, a.seconds).start().result(), 'alone', ' ' * 10)
            # beside the graph: from before its start to after its end
            probe = None if a.no_probe else Probe(rate, until_stopped=True).start()
            m = experiment(out / f'rt{int(rate)}', 'runs=1', 'clock=realtime',
                           f'rate_hz={rate}', 'run_in_s=0.0', f'measure_s={a.seconds}',
                           'remnant=true', 'nodes.stick_servo.watchdog_cycles=100',
                           # the guards relaxed: measured through a noisy hour
                           'nodes.stick_servo.rate_fault_fraction=1.0', may_abort=True)
            report_realtime(m, rate, probe and probe.result())
    print('lock-step speed (target: >= 3x real time)')
    p50, _, _, rate = ping_pong()
    print(f'  floor now: bare rclpy ping-pong {rate:.0f} round trips/s (p50 {p50:.3f} ms) = '
          f'{rate / 500:.2f}x real time at one round trip per 500 Hz tick')
    free = experiment(out / 'lsfree', 'runs=1', 'cpu_layout=free')
    print(f'  processes placed by the OS (cpu_layout=free): {free["realtime_factor"]:.2f}x '
          f'real time')
    one = experiment(out / 'ls1', 'runs=1', 'block_ticks=1')
    print(f'  one record per message (block_ticks=1): {one["realtime_factor"]:.2f}x real time')
    m = experiment(out / 'ls', 'runs=1')
    sim = m['n_ticks'] / m['rate_hz']
    t0 = time.monotonic()
    reference_simulation(m['config']['node_parameters'], m['n_ticks'], m['seed'])
    ref = time.monotonic() - t0
    print(f'  graph, blocks of up to 8: {sim:.2f} s in {m["wall_s"]:.1f} s = '
          f'{m["realtime_factor"]:.2f}x real time ({m["realtime_factor"] / 3:.2f} of the '
          f'target); in-process reference {ref:.1f} s = {sim / ref:.1f}x real time; '
          f'graph / reference = {m["wall_s"] / ref:.2f}; stick and arm on one CPU '
          f'(cpu_layout=loop_core, the default) / placed by the OS = '
          f'{m["realtime_factor"] / free["realtime_factor"]:.2f}; / floor = '
          f'{500 * m["realtime_factor"] / rate:.2f}')
    print('recording')
    tot = sum(t['count'] for t in m['topics'].values())
    byt = sum(t['bytes'] for t in m['topics'].values())
    print(f'  {tot} records, {byt / 1e6:.1f} MB in {m["wall_s"]:.1f} s: '
          f'{tot / m["wall_s"]:.0f} records/s, {byt / m["wall_s"] / 1e6:.2f} MB/s, lost '
          f'{m["lost_messages"]}')
    t0 = time.monotonic()
    info(out / 'ls' / 'run01')
    print(f'  nms bag info on that bag: {time.monotonic() - t0:.2f} s')
    if a.skip_identify:
        return
    print('identification of 8 runs (target: < 10 s)')
    experiment(out / 'id8', 'runs=8')
    for criterion in ('spec', 'ml'):
        t0 = time.monotonic()
        res = subprocess.run([sys.executable, '-m', 'nms_nodes.cli', 'identify', 'roll-tracking',
                              str(out / 'id8'), '--out', str(out / f'id8_{criterion}.json'),
                              '--criterion', criterion], capture_output=True, text=True)
        wall = time.monotonic() - t0
        if res.returncode:
            raise SystemExit(f'identify failed: {res.stderr.strip()}')
        print(f'  nms identify --criterion {criterion}: {wall:.1f} s ({wall / 10:.2f} of the '
              f'target)')


if __name__ == '__main__':
    main()
