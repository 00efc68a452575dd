"""Progress of a run on the console: a bar on a terminal, plain lines otherwise."""

from __future__ import annotations

import sys
import time

__all__ = ['RunProgress']

LINE_EVERY_S = 10.0  # plain lines: one per this much wall time


class RunProgress:
    """Simulated time, rate against real time and ETA of one run.

    ``mode``: 'auto' (a bar when ``stream`` is a terminal, else lines), 'bar', 'lines' or
    'none'. The bar is tqdm's (it handles terminal width, redraw rate and clean-up).
    """

    def __init__(self, mode: str, total_s: float, label: str, stream=None):
        self.stream = stream or sys.stderr
        if mode == 'auto':
            mode = 'bar' if getattr(self.stream, 'isatty', lambda: False)() else 'lines'
        self.mode, self.total, self.label = mode, total_s, label
        self.t0 = time.monotonic()
        self.last_line = self.t0
        self.bar = None
        if mode == 'bar':
            from tqdm import tqdm
            self.bar = tqdm(total=round(total_s, 2), desc=label, unit='s sim', file=self.stream,
                            bar_format='{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} s '
                            'simulated [{elapsed}<{remaining}, {postfix}]', leave=False)

    def update(self, sim_s: float) -> None:
        now = time.monotonic()
        wall = now - self.t0
        rate = sim_s / wall if wall > 0 else 0.0
        if self.bar is not None:
            self.bar.n = round(min(sim_s, self.total), 2)
            self.bar.set_postfix_str(f'{rate:.2f}x real time', refresh=False)
            self.bar.refresh()
        elif self.mode == 'lines' and now - self.last_line >= LINE_EVERY_S:
            self.last_line = now
            eta = (self.total - sim_s) / rate if rate > 0 else float('inf')
            print(f'{self.label}: {sim_s:.1f} / {self.total:.1f} s simulated, {rate:.2f}x real '
                  f'time, ETA {eta:.0f} s', file=self.stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
