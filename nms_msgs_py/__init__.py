"""The nms topic contract: names, wire types, QoS, units and field meaning of every topic.

Custom .msg packages cannot be built from PyPI, so every data topic carries a
``std_msgs/msg/Float64MultiArray`` whose ``layout.dim[0].label`` names a :class:`Layout`
(for example ``nms/stick_state/1``) and whose ``data`` holds the layout's fields in order.
Every record starts with ``tick`` (sample counter, exact in a double up to 2**53) and ``t``
(sample time in s, ``tick * dt``), so a lost or reordered message is detected from the tick.

A message holds one record (``dim = [(label, size, size)]``) or a block of ``n`` consecutive
records (``dim = [(label, n, n * size), ('field', size, size)]``, row-major);
:func:`nms_msgs_py.cdr.records` returns either as an ``(n, size)`` array and
:class:`nms_msgs_py.cdr.MultiArrayEncoder` writes them. Which topics go in blocks, and how
long, is decided per run (``nms_nodes.graph.roll_tracking.block_sizes``).

This module imports no ROS code: offline tools and tests use it with rclpy absent.
"""

from nms_msgs_py.contract import (
    ALL_DATA_TOPICS,
    ALL_NODE_NAMES,
    ARM_STATE,
    CONTROL_TOPIC,
    CONTROLLER_STATE,
    CORE_NODES,
    DATA_TOPICS,
    DISPLAY_FRAMES,
    DISPLAY_FRAMES_TOPIC,
    DISPLAY_STATE,
    EXPERIMENTER_TOPIC,
    graph_for,
    PERSON_INPUT,
    PERSON_INPUT_TOPIC,
    PersonRole,
    EMG_ENVELOPE,
    EMG_RAW,
    EMG_SLOTS,
    estop_socket,
    ESTOP_TOPIC,
    EXPORT_COLUMNS,
    export_columns,
    Field,
    GRAPHS,
    GraphSpec,
    HW_CORE_NODES,
    HW_EXPORT_COLUMNS,
    HW_TOPICS,
    Layout,
    LAYOUTS,
    LIMB_ACTUATORS,
    LIMB_CORE_NODES,
    LIMB_DECIMATION,
    LIMB_EMG_ADC,
    LIMB_KINDS,
    LIMB_PHASES,
    LIMB_SUBJECT_STATE,
    LIMB_TASK_STATE,
    LIMB_TOPICS,
    LOCKSTEP_WINDOW,
    LOOP_NODES,
    NODE_NAMES,
    PERTURBATION_STATE,
    PILOT_COMMAND,
    QosSpec,
    RECORDER_PROGRESS_TOPIC,
    STATUS_TOPIC,
    STICK_STATE,
    SUBJECT_STATE,
    Topic,
    topic_by_name,
    TOPICS,
    VIEWER_QOS,
)

__all__ = [
    'ALL_DATA_TOPICS',
    'ALL_NODE_NAMES',
    'ARM_STATE',
    'CONTROL_TOPIC',
    'CONTROLLER_STATE',
    'CORE_NODES',
    'DATA_TOPICS',
    'DISPLAY_FRAMES',
    'DISPLAY_FRAMES_TOPIC',
    'EXPERIMENTER_TOPIC',
    'graph_for',
    'PERSON_INPUT',
    'PERSON_INPUT_TOPIC',
    'PersonRole',
    'DISPLAY_STATE',
    'EMG_ENVELOPE',
    'EMG_RAW',
    'EMG_SLOTS',
    'estop_socket',
    'ESTOP_TOPIC',
    'EXPORT_COLUMNS',
    'export_columns',
    'Field',
    'from_data',
    'GRAPHS',
    'GraphSpec',
    'HW_CORE_NODES',
    'HW_EXPORT_COLUMNS',
    'HW_TOPICS',
    'Layout',
    'LAYOUTS',
    'LIMB_ACTUATORS',
    'LIMB_CORE_NODES',
    'LIMB_DECIMATION',
    'LIMB_EMG_ADC',
    'LIMB_KINDS',
    'LIMB_PHASES',
    'LIMB_SUBJECT_STATE',
    'LIMB_TASK_STATE',
    'LIMB_TOPICS',
    'LOCKSTEP_WINDOW',
    'LOOP_NODES',
    'NODE_NAMES',
    'PERTURBATION_STATE',
    'PILOT_COMMAND',
    'QosSpec',
    'RECORDER_PROGRESS_TOPIC',
    'records_to_arrays',
    'STATUS_TOPIC',
    'STICK_STATE',
    'SUBJECT_STATE',
    'to_data',
    'Topic',
    'topic_by_name',
    'TOPICS',
    'VIEWER_QOS',
]


def __getattr__(name):
    # the converters need numpy: loaded on first use, so that the contract alone (e.g. the
    # e-stop client's, whose start-up counts) imports fast
    if name in ('from_data', 'records_to_arrays', 'to_data'):
        from nms_msgs_py import convert
        return getattr(convert, name)
    raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
