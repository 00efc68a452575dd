"""Which nodes share a process (nms_nodes.orchestrator.processes.process_groups, spawn): a
person's joystick runs in the stick servo's process, on one host, so that the device is
read in the stick's own loop; everything else, one process per node."""

import subprocess

from nms_nodes.nodes.process import node_class, PROCESS_NODES_ENV
from nms_nodes.nodes.joystick import JoystickNode
from nms_nodes.orchestrator.processes import process_groups, spawn


def test_the_joystick_is_a_guest_of_the_stick_on_one_host_only():
    names = ['stick_servo', 'joystick', 'pilot_display', 'display', 'recorder']
    assert process_groups(names) == {'stick_servo': ['stick_servo', 'joystick'],
                                     'pilot_display': ['pilot_display'],
                                     'display': ['display'], 'recorder': ['recorder']}
    # on two hosts: two processes (each reads what it can reach)
    apart = process_groups(['stick_servo', 'joystick', 'recorder'],
                           {'joystick': 'ssh:lab@pilot-pc'})
    assert apart == {n: [n] for n in ('stick_servo', 'joystick', 'recorder')}
    together = process_groups(['stick_servo', 'joystick'],
                              {'joystick': 'ssh:lab@rig', 'stick_servo': 'ssh:lab@rig'})
    assert together == {'stick_servo': ['stick_servo', 'joystick']}
    model = ['stick_servo', 'arm_plant', 'nms_controller', 'pilot_display', 'recorder']
    assert process_groups(model) == {n: [n] for n in model}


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
    procs = spawn(tmp_path, ['stick_servo', 'joystick', 'recorder'], {}, {}, 'e1')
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
