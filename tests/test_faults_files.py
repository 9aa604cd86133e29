"""Hostile files (issue 18, items 2, 7 and 8): each is refused with one line naming the file, and nothing is
lost or written outside the folder the tool was given.

- gem-nuscenes-to-bag: a scene name that climbs out of ``--out`` (it once deleted the folder it named, even
  without --overwrite), sample_data filenames and Occ3D names that leave the dataset root; --overwrite
  keeps the old bag until the new one is complete.
- gem-eval: NaN waypoints, float-typed semantics, a file that is not an .npz; gem-eval and gem-train print one
  ``error:`` line (``--debug``: the traceback).
- a checkpoint with NaN weights is refused at load by every tool (gem-eval, gem-bag-infer, gem-train).
"""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from bags.bag_writer import AtomicBagWriter
from bags.convert_nuscenes import main as convert_main
from bags.infer import main as infer_main
from bags.messages import odometry
from gem_core.checkpoint import load_checkpoint, load_model, save_checkpoint
from gem_core.config import SMALL
from gem_core.data.occ3d import label_path
from gem_core.data.paths import UnsafePathError, path_inside
from gem_core.evaluate import main as eval_main
from gem_core.train import main as train_main
from gem_tools.harness import REPO, private_domain_id, ros_env
from test_bags_fixture import VERSION, write_nuscenes_fixture

SHIPPED = REPO / "models" / "gem_small_synth.pt"


def tree(root: Path) -> dict[str, bytes | None]:
    """Every path under ``root`` -> file content (None for folders): a snapshot to compare."""
    out: dict[str, bytes | None] = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for d in dirnames:
            out[os.path.relpath(os.path.join(dirpath, d), root)] = None
        for f in filenames:
            p = os.path.join(dirpath, f)
            out[os.path.relpath(p, root)] = Path(p).read_bytes()
    return out


def convert(dataset: Path, out: Path, *extra: str) -> int:
    return convert_main([str(dataset), "--version", VERSION, "--out", str(out), "--quiet", *extra])


def rename_scene(root: Path, new_name: str) -> None:
    table = root / VERSION / "scene.json"
    scenes = json.loads(table.read_text())
    scenes[0]["name"] = new_name
    table.write_text(json.dumps(scenes))


# ------------------------------------------------------------------------------ item 2: path traversal
@pytest.mark.parametrize("name", ["./../../victim_dir", "../victim_dir", "/tmp/abs_victim_gem18", ".", ""])
def test_scene_name_that_leaves_out_is_refused_and_nothing_is_deleted(tmp_path: Path, name: str,
                                                                       capsys: pytest.CaptureFixture) -> None:
    work = tmp_path / "work"
    root = write_nuscenes_fixture(work / "ns", duration_s=1.0, with_occ3d=False)
    rename_scene(root, name)
    victim = work / "victim_dir"  # what ``out/../../victim_dir`` names with out = work/a/out
    victim.mkdir()
    (victim / "precious.txt").write_text("keep me")
    before = tree(work)
    out = work / "a" / "out"  # does not exist yet: the case that once slipped past the exists check
    assert convert(root, out) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("gem-nuscenes-to-bag: error:"), err
    assert repr(name) in err and "scene.json" in err, err
    # nothing lost, nothing written anywhere (not even an empty --out)
    assert tree(work) == before
    assert not Path("/tmp/abs_victim_gem18").exists()


def test_sample_data_filename_outside_the_root_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    root = write_nuscenes_fixture(tmp_path / "ns", duration_s=1.0, with_occ3d=False)
    secret = tmp_path / "secret.jpg"
    secret.write_bytes((root / "samples" / "CAM_FRONT").iterdir().__next__().read_bytes())  # a valid JPEG
    table = root / VERSION / "sample_data.json"
    records = json.loads(table.read_text())
    victim = next(r for r in records if r["filename"].startswith("samples/CAM_FRONT"))
    for bad in ("../secret.jpg", str(secret)):
        victim["filename"] = bad
        table.write_text(json.dumps(records))
        assert convert(root, tmp_path / "out") == 1
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and victim["token"] in err and repr(bad) in err and "sample_data" in err, err
        assert not (tmp_path / "out").exists() or list((tmp_path / "out").iterdir()) == []


def test_occ3d_names_are_checked(tmp_path: Path) -> None:
    assert label_path(tmp_path, "scene-0001", "tok") == tmp_path / "gts" / "scene-0001" / "tok" / "labels.npz"
    for scene, token in (("..", "tok"), ("../../etc", "tok"), ("scene-0001", "../../x"), ("/etc", "t"), ("s", "")):
        with pytest.raises(UnsafePathError):
            label_path(tmp_path, scene, token)
    with pytest.raises(UnsafePathError, match="leads outside"):
        path_inside(tmp_path, "samples/../../x.jpg", what="sample_data filename")
    # a symlink the dataset owner placed inside the root is followed (the names are checked, not the disk)
    real = tmp_path / "elsewhere"
    real.mkdir()
    (tmp_path / "root").mkdir()
    (tmp_path / "root" / "gts").symlink_to(real)
    assert label_path(tmp_path / "root", "s", "t").parent.parent.resolve() == (real / "s").resolve()


def test_overwrite_keeps_the_old_bag_until_the_new_one_is_complete(tmp_path: Path) -> None:
    msg = odometry(1, np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3), "odom", "base_link")
    with AtomicBagWriter(tmp_path, "bag") as w:
        w.write("/odom", 1, msg)
    before = tree(tmp_path / "bag")
    with pytest.raises(RuntimeError, match="disk full"):  # a failure half-way through the replacement
        with AtomicBagWriter(tmp_path, "bag", overwrite=True) as w:
            w.write("/odom", 2, msg)
            raise RuntimeError("disk full")
    assert tree(tmp_path / "bag") == before  # the old bag is untouched
    with pytest.raises(FileExistsError):
        with AtomicBagWriter(tmp_path, "bag") as w:
            pass
    assert tree(tmp_path / "bag") == before
    with AtomicBagWriter(tmp_path, "bag", overwrite=True) as w:
        w.write("/odom", 3, msg)
    assert tree(tmp_path / "bag") != before and sorted(p.name for p in tmp_path.iterdir()) == ["bag"]
    with pytest.raises(UnsafePathError):
        AtomicBagWriter(tmp_path, "../bag")


# ------------------------------------------------------------------------------ item 7: gem-eval input
def _gt_root(tmp_path: Path, k: int = 6) -> tuple[Path, str, str]:
    """An Occ3D root with one scene of k + 1 keyframes (all free, all visible)."""
    from gem_core.data.occ3d import Occ3DLabels, save_labels

    gt = tmp_path / "gt"
    tokens = [f"tok{i}" for i in range(k + 1)]
    infos = {}
    for i, t in enumerate(tokens):
        shape = (200, 200, 16)
        save_labels(label_path(gt, "scene-a", t), Occ3DLabels(np.full(shape, 17, np.uint8), np.ones(shape, bool),
                                                                np.ones(shape, bool)))
        infos[t] = {"next": tokens[i + 1] if i + 1 < len(tokens) else "",
                    "ego_pose": {"translation": [float(i), 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}}
    (gt / "annotations.json").write_text(json.dumps({"scene_infos": {"scene-a": infos}}))
    return gt, "scene-a", tokens[0]


def _eval(pred: Path, gt: Path, *extra: str) -> int:
    return eval_main(["--pred", str(pred), "--gt", str(gt), *extra])


def test_gem_eval_refuses_bad_predictions_with_the_file_named(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    gt, scene, token = _gt_root(tmp_path)
    folder = tmp_path / "pred" / scene / token
    folder.mkdir(parents=True)
    sem = np.full((6, 200, 200, 16), 17, np.uint8)
    wp = np.stack([np.arange(1, 7, dtype=np.float64), np.zeros(6)], axis=1)
    np.savez(folder / "labels.npz", semantics=sem, waypoints=wp)
    assert _eval(tmp_path / "pred", gt) == 0  # the valid prediction scores
    capsys.readouterr()
    cases = {
        "NaN": dict(semantics=sem, waypoints=np.where(np.arange(6)[:, None] == 2, np.nan, wp)),
        "dtype float": dict(semantics=sem.astype(np.float32) + 0.7, waypoints=wp),
        "outside 0..17": dict(semantics=sem.astype(np.int16) - 18, waypoints=wp),
    }
    for needle, arrays in cases.items():
        np.savez(folder / "labels.npz", **arrays)
        assert _eval(tmp_path / "pred", gt) == 1, needle
        err = capsys.readouterr().err.strip()
        assert err.startswith("gem-eval: error:") and err.count("\n") == 0, err
        assert str(folder) in err and needle in err, err
    (folder / "labels.npz").write_bytes(b"not an archive at all, certainly no pickle")
    assert _eval(tmp_path / "pred", gt) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(folder / "labels.npz") in err and "not an .npz archive" in err, err
    assert "pickle" not in err
    # --debug: the traceback as well
    assert _eval(tmp_path / "pred", gt, "--debug") == 1
    assert "Traceback" in capsys.readouterr().err


def test_gem_train_prints_one_error_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert train_main(["--data", str(tmp_path / "nowhere"), "--version", "v1.0-synth", "--out",
                       str(tmp_path / "run"), "--max-steps", "1", "--no-progress"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("gem-train: error:") and err.count("\n") == 0 and "nowhere" in err, err
    assert not (tmp_path / "run").exists() or not list((tmp_path / "run").glob("*.pt"))


# ------------------------------------------------------------------------------ item 8: NaN weights
@pytest.fixture(scope="module")
def nan_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shipped model with one weight set to NaN (as a diverged training run leaves it)."""
    model, cfg = load_model(SHIPPED, SMALL)
    name = next(k for k, v in model.state_dict().items() if v.is_floating_point() and v.numel() > 1)
    with torch.no_grad():
        model.state_dict()[name].view(-1)[0] = float("nan")
    path = tmp_path_factory.mktemp("ckpt") / "diverged.pt"
    save_checkpoint(path, model, cfg)
    return path


def test_nan_weights_are_refused_at_load(nan_checkpoint: Path) -> None:
    with pytest.raises(ValueError, match="non-finite weights") as info:
        load_checkpoint(nan_checkpoint)
    assert str(nan_checkpoint) in str(info.value)
    load_checkpoint(SHIPPED)  # the shipped model passes


def test_every_tool_refuses_nan_weights_in_one_line(nan_checkpoint: Path, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture) -> None:
    sample_bag = REPO / "bags" / "sample" / "synth_sample"
    dataset = write_nuscenes_fixture(tmp_path / "ns", duration_s=6.0, with_lidar=False)
    runs = {
        "gem-bag-infer": lambda: infer_main([str(sample_bag), "--out", str(tmp_path / "infer"), "--checkpoint",
                                             str(nan_checkpoint), "--quiet"]),
        "gem-eval": lambda: eval_main(["--data", str(tmp_path), "--checkpoint", str(nan_checkpoint)]),
        "gem-train": lambda: train_main(["--data", str(dataset), "--version", VERSION, "--split", "all",
                                         "--samples", "1", "--init-from", str(nan_checkpoint), "--out",
                                         str(tmp_path / "run"), "--max-steps", "1", "--no-progress"]),
    }
    node = subprocess.run([sys.executable, "-m", "gem_ros.node", "--ros-args", "-p", f"checkpoint:={nan_checkpoint}"],
                          cwd=str(REPO), env=ros_env(private_domain_id()), capture_output=True, text=True, timeout=60)
    assert node.returncode == 2, node.stderr  # not "ready", then "no world yet" forever
    assert "gem_node: error:" in node.stderr and "non-finite weights" in node.stderr and "ready" not in node.stderr
    for tool, run in runs.items():
        assert run() == 1, tool
        err = capsys.readouterr().err.strip().splitlines()
        assert err and err[-1].startswith(f"{tool}: error:"), (tool, err)
        assert "non-finite weights" in err[-1] and str(nan_checkpoint) in err[-1], (tool, err)
    assert not (tmp_path / "infer").exists() or not list((tmp_path / "infer").iterdir())
    assert not list((tmp_path / "run").glob("*.pt")) if (tmp_path / "run").exists() else True


class _Payload:
    """Unpickling this runs a shell command (the classic malicious checkpoint)."""

    def __reduce__(self):
        return (os.system, ("touch /tmp/gem18_pwned",))


def test_pickled_code_in_a_checkpoint_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "evil.pt"
    with open(path, "wb") as f:
        pickle.dump({"format": "gem-checkpoint", "model": _Payload()}, f)
    with pytest.raises(ValueError, match="cannot be read safely"):
        load_checkpoint(path)
    assert not Path("/tmp/gem18_pwned").exists()


def test_killed_converter_leaves_only_a_partial_folder(tmp_path: Path) -> None:
    root = write_nuscenes_fixture(tmp_path / "ns", duration_s=6.0)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "bags.convert_nuscenes", str(root), "--version", VERSION, "--out",
                             str(out), "--quiet"], cwd=str(REPO), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    partial = out / ".scene-0001.partial"
    deadline = time.monotonic() + 50
    while not partial.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    assert partial.exists(), "the converter finished before it could be killed"
    assert [p.name for p in out.iterdir()] == [".scene-0001.partial"]  # no folder a reader takes for a bag
