"""Shared fixtures: a unique ROS domain per test and localhost-only discovery."""

import itertools
import os

import pytest

_domains = itertools.count()


@pytest.fixture
def domain_id():
    """A ROS_DOMAIN_ID unlikely to collide with another test run on this machine."""
    return 1 + (os.getpid() * 7 + next(_domains)) % 100


@pytest.fixture(autouse=True)
def _localhost(monkeypatch):
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    # the graph commands in their own process: a daemon started by a test would outlive
    # it (test_daemon.py tests the daemon, and stops it)
    monkeypatch.setenv('NMS_DAEMON', '0')


@pytest.fixture(autouse=True, scope='module')
def _blank_browsers():
    """After a module's tests, the session's browsers show a blank page: a display left
    drawing at 60 frames/s would take a CPU from the real-time tests after it."""
    yield
    import sys
    browser = sys.modules.get('browser')
    if browser is not None:
        browser.blank_all()
