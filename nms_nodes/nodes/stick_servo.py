"""``stick_servo``: the control-loaded side stick (SPEC A1), the graph's pace-maker.

Lock-step: a new stick state is published as soon as the pilot moment of the step has
arrived. Real time: it is published on a wall-clock timer at ``rate_hz``; the period jitter
and late ticks (moment not yet there when the timer fires) are reported.
"""

from collections import deque
import sys
import time

import numpy as np

from nms_nodes.nodes.common import CoreNode, run


class StickServoNode(CoreNode):
    NODE = 'stick_servo'

    def prepare(self, cmd):
        self.realtime = cmd.get('clock') == 'realtime'
        self.pending = deque()
        self.pub_times = []
        self.late = 0
        if getattr(self, 'pacer', None) is not None:
            self.destroy_timer(self.pacer)
            self.pacer = None

    def go(self, cmd):
        if self.realtime:
            self.pacer = self.create_timer(1.0 / self.values['rate_hz'], self._pace)
        super().go(cmd)

    def emit(self, out):
        if not self.realtime:
            return super().emit(out)
        self.pending.extend(out)

    def _pace(self):
        if not self.pending:
            if self.core is not None and not self.core.done:
                self.late += 1
            return
        topic, rec = self.pending.popleft()
        self.publish(topic, rec)
        self.pub_times.append(time.monotonic())
        self._check_done()

    def output_flushed(self):
        return not self.realtime or not self.pending

    def done_stats(self):
        out = super().done_stats()
        out['limit_events'] = self.core.limit_events if self.core else 0
        if self.realtime and len(self.pub_times) > 2:
            period = np.diff(self.pub_times)
            h = 1.0 / self.values['rate_hz']
            dev = np.abs(period - h)
            out['period'] = {
                'nominal_ms': 1e3 * h, 'p50_ms': 1e3 * float(np.percentile(period, 50)),
                'jitter_p50_ms': 1e3 * float(np.percentile(dev, 50)),
                'jitter_p99_ms': 1e3 * float(np.percentile(dev, 99)),
                'jitter_max_ms': 1e3 * float(dev.max()),
                'late_ticks': self.late,
                'missed_cycles': int(np.sum(period > 1.5 * h)),
            }
            if self.pacer is not None:
                self.destroy_timer(self.pacer)
                self.pacer = None
        return out


def main(args=None):
    sys.exit(run(StickServoNode, args))


if __name__ == '__main__':
    main()
