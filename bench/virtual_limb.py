"""Study B's speed: one model-subject session (276 trials) through the node graph in
lock-step, and a two-group study of model subjects (``nms study``), with the machine's load.

Prints the session's simulated and wall time, its frames and real-time factor (from the
manifest), and the study's wall and CPU time per session; the figures for bench/results.md
and the README.

Usage: python bench/virtual_limb.py [--session] [--study N] [--out DIR]
       (default: both, N = 10 per group, in a temporary directory)
"""

import argparse
import json
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time

NMS = [sys.executable, '-m', 'nms_nodes.cli']
VL = Path(__file__).resolve().parents[1] / 'config' / 'experiments' / 'virtual_limb.yaml'


def load() -> str:
    return ' '.join(f'{x:.2f}' for x in os.getloadavg())


def session(out: Path) -> None:
    t0 = time.monotonic()
    res = subprocess.run(NMS + ['experiment', str(VL), '--out', str(out), '--quiet'],
                         capture_output=True, text=True)
    wall = time.monotonic() - t0
    if res.returncode:
        sys.exit(res.stderr)
    m = json.loads((out / 'run01' / 'manifest.json').read_text())
    sim = m['n_ticks'] / m['rate_hz']
    print(f'graph session: {m["n_ticks"]} frames = {sim:.1f} s simulated in '
          f'{m["wall_s"]:.1f} s ({m["realtime_factor"]:.2f}x real time), {wall:.1f} s '
          f'with start-up; {m["records_lost"]} records lost; load {load()}')


def study(out: Path, n: int) -> None:
    t0 = time.monotonic()
    res = subprocess.run(NMS + ['study', 'virtual-limb', '--subjects', str(n), '--out',
                                str(out), '--progress', 'none'], capture_output=True,
                         text=True)
    wall = time.monotonic() - t0
    if res.returncode:
        sys.exit(res.stderr)
    s = json.loads((out / 'study.json').read_text())
    per = [x['wall_s'] for x in s['sessions']]
    print(f'study: {len(per)} sessions in {s["wall_s"]:.1f} s on {s["ran_on"]}, '
          f'{wall:.1f} s with the analysis; {s["cpu_s"]:.0f} s CPU, '
          f'{min(per):.1f}-{max(per):.1f} s per session; load {load()}')
    print(res.stdout.strip().splitlines()[-6:])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--session', action='store_true')
    ap.add_argument('--study', type=int, default=None, metavar='N')
    ap.add_argument('--out', default=None)
    a = ap.parse_args()
    both = not a.session and a.study is None
    base = Path(a.out or tempfile.mkdtemp(prefix='nms-bench-vl-'))
    print(f'load before: {load()}')
    if a.session or both:
        session(base / 'session')
    if a.study is not None or both:
        study(base / 'study', a.study or 10)


if __name__ == '__main__':
    main()
