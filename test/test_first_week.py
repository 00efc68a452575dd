"""A lab's first week (issue 22): the command line says what the code does, takes the
environment every command takes, and reports the display of every run."""

import argparse
import os
import subprocess
import sys

import numpy as np
import pytest

from nms_msgs_py import DISPLAY_FRAMES_TOPIC
from nms_nodes import bag as B
from nms_nodes import cli
from nms_nodes import config as C

NMS = [sys.executable, '-m', 'nms_nodes.cli']


def _sub(parser: argparse.ArgumentParser, *path) -> argparse.ArgumentParser:
    for name in path:
        action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = action.choices[name]
    return parser


def test_version():
    res = subprocess.run(NMS + ['--version'], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and res.stdout.startswith('nms 0.'), res


def test_estop_takes_ros_domain_id_as_every_command_does():
    env = {k: v for k, v in os.environ.items() if k != 'ROS_DOMAIN_ID'}
    res = subprocess.run(NMS + ['estop'], capture_output=True, text=True, timeout=60, env=env)
    assert res.returncode == 2 and res.stderr.count('\n') == 1, res
    assert 'give --domain-id' in res.stderr and 'or set ROS_DOMAIN_ID' in res.stderr
    # from the environment: nobody on this domain, so nothing stops (exit 1) -- on it
    res = subprocess.run(NMS + ['estop', '--timeout', '0.3'], capture_output=True, text=True,
                         timeout=60, env={**env, 'ROS_DOMAIN_ID': '229'})
    assert res.returncode == 1 and 'on ROS domain 229' in res.stderr, res
    res = subprocess.run(NMS + ['estop'], capture_output=True, text=True, timeout=60,
                         env={**env, 'ROS_DOMAIN_ID': 'x'})
    assert res.returncode == 2 and "ROS_DOMAIN_ID='x'" in res.stderr, res


def test_help_says_what_the_code_does():
    p = cli.build_parser()
    assert 'safe state at once' in _sub(p, 'estop').description
    watch = _sub(p, 'joystick', 'watch')
    opts = [a for a in watch._actions if a.option_strings and a.dest != 'help']
    assert opts and all(a.help for a in opts), [a.dest for a in opts if not a.help]
    crit = next(a for a in _sub(p, 'identify', 'roll-tracking')._actions
                if a.dest == 'criterion')
    assert '(default spec)' in crit.help
    assert 'run directories (bags' in _sub(p, 'analyze', 'virtual-limb').description
    export = _sub(p, 'bag', 'export').description
    for column in ('x_s', 'x_cmd', 'sre1', 'theta', 'excitation'):  # all three experiments
        assert column in export, column
    assert 'units.json' in export


@pytest.mark.parametrize('argv', [['bag', 'record', '-d', '5', '/x'],   # ros2's -d splits
                                  ['node', 'list', '--timeout', '1'],   # a list waits for none
                                  ['topic', 'list', '--timeout', '1']])
def test_options_that_would_mislead_are_refused(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.build_parser().parse_args(argv)
    assert exc.value.code == 2


def test_bag_info_shows_the_display_and_plans_its_frames_by_its_own_count():
    m = {'n_ticks': 43460, 'display': {
        'frames': 781, 'refresh_hz': 59.94, 'dropped_fraction': 0.004,
        'on_time_fraction': 0.961, 'latency_ms': {'p50': 20.5, 'p95': 31.0},
        'meets_target': True, 'period': {'source': 'measured before the run'}}}
    lines = B._display_lines(m)
    assert lines == ['Display:           781 frames at 59.94 Hz, 0.4 % dropped, 96.1 % of '
                     'samples on screen within 2 frame periods, latency p50 20.5 / p95 31.0 '
                     'ms; meets the target (95 %, < 1 % dropped)']
    recs = np.column_stack([np.arange(781.0), np.zeros(781)])
    r = B._topic_records(recs, DISPLAY_FRAMES_TOPIC, m)
    assert r['planned'] == 781 and r['lost'] == 0  # not the 43460 ticks
    assert B._display_lines({'display': {'error': 'bag not closed'}}) == [
        'Display:           not summarised (bag not closed)']
    assert B._display_lines({}) == []


def test_a_run_the_displays_silence_ended_still_has_its_display_summary(tmp_path,
                                                                        monkeypatch):
    """The recorder's report of an aborted run may lack /nms/display/frames; the frames are
    in the bag all the same, so the manifest summarises them whenever the graph had a
    display (it said null), and says how the page found its frame period."""
    from types import SimpleNamespace
    import helpers_bags as H
    from nms_nodes.orchestrator import manifest as M
    exp = H.load()
    params = C.node_parameters(exp)

    def proc(report):
        return SimpleNamespace(popen=SimpleNamespace(pid=None, poll=lambda: 0),
                               report=report, fault={}, safe={}, status={})
    procs = {n: proc({'run': 1, 'stats': None}) for n in params}
    procs['recorder'] = proc({'run': 1, 'topics': {}})  # no report of the frames topic
    period = {'period_s': 1 / 60, 'refresh_hz': 60.0, 'source': 'measured before the run',
              'frames': 240}
    procs['display'] = proc({'run': 1, 'stats': {'period': period}})
    seen = []
    monkeypatch.setattr(M, 'display_summary', lambda bag: seen.append(bag) or
                        {'frames': 781, 'meets_target': False})
    bag = tmp_path / 'run01'
    bag.mkdir()
    m = M.write_manifest(bag, exp=exp, params=params, procs=procs, run=1, seed=1, wall=1.0,
                         cpus={}, aborted='display stopped responding (no status for 2.2 s)')
    assert seen == [bag] and m['display']['frames'] == 781
    assert m['display']['period'] == period


def test_the_per_offset_plot_draws_markers_and_bars_only_where_sigma_exists(tmp_path,
                                                                            monkeypatch):
    """Discrete offset forces: markers, not lines joining them; a +-1 sigma bar only at an
    offset with two or more recordings (it promised bars it could not draw at n = 1); the
    summary names the fixed values in words, not as a Python dict."""
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib.axes import Axes
    from nms_nodes import identify_hardware as IH
    calls = {'plot': [], 'errorbar': []}
    plot, errorbar = Axes.plot, Axes.errorbar
    monkeypatch.setattr(Axes, 'plot', lambda self, *a, **k: calls['plot'].append(a) or
                        plot(self, *a, **k))
    monkeypatch.setattr(Axes, 'errorbar', lambda self, *a, **k: calls['errorbar'].append(
        (a, k)) or errorbar(self, *a, **k))
    by = {'-6.0': {p: {'mean': 1.0, 'sigma': None} for p in IH.TABLE_PARAMS},
          '4.5': {p: {'mean': 1.1, 'sigma': 0.1} for p in IH.TABLE_PARAMS}}
    table = {p: {'mean': 1.05, 'sigma': 0.07, 'cr_sd': 0.05, 'n': 3} for p in IH.TABLE_PARAMS}
    result = {'subjects': {'subject3': {
        'by_offset_n': by, 'subject_file_values': {}, 'n_recordings': 3, 'n_accepted': 3,
        'n_rejected': 0, 'n_skipped': 0, 'fixed': {'K_e': 30.0, 'K_c': 300.0},
        'table2': table}}, 'recordings': [], 'skipped': [],
        'method': {'estimator': 'filter-error ML'}}
    IH.write_report(result, tmp_path)
    assert calls['plot'] and all(a[2] == 'o' for a in calls['plot'])  # markers, no line
    for a, k in calls['errorbar']:
        assert list(a[0]) == [4.5] and k.get('fmt') == 'none'  # the n >= 2 offset alone
    md = (tmp_path / 'summary.md').read_text()
    assert 'fixed K_e 30 Nm/rad, K_c 300 Nm/rad' in md and "{'" not in md
