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
