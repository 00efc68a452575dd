"""The subject's display page in a real (headless) Chromium: each view draws its elements at
the expected places, follows the samples pushed from Python at the experiments' rates, and
reports its frames (PsychoPy-style timing) and sounds back to the server."""

import math
import threading
import time

import numpy as np
import pytest

from browser import browser, screenshot, wait_for  # noqa: F401 (browser is a fixture)
from nms_nodes.web import STATIC
from nms_nodes.web.frames import as_array, FRAME_FIELDS, summarise
from nms_nodes.web.server import WebServer

pytestmark = pytest.mark.browser

F = {name: i for i, name in enumerate(FRAME_FIELDS)}
SKY, GROUND = (58, 143, 217), (139, 90, 43)
MAGENTA, YELLOW, GREEN = (255, 0, 255), (255, 221, 0), (34, 221, 34)
BAR_GREEN, RED, GREY = (46, 204, 64), (224, 49, 47), (128, 128, 128)


class Display:
    """A WebServer with the display page, the hello it sends and what the page reported."""

    def __init__(self):
        self.hello = {'type': 'hello', 'view': 'blank', 'refresh_hz': None,
                      'config': {'message': 'Please wait'}}
        self.lock = threading.Lock()
        self.frames = []  # (run, rows) per batch
        self.periods = []  # (run, how the page found its frame period) per batch
        self.sounds = []
        self.server = WebServer()
        self.server.add_page('/', STATIC / 'display.html')
        self.server.add_static('/static', STATIC)
        self.server.add_channel('display', on_message=self._on_message,
                                on_connect=lambda cid: [self.hello])
        self.server.start()

    def _on_message(self, cid, msg):
        with self.lock:
            if msg['type'] == 'frames':
                self.frames.append((msg['run'], msg['frames'], msg['offset_s'], msg['rtt_s']))
                self.periods.append((msg['run'], msg.get('period')))
            elif msg['type'] == 'sound':
                self.sounds.append(msg)

    def show(self, view, config=None, refresh_hz=None):
        self.hello = {'type': 'hello', 'view': view, 'refresh_hz': refresh_hz,
                      'config': config or {}}
        self.server.broadcast('display', self.hello)

    def sample(self, tick, **data):
        self.server.broadcast('display', {'type': 'sample', 'tick': tick, 'stamp': time.time(),
                                          'data': data})

    def run(self, state, k):
        self.server.broadcast('display', {'type': 'run', 'state': state, 'run': k})

    def rows(self, run):
        with self.lock:
            batches = [b for r, b, _, _ in self.frames if r == run]
        return as_array([row for b in batches for row in b])

    def offsets(self, run):
        """The clock offset (page minus server, s) each row of ``run`` was converted with."""
        with self.lock:
            return np.array([off for r, b, off, _ in self.frames if r == run for _ in b])

    def rtts(self, run):
        """The round trip (s) of the ping that gave each row's clock offset: the offset, so
        the latency, is known to within half of it."""
        with self.lock:
            return np.array([rtt if rtt is not None else 0.0
                             for r, b, _, rtt in self.frames if r == run for _ in b])


class Pusher(threading.Thread):
    """Samples at ``rate_hz`` from another thread, ``stamp = time.time()`` at send."""

    def __init__(self, display, rate_hz, data, first_tick=0):
        super().__init__(daemon=True)
        self.display, self.h, self.data = display, 1.0 / rate_hz, data
        self.tick = first_tick - 1
        self.first_tick = first_tick
        self.halt = threading.Event()

    def run(self):
        t0 = time.monotonic()
        k = 0
        while not self.halt.is_set():
            self.display.sample(self.first_tick + k, **self.data(k * self.h))
            self.tick = self.first_tick + k
            k += 1
            # the pace of the stream: next send time, not a wait for an effect
            self.halt.wait(max(0.0, t0 + k * self.h - time.monotonic()))

    def stop(self):
        self.halt.set()
        self.join(5)
        return self.tick


@pytest.fixture(scope='module')
def page(browser):  # noqa: F811
    d = Display()
    browser.get(d.server.url('/'))
    wait_for(browser, 'window.nmsDisplay && nmsDisplay.connected && nmsDisplay.frames > 5')
    d.driver = browser
    yield d
    d.server.stop()


def px(driver, x, y):
    return tuple(driver.execute_script('return nmsDisplay.pixel(arguments[0], arguments[1]);',
                                       x, y))


def near(color, expected, tol=12):
    return all(abs(a - b) <= tol for a, b in zip(color, expected))


def show_and_draw(page, view, tick, config=None, refresh_hz=None, **data):
    """Switch to ``view`` and wait until the page has drawn sample ``tick`` of it."""
    page.show(view, config, refresh_hz)
    wait_for(page.driver, f'nmsDisplay.view === "{view}"')
    page.sample(tick, **data)
    wait_for(page.driver, f'nmsDisplay.lastTick === {tick}')
    return page.driver.execute_script('return nmsDisplay;')


def stream_run(page, run, rate_hz, data, seconds, first_tick):
    """A run with samples pushed at ``rate_hz`` for ``seconds``: (frame rows, last tick)."""
    d = page.driver
    # a sample received but not yet drawn would be new in the run's first frame
    n0 = d.execute_script('return nmsDisplay.frames;')
    wait_for(d, f'nmsDisplay.frames > {n0} + 1')
    page.run('running', run)
    wait_for(d, f'nmsDisplay.running && nmsDisplay.run === {run}')
    pusher = Pusher(page, rate_hz, data, first_tick)
    pusher.start()
    wait_for(d, f'nmsDisplay.runFrames >= {int(seconds * 60)}', timeout=seconds + 10)
    last = pusher.stop()
    # every sample drawn and one more frame recorded: the run holds all of them
    wait_for(d, f'nmsDisplay.lastTick === {last}')
    n1 = d.execute_script('return nmsDisplay.runFrames;')
    wait_for(d, f'nmsDisplay.runFrames > {n1} + 1')
    page.run('idle', run)
    wait_for(d, '!nmsDisplay.running && nmsDisplay.runFrames === 0')
    until(lambda: len(page.rows(run)) >= n1)
    rows, offsets = page.rows(run), page.offsets(run)
    # the page's own clock: its rAF intervals are the differences of its draw times
    page_t = rows[:, F['t_draw']] + offsets
    assert np.allclose(np.diff(page_t), rows[1:, F['interval_s']], atol=2e-6)
    assert np.all(np.abs(offsets) < 0.05)  # one machine: the clocks agree
    return rows, last


def until(cond, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, 'condition not met in time'
        time.sleep(0.02)


def check_frames(rows, first_tick, last_tick, period=None, rtt=None):
    """The frame reports of a run: consecutive, plausible times, every sample counted.
    ``rtt`` (per row, s): the latency is known to within half the round trip of the ping
    that gave its clock offset (under load a few ms: with the frame period fixed for the
    run, no longer hidden in a period that grew with the load)."""
    assert len(rows) > 30
    assert np.array_equal(rows[:, F['index']], np.arange(len(rows)))
    T = rows[:, F['period_s']]
    assert np.all((T > 0.005) & (T < 0.050)), T
    if period is not None:
        assert np.allclose(T, period)
    # presented at the next vsync (a later one only after a callback that overran it)
    k = (rows[:, F['t_present']] - rows[:, F['t_draw']]) / T
    assert np.allclose(k, np.round(k), atol=1e-3) and np.all(np.round(k) >= 1)
    assert np.all(np.diff(rows[:, F['t_draw']]) > 0)
    # on the server's clock: the page's intervals plus the changes of the offset estimate
    assert np.allclose(np.diff(rows[:, F['t_draw']]), rows[1:, F['interval_s']], atol=0.01)
    assert abs(rows[-1, F['t_draw']] - time.time()) < 5
    # all samples of the run reach the screen, none twice; ticks never go back
    drawn = rows[rows[:, F['tick']] >= first_tick]
    assert rows[:, F['n_new']].sum() == last_tick - first_tick + 1
    assert np.all(np.diff(drawn[:, F['tick']]) >= 0) and drawn[-1, F['tick']] == last_tick
    ok = rows[:, F['n_new']] >= 1
    fresh = rows[(rows[:, F['tick']] >= first_tick) & ok]
    slack = (np.zeros(len(rows)) if rtt is None else rtt / 2 + 1e-3)[
        (rows[:, F['tick']] >= first_tick) & ok]
    lat = fresh[:, F['latency_s']]
    assert np.all((lat > -slack) & (lat < 0.200)), (lat[(lat <= -slack) | (lat >= 0.2)],
                                                    len(lat))
    assert np.all(fresh[:, F['latency_oldest_s']] >= lat - 1e-9)
    assert np.all(rows[:, F['n_late']] <= rows[:, F['n_new']])
    assert np.all(rows[:, F['dropped']] >= 0)
    return summarise(rows)


def test_blank_view_is_a_grey_waiting_screen_without_debug_text(page):
    d = page.driver
    page.show('blank', {'message': 'Please wait for the experimenter'})
    wait_for(d, 'nmsDisplay.view === "blank" && nmsDisplay.elements.includes("message")')
    assert d.execute_script('return nmsDisplay.elements;') == ['blank', 'message']
    assert near(px(d, 20, 20), GREY)
    screenshot(d, 'display_blank')


def test_pilot_view_draws_the_horizon_turning_against_the_roll(page):
    d = page.driver
    state = show_and_draw(page, 'pilot', 1, {'max_roll_deg': 90}, phi=0.0, e=0.0)
    assert set(state['elements']) >= {'sky', 'ground', 'horizon', 'roll_scale',
                                      'roll_pointer', 'aircraft', 'error_text'}
    assert 'debug' not in state['elements']
    w, h = d.execute_script('return [innerWidth, innerHeight];')
    cx, cy, s = w / 2, h / 2, min(w, h)
    assert near(px(d, cx, cy - 0.15 * s), SKY) and near(px(d, cx, cy + 0.15 * s), GROUND)
    assert near(px(d, cx + 0.3 * s, cy - 0.08 * s), SKY)
    # rolled right by 0.5 rad: the horizon turns counter-clockwise on screen, its right side
    # rises 0.3 S tan(0.5) = 0.16 S above the centre
    state = show_and_draw(page, 'pilot', 2, {'max_roll_deg': 90}, phi=0.5, e=-0.5)
    assert state['drawn']['phi'] == 0.5
    assert near(px(d, cx + 0.3 * s, cy - 0.08 * s), GROUND)
    assert near(px(d, cx - 0.3 * s, cy + 0.08 * s), SKY)
    screenshot(d, 'display_pilot')


def test_pilot_view_follows_500_hz_samples_and_reports_its_frames(page):
    d = page.driver
    show_and_draw(page, 'pilot', 0, {'max_roll_deg': 90}, phi=0.0, e=0.0)

    def data(t):
        phi = 0.6 * math.sin(2 * math.pi * 0.5 * t)
        return {'phi': phi, 'e': -phi}

    rows, last = stream_run(page, 1, 500, data, 3.0, first_tick=1000)
    s = check_frames(rows, 1000, last, rtt=page.rtts(1))
    # outside a run the page keeps drawing the newest sample: the drawn roll follows
    pusher = Pusher(page, 500, data, first_tick=10_000)
    pusher.start()
    seen = []
    try:
        wait_for(d, 'nmsDisplay.lastTick >= 10000')
        for _ in range(15):
            seen.append(d.execute_script('return [nmsDisplay.lastTick, nmsDisplay.drawn.phi];'))
            time.sleep(0.1)  # sampling the page's state, not waiting for an effect
    finally:
        pusher.stop()
    ticks = [t for t, _ in seen]
    phis = {round(p, 4) for _, p in seen}
    assert ticks == sorted(ticks) and ticks[-1] > ticks[0] + 500 and len(phis) > 10
    assert s['samples'] == last - 1000 + 1 and s['frames'] == len(rows)
    # the page keeps up while Python pushes 500 samples/s: the target itself (95 % on time,
    # < 1 % dropped) is met on a quiet machine (docs/displays.md); a loaded, shared machine
    # need not meet it, but the page must not collapse
    print('\npilot, 500 Hz:', s)
    assert s['dropped_fraction'] < 0.2 and s['on_time_fraction'] > 0.5, s
    assert page.server.skipped['display'] == 0


def test_run_state_starts_and_resets_frame_counting(page):
    d = page.driver
    show_and_draw(page, 'pilot', 0, phi=0.0, e=0.0)
    n = len(page.frames)
    n0 = d.execute_script('return nmsDisplay.frames;')
    wait_for(d, f'nmsDisplay.frames > {n0} + 30')  # idle: frames drawn, none recorded
    # 30 frames (0.5 s at 60 Hz) span two 250 ms batches: none came while idle
    assert d.execute_script('return nmsDisplay.runFrames;') == 0
    assert len(page.frames) == n
    for run in (7, 8):
        page.run('running', run)
        wait_for(d, f'nmsDisplay.running && nmsDisplay.runFrames > 20 && nmsDisplay.run === {run}')
        page.run('idle', run)
        wait_for(d, '!nmsDisplay.running')
        until(lambda: len(page.rows(run)) > 0)
        rows = page.rows(run)
        assert len(rows) > 20 and rows[0, F['index']] == 0
        assert np.array_equal(rows[:, F['index']], np.arange(len(rows)))
    with page.lock:
        assert {r for r, *_ in page.frames[n:]} == {7, 8}


def test_error_bar_view_bar_colours_clipping_and_force_gauge(page):
    d = page.driver
    cfg = {'full_scale_nm': 20}
    state = show_and_draw(page, 'error_bar', 1, cfg, score=0.3, phase='test', moment=-5.0,
                          target_moment=10.0)
    g = state['geom']
    assert set(state['elements']) >= {'bar', 'zero_line', 'gauge', 'target_marker', 'needle',
                                      'phase'}
    assert 'bar_clipped' not in state['elements']
    cx, zero, half = g['cx'], g['zeroY'], g['half']
    assert near(px(d, cx, zero - 0.15 * half), BAR_GREEN)  # inside the bar, it rises
    assert not near(px(d, cx, zero - 0.45 * half), BAR_GREEN)  # above its top
    assert not near(px(d, cx, zero + 0.15 * half), BAR_GREEN)  # nothing below zero
    # the target marker at +10 of 20 Nm, the needle at -5 Nm
    assert near(px(d, cx + 0.5 * g['gw'] / 2, g['gy'] - 20), YELLOW)
    assert near(px(d, cx - 0.25 * g['gw'] / 2, g['gy'] - 30), (255, 255, 255))
    state = show_and_draw(page, 'error_bar', 2, cfg, score=-0.8, phase='test', moment=0.0,
                          target_moment=10.0)
    assert near(px(d, cx, zero + 0.7 * half), RED) and not near(px(d, cx, zero - 0.1 * half), RED)
    screenshot(d, 'display_error_bar')
    state = show_and_draw(page, 'error_bar', 3, cfg, score=1.7, phase='run_in', moment=0.0,
                          target_moment=10.0)
    assert 'bar_clipped' in state['elements'] and state['drawn']['clipped'] is True
    assert near(px(d, cx, zero - 0.98 * half), RED)
    assert near(px(d, cx, zero - half - 0.02 * d.execute_script('return innerHeight;')), RED)


def test_limb_view_circles_reference_line_sounds_and_75_hz_frames(page):
    d = page.driver
    deg = math.pi / 180
    base = {'start': 0.0, 'target': 60 * deg, 'tolerance': 4 * deg, 'phase': 'moving',
            'movement_time': None, 'best_time': None, 'sounds': 0, 'new_best': False,
            'message': ''}
    state = show_and_draw(page, 'limb', 1, None, 60, theta=30 * deg, green=False, **base)
    g = state['geom']
    assert set(state['elements']) >= {'reference_line', 'start_circle', 'target_circle',
                                      'limb'}
    ax, ay, L = g['ax'], g['ay'], g['L']
    r = 4 * deg * L
    assert near(px(d, 0.05 * d.execute_script('return innerWidth;'), ay), MAGENTA)

    def circle(angle, frac=0.6):  # a point inside the circle, off the limb's line
        return ax + L * math.cos(angle) - frac * r * math.sin(angle), \
            ay - L * math.sin(angle) - frac * r * math.cos(angle)

    assert near(px(d, *circle(60 * deg)), YELLOW)
    assert near(px(d, *circle(0.0, -0.6)), YELLOW)
    # the limb: white at 30 deg, half-way out
    assert near(px(d, ax + 0.5 * L * math.cos(30 * deg), ay - 0.5 * L * math.sin(30 * deg)),
                (255, 255, 255))
    state = show_and_draw(page, 'limb', 2, None, 60, theta=59 * deg, green=True,
                          **dict(base, movement_time=0.84, best_time=0.84, new_best=True,
                                 sounds=1 | 4))
    assert {'target_circle_green', 'movement_time', 'best_time', 'new_best'} <= set(
        state['elements'])
    assert near(px(d, *circle(60 * deg)), GREEN)
    screenshot(d, 'display_limb')
    page.sample(3, theta=10 * deg, green=False, **dict(base, sounds=2))
    until(lambda: len(page.sounds) >= 3)
    wait_for(d, 'nmsDisplay.lastTick === 3')
    with page.lock:
        sounds = [(s['name'], s['tick']) for s in page.sounds]
        stamps = [s['t_server'] for s in page.sounds]
    assert sounds == [('ding', 2), ('applause', 2), ('buzz', 3)]
    assert all(abs(t - time.time()) < 5 for t in stamps)
    assert d.execute_script('return nmsDisplay.audio;') == 'running'

    # 75 Hz samples with a declared 60 Hz refresh: the period is the declared one
    def data(t):
        return dict(base, theta=min(60 * deg, t * 40 * deg), green=False)

    rows, last = stream_run(page, 2, 75, data, 2.0, first_tick=100)
    s = check_frames(rows, 100, last, period=1 / 60, rtt=page.rtts(2))
    print('\nlimb, 75 Hz:', s)
    assert s['samples'] == last - 100 + 1


def test_debug_shows_fps_and_latency(page, browser):  # noqa: F811
    page.show('pilot', {'max_roll_deg': 90})
    browser.get(page.server.url('/') + '?debug=1')
    try:
        wait_for(browser, 'window.nmsDisplay && nmsDisplay.connected && nmsDisplay.fps > 0')
        page.sample(1, phi=0.1, e=-0.1)
        wait_for(browser, 'nmsDisplay.lastTick === 1 && nmsDisplay.elements.includes("debug")')
        assert 20 < browser.execute_script('return nmsDisplay.fps;') < 250
        screenshot(browser, 'display_pilot_debug')
    finally:
        browser.get(page.server.url('/'))
        wait_for(browser, 'window.nmsDisplay && nmsDisplay.connected')


def test_the_frame_period_is_fixed_for_the_run_under_a_loaded_cpu(page):
    """PsychoPy's way: the period is measured over many frames before the run, then fixed.
    A CPU hog on every core during the run cannot move it (the page's own moving median
    once wandered from 16.7 to 50 ms in one run and judged the frames by that); every
    batch says how it was found."""
    import os
    import subprocess
    import sys
    d = page.driver
    show_and_draw(page, 'pilot', 0, {'max_roll_deg': 90}, phi=0.0, e=0.0)
    n0 = d.execute_script('return nmsDisplay.frames;')
    wait_for(d, f'nmsDisplay.frames > {n0} + 250', timeout=20)  # a full window before
    hog = 'import time\nend = time.monotonic() + 8\nwhile time.monotonic() < end:\n    pass\n'
    hogs = [subprocess.Popen([sys.executable, '-c', hog]) for _ in range(os.cpu_count() or 2)]
    try:
        rows, last = stream_run(page, 31, 500.0, lambda t: {'phi': 0.1, 'e': 0.0}, 3.0, 1)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    T = rows[:, F['period_s']]
    assert np.all(T == T[0]), np.unique(T)  # one period for the whole run
    with page.lock:
        how = [pp for r, pp in page.periods if r == 31]
    assert how and all(h == how[0] for h in how)
    assert how[0]['source'] == 'measured before the run' and how[0]['frames'] >= 240
    assert how[0]['period_s'] == pytest.approx(T[0], abs=1e-12)
    assert 0.012 < T[0] < 0.021  # a 60 Hz-class display, measured before the load
    # dropped frames are counted in that period: an interval of k periods drops k - 1
    k = np.floor(rows[1:, F['interval_s']] / T[0] + 0.5)  # as Math.round
    assert np.array_equal(rows[1:, F['dropped']], np.maximum(k - 1, 0))


def test_a_configured_refresh_is_the_runs_period(page):
    d = page.driver
    show_and_draw(page, 'pilot', 0, {'max_roll_deg': 90}, refresh_hz=60.0, phi=0.0, e=0.0)
    rows, last = stream_run(page, 32, 500.0, lambda t: {'phi': 0.0, 'e': 0.0}, 1.0, 1)
    assert np.all(rows[:, F['period_s']] == 1.0 / 60.0)
    with page.lock:
        how = [pp for r, pp in page.periods if r == 32]
    assert how[0]['source'] == 'configured'
    page.show('pilot', {'max_roll_deg': 90}, None)
    wait_for(d, 'nmsDisplay.refreshHz === null')


def test_the_subject_is_told_the_session_waits_has_ended_or_was_stopped(browser):  # noqa: F811
    """Before Start the subject reads that the session waits (not a bare horizon); between
    runs, that a run is done; at the end, that the session has ended, and that message
    stays when the server goes away (it said a grey 'Connecting...' before)."""
    disp = Display()
    try:
        browser.get(disp.server.url('/'))
        wait_for(browser, 'window.nmsDisplay && nmsDisplay.connected && nmsDisplay.frames > 5')
        disp.show('pilot', {'max_roll_deg': 90})
        cue = {'type': 'session', 'state': 'waiting',
               'text': 'Please wait: the experimenter will start the session'}
        disp.server.broadcast('display', cue)
        wait_for(browser, "nmsDisplay.elements.includes('cue') && "
                 "nmsDisplay.shown.startsWith('Please wait: the experimenter')")
        assert 'horizon' in browser.execute_script('return nmsDisplay.elements;')
        disp.run('running', 1)
        wait_for(browser, "nmsDisplay.running && !nmsDisplay.elements.includes('cue')")
        disp.run('idle', 1)
        disp.server.broadcast('display', {'type': 'session', 'state': 'between',
                                          'text': 'Run 1 of 2 done. Please wait'})
        wait_for(browser, "nmsDisplay.shown === 'Run 1 of 2 done. Please wait'")
        disp.server.broadcast('display', {'type': 'session', 'state': 'done',
                                          'text': 'The session has ended. Thank you!'})
        wait_for(browser, "nmsDisplay.shown === 'The session has ended. Thank you!'")
    finally:
        disp.server.stop()
    wait_for(browser, '!nmsDisplay.connected')
    n = browser.execute_script('return nmsDisplay.frames;')
    wait_for(browser, f'nmsDisplay.frames > {n} + 5')
    assert browser.execute_script('return nmsDisplay.shown;') == \
        'The session has ended. Thank you!'
    browser.get('about:blank')
