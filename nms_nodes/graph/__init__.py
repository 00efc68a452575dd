"""The graph runtime: which core each node runs, how records are blocked, and the
in-process reference simulation that the node graph must reproduce bit for bit.

The science (models, estimators) lives in :mod:`nms_nodes.science` and knows no topic;
this layer gives the models their wire records (:mod:`nms_nodes.graph.roll_tracking`).
"""

from __future__ import annotations

from nms_msgs_py import CORE_NODES
from nms_nodes.graph import roll_tracking as rt
from nms_nodes.node_params import (arm_params, controller_params, i1_signal, i2_signal,
                                   pilot_params, roll_params, servo_mode, stick_params)

__all__ = ['make_core', 'message_blocks', 'reference_simulation']


def make_core(node: str, v: dict, n_ticks: int, seed: int):
    """The core a node runs for one run, from its validated parameters."""
    h = 1.0 / v['rate_hz']
    if node == 'stick_servo':
        return rt.StickCore(stick_params(v), rt.RunSpec(n_ticks, h, seed, i_1=i1_signal(v)),
                            servo_mode(v))
    if node == 'arm_plant':
        return rt.ArmCore(arm_params(v), rt.RunSpec(n_ticks, h, seed))
    if node == 'nms_controller':
        return rt.ControllerCore(controller_params(v), arm_params(v, 'im_'),
                                 stick_params(v, 'im_'), rt.RunSpec(n_ticks, h, seed),
                                 v['motor_noise_std'])
    if node == 'pilot_display':
        return rt.PilotCore(pilot_params(v), roll_params(v),
                            rt.RunSpec(n_ticks, h, seed, i_2=i2_signal(v)))
    raise KeyError(node)


def message_blocks(node_params: dict, max_block: int) -> dict[str, int]:
    """Records per message by topic for a run (see ``roll_tracking.block_sizes``)."""
    return rt.block_sizes(node_params['nms_controller']['dt_n'],
                          node_params['pilot_display']['dt_p'],
                          1.0 / node_params['stick_servo']['rate_hz'], max_block)


def reference_simulation(node_params: dict, n_ticks: int, seed: int,
                         max_block: int = 1) -> dict:
    """In-process reference of a roll-tracking run from the nodes' own parameters, with
    the records delivered in the graph's blocks."""
    cores = rt.Cores(*(make_core(n, node_params[n], n_ticks, seed) for n in CORE_NODES))
    return rt.simulate(cores, message_blocks(node_params, max_block))
