"""A person's input device in the graph: the joystick core, in the arm plant's place.

A USB joystick or gamepad stands in for the side stick held by a person. Each stick state
(tick k) is answered with the arm state the stick servo consumes for step k: the pilot's
moment on the simulated stick, held over the step. Two readings of the deflection:

- ``moment``: the deflection is the moment itself (an isometric force stick); the stick's
  dynamics are still the servo's.
- ``position``: the deflection is a stick position; a stiff spring-damper coupling
  (``coupling_stiffness_Nm_rad``, ``coupling_damping_Nms_rad``) drags the simulated stick
  to it, and the coupling's moment is the pilot moment (a position-controlled hand).

The core is pure apart from its device, which it is given (``nms_nodes.joystick.Device``, or
any object with the same ``read()``): tests drive it with a scripted one.
"""

from __future__ import annotations

import math

import numpy as np

from nms_msgs_py import ARM_STATE, PERSON_INPUT, STICK_STATE

__all__ = ['coupling_moment', 'JoystickCore']

ARM_T, INPUT_T, STICK_T = '/nms/arm/state', '/nms/person/input', '/nms/stick/state'


def coupling_moment(x_dev: float, x_s: float, xd_s: float, k: float, b: float) -> float:
    """Moment (Nm) of the position-mode coupling between the device's position ``x_dev`` and
    the stick (position ``x_s`` rad, velocity ``xd_s`` rad/s): k (x_dev - x_s) - b xd_s."""
    return k * (x_dev - x_s) - b * xd_s


class JoystickCore:
    """Answers stick state k with arm state k (the person's moment) and the device's record.

    ``device``: ``read() -> (raw, value, buttons)``, and ``age_s``, the age of the sample the
    last read returned; ``v``: the joystick node's validated parameters; ``run``: the run
    (``n_ticks``, ``h``). ``oldest_s`` is the oldest sample the run used."""

    inputs = (STICK_T,)

    def __init__(self, device, v: dict, run):
        if device is None:
            raise ValueError('the joystick core needs its device')
        self.device, self.run = device, run
        self.position = v['input_mode'] == 'position'
        self.k_c = v['coupling_stiffness_Nm_rad']
        self.b_c = v['coupling_damping_Nms_rad']
        self.k = 0
        self.oldest_s = 0.0

    @property
    def done(self) -> bool:
        return self.k >= self.run.n_ticks

    def offer(self, topic: str, rec: np.ndarray):
        if topic != STICK_T:
            raise ValueError(f'joystick: unexpected topic {topic}')
        tick = int(rec[0])
        if tick >= self.run.n_ticks:  # the stick's state after the last step
            return []
        if tick != self.k:
            raise ValueError(f'{topic}: expected tick {self.k}, got {tick}')
        S = STICK_STATE.index
        x_s, xd_s = float(rec[S['x_s']]), float(rec[S['xd_s']])
        raw, value, buttons = self.device.read()
        age = self.device.age_s
        self.oldest_s = max(self.oldest_s, age)
        if self.position:
            x_dev = value
            m = coupling_moment(x_dev, x_s, xd_s, self.k_c, self.b_c)
        else:
            x_dev, m = math.nan, value
        k, t = self.k, self.k * self.run.h
        self.k += 1
        # the hand is on the stick: the limb is where the stick is; the moment held over
        # the step (all four RK4 stage values)
        arm = np.array([k, t, x_s, xd_s, math.nan, m, m, m, m, m])
        dev = np.array([k, t, raw, value, m, x_dev, float(buttons), age])
        assert arm.size == ARM_STATE.size and dev.size == PERSON_INPUT.size
        return [(ARM_T, arm), (INPUT_T, dev)]
