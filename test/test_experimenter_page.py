"""The experimenter's page in a real (headless) browser: a WebServer with the page, the model
fed by a thread as the display node feeds it (statuses at 10 Hz for four nodes, samples at
500 Hz); the page shows the nodes, the progress and drawing strip charts, and its buttons
send the commands the model validates (pause, abort after its confirmation, e-stop in one
click or by Escape)."""

import threading
import time

from browser import browser, screenshot, wait_for  # noqa: F401 (browser: a fixture)
import pytest
from selenium.webdriver.common.by import By
from selenium.webdriver.common.keys import Keys

from nms_nodes.web import STATIC
from nms_nodes.web.experimenter import CHANNEL, ExperimenterChannel, ExperimenterModel
from nms_nodes.web.server import WebServer

pytestmark = pytest.mark.browser

TOKEN = 'experimenter-token-1'
NODES = ['stick_servo', 'arm_plant', 'nms_controller', 'pilot_display']
SIGNALS = [('/nms/stick/state', 'x_s', 'rad'), ('/nms/arm/state', 'm_s', 'Nm')]
N_TICKS = 100_000


class Feeder(threading.Thread):
    """The display node's part: statuses at 10 Hz (pilot_display in error), records of
    two topics at 500 Hz of run time in step with this clock."""

    def __init__(self, model):
        super().__init__(daemon=True)
        self.model = model
        self.done = threading.Event()

    def run(self):
        t0 = time.monotonic()
        k, next_status = 0, t0
        while not self.done.wait(0.01):
            now = time.monotonic()
            while k < (now - t0) * 500:  # the records due by now
                t = k / 500
                self.model.on_sample('/nms/stick/state', t, {'x_s': 0.2 * (t % 1.0)}, now)
                self.model.on_sample('/nms/arm/state', t, {'m_s': 3.0 - t}, now)
                k += 1
            if now >= next_status:
                for name in NODES:
                    st = {'node': name, 'state': 'running', 'run': 2, 'tick': k, 'pid': 1}
                    if name == 'pilot_display':
                        st.update(state='error', reason='pilot_display: model fault')
                    self.model.on_status(st, now)
                next_status += 0.1


def _popped(model, cmd, got, timeout=5.0):
    """Wait until ``cmd`` is among the model's popped commands (collected in ``got``)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        got += [c['cmd'] for c in model.pop_commands()]
        if cmd in got:
            return got
        time.sleep(0.02)  # polling interval
    pytest.fail(f'{cmd} never reached the model (got {got})')


@pytest.fixture
def served():
    model = ExperimenterModel('roll_tracking', NODES, SIGNALS, runs=3, person=True,
                              window_s=5.0, wait_for_start=True)
    model.on_control({'cmd': 'prepare', 'run': 2, 'n_ticks': N_TICKS, 'trial': None}, 0.0)
    model.on_session({'state': 'running', 'run': 2, 'runs': 3, 'message': 'run 2 going'},
                     time.monotonic())
    server = WebServer(token=TOKEN)  # as the display node serves it
    server.add_page('/experimenter', STATIC / 'experimenter.html')
    server.add_static('/static', STATIC)
    channel = ExperimenterChannel(server, model).start()
    server.start()
    feeder = Feeder(model)
    feeder.start()
    try:
        yield server, model
    finally:
        feeder.done.set()
        feeder.join(2.0)
        channel.stop()
        server.stop()


def _text(driver, css):
    return driver.find_element(By.CSS_SELECTOR, css).text


def test_experimenter_page(browser, served):  # noqa: F811 (the fixture)
    server, model = served
    d = browser
    d.get(server.url('/experimenter'))
    wait_for(d, 'window.nmsExperimenter && window.nmsExperimenter.snapshot !== null')

    # header, progress, nodes
    wait_for(d, "document.querySelectorAll('#nodes tbody[data-state=\"running\"]')"
             '.length === 3')
    assert _text(d, '#experiment') == 'roll_tracking'
    assert _text(d, '#subject') == 'person'
    assert _text(d, '#state') == 'running'
    assert _text(d, '#progress-label') == 'run 2 of 3'
    assert _text(d, '#condition') == 'run 2'
    # read in one script: the page updates the table at 4 Hz
    rows = d.execute_script(
        "return [...document.querySelectorAll('#nodes tbody')].map(b => ({node: "
        'b.dataset.node, state: b.dataset.state, healthy: b.dataset.healthy, '
        "green: !!b.querySelector('.dot.healthy'), reason: b.rows[1].hidden ? null : "
        'b.rows[1].textContent}))')
    assert [r['node'] for r in rows] == NODES
    by = {r['node']: r for r in rows}
    assert by['pilot_display'] == {'node': 'pilot_display', 'state': 'error', 'healthy': '0',
                                   'green': False, 'reason': 'pilot_display: model fault'}
    for name in NODES[:3]:
        assert by[name] == {'node': name, 'state': 'running', 'healthy': '1', 'green': True,
                            'reason': None}
    # the rate of ticks at 500 per second, measured from the 10 Hz statuses
    wait_for(d, "/^(4[5-9]\\d|5[0-4]\\d) Hz$/.test(document.querySelector("
             "'#nodes tbody[data-node=\"stick_servo\"] td:nth-child(4)').textContent)")
    # the progress bar: run 1 done, run 2 under way
    width = d.execute_script("return parseFloat(document.getElementById('bar-fill')"
                             '.style.width)')
    assert 33.3 <= width < 40.0

    # strip charts: one per signal, with units, drawing more points as they come
    legends = [e.text for e in d.find_elements(By.CSS_SELECTOR, '.chart .legend')]
    assert len(legends) == 2
    assert '/nms/stick/state x_s [rad]' in legends[0]
    assert '/nms/arm/state m_s [Nm]' in legends[1]
    n0 = wait_for(d, 'window.nmsExperimenter.pointsDrawn')
    n1 = wait_for(d, f'window.nmsExperimenter.pointsDrawn > {n0} + 60 && '
                  'window.nmsExperimenter.pointsDrawn', timeout=10)
    assert n1 > n0
    # decimated: over the page's life, at most ~30 points/s per signal arrived
    t_page = d.execute_script('return performance.now() / 1000')
    assert d.execute_script('return window.nmsExperimenter.pointsReceived') \
        <= 2 * 31 * t_page + 10

    # buttons follow the state
    enabled = d.execute_script(
        "return ['start','pause','resume','abort','estop'].map("
        "c => !document.getElementById('btn-' + c).disabled)")
    assert enabled == [False, True, False, True, True]

    got: list[str] = []
    d.find_element(By.ID, 'btn-pause').click()
    _popped(model, 'pause', got)
    wait_for(d, "window.nmsExperimenter.acks.some(a => a.cmd === 'pause' && a.ok)")
    assert 'holds before the next run' in _text(d, '#ack')

    # abort: the first click asks for confirmation, sends nothing
    abort = d.find_element(By.ID, 'btn-abort')
    abort.click()
    assert abort.text == 'confirm abort'
    assert 'abort' not in d.execute_script('return window.nmsExperimenter.sent')
    # e-stop by Escape, in one key press: it arrives, and no abort before it
    d.find_element(By.TAG_NAME, 'body').send_keys(Keys.ESCAPE)
    _popped(model, 'estop', got)
    assert got == ['pause', 'estop']
    abort.click()  # the confirmation
    _popped(model, 'abort', got)
    assert abort.text == 'Abort'
    # the e-stop button: one click, no confirmation
    d.find_element(By.ID, 'btn-estop').click()
    got = _popped(model, 'estop', [])
    assert got == ['estop']

    # the state changes: the buttons follow
    model.on_session({'state': 'paused', 'run': 2, 'runs': 3, 'message': 'paused'},
                     time.monotonic())
    wait_for(d, "!document.getElementById('btn-resume').disabled && "
             "document.getElementById('btn-pause').disabled")
    assert _text(d, '#state') == 'paused'
    screenshot(d, 'experimenter')

    # an unconfirmed abort falls back after 5 s
    abort.click()
    assert abort.text == 'confirm abort'
    wait_for(d, "document.getElementById('btn-abort').textContent === 'Abort'", timeout=7)
    assert model.pop_commands() == []
    # a command the model refuses (a click on a page a snapshot behind): its one-line
    # reason shows (enabled and clicked in one script: no snapshot comes in between)
    d.execute_script("const b = document.getElementById('btn-pause'); b.disabled = false; "
                     'b.click()')
    wait_for(d, "window.nmsExperimenter.acks.some(a => a.cmd === 'pause' && !a.ok)")
    assert _text(d, '#ack') == 'pause is not possible while paused (only while running)'
    assert model.pop_commands() == []


def test_disconnect_banner_and_reconnect(browser, served):  # noqa: F811 (the fixture)
    server, model = served
    d = browser
    d.get(server.url('/experimenter'))
    wait_for(d, 'window.nmsExperimenter && window.nmsExperimenter.connected')
    assert not d.find_element(By.ID, 'disconnected').is_displayed()
    port = server.port
    server.stop()
    wait_for(d, "!document.getElementById('disconnected').hidden")
    assert d.find_element(By.ID, 'disconnected').is_displayed()
    assert 'nms estop' in _text(d, '#disconnected')
    # the e-stop button still answers, saying that it could not send
    d.find_element(By.ID, 'btn-estop').click()
    assert 'NOT sent' in _text(d, '#ack')
    screenshot(d, 'experimenter-disconnected')
    # a server on the same port again: the page reconnects by itself
    again = WebServer(port=port, token=TOKEN)  # the cookie carries it
    again.add_page('/experimenter', STATIC / 'experimenter.html')
    again.add_static('/static', STATIC)
    channel = ExperimenterChannel(again, model).start()
    again.start()
    try:
        wait_for(d, "document.getElementById('disconnected').hidden && "
                 'window.nmsExperimenter.connected', timeout=5)
        assert again.clients(CHANNEL) == 1
    finally:
        channel.stop()
        again.stop()
