"""A person in the loop, end to end: each experiment started by its one command with a
person's devices (a virtual joystick through SDL, a real LSL outlet for the EMG), the subject
display and the experimenter's view open in a real browser (headless Chromium), frame timing
recorded in the bag and reported in the manifest, the experimenter's start, abort and e-stop
carried out by the orchestrator and the stick servo."""

import json
import math
from pathlib import Path
import re
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from browser import browser, CHROME_ARGS, chromium_paths, screenshot, wait_for  # noqa: F401 (a fixture)
from nms_msgs_py import LIMB_PHASES, LIMB_TASK_STATE, PERSON_INPUT, STICK_STATE
from nms_nodes import bag as B
from nms_nodes import config as C
from nms_nodes.graph.person import coupling_moment
from nms_nodes.joystick import AxisMap, send_virtual, unplug_virtual

from lsl_amplifier import Amplifier
from reruns import PERSON
from test_estop import safe_tail

pytestmark = PERSON

EXP = C.config_dir() / 'experiments'
PUSH = 0.6    # the virtual person's deflection, alternately + and -
SWAP_S = 0.4  # how long each


def _free_port(kind=socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


class Session:
    """``nms experiment`` in a process of its own; its output lines, as they come."""

    def __init__(self, config: Path, out: Path, sets: list[str]):
        args = [sys.executable, '-m', 'nms_nodes.cli', 'experiment', str(config), '--out',
                str(out)]
        for s in sets:
            args += ['--set', s]
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, env={**__import__('os').environ,
                                                     'PYTHONUNBUFFERED': '1'})
        self.lines: list[str] = []
        self.err: list[str] = []
        self.cond = threading.Condition()
        for stream, into in ((self.proc.stdout, self.lines), (self.proc.stderr, self.err)):
            threading.Thread(target=self._read, args=(stream, into), daemon=True).start()

    def _read(self, stream, into):
        for line in stream:
            with self.cond:
                into.append(line.rstrip('\n'))
                self.cond.notify_all()

    def wait_line(self, pattern: str, timeout: float) -> re.Match:
        end = time.monotonic() + timeout
        with self.cond:
            while True:
                for line in self.lines:
                    m = re.search(pattern, line)
                    if m:
                        return m
                left = end - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    pytest.fail(f'no line matching {pattern!r} within {timeout} s; output: '
                                f'{self.lines[-5:]}, errors: {self.err[-5:]}', pytrace=False)
                self.cond.wait(min(left, 0.2))

    def urls(self) -> tuple[str, str]:
        m = self.wait_line(r"subject display: (\S+)\s+experimenter's view: (\S+)", 60)
        return m.group(1), m.group(2)

    def wait(self, timeout: float) -> int:
        return self.proc.wait(timeout)

    def tail(self, n: int = 6) -> str:
        """The last ``n`` lines of its errors (the reason a session failed is the last)."""
        return '\n'.join(self.err[-n:])

    def close(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()


class VirtualPerson:
    """Moves a virtual joystick: +PUSH and -PUSH in turn, SWAP_S each, 100 datagrams/s."""

    def __init__(self, port: int):
        self.port, self.stop = port, threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        t0 = time.monotonic()
        while not self.stop.is_set():
            sign = 1 if int((time.monotonic() - t0) / SWAP_S) % 2 == 0 else -1
            try:
                send_virtual(self.port, [sign * PUSH])
            except OSError:
                pass
            self.stop.wait(0.01)

    def close(self):
        self.stop.set()
        self.thread.join(2)


@pytest.fixture
def screens(browser, browser2):  # noqa: F811
    """The subject's display and the experimenter's view, each in a browser of its own
    (blank after the test: a page left drawing would load the next test's machine)."""
    yield browser, browser2
    for d in (browser, browser2):
        d.get('about:blank')


@pytest.fixture(scope='module')
def browser2():
    """A second headless Chromium: the experimenter's view beside the subject's display (a
    background tab would not be drawn at the display's rate)."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    chrome, driver_path = chromium_paths()
    opts = webdriver.ChromeOptions()
    opts.binary_location = chrome
    for arg in CHROME_ARGS:
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(executable_path=driver_path), options=opts)
    try:
        yield driver
    finally:
        driver.quit()


def _person_sets(domain_id, port, extra=()):
    # the shipped guards: watchdog 8 cycles, rate guard 25 %, sample age 0.25 s (the person's
    # device is read in the stick's own process: no DDS round trip between them)
    return [f'domain_id={domain_id}', 'nodes.joystick.device=virtual',
            f'nodes.joystick.virtual_port={port}', 'nodes.display.port=0',
            'nodes.display.experimenter_port=0', *extra]


def _long_roll_session(out: Path, domain_id: int, runs: int):
    """A person's roll-tracking session of ``runs`` one-minute runs that starts at once,
    and the virtual person moving its joystick."""
    port = _free_port()
    person = VirtualPerson(port)
    s = Session(EXP / 'roll_tracking_person.yaml', out, _person_sets(
        domain_id, port, [f'runs={runs}', 'run_in_s=1', 'measure_s=60',
                          'nodes.display.wait_for_start=false']))
    return s, person


def _recording(out: Path, run: str, nbytes: int, timeout: float, s: 'Session'):
    """Wait until ``run``'s bag holds ``nbytes`` (the run is under way)."""
    end = time.monotonic() + timeout
    while sum(f.stat().st_size for f in (out / run).glob('*.mcap')) < nbytes:
        assert s.proc.poll() is None, s.err
        if time.monotonic() > end:
            pytest.fail(f'{run}: not {nbytes} bytes recorded in {timeout} s', pytrace=False)
        time.sleep(0.05)


def _click(driver, cmd: str):
    wait_for(driver, f"!document.getElementById('btn-{cmd}').disabled", 20)
    driver.find_element('id', f'btn-{cmd}').click()


def test_a_missing_joystick_is_one_line_and_exit_2_before_anything_starts(tmp_path):
    out = tmp_path / 'run'
    res = subprocess.run([sys.executable, '-m', 'nms_nodes.cli', 'experiment',
                          str(EXP / 'roll_tracking_person.yaml'), '--out', str(out), '--set',
                          'nodes.joystick.device=no such stick'],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "joystick device 'no such stick'" in lines[0], res.stderr
    assert not list((out / 'logs').glob('*.log'))  # no node was started


def test_a_taken_display_port_is_one_line_and_exit_2_before_anything_starts(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken:
        taken.bind(('127.0.0.1', 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        out = tmp_path / 'run'
        res = subprocess.run([sys.executable, '-m', 'nms_nodes.cli', 'experiment',
                              str(EXP / 'roll_tracking_person.yaml'), '--out', str(out),
                              '--set', 'nodes.joystick.device=virtual', '--set',
                              f'nodes.display.port={port}'],
                             capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and f'nodes.display.port={port}: cannot serve' in lines[0], lines
    assert not list((out / 'logs').glob('*.log'))  # no node was started


def test_each_experiment_has_a_person_file_that_validates():
    """One command each: the person files load as they are shipped (devices aside)."""
    roles = {}
    for name, exp in (('roll_tracking_person', 'roll_tracking'),
                      ('hardware_perturbation_person', 'hardware_perturbation'),
                      ('virtual_limb_person', 'virtual_limb')):
        e = C.load_experiment(EXP / f'{name}.yaml', ['domain_id=0'])
        assert e.values['experiment'] == exp and e.values['person']
        assert e.values['clock'] == 'realtime' and e.graph.display
        roles[exp] = set(e.node_names)
    assert roles['roll_tracking'] == {'stick_servo', 'joystick', 'pilot_display', 'display',
                                      'recorder'}
    assert roles['hardware_perturbation'] == {'stick_servo', 'joystick', 'emg_acquisition',
                                              'display', 'recorder'}
    assert roles['virtual_limb'] == {'virtual_limb_task', 'emg_acquisition', 'display',
                                     'recorder'}


def test_a_plotted_signal_must_be_a_field_of_the_graph():
    with pytest.raises(C.ConfigError, match="--set: nodes.display.plot_signals: '/nms/arm/state "
                       "q_m' is not 'topic field'"):
        C.load_experiment(EXP / 'roll_tracking_person.yaml',
                          ['nodes.display.plot_signals=["/nms/arm/state q_m"]'])
    e = C.load_experiment(EXP / 'roll_tracking_person.yaml',
                          ['nodes.display.plot_signals=["/nms/person/input raw"]'])
    assert C.node_parameters(e)['display']['plot_signals'] == ['/nms/person/input raw']


def test_person_needs_the_wall_clock():
    with pytest.raises(C.ConfigError, match='person=true with clock=.lockstep.'):
        C.load_experiment(EXP / 'roll_tracking_person.yaml', ['clock=lockstep'])


@pytest.mark.ros
@pytest.mark.browser
@pytest.mark.slow
def test_a_virtual_joystick_drives_a_roll_tracking_run_with_the_display_open(
        tmp_path, domain_id, screens):
    disp, xview = screens
    port = _free_port()
    out = tmp_path / 'rt'
    person = VirtualPerson(port)
    s = Session(EXP / 'roll_tracking_person.yaml', out, _person_sets(
        domain_id, port, ['runs=1', 'run_in_s=1', 'measure_s=6']))
    try:
        display, view = s.urls()
        disp.get(display)
        xview.get(view)
        wait_for(disp, "window.nmsDisplay.view === 'pilot'", 20)
        # the session waits for the experimenter's start
        s.wait_line(r"waiting for the experimenter's start", 30)
        wait_for(xview, "document.getElementById('state').textContent.includes('wait')", 20)
        screenshot(xview, 'experimenter_view_waiting')
        _click(xview, 'start')
        wait_for(disp, 'window.nmsDisplay.running && window.nmsDisplay.runFrames > 30', 30)
        drawn = set(disp.execute_script('return window.nmsDisplay.elements'))
        assert {'sky', 'ground', 'horizon', 'roll_scale', 'aircraft', 'error_text'} <= drawn
        tick0 = disp.execute_script('return window.nmsDisplay.lastTick')
        wait_for(disp, f'window.nmsDisplay.lastTick > {tick0 + 100}', 5)  # it follows the run
        screenshot(disp, 'pilot_display')
        wait_for(xview, "document.getElementById('progress-label').textContent"
                 ".includes('run 1')", 10)
        screenshot(xview, 'experimenter_view_running')
        assert s.wait(60) == 0, s.tail()
    finally:
        person.close()
        s.close()
    recs = B.read_records(out / 'run01')
    dev, arm = recs['/nms/person/input'], recs['/nms/arm/state']
    n = len(recs['/nms/display/state']) - 1
    assert len(dev) == len(arm) == n == 3500
    # the SDL read path: what the person sent, int16-quantised, through the axis map
    q = round(PUSH * 32767) / 32767
    raw = dev[:, 2]
    assert set(np.round(raw, 9)) <= {0.0, round(q, 9), round(-q, 9)}
    assert (raw > 0).sum() > 500 and (raw < 0).sum() > 500
    amap = AxisMap(axis=0, gain=5.0, dead_band=0.05)
    assert np.allclose(arm[:, 5], [amap.value(r) for r in raw])
    assert np.array_equal(arm[:, 5], dev[:, 4])
    # the simulated stick answers the person's moment: it moves with the push
    xs = recs['/nms/stick/state'][1:n + 1, 2]
    assert np.corrcoef(np.diff(xs), arm[:-1, 5])[0, 1] > 0.1
    # every frame the display drew in the run is in the bag, and reported in the manifest
    frames = recs['/nms/display/frames']
    m = json.loads((out / 'run01' / 'manifest.json').read_text())
    assert m['display']['frames'] == len(frames) > 0.5 * 30 * 7
    assert np.array_equal(frames[:, 0], np.arange(len(frames)))
    assert 0.004 < m['display']['refresh_hz'] ** -1 < 0.05
    assert m['display']['samples'] > 0 and m['display']['latency_ms']['p50'] > 0
    # each tick's sample age is in the bag; the run's oldest in the joystick's report
    age = dev[:, PERSON_INPUT.index['age_s']]
    assert np.all((age >= 0.0) & (age < 1.0))
    assert m['nodes']['joystick']['stats']['device']['oldest_sample_s'] == age.max()
    assert m['topics']['/nms/display/frames']['lost'] == 0


@pytest.mark.ros
@pytest.mark.browser
@pytest.mark.slow
def test_abort_from_the_experimenters_view_ends_the_run_by_the_safe_path(
        tmp_path, domain_id, screens):
    disp, xview = screens
    out = tmp_path / 'abort'
    s, person = _long_roll_session(out, domain_id, runs=2)
    try:
        display, view = s.urls()
        disp.get(display)
        xview.get(view)
        wait_for(disp, 'window.nmsDisplay.running && window.nmsDisplay.runFrames > 30', 40)
        _click(xview, 'abort')
        # abort asks for a confirmation on the page: the run is still going
        time.sleep(0.5)
        assert s.proc.poll() is None
        xview.find_element('id', 'btn-abort').click()
        rc = s.wait(30)
    finally:
        person.close()
        s.close()
    assert rc == 1
    assert "aborted from the experimenter's view" in '\n'.join(s.err), s.err
    m = json.loads((out / 'run01' / 'manifest.json').read_text())
    assert "aborted from the experimenter's view" in m['aborted']
    assert m['safe_state']['at_rest'] is True
    assert not (out / 'run02').exists()
    assert m['display']['frames'] > 0


@pytest.mark.ros
@pytest.mark.slow
def test_a_joystick_unplugged_in_a_run_ends_it_with_the_stick_braked_to_rest(tmp_path,
                                                                            domain_id):
    """The cable pulled (the virtual device detached, found gone by SDL at the next read):
    the run ends with one line naming the device, the stick brakes to rest on the wire, no
    further run starts."""
    out = tmp_path / 'unplug'
    s, person = _long_roll_session(out, domain_id, runs=2)
    try:
        _recording(out, 'run01', 300_000, 60, s)
        unplug_virtual(person.port)
        rc = s.wait(30)
    finally:
        person.close()
        s.close()
    assert rc == 1 and len(s.err) == 1, s.err
    assert 'joystick' in s.err[0] and 'disconnected' in s.err[0], s.err
    bag = out / 'run01'
    m = B.manifest(bag)
    assert 'disconnected' in m['aborted'] and m['safe_state']['at_rest']
    safe_tail(bag, 'realtime', paced=False)  # braked to rest on the wire, in the bag
    assert not (out / 'run02').exists()


@pytest.mark.ros
@pytest.mark.slow
def test_a_joystick_in_position_mode_drags_the_simulated_stick_to_it(tmp_path, domain_id):
    """Position mode through the graph: each tick's moment is the coupling's, from the
    device's commanded position and the stick state it answers, and the stick follows."""
    port = _free_port()
    out = tmp_path / 'pos'
    person = VirtualPerson(port)
    gain = 0.2  # rad at full deflection
    s = Session(EXP / 'roll_tracking_person.yaml', out, _person_sets(
        domain_id, port, ['runs=1', 'run_in_s=1', 'measure_s=4',
                          'nodes.display.wait_for_start=false',
                          'nodes.joystick.input_mode=position', f'nodes.joystick.gain={gain}']))
    try:
        assert s.wait(90) == 0, s.tail()
    finally:
        person.close()
        s.close()
    recs = B.read_records(out / 'run01')
    dev, stick = recs['/nms/person/input'], recs['/nms/stick/state']
    P, S = PERSON_INPUT.index, STICK_STATE.index
    n = len(dev)
    assert n == 2500 and np.array_equal(dev[:, 0], np.arange(n))
    amap = AxisMap(axis=0, gain=gain, dead_band=0.05)
    assert np.allclose(dev[:, P['value']], [amap.value(r) for r in dev[:, P['raw']]])
    assert np.array_equal(dev[:, P['x_dev']], dev[:, P['value']])
    # the moment of tick k: the coupling (60 Nm/rad, 3 Nm s/rad) to stick state k
    x_s, xd_s = stick[:n, S['x_s']], stick[:n, S['xd_s']]
    assert np.allclose(dev[:, P['m_s']], coupling_moment(dev[:, P['x_dev']], x_s, xd_s,
                                                         60.0, 3.0))
    assert np.array_equal(recs['/nms/arm/state'][:, 5], dev[:, P['m_s']])
    # the stick follows the commanded position (the person moves it in steps of +-PUSH):
    # in the middle of each step it is on the command's side, short of it by what its own
    # spring takes of the coupling's moment (about 60 % of the command here)
    # Steps are the person's SWAP_S of wall time; a stall of the graph's pace-maker shortens
    # one in ticks (a CI run's 340 ms stall left a step of 35 ticks, too short to cross in),
    # so the steps judged are those of at least 3/4 of SWAP_S.
    x_dev = dev[:, P['x_dev']]
    steps = np.flatnonzero(np.diff(x_dev) != 0) + 1
    whole = np.diff(steps) >= 0.75 * SWAP_S * 500
    assert whole.sum() >= 8, np.diff(steps)
    mid = ((steps[:-1] + steps[1:]) // 2)[whole]
    ratio = x_s[mid] / x_dev[mid]
    assert (0.3 < ratio).all() and (ratio < 1.0).all(), ratio
    assert np.corrcoef(x_s, x_dev)[0, 1] > 0.5


@pytest.mark.ros
@pytest.mark.slow
def test_a_person_s_stick_at_2_khz_records_every_tick_in_blocks_of_four(tmp_path, domain_id):
    """Control loading at 2 kHz (DUECA's and Frasca's rates), the shipped guards: the
    joystick is read in the stick's own tick every 0.5 ms, every tick of every topic is in
    the bag, in order, and each topic goes out in blocks of 4 records (500 messages a
    second, ``Experiment.PERSON_MESSAGES_HZ``) while the loop releases each state on its
    own tick; the safe tail's samples one by one."""
    from mcap.reader import make_reader
    port = _free_port()
    out = tmp_path / 'khz'
    person = VirtualPerson(port)
    s = Session(EXP / 'roll_tracking_person.yaml', out, _person_sets(
        domain_id, port, ['runs=1', 'run_in_s=1', 'measure_s=3', 'rate_hz=2000',
                          'nodes.display.wait_for_start=false']))
    try:
        assert s.wait(90) == 0, s.tail()
    finally:
        person.close()
        s.close()
    bag = out / 'run01'
    m = B.manifest(bag)
    n = m['n_ticks']
    assert n == 8000 and m['rate_hz'] == 2000.0 and m['records_lost'] == 0
    recs = B.read_records(bag)
    for topic in ('/nms/arm/state', '/nms/person/input'):
        assert np.array_equal(recs[topic][:, 0], np.arange(n)), topic
    stick = recs['/nms/stick/state']
    assert np.array_equal(stick[:, 0], np.arange(len(stick))) and len(stick) > n
    messages = {}
    for f in bag.glob('*.mcap'):
        with open(f, 'rb') as fh:
            for _, channel, _ in make_reader(fh).iter_messages():
                messages[channel.topic] = messages.get(channel.topic, 0) + 1
    assert messages['/nms/arm/state'] == messages['/nms/person/input'] == n // 4, messages
    assert messages['/nms/stick/state'] == n // 4 + len(stick) - n, messages  # + the tail
    lt = m['loop_timing']
    assert lt['nominal_ms'] == pytest.approx(0.5) and lt['late_ticks'] == 0, lt
    assert lt['p50_ms'] == pytest.approx(0.5, abs=0.02), lt
    assert m['nodes']['joystick']['stats']['scheduling'] == 'in the stick_servo process'


@pytest.mark.ros
@pytest.mark.browser
@pytest.mark.slow
def test_pause_from_the_experimenters_view_holds_the_session_until_resume(
        tmp_path, domain_id, screens):
    """Pause in run 1 of 2: run 1 ends, the session holds before run 2 (the view says so)
    until resume; then run 2 runs and the session completes."""
    _, xview = screens
    port = _free_port()
    out = tmp_path / 'pause'
    person = VirtualPerson(port)
    s = Session(EXP / 'roll_tracking_person.yaml', out, _person_sets(
        domain_id, port, ['runs=2', 'run_in_s=1', 'measure_s=3',
                          'nodes.display.wait_for_start=false']))
    try:
        _, view = s.urls()
        xview.get(view)
        wait_for(xview, "document.getElementById('state').textContent.includes('running')",
                 40)
        _click(xview, 'pause')
        s.wait_line(r"waiting for the experimenter's resume \(run 2/2\)", 30)
        assert (out / 'run01' / 'manifest.json').exists()
        wait_for(xview, "document.getElementById('state').textContent.includes('paused')", 10)
        time.sleep(2.0)  # held: run 2 does not start
        assert s.proc.poll() is None and not (out / 'run02').exists()
        _click(xview, 'resume')
        assert s.wait(60) == 0, s.tail()
    finally:
        person.close()
        s.close()
    assert B.manifest(out / 'run01').get('aborted') is None
    assert len(B.read_records(out / 'run02')['/nms/person/input']) == 2000


@pytest.mark.ros
@pytest.mark.browser
@pytest.mark.slow
def test_estop_from_the_experimenters_view_brakes_the_stick(tmp_path, domain_id, screens):
    disp, xview = screens
    out = tmp_path / 'estop'
    s, person = _long_roll_session(out, domain_id, runs=1)
    try:
        display, view = s.urls()
        xview.get(view)
        wait_for(xview, "document.getElementById('state').textContent.includes('running')",
                 40)
        time.sleep(1.0)  # a second into the run
        t_click = time.time_ns()
        xview.find_element('id', 'btn-estop').click()
        rc = s.wait(30)
    finally:
        person.close()
        s.close()
    assert rc == 1
    m = json.loads((out / 'run01' / 'manifest.json').read_text())
    est = m['estop']
    assert est and est['source'] == "the experimenter's view", (m['aborted'], m['safe_state'])
    assert est['request_stamp_ns'] >= t_click
    assert m['safe_state']['at_rest'] is True
    assert math.isfinite(est['react_ms'])
    # the stick's safe samples are on the wire: it braked to rest in its safe state
    stick = B.read_records(out / 'run01')['/nms/stick/state']
    status = stick[:, STICK_STATE.index['status']].astype(int)
    assert status[-1] & 32 and abs(stick[-1, STICK_STATE.index['xd_s']]) < 1e-2


@pytest.mark.ros
@pytest.mark.browser
@pytest.mark.slow
def test_a_stick_perturbation_session_with_a_person_by_its_one_command(tmp_path, domain_id,
                                                                       screens):
    """SPEC A5 with a person: the joystick gives the moment on the stick, the EMG comes from
    an LSL amplifier, the subject watches the error bar and the force gauge."""
    disp, xview = screens
    port = _free_port()
    out = tmp_path / 'hw'
    amp = Amplifier(8, 1000.0)
    person = VirtualPerson(port)
    s = Session(EXP / 'hardware_perturbation_person.yaml', out, _person_sets(
        domain_id, port, ['repetitions=1', 'signals=[1]', 'offsets_n=[4.5]',
                          'calibration_moments_nm=[4.0]', 'calibration_hold_s=2.0',
                          'nodes.display.wait_for_start=false',
                          f'nodes.emg_acquisition.lsl_name={amp.name}',
                          'nodes.emg_acquisition.lsl_cardiac_channel=7']))
    try:
        display, view = s.urls()
        disp.get(display)
        xview.get(view)
        wait_for(disp, "window.nmsDisplay.view === 'error_bar'", 20)
        s.wait_line(r'run 1/2', 40)
        wait_for(disp, 'window.nmsDisplay.running && window.nmsDisplay.runFrames > 30', 30)
        wait_for(disp, 'window.nmsDisplay.drawn && window.nmsDisplay.drawn.phase', 10)
        drawn = set(disp.execute_script('return window.nmsDisplay.elements'))
        assert {'bar', 'zero_line', 'gauge', 'target_marker', 'needle', 'phase'} <= drawn
        screenshot(disp, 'error_bar_display')
        screenshot(xview, 'experimenter_view_hardware')
        assert s.wait(120) == 0, s.tail()
    finally:
        person.close()
        s.close()
        amp.close()
    runs = sorted(out.glob('run*'))
    assert [r.name for r in runs] == ['run01', 'run02']
    for bag in runs:
        m = json.loads((bag / 'manifest.json').read_text())
        recs = B.read_records(bag)
        assert set(recs) == {'/nms/stick/state', '/nms/arm/state', '/nms/perturbation/state',
                             '/nms/emg/raw', '/nms/emg/envelope', '/nms/person/input',
                             '/nms/display/frames'}
        n = m['n_ticks']
        assert len(recs['/nms/arm/state']) == len(recs['/nms/person/input']) == n
        assert len(recs['/nms/emg/raw']) == n * 2  # 1000 Hz raw at 500 Hz ticks
        assert m['nodes']['emg_acquisition']['stats']['source']['kind'] == 'lsl'
        assert m['display']['frames'] > 0 and m['records_lost'] == 0
        # nothing waits on the EMG node tick by tick: it runs at normal priority, the loop
        # SCHED_FIFO where the host allows it; the joystick is read in the stick's process
        sched = {n: m['nodes'][n]['stats']['scheduling']
                 for n in ('stick_servo', 'joystick', 'emg_acquisition')}
        assert sched['emg_acquisition'] == 'SCHED_OTHER nice 0', sched
        assert sched['stick_servo'].startswith(('SCHED_FIFO', 'not permitted')), sched
        assert sched['joystick'] == 'in the stick_servo process', sched
        assert m['nodes']['joystick']['pid'] == m['nodes']['stick_servo']['pid']
        # the loop closes in the stick's process: its data go out from its publish thread
        pt = m['nodes']['stick_servo']['stats']['publish_thread']
        assert pt['sent'] >= 2 * n and pt['errors'] == 0, pt
    m = json.loads((runs[1] / 'manifest.json').read_text())
    assert m['trial']['kind'] == 'test'
    assert m['person']['not_started'] == ['arm_plant', 'nms_controller']
    # the analysis reads a person's bags as a model subject's, labels them as the person's
    # and shows no truth beside them (one calibration hold here: too few for the EMG's
    # weights, so the test is skipped for that reason)
    res = subprocess.run([sys.executable, '-m', 'nms_nodes.cli', 'identify', 'hardware',
                          str(out), '--out', str(tmp_path / 'hw.json')],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    result = json.loads((tmp_path / 'hw.json').read_text())
    assert list(result['subjects']) == ['person']
    (rec,) = result['recordings']
    assert rec['subject'] == 'person' and rec.get('subject_file_values') is None, rec
    assert rec['status'] == 'skipped' and 'EMG calibration failed: 1 contractions' in \
        rec['reason'], rec


@pytest.mark.ros
@pytest.mark.browser
@pytest.mark.slow
def test_a_virtual_limb_session_with_a_person_by_its_one_command(tmp_path, domain_id,
                                                                 screens):
    """SPEC B4 with a person: their EMG from an LSL amplifier drives the limb they see."""
    disp, xview = screens
    out = tmp_path / 'vl'
    amp = Amplifier(1, 1500.0)
    s = Session(EXP / 'virtual_limb_person.yaml', out, [
        f'domain_id={domain_id}', 'nodes.display.port=0', 'nodes.display.experimenter_port=0',
        'nodes.display.wait_for_start=false', f'nodes.emg_acquisition.lsl_name={amp.name}',
        'trials=2', 'calib_settle_s=0.3', 'calib_rest_s=0.5', 'calib_gap_s=0.3',
        'calib_mvc_s=0.5', 'calib_mvc_rest_s=0.3', 'leave_timeout_s=2.0',
        'stop_timeout_s=2.0', 'nodes.virtual_limb_task.max_voided=20'])
    try:
        display, view = s.urls()
        disp.get(display)
        xview.get(view)
        wait_for(disp, "window.nmsDisplay.view === 'limb'", 20)
        # the calibration first (rest, MVCs), then the trials: the limb and its target
        wait_for(xview, "document.getElementById('progress-label').textContent"
                 ".includes('trial 1')", 60)
        wait_for(disp, 'window.nmsDisplay.running && window.nmsDisplay.runFrames > 30 && '
                 'Math.abs(window.nmsDisplay.drawn.target || 0) > 0.5', 20)
        drawn = set(disp.execute_script('return window.nmsDisplay.elements'))
        assert {'reference_line', 'start_circle', 'limb'} <= drawn, drawn
        assert drawn & {'target_circle', 'target_circle_green'}, drawn
        screenshot(disp, 'limb_display')
        screenshot(xview, 'experimenter_view_limb')
        # a pause holds the next trial at the start until the experimenter resumes
        _click(xview, 'pause')
        wait_for(xview, "document.getElementById('state').textContent.includes('paused')", 10)
        # the pause itself on screen (not the message of a voided trial: 'trial repeated')
        wait_for(disp, "window.nmsDisplay.drawn.phase === 'pause' && "
                 "window.nmsDisplay.elements.includes('message')", 20)
        t_paused = time.monotonic()
        while time.monotonic() - t_paused < 1.5:
            time.sleep(0.1)  # the pause's length, on the wall clock (not a wait for an effect)
        _click(xview, 'resume')
        assert s.wait(120) == 0, s.tail()
    finally:
        s.close()
        amp.close()
    m = json.loads((out / 'run01' / 'manifest.json').read_text())
    recs = B.read_records(out / 'run01')
    assert '/nms/limb/subject' not in recs and '/nms/display/frames' in recs
    assert m['display']['frames'] == len(recs['/nms/display/frames']) > 30
    assert m['nodes']['emg_acquisition']['stats']['source']['kind'] == 'lsl'
    task = recs['/nms/limb/task']
    L = LIMB_TASK_STATE.index
    # (the calibration has pauses of its own: trial -1)
    paused = task[(task[:, L['phase']] == LIMB_PHASES.index('pause')) & (task[:, L['trial']] >= 0)]
    assert len(paused) > 75  # more than 1 s at 75 Hz, at the start of a trial
    assert (paused[:, L['hold']] == 1).all() and (paused[:, L['theta']] == 0).all()
    # both trials ran (a voided one is repeated: the amplifier's bursts are not aimed, and
    # in CI a session voided 5 in 7 trials; max_voided 4 then ended it before trial 1 ran)
    done = task[(task[:, L['result']] == 1) & (task[:, L['voided']] == 0)]
    assert sorted(done[:, L['trial']]) == [0, 1]


@pytest.mark.ros
def test_a_model_subjects_run_can_be_watched_live_in_foxglove(tmp_path, domain_id):
    """display: true with a model subject (lock-step) and the Foxglove bridge on: a
    foxglove.sdk.v1 client gets the stick's records live, as CDR of the contract's layout."""
    import asyncio
    import struct
    import aiohttp
    from nms_msgs_py.cdr import records
    fox = _free_port(socket.SOCK_STREAM)
    s = Session(EXP / 'roll_tracking.yaml', tmp_path / 'fox', [
        f'domain_id={domain_id}', 'runs=1', 'run_in_s=1', 'measure_s=30', 'display=true',
        'nodes.display.port=0', 'nodes.display.experimenter_port=0',
        f'nodes.display.foxglove_port={fox}'])
    got: list = []

    async def watch():
        async with aiohttp.ClientSession() as sess:
            async with sess.ws_connect(f'ws://127.0.0.1:{fox}/',
                                       protocols=('foxglove.sdk.v1',)) as ws:
                chans = {}
                while '/nms/stick/state' not in chans:
                    msg = await ws.receive_json(timeout=10)
                    chans.update({c['topic']: c for c in msg.get('channels', [])})
                await ws.send_str(json.dumps({'op': 'subscribe', 'subscriptions': [
                    {'id': 1, 'channelId': chans['/nms/stick/state']['id']}]}))
                while len(got) < 200:
                    msg = await ws.receive(timeout=20)
                    if msg.type == aiohttp.WSMsgType.BINARY:
                        got.append(bytes(msg.data[struct.calcsize('<BIQ'):]))
    try:
        m = s.wait_line(r'foxglove: (ws://\S+)', 60)
        assert m.group(1) == f'ws://127.0.0.1:{fox}'
        asyncio.run(watch())
        assert s.wait(120) == 0, s.tail()
    finally:
        s.close()
    recs = np.concatenate([records(raw, 'nms/stick_state/1', STICK_STATE.size) for raw in got])
    # in order, none twice, each message a whole block; the bridge reads the graph as a
    # viewer (best-effort, keep-last: docs/safety.md), so a lock-step run faster than it
    # reads (9x real time since the loop closes in one process) may lose some, by design
    assert len(recs) >= 200 and np.all(np.diff(recs[:, 0]) >= 1)
    for raw in got:
        block = records(raw, 'nms/stick_state/1', STICK_STATE.size)
        assert np.all(np.diff(block[:, 0]) == 1)
    man = json.loads((tmp_path / 'fox' / 'run01' / 'manifest.json').read_text())
    assert man['display']['frames'] == 0  # nobody looked at the subject display
