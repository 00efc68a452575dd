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
        self.source = None
        v = self.values
        if not (v['experiment'] == 'virtual_limb' and v['source'] == 'model'):
            # (the virtual-limb model subject's EMG is synthesised in its core)
            kind, args = emg_source_args(v)
            self.source = make_source(kind, **args)
            self.source.open()

    def input_topics(self) -> list:
        if self.values['source'] == 'model':
            return super().input_topics()
        # a real source (an amplifier, a replay) is paced by the graph's pace-maker
        return [self.graph.topic(self.graph.pace_topic)]

    def core_kw(self) -> dict:
        return {'source': self.source}

    def done_stats(self) -> dict:
        info = self.source.info() if self.source is not None else {'kind': 'model'}
        return {**super().done_stats(), 'source': info}

    def destroy_node(self):
        if self.source is not None:
            self.source.close()
        super().destroy_node()


def main(args=None):
    sys.exit(run(EmgAcquisitionNode, args))


if __name__ == '__main__':
    main()
