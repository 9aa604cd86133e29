"""gem_node's parameters declared to rclpy: :data:`gem_ros.params.PARAMETERS` (the one list, ROS-free) as
``declare_parameter`` calls with their ParameterDescriptor (description, read-only, range), then read back and
validated by :func:`gem_ros.params.validate`."""

from __future__ import annotations

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node
from rclpy.parameter import Parameter

from gem_ros.params import (PARAMETERS, READ_ONLY_REASON, NodeParams, ParameterError, ParameterSpec,
                            ParameterValue, coerce_value, validate)


def parameter_type(default: ParameterValue) -> Parameter.Type:
    """The rclpy type of a parameter, from its default."""
    if isinstance(default, bool):
        return Parameter.Type.BOOL
    if isinstance(default, int):
        return Parameter.Type.INTEGER
    if isinstance(default, float):
        return Parameter.Type.DOUBLE
    if isinstance(default, str):
        return Parameter.Type.STRING
    if isinstance(default, list) and default and isinstance(default[0], str):
        return Parameter.Type.STRING_ARRAY
    if isinstance(default, list) and default and isinstance(default[0], int) and not isinstance(default[0], bool):
        return Parameter.Type.INTEGER_ARRAY
    return Parameter.Type.DOUBLE_ARRAY


def descriptor(spec: ParameterSpec) -> ParameterDescriptor:
    """The descriptor of one parameter: read-only unless a run-time one (then with its range, if any).

    Doubles get dynamic typing so that integer overrides (``-p sync_tolerance:=1``) are accepted; the value is
    checked by gem_ros.params.coerce_value.
    """
    ptype = parameter_type(spec.default)
    out = ParameterDescriptor(
        description=spec.description if spec.runtime else f"{spec.description} ({READ_ONLY_REASON})",
        read_only=not spec.runtime, dynamic_typing=ptype in (Parameter.Type.DOUBLE, Parameter.Type.DOUBLE_ARRAY))
    if spec.value_range is not None and ptype == Parameter.Type.INTEGER:
        lo, hi = spec.value_range
        out.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
    elif spec.value_range is not None:
        lo, hi = spec.value_range
        out.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
    return out


def declare_node_params(node: Node) -> NodeParams:
    """Declare every parameter on ``node`` (with descriptors), read and validate them.

    Raises:
        ParameterError: a value the node cannot run with, naming the parameter.
    """
    values: dict[str, object] = {}
    for name, spec in PARAMETERS.items():
        try:
            param = node.declare_parameter(name, spec.default, descriptor(spec))
        except Exception as exc:  # rclpy raises several types (InvalidParameterTypeException, ...)
            raise ParameterError(f"parameter '{name}': {exc}") from exc
        values[name] = coerce_value(name, param.value, spec.default)
    return validate(values)


__all__ = ["declare_node_params", "descriptor", "parameter_type"]
