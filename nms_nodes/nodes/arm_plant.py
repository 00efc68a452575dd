"""``arm_plant``: see :mod:`nms_nodes.graph.roll_tracking` for the model it runs."""

import sys

from nms_nodes.nodes.core_node import CoreNode
from nms_nodes.nodes.process import run

__all__ = ['ArmPlantNode', 'main']


class ArmPlantNode(CoreNode):
    NODE = 'arm_plant'


def main(args=None):
    sys.exit(run(ArmPlantNode, args))


if __name__ == '__main__':
    main()
