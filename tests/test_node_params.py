"""gem_node parameters: the YAML defaults equal the declarations; bad values are refused with the reason,
in-process (validate) and as a real process (non-zero exit, reason on stderr); a checkpoint that does not
match the configuration stops start-up with a non-zero exit."""

from __future__ import annotations

import re
import subprocess
import sys
from dataclasses import replace

import pytest
import torch
import yaml

from gem_core.checkpoint import save_checkpoint
from gem_core.config import SMALL
from gem_core.model import GEM
from gem_tools.harness import REPO, private_domain_id, ros_env
from gem_ros.params import PARAMETERS, ParameterError, default_values, defaults_yaml, model_config, validate


YAML = REPO / "gem_ros" / "config" / "gem_node.yaml"


def _defaults() -> dict:
    return default_values()


def test_yaml_defaults_match_declarations():
    data = yaml.safe_load(YAML.read_text())["gem_node"]["ros__parameters"]
    assert list(data) == list(PARAMETERS)
    for name, spec in PARAMETERS.items():
        if name == "camera_extrinsics":
            assert data[name] == pytest.approx(spec.default, abs=1e-5)
        else:
            assert data[name] == spec.default and type(data[name]) is type(spec.default), name
    # generated text and parsed generated text are the same file
    assert yaml.safe_load(defaults_yaml())["gem_node"]["ros__parameters"].keys() == data.keys()


def test_yaml_is_the_generated_file():
    assert YAML.read_text() == defaults_yaml(), \
        "gem_ros/config/gem_node.yaml is stale: python -m gem_ros.params > gem_ros/config/gem_node.yaml"


def test_descriptions_hold_no_benchmark_figures():
    """Measurements behind a default belong in the README's "Speed and memory" (with the CPU), not here."""
    figure = re.compile(r"\d\s*(ms|MiB|MB|GiB|%)\b|\d(\.\d+)?x faster|->\s*\d")
    offenders = {name: spec.description for name, spec in PARAMETERS.items() if figure.search(spec.description)}
    assert not offenders, offenders


def test_declarations_carry_read_only_and_ranges():
    from rcl_interfaces.msg import ParameterDescriptor  # noqa: F401 - rclpy side only
    from gem_ros.param_declarations import descriptor

    preset = descriptor(PARAMETERS["preset"])
    assert preset.read_only and "read-only" in preset.description
    alpha = descriptor(PARAMETERS["splat_min_alpha"])
    assert not alpha.read_only
    assert (alpha.floating_point_range[0].from_value, alpha.floating_point_range[0].to_value) == (0.0, 0.5)
    markers = descriptor(PARAMETERS["max_markers"])
    assert (markers.integer_range[0].from_value, markers.integer_range[0].to_value) == (0, 100_000)
    assert descriptor(PARAMETERS["sync_tolerance"]).dynamic_typing  # doubles take -p name:=1


def test_defaults_validate_and_map_to_small():
    params = validate(_defaults())
    assert model_config(params) == SMALL
    assert params.horizons == (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)
    assert all(t.endswith("/image_raw/compressed") for t in params.camera_topics)


def test_overrides_map_into_model_config():
    params = validate({**_defaults(), "model_num_gaussians": 128, "model_image_size": [64, 112]})
    assert model_config(params) == replace(SMALL, num_gaussians=128, image_size=(64, 112))


@pytest.mark.parametrize("override, reason", [
    ({"horizons": [0.5, 3.5]}, "outside the model's forecast horizon"),
    ({"horizons": []}, "at least one"),
    ({"camera_topics": ["/a", "/b", "/c", "/d", "/e"]}, "must name 6 cameras"),
    ({"camera_info_topics": ["/a"] * 7}, "must name 6 cameras"),
    ({"image_transport": "theora"}, "image_transport"),
    ({"preset": "HUGE"}, "preset"),
    ({"device": "tpu"}, "device"),
    ({"sync_tolerance": -1.0}, "sync_tolerance"),
    ({"sync_tolerance": 0.3}, "half the keyframe spacing"),
    ({"min_probability": 1.5}, "min_probability"),
    ({"history_length": 1.0}, "shorter than the model's history"),
    ({"camera_extrinsics": [0.0] * 10}, "7 finite numbers per camera"),
    ({"inference_trigger": "sometimes"}, "inference_trigger"),
    ({"model_image_size": [8, 8]}, "model_image_size"),
    ({"output_grid": [0.0, 1.0]}, "output_grid"),
    ({"splat_backend": "gpu"}, "splat_backend"),
    ({"encoder_precision": "float16"}, "encoder_precision"),
    ({"splat_min_alpha": -0.1}, "splat_min_alpha"),
    ({"splat_min_alpha": 0.5}, "splat_min_alpha"),
    ({"python_switch_interval": 1.0}, "python_switch_interval"),
    ({"python_switch_interval": float("nan")}, "python_switch_interval"),
    ({"network_runtime": "onnx"}, "network_runtime"),
    ({"memory_trim_every": -1}, "memory_trim_every"),
    ({"query_timeout": 0.0}, "query_timeout"),
])
def test_bad_values_are_refused_with_the_reason(override, reason):
    with pytest.raises(ParameterError, match=reason):
        validate({**_defaults(), **override})


def _run_node(*ros_args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gem_ros.node", "--ros-args", *ros_args], cwd=str(REPO),
                          env=ros_env(private_domain_id()), capture_output=True, text=True, timeout=timeout)


def test_process_exits_non_zero_on_bad_parameters():
    res = _run_node("-p", "horizons:=[0.5, 3.5]")
    assert res.returncode == 2, res.stderr
    assert "parameter 'horizons' value 3.5 s is outside the model's forecast horizon" in res.stderr
    res = _run_node("-p", "camera_topics:=[/a, /b, /c, /d, /e]")
    assert res.returncode == 2, res.stderr
    assert "parameter 'camera_topics' must name 6 cameras" in res.stderr


def test_process_exits_non_zero_on_mismatching_checkpoint(tmp_path):
    other = replace(SMALL, num_gaussians=64, image_size=(64, 112))
    torch.manual_seed(0)
    path = save_checkpoint(tmp_path / "other.pt", GEM(other), other)
    res = _run_node("-p", f"checkpoint:={path}", "-p", "model_num_gaussians:=128", "-p", "model_image_size:=[64, 112]")
    assert res.returncode == 2, res.stderr
    assert str(path) in res.stderr and "num_gaussians" in res.stderr


def test_runtime_changes_are_validated_and_read_only_ones_refused():
    from gem_ros.params import RUNTIME_PARAMETERS, apply_runtime_changes

    params = validate(_defaults())
    changed = apply_runtime_changes(params, {"min_probability": 0.3, "lazy_publishing": False, "output_frame": "odom"})
    assert (changed.min_probability, changed.lazy_publishing, changed.output_frame) == (0.3, False, "odom")
    assert changed.preset == params.preset and changed.checkpoint == params.checkpoint
    with pytest.raises(ParameterError, match="'preset' is read-only"):
        apply_runtime_changes(params, {"preset": "PAPER"})
    with pytest.raises(ParameterError, match="splat_min_alpha"):
        apply_runtime_changes(params, {"splat_min_alpha": 0.7})
    with pytest.raises(ParameterError, match="output_frame"):
        apply_runtime_changes(params, {"output_frame": "map"})
    assert set(RUNTIME_PARAMETERS) == {"min_probability", "splat_min_alpha", "max_markers", "publish_markers",
                                       "lazy_publishing", "output_frame"}
