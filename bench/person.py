"""What the person benchmarks share (bench/stress.py, bench/display_timing.py): the
experiment's command line, a virtual pilot's stick motion, a headless Chromium."""

import math
from pathlib import Path
import sys
import threading
import time

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from nms_nodes.joystick import send_virtual  # noqa: E402

NMS = [sys.executable, '-m', 'nms_nodes.cli']
EXP = ROOT / 'config' / 'experiments'


def experiment_cmd(file: Path, out: Path, sets: list[str]) -> list[str]:
    """``nms experiment FILE`` with ``--set`` each of ``sets``, no progress bar."""
    cmd = NMS + ['experiment', str(file), '--out', str(out), '--progress', 'none']
    for s in sets:
        cmd += ['--set', s]
    return cmd


def virtual_pilot(port: int, stop: threading.Event) -> threading.Thread:
    """A slow sine on the virtual joystick's axis 0 (a pilot's stick motion), 100 times a
    second until ``stop``; a feed not open yet is tried again."""
    def moves():
        t0 = time.monotonic()
        while not stop.is_set():
            try:
                send_virtual(port, [0.4 * math.sin(2 * math.pi * 0.4
                                                   * (time.monotonic() - t0))])
            except OSError:
                pass
            stop.wait(0.01)
    th = threading.Thread(target=moves, daemon=True)
    th.start()
    return th


def chromium(args, cpus: set[int] | None = None):
    """Debian's headless Chromium through its chromedriver, with ``args``; on ``cpus`` alone
    if given (the browser inherits the affinity it starts with)."""
    import os
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    opts = webdriver.ChromeOptions()
    opts.binary_location = '/usr/bin/chromium'
    for arg in args:
        opts.add_argument(arg)
    if cpus:
        os.sched_setaffinity(0, cpus)
    try:
        return webdriver.Chrome(service=Service('/usr/bin/chromedriver'), options=opts)
    finally:
        if cpus:
            os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))
