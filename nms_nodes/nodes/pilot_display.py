"""``pilot_display``: see :mod:`nms_nodes.graph.roll_tracking` for the model it runs."""

from nms_nodes.nodes.core_node import core_node

__all__ = ['PilotDisplayNode', 'main']

PilotDisplayNode, main = core_node('pilot_display')

if __name__ == '__main__':
    main()
