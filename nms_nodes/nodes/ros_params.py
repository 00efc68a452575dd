"""Node parameters declared from :mod:`nms_nodes.node_params` with descriptors."""

from __future__ import annotations

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType)

from nms_nodes import node_params as NP

__all__ = ['declare', 'declare_validated', 'descriptor']

_TYPES = {
    'double': ParameterType.PARAMETER_DOUBLE, 'int': ParameterType.PARAMETER_INTEGER,
    'bool': ParameterType.PARAMETER_BOOL, 'string': ParameterType.PARAMETER_STRING,
    'double[]': ParameterType.PARAMETER_DOUBLE_ARRAY,
    'int[]': ParameterType.PARAMETER_INTEGER_ARRAY,
    'string[]': ParameterType.PARAMETER_STRING_ARRAY,
}


def descriptor(spec: NP.Spec) -> ParameterDescriptor:
    d = ParameterDescriptor(type=_TYPES[spec.type], description=spec.doc, read_only=True)
    if spec.type == 'double' and spec.lo is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(spec.lo),
                                                     to_value=float(spec.hi), step=0.0)]
    elif spec.type == 'int' and spec.lo is not None:
        d.integer_range = [IntegerRange(from_value=int(spec.lo), to_value=int(spec.hi), step=1)]
    if spec.choices:
        d.additional_constraints = 'one of: ' + ', '.join(spec.choices)
    return d


def declare(node, key: str, default, spec: NP.Spec):
    """Declare one parameter with its descriptor and return its value (lists as lists)."""
    node.declare_parameter(key, default, descriptor=descriptor(spec))
    value = node.get_parameter(key).value
    return list(value) if isinstance(value, (list, tuple)) or hasattr(value, 'tolist') \
        else value


def declare_validated(node, name: str) -> dict:
    """Declare every parameter of node ``name`` (embedded defaults: the default experiment,
    so a node started on its own runs it) and return the values, validated as a whole."""
    from nms_nodes.config import default_node_parameters
    defaults = default_node_parameters()[name]
    values = {}
    for key, spec in NP.SPECS[name].items():
        values[key] = declare(node, key, defaults[key], spec)
    return NP.validate(name, values)
