"""ament_python package for nms: nodes, the topic contract and the user CLI."""

from glob import glob
import os

from setuptools import find_packages, setup

package_name = 'nms_nodes'


def _requirements():
    here = os.path.dirname(os.path.abspath(__file__))
    with open(os.path.join(here, 'requirements.txt')) as f:
        return [ln.strip() for ln in f if ln.strip() and not ln.startswith('#')]


setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(include=[package_name, package_name + '.*', 'nms_msgs_py']),
    package_data={package_name: ['py.typed', 'web/static/*'], 'nms_msgs_py': ['py.typed']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config/experiments', glob('config/experiments/*.yaml')),
        ('share/' + package_name + '/config/subjects', glob('config/subjects/*.yaml')),
        ('share/' + package_name + '/config/limb_subjects', glob('config/limb_subjects/*.yaml')),
    ],
    install_requires=_requirements(),
    # ruff and mypy run as tests (test/test_lint.py), so the one test command covers them
    extras_require={'test': ['pytest==9.2.0', 'hypothesis==6.155.2', 'ruff==0.17.7',
                             'mypy==2.4.1', 'pytest-rerunfailures==16.1',
                             'pytest-timeout==2.4.0']},
    zip_safe=True,
    maintainer='nms maintainers',
    maintainer_email='maintainers@users.noreply.nms.example',
    description='Human-in-the-loop neuromuscular experiments on ROS 2 Jazzy',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'stick_servo = nms_nodes.nodes.stick_servo:main',
            'arm_plant = nms_nodes.nodes.arm_plant:main',
            'nms_controller = nms_nodes.nodes.nms_controller:main',
            'pilot_display = nms_nodes.nodes.pilot_display:main',
            'emg_acquisition = nms_nodes.nodes.emg_acquisition:main',
            'virtual_limb_task = nms_nodes.nodes.virtual_limb_task:main',
            'joystick = nms_nodes.nodes.joystick:main',
            'display = nms_nodes.nodes.display:main',
            'recorder = nms_nodes.nodes.recorder:main',
            'identification = nms_nodes.nodes.identification:main',
            'nms = nms_nodes.cli:entry',
        ],
    },
)
