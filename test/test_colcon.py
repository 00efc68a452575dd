"""``colcon build`` of the package gives the standard ament_python install layout, and a node
started from it as ``ros2 run`` starts it (the install's executable, its setup environment)
comes up on the graph. Skipped where colcon is not installed (``.ci/run`` installs
colcon-common-extensions into the venv)."""

import importlib.util
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import time

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = 'nms_nodes'
SOURCES = ('setup.py', 'setup.cfg', 'package.xml', 'requirements.txt', 'resource', 'config',
           'nms_nodes', 'nms_msgs_py')
NODES = ('stick_servo', 'arm_plant', 'nms_controller', 'pilot_display', 'emg_acquisition',
         'recorder', 'identification', 'nms')

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec('colcon_core') is None,
    reason='colcon is not installed in this Python (pip install '
           'colcon-common-extensions, as .ci/run does)')


@pytest.fixture(scope='module')
def install(tmp_path_factory):
    """The package's sources copied into a colcon workspace and built; the install base."""
    ws = tmp_path_factory.mktemp('ws')
    src = ws / 'src' / PKG
    src.mkdir(parents=True)
    for name in SOURCES:
        p = ROOT / name
        if p.is_dir():
            shutil.copytree(p, src / name, ignore=shutil.ignore_patterns('__pycache__'))
        else:
            shutil.copy2(p, src / name)
    res = subprocess.run(
        [sys.executable, '-c', 'import sys; from colcon_core.command import main; '
         'sys.exit(main())', 'build', '--base-paths', 'src', '--event-handlers',
         'console_direct-'], cwd=ws, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr + res.stdout
    return ws / 'install'


def setup_env(install: Path, domain_id: int) -> dict:
    """The environment after ``source install/setup.bash`` (as ros2 run needs it)."""
    out = subprocess.run(['bash', '-c', f'source {install}/setup.bash && env -0'],
                         capture_output=True, timeout=60, check=True).stdout
    env = dict(line.split('=', 1) for line in out.decode().split('\0') if '=' in line)
    env.update(ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    return env


def test_install_layout(install):
    """Every node an executable in lib/<pkg>/, the ament index entry, package.xml and the
    configuration files in share/<pkg>/; the modules installed in the install's
    site-packages."""
    pkg = install / PKG
    for node in NODES:
        exe = pkg / 'lib' / PKG / node
        assert exe.is_file() and os.access(exe, os.X_OK), node
    assert (pkg / 'share' / 'ament_index' / 'resource_index' / 'packages' / PKG).is_file()
    assert (pkg / 'share' / PKG / 'package.xml').is_file()
    for sub in ('experiments', 'subjects', 'limb_subjects'):
        shipped = sorted(p.name for p in (ROOT / 'config' / sub).glob('*.yaml'))
        got = sorted(p.name for p in (pkg / 'share' / PKG / 'config' / sub).glob('*.yaml'))
        assert got == shipped and got, sub
    site = list(pkg.glob('lib/python3*/site-packages'))
    assert len(site) == 1 and (site[0] / PKG / 'nodes' / 'stick_servo.py').is_file()
    assert (site[0] / 'nms_msgs_py' / 'contract.py').is_file()


@pytest.mark.ros
def test_node_started_from_the_install_comes_up(install, domain_id):
    """``install/nms_nodes/lib/nms_nodes/stick_servo --ros-args -p ...`` in the install's
    setup environment: its modules are the install's, and the node appears on the graph
    with the parameter given; SIGINT ends it cleanly."""
    from rcl_interfaces.srv import GetParameters
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    env = setup_env(install, domain_id)
    exe = install / PKG / 'lib' / PKG / 'stick_servo'
    # from the workspace, as a user would (the source tree is not on the path there)
    where = subprocess.run([sys.executable, '-c', 'import nms_nodes; print(nms_nodes.__file__)'],
                           env=env, cwd=install.parent, capture_output=True, text=True,
                           timeout=60, check=True)
    assert where.stdout.strip().startswith(str(install / PKG / 'lib')), where.stdout
    proc = subprocess.Popen([str(exe), '--ros-args', '-p', 'lockstep_watchdog_s:=7.5'],
                            env=env, cwd=install.parent, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    node = Node('nms_test_colcon', context=ctx)
    try:
        end = time.monotonic() + 30.0
        while '/stick_servo' not in ['/' + n for n in node.get_node_names()]:
            assert proc.poll() is None, proc.stdout.read()
            assert time.monotonic() < end, 'stick_servo did not come up in 30 s'
            time.sleep(0.1)  # the graph is updated by DDS threads: polled, no spin needed
        client = node.create_client(GetParameters, '/stick_servo/get_parameters')
        assert client.wait_for_service(timeout_sec=20.0)
        fut = client.call_async(GetParameters.Request(names=['lockstep_watchdog_s']))
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        ex.spin_until_future_complete(fut, timeout_sec=20.0)
        assert fut.done() and fut.result().values[0].double_value == 7.5
        ex.remove_node(node)
        ex.shutdown()
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, proc.stdout.read()
