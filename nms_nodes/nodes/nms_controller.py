"""``nms_controller``: see :mod:`nms_nodes.graph.roll_tracking` for the model it runs."""

from nms_nodes.nodes.core_node import core_node

__all__ = ['NmsControllerNode', 'main']

NmsControllerNode, main = core_node('nms_controller')

if __name__ == '__main__':
    main()
