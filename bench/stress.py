"""A person's session under DDS faults (issue 21): does the middleware hold the stick's loop?

Runs a person's experiment in real time with the SHIPPED guards (watchdog 8 cycles, rate
guard 25 %, sample age 0.25 s, rt_priority 40), a virtual joystick moved by a script (a slow
sine) and the subject display open in headless Chromium, while on a schedule:

- ``nms topic echo /nms/stick/state --no-daemon`` joins the graph for 4 s (a new DDS
  participant, discovery and all) every ``--join-every`` s;
- another viewer is frozen (SIGSTOP) for ``--freeze-s`` s every ``--freeze-every`` s.

Beside it a FIFO sleeper (bench/probe.py's probe, one per CPU, at the stick's priority and
rate) sleeps to absolute deadlines: the machine's own floor. Printed at the end: whether
the session ended without an abort; the stick's longest loop gap and missed cycles against
the sleeper's; each process's share of a CPU; the display's figures from the manifest.

Usage: python bench/stress.py [--file roll_tracking_person.yaml] [--seconds 600]
       [--join-every 10] [--freeze-every 30] [--freeze-s 5] [--no-browser]
       [--set KEY=VALUE ...]

A stick-perturbation person file (``hardware_perturbation_person.yaml``) gets an LSL
outlet standing in for the amplifier (test/lsl_amplifier.py); its session's length is its
protocol's (``--set repetitions=2``: 52 tests, about 10 minutes). The sleeper runs at the
stick's ``rate_hz`` (``--set rate_hz=2000``).
"""

import argparse
import json
import os
from pathlib import Path
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'bench'))
from person import chromium, EXP, experiment_cmd, NMS, virtual_pilot  # noqa: E402
from probe import loop_figures, Probe  # noqa: E402

ARGS = ('--headless=new', '--no-sandbox', '--disable-dev-shm-usage', '--disable-gpu',
        '--disable-background-networking', '--disable-component-update', '--disable-sync',
        '--no-first-run', '--autoplay-policy=no-user-gesture-required',
        '--window-size=1280,800')


def _cpu_ticks(pid: int) -> int | None:
    try:
        f = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
        return int(f[11]) + int(f[12])  # utime + stime
    except (OSError, IndexError, ValueError):
        return None


def _processes(out: Path) -> dict[int, str]:
    """The session's processes: its nodes (by their params file) and the browser."""
    found = {}
    for d in Path('/proc').iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / 'cmdline').read_bytes().replace(b'\0', b' ').decode(errors='replace')
        except OSError:
            continue
        m = re.search(r'-m nms_nodes\.nodes\.(\w+) .*' + re.escape(str(out)), cmd)
        if m:
            found[int(d.name)] = m.group(1)
        elif '/chromium' in cmd.split(' ')[0]:
            found[int(d.name)] = 'chromium'
    return found


class CpuMeter(threading.Thread):
    """Each process's CPU share over the session, sampled every 2 s (a process's ticks since
    it was first seen)."""

    def __init__(self, out: Path):
        super().__init__(daemon=True)
        self.out, self.halt = out, threading.Event()
        self.first: dict[int, tuple[float, int, str]] = {}
        self.last: dict[int, tuple[float, int]] = {}

    def run(self):
        while not self.halt.wait(2.0):
            now = time.monotonic()
            for pid, name in _processes(self.out).items():
                t = _cpu_ticks(pid)
                if t is None:
                    continue
                self.first.setdefault(pid, (now, t, name))
                self.last[pid] = (now, t)

    def shares(self) -> dict[str, float]:
        """CPU percent of one core per process name (chromium: all its processes)."""
        hz = os.sysconf('SC_CLK_TCK')
        out: dict[str, float] = {}
        for pid, (t0, c0, name) in self.first.items():
            t1, c1 = self.last[pid]
            if t1 - t0 > 1.0:
                out[name] = out.get(name, 0.0) + 100.0 * (c1 - c0) / hz / (t1 - t0)
        return dict(sorted(out.items(), key=lambda kv: -kv[1]))


class Faults(threading.Thread):
    """Joins and a frozen viewer on a schedule; what was done, with its monotonic time."""

    def __init__(self, domain: int, join_every: float, freeze_every: float, freeze_s: float):
        super().__init__(daemon=True)
        self.env = {**os.environ, 'ROS_DOMAIN_ID': str(domain)}
        self.join_every, self.freeze_every, self.freeze_s = join_every, freeze_every, freeze_s
        self.halt, self.events, self.procs = threading.Event(), [], []

    def _echo(self):
        p = subprocess.Popen(NMS + ['topic', 'echo', '/nms/stick/state', '--no-daemon'],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             env=self.env)
        self.procs.append(p)
        return p

    def run(self):
        viewer = self._echo()
        t0 = time.monotonic()
        next_join, next_freeze = t0 + 5.0, t0 + 15.0
        joined = []
        while not self.halt.wait(0.1):
            now = time.monotonic()
            for p, until in list(joined):
                if now > until:
                    p.send_signal(signal.SIGINT)
                    joined.remove((p, until))
            if self.join_every and now >= next_join:
                joined.append((self._echo(), now + 4.0))
                self.events.append(('join', now))
                next_join += self.join_every
            if self.freeze_every and now >= next_freeze:
                viewer.send_signal(signal.SIGSTOP)
                self.events.append(('freeze', now))
                if self.halt.wait(self.freeze_s):
                    break
                viewer.send_signal(signal.SIGCONT)
                self.events.append(('thaw', time.monotonic()))
                next_freeze += self.freeze_every

    def close(self):
        self.halt.set()
        self.join(10)
        for p in self.procs:
            try:
                p.send_signal(signal.SIGCONT)
                p.kill()
                p.wait(5)
            except (OSError, subprocess.TimeoutExpired):
                pass


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--file', default='roll_tracking_person.yaml',
                    help='an experiment file of config/experiments (default: roll tracking '
                    'with a person)')
    ap.add_argument('--seconds', type=float, default=600.0, help='length of the session')
    ap.add_argument('--join-every', type=float, default=10.0)
    ap.add_argument('--freeze-every', type=float, default=30.0)
    ap.add_argument('--freeze-s', type=float, default=5.0)
    ap.add_argument('--no-browser', action='store_true', help='no subject display page')
    ap.add_argument('--set', action='append', default=[], metavar='KEY=VALUE')
    ap.add_argument('--out', type=Path, default=None)
    a = ap.parse_args()
    out = a.out or Path(tempfile.mkdtemp(prefix='nms-stress-')) / 'session'
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', 0))
        port = s.getsockname()[1]
    domain = 150 + os.getpid() % 50
    person = 'person' in a.file
    run_in = 5.0
    sets = [f'domain_id={domain}', f'run_in_s={run_in}']
    if 'hardware' not in a.file:
        sets += ['runs=1', f'measure_s={a.seconds - run_in:.2f}']
    if person:
        sets += ['nodes.joystick.device=virtual', f'nodes.joystick.virtual_port={port}',
                 'nodes.display.port=0', 'nodes.display.experimenter_port=0',
                 'nodes.display.wait_for_start=false']
    else:
        sets += ['clock=realtime']
    amp = None
    if person and 'hardware' in a.file:  # the EMG from an LSL outlet (the person tests')
        sys.path.insert(0, str(ROOT / 'test'))
        from lsl_amplifier import Amplifier
        amp = Amplifier(8, 1000.0)
        sets += [f'nodes.emg_acquisition.lsl_name={amp.name}',
                 'nodes.emg_acquisition.lsl_cardiac_channel=7']
    sets += a.set
    rate = float(next((x.split('=', 1)[1] for x in reversed(a.set)
                       if x.startswith('rate_hz=')), 500.0))
    cmd = experiment_cmd(EXP / a.file, out, sets)
    stop = threading.Event()
    virtual_pilot(port, stop)
    driver = None
    if person and not a.no_browser:
        driver = chromium(ARGS + (f'--user-data-dir={tempfile.mkdtemp(prefix="nms-chrome-")}',))
    rt = 40 + 2  # the stick's SCHED_FIFO priority (rt_priority 40 + its rank)
    probe = Probe(rate, priority=rt, until_stopped=True).start()
    faults = Faults(domain, a.join_every, a.freeze_every, a.freeze_s)
    meter = CpuMeter(out)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, 'PYTHONUNBUFFERED': '1'})
    lines = []
    try:
        for line in proc.stdout:
            lines.append(line)
            print(line, end='', flush=True)
            m = re.search(r'subject display: (\S+)', line)
            if m and driver is not None:
                driver.get(m.group(1))
            if 'graph connected' in line:
                faults.start()
                meter.start()
        rc = proc.wait()
    finally:
        stop.set()
        faults.close()
        meter.halt.set()
        if driver is not None:
            driver.quit()
        if amp is not None:
            amp.close()
    res = probe.result()
    print(f'\nsession: exit {rc}' + (' (no abort)' if rc == 0 else ' ABORTED: ' +
                                       ''.join(lines[-3:]).strip()))
    print(f'faults: {sum(e == "join" for e, _ in faults.events)} joins, '
          f'{sum(e == "freeze" for e, _ in faults.events)} freezes of '
          f'{a.freeze_s:g} s')
    gaps, missed, cycles, frames = [], 0, 0, [0, 0.0, 0.0, True]
    for run in sorted(out.glob('run*')):
        m = json.loads((run / 'manifest.json').read_text())
        lt = m.get('loop_timing') or {}
        h = lt.get('nominal_ms') or 1e3 / rate
        gap = h + (lt.get('jitter_max_ms') or 0.0)
        gaps.append(gap)
        missed += lt.get('missed_cycles') or 0
        cycles += m.get('n_ticks') or 0
        print(f'{run.name}: aborted {m.get("aborted")!r}; stick: longest gap {gap:.2f} ms, '
              f'{lt.get("missed_cycles")} missed cycles, longest late run '
              f'{lt.get("longest_late_run")}, most late in a second '
              f'{lt.get("most_late_per_s")}')
        d = m.get('display')
        if isinstance(d, dict) and d.get('frames'):
            print(f'  display: {d["frames"]} frames at {d["refresh_hz"]:.2f} Hz '
                  f'({(d.get("period") or {}).get("source")}), '
                  f'{100 * d["dropped_fraction"]:.2f} % dropped, '
                  f'{100 * (d["on_time_fraction"] or 0):.2f} % on time; target met: '
                  f'{d["meets_target"]}')
            n = d['frames']
            frames = [frames[0] + n, frames[1] + n * d['dropped_fraction'],
                      frames[2] + n * (d['on_time_fraction'] or 0),
                      frames[3] and bool(d['meets_target'])]
    if len(gaps) > 1:
        print(f'all {len(gaps)} runs: stick longest gap {max(gaps):.2f} ms, {missed} missed '
              f'of {cycles} cycles' + (
                  f'; display {frames[0]} frames, {100 * frames[1] / frames[0]:.2f} % '
                  f'dropped, {100 * frames[2] / frames[0]:.2f} % on time, target met in '
                  f'every run: {frames[3]}' if frames[0] else ''))
    for c, r in res.items():
        f = loop_figures(r)
        print(f'FIFO sleeper on cpu{c} (priority {rt}): longest gap '
              f'{1e3 * r["h"] + f["jitter_max_ms"]:.2f} ms, {f["missed"]} missed of {f["n"]}')
    print('CPU, % of one core: ' + ', '.join(f'{k} {v:.0f}'
                                              for k, v in meter.shares().items()))
    print(f'bags: {out}')


if __name__ == '__main__':
    main()
