"""A person's virtual-limb session: the same nodes and protocol as a model subject's, the
model subject not started, the EMG from an amplifier's Lab Streaming Layer stream (a real
LSL outlet in this process), the loop paced by the amplifier's clock."""

import subprocess
import sys
import time

import numpy as np
import pytest

from nms_nodes import bag as B
from nms_nodes import config as C

from lsl_amplifier import Amplifier

pylsl = pytest.importorskip('pylsl')

VL_FILE = C.config_dir() / 'experiments' / 'virtual_limb.yaml'
RATE = 1500.0
#: A short calibration and one trial: the protocol's structure in about 10 s.
SHORT = ['trials=1', 'calib_settle_s=0.3', 'calib_rest_s=0.5', 'calib_gap_s=0.3',
         'calib_mvc_s=0.5', 'calib_mvc_rest_s=0.3', 'leave_timeout_s=2.0',
         'stop_timeout_s=2.0', 'nodes.virtual_limb_task.max_voided=0']


@pytest.mark.ros
def test_a_persons_session_runs_with_the_same_nodes_and_protocol(tmp_path, domain_id):
    amp = Amplifier(1, RATE, rest_sd=5e-6, burst_sd=240e-6, seed=7, chunk=15)
    try:
        out = tmp_path / 'person'
        args = ['experiment', str(VL_FILE), '--out', str(out), '--set',
                f'domain_id={domain_id}', '--set', 'person=true', '--set', 'clock=realtime',
                '--set', 'nodes.display.port=0', '--set', 'nodes.display.experimenter_port=0',
                '--set', 'nodes.emg_acquisition.source=lsl', '--set',
                f'nodes.emg_acquisition.lsl_name={amp.name}']
        for s in SHORT:
            args += ['--set', s]
        t0 = time.monotonic()
        res = subprocess.run([sys.executable, '-m', 'nms_nodes.cli', *args],
                             capture_output=True, text=True, timeout=180)
        wall = time.monotonic() - t0
    finally:
        amp.close()
    assert res.returncode == 0, res.stderr
    bag = out / 'run01'
    m = B.manifest(bag)
    # the model subject not started; the subject display with the person
    assert set(m['nodes']) == {'virtual_limb_task', 'emg_acquisition', 'display', 'recorder'}
    assert not (out / 'params' / 'nms_controller.yaml').exists()
    recs = B.read_records(bag)
    assert '/nms/limb/subject' not in recs and m['records_lost'] == 0
    task = recs['/nms/limb/task']
    from nms_msgs_py import LIMB_TASK_STATE
    TI = LIMB_TASK_STATE.index
    assert (task[:, TI['trial']] < 0).sum() == 300  # 4.0 s of calibration at 75 Hz
    assert (task[:, TI['result']] == 1).sum() >= 1  # the trial ended: a result
    # the raw EMG in the bag is the amplifier's stream, sample for sample, in order
    sent = np.concatenate(amp.sent)[:, 0].astype(float)
    raw = recs['/nms/emg/raw'][:, 2]
    start = int(np.flatnonzero(sent == raw[0])[0])
    np.testing.assert_array_equal(raw, sent[start:start + len(raw)])
    # the amplifier paced the loop: 75 frames per second of the session
    frames = len(task) - 1
    assert frames / 75.0 < wall
    src = m['nodes']['emg_acquisition']['stats']['source']
    assert src['kind'] == 'lsl' and src['stream']['name'] == amp.name
    # the amplifier clock's offset, measured here on one host: within 1 ms of zero
    assert abs(src['clock_at_open']['time_correction_s']) < 1e-3
