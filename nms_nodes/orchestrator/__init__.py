"""The orchestrator: runs experiments through the node graph (replaces launch files).

- :mod:`.experiment`: the run protocol and supervision (:class:`Orchestrator`);
- :mod:`.processes`: the node processes and their environment;
- :mod:`.placement`: CPU placement; :mod:`.manifest`: the run manifest;
- :mod:`.progress`: progress on the console (the e-stop client: :mod:`nms_nodes.estop`).
"""

from nms_nodes.orchestrator.experiment import Orchestrator, run_experiment
from nms_nodes.orchestrator.processes import ros_env

__all__ = ['Orchestrator', 'ros_env', 'run_experiment']
