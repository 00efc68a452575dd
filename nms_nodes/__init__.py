"""nms: human-in-the-loop neuromuscular experiments on ROS 2 Jazzy.

Layers (no ROS import below ``nodes``):
- ``nms_nodes.science``: models, signals, estimators, reference simulations (numpy only);
- ``nms_nodes.config``: experiment/subject YAML, validated;
- ``nms_nodes.nodes``: thin rclpy nodes, one process each;
- ``nms_nodes.orchestrator``, ``nms_nodes.bag``, ``nms_nodes.cli``: running and analysing.
"""

__version__ = '0.1.0'
