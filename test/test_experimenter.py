"""The experimenter's view model (nms_nodes.web.experimenter): node rates and health,
progress and condition of the three experiments, decimation of the plotted signals, the
buttons per session state and the validation of the page's commands."""

import time

import pytest

from nms_nodes.web.experimenter import (CHANNEL, COMMANDS, ExperimenterChannel,
                                        ExperimenterModel, PLOT_RATE_HZ)

NODES = ['stick_servo', 'arm_plant', 'nms_controller', 'pilot_display']
SIGNALS = [('/nms/stick/state', 'x_s', 'rad'), ('/nms/arm/state', 'm_s', 'Nm')]


def _model(**kw):
    return ExperimenterModel('roll_tracking', NODES, SIGNALS,
                             **{'runs': 3, 'person': True, 'wait_for_start': True, **kw})


def _row(snap, name):
    return next(n for n in snap['nodes'] if n['name'] == name)


def _feed(m, node, t0, t1, ticks_per_s, *, run=1, state='running', period=0.1):
    """Statuses every ``period`` from t0 to t1 of a node advancing ticks_per_s."""
    n = int(round((t1 - t0) / period))
    for i in range(n + 1):
        t = t0 + i * period
        m.on_status({'node': node, 'state': state, 'run': run,
                     'tick': int(round((t - t0) * ticks_per_s)), 'pid': 1}, t)


def test_rate_from_status_ticks():
    m = _model()
    _feed(m, 'stick_servo', 0.0, 3.0, 500.0)
    _feed(m, 'arm_plant', 0.0, 3.0, 37.0)
    snap = m.snapshot(3.0)
    assert _row(snap, 'stick_servo')['rate_hz'] == pytest.approx(500.0, rel=0.01)
    assert _row(snap, 'arm_plant')['rate_hz'] == pytest.approx(37.0, rel=0.02)
    assert _row(snap, 'stick_servo')['tick'] == 1500


def test_rate_unknown_without_ticks_and_restarts_with_a_new_run():
    m = _model()
    m.on_status({'node': 'stick_servo', 'state': 'ready', 'run': None, 'tick': None}, 0.0)
    m.on_status({'node': 'stick_servo', 'state': 'ready', 'run': None, 'tick': None}, 0.1)
    assert _row(m.snapshot(0.1), 'stick_servo')['rate_hz'] is None
    m.on_status({'node': 'stick_servo', 'state': 'running', 'run': 1, 'tick': 0}, 0.2)
    assert _row(m.snapshot(0.2), 'stick_servo')['rate_hz'] is None  # one status: unknown
    _feed(m, 'stick_servo', 0.2, 1.2, 500.0, run=1)
    # run 2 starts at tick 0: the rate is of run 2's ticks, not a negative jump
    _feed(m, 'stick_servo', 1.3, 2.3, 250.0, run=2)
    assert _row(m.snapshot(2.3), 'stick_servo')['rate_hz'] == pytest.approx(250.0, rel=0.01)
    # a node that stops reporting has no known rate after the window
    assert _row(m.snapshot(5.0), 'stick_servo')['rate_hz'] is None


def test_rate_over_the_last_two_seconds():
    m = _model()
    _feed(m, 'stick_servo', 0.0, 5.0, 500.0)
    # then slows down to 100 ticks/s for 2 s: the rate follows within the window
    k0 = 2500
    for i in range(1, 21):
        m.on_status({'node': 'stick_servo', 'state': 'running', 'run': 1,
                     'tick': k0 + 10 * i}, 5.0 + 0.1 * i)
    assert _row(m.snapshot(7.0), 'stick_servo')['rate_hz'] == pytest.approx(100.0, rel=0.01)


def test_age_and_health():
    m = _model()
    for name in NODES:
        m.on_status({'node': name, 'state': 'running', 'run': 1, 'tick': 10}, 0.0)
    m.on_status({'node': 'stick_servo', 'state': 'running', 'run': 1, 'tick': 20}, 1.4)
    m.on_status({'node': 'arm_plant', 'state': 'error', 'run': 1, 'tick': 20,
                 'reason': 'arm_plant: model fault\n at tick 20'}, 1.4)
    snap = m.snapshot(1.5)
    st, arm, ctl = (_row(snap, n) for n in ('stick_servo', 'arm_plant', 'nms_controller'))
    assert st['healthy'] and st['age_s'] == pytest.approx(0.1)
    assert not arm['healthy'] and arm['state'] == 'error'
    assert arm['reason'] == 'arm_plant: model fault at tick 20'  # one line
    assert not ctl['healthy'] and ctl['age_s'] == pytest.approx(1.5)  # silent > 1 s
    assert _row(m.snapshot(0.9), 'nms_controller')['healthy']  # 0.9 s: still healthy
    # leaving the error clears the reason
    m.on_status({'node': 'arm_plant', 'state': 'ready', 'run': None, 'tick': None}, 1.6)
    arm = _row(m.snapshot(1.6), 'arm_plant')
    assert arm['healthy'] and arm['reason'] is None


def test_unseen_and_unlisted_nodes():
    m = _model()
    row = _row(m.snapshot(0.0), 'pilot_display')
    assert row['state'] is None and row['age_s'] is None and not row['healthy']
    m.on_status({'node': 'recorder', 'state': 'recording', 'run': 1, 'tick': None}, 0.0)
    snap = m.snapshot(0.1)
    assert [n['name'] for n in snap['nodes']] == NODES + ['recorder']
    assert _row(snap, 'recorder')['healthy']


def test_roll_tracking_progress():
    m = _model(runs=4)
    snap = m.snapshot(0.0)
    assert snap['progress'] == {'label': 'not started, 4 runs', 'fraction': 0.0}
    m.on_session({'state': 'running', 'run': 2, 'runs': 4, 'message': 'run 2'}, 0.0)
    m.on_control({'cmd': 'prepare', 'run': 2, 'n_ticks': 1000, 'trial': None}, 0.0)
    for name in NODES:
        m.on_status({'node': name, 'state': 'running', 'run': 2, 'tick': 500}, 0.1)
    m.on_status({'node': 'pilot_display', 'state': 'running', 'run': 2, 'tick': 480}, 0.1)
    snap = m.snapshot(0.2)
    assert snap['progress']['label'] == 'run 2 of 4'
    # run 1 done, run 2 at its slowest node's tick 480 of 1000
    assert snap['progress']['fraction'] == pytest.approx((1 + 0.48) / 4)
    assert snap['condition'] == 'run 2'
    assert snap['message'] == 'run 2' and snap['run'] == 2 and snap['runs'] == 4
    m.on_session({'state': 'done', 'run': 4, 'runs': 4, 'message': 'finished'}, 1.0)
    assert m.snapshot(1.0)['progress'] == {'label': 'run 4 of 4, done', 'fraction': 1.0}


@pytest.mark.parametrize('trial, condition', [
    ({'kind': 'test', 'index': 11, 'offset_force': 3.0, 'signal': 1, 'repetition': 1,
      'lever': 0.35}, 'test 12: +3.0 N, signal +1, rep 2'),
    ({'kind': 'test', 'index': 0, 'offset_force': -6.0, 'signal': -1, 'repetition': 4,
      'lever': 0.35}, 'test 1: -6.0 N, signal -1, rep 5'),
    ({'kind': 'calibration', 'index': 2, 'offset_force': -4.0 / 0.35, 'signal': 0,
      'repetition': 0, 'lever': 0.35}, 'calibration hold 3: -4.0 Nm'),
])
def test_hardware_progress_and_condition(trial, condition):
    m = ExperimenterModel('hardware_perturbation', NODES, SIGNALS, runs=130, person=False,
                          wait_for_start=False)
    m.on_control({'cmd': 'prepare', 'run': 15, 'n_ticks': 2000, 'trial': trial}, 0.0)
    m.on_control({'cmd': 'go', 'run': 15}, 0.0)
    snap = m.snapshot(0.0)
    assert snap['condition'] == condition
    assert snap['progress'] == {'label': 'run 15 of 130', 'fraction': pytest.approx(14 / 130)}
    assert snap['state'] == 'running'  # from the control, before any session state


def test_limb_progress_from_task_records():
    m = ExperimenterModel('virtual_limb', ['virtual_limb_task'], [], runs=1, person=True,
                          wait_for_start=True, trials=276)
    m.on_sample('/nms/limb/task', 1.0, {'trial': -1, 'block': 0, 'kind': -1, 'phase': 8},
                1.0)
    snap = m.snapshot(1.0)
    assert snap['progress'] == {'label': 'calibration', 'fraction': 0.0}
    assert snap['condition'] == 'calibration' and snap['phase'] == 'mvc'
    m.on_sample('/nms/limb/task', 90.0, {'trial': 11, 'block': 1, 'kind': 0, 'phase': 2},
                90.0)
    snap = m.snapshot(90.0)
    assert snap['progress']['label'] == 'trial 12 of 276, block 1, standard'
    assert snap['progress']['fraction'] == pytest.approx(11 / 276)
    assert snap['phase'] == 'moving'
    m.on_sample('/nms/limb/task', 900.0, {'trial': 140, 'block': 2, 'kind': 3, 'phase': 1},
                900.0)
    assert m.snapshot(900.0)['condition'] == 'block 2, switch'
    m.on_sample('/nms/limb/task', 2000.0, {'trial': 275, 'block': 3, 'kind': 0, 'phase': 9},
                2000.0)
    assert m.snapshot(2000.0)['progress'] == {'label': 'end of session', 'fraction': 1.0}


def test_limb_trials_unknown_then_from_the_session():
    m = ExperimenterModel('virtual_limb', ['virtual_limb_task'], [], runs=1, person=True,
                          wait_for_start=True)
    m.on_sample('/nms/limb/task', 90.0, {'trial': 3, 'block': 1, 'kind': 2, 'phase': 1}, 0.0)
    assert m.snapshot(0.0)['progress'] == {'label': 'trial 4, block 1, far', 'fraction': None}
    m.on_session({'state': 'running', 'run': 1, 'runs': 1, 'trials': 40}, 0.0)
    assert m.snapshot(0.0)['progress'] == {'label': 'trial 4 of 40, block 1, far',
                                           'fraction': pytest.approx(3 / 40)}


def test_decimation_500_hz_in():
    m = _model()
    n_in, dur = 0, 4.0
    batches = []
    for k in range(int(500 * dur)):  # 500 Hz on two topics, batches taken at 20 Hz
        t = k / 500
        m.on_sample('/nms/stick/state', t, {'x_s': 0.1 * t, 'tick': k}, t)
        m.on_sample('/nms/arm/state', t, {'m_s': -t}, t)
        n_in += 1
        if k % 25 == 24:
            b = m.plot_batch()
            if b is not None:
                batches.append(b)
    xs = [p for b in batches for p in b['series'].get('/nms/stick/state x_s', [])]
    ms = [p for b in batches for p in b['series'].get('/nms/arm/state m_s', [])]
    for pts in (xs, ms):
        assert 0.9 * PLOT_RATE_HZ * dur <= len(pts) <= PLOT_RATE_HZ * dur + 2
        ts = [p[0] for p in pts]
        assert ts == sorted(ts)  # in order, across batches
    assert xs[10][1] == pytest.approx(0.1 * xs[10][0])  # the sample's own value
    assert m.plot_batch() is None  # nothing new


def test_decimation_keeps_a_new_runs_first_sample_and_nan_as_null():
    m = _model()
    m.on_sample('/nms/stick/state', 5.0, {'x_s': 1.0}, 10.0)
    m.on_sample('/nms/stick/state', 0.0, {'x_s': float('nan')}, 10.001)  # run time back
    m.on_sample('/nms/stick/state', 0.002, {'x_s': 2.0}, 10.002)       # decimated
    m.on_sample('/nms/other', 0.0, {'x_s': 3.0}, 10.003)               # not plotted
    b = m.plot_batch()
    assert b == {'type': 'plot', 'series': {'/nms/stick/state x_s': [[5.0, 1.0], [0.0, None]]}}


def test_unsent_points_are_bounded_by_the_window():
    m = _model(window_s=2.0)
    for k in range(3000):
        m.on_sample('/nms/stick/state', k / 100, {'x_s': 0.0}, k / 10)  # 10 points/s kept
    pts = m.plot_batch()['series']['/nms/stick/state x_s']
    assert len(pts) == int(2.0 * PLOT_RATE_HZ) + 1 and pts[-1][0] == pytest.approx(29.99)


BUTTONS = {  # state -> enabled commands, in a person's session that waits for its start
    'waiting': {'start', 'abort', 'estop'},
    'running': {'pause', 'abort', 'estop'},
    'paused': {'resume', 'abort', 'estop'},
    'between': {'abort', 'estop'},
    'done': {'estop'},
    'aborted': {'estop'},
}


@pytest.mark.parametrize('state', list(BUTTONS))
def test_buttons_per_state(state):
    m = _model()
    m.on_session({'state': state, 'run': 1, 'runs': 3, 'message': ''}, 0.0)
    buttons = m.snapshot(0.0)['buttons']
    assert set(buttons) == set(COMMANDS)
    assert {c for c, on in buttons.items() if on} == BUTTONS[state]
    for cmd in COMMANDS:  # the validation agrees with the buttons
        assert m.command({'type': 'command', 'cmd': cmd}, 0.0)['ok'] == buttons[cmd]


def test_start_only_when_the_session_waits_for_it():
    m = _model(wait_for_start=False, person=False)
    assert not m.snapshot(0.0)['buttons']['start']
    ack = m.command({'type': 'command', 'cmd': 'start'}, 0.0)
    assert not ack['ok'] and 'does not wait' in ack['message']
    assert m.snapshot(0.0)['person'] is False


def test_command_validation_and_queue():
    m = _model()
    ack = m.command({'type': 'command', 'cmd': 'pause', 'reason': 'x'}, 1.0)
    assert ack == {'type': 'ack', 'cmd': 'pause', 'ok': False,
                   'message': 'pause is not possible while waiting (only while running)'}
    ack = m.command({'type': 'command', 'cmd': 'reboot'}, 1.0)
    assert not ack['ok'] and ack['cmd'] == 'reboot' and '\n' not in ack['message']
    assert 'unknown command' in ack['message'] and 'estop' in ack['message']
    assert not m.command({'cmd': 'estop'}, 1.0)['ok']  # not a command message
    assert not m.command(['estop'], 1.0)['ok']  # type: ignore[arg-type]
    assert m.pop_commands() == []
    assert m.command({'type': 'command', 'cmd': 'start',
                      'reason': "from the experimenter's view"}, 2.0)['ok']
    ack = m.command({'type': 'command', 'cmd': 'start'}, 2.1)  # a double click
    assert not ack['ok'] and 'already requested' in ack['message']
    m.on_session({'state': 'running', 'run': 1, 'runs': 3}, 2.2)
    assert m.command({'type': 'command', 'cmd': 'estop', 'reason': 'hand\nslipped'}, 3.0)['ok']
    assert m.command({'type': 'command', 'cmd': 'estop'}, 3.1)['ok']  # e-stop: every time
    assert m.command({'type': 'command', 'cmd': 'pause'}, 3.2)['ok']
    got = m.pop_commands()
    assert [(c['cmd'], c['reason'], c['at'], c['state']) for c in got] == [
        ('start', "from the experimenter's view", 2.0, 'waiting'),
        ('estop', 'hand slipped', 3.0, 'running'),
        ('estop', "from the experimenter's view", 3.1, 'running'),
        ('pause', "from the experimenter's view", 3.2, 'running')]
    assert m.pop_commands() == []


def test_estop_always_even_when_done():
    m = _model()
    m.on_session({'state': 'done', 'run': 3, 'runs': 3}, 0.0)
    assert m.command({'type': 'command', 'cmd': 'estop'}, 0.0)['ok']
    assert not m.command({'type': 'command', 'cmd': 'abort'}, 0.0)['ok']
    assert [c['cmd'] for c in m.pop_commands()] == ['estop']


def test_bad_arguments():
    with pytest.raises(ValueError, match='runs'):
        ExperimenterModel('x', [], [], runs=0, person=True, wait_for_start=True)
    with pytest.raises(ValueError, match='twice'):
        ExperimenterModel('x', [], SIGNALS + SIGNALS[:1], runs=1, person=True,
                          wait_for_start=True)


class _Server:
    """The part of WebServer the channel uses, recording what it is given."""

    def __init__(self):
        self.sent, self.broadcasts, self.cb, self.n_clients = [], [], {}, 1

    def add_channel(self, name, on_message=None, on_connect=None):
        self.cb[name] = (on_message, on_connect)

    def send(self, channel, client_id, msg):
        self.sent.append((channel, client_id, msg))

    def broadcast(self, channel, msg):
        self.broadcasts.append((channel, msg))

    def clients(self, channel):
        return self.n_clients


def test_channel_acks_commands_and_wakes_the_node():
    server, woken = _Server(), []
    m = _model()
    ExperimenterChannel(server, m, on_command=lambda: woken.append(1), clock=lambda: 5.0)
    on_message, on_connect = server.cb[CHANNEL]
    first = on_connect(7)
    assert len(first) == 1 and first[0]['type'] == 'snapshot' and first[0]['state'] == 'waiting'
    on_message(7, {'type': 'command', 'cmd': 'pause'})  # refused: no wake-up
    assert woken == [] and server.sent[0][:2] == (CHANNEL, 7)
    assert server.sent[0][2]['type'] == 'ack' and not server.sent[0][2]['ok']
    on_message(7, {'type': 'command', 'cmd': 'estop', 'reason': 'r'})
    assert woken == [1]
    ack, snap = server.sent[2][2], server.sent[3][2]
    assert ack == {'type': 'ack', 'cmd': 'estop', 'ok': True,
                   'message': 'e-stop sent: the stick goes to its safe state'}
    assert snap['type'] == 'snapshot'
    assert [(c['cmd'], c['at']) for c in m.pop_commands()] == [('estop', 5.0)]


def test_channel_pump_sends_plots_and_snapshots():
    server = _Server()
    m = _model()
    ch = ExperimenterChannel(server, m).start()
    try:
        for k in range(20):
            m.on_sample('/nms/stick/state', k * 0.002, {'x_s': 1.0}, k * 0.1)
        end = time.monotonic() + 5.0
        while time.monotonic() < end and not (
                any(msg['type'] == 'plot' for _, msg in server.broadcasts)
                and sum(msg['type'] == 'snapshot' for _, msg in server.broadcasts) >= 2):
            time.sleep(0.01)  # polling interval
    finally:
        ch.stop()
    plots = [msg for _, msg in server.broadcasts if msg['type'] == 'plot']
    assert sum(len(p['series']['/nms/stick/state x_s']) for p in plots) == 20
    assert sum(msg['type'] == 'snapshot' for _, msg in server.broadcasts) >= 2
