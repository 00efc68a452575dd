"""The subject display's timing with a person's graph: a 5-minute roll-tracking run in real
time, a virtual joystick moved by a script, the pilot display open in headless Chromium.

Prints the manifest's display figures (frames, refresh, dropped frames, the fraction of
samples on screen within two frame periods of their stamp, latency percentiles) and the
real-time loop's, with the machine's load; the figures for bench/results.md and the README.
The issue's target: 95 % of samples within two frame periods, under 1 % dropped frames.

Usage: python bench/display_timing.py [--seconds 300] [--out DIR] [--rt-priority 40]
       [--cpu-layout free|loop_core] [--browser-cpus 0]
"""

import argparse
import json
import os
from pathlib import Path
import re
import socket
import subprocess
import sys
import tempfile
import threading

sys.path.insert(0, str(Path(__file__).resolve().parent))
from person import chromium, EXP, experiment_cmd, virtual_pilot  # noqa: E402

FILE = EXP / 'roll_tracking_person.yaml'
ARGS = ('--headless=new', '--no-sandbox', '--disable-dev-shm-usage',
        '--autoplay-policy=no-user-gesture-required', '--window-size=1280,800')


def load() -> str:
    return ' '.join(f'{x:.2f}' for x in os.getloadavg())


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seconds', type=float, default=300.0)
    ap.add_argument('--out', type=Path, default=None)
    ap.add_argument('--rt-priority', type=int, default=40)
    ap.add_argument('--cpu-layout', default='free', help="the experiment's cpu_layout "
                    '(loop_core: the stick and the joystick on the last CPU)')
    ap.add_argument('--browser-cpus', default='', help='CPUs of the browser (taskset list, '
                    "e.g. 0: with loop_core, beside the display node; '': the OS's choice)")
    a = ap.parse_args()
    out = a.out or Path(tempfile.mkdtemp(prefix='nms-display-')) / 'run'
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', 0))
        port = s.getsockname()[1]
    run_in = 15.0
    sets = ['runs=1', f'run_in_s={run_in}', f'measure_s={a.seconds - run_in:.2f}',
            'nodes.joystick.device=virtual', f'nodes.joystick.virtual_port={port}',
            'nodes.display.port=0', 'nodes.display.experimenter_port=0',
            'nodes.display.wait_for_start=false', f'rt_priority={a.rt_priority}',
            f'cpu_layout={a.cpu_layout}',
            # as bench/graph.py: a noisy hour is measured, not stopped by the guards
            'nodes.stick_servo.watchdog_cycles=100', 'nodes.stick_servo.rate_fault_fraction=1.0']
    cmd = experiment_cmd(FILE, out, sets)
    stop = threading.Event()
    virtual_pilot(port, stop)
    # chromedriver and the browser inherit the CPUs given
    driver = chromium(ARGS, {int(c) for c in a.browser_cpus.split(',')} if a.browser_cpus
                      else None)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, 'PYTHONUNBUFFERED': '1'})
    try:
        for line in proc.stdout:
            print(line, end='')
            m = re.search(r'subject display: (\S+)', line)
            if m:
                driver.get(m.group(1))
                break
        for line in proc.stdout:
            print(line, end='')
        rc = proc.wait()
    finally:
        stop.set()
        driver.quit()
    if rc:
        sys.exit(f'the run failed (exit {rc})')
    m = json.loads((out / 'run01' / 'manifest.json').read_text())
    d, lt = m['display'], m['loop_timing'] or {}
    print(f'display: {d["frames"]} frames at {d["refresh_hz"]:.2f} Hz, {d["dropped"]} dropped '
          f'({100 * d["dropped_fraction"]:.3f} %); {d["samples"]} samples, '
          f'{100 * d["on_time_fraction"]:.2f} % within two frame periods; latency of the '
          f'newest sample p50 {d["latency_ms"]["p50"]:.1f} ms, p95 {d["latency_ms"]["p95"]:.1f}'
          f' ms, max {d["latency_ms"]["max"]:.1f} ms; of the oldest new sample p50 '
          f'{d["latency_oldest_ms"]["p50"]:.1f} ms, p95 {d["latency_oldest_ms"]["p95"]:.1f} ms;'
          f' target met: {d["meets_target"]}')
    print(f'loop: {lt.get("missed_cycles")} missed cycles, jitter p99 '
          f'{lt.get("jitter_p99_ms")} ms; load {load()}; bag {out / "run01"}')


if __name__ == '__main__':
    main()
