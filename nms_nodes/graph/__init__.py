"""The graph runtime: which core each node runs, how records are blocked, and the
in-process reference simulation that the node graph must reproduce bit for bit.

The science (models, estimators) lives in :mod:`nms_nodes.science` and knows no topic;
this layer gives the models their wire records (:mod:`nms_nodes.graph.roll_tracking`).
"""

from __future__ import annotations

from nms_msgs_py import CORE_NODES
from nms_nodes.graph import roll_tracking as rt
from nms_nodes.node_params import (arm_params, controller_params, hold_subject, i1_signal,
                                   i2_signal, pilot_params, roll_params, servo_mode,
                                   stick_params)

__all__ = ['make_core', 'message_blocks', 'reference_simulation']


def make_core(node: str, v: dict, n_ticks: int, seed: int, trial: dict | None = None,
              source=None):
    """The core a node runs for one run, from its validated parameters; a stick-perturbation
    run also needs its ``trial`` (``hardware.Trial.as_dict()``), and the EMG core its
    ``source`` (``nms_nodes.emg_sources``)."""
    h = 1.0 / v['rate_hz']
    if node == 'joystick':  # the person's device in the arm's place, any experiment
        from nms_nodes.graph.person import JoystickCore
        return JoystickCore(source, v, rt.RunSpec(n_ticks, h, seed))
    if v.get('experiment') == 'hardware_perturbation':
        return _hardware_core(node, v, rt.RunSpec(n_ticks, h, seed), trial, source)
    if v.get('experiment') == 'virtual_limb':
        return _limb_core(node, v, rt.RunSpec(n_ticks, h, seed), source)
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
        return rt.PilotCore(None if v.get('person') else pilot_params(v), roll_params(v),
                            rt.RunSpec(n_ticks, h, seed, i_2=i2_signal(v)))
    raise KeyError(node)


def _hardware_core(node: str, v: dict, run, trial: dict | None, source):
    from nms_nodes.graph import hardware as hw
    if trial is None:
        raise ValueError('a stick-perturbation run needs its trial')
    tr = hw.Trial.of(trial)
    if node == 'stick_servo':
        return hw.PerturbationStickCore(stick_params(v), run, tr, v['force_sensor_noise_Nm'])
    if node == 'arm_plant':
        return hw.HwArmCore(arm_params(v), run, tr)
    if node == 'nms_controller':
        return hw.HoldSubjectCore(hold_subject(v), run, tr)
    if node == 'emg_acquisition':
        return hw.EmgCore(source, int(round(v['raw_rate_hz'] / v['rate_hz'])), run, tr,
                          slice_s=v['score_slice_s'], tau_s=v['score_tau_s'],
                          full_v=v['score_full_V'])
    raise KeyError(node)


def _limb_core(node: str, v: dict, run, source):
    from nms_nodes.graph import virtual_limb as vl
    from nms_nodes.node_params import limb_setup, limb_subject
    setup = limb_setup(v, run.seed)
    if node == 'virtual_limb_task':
        return vl.LimbTaskCore(setup, run)
    if node == 'nms_controller':
        return vl.LimbSubjectCore(setup, limb_subject(v), run)
    if node == 'emg_acquisition':
        return vl.LimbEmgCore(setup, run, subject=limb_subject(v),
                              source=None if v['source'] == 'model' else source)
    raise KeyError(node)


def message_blocks(node_params: dict, max_block: int) -> dict[str, int]:
    """Records per message by topic for a run (see ``roll_tracking.block_sizes``)."""
    return rt.block_sizes(node_params['nms_controller']['dt_n'],
                          node_params['pilot_display']['dt_p'],
                          1.0 / node_params['stick_servo']['rate_hz'], max_block)


def reference_simulation(node_params: dict, n_ticks: int, seed: int,
                         max_block: int = 1, trial: dict | None = None) -> dict:
    """In-process reference of a run from the nodes' own parameters (a manifest's
    ``config.node_parameters``), with the records delivered in the graph's blocks; a
    stick-perturbation run also needs its ``trial`` (the manifest's)."""
    if node_params['stick_servo'].get('experiment') == 'hardware_perturbation':
        return _reference_hardware(node_params, n_ticks, seed, max_block, trial)
    cores = rt.Cores(*(make_core(n, node_params[n], n_ticks, seed) for n in CORE_NODES))
    return rt.simulate(cores, message_blocks(node_params, max_block))


def _reference_hardware(node_params: dict, n_ticks: int, seed: int, max_block: int,
                        trial: dict | None) -> dict:
    from nms_msgs_py import HW_CORE_NODES
    from nms_nodes.emg_sources import make_source
    from nms_nodes.graph import hardware as hw
    from nms_nodes.node_params import emg_source_args
    e = node_params['emg_acquisition']
    source = make_source(*emg_source_args(e)[:1], **emg_source_args(e)[1])
    source.open()
    try:
        cores = {n: make_core(n, node_params[n], n_ticks, seed, trial, source)
                 for n in HW_CORE_NODES}
        ratio = int(round(e['raw_rate_hz'] / e['rate_hz']))
        return hw.simulate_graph(cores, hw.block_sizes(max_block, ratio),
                                 hw.planned_records(n_ticks, ratio))
    finally:
        source.close()
