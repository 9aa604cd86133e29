"""Run by the official nuscenes-devkit's interpreter (its own venv, numpy<2): load a gem-synth dataset and
report what the devkit sees as JSON on stdout. Used by tests/test_devkit_compat.py; imports no project code.

Usage: python check_synth.py DATAROOT VERSION OUT_DIR
"""

import json
import sys

import matplotlib

matplotlib.use("Agg")

from nuscenes.nuscenes import NuScenes  # noqa: E402


def main() -> None:
    root, version, out_dir = sys.argv[1:4]
    nusc = NuScenes(version=version, dataroot=root, verbose=False)
    report = {"tables": {name: len(getattr(nusc, name)) for name in nusc.table_names}}
    annotations = []
    for ann in nusc.sample_annotation:
        annotations.append({"token": ann["token"], "instance": ann["instance_token"],
                            "sample": ann["sample_token"], "category": ann["category_name"],
                            "translation": ann["translation"], "num_lidar_pts": ann["num_lidar_pts"],
                            "visibility": ann["visibility_token"],
                            "attributes": [nusc.get("attribute", t)["name"] for t in ann["attribute_tokens"]],
                            "velocity": [float(v) for v in nusc.box_velocity(ann["token"])[:2]]})
    report["annotations"] = annotations
    # Boxes of every camera sweep of CAM_FRONT (interpolated by the devkit between two keyframes).
    sweeps = []
    for sd in nusc.sample_data:
        if sd["channel"] == "CAM_FRONT" and not sd["is_key_frame"]:
            boxes = nusc.get_boxes(sd["token"])
            sweeps.append({"token": sd["token"], "timestamp": sd["timestamp"],
                           "boxes": [{"token": b.token, "center": b.center.tolist()} for b in boxes]})
    report["sweeps"] = sweeps
    sample = nusc.sample[len(nusc.sample) // 2]
    renders = {}
    for channel in ("CAM_FRONT", "LIDAR_TOP"):
        _, boxes, _ = nusc.get_sample_data(sample["data"][channel])
        path = f"{out_dir}/{channel}.png"
        nusc.render_sample_data(sample["data"][channel], out_path=path, verbose=False)
        renders[channel] = {"path": path, "boxes": len(boxes)}
    report["renders"] = renders
    json.dump(report, sys.stdout)


if __name__ == "__main__":
    main()
