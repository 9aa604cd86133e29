"""Benchmark of the GEM network: per-frame latency, query latency, parameter count, peak memory.

Per-frame latency = what a streaming node does for each new synchronised frame: encode the new frame's
N images, then refine + heads with the cached features of the other T - 1 history frames. Query latency =
slice the world at one t and splat it sparsely (``gem_core.splat.splat_sparse``). SMALL runs on the CPU;
PAPER also runs when CUDA is present.

Usage::

    .venv/bin/python bench/model.py [--preset SMALL] [--device cpu] [--repeats 10] [--json]

``--json`` prints one JSON object per line with keys name, preset, device, median_ms, peak_mb, params.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gem_core.config import PRESETS, ModelConfig  # noqa: E402
from gem_core.model import GEM, GEMInput  # noqa: E402


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_mb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: kB -> MiB (process peak RSS)


def _median_ms(fn, device: torch.device, repeats: int, warmup: int = 2) -> float:  # type: ignore[no-untyped-def]
    for _ in range(warmup):
        fn()
    _sync(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        _sync(device)
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def bench_preset(name: str, cfg: ModelConfig, device: torch.device, repeats: int) -> list[dict]:
    """Rows {name, preset, device, median_ms, peak_mb, params} for one preset on one device."""
    torch.manual_seed(0)
    model = GEM(cfg).to(device).eval()
    params = model.num_parameters()
    inp = GEMInput.example(cfg).to(device)
    rows = []
    with torch.inference_mode():
        cache = list(model(inp).frame_features)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)

        def per_frame() -> None:
            new = model.encode(inp.images[:, -1])
            model(inp, features=cache[1:] + [new])

        rows.append({"name": "per_frame", "preset": name, "device": str(device),
                     "median_ms": _median_ms(per_frame, device, repeats), "peak_mb": _peak_mb(device),
                     "params": params})
        rows.append({"name": "encode_frame", "preset": name, "device": str(device),
                     "median_ms": _median_ms(lambda: model.encode(inp.images[:, -1]), device, repeats),
                     "peak_mb": _peak_mb(device), "params": params})
        world = model(inp, features=cache).world
        try:
            from gem_core.splat import splat_sparse
        except ImportError:  # the splat module has not landed in this checkout
            splat_sparse = None
        if splat_sparse is not None:
            rows.append({"name": "query_t1s", "preset": name, "device": str(device),
                         "median_ms": _median_ms(lambda: splat_sparse(world.slice_at(1.0), cfg.grid), device,
                                                 repeats),
                         "peak_mb": _peak_mb(device), "params": params})
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), action="append",
                        help="preset(s) to run (default: SMALL on CPU, plus PAPER when CUDA is present)")
    parser.add_argument("--device", default=None, help="torch device (default: cuda if present for PAPER)")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    runs: list[tuple[str, torch.device]] = []
    if args.preset:
        default = "cuda" if torch.cuda.is_available() else "cpu"
        runs = [(p, torch.device(args.device or default)) for p in args.preset]
    else:
        runs = [("SMALL", torch.device(args.device or "cpu"))]
        if torch.cuda.is_available():
            runs.append(("PAPER", torch.device("cuda")))
    for name, device in runs:
        for row in bench_preset(name, PRESETS[name], device, args.repeats):
            if args.json:
                print(json.dumps(row), flush=True)
            else:
                print(f"{row['preset']:>16} {row['device']:>6} {row['name']:>13}: {row['median_ms']:9.1f} ms  "
                      f"peak {row['peak_mb']:8.0f} MiB  params {row['params']:,}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
