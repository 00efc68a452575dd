"""The joystick core (nms_nodes.graph.person): a person's device in the arm plant's place,
driven by a scripted device; both readings of the deflection."""

import math

import numpy as np
import pytest

from nms_msgs_py import ARM_STATE, PERSON_INPUT, STICK_STATE
from nms_nodes.graph import make_core
from nms_nodes.graph.person import coupling_moment, JoystickCore
from nms_nodes.graph.roll_tracking import RunSpec
from nms_nodes.joystick import AxisMap

PARAMS = {'input_mode': 'moment', 'coupling_stiffness_Nm_rad': 60.0,
          'coupling_damping_Nms_rad': 3.0}


class Scripted:
    """A device that reads the given raw deflections in turn, through an axis map."""

    def __init__(self, raws, amap=AxisMap(gain=5.0, dead_band=0.05)):
        self.raws, self.amap, self.reads = list(raws), amap, 0
        self.age_s = 0.0

    def read(self):
        raw = self.raws[self.reads]
        self.reads += 1
        self.age_s = 0.001 * self.reads  # the sample's age, recorded
        return raw, self.amap.value(raw), 3


def stick(k, x_s=0.0, xd_s=0.0):
    rec = np.zeros(STICK_STATE.size)
    rec[0], rec[1] = k, k / 500.0
    rec[STICK_STATE.index['x_s']], rec[STICK_STATE.index['xd_s']] = x_s, xd_s
    return rec


def test_moment_mode_answers_each_stick_state_with_the_axis_maps_moment():
    dev = Scripted([0.0, 0.03, 0.5, -1.0])
    core = JoystickCore(dev, PARAMS, RunSpec(4, 0.002, 1))
    A, D = ARM_STATE.index, PERSON_INPUT.index
    got = [core.offer('/nms/stick/state', stick(k, x_s=0.01 * k)) for k in range(4)]
    assert core.done and dev.reads == 4
    moments = [out[0][1][A['m_s']] for out in got]
    # dead band, rescaled beyond it, full deflection = gain
    assert moments == pytest.approx([0.0, 0.0, 5.0 * 0.45 / 0.95, -5.0])
    for k, ((t_arm, arm), (t_dev, dev_rec)) in enumerate(got):
        assert (t_arm, t_dev) == ('/nms/arm/state', '/nms/person/input')
        assert arm.size == ARM_STATE.size and dev_rec.size == PERSON_INPUT.size
        assert arm[A['tick']] == k and arm[A['x_l']] == pytest.approx(0.01 * k)
        assert (arm[A['ms1']:A['ms4'] + 1] == arm[A['m_s']]).all()  # held over the step
        assert math.isnan(arm[A['x_m']]) and math.isnan(dev_rec[D['x_dev']])
        assert dev_rec[D['buttons']] == 3 and dev_rec[D['age_s']] == 0.001 * (k + 1)
    assert core.oldest_s == 0.004  # the run's oldest sample (the node's done status)
    # the stick's state after the last step is not answered
    assert core.offer('/nms/stick/state', stick(4)) == []


def test_position_mode_couples_the_stick_to_the_deflection():
    dev = Scripted([0.5, 0.5], AxisMap(gain=0.2, dead_band=0.0))
    v = {**PARAMS, 'input_mode': 'position'}
    core = JoystickCore(dev, v, RunSpec(2, 0.002, 1))
    arm = core.offer('/nms/stick/state', stick(0, x_s=0.02, xd_s=0.5))[0][1]
    rec = core.offer('/nms/stick/state', stick(1, x_s=0.1, xd_s=0.0))
    A, D = ARM_STATE.index, PERSON_INPUT.index
    # x_dev = 0.1 rad: 60 (0.1 - 0.02) - 3 * 0.5, then at the position, at rest: 0
    assert arm[A['m_s']] == pytest.approx(60.0 * 0.08 - 1.5)
    assert rec[0][1][A['m_s']] == pytest.approx(0.0)
    assert rec[1][1][D['x_dev']] == pytest.approx(0.1)
    assert coupling_moment(0.3, 0.1, -2.0, 10.0, 1.0) == pytest.approx(4.0)


def test_a_lost_or_reordered_stick_state_is_a_fault():
    core = JoystickCore(Scripted([0.0] * 3), PARAMS, RunSpec(3, 0.002, 1))
    core.offer('/nms/stick/state', stick(0))
    with pytest.raises(ValueError, match='expected tick 1, got 2'):
        core.offer('/nms/stick/state', stick(2))


def test_the_graph_makes_the_joystick_core_from_the_nodes_parameters():
    from nms_nodes.config import default_node_parameters
    v = default_node_parameters()['joystick']
    core = make_core('joystick', v, 10, 1, source=Scripted([0.0] * 10))
    assert isinstance(core, JoystickCore) and not core.position
    with pytest.raises(ValueError, match='needs its device'):
        make_core('joystick', v, 10, 1)
