"""``virtual_limb_task``: Study B's virtual limb (SPEC B1-B4) at 75 Hz: the EMG calibration,
the trial logic, the plant with either actuator (swapped per trial), the display state.

The frame loop is paced by the EMG: frame k+1's state goes out when frame k's ADC sample
(``/nms/emg/adc``) has arrived, in lock-step (a model subject) as fast as the loop runs,
with a person at the amplifier's rate. The session ends with an ``end`` record. Stopped
from outside (an EMG stream lost, an abort), the task voids the trial, holds the limb (the
safe state) and records both before it ends the run. See
:mod:`nms_nodes.graph.virtual_limb` for the model.
"""

from __future__ import annotations

import sys

from nms_nodes.nodes.core_node import CoreNode
from nms_nodes.nodes.process import run

__all__ = ['main', 'VirtualLimbTaskNode']


class VirtualLimbTaskNode(CoreNode):
    NODE = 'virtual_limb_task'

    def stop_run(self, cmd: dict):
        core = self.core
        if core is not None and not core.done and self.state == 'running':
            reason = f'stopped: {cmd.get("reason") or "by the orchestrator"}'
            self.emit(core.stop(reason))
        super().stop_run(cmd)


def main(args=None):
    sys.exit(run(VirtualLimbTaskNode, args))


if __name__ == '__main__':
    main()
