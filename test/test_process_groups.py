"""Which nodes share a process (nms_nodes.orchestrator.processes.loop_guests,
process_groups, spawn): the nodes the stick's loop closes through (a person's joystick; a
model subject's arm, controller and pilot) run in the stick servo's process, on one host, so
that the loop closes in the stick's own tick, in real time and in lock-step; everything
else, and everything with ``process_layout: apart``, one process per node."""

import subprocess

from nms_nodes.nodes.process import node_class, PROCESS_NODES_ENV
from nms_nodes.nodes.joystick import JoystickNode
from nms_msgs_py.contract import graph_for
from nms_nodes.orchestrator.processes import loop_guests, process_groups, spawn

JOY = {'joystick': 'stick_servo'}


def test_the_loop_partners_are_the_nodes_another_core_waits_on_but_the_stick():
    assert loop_guests(graph_for('roll_tracking', True, True)) == JOY
    assert loop_guests(graph_for('hardware_perturbation', True, True)) == JOY
    model = {n: 'stick_servo' for n in ('arm_plant', 'nms_controller', 'pilot_display')}
    assert loop_guests(graph_for('roll_tracking')) == model
    # the stick-perturbation EMG node feeds no core (the recorder and the display only)
    assert loop_guests(graph_for('hardware_perturbation')) == {
        'arm_plant': 'stick_servo', 'nms_controller': 'stick_servo'}
    # the virtual limb's pace-maker is the task, not a stick; apart: none
    assert loop_guests(graph_for('virtual_limb')) == {}
    assert loop_guests(graph_for('roll_tracking', True), 'apart') == {}


def test_the_guests_share_the_stick_s_process_on_one_host_only():
    names = ['stick_servo', 'joystick', 'pilot_display', 'display', 'recorder']
    assert process_groups(names, None, JOY) == {'stick_servo': ['stick_servo', 'joystick'],
                                     'pilot_display': ['pilot_display'],
                                     'display': ['display'], 'recorder': ['recorder']}
    # on two hosts: two processes (each reads what it can reach)
    apart = process_groups(['stick_servo', 'joystick', 'recorder'],
                           {'joystick': 'ssh:lab@pilot-pc'}, JOY)
    assert apart == {n: [n] for n in ('stick_servo', 'joystick', 'recorder')}
    together = process_groups(['stick_servo', 'joystick'],
                              {'joystick': 'ssh:lab@rig', 'stick_servo': 'ssh:lab@rig'}, JOY)
    assert together == {'stick_servo': ['stick_servo', 'joystick']}
    model = ['stick_servo', 'arm_plant', 'nms_controller', 'pilot_display', 'recorder']
    assert process_groups(model) == {n: [n] for n in model}
    guests = loop_guests(graph_for('roll_tracking'))
    assert process_groups(model, None, guests) == {'stick_servo': model[:4],
                                                   'recorder': ['recorder']}
    # the arm on another host: it and the nodes there run apart, the rest with the stick
    split = process_groups(model, {'arm_plant': 'netns:rig'}, guests)
    assert split == {'stick_servo': ['stick_servo', 'nms_controller', 'pilot_display'],
                     'arm_plant': ['arm_plant'], 'recorder': ['recorder']}


def test_spawn_starts_one_process_for_the_stick_and_its_guest(tmp_path, monkeypatch):
    """One process, both nodes' parameter files, the list of its nodes in its environment;
    both nodes' Procs share it and its log."""
    started = []

    class Popen:
        def __init__(self, argv, env, **kw):
            started.append((argv, env))
            self.pid = 100 + len(started)
    monkeypatch.setattr(subprocess, 'Popen', Popen)
    (tmp_path / 'params').mkdir()
    (tmp_path / 'logs').mkdir()
    procs = spawn(tmp_path, ['stick_servo', 'joystick', 'recorder'], {}, {}, 'e1', None, JOY)
    assert list(procs) == ['stick_servo', 'joystick', 'recorder']
    (stick, stick_env), (rec, rec_env) = started
    assert stick[stick.index('-m') + 1] == 'nms_nodes.nodes.stick_servo'
    files = [stick[i + 1] for i, a in enumerate(stick) if a == '--params-file']
    assert files == [str(tmp_path / 'params' / f'{n}.yaml') for n in ('stick_servo',
                                                                       'joystick')]
    assert stick_env[PROCESS_NODES_ENV] == 'stick_servo,joystick'
    assert PROCESS_NODES_ENV not in rec_env
    assert procs['joystick'].popen is procs['stick_servo'].popen
    assert procs['joystick'].log == procs['stick_servo'].log
    assert node_class('joystick') is JoystickNode
