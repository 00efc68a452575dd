"""The analysis does not care who was in the loop: a person's roll-tracking session (a
virtual pilot closing the loop through the display topic and the virtual joystick, as a
person would through the screen and the stick) identified by the same ``nms identify
roll-tracking`` as a model subject's, the data labelled by participant and shown with no
truth."""

from collections import deque
import json
import subprocess
import sys
import threading

import numpy as np
import pytest

from nms_msgs_py import DISPLAY_STATE, topic_by_name
from nms_nodes import bag as B
from nms_nodes import config as C
from nms_nodes.joystick import send_virtual

from reruns import PERSON
from test_person import _free_port, _person_sets, Session

pytestmark = [pytest.mark.ros, pytest.mark.slow, PERSON]

EXP = C.config_dir() / 'experiments'
GAIN_NM = 5.0      # the joystick's moment at full deflection
PILOT_NM = 14.0    # the virtual pilot's moment per rad of error (a model subject's ~15)
DELAY_S = 0.25     # its reaction time
REMNANT_NM = 0.3   # sd of its remnant (white, per sample)
DISPLAY_T = topic_by_name('/nms/display/state')


class VirtualPilot:
    """Sees the error on /nms/display/state (what the pilot display shows) and pushes the
    virtual joystick: PILOT_NM e(t - DELAY_S) plus a remnant, as a deflection."""

    def __init__(self, domain_id: int, port: int):
        from nms_nodes.nodes.qos import qos_profile
        from nms_nodes.ros_cli import GraphSession
        from nms_msgs_py.cdr import records
        from std_msgs.msg import Float64MultiArray
        self.port, self.records = port, records
        self.session = GraphSession(domain_id)
        self.delay = deque([0.0] * int(DELAY_S * 500), maxlen=int(DELAY_S * 500))
        self.rng = np.random.default_rng(11)
        self.seen = 0
        self.session.node.create_subscription(
            Float64MultiArray, DISPLAY_T.name, self._on,
            qos_profile(DISPLAY_T.qos), raw=True)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _on(self, raw: bytes):
        for rec in self.records(raw, DISPLAY_STATE.label, DISPLAY_STATE.size):
            self.seen += 1
            self.delay.append(float(rec[DISPLAY_STATE.index['e']]))
            m = PILOT_NM * self.delay[0] + REMNANT_NM * self.rng.standard_normal()
            send_virtual(self.port, [float(np.clip(m / GAIN_NM, -1.0, 1.0))])

    def _spin(self):
        while not self.stop.is_set():
            self.session.ex.spin_once(timeout_sec=0.02)

    def close(self):
        self.stop.set()
        self.thread.join(2)
        self.session.close()


def test_a_persons_roll_tracking_session_is_identified_like_a_model_subjects(tmp_path,
                                                                            domain_id):
    port = _free_port()
    out = tmp_path / 'person'
    pilot = VirtualPilot(domain_id, port)
    s = Session(EXP / 'roll_tracking_person.yaml', out, _person_sets(
        domain_id, port, ['runs=1', 'run_in_s=3', 'nodes.display.wait_for_start=false',
                          'nodes.joystick.dead_band=0.0', 'participant=P07']))
    try:
        assert s.wait(180) == 0, s.tail()
    finally:
        pilot.close()
        s.close()
    assert pilot.seen > 40000
    recs = B.read_records(out / 'run01')
    e = recs['/nms/display/state'][:, DISPLAY_STATE.index['e']]
    assert np.abs(e).max() < 0.5  # the loop was closed and stable
    res = subprocess.run([sys.executable, '-m', 'nms_nodes.cli', 'identify', 'roll-tracking',
                          str(out), '--out', str(tmp_path / 'results.json'), '--report',
                          str(tmp_path / 'report')], capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    print(res.stdout)
    result = json.loads((tmp_path / 'results.json').read_text())
    # labelled by the participant, estimates with their sd, and no truth (it is unknown)
    assert result['configuration']['participant'] == 'P07'
    assert res.stdout.startswith('P07 st1: 1 runs x 1 period of 81.92 s'), res.stdout
    assert set(result['parameters']) == {'K_p', 'dt_p', 'K_n', 'tau_nI', 'K_f'}
    for p in result['parameters'].values():
        assert np.isfinite(p['value']) and np.isfinite(p['sd']) and 'true' not in p
        assert 'cramer_rao_sd' not in p
    assert result['true_stability'] is None and 'true' not in res.stdout.split('\n')[2]
    # the describing function measured from error to moment is the virtual pilot's own law,
    # PILOT_NM e^(-j w tau), tau its DELAY_S and the path's few ms (display topic, UDP, the
    # joystick's read at the next tick), where the disturbances make it well measured
    # (the fit of SPEC's model to a gain and a delay says how that model fits it, not what
    # it is: a person's model is what the analysis tells us, not a truth to compare with)
    well = 0
    for dist in ('i_1', 'i_2'):
        w = np.array(result['frequencies_rad_s'][dist])
        h = np.array([c['re'] + 1j * c['im'] for c in result['H_e'][dist]])
        sd = np.sqrt([c['var'] for c in result['H_e'][dist]])
        ok = sd < 1.5
        well += ok.sum()
        # within 3 sd (+0.3 Nm/rad) of the law for a path delay of 0 to 40 ms
        law = PILOT_NM * np.exp(-1j * np.outer(w[ok], DELAY_S + np.linspace(0, 0.04, 9)))
        off = np.abs(h[ok, None] - law).min(axis=1)
        assert np.all(off < 3 * sd[ok] + 0.3), (w[ok], h[ok], sd[ok])
    # 11 to 13 bins in three runs here (the sixth of each disturbance near the 1.5 cut)
    assert well >= 8
    assert any((tmp_path / 'report').iterdir())
