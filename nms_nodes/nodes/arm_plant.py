"""``arm_plant``: see :mod:`nms_nodes.graph.roll_tracking` for the model it runs."""

from nms_nodes.nodes.core_node import core_node

__all__ = ['ArmPlantNode', 'main']

ArmPlantNode, main = core_node('arm_plant')

if __name__ == '__main__':
    main()
