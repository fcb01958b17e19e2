"""rcl_interfaces parameter services from a plain rclpy client node."""

from __future__ import annotations

from typing import Any


def rclpy_call(node: Any, client: Any, request: Any, timeout: float = 20.0) -> Any:
    import rclpy

    assert client.wait_for_service(timeout_sec=timeout), client.srv_name
    fut = client.call_async(request)
    rclpy.spin_until_future_complete(node, fut, timeout_sec=timeout)
    assert fut.done(), client.srv_name
    return fut.result()


def set_parameter(node: Any, target: str, name: str, value: Any) -> tuple[bool, str]:
    """SetParameters from a plain rclpy client: (successful, reason)."""
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    cli = node.create_client(SetParameters, f'{target}/set_parameters')
    req = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
    r = rclpy_call(node, cli, req).results[0]
    node.destroy_client(cli)
    return bool(r.successful), r.reason


def describe_parameters(node: Any, target: str, names: list[str]) -> dict[str, Any]:
    from rcl_interfaces.srv import DescribeParameters

    cli = node.create_client(DescribeParameters, f'{target}/describe_parameters')
    r = rclpy_call(node, cli, DescribeParameters.Request(names=names))
    node.destroy_client(cli)
    out = {}
    for d in r.descriptors:
        rng = list(d.floating_point_range) or list(d.integer_range)
        out[d.name] = {
            'read_only': bool(d.read_only),
            'type': int(d.type),
            'description': d.description,
            'range': [rng[0].from_value, rng[0].to_value] if rng else None,
        }
    return out
