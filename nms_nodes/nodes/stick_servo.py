"""``stick_servo``: the control-loaded side stick (SPEC A1), the graph's pace-maker.

Lock-step: a new stick state is published as soon as the pilot moment of the step has
arrived, and never more than ``LOCKSTEP_WINDOW`` ticks ahead of what the recorder has
(``/nms/recorder/progress``), so that no publisher outruns a reader's queue however slow
the machine. Real time: states are released on the wall-clock ticks of ``rate_hz`` (paced
off the executor's own wait, see ``wait_s``); the period jitter and late ticks (moment not
yet there at the tick) are reported. A state whose tick has passed goes out as soon as its
moment arrives, not one period later: the arm then answers sooner, so one late moment does
not make the next one late too.

Safety: the stick enters its safe state (no disturbance, pilot moment ignored, a critically
damped position hold where it is) on an emergency stop (the topic or Trigger service
``/nms/estop``, or the local e-stop port, see ``nms_msgs_py.estop_socket``), on the
orchestrator's ``stop``, when the watchdog sees no pilot moment for ``watchdog_cycles``
cycles (real time) or ``lockstep_watchdog_s`` (lock-step), and when more than
``rate_fault_fraction`` of the cycles in any second are late. The first safe-state sample
(status flag ``SAFE_STATE``) goes out at once; the loop then keeps publishing safe-state
samples at ``rate_hz`` on the wall clock until the stick is at rest, and only then reports
the fault's end (``safe.at_rest``), so the bag holds the whole braking. A real-time run
ends the same way; a lock-step run (a model subject) is braked in the model. The core
enforces the position, velocity, acceleration, moment and moment-rate limits every cycle.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
import json
import math
import os
import socket
import sys
import threading
import time

import numpy as np
from std_msgs.msg import Int64, String
from std_srvs.srv import Trigger

from nms_msgs_py import (CONTROL_TOPIC, ESTOP_TOPIC, estop_socket, LOCKSTEP_WINDOW,
                         RECORDER_PROGRESS_TOPIC)
from nms_nodes.nodes.core_node import CoreNode, for_me
from nms_nodes.nodes.process import run
from nms_nodes.nodes.qos import qos_profile
from nms_nodes.nodes.sched import batch_priority

__all__ = ['StickServoNode', 'parse_estop']

STICK_T = '/nms/stick/state'
MAX_TAIL_S = 3.0       # longest safe tail on the wire; the hold settles within ~0.1 s,
# but a publish to a stopped subscriber blocked for about 1 s over shared memory
# (dds_transport: shm, docs/safety.md)
REST_SAMPLES = 5       # consecutive samples at rest that end the tail
SERVE_POLL_S = 0.001   # the e-stop port's reading while the loop runs in this process


def _json_dict(text: str) -> dict | None:
    try:
        obj = json.loads(text)
    except ValueError:
        return None
    return obj if isinstance(obj, dict) else None


def parse_estop(data: str, received_ns: int) -> dict:
    """An e-stop request: JSON {reason, stamp_ns, source} or plain text (the reason)."""
    try:
        req = json.loads(data)
    except ValueError:
        req = None
    if not isinstance(req, dict):
        req = {'reason': data}
    stamp = req.get('stamp_ns')
    return {'reason': str(req.get('reason') or 'no reason given'),
            'stamp_ns': int(stamp) if isinstance(stamp, (int, float)) else received_ns,
            'source': str(req.get('source') or 'unknown'), 'received_ns': received_ns}


@dataclass
class SafeTail:
    """The safe state on the wire: from the first safe sample until at rest."""

    core: object
    reason: str | None      # None: the normal end of a real-time run
    request: dict
    until: float            # monotonic deadline of the tail
    info: dict = field(default_factory=dict)
    rest_count: int = 0
    samples: int = 0
    first: dict = field(default_factory=dict)  # the first safe sample's send (its mark)

    def settle(self):
        """The first safe sample's times, once it is sent."""
        if self.first.get('done_ns') and 'first_safe_ns' not in self.info:
            t_ns = self.first['done_ns']
            self.info.update(first_safe_ns=t_ns, first_safe_call_ns=self.first['call_ns'],
                             react_ms=1e-6 * (t_ns - self.request['stamp_ns']))

    def report(self) -> dict:
        self.settle()
        return {**self.info, 'reason': self.reason, 'source': self.request.get('source'),
                'request_reason': self.request.get('reason'),
                'request_stamp_ns': self.request.get('stamp_ns'),
                'received_ns': self.request.get('received_ns'), 'via': self.request.get('via'),
                'tail_samples': self.samples}


class StickServoNode(CoreNode):
    NODE = 'stick_servo'
    PUBLISH_OFF_LOOP = True

    def __init__(self, **kw):
        super().__init__(**kw)
        self.pacer = None  # the monotonic time of the next tick (real time, or a safe tail)
        self.realtime = False
        self.pending = deque()
        self.gated = deque()   # lock-step: records held until the recorder catches up
        self.gate = False
        self.recorded = 0
        self.tail: SafeTail | None = None
        self.latched: dict | None = None  # an e-stop with no run going: no run starts
        self.run_core = None
        self.last_input = time.monotonic()
        self.last_input_ns = time.time_ns()
        self.sent_at = np.zeros(0)
        self.latency = []
        self.create_subscription(String, ESTOP_TOPIC.name, self._estop_msg,
                                 qos_profile(ESTOP_TOPIC.qos))
        self.create_service(Trigger, ESTOP_TOPIC.name, self._estop_srv)
        self.progress_sub = self.create_subscription(
            Int64, RECORDER_PROGRESS_TOPIC.name, self._progress,
            qos_profile(RECORDER_PROGRESS_TOPIC.qos))
        self.watchdog = self.create_timer(0.05, self._lockstep_watchdog)
        self.estop_port = self._open_estop_port()
        self._port_polled = 0.0

    def destroy_node(self):
        if self.estop_port is not None:  # frees the address at once (in-process tests)
            self.estop_port.close()
            self.estop_port = None
        super().destroy_node()

    def _open_estop_port(self):
        try:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            sock.bind(estop_socket(int(os.environ.get('ROS_DOMAIN_ID', '0'))))
            sock.setblocking(False)
            return sock
        except OSError as exc:  # another stick servo on this domain and host has it
            self.get_logger().warning(f'local e-stop port not available ({exc}); the '
                                      f'/nms/estop topic and service still work')
            return None

    def _matched(self) -> bool:
        # lock-step pacing needs the recorder's progress: a report lost before discovery
        # would hold the loop until the next one
        return super()._matched() and self.progress_sub.get_publisher_count() >= 1

    # ----------------------------------------------------------------- run
    def _control(self, msg):
        # a latched stop refuses every new run (the orchestrator ends the session on it)
        if self.latched is not None:
            try:
                cmd = json.loads(msg.data)
            except ValueError:
                cmd = None
            if isinstance(cmd, dict) and cmd.get('cmd') == 'prepare' \
                    and for_me(cmd, self.NODE):
                self.status('error', reason=f'stick_servo: {self.latched["reason"]} '
                            f'(latched: no run starts)', estop=self.latched)
                return
        super()._control(msg)

    def prepare(self, cmd):
        self.realtime = cmd.get('clock') == 'realtime'
        self.gate = bool(cmd.get('pace_by_recorder')) and not self.realtime
        self.recorded = 0
        self.pending = deque()
        self.gated = deque()
        self.tail = None
        self.run_core = self.core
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
        # the clock polling at most a tenth of the period: at 2 kHz 200 us of it took the
        # stick's process from 62-65 % of a CPU to 89 %, with no fewer missed cycles
        self.spin_s = min(1e-6 * self.values['tick_spin_us'], 0.1 * self.period_s)
        self.to_guest.clear()

    def go(self, cmd):
        self.last_input = time.monotonic()
        super().go(cmd)  # real time: state 0 goes out now, the clock starts in emit()

    def stop_run(self, cmd: dict):
        if self.core is not None and self.state == 'running' and self.tail is None:
            self.fault(f'stopped: {cmd.get("reason") or "by the orchestrator"}',
                       request={'stamp_ns': cmd.get('stamp_ns'), 'source': 'orchestrator',
                                'via': cmd.get('via', CONTROL_TOPIC.name)})
        elif self.tail is None:
            super().stop_run(cmd)

    # Real-time pacing off the executor's own wait, not an rclpy timer: a timer's expiry
    # wakes the executor's timer thread, which then wakes the executor (two wake-ups, each
    # with its latency, per tick). Here the executor waits for work until ``tick_spin_us``
    # before the tick and the clock is polled for the rest, so the tick does not inherit a
    # wake-up latency up to that long (the cost: that much CPU per tick).
    def wait_s(self) -> float:
        if self.pacer is None:
            # the local e-stop port is read after each return: while a run goes (in
            # lock-step the loop may wait for the recorder), at least every 5 ms
            return 0.005 if self.core is not None else 0.1
        return min(max(self.pacer - self.spin_s - time.monotonic(), 0.0), 0.1)

    def after_wait(self):
        self._poll_estop_port()
        if self.pacer is None:
            return
        now = time.monotonic()
        if now < self.pacer - self.spin_s:
            return
        while now < self.pacer:
            now = time.monotonic()
        # like an rcl timer: one call however late, the next on the grid (phase kept)
        self.pacer += self.period_s * (1 + math.floor((now - self.pacer) / self.period_s))
        if self.tail is not None:
            self._tail_tick()
        else:
            self._pace()

    def received(self, topic, rec):
        now = time.monotonic()
        self.last_input = now
        self.last_input_ns = time.time_ns()
        self.consecutive_late = 0
        k = int(rec[0])
        if k < len(self.sent_at) and self.sent_at[k] > 0.0:
            # sample-to-moment loop latency: stick state k out, pilot moment k back
            self.latency.append(now - self.sent_at[k])
        return True

    def publish(self, topic, rec):
        super().publish(topic, rec)
        k = int(rec[0])
        if topic == STICK_T and k < len(self.sent_at):
            self.sent_at[k] = time.monotonic()

    def emit(self, out):
        # only the stick's state is paced (the clock, the recorder's progress); what else
        # the core gives (the protocol state of a stick-perturbation test) goes out at once
        side = [(topic, rec) for topic, rec in out if topic != STICK_T]
        if side:
            super().emit(side)
            self.serve(side)
            out = [(topic, rec) for topic, rec in out if topic == STICK_T]
        if not self.realtime:
            if not self.gate:
                super().emit(out)
                return self.serve(out)
            self.gated.extend(out)
            return self._release_gated()
        # encoded on arrival, so that the tick itself only hands the bytes over
        self.pending.extend((topic, int(rec[0]), self._encode[topic](rec), rec)
                            for topic, rec in out)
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

    def _release_gated(self):
        while self.gated and int(self.gated[0][1][0]) <= self.recorded + LOCKSTEP_WINDOW:
            out = [self.gated.popleft()]
            super().emit(out)
            self.serve(out)

    def _progress(self, msg: Int64):
        self.recorded = int(msg.data)
        if self.gated and self.core is not None:
            self._release_gated()
            self._check_done()

    def _send(self, clocked: bool = True):
        topic, k, raw, rec = self.pending.popleft()
        t = time.monotonic()
        if self.blocker.sizes.get(topic, 1) == 1:
            self.write(topic, raw)
            self.counts[topic] += 1
        else:  # (a person's loop at 2 kHz) released now, on the wire in blocks
            self.write_records(topic, self.blocker.add(topic, rec))
        if k < len(self.sent_at):
            self.sent_at[k] = t
        if clocked:
            self.publish_s.append(time.monotonic() - t)
            self.pub_times.append(t)  # the state's release: the period is measured here
        self.serve([(topic, rec)])
        self._check_done()

    def serve_poll(self):
        # the loop in this process (lock-step: for up to LOCKSTEP_WINDOW ticks on end) reads
        # the e-stop port as often as a returning executor would
        now = time.monotonic()
        if now - self._port_polled >= SERVE_POLL_S:
            self._port_polled = now
            self._poll_estop_port()

    def guest_failed(self, guest):
        # a device lost, a sample too old, a model fault: the safe state now, for its
        # reason, not the watchdog's a few cycles later
        self.fault(guest.failed, request={'source': guest.NODE})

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
                self.fault(f'watchdog: no pilot moment for {self.consecutive_late} cycles',
                           request=self._input_request('watchdog'))
            elif self.late_in_window > self.values['rate_fault_fraction'] * \
                    self.late_window.maxlen:
                self.fault(f'rate: {self.late_in_window} of the last '
                           f'{self.late_window.maxlen} cycles late',
                           request=self._input_request('rate guard'))
            return
        if self.pending:
            self._send()

    def _input_request(self, source: str) -> dict:
        # a missing input is detectable from the last input that arrived
        return {'stamp_ns': self.last_input_ns, 'source': source}

    def _lockstep_watchdog(self):
        # lock-step, and in real time until the loop has closed (the clock has started)
        if self.core is None or self.state != 'running' or self.core.done or self.gated or \
                (self.realtime and self.pacer is not None):
            return
        idle = time.monotonic() - self.last_input
        if idle > self.values['lockstep_watchdog_s']:
            self.fault(f'watchdog: no pilot moment for {idle:.1f} s',
                       request=self._input_request('watchdog'))

    # ----------------------------------------------------------------- safety
    def _estop_msg(self, msg: String):
        req = parse_estop(msg.data, time.time_ns())
        self.fault(f'emergency stop: {req["reason"]}', request={**req, 'via': ESTOP_TOPIC.name})

    def _estop_srv(self, request, response):
        was_running = self.core is not None
        self.fault('emergency stop: Trigger service call (no reason given)',
                   request={'stamp_ns': time.time_ns(), 'source': 'Trigger service',
                            'via': 'service ' + ESTOP_TOPIC.name})
        response.success = True
        response.message = 'safe state' + (' (run stopped)' if was_running else '')
        return response

    def _poll_estop_port(self):
        """The local e-stop port, polled after every executor return (at least once per
        tick while a run goes): a request is in force before the next tick."""
        if self.estop_port is None:
            return
        while True:
            try:
                data, addr = self.estop_port.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            text = data.decode(errors='replace')
            cmd = _json_dict(text)
            if cmd is not None and cmd.get('cmd') == 'stop':
                # the orchestrator's stop (an abort), sent here as well as on /nms/control:
                # in force by the next tick, whatever DDS does with the other copy
                if for_me(cmd, self.NODE):
                    self.stop_run({**cmd, 'via': 'local port'})
                continue
            req = parse_estop(text, time.time_ns())
            was_running = self.fault(f'emergency stop: {req["reason"]}',
                                     request={**req, 'via': 'local port'})
            if addr:
                ack = {'node': self.NODE, 'pid': os.getpid(), 'safe': True,
                       'was_running': was_running,
                       'run': self.run['run'] if self.run else None,
                       'first_safe_ns': (self.tail.info.get('first_safe_ns')
                                         if self.tail and was_running else None)}
                try:
                    self.estop_port.sendto(json.dumps(ack).encode(), addr)
                except OSError:  # the client has gone
                    pass

    def fault(self, reason: str, *, request: dict | None = None) -> bool:
        """Enter the safe state now (the first safe sample is published before this
        returns) and stop the run; the orchestrator aborts it. Returns whether a run was
        stopped."""
        request = {'received_ns': time.time_ns(), **(request or {})}
        request['stamp_ns'] = request.get('stamp_ns') or request['received_ns']
        if self.tail is not None and self.tail.reason is not None:
            return True  # a stop in force: already safe
        core = self.core
        if core is None or self.tail is not None:
            # no run going (before the first, between runs, or braking after a run's
            # normal end): the stick holds already; the stop is latched, so that the
            # orchestrator ends the session instead of starting the next run
            self.latched = {'reason': reason, 'request_stamp_ns': request['stamp_ns'],
                            'source': request.get('source')}
            self.get_logger().error(f'{reason} (no run going): latched, no run starts')
            self.status('error', reason=f'stick_servo: {reason} (no run going)',
                        event='estop-idle', estop=self.latched)
            return False
        self._start_tail(core, reason, request)
        react = self.tail.info.get('react_ms')
        self.get_logger().error(f'{reason}: first safe sample ' + (
            f'{react:.2f} ms after the request' if react is not None else
            'in force, not on the wire after a period (its send held by Fast DDS)'))
        self.status('error', reason=f'stick_servo: {reason}', safe=self.tail.report())
        return True

    def _start_tail(self, core, reason, request):
        if not self.realtime and self.owns_process:  # braking on the wall clock: not batch
            self.sched = batch_priority(0)
        unpublished = bool(self.pending or self.gated)
        self.pending.clear()
        self.gated.clear()
        self.core = None  # no more steps from pilot moments
        x0 = core.x.copy()
        core.safe()
        # state k not yet out: it goes out flagged (the hold is in force from it on)
        rec = core.safe_record() if unpublished else core.safe_step()
        # the states released but held for a block go out first, in order
        self.write_records(STICK_T, self.blocker.drain(STICK_T))
        self.tail = SafeTail(core, reason, request, time.monotonic() + MAX_TAIL_S,
                             {'x_s_at_fault': float(x0[0]), 'xd_s_at_fault': float(x0[1])})
        # the sample is on the wire between the call and its return: the safety time is
        # taken at the return (the bound), a reader may have it before then. In real time
        # the publish thread sends it (after what was queued before it): waited for here
        # up to a period, which it takes unless Fast DDS holds the send; then the times are
        # filled in when it is sent (``SafeTail.report``) and the log says so
        self.tail.first = self._publish_safe(rec, wait_s=self.period_s)
        self.tail.info.update(first_safe_tick=int(rec[0]))
        self.tail.settle()
        self.pacer = time.monotonic() + self.period_s

    def _publish_safe(self, rec, wait_s: float = 0.0) -> dict:
        """Send a safe sample; its mark (``call_ns``, ``done_ns`` once sent)."""
        mark = {'event': threading.Event()}
        self.write(STICK_T, self._encode[STICK_T](rec), mark)
        self.counts[STICK_T] += 1
        self.tail.samples += 1
        if wait_s:
            mark['event'].wait(wait_s)
        return mark

    def _tail_tick(self):
        tail = self.tail
        rec = tail.core.safe_step()
        last = self._publish_safe(rec)
        tail.rest_count = tail.rest_count + 1 if tail.core.at_rest() else 0
        if tail.rest_count < REST_SAMPLES and time.monotonic() < tail.until:
            return
        self.pacer = None
        # the tail's end is reported with its samples on the wire (braked and holding: a
        # wait here holds no one); the publish thread's queue, at most a second
        if self.writer is not None and not self.writer.flush(1.0):
            self.get_logger().error('safe tail: samples still not sent after 1 s')
        x = tail.core.x
        tail.info.update(at_rest=tail.rest_count >= REST_SAMPLES,
                         rest_ns=last.get('done_ns') or time.time_ns(),
                         x_s_rest=float(x[0]), xd_s_rest=float(x[1]),
                         last_safe_tick=int(rec[0]))
        tail.settle()
        if tail.reason is None:  # the normal end of a real-time run
            self.t_done = time.monotonic()
            self.status('done', stats=self.done_stats())
        else:
            self.status('error', reason=f'stick_servo: {tail.reason}', safe=tail.report())

    def model_fault(self, reason: str):
        self.fault(reason)  # the stick's own model failed: safe state all the same

    def end_run(self) -> bool:
        if self.realtime:  # a person may hold the stick: brake to rest on the wire
            self._start_tail(self.core, None, {'stamp_ns': time.time_ns(),
                                               'source': 'end of run'})
            return False
        core = self.core  # a model subject: braked in the model (0.5 s)
        core.safe()
        for _ in range(int(0.5 * self.values['rate_hz'])):
            core.hold_step()
        return True

    # ----------------------------------------------------------------- stats
    def output_flushed(self):
        return not self.pending and not self.gated

    def done_stats(self):
        out = super().done_stats()
        core = self.run_core
        out['limit_events'] = core.limit_events if core else 0
        if core is not None:
            out['end_state'] = {'safe': core.safe_state, 'x_s': float(core.x[0]),
                                'xd_s': float(core.x[1])}
        if self.tail is not None:
            out['safe_tail'] = self.tail.report()
        if self.latency:
            lat = 1e3 * np.array(self.latency)
            out['loop_latency_ms'] = {'p50': float(np.percentile(lat, 50)),
                                      'p99': float(np.percentile(lat, 99)),
                                      'max': float(lat.max())}
        if self.realtime and len(self.pub_times) > 2:
            out['period'] = self._period_stats()
        return out

    def _period_stats(self) -> dict:
        period = np.diff(self.pub_times)
        h = self.period_s
        dev = np.abs(period - h)
        missed = np.flatnonzero(period > 1.5 * h)
        late_t = np.array(self.late_times)
        wake = np.abs(np.diff(self.wake_times) - h)  # the pacing alone
        pub = 1e3 * np.array(self.publish_s)
        return {
            'nominal_ms': 1e3 * h, 'p50_ms': 1e3 * float(np.percentile(period, 50)),
            'jitter_p50_ms': 1e3 * float(np.percentile(dev, 50)),
            'jitter_p99_ms': 1e3 * float(np.percentile(dev, 99)),
            'jitter_max_ms': 1e3 * float(dev.max()),
            'late_ticks': self.late,
            'longest_late_run': self.max_late_run,  # what the watchdog compares
            'most_late_per_s': self.max_late_in_window,  # what rate supervision compares
            'missed_cycles': len(missed),
            # when (monotonic s), so that a missed cycle can be set against what else the
            # machine did then (bench/probe.py), and whether a tick in it found no state to
            # send (the moment was late: the arm's side of the loop), else the stick itself
            # ran late
            'missed_at': [{'start_s': self.pub_times[i], 'end_s': self.pub_times[i + 1],
                           'moment_late': bool(np.any((late_t > self.pub_times[i])
                                                      & (late_t < self.pub_times[i + 1])))}
                          for i in missed[:1000]],
            'timer_jitter_p99_ms': 1e3 * float(np.percentile(wake, 99)),
            'publish_call_ms': {'p50': float(np.percentile(pub, 50)),
                                'p99': float(np.percentile(pub, 99)),
                                'max': float(pub.max())},
            'tick_spin_us': 1e6 * self.spin_s,
        }


def main(args=None):
    sys.exit(run(StickServoNode, args))


if __name__ == '__main__':
    main()
