"""``gem-synth``: generate a synthetic nuScenes + Occ3D dataset (entry point ``gem_core.synth_cli:main``)."""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence

from gem_core.data.synth.world import SynthConfig
from gem_core.data.synth.writer import DEFAULT_VERSION, generate_dataset


def build_parser() -> argparse.ArgumentParser:
    defaults = SynthConfig()
    p = argparse.ArgumentParser(prog="gem-synth", description=__doc__)
    p.add_argument("--scenes", type=int, required=True, help="number of scenes")
    p.add_argument("--out", required=True, help="dataset root to create")
    p.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    p.add_argument("--duration", type=float, default=defaults.duration, help="seconds per scene (default 20)")
    p.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), default=list(defaults.image_size),
                   help="rendered camera image height and width (default 180 320)")
    p.add_argument("--camera-hz", type=float, default=defaults.camera_hz, help="camera rate (default 12)")
    p.add_argument("--jpeg-quality", type=int, default=defaults.jpeg_quality)
    p.add_argument("--lidar-azimuths", type=int, default=defaults.lidar_azimuths, help="lidar firings per turn")
    p.add_argument("--version", default=DEFAULT_VERSION, help=f"table folder name (default {DEFAULT_VERSION})")
    p.add_argument("--workers", type=int, default=min(os.cpu_count() or 1, 2), help="parallel processes")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = SynthConfig(duration=args.duration, image_size=(args.image_size[0], args.image_size[1]),
                             camera_hz=args.camera_hz, jpeg_quality=args.jpeg_quality,
                             lidar_azimuths=args.lidar_azimuths)
        start = time.perf_counter()
        out = generate_dataset(args.out, args.scenes, seed=args.seed, config=config, version=args.version,
                               workers=args.workers, overwrite=args.overwrite, progress=not args.no_progress)
    except (ValueError, FileExistsError) as exc:
        print(f"gem-synth: error: {exc}", file=sys.stderr)
        return 2
    print(f"gem-synth: wrote {args.scenes} scene(s) to {out} in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
