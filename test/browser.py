"""Real-browser fixtures: one headless Chromium per test session (selenium), screenshots and
condition waits. Import with ``from browser import browser, screenshot, wait_for``.

The browser is Debian's ``chromium`` with its ``chromedriver``; ``.ci/run`` installs both.
Missing, the fixture fails (it does not skip: CI must run the browser tests).
"""

import os
from pathlib import Path
import shutil
import time

import pytest

__all__ = ['blank_all', 'browser', 'chromium_paths', 'DRIVERS', 'screenshot', 'wait_for']

CHROME_ARGS = ('--headless=new', '--no-sandbox', '--disable-dev-shm-usage',
               '--autoplay-policy=no-user-gesture-required', '--window-size=1280,800')


def chromium_paths() -> tuple[str, str]:
    """(chromium, chromedriver) executables; pytest.fail if either is missing."""
    found = []
    for names, default in ((('chromium', 'chromium-browser'), '/usr/bin/chromium'),
                           (('chromedriver',), '/usr/bin/chromedriver')):
        path = next((p for p in map(shutil.which, names) if p), None)
        if path is None and os.access(default, os.X_OK):
            path = default
        if path is None:
            pytest.fail(f'{names[0]} is not installed (.ci/run installs chromium and '
                        'chromedriver: apt-get install chromium chromium-driver)',
                        pytrace=False)
        found.append(path)
    return found[0], found[1]


_shots: list[Path] = []  # the session's pytest tmp dir for screenshots


@pytest.fixture(scope='session')
def browser(tmp_path_factory):
    """A headless Chromium WebDriver shared by the session (quit at the end)."""
    _shots[:] = [tmp_path_factory.mktemp('screenshots')]
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    chrome, driver_path = chromium_paths()
    opts = webdriver.ChromeOptions()
    opts.binary_location = chrome
    for arg in CHROME_ARGS:
        opts.add_argument(arg)
    # the page's console (errors) is readable from the tests
    opts.set_capability('goog:loggingPrefs', {'browser': 'ALL'})
    driver = webdriver.Chrome(service=Service(executable_path=driver_path), options=opts)
    driver.set_script_timeout(10)
    DRIVERS.append(driver)
    try:
        yield driver
    finally:
        DRIVERS.remove(driver)
        driver.quit()


#: The live drivers: test/conftest.py blanks them after each test module, so that a page
#: left open (drawing at 60 frames/s) does not load the machine for the tests after it.
DRIVERS: list = []


def blank_all() -> None:
    for d in DRIVERS:
        try:
            d.get('about:blank')
        except Exception:  # a browser that died: its test failed already
            pass


def screenshot(driver, name: str, tmp_dir: Path | None = None) -> Path:
    """Save a PNG of the window as ``<name>.png`` in ``$NMS_SCREENSHOTS`` (else ``tmp_dir``,
    else the session's pytest tmp dir) and return its path."""
    env = os.environ.get('NMS_SCREENSHOTS')
    if env:
        directory = Path(env)
    elif tmp_dir is not None:
        directory = Path(tmp_dir)
    elif _shots:
        directory = _shots[0]
    else:
        import tempfile
        directory = Path(tempfile.mkdtemp(prefix='nms-screens-'))
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f'{name}.png'
    if not driver.save_screenshot(str(path)):
        pytest.fail(f'screenshot {path} could not be saved', pytrace=False)
    return path


def wait_for(driver, js_condition: str, timeout: float = 10.0, poll: float = 0.05):
    """Poll ``return (<js_condition>)`` in the page until it is truthy; returns its value.

    Fails the test with the page's console errors if ``timeout`` (s) passes first.
    """
    deadline = time.monotonic() + timeout
    value = None
    while True:
        value = driver.execute_script(f'return ({js_condition});')
        if value:
            return value
        if time.monotonic() > deadline:
            break
        time.sleep(poll)  # a polling interval, not a wait for an effect
    try:
        logs = [e['message'] for e in driver.get_log('browser') if e['level'] == 'SEVERE']
    except Exception:
        logs = []
    pytest.fail(f'page condition not met within {timeout} s: {js_condition} (last: {value!r})'
                + (f'; console errors: {logs[-3:]}' if logs else ''), pytrace=False)
