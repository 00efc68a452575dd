"""What the subject display shows of each experiment: topic records to display samples.

ROS-free (the display node converts messages, calls this, pushes the result): each
experiment's view (``pilot``, SPEC A4; ``error_bar``, SPEC A5; ``limb``, SPEC B4), the topics
it is drawn from, the sample each record becomes, the stamp of a sample, and the
experimenter's default live plots.
"""

from __future__ import annotations

from collections import deque
import math

import numpy as np

from nms_msgs_py import EMG_ENVELOPE, LIMB_PHASES, LIMB_TASK_STATE, PERTURBATION_STATE

__all__ = ['DEFAULT_PLOTS', 'SampleMapper', 'SOURCES', 'StampClock', 'VIEWS']

VIEWS = {'roll_tracking': 'pilot', 'hardware_perturbation': 'error_bar',
         'virtual_limb': 'limb'}
#: The topics each view is drawn from (the first: one sample per record).
SOURCES = {'roll_tracking': ('/nms/display/state',),
           'hardware_perturbation': ('/nms/emg/envelope', '/nms/perturbation/state'),
           'virtual_limb': ('/nms/limb/task',)}
#: The experimenter's live plots by default: (topic, field, unit).
DEFAULT_PLOTS = {
    'roll_tracking': (('/nms/display/state', 'phi', 'rad'), ('/nms/stick/state', 'x_s', 'rad'),
                      ('/nms/arm/state', 'm_s', 'Nm')),
    'hardware_perturbation': (('/nms/stick/state', 'x_s', 'rad'),
                              ('/nms/perturbation/state', 'm_meas', 'Nm'),
                              ('/nms/emg/envelope', 'score', '1')),
    'virtual_limb': (('/nms/limb/task', 'theta', 'rad'), ('/nms/limb/task', 'excitation', '1'),
                     ('/nms/limb/task', 'femg', 'V')),
}
PHASES_A5 = ('run_in', 'test', 'run_out', 'calibration')
TOLERANCE_RAD = math.radians(4.0)  # SPEC B4: the target is green within +-4 deg


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


class SampleMapper:
    """Turns an experiment's records into the display's samples (``None``: nothing to
    draw from this record). Keeps what a view needs between records (the last movement
    time, the perturbation state)."""

    def __init__(self, experiment: str):
        self.experiment = experiment
        self.view = VIEWS[experiment]
        self.last_pert: np.ndarray | None = None
        self.movement_time: float | None = None

    def reset(self):
        self.last_pert, self.movement_time = None, None

    def sample(self, topic: str, rec: np.ndarray) -> dict | None:
        if self.experiment == 'roll_tracking':
            return {'phi': float(rec[2]), 'e': float(rec[4])}
        if self.experiment == 'hardware_perturbation':
            if topic == '/nms/perturbation/state':
                self.last_pert = rec
                return None
            P = PERTURBATION_STATE.index
            p = self.last_pert
            out = {'score': float(rec[EMG_ENVELOPE.index['score']]), 'phase': 'run_in',
                   'moment': None, 'target_moment': None}
            if p is not None:
                ph = int(p[P['phase']])
                out.update(phase=PHASES_A5[ph] if 0 <= ph < len(PHASES_A5) else 'run_in',
                           moment=_num(p[P['m_meas']]),
                           target_moment=_num(p[P['target_moment']]))
            return out
        L = LIMB_TASK_STATE.index
        if rec[L['result']] == 1.0:
            self.movement_time = _num(rec[L['movement_time']])
        ph = int(rec[L['phase']])
        phase = LIMB_PHASES[ph] if 0 <= ph < len(LIMB_PHASES) else 'ready'
        message = {'rest': 'relax', 'mvc': 'contract as hard as you can', 'pause': 'pause',
                   'void': 'trial repeated', 'end': 'session over, thank you'}.get(phase, '')
        # the science's angles grow clockwise from the start, the page's counter-clockwise
        # (up, where the screen has room): drawn as its mirror image (SPEC B4 is silent)
        return {'theta': float(rec[L['theta']]), 'start': 0.0,
                'target': float(rec[L['target']]), 'tolerance': TOLERANCE_RAD,
                'green': bool(rec[L['target_green']]), 'phase': phase,
                'movement_time': self.movement_time if ph != 0 else None,
                'best_time': _num(rec[L['best_time']]), 'sounds': int(rec[L['sounds']]),
                'new_best': bool(rec[L['new_best']] == 1.0 and rec[L['result']] == 1.0),
                'message': message}


class StampClock:
    """A record's time on the wall clock (Unix s).

    Records carry their run time ``t``, not a stamp. In real time tick k is due at the
    pace-maker's epoch + t_k, and the epoch moves on by a period at every cycle the
    pace-maker misses (its ticks keep their count, not the wall clock's: the run falls
    behind the wall clock by its missed cycles). The epoch is estimated as the least
    (arrival - t) of the last ``window_s``: the epoch plus the least transport delay of the
    window (so a latency from this stamp is short by that delay, ~0.1 ms on one host), and
    it follows a slip within the window. In lock-step the run time is simulated and the
    arrival itself is the stamp."""

    def __init__(self, window_s: float = 1.0):
        self.window_s = window_s
        self.realtime = True
        self.epoch: float | None = None
        self._win: deque = deque()  # (arrival, arrival - t), the second increasing

    def reset(self, realtime: bool):
        self.realtime, self.epoch = realtime, None
        self._win.clear()

    def stamp(self, t: float, arrival: float) -> float:
        if not self.realtime or not math.isfinite(t):
            return arrival
        e = arrival - t
        win = self._win
        while win and win[-1][1] >= e:  # a monotone deque: its front is the window's min
            win.pop()
        win.append((arrival, e))
        while win[0][0] < arrival - self.window_s:
            win.popleft()
        self.epoch = win[0][1]
        return self.epoch + t
