"""``display``: the subject's display and the experimenter's view, served as web pages.

One process serves the pages and their WebSockets (``nms_nodes.web.server``): the subject
display (``http://HOST:port/``, the experiment's view: the pilot display of SPEC A4, the
error bar of SPEC A5, the virtual limb of SPEC B4) and the experimenter's view
(``http://HOST:experimenter_port/experimenter``). A browser on any machine that reaches the
host draws them at its display's refresh rate.

Data in: the experiment's display topics, forwarded to the subject display as they arrive
(each with its stamp, ``nms_nodes.web.views.StampClock``); ``/nms/status`` and
``/nms/control`` for the experimenter's view; its plotted topics. Out: every frame the
subject display drew in a run (``/nms/display/frames``: presentation time, latency from the
stamp of each sample to the frame that shows it, dropped frames), recorded in the bag; the
experimenter's commands (``/nms/experimenter``: start, pause, resume, abort, for the
orchestrator); an e-stop goes to the stick servo by the path of ``nms estop``.

The node never holds the loop up: it consumes, it is not waited for (no topic of the
graph's loop is its), and a slow browser is skipped, not waited on.
"""

from __future__ import annotations

from collections import deque
import json
import os
import secrets
import threading
import time

from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, String

from nms_msgs_py import (CONTROL_TOPIC, DISPLAY_FRAMES, DISPLAY_FRAMES_TOPIC, EXPERIMENTER_TOPIC,
                         STATUS_TOPIC, VIEWER_QOS)
from nms_msgs_py.cdr import MultiArrayEncoder, records
from nms_nodes import node_params as NP
from nms_nodes.errors import RecordsError
from nms_nodes.nodes.core_node import for_me
from nms_nodes.nodes.process import EXPERIMENT_ENV, exit_deadline, run, TEARDOWN_S
from nms_nodes.nodes.qos import qos_profile
from nms_nodes.nodes.ros_params import declare_validated
from nms_nodes.nodes.state import HEARTBEAT_S, StatusReporter
from nms_nodes.web import STATIC
from nms_nodes.web.frames import to_records

__all__ = ['DisplayNode', 'main']

PUMP_S = 0.05       # frames to the bag, the experimenter's commands out
PLOT_S = 1.0 / 60.0  # the plots' records (they keep 30 points a second)


class DisplayNode(StatusReporter, Node):
    NODE = 'display'

    def __init__(self, *, context=None, parameter_overrides=None):
        super().__init__(self.NODE, context=context,
                         parameter_overrides=parameter_overrides or [])
        from nms_nodes.web.experimenter import ExperimenterChannel, ExperimenterModel
        from nms_nodes.web.server import WebServer
        from nms_nodes.web.views import DEFAULT_PLOTS, SampleMapper, SOURCES, StampClock, VIEWS
        v = self.values = declare_validated(self, self.NODE)
        exp = v['experiment']
        self.graph = NP.graph_of(v)
        self.mapper, self.clock = SampleMapper(exp), StampClock()
        self.view = VIEWS[exp]
        self._init_status()
        self.finished, self.exit_code = False, 0
        self.lock = threading.Lock()
        self.frames_in: deque = deque()       # page reports, from the server thread
        self.pending: list = []               # the experimenter's commands to carry out
        self.recording = False
        self.n_frames = 0
        self.epoch = 0.0
        self.sounds: list = []
        self.forwarded = 0.0  # arrival time of the last sample forwarded to the page
        self.forward_s = 1.0 / v['forward_hz']
        # the subject's cue between runs (sent on connect too); before the orchestrator's
        # first word: waiting
        self.session_cue = self._cue({'state': 'waiting'})
        self.period_source = None  # how the page found its frame period (its reports say)
        names = {tp.name for tp in self.graph.topics}
        plots = [tuple(s.split()) for s in v['plot_signals']] or [
            (tp, f) for tp, f, _ in DEFAULT_PLOTS[exp]]  # (a file's [] is not passed on)
        self.plots = [(tp, f) for tp, f in plots if tp in names]
        self.model = ExperimenterModel(
            exp, list(self.graph.node_names), [
                (tp, f, self._unit(tp, f)) for tp, f in self.plots],
            runs=1, person=bool(v['person']), wait_for_start=v['wait_for_start'])
        # the subject display
        self.web = WebServer(v['host'], v['port'], key='nodes.display.port')
        self.web.add_page('/', STATIC / 'display.html')
        self.web.add_static('/static', STATIC)
        self.web.add_channel('display', on_message=self._page_message,
                             on_connect=lambda cid: [self._hello(), self._run_state(),
                                                     self.session_cue])
        # the experimenter's view
        # its commands run the session: only for the address with the token
        self.xweb = WebServer(v['host'], v['experimenter_port'],
                              key='nodes.display.experimenter_port',
                              token=v['experimenter_token'] or secrets.token_urlsafe(16))
        self.xweb.add_page('/experimenter', STATIC / 'experimenter.html')
        self.xweb.add_page('/', STATIC / 'experimenter.html')
        self.xweb.add_static('/static', STATIC)
        # the page's commands, snapshots (4 Hz) and plots (20 Hz): the channel's own thread
        self.channel = ExperimenterChannel(self.xweb, self.model, clock=time.time,
                                           on_command=self._take_commands)
        self.web.start()
        self.xweb.start()
        self.channel.start()
        self.urls = {'display': self.web.url('/'),
                     'experimenter': self.xweb.url('/experimenter')}
        self.get_logger().info(f'subject display {self.web.url("/")}; experimenter\'s view '
                               f'{self.xweb.url("/experimenter")}')
        # topics
        self.encode = MultiArrayEncoder(DISPLAY_FRAMES.label, DISPLAY_FRAMES.size)
        self.frames_pub = self.create_publisher(Float64MultiArray, DISPLAY_FRAMES_TOPIC.name,
                                                qos_profile(DISPLAY_FRAMES_TOPIC.qos))
        self.cmd_pub = self.create_publisher(String, EXPERIMENTER_TOPIC.name,
                                             qos_profile(EXPERIMENTER_TOPIC.qos))
        self.sources = [tp for tp in self.graph.topics if tp.name in SOURCES[exp]]
        plotted = {tp for tp, _ in self.plots} | ({'/nms/limb/task'} & names)
        self.fox = None  # the optional live Foxglove bridge: every topic of the graph
        if v['foxglove_port']:
            from nms_nodes.web.foxglove import FoxgloveBridge
            self.fox = FoxgloveBridge(
                [(tp.name, tp.msg_type) for tp in self.graph.topics
                 if tp.name != DISPLAY_FRAMES_TOPIC.name]
                + [(STATUS_TOPIC.name, STATUS_TOPIC.msg_type)],
                host=v['host'], port=v['foxglove_port'])
            self.fox.start()
            self.urls['foxglove'] = self.fox.url
        # a viewer: best effort (VIEWER_QOS), so that a page or Foxglove client that stops
        # reading never makes the loop's writers repair what it missed
        self.subs = [self.create_subscription(
            Float64MultiArray, tp.name, self._data_cb(tp), qos_profile(VIEWER_QOS), raw=True)
            for tp in self.graph.topics if tp in self.sources or tp.name in plotted
            or (self.fox is not None and tp.name != DISPLAY_FRAMES_TOPIC.name)]
        self.create_subscription(String, STATUS_TOPIC.name, self._on_status,
                                 qos_profile(STATUS_TOPIC.qos))
        self.control_sub = self.create_subscription(String, CONTROL_TOPIC.name, self._control,
                                                    qos_profile(CONTROL_TOPIC.qos))
        # the e-stop on this node's own participant: no second one joins mid-session
        from nms_nodes.estop import EstopClient
        self.estop = EstopClient(int(os.environ.get('ROS_DOMAIN_ID', '0')),
                                 source="the experimenter's view", node=self)
        self.create_timer(HEARTBEAT_S, self._heartbeat)
        self.create_timer(PUMP_S, self._pump)
        self.status()

    def _unit(self, topic: str, field: str) -> str:
        """The contract's unit of a plotted field ('' if the layout has no such field)."""
        layout = self.graph.topic(topic).layout
        i = layout.index.get(field) if layout is not None else None
        return layout.fields[i].unit if i is not None else ''

    # ------------------------------------------------------------------ pages
    def _hello(self) -> dict:
        v = self.values
        return {'type': 'hello', 'view': self.view,
                'refresh_hz': v['refresh_hz'] or None,
                'config': {'max_roll_deg': v['max_roll_deg'],
                           'full_scale_nm': v['full_scale_Nm']}}

    def _cue(self, cmd: dict) -> dict:
        """What the subject reads between runs (the orchestrator's session state): waiting
        for the start, paused, a run done, the session ended or stopped. While a run goes
        the page shows the task alone."""
        state, run, runs = cmd.get('state'), cmd.get('run'), cmd.get('runs')
        text = {'waiting': 'Please wait: the experimenter will start the session',
                'paused': 'Paused: please wait',
                'between': (f'Run {run} of {runs} done. Please wait for the next run'
                            if run and runs and run < runs else 'Please wait'),
                'done': 'The session has ended. Thank you!',
                'aborted': 'The run was stopped. Please let go of the stick and wait'}.get(state)
        return {'type': 'session', 'state': state, 'run': run, 'runs': runs, 'text': text}

    def _run_state(self) -> dict:
        """The run's state, for a page that connects while it goes on."""
        with self.lock:
            going = self.recording
        return {'type': 'run', 'state': 'running' if going else 'idle',
                'run': self.run['run'] if self.run else None}

    def _page_message(self, cid: int, msg: dict):
        """Server thread: a page's frame reports and sounds."""
        kind = msg.get('type')
        if kind == 'frames' and isinstance(msg.get('frames'), list):
            with self.lock:
                if self.recording:
                    self.frames_in.extend(msg['frames'])
                    if isinstance(msg.get('period'), dict):
                        self.period_source = msg['period']
        elif kind == 'sound':
            with self.lock:
                self.sounds.append(msg)

    def _take_commands(self):
        """Server thread: the commands the experimenter's page sent and the model accepted.
        An e-stop is carried out at once, from this thread (the path of nms estop is
        thread-safe); the rest go to the orchestrator from the executor's thread."""
        for c in self.model.pop_commands():
            if c.get('cmd') == 'estop':
                self._carry_out(c)
            else:
                with self.lock:
                    self.pending.append(c)

    # ------------------------------------------------------------------ data
    def _data_cb(self, tp):
        layout, name = tp.layout, tp.name
        source = tp in self.sources
        fields = [(f, layout.index[f]) for t, f in self.plots if t == name
                  and f in layout.index]
        limb = name == '/nms/limb/task'
        plotted = [0.0]  # arrival of the last record given to the plots

        def cb(raw: bytes):
            arrival = time.time()
            # a flood of samples can hold the executor's timers back for seconds (as in a
            # core node): the display also reports from its data path, so supervision
            # sees it alive
            if time.monotonic() - self._last_status > HEARTBEAT_S:
                self._heartbeat()
            if self.fox is not None:
                self.fox.log(name, raw)
            # the plots keep 30 points a second: a record 1/60 s after the last is enough
            plot = bool(fields or limb) and arrival - plotted[0] >= PLOT_S
            if not (source or plot):
                return
            try:
                recs = records(raw, layout.label, layout.size)
            except Exception:
                return
            for rec in recs:
                if source:
                    data = self.mapper.sample(name, rec)
                    stamp = self.clock.stamp(float(rec[1]), arrival)
                    # at most forward_hz samples to the page (a newer one is due within a
                    # record's period); events (a sound, a result) always go
                    if data is not None and (arrival - self.forwarded >= self.forward_s
                                             or data.get('sounds') or data.get('new_best')):
                        self.forwarded = arrival
                        self.web.broadcast('display', {
                            'type': 'sample', 'tick': int(rec[0]), 'stamp': stamp,
                            'data': data})
                if plot:
                    plotted[0] = arrival
                    values = {f: float(rec[i]) for f, i in fields}
                    if limb:
                        L = layout.index
                        values.update({k: float(rec[L[k]]) for k in ('trial', 'block', 'kind',
                                                                       'phase')})
                    self.model.on_sample(name, float(rec[1]), values, arrival)
        return cb

    def _on_status(self, msg: String):
        if self.fox is not None:
            from rclpy.serialization import serialize_message
            self.fox.log(STATUS_TOPIC.name, serialize_message(msg))
        try:
            st = json.loads(msg.data)
        except ValueError:
            return
        if isinstance(st, dict):  # (its own too: the display's row in the view)
            self.model.on_status(st, time.time())
            self.estop.on_status(st)  # a stick's acknowledgement of an e-stop

    def _control(self, msg: String):
        try:
            cmd = json.loads(msg.data)
        except ValueError:
            return
        if not isinstance(cmd, dict) or not for_me(cmd, self.NODE):
            return
        op = cmd.get('cmd')
        if op == 'session':
            self.model.on_session(cmd, time.time())
            self.session_cue = self._cue(cmd)
            self.web.broadcast('display', self.session_cue)
        else:
            self.model.on_control(cmd, time.time())
        if op == 'prepare':
            self.run = cmd
            self.mapper.reset()
            self.clock.reset(cmd.get('clock') != 'lockstep')
            with self.lock:
                self.frames_in.clear()
                self.n_frames, self.recording = 0, False
            self.status('armed')
        elif op == 'go' and self.run and cmd.get('run') == self.run['run']:
            self.epoch = time.time()
            with self.lock:
                self.recording = True
            self.web.broadcast('display', {'type': 'run', 'state': 'running',
                                           'run': self.run['run']})
            self.status('running')
        elif op in ('flush', 'stop') and self.run and cmd.get('run') == self.run['run']:
            self._end_run()
        elif op == 'ping':
            self.answer_ping(cmd)
        elif op == 'shutdown':
            self.finished = True
            exit_deadline(self, TEARDOWN_S)

    def _end_run(self):
        """The run is over: the frames reported so far go to the bag, the count to the
        orchestrator (the recorder's plan for the topic)."""
        with self.lock:
            self.recording = False
        self._pump()
        self.web.broadcast('display', {'type': 'run', 'state': 'idle', 'run': self.run['run']})
        with self.lock:
            sounds, self.sounds = self.sounds, []
        with self.lock:
            period, self.period_source = self.period_source, None
        self.status('done', stats={'published': {DISPLAY_FRAMES_TOPIC.name: self.n_frames},
                                   'period': period,
                                   'clients': self.web.clients('display'),
                                   'skipped': dict(self.web.skipped), 'sounds': len(sounds)})
        self.run = None
        self.status('ready')

    def _pump(self):
        with self.lock:
            rows = list(self.frames_in)
            self.frames_in.clear()
            cmds, self.pending = self.pending, []
        if rows:
            t0 = (self.clock.epoch if self.clock.realtime and self.clock.epoch is not None
                  else self.epoch)
            try:
                recs = to_records(rows, self.n_frames, t0)
            except RecordsError as exc:  # not a page of ours: its report is not kept
                self.get_logger().warning(str(exc))
            else:
                self.frames_pub.publish(self.encode(recs if len(recs) > 1 else recs[0]))
                self.n_frames += len(recs)
        for c in cmds:
            self._carry_out(c)

    def _carry_out(self, cmd: dict):
        op = cmd.get('cmd')
        reason = cmd.get('reason') or "from the experimenter's view"
        if op == 'estop':
            res = self.estop.stop(reason)
            self.get_logger().warning(f'e-stop: {res.text()}')
            self.model.on_session({'message': res.text()}, time.time())
        self.cmd_pub.publish(String(data=json.dumps({
            'cmd': op, 'reason': reason, 'stamp_ns': time.time_ns(),
            'experiment': os.environ.get(EXPERIMENT_ENV)})))  # for our orchestrator only

    # ------------------------------------------------------------------ status
    def _heartbeat(self):
        if self.state == 'connecting' and self.control_sub.get_publisher_count() >= 1 \
                and self.status_pub.get_subscription_count() >= 1 \
                and self.frames_pub.get_subscription_count() >= 1:
            self.state = 'ready'
        self.status(urls=self.urls)

    def destroy_node(self):
        self.channel.stop()
        for w in (self.web, self.xweb, self.fox):
            if w is not None:
                w.stop()
        self.estop.close()
        super().destroy_node()


def main(args=None):
    import sys
    sys.exit(run(DisplayNode, args))


if __name__ == '__main__':
    main()
