"""DUECA-style replay through the orchestrator: a recorded run's pilot moments played into
the stick servo (``replay: DIR/runNN``), the arm, controller and pilot not started; the
stick's states are the recorded run's, bit for bit."""

import subprocess
import sys

import numpy as np
import pytest

from nms_nodes import bag as B
from nms_nodes import config as C

STICK = '/nms/stick/state'


def nms(*args, timeout=300):
    return subprocess.run([sys.executable, '-m', 'nms_nodes.cli', *args], capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.ros
def test_a_replayed_run_reproduces_the_recorded_stick(tmp_path, domain_id):
    rec = nms('experiment', '--out', str(tmp_path / 'rec'), '--set', f'domain_id={domain_id}',
              '--set', 'runs=1', '--set', 'run_in_s=0.5', '--set', 'measure_s=2.0', '--quiet')
    assert rec.returncode == 0, rec.stderr
    res = nms('experiment', '--out', str(tmp_path / 'rep'), '--set', f'domain_id={domain_id}',
              '--set', f'replay={tmp_path / "rec" / "run01"}')
    assert res.returncode == 0, res.stderr
    m = B.manifest(tmp_path / 'rep' / 'run01')
    assert set(m['nodes']) == {'stick_servo', 'recorder'}
    assert m['config']['experiment']['replay'] == str(tmp_path / 'rec' / 'run01')
    a = B.read_records(tmp_path / 'rec' / 'run01', {STICK})[STICK]
    b = B.read_records(tmp_path / 'rep' / 'run01', {STICK})[STICK]
    np.testing.assert_array_equal(a, b)
    assert m['records_lost'] == 0
    # the player waited for the stick (its messages are volatile: none played into the
    # void), and the stick's watchdog outlasts that wait (connect_timeout_s + 30 s)
    log = (tmp_path / 'rep' / 'logs' / 'replay.log').read_text()
    assert 'no subscriber' not in log and 'played 1250 messages' in log, log
    assert m['config']['node_parameters']['stick_servo']['lockstep_watchdog_s'] == \
        m['config']['experiment']['connect_timeout_s'] + 30.0


def test_a_replay_needs_a_recorded_roll_tracking_run(tmp_path):
    with pytest.raises(C.ConfigError, match='not a recorded roll-tracking run'):
        C.load_experiment(None, ['domain_id=0', f'replay={tmp_path}'])
    exp = C.load_experiment(C.config_dir() / 'experiments' / 'hardware_perturbation.yaml',
                            ['domain_id=0'])
    assert 'replay' not in {k for k, v in exp.values.items() if v}
