"""Tools around the node that are not the node: the end-to-end demo runner (`gem_tools.demo`,
``python -m gem_tools.demo``) and the process harness that starts gem_node and probes its graph for tests,
benchmarks and the demo (`gem_tools.harness`). They may import gem_ros and bags; nothing in gem_ros imports
them."""
