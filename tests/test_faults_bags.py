"""Untrusted bags (issue 18, item 5): gem-replay imports message types only through the typestore, a bag whose
every topic is skipped is an error (not a crash), and a truncated or corrupt bag gives one ``error:`` line
naming the bag, in gem-replay and in gem-bag-infer. Real files: a crafted MCAP bag, and damaged copies of
the sample bag."""

from __future__ import annotations

import random
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from bags.replay import message_class
from bags.typestore import is_known_msgtype
from gem_tools.harness import REPO, private_domain_id, ros_env

SAMPLE = REPO / "bags" / "sample" / "synth_sample"
ZEN = "Beautiful is better than ugly"


def run_tool(module: str, *args: str, timeout: float = 50.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *args], cwd=str(REPO), env=ros_env(private_domain_id()),
                          capture_output=True, text=True, timeout=timeout)


def error_line(proc: subprocess.CompletedProcess, tool: str) -> str:
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert lines, proc
    assert "Traceback" not in proc.stderr, proc.stderr
    errors = [ln for ln in lines if ln.startswith(f"{tool}: error:")]
    assert len(errors) == 1, proc.stderr
    return errors[0]


def zen_bag(tmp_path: Path) -> Path:
    """A bag whose one topic claims the type ``this/msg/Zen`` (``import this`` prints the Zen of Python)."""
    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(get_types_from_msg("string data", "this/msg/Zen"))
    path = tmp_path / "zen"
    with Writer(path, version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection("/zen", "this/msg/Zen", typestore=store)
        msg = store.types["this/msg/Zen"](data="hello")
        w.write(conn, 1_000_000_000, store.serialize_cdr(msg, "this/msg/Zen"))
    return path


def damaged_copy(tmp_path: Path, how: str) -> Path:
    bag = tmp_path / f"sample_{how}"
    shutil.copytree(SAMPLE, bag, symlinks=False)
    mcap = next(bag.glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    if how == "truncated":  # a copy cut short (disk full, interrupted transfer)
        data = data[: len(data) // 2]
    else:  # bytes flipped inside the compressed chunks
        rng = random.Random(1)
        for _ in range(200):
            j = rng.randrange(1000, len(data) - 2000)
            for k in range(j, j + 64):
                data[k] ^= 0xA5
    mcap.write_bytes(bytes(data))
    return bag


def test_only_typestore_types_are_imported() -> None:
    assert is_known_msgtype("sensor_msgs/msg/CompressedImage") and is_known_msgtype("gem_msgs/msg/GaussianWorld")
    for bad in ("this/msg/Zen", "os/msg/system", "sensor_msgs/msg/Nope", "a.b/msg/C", "../x/msg/Y", ""):
        assert not is_known_msgtype(bad), bad
        with pytest.raises(ImportError, match="not a message type of ROS 2 Jazzy or gem_msgs"):
            message_class(bad)
    assert "this" not in sys.modules  # nothing was imported on the way


def test_replay_of_a_bag_with_an_unknown_type(tmp_path: Path) -> None:
    bag = zen_bag(tmp_path)
    skipped = run_tool("bags.replay", str(bag), "--rate", "10")  # every topic skipped: an error, no KeyError
    assert skipped.returncode == 1, skipped
    line = error_line(skipped, "gem-replay")
    assert "nothing to play" in line and str(bag) in line and "this/msg/Zen" in line, line
    asked = run_tool("bags.replay", str(bag), "--topics", "/zen")
    assert asked.returncode == 1, asked
    assert "not a message type" in error_line(asked, "gem-replay")
    for proc in (skipped, asked):
        assert ZEN not in proc.stdout + proc.stderr  # the bag did not make it import `this`


@pytest.mark.parametrize("how", ["truncated", "corrupt"])
def test_damaged_bag_gives_one_line_naming_it(tmp_path: Path, how: str) -> None:
    bag = damaged_copy(tmp_path, how)
    replay = run_tool("bags.replay", str(bag), "--rate", "50")
    assert replay.returncode == 1, replay
    line = error_line(replay, "gem-replay")
    assert str(bag) in line and ("truncated or corrupt" in line), line
    # the PyTorch encoder: no ONNX export at start (the default on CPUs without AMX), which is not what is tested
    infer = run_tool("bags.infer", str(bag), "--out", str(tmp_path / "out"), "--max-inferences", "1", "--quiet",
                     "--encoder-runtime", "torch")
    assert infer.returncode == 1, infer
    line = error_line(infer, "gem-bag-infer")
    assert str(bag) in line and "truncated or corrupt" in line, line
    assert not (tmp_path / "out").exists() or list((tmp_path / "out").iterdir()) == []
