"""``stick_servo``: the control-loaded side stick (SPEC A1), the graph's pace-maker.

Lock-step: a new stick state is published as soon as the pilot moment of the step has
arrived. Real time: it is released on the wall-clock ticks of ``rate_hz`` (paced off the
executor's own wait, see ``wait_s``); the period jitter and late ticks (moment not yet there
at the tick) are reported. A state whose tick has passed goes out as soon as its moment
arrives, not one period later: the arm then answers sooner, so one late moment does not make
the next one late too.

Safety: the stick enters its safe state (no disturbance, pilot moment ignored, braked to
rest on a critically damped position hold) on an emergency stop (topic or Trigger service
``/nms/estop``), when the watchdog sees no pilot moment for ``watchdog_cycles`` cycles
(real time) or ``lockstep_watchdog_s`` (lock-step), when more than ``rate_fault_fraction``
of the cycles in any second are late (the loop misses its rate), and at the end of every
run. The core enforces the position, velocity, acceleration, moment and moment-rate limits
every cycle.
"""

from collections import deque
import math
import sys
import time

import numpy as np
from std_msgs.msg import String
from std_srvs.srv import Trigger

from nms_msgs_py import ESTOP_TOPIC
from nms_nodes.nodes.common import CoreNode, qos_profile, run


class StickServoNode(CoreNode):
    NODE = 'stick_servo'

    def __init__(self):
        super().__init__()
        self.pacer = None  # real time: the monotonic time of the next tick
        self.realtime = False
        self.pending = deque()
        self.last_input = time.monotonic()
        self.sent_at = np.zeros(0)
        self.latency = []
        self.create_subscription(String, ESTOP_TOPIC.name, self._estop_msg,
                                 qos_profile(ESTOP_TOPIC.qos))
        self.create_service(Trigger, ESTOP_TOPIC.name, self._estop_srv)
        self.watchdog = self.create_timer(0.05, self._lockstep_watchdog)

    # ----------------------------------------------------------------- run
    def prepare(self, cmd):
        self.realtime = cmd.get('clock') == 'realtime'
        self.pending = deque()
        self.pub_times = []
        self.publish_s = []  # how long each real-time publish call took
        self.late = 0
        self.overdue = False  # a tick passed with no state to send: send on arrival
        self.wake_times = []
        self.late_times = []  # ticks with no state to send (its moment not back yet)
        self.consecutive_late = 0
        self.max_late_run = 0
        # rate supervision: late cycles among the last second's
        self.late_window = deque(maxlen=max(1, int(round(self.values['rate_hz']))))
        self.late_in_window = 0
        self.max_late_in_window = 0
        self.sent_at = np.zeros(int(cmd['n_ticks']) + 1)
        self.latency = []
        self.pacer = None
        self.period_s = 1.0 / self.values['rate_hz']
        self.spin_s = 1e-6 * self.values['tick_spin_us']

    def go(self, cmd):
        self.last_input = time.monotonic()
        super().go(cmd)  # real time: state 0 goes out now, the clock starts in emit()

    # Real-time pacing off the executor's own wait, not an rclpy timer: a timer's expiry
    # wakes the executor's timer thread, which then wakes the executor (two wake-ups, each
    # with its latency, per tick). Here the executor waits for work until ``tick_spin_us``
    # before the tick and the clock is polled for the rest, so the tick does not inherit a
    # wake-up latency up to that long (the cost: that much CPU per tick).
    def wait_s(self) -> float:
        if self.pacer is None:
            return 0.1
        return min(max(self.pacer - self.spin_s - time.monotonic(), 0.0), 0.1)

    def after_wait(self):
        if self.pacer is None:
            return
        now = time.monotonic()
        if now < self.pacer - self.spin_s:
            return
        while now < self.pacer:
            now = time.monotonic()
        # like an rcl timer: one call however late, the next on the grid (phase kept)
        self.pacer += self.period_s * (1 + math.floor((now - self.pacer) / self.period_s))
        self._pace()

    def received(self, topic, rec):
        now = time.monotonic()
        self.last_input = now
        self.consecutive_late = 0
        k = int(rec[0])
        if k < len(self.sent_at) and self.sent_at[k] > 0.0:
            # sample-to-moment loop latency: stick state k out, pilot moment k back
            self.latency.append(now - self.sent_at[k])

    def publish(self, topic, rec):
        super().publish(topic, rec)
        k = int(rec[0])
        if k < len(self.sent_at):
            self.sent_at[k] = time.monotonic()

    def emit(self, out):
        if not self.realtime:
            return super().emit(out)
        # encoded on arrival, so that the tick itself only hands the bytes over
        self.pending.extend((topic, int(rec[0]), self._encode[topic](rec)) for topic, rec in out)
        if self.core is None or not self.pending:
            return
        if self.pacer is None:
            # The loop's start: state 0 at go, state 1 as soon as moment 0 has closed the
            # loop; the clock and its statistics start with state 1. (Clocked from go, the
            # first period is the nodes' reaction to go, up to ~7 ms: not a cycle.)
            first = self.pending[0][1] == 0
            self._send(clocked=not first)
            if not first:
                self.pacer = time.monotonic() + self.period_s
        elif self.overdue:
            self.overdue = False
            self._send()

    def _send(self, clocked: bool = True):
        topic, k, raw = self.pending.popleft()
        t = time.monotonic()
        self.pubs[topic].publish(raw)
        self.counts[topic] += 1
        if k < len(self.sent_at):
            self.sent_at[k] = t
        if clocked:
            self.publish_s.append(time.monotonic() - t)
            self.pub_times.append(t)  # the state's release: the period is measured here
        self._check_done()

    def _pace(self):
        if self.core is None:
            return
        now = time.monotonic()
        self.wake_times.append(now)
        late = not self.pending and not self.core.done
        self.overdue = late
        if len(self.late_window) == self.late_window.maxlen:
            self.late_in_window -= self.late_window[0]
        self.late_window.append(late)
        self.late_in_window += late
        self.max_late_in_window = max(self.max_late_in_window, self.late_in_window)
        if late:
            self.late += 1
            self.late_times.append(now)
            self.consecutive_late += 1
            self.max_late_run = max(self.max_late_run, self.consecutive_late)
            if self.consecutive_late >= self.values['watchdog_cycles']:
                self.fault(f'watchdog: no pilot moment for {self.consecutive_late} cycles')
            elif self.late_in_window > self.values['rate_fault_fraction'] * \
                    self.late_window.maxlen:
                self.fault(f'rate: {self.late_in_window} of the last '
                           f'{self.late_window.maxlen} cycles late')
            return
        if self.pending:
            self._send()

    def _lockstep_watchdog(self):
        # lock-step, and in real time until the loop has closed (the clock has started)
        if self.core is None or self.state != 'running' or self.core.done or \
                (self.realtime and self.pacer is not None):
            return
        idle = time.monotonic() - self.last_input
        if idle > self.values['lockstep_watchdog_s']:
            self.fault(f'watchdog: no pilot moment for {idle:.1f} s')

    # ----------------------------------------------------------------- safety
    def _estop_msg(self, msg: String):
        self.fault(f'emergency stop: {msg.data or "no reason given"}')

    def _estop_srv(self, request, response):
        was_running = self.core is not None
        self.fault(f'emergency stop: {request.__class__.__name__} service')
        response.success = True
        response.message = 'safe state' + (' (run stopped)' if was_running else '')
        return response

    def fault(self, reason: str):
        """Enter the safe state now and stop the run; the orchestrator aborts it."""
        t0 = time.monotonic()
        core = self.core
        if core is None:
            self.status(self.state, event='estop-idle', reason=reason)
            return
        self.core = None  # no more steps from pilot moments
        x_before = core.x.copy()
        t_safe = self._safe_state(core) - t0
        self.get_logger().error(f'{reason}: safe state after {1e3 * t_safe:.2f} ms')
        self.status('error', reason=f'stick_servo: {reason}', safe={
            'react_ms': 1e3 * t_safe, 'x_s_at_fault': float(x_before[0]),
            'xd_s_at_fault': float(x_before[1]), 'x_s_rest': float(core.x[0]),
            'xd_s_rest': float(core.x[1])})

    def _safe_state(self, core):
        """Stop pacing, switch the servo to its safe state and brake to rest (0.5 s).
        Returns the time (monotonic) at which the safe state was in force."""
        self.pacer = None
        core.safe()
        t_safe = time.monotonic()
        for _ in range(int(0.5 * self.values['rate_hz'])):
            core.hold_step()
        return t_safe

    def end_run(self):
        self._safe_state(self.core)  # every run ends in the safe state, braked to rest

    # ----------------------------------------------------------------- stats
    def output_flushed(self):
        return not self.realtime or not self.pending

    def done_stats(self):
        out = super().done_stats()
        out['limit_events'] = self.core.limit_events if self.core else 0
        if self.core is not None:
            out['end_state'] = {'safe': self.core.safe_state, 'x_s': float(self.core.x[0]),
                                'xd_s': float(self.core.x[1])}
        if self.latency:
            lat = 1e3 * np.array(self.latency)
            out['loop_latency_ms'] = {'p50': float(np.percentile(lat, 50)),
                                      'p99': float(np.percentile(lat, 99)),
                                      'max': float(lat.max())}
        if self.realtime and len(self.pub_times) > 2:
            period = np.diff(self.pub_times)
            h = self.period_s
            dev = np.abs(period - h)
            missed = np.flatnonzero(period > 1.5 * h)
            late_t = np.array(self.late_times)
            out['period'] = {
                'nominal_ms': 1e3 * h, 'p50_ms': 1e3 * float(np.percentile(period, 50)),
                'jitter_p50_ms': 1e3 * float(np.percentile(dev, 50)),
                'jitter_p99_ms': 1e3 * float(np.percentile(dev, 99)),
                'jitter_max_ms': 1e3 * float(dev.max()),
                'late_ticks': self.late,
                'longest_late_run': self.max_late_run,  # what the watchdog compares
                'most_late_per_s': self.max_late_in_window,  # what rate supervision compares
                'missed_cycles': len(missed),
                # when (monotonic s, begin and end of the long period), so that a missed
                # cycle can be set against what else the machine did then (bench/probe.py),
                # and whether a tick in it found no state to send (the moment was late:
                # the arm's side of the loop), else the stick itself ran late
                'missed_at': [[self.pub_times[i], self.pub_times[i + 1], bool(np.any(
                    (late_t > self.pub_times[i]) & (late_t < self.pub_times[i + 1])))]
                    for i in missed[:1000]],
            }
            wake = np.abs(np.diff(self.wake_times) - h)  # the pacing alone
            out['period']['timer_jitter_p99_ms'] = 1e3 * float(np.percentile(wake, 99))
            pub = 1e3 * np.array(self.publish_s)
            out['period']['publish_call_ms'] = {'p50': float(np.percentile(pub, 50)),
                                                'p99': float(np.percentile(pub, 99)),
                                                'max': float(pub.max())}
            out['period']['tick_spin_us'] = self.values['tick_spin_us']
        return out


def main(args=None):
    sys.exit(run(StickServoNode, args))


if __name__ == '__main__':
    main()
