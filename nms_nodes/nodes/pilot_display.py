"""``pilot_display``: see :mod:`nms_nodes.graph.roll_tracking` for the model it runs."""

import sys

from nms_nodes.nodes.core_node import CoreNode
from nms_nodes.nodes.process import run

__all__ = ['main', 'PilotDisplayNode']


class PilotDisplayNode(CoreNode):
    NODE = 'pilot_display'


def main(args=None):
    sys.exit(run(PilotDisplayNode, args))


if __name__ == '__main__':
    main()
