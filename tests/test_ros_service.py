"""Foundation test on the real graph: a freshly started gem_node answers its query service with
success = false and "no world yet" before it has received any input."""

from __future__ import annotations

from gem_msgs.srv import QueryOccupancy

from gem_tools.harness import TINY_MODEL_ARGS, GraphProbe, NodeProcess, private_domain_id


def test_service_answers_no_world_yet_before_any_input():
    domain = private_domain_id()
    with NodeProcess(domain, TINY_MODEL_ARGS) as node, GraphProbe(domain) as probe:
        request = QueryOccupancy.Request(time_from_observation=1.0)
        try:
            response = probe.call(QueryOccupancy, "/gem_node/query_occupancy", request, timeout=40.0)
        except TimeoutError as exc:
            raise AssertionError(f"{exc}; node output:\n{node.output()}") from None
        assert response.success is False
        assert "no world yet" in response.message
        assert response.occupancy.width == 0
        assert node.proc.poll() is None, node.output()
    assert node.proc.returncode == 0, f"gem_node did not shut down cleanly on SIGINT (rc {node.proc.returncode})"
