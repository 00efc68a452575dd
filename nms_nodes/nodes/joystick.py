"""``joystick``: a person's joystick or gamepad in the arm plant's place.

The device is opened when the node starts: a missing one ends the process with one line
and exit 2, before any run (the orchestrator checks it before it starts any process, too).
Per stick state the core (:class:`nms_nodes.graph.person.JoystickCore`) reads the device
and answers with the arm state (the pilot's moment on the simulated stick) and the raw
reading (``/nms/person/input``). A device lost in a run is a fault: the run ends, the stick
brakes to rest, and so is a device sample older than ``max_sample_age_s`` (SDL is read by
the device layer's reader thread; the tick takes its newest sample and records its age).
"""

from __future__ import annotations

import sys

from nms_nodes.nodes.core_node import CoreNode
from nms_nodes.nodes.process import run

__all__ = ['JoystickNode', 'main', 'open_joystick']


def open_joystick(v: dict):
    """The device the joystick node's parameters ``v`` name (``DeviceError`` if none)."""
    from nms_nodes.joystick import AxisMap, open_device
    amap = AxisMap(axis=v['axis'], gain=v['gain'], dead_band=v['dead_band'],
                   invert=v['invert'])
    return open_device(v['device'], amap, virtual_port=v['virtual_port'],
                       max_age_s=v['max_sample_age_s'])


class JoystickNode(CoreNode):
    NODE = 'joystick'

    def __init__(self, **kw):
        super().__init__(**kw)
        self.device = open_joystick(self.values)
        self.get_logger().info(f'device {self.device.index}: {self.device.name!r} '
                               f'({self.device.axes} axes), axis {self.values["axis"]}, '
                               f'{self.values["input_mode"]} mode'
                               + (f', virtual feed on UDP port {self.device.port}'
                                  if self.device.port else ''))

    def core_kw(self) -> dict:
        return {'source': self.device}

    def done_stats(self) -> dict:
        return {**super().done_stats(), 'device': {
            'name': self.device.name, 'guid': self.device.guid, 'index': self.device.index,
            'axis': self.values['axis'], 'input_mode': self.values['input_mode'],
            'oldest_sample_s': self.core.oldest_s}}

    def destroy_node(self):
        self.device.close()
        super().destroy_node()


def main(args=None):
    sys.exit(run(JoystickNode, args))


if __name__ == '__main__':
    main()
