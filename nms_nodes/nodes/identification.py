"""``identification``: the offline identification as an rclpy node.

Given bag paths (parameter ``bags``) it runs the same analysis as ``nms identify
roll-tracking`` (``free``, ``criterion``, ``variance``, ``subject``, ``bias_correction`` as
its options), writes ``out`` (results.json) and publishes the results as JSON on
``/nms/identification/result`` (transient local, so a late subscriber still gets them), or
``{"error": "<one line>"}``. It exits after publishing unless ``keep_alive`` is true, with
code 0, 2 (the input cannot be identified) or 1.
"""

import json
import sys

from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

from nms_nodes.nodes.process import run

__all__ = ['IdentificationNode', 'main', 'RESULT_TOPIC']

RESULT_TOPIC = '/nms/identification/result'


class IdentificationNode(Node):
    NODE = 'identification'

    def __init__(self):
        super().__init__(self.NODE)
        d = {
            'bags': (ParameterType.PARAMETER_STRING_ARRAY, ['none'], 'bags or directories'),
            'out': (ParameterType.PARAMETER_STRING, 'results.json', 'results file'),
            'free': (ParameterType.PARAMETER_STRING_ARRAY,
                     ['K_p', 'dt_p', 'K_n', 'tau_nI', 'K_f'], 'free parameters'),
            'criterion': (ParameterType.PARAMETER_STRING, 'spec', 'fit criterion: spec (SPEC '
                          "A6's J), ml (likelihood of the stick responses) or whittle "
                          '(all-bin likelihood, the remnant fitted too)'),
            'bandwidth': (ParameterType.PARAMETER_DOUBLE, 20.0, 'whittle: top of the band '
                          'of remnant-only bins, rad/s'),
            'remnant_family': (ParameterType.PARAMETER_STRING, 'first-order', 'whittle: the '
                               'remnant spectrum fitted, first-order or lowpass'),
            'variance': (ParameterType.PARAMETER_STRING, 'auto', 'variance of the estimates: '
                         'auto, runs, noise or pooled (as nms identify --variance)'),
            'subject': (ParameterType.PARAMETER_STRING, '', 'subject YAML with the fixed '
                        '(hardware) values; empty: the subject the runs were recorded with'),
            'bias_correction': (ParameterType.PARAMETER_BOOL, True, 'compare the model as '
                                'seen by the estimator (false: the closed form itself)'),
            'keep_alive': (ParameterType.PARAMETER_BOOL, False, 'stay up after publishing'),
        }
        for key, (typ, default, doc) in d.items():
            self.declare_parameter(key, default, ParameterDescriptor(
                type=typ, description=doc, read_only=True))
        qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pub = self.create_publisher(String, RESULT_TOPIC, qos)
        self.finished = False
        self.exit_code = 0
        self.timer = self.create_timer(0.1, self._run)

    def _run(self):
        self.timer.cancel()
        from nms_nodes.errors import NmsError
        from nms_nodes.identify import clean_json, run_identify
        p = {k: self.get_parameter(k).value
             for k in ('bags', 'out', 'free', 'criterion', 'variance', 'subject',
                       'bias_correction', 'keep_alive', 'bandwidth', 'remnant_family')}
        try:
            results = run_identify(list(p['bags']), p['out'], free=tuple(p['free']),
                                   criterion=p['criterion'], variance=p['variance'],
                                   subject_file=p['subject'] or None,
                                   bias_correction=p['bias_correction'],
                                   bandwidth=p['bandwidth'],
                                   remnant_family=p['remnant_family'],
                                   echo=lambda s: self.get_logger().info(s))
            body = results[0] if len(results) == 1 else results
        except Exception as exc:  # reported as one line, like the CLI
            why = (str(exc).splitlines() or [type(exc).__name__])[0]
            self.get_logger().error(f'identification failed: {why}')
            body = {'error': why}
            # a user's error: its code (2, as the CLI); anything else is a failure (1)
            self.exit_code = exc.exit_code if isinstance(exc, NmsError) else 1
        self.pub.publish(String(data=json.dumps(clean_json(body))))
        if not p['keep_alive']:
            # serve the transient-local result to late subscribers for a moment, then exit
            self.linger = self.create_timer(1.0, self._stop)

    def _stop(self):
        self.finished = True


def main(args=None):
    sys.exit(run(IdentificationNode, args))


if __name__ == '__main__':
    main()
