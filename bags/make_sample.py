"""Make the sample bag deterministically: gem-synth (fixed seed, small settings) then the converter.

    python -m bags.make_sample --out bags/sample/synth_sample

writes ``<out>/`` (a rosbag2 folder, MCAP, CompressedImage cameras, thinned lidar, Occ3D ground truth) from
one synthetic scene of ``--duration`` seconds at ``--image-size``. The synthetic dataset is written to a
temporary folder and removed afterwards. Same seed and library versions -> the same bag content.

The defaults are what ``make demo`` needs: 8 s (2 s of history + 3 s of forecast with ground truth,
several times over), images rendered at SMALL's network input 128x224 (no resizing in the node), JPEG
quality 75 and a sparse lidar (the node does not use it) to keep the bag small.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Sequence

from bags.convert_nuscenes import ConvertOptions, convert_scene
from gem_core.data.nuscenes import NuScenesTables


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m bags.make_sample", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="the sample bag folder to create (replaced if present)")
    p.add_argument("--seed", type=int, default=7, help="gem-synth dataset seed (default %(default)s)")
    p.add_argument("--duration", type=float, default=8.0, help="scene length, s (default %(default)s)")
    p.add_argument("--image-size", type=int, nargs=2, default=[128, 224], metavar=("H", "W"),
                   help="rendered camera images, pixels (default: SMALL's network input %(default)s)")
    p.add_argument("--camera-hz", type=float, default=12.0, help="camera rate, Hz (default %(default)s)")
    p.add_argument("--jpeg-quality", type=int, default=75, help="JPEG quality (default %(default)s)")
    p.add_argument("--lidar-azimuths", type=int, default=60,
                   help="lidar firings per turn (32 rings each; default %(default)s, sparse: the node needs no lidar)")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from gem_core import synth_cli

    with tempfile.TemporaryDirectory(prefix="gem_sample_") as tmp:
        data = Path(tmp) / "synth"
        rc = synth_cli.main(["--scenes", "1", "--out", str(data), "--seed", str(args.seed), "--duration",
                             str(args.duration), "--image-size", *map(str, args.image_size),
                             "--camera-hz", str(args.camera_hz), "--jpeg-quality", str(args.jpeg_quality),
                             "--lidar-azimuths", str(args.lidar_azimuths), "--workers", "1", "--no-progress"])
        if rc:
            print(f"make_sample: gem-synth failed with exit code {rc}", file=sys.stderr)
            return rc
        version = next(p.name for p in data.iterdir() if p.is_dir() and p.name.startswith("v1.0-"))
        tables = NuScenesTables(data, version)
        scene = tables.scenes[0]["name"]
        out = args.out.resolve()
        staging = Path(tmp) / "bags"
        path = convert_scene(tables, scene, staging, ConvertOptions(storage=args.storage, progress=False))
        if out.exists():
            shutil.rmtree(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(path), str(out))
    size = sum(f.stat().st_size for f in out.iterdir())
    print(f"{out}: {size / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
