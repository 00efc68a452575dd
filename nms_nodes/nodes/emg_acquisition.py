"""``emg_acquisition``: surface EMG in (a model subject, an LSL amplifier stream, or a bag),
raw blocks, the online envelope and the subject's error bar out (SPEC A5).

The source (``source`` parameter, :mod:`nms_nodes.emg_sources`) is opened when the node
starts: a missing stream or bag ends the process with one line and exit 2, before any run.
Per servo tick the core (:class:`nms_nodes.graph.hardware.EmgCore`) takes the tick's raw
samples from the source: a model subject's are synthesised from its activation (the node
is fed ``/nms/subject/state``); a real amplifier's and a replay's are paced by the stick's
ticks (``/nms/stick/state``).
"""

from __future__ import annotations

import sys

from nms_nodes.emg_sources import make_source
from nms_nodes.node_params import emg_source_args
from nms_nodes.nodes.core_node import CoreNode
from nms_nodes.nodes.process import run

__all__ = ['EmgAcquisitionNode', 'main']


class EmgAcquisitionNode(CoreNode):
    NODE = 'emg_acquisition'

    def __init__(self, **kw):
        super().__init__(**kw)
        kind, args = emg_source_args(self.values)
        self.source = make_source(kind, **args)
        self.source.open()

    def input_topics(self) -> list:
        name = '/nms/subject/state' if self.values['source'] == 'model' else '/nms/stick/state'
        return [self.graph.topic(name)]

    def core_kw(self) -> dict:
        return {'source': self.source}

    def done_stats(self) -> dict:
        return {**super().done_stats(), 'source': self.source.info()}

    def destroy_node(self):
        self.source.close()
        super().destroy_node()


def main(args=None):
    sys.exit(run(EmgAcquisitionNode, args))


if __name__ == '__main__':
    main()
