"""E-stop benchmark (issue 16): every stop path, timed as the tests time it, several times.

For each clock (lock-step, real time) and path it starts a long run, stops it and reads
from the bag: the request's stamp, the first safe sample's publication (the stick's stamp
in its status) and the sample's reception by the recorder (the bag's log time). Paths:

  shell     ``nms estop`` from another process; also timed from before that process starts
  watch     ``nms estop --watch`` already running: Enter -> safe
  sigint    Ctrl-C (SIGINT) in the orchestrator's terminal
  watchdog  (real time) the arm stopped: from its last moment to the safe state

Usage: python bench/estop.py [--repeats 3] [--clocks lockstep,realtime]
"""

import argparse
import json
import os
from pathlib import Path
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np


NMS = [sys.executable, '-m', 'nms_nodes.cli']
LONG = ['--set', 'runs=1', '--set', 'run_in_s=1.0', '--set', 'measure_s=600.0',
        '--set', 'nodes.stick_servo.rate_fault_fraction=1.0']


def start(out: Path, domain: int, clock: str, *extra) -> subprocess.Popen:
    proc = subprocess.Popen(NMS + ['experiment', '--out', str(out), '--quiet', '--set',
                                   f'domain_id={domain}', '--set', f'clock={clock}', *LONG,
                                   *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    end = time.monotonic() + 60
    while time.monotonic() < end:  # running: a second of recording
        mcap = list((out / 'run01').glob('*.mcap')) if (out / 'run01').is_dir() else []
        if mcap and mcap[0].stat().st_size > 300_000:
            return proc
        if proc.poll() is not None:
            raise RuntimeError(proc.communicate()[1])
        time.sleep(0.05)
    proc.kill()
    raise RuntimeError('the run did not start')


def safe_report(bag: Path) -> tuple[dict, int]:
    """The stick's final safe-state report and the bag's log time of the first safe
    sample."""
    from rosbags.highlevel import AnyReader
    from nms_msgs_py import STICK_STATE
    from nms_msgs_py.cdr import records
    from nms_nodes.graph.roll_tracking import SAFE_STATE
    first, report = None, None
    with AnyReader([bag]) as reader:
        for c, t, raw in reader.messages():
            if c.topic == '/nms/stick/state' and first is None:
                rec = records(raw, STICK_STATE.label, STICK_STATE.size)
                if np.any(rec[:, -1].astype(int) & SAFE_STATE):
                    first = t
            elif c.topic == '/nms/status':
                st = json.loads(reader.deserialize(raw, c.msgtype).data)
                if st.get('node') == 'stick_servo' and 'at_rest' in st.get('safe', {}):
                    report = st['safe']
    return report, first


def one(path: str, clock: str, domain: int) -> dict:
    with tempfile.TemporaryDirectory() as d:
        out = Path(d)
        proc = start(out, domain, clock)
        t_cmd = time.time_ns()
        if path == 'shell':
            subprocess.run(NMS + ['estop', '--domain-id', str(domain), '--reason', 'bench'],
                           capture_output=True, timeout=30)
        elif path == 'watch':
            w = subprocess.Popen(NMS + ['estop', '--domain-id', str(domain), '--watch'],
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            w.stdout.readline()
            w.stdin.write('\nq\n')
            w.stdin.flush()
            w.wait(10)
        elif path == 'sigint':
            proc.send_signal(signal.SIGINT)
        elif path == 'watchdog':
            pids = {}
            for p in Path('/proc').iterdir():
                try:
                    cmd = (p / 'cmdline').read_bytes().split(b'\0')
                except OSError:
                    continue
                if any(str(out).encode() in c for c in cmd) and b'-m' in cmd:
                    pids[cmd[cmd.index(b'-m') + 1].decode().rsplit('.', 1)[-1]] = int(p.name)
            os.kill(pids['arm_plant'], signal.SIGSTOP)
        proc.communicate(timeout=60)
        rep, first_bag = safe_report(out / 'run01')
        if path == 'sigint':
            from rosbags.highlevel import AnyReader
            with AnyReader([out / 'run01']) as reader:
                stops = [json.loads(reader.deserialize(raw, c.msgtype).data)
                         for c, _, raw in reader.messages()
                         if c.topic == '/nms/control']
            stamp = [c for c in stops if c.get('cmd') == 'stop'][0]['stamp_ns']
        else:
            stamp = rep['request_stamp_ns']
        res = {'react_ms': 1e-6 * (rep['first_safe_ns'] - stamp),
               'wire_ms': 1e-6 * (first_bag - stamp),
               'braking_ms': 1e-6 * (rep['rest_ns'] - rep['first_safe_ns']),
               'samples': rep['tail_samples']}
        if path == 'shell':  # the watch client started long before
            res['with_start_ms'] = 1e-6 * (rep['first_safe_ns'] - t_cmd)
        return res


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--repeats', type=int, default=3)
    ap.add_argument('--clocks', default='lockstep,realtime')
    args = ap.parse_args()
    domain = 40 + os.getpid() % 50
    print(f'{"clock":9s} {"path":9s} {"from request to first safe sample, ms":>38s}  '
          f'{"in the bag":>10s}  {"incl. start-up":>14s}  {"braking":>8s}')
    for clock in args.clocks.split(','):
        for path in ('shell', 'watch', 'sigint') + (('watchdog',) if clock == 'realtime'
                                                    else ()):
            rows = [one(path, clock, domain) for _ in range(args.repeats)]

            def span(key):
                v = [r[key] for r in rows if key in r]
                return f'{min(v):.1f}-{max(v):.1f}' if v else '-'
            print(f'{clock:9s} {path:9s} {span("react_ms"):>38s}  {span("wire_ms"):>10s}  '
                  f'{span("with_start_ms"):>14s}  {span("braking_ms"):>8s}', flush=True)


if __name__ == '__main__':
    main()
