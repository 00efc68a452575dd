"""A new user's first hour (issue 16): each path that surprised a first session, checked.

Config and CLI errors are one line naming what is wrong and exit 2; help lists what the
README lists; runs are numbered the same everywhere; the manifest says what was run; the
console shows progress and, in real time, the loop's quality."""

import json
import os
import pty
import subprocess
import sys

import pytest

from nms_nodes import cli
from nms_nodes.config import EXPERIMENT_KEYS
from nms_nodes.orchestrator.progress import RunProgress

NMS = [sys.executable, '-m', 'nms_nodes.cli']


def one_line_exit_2(capsys, argv) -> str:
    assert cli.main(argv) == 2
    out, err = capsys.readouterr()
    assert out == '' and err.count('\n') == 1 and err.startswith('nms: error: '), err
    return err


@pytest.mark.parametrize('argv, words', [
    (['--set', 'runs=abc'], '--set: runs must be a number'),
    (['--set', 'clock=fast'], "--set: clock='fast' must be one of lockstep, realtime"),
    (['--set', 'nodes.stick_servo.position_limit_deg=30'],
     '--set: stick_servo: position_limit_deg=30 is out of range'),
    (['--set', 'nodes.stick_servo.mode=position'], 'mode=position has no command to follow'),
    (['--set', 'subject=config/subjects/subject3_stick1.yaml', '--set', 'stick=2'],
     'this subject file is for stick 1, the experiment uses stick=2'),
])
def test_config_errors_name_their_source(tmp_path, capsys, argv, words):
    """A bad --set value is blamed on --set (not on the shipped file); position mode, which
    validation used to accept and prepare then refused, is refused up front; a per-stick
    subject file is refused for another stick. Nothing is written."""
    err = one_line_exit_2(capsys, ['experiment', '--out', str(tmp_path / 'x'), *argv])
    assert words in err
    assert not (tmp_path / 'x').exists()


def test_out_that_is_a_file_is_one_line(tmp_path, capsys):
    f = tmp_path / 'file.json'
    f.write_text('{}')
    assert 'exists and is not a directory' in one_line_exit_2(
        capsys, ['experiment', '--out', str(f), '--set', 'runs=1'])
    assert 'cannot create it' in one_line_exit_2(
        capsys, ['experiment', '--out', str(f / 'sub'), '--set', 'runs=1'])


def _help(*argv) -> str:
    res = subprocess.run(NMS + [*argv, '--help'], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    return ' '.join(res.stdout.split())


def test_help_lists_what_the_readme_lists():
    text = _help('experiment')
    for key in EXPERIMENT_KEYS:
        if key != 'nodes':
            assert key in text, key
    assert 'nodes.<node>.<parameter>' in text and '--quiet' in text and '--progress' in text
    text = _help('bag', 'export')
    assert '.npz' in text and '.csv' in text and 'x_s' in text and 'm_s' in text
    text = _help('estop')
    assert '--reason' in text and '--watch' in text and 'manifest' in text
    text = _help('identify', 'roll-tracking')
    for opt in ('--free', '--subject', '--variance', '--criterion', '--table', '--report'):
        assert opt in text, opt
    text = _help('design', 'roll-tracking')
    assert '--target' in text and '15%' in text and '--free' in text


def test_progress_lines_and_bar():
    """Plain lines (not a terminal): simulated time, rate and ETA; none before the first
    interval; the bar on a terminal writes tqdm's bar."""
    import io
    buf = io.StringIO()
    p = RunProgress('lines', 100.0, 'run 1/8', stream=buf)
    p.update(1.0)
    assert buf.getvalue() == ''
    p.last_line -= 11.0
    p.update(50.0)
    line = buf.getvalue()
    assert line.startswith('run 1/8: 50.0 / 100.0 s simulated,') and 'x real time, ETA' in line
    master, slave = pty.openpty()
    with os.fdopen(slave, 'w') as tty:
        bar = RunProgress('auto', 10.0, 'run 1/1', stream=tty)
        assert bar.mode == 'bar'
        bar.update(5.0)
        bar.close()
    chunks = []
    while True:  # all the bar wrote: the slave side is closed, so the read ends in EIO
        try:
            data = os.read(master, 10000)
        except OSError:
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    out = b''.join(chunks).decode(errors='replace')
    assert 'run 1/1' in out and '5.0/10.0 s simulated' in out


@pytest.mark.ros
def test_runs_are_numbered_from_one_and_the_manifest_says_what_ran(tmp_path, domain_id):
    """run01 on disk is run 1 in the manifest and the logs; the summary is made from the
    settings (not the file's description); --quiet prints only the final line and the
    start-up warnings of what makes the run unidentifiable."""
    res = subprocess.run(NMS + ['experiment', '--out', str(tmp_path), '--quiet',
                                '--set', f'domain_id={domain_id}', '--set', 'runs=1',
                                '--set', 'stick=2', '--set', 'subject=subject4',
                                '--set', 'run_in_s=0.5', '--set', 'measure_s=1.0'],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.splitlines() == [f'1 run(s) recorded in {tmp_path}: run01']
    # what makes the run unidentifiable is said at start-up (not by nms identify afterwards)
    warnings = res.stderr.splitlines()
    assert warnings and all(w.startswith('warning: ') for w in warnings), res.stderr
    assert any('measure_s=1 is shorter than one period of the disturbances (81.92 s)' in w
               for w in warnings), warnings
    m = json.loads((tmp_path / 'run01' / 'manifest.json').read_text())
    assert m['run'] == 1 and m['run_name'] == 'run01' and m['runs'] == 1
    assert m['summary'].startswith('roll_tracking, subject4_stick2, stick 2 (no spring), 1 '
                                   'run(s) of 1.5 s, lockstep clock')
    log = (tmp_path / 'logs' / 'stick_servo.log').read_text()
    assert '(run 1)' in log and '(run 0)' not in log


@pytest.mark.ros
def test_realtime_quality_reaches_the_console(tmp_path, domain_id):
    """A real-time run's line gives missed cycles, jitter p99 and late ticks (not a speed),
    and the manifest's missed cycles are labelled."""
    res = subprocess.run(NMS + ['experiment', '--out', str(tmp_path), '--set',
                                f'domain_id={domain_id}', '--set', 'runs=1', '--set',
                                'clock=realtime', '--set', 'run_in_s=0.5', '--set',
                                'measure_s=2.0', '--set', 'nodes.stick_servo.watchdog_cycles=100',
                                '--set', 'nodes.stick_servo.rate_fault_fraction=1.0'],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    line = [ln for ln in res.stdout.splitlines() if ln.startswith('run 1/1:')][0]
    assert 'missed cycles' in line and 'jitter p99' in line and 'late ticks' in line
    assert 'x real time' not in line
    m = json.loads((tmp_path / 'run01' / 'manifest.json').read_text())
    assert m['realtime_factor'] is None
    for miss in m['loop_timing']['missed_at']:
        assert set(miss) == {'start_s', 'end_s', 'moment_late'}
    # a real-time run ends braked to rest on the wire
    assert m['safe_state']['source'] == 'end of run' and m['safe_state']['at_rest']


def test_help_config_documents_every_key(capsys):
    """nms experiment --help-config: every experiment key and node parameter with its type,
    range and default (issue 15)."""
    from nms_nodes.node_params import SPECS
    assert cli.main(['experiment', '--help-config']) == 0
    out = capsys.readouterr().out
    for key in EXPERIMENT_KEYS:
        if key != 'nodes':
            assert f'\n  {key} (' in out, key
    for node, specs in SPECS.items():
        assert f'\n  {node}:' in out
        for key in specs:
            assert f'\n    {key} (' in out, (node, key)
    assert 'runs (int, [1, 1000], default 8)' in out
    assert 'watchdog_cycles (int, [1, 500], default 8)' in out


def test_config_check_validates_without_running(tmp_path, capsys):
    from nms_nodes.config import config_dir
    path = str(config_dir() / 'experiments' / 'roll_tracking.yaml')
    assert cli.main(['config', 'check', path]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f'{path}: valid (roll_tracking, subject3_stick1, stick 1')
    assert cli.main(['config', 'check', path, '--set', 'measure_s=10']) == 0
    assert 'warning: measure_s=10 is shorter than one period' in capsys.readouterr().out
    bad = tmp_path / 'bad.yaml'
    bad.write_text('runs: many\n')
    assert 'bad.yaml: runs must be a number' in one_line_exit_2(capsys, ['config', 'check',
                                                                         str(bad)])


def test_the_estop_command_starts_light():
    """nms estop's start-up is part of the time to the safe state: its path loads neither
    numpy nor rclpy until it needs DDS (a fresh interpreter, as the command runs)."""
    code = ('import sys\n'
            'from nms_nodes import cli\n'
            "args = cli._estop_parser().parse_args(['estop', '--domain-id', '1'])\n"
            'import nms_nodes.estop\n'
            "print(sorted(m for m in ('numpy', 'rclpy', 'yaml', 'scipy') if m in sys.modules))\n")
    res = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == '[]'
